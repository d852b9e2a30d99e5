"""What an agent of `sirl-w` reads from its neighbourhood (docs/learning.md, "SIRL-W"), and
its reward.

Everything comes from the fields an agent process has (step.view.View.perceived): its cell,
its 3x3 block of neighbours, its candidate window (the pheromone of the free cells around it,
radius 12) and the labeled map. It never reads View.occ or View.pheromone (None in an agent
process). With no diffusion a labeled cell always holds pheromone, so in the window a
labeled cell with pheromone is free (a *vacancy*) and one without is taken.

Two fields give the agent a direction:
  - the path distance D from a cell to the nearest vacancy of the window, walking only
    over cells the agent believes free (unlabeled cells, vacancies; taken labeled cells and
    the occupied cells of its block are walls), computed for the agents outside the shape:
    the detour round a stroke that the 7-number state cannot see;
  - the depth of a labeled cell: its path distance, through labeled cells, to the unlabeled
    region outside the shape (the one that reaches the grid's border). An agent inside the
    shape that steps into a deeper neighbouring vacancy carries that vacancy one cell
    toward the outside agents; never the other way round.

The reward pays the change of these potentials, so a step there and back earns nothing and
costs two moves.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from step import rules
from step.config import SirlConfig
from step.view import View

FAR = 255  # path distance of a cell from which no vacancy of the window can be reached
DEPTH_SCALE = 4.0  # depth of the own cell, in the input, over this many cells
PATH_SCALE = 12.0  # path distance of the own cell, in the input, over this many cells
_FOUR = [(-1, 0), (0, 1), (1, 0), (0, -1)]  # Up, Right, Down, Left (step.rules)
_CORNERS = [0, 2, 6, 8]  # diagonal cells of the 3x3 block
SIZE = 7 + 5 * 4 + 4 + 4


@lru_cache(maxsize=32)
def _depth(key: bytes, shape: tuple[int, int]) -> np.ndarray:
    labeled = np.frombuffer(key, dtype=bool).reshape(shape)
    h, w = shape
    outer = np.zeros(shape, dtype=bool)  # unlabeled cells joined to the border
    outer[0], outer[-1], outer[:, 0], outer[:, -1] = ~labeled[0], ~labeled[-1], ~labeled[:, 0], ~labeled[:, -1]
    while True:
        grown = outer | _spread(outer)
        grown &= ~labeled
        if (grown == outer).all():
            break
        outer = grown
    depth = np.where(labeled, FAR, 0).astype(np.int64)
    reached = outer.copy()
    k = 0
    while True:
        k += 1
        new = _spread(reached) & labeled & ~reached
        if not new.any():
            break
        depth[new] = k
        reached |= new
    depth.flags.writeable = False
    return depth


def depth_map(labeled: np.ndarray) -> np.ndarray:
    """(H, W) depth of every labeled cell (1 at the outer edge of the shape), 0 where
    unlabeled, FAR for labeled cells the outside cannot reach; cached per map."""
    labeled = np.ascontiguousarray(labeled, dtype=bool)
    return _depth(labeled.tobytes(), labeled.shape)


def _spread(a: np.ndarray) -> np.ndarray:
    """The cells 4-adjacent to a set (last two axes), not the set itself."""
    out = np.zeros_like(a)
    out[..., 1:, :] |= a[..., :-1, :]
    out[..., :-1, :] |= a[..., 1:, :]
    out[..., :, 1:] |= a[..., :, :-1]
    out[..., :, :-1] |= a[..., :, 1:]
    return out


def path_distance(free: np.ndarray, source: np.ndarray, until: np.ndarray | None = None) -> np.ndarray:
    """(B, H, W) breadth-first distance over `free` cells from `source` cells, FAR where
    unreached. With `until` (B, 2) cells, the search of a row stops once its cell and the
    cell's four neighbours hold their distance (one level after the cell)."""
    dist = np.where(source, 0, FAR).astype(np.uint8)
    reached = source.copy()
    frontier = source.copy()
    rows = np.arange(len(free))  # rows still searching
    last = np.full(len(free), FAR - 1)  # the level at which each row stops
    k = 0
    while rows.size and k < FAR - 1:
        k += 1
        grown = _spread(frontier) & free[rows] & ~reached[rows]
        dist[rows] = np.where(grown, k, dist[rows])
        reached[rows] |= grown
        if until is not None:
            hit = reached[rows, until[rows, 0], until[rows, 1]] & (last[rows] == FAR - 1)
            last[rows[hit]] = k + 1
        keep = grown.any(axis=(1, 2)) & (k < last[rows])
        rows, frontier = rows[keep], grown[keep]
    return dist


