"""Centralised baselines of the paper: CS (a central response-threshold selection of a
fixed number of movers per step) and the Oracle (greedy nearest-agent fill of vacancies).
Both see the whole world, which is what makes them baselines rather than swarm methods.
"""

from __future__ import annotations

import numpy as np

from learning.handset import approach, step_toward
from step import rng, rules
from step.config import Neighbourhood
from step.view import View


class CS:
    """Central selection. Each step the centre picks `fraction` of the agents by a response
    threshold rule: stimulus s = distance to the attractor in cells, plus 1 outside the
    shape; response s^2 / (s^2 + theta^2); the movers are a weighted draw without replacement
    (Efraimidis-Spirakis keys u^(1/p)). Movers step toward their attractor."""

    neighbourhood: Neighbourhood = "none"

    def __init__(self, fraction: float = 0.1, theta: float = 1.0):
        self.fraction, self.theta = fraction, theta

    def decide(self, view: View) -> tuple[np.ndarray, np.ndarray]:
        gap = np.abs(view.attractor - view.pos).sum(axis=-1)
        stimulus = np.where(view.has_attractor, gap, 0) + ~view.inside
        response = stimulus**2 / (stimulus**2 + self.theta**2)
        u = view.uniform(rng.CENTRAL)
        with np.errstate(divide="ignore"):
            key = np.where(response > 0, np.log(np.maximum(u, 1e-300)) / np.maximum(response, 1e-12), -np.inf)
        key = np.where(view.alive, key, -np.inf)
        movers = max(1, int(round(self.fraction * view.alive.shape[1])))
        chosen = np.zeros_like(view.alive)
        top = np.argsort(-key, axis=-1, kind="stable")[:, :movers]
        np.put_along_axis(chosen, top, True, axis=-1)
        chosen &= np.isfinite(key)
        return key, np.where(chosen, approach(view), rules.STOP)


def greedy_fill(pos: np.ndarray, labeled: np.ndarray) -> np.ndarray:
    """Target cell per agent (N, 2), for one run: agents already in the shape keep their
    cell; then, nearest pair first (Manhattan; ties by vacancy then agent order), each
    vacancy takes the nearest unassigned agent. Agents left over keep their cell."""
    target = pos.copy()
    inside = rules.on_labeled(labeled, pos)
    taken = np.zeros(labeled.shape, dtype=bool)
    taken[pos[inside, 0], pos[inside, 1]] = True
    vac = np.argwhere(labeled & ~taken)
    free = np.flatnonzero(~inside)
    if len(vac) == 0 or len(free) == 0:
        return target
    cost = np.abs(pos[free, None, :] - vac[None, :, :]).sum(axis=-1)
    order = np.lexsort(
        (np.repeat(free[:, None], len(vac), 1).ravel(), np.tile(np.arange(len(vac)), len(free)), cost.ravel())
    )
    agent_used = np.zeros(len(free), dtype=bool)
    vac_used = np.zeros(len(vac), dtype=bool)
    for flat in order:
        i, j = divmod(int(flat), len(vac))
        if agent_used[i] or vac_used[j]:
            continue
        agent_used[i] = vac_used[j] = True
        target[free[i]] = vac[j]
        if agent_used.all() or vac_used.all():
            break
    return target


class Oracle:
    """The paper's Oracle: a centre that knows every position assigns each vacancy the
    nearest free agent (greedy, once at the start and again after a change of target) and
    walks every assigned agent to its cell. When a walker's way is barred by an agent nearer
    to the walker's cell, the two swap targets when that does not lengthen the plan: a parked
    agent moves on and the walker takes its place; two walkers facing each other turn back.
    Nearer agents move first (priority -distance), so queues drain front to back."""

    neighbourhood: Neighbourhood = "none"

    def __init__(self) -> None:
        self.targets: np.ndarray | None = None
        self.planned: np.ndarray | None = None  # the labeled map the targets fill

    def decide(self, view: View) -> tuple[np.ndarray, np.ndarray]:
        fresh = self.planned is None or not np.array_equal(self.planned, view.labeled)
        if self.targets is None or view.step == 0 or fresh:  # a new run, or a change of target: plan again
            self.targets = np.stack([greedy_fill(p, view.labeled) for p in view.pos])
            self.planned = view.labeled
        self._swap_blocked(view)
        delta = self.targets - view.pos
        priority = -np.abs(delta).sum(axis=-1).astype(np.float64)
        return priority, step_toward(delta, view.nbrs)

    def _swap_blocked(self, view: View) -> None:
        """A walker whose preferred cell holds agent b swaps targets with b when b is nearer
        to the walker's target and the swap shortens the plan, or keeps it and b is parked.
        Only a strict gain may move a walking b, or two walkers would swap back and forth."""
        t, pos = self.targets, view.pos
        assert t is not None  # decide set them
        dist = np.abs(t - pos).sum(axis=-1)
        ahead = step_toward(t - pos, np.zeros_like(view.nbrs))
        for r, a in zip(*np.nonzero((dist > 0) & view.alive)):
            b = view.block[r, a, _CELL_AHEAD[int(ahead[r, a])]]
            if b == rules.EMPTY:
                continue
            b_to_a = np.abs(t[r, a] - pos[r, b]).sum()
            a_to_b = np.abs(t[r, b] - pos[r, a]).sum()
            before, after = dist[r, a] + dist[r, b], a_to_b + b_to_a
            if b_to_a < dist[r, a] and (after < before or (after == before and dist[r, b] == 0)):
                t[r, a], t[r, b] = t[r, b].copy(), t[r, a].copy()
                dist[r, a], dist[r, b] = a_to_b, b_to_a


# index in the 3x3 block (step.rules.around) of the cell an action moves to
_CELL_AHEAD = {rules.UP: 1, rules.RIGHT: 5, rules.DOWN: 7, rules.LEFT: 3}
