"""What an agent knows at the start of a step, from what it senses: the one rule both backends
apply (docs/design.md §2). `View.perceived` builds it from what the agents sense (their cells,
3x3 blocks and candidate windows); `sense` calls it with the whole world (the in-process
backend), an agent process with its own block and window, R = N = 1.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from step import attractor as attr
from step import medium, rng, rules
from step.config import Neighbourhood, SirlConfig
from step.grid import window_offsets, windows
from step.state import local_state


def random_start(labeled: np.ndarray, agents: int, seed: int) -> np.ndarray:
    """(agents, 2) distinct cells drawn uniformly over the whole grid from the run seed."""
    cells = np.random.default_rng([seed, rng.START]).permutation(labeled.size)[:agents]
    return np.stack(np.unravel_index(cells, labeled.shape), axis=-1).astype(np.int64)


@dataclass
class View:
    """What the agents of every run know at the start of a step (and, for central
    baselines, the whole world: occ and pheromone are None in an agent process's view).
    Build it with `View.perceived`."""

    step: int
    seeds: np.ndarray  # (R,)
    ids: np.ndarray  # (N,)
    pos: np.ndarray  # (R, N, 2)
    alive: np.ndarray  # (R, N)
    occ: np.ndarray | None  # (R, H, W) agent index or EMPTY
    block: np.ndarray  # (R, N, 9) agent index in each 3x3 block (rules.around)
    labeled: np.ndarray  # (H, W)
    pheromone: np.ndarray | None  # (R, H, W)
    attractor: np.ndarray  # (R, N, 2) absolute cell, valid where has_attractor
    has_attractor: np.ndarray
    nbrs: np.ndarray  # (R, N, 4)
    inside: np.ndarray  # (R, N) standing in the labeled area
    state: np.ndarray  # (R, N, 7) float32
    radius: int
    window: np.ndarray | None = None  # (R, N, side, side) candidate pheromone, as sensed
    taken: np.ndarray | None = None  # (R, N, side, side) bool: the window's cells that hold an agent

    @classmethod
    def perceived(
        cls,
        *,
        step: int,
        seeds,
        ids,
        pos,
        block,
        window,
        labeled,
        cfg: SirlConfig,
        alive=None,
        occupied=None,
        taken=None,
        occ=None,
        pheromone=None,
    ) -> View:
        """The view of agents that sense `block` (R, N, 9, rules.around) and `window`
        (R, N, side, side, candidate pheromone) at `pos` (R, N, 2) on the map `labeled`:
        their labeled bit, then `perceive`. `occupied` (R, H, W) bool, the cells that hold
        an agent in this step's positions (an agent process has them from the tick), gives
        `taken`, each agent's window of it (cells off the grid read False; the agent's own
        cell True); only `sirl-w` reads it. An agent process, which has its window's occupancy
        from its tick, gives `taken` instead. `alive` defaults to every agent; `occ` and
        `pheromone`, the whole world, only the in-process backend has."""
        alive = np.ones(np.shape(pos)[:2], dtype=bool) if alive is None else alive
        if taken is None and occupied is not None:
            taken = windows(occupied, pos, cfg.sensing.radius, fill=False)
        inside = rules.on_labeled(labeled, pos)
        target, has, nbrs, state = perceive(step, seeds, ids, pos, alive, block, inside, window, cfg)
        return cls(
            step=step,
            seeds=seeds,
            ids=ids,
            pos=pos,
            alive=alive,
            occ=occ,
            block=block,
            labeled=labeled,
            pheromone=pheromone,
            attractor=target,
            has_attractor=has,
            nbrs=nbrs,
            inside=inside,
            state=state,
            radius=cfg.sensing.radius,
            window=window,
            taken=taken,
        )

    def uniform(self, stream: int) -> np.ndarray:
        """(R, N): every agent's draw of `stream` this step, from (run seed, id, step)."""
        return rng.per_agent(self.seeds, self.ids, self.step, stream)


class Policy(Protocol):
    """Anything that maps a view to (priority, action), both (R, N)."""

    neighbourhood: Neighbourhood

    def decide(self, view: View) -> tuple[np.ndarray, np.ndarray]: ...


def perceive(step: int, seeds, ids, pos, alive, block, inside, window, cfg: SirlConfig):
    """From what an agent senses to what it knows: its attractor (eq. 1, drawn from
    (seed, id, step)), neighbour bits and 7-number state, as (attractor, has_attractor,
    nbrs, state). Batched (R, N); `View.perceived` wraps it in a View.

    block: (R, N, 9) rules.around; window: (R, N, side, side) candidate pheromone.
    """
    radius = cfg.sensing.radius
    u = rng.per_agent(seeds, ids, step, rng.ATTRACTOR)
    pick = attr.choose(window, u, cfg.sensing)
    has = (pick != attr.NONE) & alive
    rel = np.where(has[..., None], window_offsets(radius)[np.maximum(pick, 0)], 0)
    nbrs = rules.neighbours(block)
    return pos + rel, has, nbrs, local_state(nbrs, rel, inside, cfg.net.offset_scale)


def sense(step, seeds, ids, pos, alive, occ, labeled, pheromone, cfg: SirlConfig) -> View:
    """Every alive agent's view of this step, from the whole world (in-process backend)."""
    occupied = occ != rules.EMPTY
    window = windows(medium.candidates(pheromone, occupied), pos, cfg.sensing.radius)
    return View.perceived(
        step=step,
        seeds=seeds,
        ids=ids,
        pos=pos,
        block=rules.around(occ, pos),
        window=window,
        labeled=labeled,
        cfg=cfg,
        alive=alive,
        occupied=occupied,
        occ=occ,
        pheromone=pheromone,
    )
