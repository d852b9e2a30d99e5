"""The learned methods of the paper as policies over the simulator's view.

A variant fixes what differs between SIRL and its ablations: the conflict-avoidance
neighbourhood, the net input (own state, the Moore block of states for JL, own
coordinates instead of the attractor for -O), whether an Evaluation Module is trained,
and which reward the Behavior Module learns from. `sirl-w` (not in the paper) adds what the
agent reads of its window (learning.window) to the input and learns from that module's
reward.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from learning import window
from learning.handset import random_actions
from learning.nets import Brain, OneRow
from step import rng, rules
from step import state as local
from step.config import Neighbourhood
from step.view import View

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
    """Draw actions from softmax(logits) with the counter-based generator (seed, id, step)."""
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
    or leave the shape. `one_row`: the view is one agent's (an agent process), and the
    forward pass runs in numpy (learning.nets.OneRow)."""

    def __init__(self, brain: Brain, variant: Variant, greedy: bool = True, one_row: bool = False):
        self.brain, self.variant, self.greedy = brain, variant, greedy
        self.neighbourhood = variant.neighbourhood
        self.one_row = OneRow(brain) if one_row else None

    def load_parameters(self, params: dict[str, torch.Tensor], version: int) -> None:
        """Take the virtual agent's weights (an agent process, on every broadcast)."""
        self.brain.load_trainable(params)
        self.version = version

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
        priority, logits = self.brain.priority_and_logits(torch.from_numpy(x))
        return priority.numpy(), logits.numpy()
