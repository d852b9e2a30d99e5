"""The learned methods of the paper as policies over the simulator's view.

A variant fixes what differs between SIRL and its ablations: the conflict-avoidance
neighbourhood, the net input (own state, the Moore block of states for JL, own
coordinates instead of the attractor for -O), whether an Evaluation Module is trained,
and which reward the Behavior Module learns from. `sirl-w` (not in the paper) adds what the
agent reads of its window (learning.window) to the input and learns from that module's
reward.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from learning import window
from learning.forward import OneRow
from learning.handset import random_actions
from step import rng, rules
from step import state as local
from step.config import Neighbourhood, NetConfig
from step.view import View

if TYPE_CHECKING:
    from learning.nets import Brain

# Priorities and logits are rounded before they are compared, so that a one-row forward
# pass (an agent process) and a batched one (the simulator) take the same decisions even
# where the two kernels differ in the last bits.
DECIMALS = 6


def rounded(a: np.ndarray) -> np.ndarray:
    """A net output as float64, rounded to DECIMALS (how every one is compared)."""
    return a.astype(np.float64).round(DECIMALS)


@dataclass(frozen=True)
class Variant:
    name: str
    neighbourhood: Neighbourhood
    evaluation: bool  # trains and uses an Evaluation Module (priorities)
    stigmergy: bool = True  # False (-O): own coordinates replace the attractor, Table II reward
    block: bool = False  # JL: the input is the Moore block of local states
    window: bool = False  # sirl-w: the input adds what the agent reads of its window (learning.window)

    @property
    def input_size(self) -> int:
        if self.window:
            return window.SIZE
        return 9 * local.SIZE if self.block else local.SIZE


VARIANTS = {
    v.name: v
    for v in [
        Variant("sirl", "moore", evaluation=True),
        Variant("sirl-a", "von_neumann", evaluation=True),
        Variant("sirl-ws", "none", evaluation=True),
        Variant("irl", "none", evaluation=False),
        Variant("jl", "none", evaluation=False, block=True),
        Variant("irl-o", "none", evaluation=False, stigmergy=False),
        Variant("jl-o", "none", evaluation=False, stigmergy=False, block=True),
        Variant("sirl-w", "moore", evaluation=True, window=True),
    ]
}


def inputs(view: View, variant: Variant) -> np.ndarray:
    """The net input of every agent, (R, N, input_size)."""
    if variant.window:
        return window.inputs(view)
    own = view.state if variant.stigmergy else local.own_coordinates(view.state, view.pos, view.labeled.shape)
    if not variant.block:
        return own
    # own and the 8 neighbours' states, row-major over the 3x3 block, zeros where empty
    present = view.block != rules.EMPTY
    idx = np.where(present, view.block, 0)
    stacked = np.where(present[..., None], own[np.arange(own.shape[0])[:, None, None], idx], 0.0)
    return stacked.reshape(*own.shape[:2], -1).astype(np.float32)


def sample_actions(logits: np.ndarray, view: View) -> np.ndarray:
    """Draw actions from softmax(logits) with the counter-based generator (seed, id, step).
    Only training samples, so torch is loaded here, not by an agent process that never trains."""
    import torch

    probs = rounded(torch.softmax(torch.from_numpy(logits).double(), dim=-1).numpy())
    cum = np.cumsum(probs, axis=-1)
    u = view.uniform(rng.ACTION) * cum[..., -1]
    return np.minimum((cum < u[..., None]).sum(axis=-1), probs.shape[-1] - 1)


class LearnedPolicy:
    """A trained (or training) brain acting for every agent of the view. Greedy (testing,
    and the Behavior Module in the Evaluation session), an agent that senses no attractor
    has no direction in its state, and a greedy net would repeat one fixed action for as
    long as it sees nothing: outside the shape it explores at random instead, as DC's agents
    do; inside it stays, since there is no vacancy near it to fill and a move would make one
    or leave the shape. An agent process's policy (`for_agent`) runs its one row in numpy
    (learning.forward.OneRow) and makes its torch Brain only when it trains (`torch_brain`)."""

    def __init__(self, brain: Brain | None, variant: Variant, greedy: bool = True, one_row: OneRow | None = None):
        self.brain, self.variant, self.greedy, self.one_row = brain, variant, greedy, one_row
        self.neighbourhood = variant.neighbourhood
        self.version = 0

    @classmethod
    def for_agent(cls, variant: Variant, net: NetConfig) -> LearnedPolicy:
        """One agent process's: zero parameters until it takes the virtual agent's."""
        return cls(None, variant, one_row=OneRow(variant.input_size, net))

    def shapes(self) -> dict[str, tuple[int, ...]]:
        """The parameters the virtual agent's weights must have (an agent process's policy)."""
        assert self.one_row is not None, "an agent process's policy (for_agent)"
        return self.one_row.shapes

    def load_parameters(self, params: Mapping[str, np.ndarray], version: int) -> None:
        """Take the virtual agent's weights (an agent process, on every broadcast)."""
        if self.one_row is not None:
            self.one_row.load(params)
        if self.brain is not None:
            self.brain.load_trainable(params)
        self.version = version

    def torch_brain(self, targets: Mapping[str, np.ndarray]) -> Brain:
        """An agent process that trains: its nets in torch, made once from the numpy ones,
        with target nets of `targets` (the weights it joined with, as if made then)."""
        if self.brain is None:
            from learning.nets import Brain  # torch: loaded only by an agent that trains

            assert self.one_row is not None, "an agent process's policy (for_agent)"
            self.brain = Brain(self.one_row.inputs, self.one_row.cfg)
            self.brain.load_trainable(targets)
            self.brain.sync_targets()
            self.brain.load_trainable(self.one_row.params)
        return self.brain

    def decide(self, view: View) -> tuple[np.ndarray, np.ndarray]:
        priority, logits = self.forward(inputs(view, self.variant))
        if self.greedy:
            action = np.argmax(rounded(logits), axis=-1)
            if self.variant.stigmergy:  # nothing to approach: the state says only (0, 0)
                lost = ~view.has_attractor
                if self.variant.window:  # unless its window gives it a path (to the lookout)
                    lost &= ~window.features(view).guided()
                if lost.any():  # (the draw only where it is used)
                    action = np.where(lost & view.inside, rules.STOP, np.where(lost, random_actions(view), action))
        else:
            action = sample_actions(logits, view)
        published = rounded(priority) if self.variant.evaluation else np.zeros(action.shape)
        return published, action

    def forward(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(priority, logits) of the nets on inputs x, as float32 numpy."""
        if self.one_row is not None:
            return self.one_row(x)
        import torch  # (the batched pass: loaded with the Brain that runs it)

        assert self.brain is not None, "a policy with neither nets nor a one-row pass"
        priority, logits = self.brain.priority_and_logits(torch.from_numpy(x))
        return priority.numpy(), logits.numpy()
