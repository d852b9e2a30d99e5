"""The in-process backend: R independent swarms on one shape, stepped together as arrays.

One step (docs/design.md §2): `sense` builds every agent's view (step.view); a policy returns
priorities and actions; `advance` keeps only the conflict-avoidance winners' moves, resolves
all moves at once, updates the medium and records SI. `step` plays one with a policy, `run`
many. The distributed services apply the same
functions.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from step import medium, rules
from step.config import Neighbourhood, SirlConfig
from step.retarget import Change
from step.shapes import Shape
from step.view import Policy, View, random_start, sense


@dataclass
class Outcome:
    """What a step did, for rewards and counters."""

    acted: np.ndarray
    moved: np.ndarray
    prev_pos: np.ndarray
    pos: np.ndarray
    was_in: np.ndarray
    now_in: np.ndarray
    si: np.ndarray


class Simulator:
    def __init__(
        self, shape: Shape, cfg: SirlConfig, seeds, start: np.ndarray | None = None, pheromone: np.ndarray | None = None
    ):
        """R = len(seeds) runs; `start` (R, N, 2) and `pheromone` (R, H, W) resume recorded
        configurations (training samples), else random starts and the initial map."""
        self.shape, self.cfg = shape, cfg
        self.labeled = shape.labeled
        self.seeds = np.asarray(seeds, dtype=np.uint64).reshape(-1)
        runs, n = len(self.seeds), shape.agents
        if start is None:
            start = np.stack([random_start(self.labeled, n, int(s)) for s in self.seeds])
        self.pos = np.asarray(start, dtype=np.int64).reshape(runs, -1, 2).copy()
        self.ids = np.arange(self.pos.shape[1], dtype=np.int64)
        self.alive = np.ones(self.pos.shape[:2], dtype=bool)
        self.pheromone = (
            medium.initial_map(self.labeled, runs, cfg.medium)
            if pheromone is None
            else np.asarray(pheromone, dtype=np.float64).copy()
        )
        self.t = 0

    @property
    def occ(self) -> np.ndarray:
        return rules.occupancy(self.pos, self.alive, self.labeled.shape)

    def si(self) -> np.ndarray:
        return rules.similarity(self.labeled, self.pos, self.alive)

    def sense(self) -> View:
        return sense(
            self.t, self.seeds, self.ids, self.pos, self.alive, self.occ, self.labeled, self.pheromone, self.cfg
        )

    def advance(self, view: View, priority: np.ndarray, action: np.ndarray, neighbourhood: Neighbourhood) -> Outcome:
        acted = rules.winners(priority, self.ids, view.block, view.alive, neighbourhood)
        action = np.where(acted, action, rules.STOP)
        assert view.occ is not None  # the in-process view has the whole world
        new_pos, moved = rules.resolve_moves(view.pos, action, priority, self.ids, view.occ, view.alive)
        occupied = rules.occupancy(new_pos, self.alive, self.labeled.shape) != rules.EMPTY
        self.pheromone = medium.update(self.pheromone, occupied, self.labeled, self.cfg.medium)
        self.pos, self.t = new_pos, self.t + 1
        now_in = rules.on_labeled(self.labeled, new_pos)
        return Outcome(acted, moved, view.pos, new_pos, view.inside, now_in, self.si())

    def step(self, policy: Policy) -> tuple[View, np.ndarray, np.ndarray, Outcome]:
        """One step with `policy`: sense, decide, advance. The view the step was decided on,
        the priorities and actions, and what the step did."""
        view = self.sense()
        priority, action = policy.decide(view)
        return view, priority, action, self.advance(view, priority, action, policy.neighbourhood)

    def retarget(self, shape: Shape) -> None:
        """From the next step on the target is `shape` (same grid; step.retarget): the labeled
        map is its, and the medium restarts from its initial map (docs/retarget.md)."""
        if shape.labeled.shape != self.labeled.shape:
            raise ValueError(f"shape {shape.name}: a {shape.labeled.shape} grid, the swarm's is {self.labeled.shape}")
        self.shape, self.labeled = shape, shape.labeled
        self.pheromone = medium.initial_map(self.labeled, len(self.seeds), self.cfg.medium)

    def run(self, policy: Policy, steps: int, record: bool = False, then: Sequence[Change] = ()) -> Trajectory:
        """`steps` steps with `policy`; each change of `then` applies from its step on."""
        si = np.zeros((len(self.seeds), steps))
        moves = np.zeros(len(self.seeds), dtype=np.int64)
        frames = [self.pos.copy()] if record else []
        changes = {c.step: c.shape for c in then}
        for t in range(steps):
            if self.t in changes:
                self.retarget(changes[self.t])
            out = self.step(policy)[-1]
            si[:, t] = out.si
            moves += out.moved.sum(axis=-1)
            if record:
                frames.append(self.pos.copy())
        return Trajectory(si, moves, np.stack(frames, axis=1) if record else None)


@dataclass
class Trajectory:
    si: np.ndarray  # (R, T) SI after each step
    moves: np.ndarray  # (R,) successful moves in total
    frames: np.ndarray | None  # (R, T + 1, N, 2) positions, when recorded

    def steps_to(self, level: float) -> list[int | None]:
        """First step (1-based) at which SI reached `level`, per run; None if never."""
        hit = self.si >= level - 1e-12
        return [int(np.argmax(h)) + 1 if h.any() else None for h in hit]