def _map(labeled: np.ndarray, pos: np.ndarray, window: np.ndarray, block: np.ndarray):
    """What B agents at `pos` (B, 2) believe of the whole grid: (free, vacancy, unknown), (B, H, W).
    Vacancies are the labeled cells of their window with pheromone; free are the unlabeled
    cells anywhere and those vacancies, less the occupied cells of the 3x3 block. A labeled
    cell beyond the window, whose state the agent does not know, is `unknown`."""
    h, w = labeled.shape
    side = window.shape[-1]
    radius = side // 2
    b = np.arange(len(pos))[:, None, None]
    span = np.arange(side)
    rows, cols = pos[:, 0, None, None] + span[None, :, None], pos[:, 1, None, None] + span[None, None, :]
    seen = np.zeros((len(pos), h + 2 * radius, w + 2 * radius), dtype=bool)
    seen[b, rows, cols] = window > 0
    seen_any = np.zeros_like(seen)
    seen_any[b, rows, cols] = True
    vacancy = seen[:, radius : radius + h, radius : radius + w] & labeled
    free = ~labeled | vacancy
    free = np.broadcast_to(free, vacancy.shape).copy()
    taken = (block != rules.EMPTY).reshape(-1, 3, 3)
    taken[:, 1, 1] = False
    pad = np.pad(free, ((0, 0), (1, 1), (1, 1)))
    pad[
        b, pos[:, 0, None, None] + np.arange(3)[None, :, None], pos[:, 1, None, None] + np.arange(3)[None, None, :]
    ] &= ~taken
    free = pad[:, 1:-1, 1:-1]
    unknown = ~seen_any[:, radius : radius + h, radius : radius + w] & labeled
    return free, vacancy, unknown


