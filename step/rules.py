"""The world's rules, vectorised over (R runs, N agents): occupancy, neighbours, conflict
avoidance, synchronous move resolution, SI and rewards.

Conventions: positions are (row, col) int64; agent `ids` (N,) are the ids every backend
uses for random draws and tie-breaks; `alive` (R, N) bool marks agents on the grid.
Tie rule, everywhere: of two equal priorities, the lower agent id ranks higher.
"""

from __future__ import annotations

import numpy as np

from step.config import Neighbourhood, RewardConfig
from step.grid import windows

UP, RIGHT, DOWN, LEFT, STOP = range(5)
MOVES = np.array([[-1, 0], [0, 1], [1, 0], [0, -1], [0, 0]])
EMPTY = -1
NEIGHBOURHOODS = {
    "moore": [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)],
    "von_neumann": [(-1, 0), (0, 1), (1, 0), (0, -1)],
    "none": [],
}


def one_run(pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The (n, 2) cells of one swarm as the rules take them: positions (1, n, 2) and alive
    (1, n), every agent alive (a service sees one run, the simulator R of them)."""
    return pos[None], np.ones((1, len(pos)), dtype=bool)


def occupancy(pos: np.ndarray, alive: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """(R, H, W) grid of the agent index standing on each cell, EMPTY where none."""
    runs, n = alive.shape
    occ = np.full((runs, *grid), EMPTY, dtype=np.int64)
    r, a = np.nonzero(alive)
    occ[r, pos[r, a, 0], pos[r, a, 1]] = a
    return occ


def around(occ: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """(R, N, 9) agent index in each agent's 3x3 block, row-major (4 is the agent itself);
    EMPTY off the grid. Neighbour bits, counts and conflict avoidance all read this."""
    return windows(occ, pos, 1, EMPTY).reshape(*pos.shape[:-1], 9)


# positions of Up, Right, Down, Left in the 3x3 block, and of each neighbourhood
_FOUR = [1, 5, 7, 3]
_BLOCK = {name: [(dr + 1) * 3 + dc + 1 for dr, dc in offsets] for name, offsets in NEIGHBOURHOODS.items()}


def neighbours(block: np.ndarray) -> np.ndarray:
    """(R, N, 4) bool: an agent stands Up, Right, Down, Left of each agent."""
    return block[..., _FOUR] != EMPTY


def on_labeled(labeled: np.ndarray, pos: np.ndarray) -> np.ndarray:
    return labeled[pos[..., 0], pos[..., 1]]


def outranks(priority, ids, their_p, their_id, present) -> np.ndarray:
    """True where an agent (priority, id) outranks every present neighbour (..., K).

    The one comparison of conflict avoidance, also used by agent processes on the
    priorities they read from the coordination channel.
    """
    p, i = np.asarray(priority)[..., None], np.asarray(ids)[..., None]
    beaten = (their_p > p) | ((their_p == p) & (their_id < i))
    return ~(present & beaten).any(axis=-1)


def winners(
    priority: np.ndarray, ids: np.ndarray, block: np.ndarray, alive: np.ndarray, neighbourhood: Neighbourhood
) -> np.ndarray:
    """Conflict avoidance: an alive agent acts iff it outranks every neighbour it has."""
    if neighbourhood == "none":
        return alive.copy()
    mine = np.where(alive, priority, -np.inf)
    their_index = block[..., _BLOCK[neighbourhood]]
    present = their_index != EMPTY
    safe = np.where(present, their_index, 0)
    their_p = mine[np.arange(alive.shape[0])[:, None, None], safe]
    return alive & outranks(mine, np.broadcast_to(ids, alive.shape), their_p, ids[safe], present)


def resolve_moves(
    pos: np.ndarray, action: np.ndarray, priority: np.ndarray, ids: np.ndarray, occ: np.ndarray, alive: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """All moves of a step at once. A move succeeds when its target is on the grid, free at
    the start of the step, and the mover outranks every other claimant of that cell.

    Returns the new positions and the (R, N) mask of agents that moved.
    """
    runs, n = alive.shape
    h, w = occ.shape[1:]
    target = pos + MOVES[action]
    inside = (target[..., 0] >= 0) & (target[..., 0] < h) & (target[..., 1] >= 0) & (target[..., 1] < w)
    tr = np.clip(target[..., 0], 0, h - 1)
    tc = np.clip(target[..., 1], 0, w - 1)
    run = np.arange(runs)[:, None]
    claim = alive & (action != STOP) & inside & (occ[run, tr, tc] == EMPTY)
    r, a = np.nonzero(claim)
    moved = np.zeros_like(alive)
    if r.size:
        cell = (r * h + tr[r, a]) * w + tc[r, a]
        order = np.lexsort((ids[a], -priority[r, a], cell))
        first = np.ones(order.size, dtype=bool)
        first[1:] = cell[order][1:] != cell[order][:-1]
        win = order[first]
        moved[r[win], a[win]] = True
    return np.where(moved[..., None], target, pos), moved


def similarity(labeled: np.ndarray, pos: np.ndarray, alive: np.ndarray) -> np.ndarray:
    """SI per run: labeled cells covered / min(alive agents, labeled cells). With as many agents
    as cells (the paper's runs) that is agents in the labeled area / agents; after a change of
    target (step.retarget) or with agents added or killed, SI is 1 when every agent stands in
    the shape (fewer agents than cells) or every cell is covered (more agents)."""
    inside = on_labeled(labeled, pos) & alive
    return inside.sum(axis=-1) / np.maximum(np.minimum(alive.sum(axis=-1), int(labeled.sum())), 1)


def distance(a: np.ndarray, b: np.ndarray, radius: int) -> np.ndarray:
    """Euclidean distance in cells over the sensing radius: the d of eqs. 1 and 9."""
    return np.hypot(*(a - b).transpose(-1, *range(a.ndim - 1))) / radius


def approach_reward(prev_pos, new_pos, attractor, has_attractor, radius, cfg: RewardConfig) -> np.ndarray:
    """Eq. 9: rho1 * max(d(t-1) - d(t), 0) toward the attractor chosen at t-1."""
    gain = distance(prev_pos, attractor, radius) - distance(new_pos, attractor, radius)
    return np.where(has_attractor, cfg.rho1 * np.maximum(gain, 0.0), 0.0)


def si_share(was_in: np.ndarray, now_in: np.ndarray) -> np.ndarray:
    """Each agent's exact share of N * dSI: +1 entering the shape, -1 leaving, else 0.

    SI is a sum over agents, so its change splits exactly into these terms.
    """
    return now_in.astype(np.float64) - was_in


def medium_reward(prev_pos, new_pos, attractor, has_attractor, was_in, now_in, radius, cfg: RewardConfig) -> np.ndarray:
    """Each agent's reward for one step of the stigmergic methods: eq. 9, plus si_weight
    times its share of N * dSI, minus move_cost for a move it made.

    With `inside_approach = "arrival"` an agent that starts the step in the labeled area
    earns eq. 9 only for the step that reaches its attractor: inside the shape, walking
    toward a distant vacancy only moves the vacancy around and can lead out through a hole
    of the shape, while stepping into an adjacent one carries it toward the edge.
    """
    approach = approach_reward(prev_pos, new_pos, attractor, has_attractor, radius, cfg)
    if cfg.inside_approach == "arrival":
        arrived = (new_pos == attractor).all(axis=-1)
        approach = np.where(was_in & ~arrived, 0.0, approach)
    moved = (new_pos != prev_pos).any(axis=-1)
    return approach + cfg.si_weight * si_share(was_in, now_in) - cfg.move_cost * moved


def table2_reward(was_in: np.ndarray, now_in: np.ndarray, dsi: np.ndarray, cfg: RewardConfig) -> np.ndarray:
    """The -O variants (paper's Table II): a3 on entering, b3 * max(dSI, 0) while inside."""
    entering = now_in & ~was_in
    return np.where(entering, cfg.a3, 0.0) + np.where(now_in, cfg.b3 * np.maximum(dsi, 0.0)[:, None], 0.0)
