"""What an agent of `sirl-w` reads from its neighbourhood (docs/learning.md, "SIRL-W"), and
its reward.

Everything comes from the fields an agent process has (step.view.View.perceived): its cell,
its 3x3 block of neighbours, the occupancy of its window of radius 12 (`View.taken`: which
cells hold an agent; an agent process has every position from the tick) and the labeled
map. It never reads View.occ or View.pheromone (None in an agent process). A labeled cell of
the window that holds no agent is a *vacancy*; an unlabeled one that holds an agent, an
agent *waiting* outside the shape.

Two fields give the agent a direction:
  - outside the shape, the path distance D from a cell to a vacancy, walking over the cells
    it believes free (the empty unlabeled cells and vacancies of the window, the unlabeled
    cells beyond it), within the radius of the vacancies (in sight of them all the way).
    The vacancies aimed at are those no other waiting agent of the window is nearer to
    (Manhattan), the nearest of all where there are none; with no such path, a path through
    the waiting agents (they move), then one assuming the labeled cells beyond the window
    free; an agent that sees no vacancy walks to the *lookout*, the cells outside the shape
    from which the window holds the whole shape;
  - inside the shape, next to a vacancy: a potential of each cell, the same for every agent
    next to it (`_sink`): the Manhattan distance to the nearest agent waiting outside within
    radius - 1 of the cell, else 2 * radius plus the cell's depth (path distance through
    labeled cells to the unlabeled region that reaches the border). An agent that steps into
    a vacancy of higher potential than its own cell carries that vacancy one cell down toward
    the waiting agents, or outward where none is near.

The reward pays the change of these potentials, and a move that gains nothing costs more
(`gain`), so a step there and back costs more than its two moves.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from step import rules
from step.config import SirlConfig
from step.grid import windows
from step.view import View

FAR = 255  # path distance of a cell from which no goal can be reached
DEPTH_SCALE = 4.0  # depth of the own cell, in the input, over this many cells
PATH_SCALE = 12.0  # path distance of the own cell, in the input, over this many cells
LOSS = 0.5  # what a move that gains no cell of potential costs beyond the move cost, in cells (`gain`)
CROWD_SCALE = 12.0  # vacancies and agents waiting outside in the window, in the input, over this many
_FOUR = [(-1, 0), (0, 1), (1, 0), (0, -1)]  # Up, Right, Down, Left (step.rules)
_CORNERS = [0, 2, 6, 8]  # diagonal cells of the 3x3 block
SIZE = 7 + 5 * 4 + 6 + 4 + 2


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


def _map(labeled: np.ndarray, pos: np.ndarray, taken: np.ndarray):
    """What B agents at `pos` (B, 2) believe of the whole grid, from their window's occupancy
    `taken` (B, side, side): (free, passable, vacancy, unknown, waiting), each (B, H, W).
    Vacancies are the labeled cells of the window that hold no agent. `free` are the cells
    of the window that hold no agent and are unlabeled or vacant, and the unlabeled cells
    beyond it; `passable` ignores the agents on unlabeled cells (they move). A labeled cell
    beyond the window, whose state the agent does not know, is `unknown`. `waiting` are the
    unlabeled cells of the window that hold an agent (other than the agent itself)."""
    h, w = labeled.shape
    side = taken.shape[-1]
    radius = side // 2
    b = np.arange(len(pos))[:, None, None]
    span = np.arange(side)
    rows, cols = pos[:, 0, None, None] + span[None, :, None], pos[:, 1, None, None] + span[None, None, :]
    held = np.zeros((len(pos), h + 2 * radius, w + 2 * radius), dtype=bool)
    held[b, rows, cols] = taken
    seen = np.zeros_like(held)
    seen[b, rows, cols] = True
    held = held[:, radius : radius + h, radius : radius + w]
    seen = seen[:, radius : radius + h, radius : radius + w]
    held[np.arange(len(pos)), pos[:, 0], pos[:, 1]] = False  # its own cell
    vacancy = seen & labeled & ~held
    passable = ~labeled | vacancy
    free = passable & ~held
    unknown = ~seen & labeled
    waiting = held & ~labeled
    return free, passable, vacancy, unknown, waiting


class Features:
    """The neighbourhood of every agent of a view, (R, N, ...), computed once per view."""

    def __init__(self, view: View):
        if view.taken is None:
            raise ValueError("sirl-w needs the occupancy of the window in the view (View.perceived, occupied=)")
        labeled, pos, taken = view.labeled, view.pos, view.taken
        h, w = labeled.shape
        radius = taken.shape[-1] // 2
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
        self.inside = view.inside
        # the crowd of the window: vacancies and agents waiting outside the shape
        inner = taken.copy()
        inner[..., radius, radius] = False
        win_lab = _window_labels(labeled, pos, radius)
        self.vacancies = (win_lab & ~taken).sum(axis=(-2, -1)).astype(np.float64)
        self.waiting = (~win_lab & inner).sum(axis=(-2, -1)).astype(np.float64)
        # outside the shape: path distance of the own cell and the four neighbours to a vacancy
        self.dist = np.full(pos.shape[:2], float(FAR))
        self.dist4 = np.full((*pos.shape[:2], 4), float(FAR))
        self.claim = np.zeros(pos.shape[:2], dtype=bool)  # a vacancy it is the nearest waiting agent to
        self.kind = np.zeros(
            pos.shape[:2], dtype=np.int64
        )  # 0 none, 1 a free path, 2 through agents, 3 hoped, 4 to the lookout
        r, a = np.nonzero(view.alive & ~view.inside)
        if r.size:
            free, passable, vacancy, unknown, waiting = _map(labeled, pos[r, a], taken[r, a])
            at = pos[r, a]
            b = np.arange(r.size)
            # the vacancies no other agent waiting in the window is nearer to (Manhattan)
            theirs = _taxicab(~waiting)
            mine = np.abs(np.arange(h)[None, :, None] - at[:, 0, None, None]) + np.abs(
                np.arange(w)[None, None, :] - at[:, 1, None, None]
            )
            claimed = vacancy & (mine <= theirs)
            self.claim[r, a] = claimed.any(axis=(1, 2))
            target = np.where(self.claim[r, a][:, None, None], claimed, vacancy)
            side = (1, 2 * radius + 1, 2 * radius + 1)
            from scipy import ndimage  # here, not at the top: every agent imports this module, only sirl-w's use it

            # paths to vacancies keep within the radius of the vacancies (in sight of them all the
            # way: a detour out of sight would be given up half way)
            near = ndimage.maximum_filter(target, size=side, mode="constant")
            d = path_distance(free & near, target, until=at)
            kind = np.where(d[b, at[:, 0], at[:, 1]] < FAR, 1, 0)
            everywhere = ndimage.maximum_filter(vacancy, size=side, mode="constant")
            lookout = np.broadcast_to(_lookout(labeled, radius), free.shape)
            always = np.ones(len(at), dtype=bool)
            # no path to the vacancies it is the nearest to: one to any vacancy, round the agents
            # of the window, then through them (they move), then assuming the labeled cells
            # beyond the window free; else to where it would see the whole shape
            for k, walk, goal in (
                (1, free & everywhere, vacancy),
                (2, passable & everywhere, vacancy),
                (3, (passable | unknown) & everywhere, vacancy),
                (4, free, lookout),
                (4, passable, lookout),
            ):
                stuck = (kind == 0) & always
                if stuck.any():
                    d[stuck] = path_distance(walk[stuck], goal[stuck], until=at[stuck])
                    kind[stuck] = np.where(d[stuck, at[stuck, 0], at[stuck, 1]] < FAR, k, 0)
            self.kind[r, a] = kind
            self.dist[r, a] = d[b, at[:, 0], at[:, 1]]
            pad = np.pad(d, ((0, 0), (1, 1), (1, 1)), constant_values=FAR)
            self.dist4[r, a] = np.stack([pad[b, at[:, 0] + 1 + dr, at[:, 1] + 1 + dc] for dr, dc in _FOUR], axis=-1)
        # inside, next to a vacancy: the potential of the own cell and the four neighbours
        self.sink = np.full(pos.shape[:2], float(FAR))
        self.sink4 = np.full((*pos.shape[:2], 4), float(FAR))
        r, a = np.nonzero(view.alive & view.inside & self.vac4.any(axis=-1))
        if r.size:
            five = _sink(taken[r, a] & ~win_lab[r, a], depth, pos[r, a], radius)
            self.sink[r, a], self.sink4[r, a] = five[:, 0], five[:, 1:]
        self.corners = view.block[..., _CORNERS] != rules.EMPTY

    def guided(self) -> np.ndarray:
        """(R, N) the agents outside the shape that have a path to follow (to a vacancy or to
        the lookout); the others explore at random (learning.learned.LearnedPolicy)."""
        return ~self.inside & (self.kind > 0)

    def progress4(self) -> np.ndarray:
        """+1 where a step that way shortens the path to a vacancy, -1 where it lengthens it."""
        here, there = self.dist[..., None], self.dist4
        return np.where((here >= FAR) & (there >= FAR), 0.0, np.clip(here - np.minimum(there, here + 1), -1.0, 1.0))

    def deeper4(self) -> np.ndarray:
        """For an agent inside: +1 where the neighbour is a vacancy of higher potential
        (`_sink`) than its own cell, so that a step in carries the vacancy down toward the
        agents waiting outside (or, where none is near, outward), -1 where it carries it up.
        The potential of a cell is the same whichever neighbour reads it, so a vacancy cannot
        be passed back and forth while the agents outside stay put."""
        up = np.clip(self.sink4 - self.sink[..., None], -1, 1)
        return np.where(self.inside[..., None] & self.vac4, up, 0.0)

    def array(self, state: np.ndarray) -> np.ndarray:
        reach = self.dist < FAR
        parts = [
            state,
            self.lab4,
            self.vac4,
            self.wall4,
            self.progress4(),
            self.deeper4(),
            (self.kind == 1)[..., None],
            (self.kind == 2)[..., None],
            (self.kind == 3)[..., None],
            (self.kind == 4)[..., None],
            np.where(reach, np.minimum(self.dist, PATH_SCALE) / PATH_SCALE, 1.0)[..., None],
            np.minimum(self.depth, DEPTH_SCALE)[..., None] / DEPTH_SCALE,
            self.corners,
            np.minimum(self.vacancies, CROWD_SCALE)[..., None] / CROWD_SCALE,
            np.minimum(self.waiting, CROWD_SCALE)[..., None] / CROWD_SCALE,
        ]
        return np.concatenate([np.asarray(p, dtype=np.float32) for p in parts], axis=-1)


def _sink(waiting: np.ndarray, depth: np.ndarray, pos: np.ndarray, radius: int) -> np.ndarray:
    """(B, 5) the potential of the own cell and its four neighbours (Up, Right, Down, Left) for
    B agents at `pos`, from the agents waiting outside the shape in their windows `waiting`
    (B, side, side): the Manhattan distance from the cell to the nearest of them within
    Chebyshev distance radius - 1 of the cell, and where there is none, 2 * radius plus the
    cell's depth. Counting only those within radius - 1 of the cell (which every neighbour's
    window holds) makes a cell's potential the same for every agent next to it; the window's
    edge would otherwise shift it between neighbours."""
    h, w = depth.shape
    span = np.arange(2 * radius + 1) - radius
    out = np.empty((len(pos), 5))
    for k, (dr, dc) in enumerate([(0, 0), *_FOUR]):
        rr, cc = span[:, None] - dr, span[None, :] - dc
        near = waiting & (np.maximum(np.abs(rr), np.abs(cc)) < radius)
        dist = np.where(near, np.abs(rr) + np.abs(cc), FAR).min(axis=(1, 2)).astype(np.float64)
        r, c = pos[:, 0] + dr, pos[:, 1] + dc
        on = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        deep = np.where(on, depth[np.clip(r, 0, h - 1), np.clip(c, 0, w - 1)], FAR)
        out[:, k] = np.where(dist < FAR, dist, 2 * radius + deep)
    return out


def _taxicab(far: np.ndarray) -> np.ndarray:
    """(B, H, W) Manhattan distance of every cell to the nearest False cell of its row b
    (a large number where a row has none)."""
    if not far.size:
        return np.zeros(far.shape, dtype=np.int64)
    from scipy import ndimage  # (see Features.__init__)

    plane = np.zeros((3, 3, 3), dtype=bool)
    plane[1] = [[0, 1, 0], [1, 1, 1], [0, 1, 0]]
    none = far.all(axis=(1, 2))
    out = ndimage.distance_transform_cdt(far, metric=plane).astype(np.int64)
    out[none] = 4 * FAR
    return out


@lru_cache(maxsize=32)
def _lookout_cells(key: bytes, shape: tuple[int, int], radius: int) -> np.ndarray:
    labeled = np.frombuffer(key, dtype=bool).reshape(shape)
    rows, cols = np.nonzero(labeled)
    r, c = np.arange(shape[0])[:, None], np.arange(shape[1])[None, :]
    # the Chebyshev distance to the farthest corner of the shape's bounding box
    reach = np.maximum(
        np.maximum(np.abs(r - rows.min()), np.abs(r - rows.max())),
        np.maximum(np.abs(c - cols.min()), np.abs(c - cols.max())),
    )
    outer = _outer(labeled)
    out = outer & (reach <= max(radius, reach[outer].min()))
    out.flags.writeable = False
    return out


def _outer(labeled: np.ndarray) -> np.ndarray:
    """The unlabeled cells joined to the grid's border through unlabeled cells."""
    outer = np.zeros(labeled.shape, dtype=bool)
    outer[0], outer[-1], outer[:, 0], outer[:, -1] = ~labeled[0], ~labeled[-1], ~labeled[:, 0], ~labeled[:, -1]
    while True:
        grown = (outer | _spread(outer)) & ~labeled
        if (grown == outer).all():
            return outer
        outer = grown


