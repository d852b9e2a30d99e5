"""The two modules every agent carries (torch): Evaluation (V_e, whose output is the action
priority) and Behavior (policy and V_b), each value net with a target copy.

All agents of a swarm share one parameter set (federal training keeps them equal), so the
simulator runs one forward pass over the whole (R, N) batch; an agent process runs its one
row in numpy (learning.forward) and makes a Brain only to train.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping

import numpy as np
import torch
from torch import nn

from learning.forward import ACTIONS
from step.config import NetConfig

# The nets are tiny: torch's intra-op threads cost more than they give, and on a busy machine
# each op waits for its threads to be scheduled. A round of the tests' small trainer took
# 2.5-3 s with torch's default of 2 threads and 0.07 s with 1 (2 cores, load about 2).
torch.set_num_threads(1)


def mlp(inputs: int, outputs: int, cfg: NetConfig) -> nn.Sequential:
    layers: list[nn.Module] = []
    width = inputs
    for _ in range(cfg.layers):
        layers += [nn.Linear(width, cfg.hidden), nn.Tanh()]
        width = cfg.hidden
    layers.append(nn.Linear(width, outputs))
    return nn.Sequential(*layers)


class Brain(nn.Module):
    """One agent's nets. `inputs` is 7 (own state) or 63 (JL: the Moore block of states)."""

    def __init__(self, inputs: int, cfg: NetConfig):
        super().__init__()
        self.inputs = inputs
        self.v_e = mlp(inputs, 1, cfg)
        self.policy = mlp(inputs, ACTIONS, cfg)
        self.v_b = mlp(inputs, 1, cfg)
        self.v_e_target = copy.deepcopy(self.v_e).requires_grad_(False)
        self.v_b_target = copy.deepcopy(self.v_b).requires_grad_(False)

    def sync_targets(self) -> None:
        self.v_e_target.load_state_dict(self.v_e.state_dict())
        self.v_b_target.load_state_dict(self.v_b.state_dict())

    def trainable(self) -> dict[str, nn.Parameter]:
        """The parameters the virtual agent averages (targets are copies, not trained)."""
        return {k: p for k, p in self.named_parameters() if "_target" not in k}

    @torch.no_grad()
    def load_trainable(self, params: Mapping[str, torch.Tensor | np.ndarray]) -> None:
        """Take new values for the trainable parameters (the virtual agent's, or an average)."""
        for k, p in self.trainable().items():
            p.copy_(torch.as_tensor(params[k]))

    @torch.no_grad()
    def priority_and_logits(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.v_e(state).squeeze(-1), self.policy(state)