class Features:
    """The neighbourhood of every agent of a view, (R, N, ...), computed once per view."""

    def __init__(self, view: View):
        if view.window is None:
            raise ValueError("sirl-w needs the candidate window in the view (View.perceived)")
        labeled, pos, window = view.labeled, view.pos, view.window
        h, w = labeled.shape
        depth = depth_map(labeled)
        four = np.array(_FOUR)
        cells = pos[..., None, :] + four  # (R, N, 4, 2)
        on = (cells[..., 0] >= 0) & (cells[..., 0] < h) & (cells[..., 1] >= 0) & (cells[..., 1] < w)
        cr, cc = np.clip(cells[..., 0], 0, h - 1), np.clip(cells[..., 1], 0, w - 1)
        self.lab4 = on & labeled[cr, cc]
        self.occ4 = view.nbrs
        self.wall4 = ~on
        self.vac4 = self.lab4 & ~self.occ4
        self.depth = depth[pos[..., 0], pos[..., 1]].astype(np.float64)
        self.depth4 = np.where(self.lab4, depth[cr, cc], 0).astype(np.float64)
        self.inside = view.inside
        # path distance of the own cell and the four neighbours (agents outside the shape)
        self.dist = np.full(pos.shape[:2], float(FAR))
        self.dist4 = np.full((*pos.shape[:2], 4), float(FAR))
        self.hope = np.zeros(pos.shape[:2], dtype=bool)
        r, a = np.nonzero(view.alive & ~view.inside)
        if r.size:
            free, vacancy, unknown = _map(labeled, pos[r, a], window[r, a], view.block[r, a])
            d = path_distance(free, vacancy, until=pos[r, a])
            b = np.arange(r.size)
            # no path over cells known to be free: assume the labeled cells beyond the window free
            stuck = (d[b, pos[r, a, 0], pos[r, a, 1]] == FAR) & vacancy.any(axis=(1, 2))
            if stuck.any():
                d[stuck] = path_distance(free[stuck] | unknown[stuck], vacancy[stuck], until=pos[r, a][stuck])
            self.hope[r, a] = stuck
            self.dist[r, a] = d[b, pos[r, a, 0], pos[r, a, 1]]
            pad = np.pad(d, ((0, 0), (1, 1), (1, 1)), constant_values=FAR)
            self.dist4[r, a] = np.stack(
                [pad[b, pos[r, a, 0] + 1 + dr, pos[r, a, 1] + 1 + dc] for dr, dc in _FOUR], axis=-1
            )
        self.corners = view.block[..., _CORNERS] != rules.EMPTY

    def progress4(self) -> np.ndarray:
        """+1 where a step that way shortens the path to a vacancy, -1 where it lengthens it."""
        here, there = self.dist[..., None], self.dist4
        return np.where((here >= FAR) & (there >= FAR), 0.0, np.clip(here - np.minimum(there, here + 1), -1.0, 1.0))

    def deeper4(self) -> np.ndarray:
        """For an agent inside: +1 where the neighbour is a vacancy deeper in the shape than
        its own cell (stepping in carries the vacancy outward), -1 a shallower one."""
        return np.where(self.inside[..., None] & self.vac4, np.clip(self.depth4 - self.depth[..., None], -1, 1), 0.0)

    def array(self, state: np.ndarray) -> np.ndarray:
        reach = self.dist < FAR
        parts = [
            state,
            self.lab4,
            self.vac4,
            self.wall4,
            self.progress4(),
            self.deeper4(),
            (reach & ~self.hope)[..., None],
            (reach & self.hope)[..., None],
            np.where(reach, np.minimum(self.dist, PATH_SCALE) / PATH_SCALE, 1.0)[..., None],
            np.minimum(self.depth, DEPTH_SCALE)[..., None] / DEPTH_SCALE,
            self.corners,
        ]
        return np.concatenate([np.asarray(p, dtype=np.float32) for p in parts], axis=-1)


def features(view: View) -> Features:
    """The view's Features, computed on first use and kept with the view."""
    kept = vars(view).get("_window_features")
    if kept is None:
        kept = vars(view)["_window_features"] = Features(view)
    return kept


def inputs(view: View) -> np.ndarray:
    """The net input of every agent, (R, N, SIZE)."""
    return features(view).array(view.state)


def reward(view: View, pos: np.ndarray, now_in: np.ndarray, cfg: SirlConfig) -> np.ndarray:
    """Each agent's reward for the step from `view` to `pos`: si_weight times its share of
    N * dSI (+1 entering, -1 leaving), plus rho1 / radius (0.5) for each cell the step took
    off its path to a vacancy (outside the shape) or, inside it, for each cell of depth the
    vacancy it filled moved outward; minus move_cost for a move. Both are changes of a
    potential, so a step and its way back earn nothing."""
    f = features(view)
    moved = (pos != view.pos).any(axis=-1)
    step = pos - view.pos
    direction = np.zeros(moved.shape, dtype=np.int64)
    for k, (dr, dc) in enumerate(_FOUR):
        direction = np.where((step[..., 0] == dr) & (step[..., 1] == dc), k, direction)
    take = lambda a: np.take_along_axis(a, direction[..., None], axis=-1)[..., 0]
    scale = cfg.reward.rho1 / view.radius
    outside = np.where(moved & ~view.inside, take(f.progress4()), 0.0)
    inside = np.where(moved & view.inside & now_in, take(f.deeper4()), 0.0)
    share = rules.si_share(view.inside, now_in)
    return scale * (outside + inside) + cfg.reward.si_weight * share - cfg.reward.move_cost * moved
