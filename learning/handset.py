"""Hand-set local rules: the paper's DC baseline and its Table IV priority, a random-walk
floor, and the shared "step toward a target cell" rule the hand-set and central baselines
move with.
"""

from __future__ import annotations

import numpy as np

from step import rng, rules
from step.config import Neighbourhood
from step.view import View

# Table IV of the paper: moving priority from the number of occupied 4-neighbours and the
# labeled bit, indexed [count, inside].
DC_PRIORITY = np.array([[12, 12], [12, 8], [8, 8], [12, 4], [0, 0]], dtype=np.float64)


def table_iv_priority(view: View) -> np.ndarray:
    """The paper's Table IV (DC's priority), (R, N): from every agent's occupied
    4-neighbours and labeled bit, so that crowded and placed agents yield."""
    return DC_PRIORITY[view.nbrs.sum(axis=-1), view.inside.astype(int)]


def step_toward(delta: np.ndarray, nbrs: np.ndarray, circle: bool = False) -> np.ndarray:
    """Action that approaches `delta` (R, N, 2) cells away: the longer axis first, then the
    shorter; when both are blocked by agents, Stop, or with `circle` turn clockwise from the
    preferred direction to the first free one, which walks the agent around the edge of
    the cluster in front of it (DC's circular path). Zero delta means Stop.
    """
    dr, dc = delta[..., 0], delta[..., 1]
    vertical = np.where(dr < 0, rules.UP, rules.DOWN)
    horizontal = np.where(dc < 0, rules.LEFT, rules.RIGHT)
    row_first = np.abs(dr) >= np.abs(dc)
    first = np.where(row_first, vertical, horizontal)
    second = np.where(row_first, horizontal, vertical)
    second_useful = np.where(row_first, dc != 0, dr != 0)
    idx = np.indices(dr.shape)

    def blocked(a):
        return nbrs[(*idx, a)]

    action = np.where(~blocked(first), first, rules.STOP)
    action = np.where((action == rules.STOP) & second_useful & ~blocked(second), second, action)
    for turn in (1, 2, 3) if circle else ():
        around = (first + turn) % 4
        action = np.where((action == rules.STOP) & ~blocked(around), around, action)
    return np.where((dr == 0) & (dc == 0), rules.STOP, action)


def random_actions(view: View) -> np.ndarray:
    """Every agent's uniformly random action this step, from its ACTION draw."""
    return np.minimum((view.uniform(rng.ACTION) * 5).astype(np.int64), 4)


def approach(view: View, circle: bool = False) -> np.ndarray:
    """Step toward the attractor (`step_toward`); an agent that senses none moves at random."""
    action = step_toward(view.attractor - view.pos, view.nbrs, circle)
    return np.where(view.has_attractor, action, random_actions(view))


class DC:
    """Distributed control (paper's baseline): Table IV priority, Moore conflict avoidance,
    circular approach to the attractor; with no attractor in range it explores at random."""

    neighbourhood: Neighbourhood = "moore"

    def decide(self, view: View) -> tuple[np.ndarray, np.ndarray]:
        return table_iv_priority(view), approach(view, circle=True)


class RandomWalk:
    """The floor: every agent takes a uniformly random action every step."""

    neighbourhood: Neighbourhood = "none"

    def decide(self, view: View) -> tuple[np.ndarray, np.ndarray]:
        return view.uniform(rng.CENTRAL), random_actions(view)