def _lookout(labeled: np.ndarray, radius: int) -> np.ndarray:
    """(H, W) the cells outside the shape, joined to the border, from which a window of
    `radius` sees the whole shape (its bounding box; those that see the most of it where none
    sees all): where an agent that sees no vacancy goes to look. A static map, cached."""
    labeled = np.ascontiguousarray(labeled, dtype=bool)
    return _lookout_cells(labeled.tobytes(), labeled.shape, radius)


def _window_labels(labeled: np.ndarray, pos: np.ndarray, radius: int) -> np.ndarray:
    """(R, N, side, side) bool: the labeled cells of every agent's window (off the grid False)."""
    return windows(labeled[None], pos.reshape(1, -1, 2), radius, fill=False).reshape(*pos.shape[:2], 2 * radius + 1, -1)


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
    off its path (outside the shape: `progress4`) or, inside it, for each cell the vacancy it
    filled moved toward the agents waiting (`deeper4`); minus move_cost for a move. Both are
    changes of a potential, and a move that gains nothing costs LOSS more and one that loses
    a cell counts twice (`gain`), so a step and its way back cost more than their two moves."""
    f = features(view)
    moved = (pos != view.pos).any(axis=-1)
    step = pos - view.pos
    direction = np.zeros(moved.shape, dtype=np.int64)
    for k, (dr, dc) in enumerate(_FOUR):
        direction = np.where((step[..., 0] == dr) & (step[..., 1] == dc), k, direction)
    take = lambda a: np.take_along_axis(a, direction[..., None], axis=-1)[..., 0]
    scale = cfg.reward.rho1 / view.radius
    outside = np.where(moved & ~view.inside, gain(take(f.progress4())), 0.0)
    inside = np.where(moved & view.inside & now_in, gain(take(f.deeper4())), 0.0)
    share = rules.si_share(view.inside, now_in)
    return scale * (outside + inside) + cfg.reward.si_weight * share - cfg.reward.move_cost * moved


def gain(delta: np.ndarray) -> np.ndarray:
    """What a move's change of potential (+1, 0, -1 cells) is worth, in cells: the cell it
    gains, or, where it gains none, LOSS less twice the cell it loses. Moves that wander
    (an inside agent shifting a vacancy sideways, two agents passing one back and forth) were
    most of sirl-w's moves beyond the Oracle's; a plain potential priced them at the move
    cost alone."""
    return np.where(delta > 0, delta, 2 * delta - LOSS)
