"""The two modules every agent carries (torch): Evaluation (V_e, whose output is the action
priority) and Behavior (policy and V_b), each value net with a target copy.

All agents of a swarm share one parameter set (federal training keeps them equal), so the
simulator runs one forward pass over the whole (R, N) batch.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn

from step.config import NetConfig

ACTIONS = 5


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
    def load_trainable(self, params: dict[str, torch.Tensor]) -> None:
        """Take new values for the trainable parameters (the virtual agent's, or an average)."""
        for k, p in self.trainable().items():
            p.copy_(params[k])

    @torch.no_grad()
    def priority_and_logits(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.v_e(state).squeeze(-1), self.policy(state)


class OneRow:
    """The Evaluation and Behavior modules' forward pass in numpy, for the one agent of an
    agent process: on a (1, 7) input torch's dispatch costs several times the arithmetic
    (about 100 us a step against 20 us). It reads the brain's weights again whenever torch's
    version counter says one changed (a load, an optimiser step), so it never lags them.
    Equal to the torch pass up to float32 rounding, as a one-row torch pass already is to the
    simulator's batched one: decisions compare outputs rounded to learning.learned.DECIMALS."""

    def __init__(self, brain: Brain):
        self.nets = (brain.v_e, brain.policy)
        self.params = [p for net in self.nets for p in net.parameters()]
        self.version = -1  # the sum of the parameters' version counters the layers were read at
        self.layers: list[list[tuple[np.ndarray, np.ndarray]]] = []

    def _current(self) -> list[list[tuple[np.ndarray, np.ndarray]]]:
        version = sum(p._version for p in self.params)  # counters only grow: any change shows
        if version != self.version:
            self.layers = [
                [
                    (m.weight.detach().numpy().T.copy(), m.bias.detach().numpy().copy())
                    for m in net
                    if isinstance(m, nn.Linear)
                ]
                for net in self.nets
            ]
            self.version = version
        return self.layers

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(priority (...,), logits (..., ACTIONS)) as float32, from x (..., inputs): mlp's
        layers, tanh between every two."""
        out = []
        for layers in self._current():
            h = x
            for w, b in layers[:-1]:
                h = np.tanh(h @ w + b)
            out.append(h @ layers[-1][0] + layers[-1][1])
        return out[0][..., 0], out[1]
