"""The pheromone server: owns the digital pheromone map (the medium) of a swarm.

It reads the shape and config from the world (`info`), starts from medium.initial_map, and on
every tick t >= 1 applies medium.update once with the cells of that tick (the positions after
the moves of step t - 1): deposits, diffusion, decay. It then pushes to every agent of the
tick its candidate window of step t, step.grid.windows(medium.candidates(...)), on
`sense/<id>`: one message per agent and step, where a query and its reply were two. A tick
that carries a pheromone map (the start of a training session) replaces the map instead.
"""

from __future__ import annotations

import numpy as np

from transport import bus, wire
from step import medium
from step import rules
from step.config import SirlConfig
from step.grid import windows


class Medium:
    """The map and the windows of the current step, free of any transport."""

    def __init__(self, labeled: np.ndarray, cfg: SirlConfig):
        self.labeled, self.cfg = labeled, cfg
        self.map = medium.initial_map(labeled, 1, cfg.medium)
        self.step = -1
        self.windows: dict[int, np.ndarray] = {}

    def apply(self, tick: wire.Tick) -> bool:
        """Take the tick of a new step; False for a stale or repeated one."""
        if tick.step <= self.step:
            return False
        ids, pos = tick.arrays()
        if len(pos) and (pos.min() < 0 or (pos >= self.labeled.shape).any()):
            raise ValueError(f"tick {tick.step}: a position lies off the {self.labeled.shape} grid")
        alive = np.ones((1, len(ids)), dtype=bool)
        occupied = rules.occupancy(pos[None], alive, self.labeled.shape) != rules.EMPTY
        restart = tick.pheromone_map(self.labeled.shape)
        if restart is not None:
            self.map = restart
        elif tick.step >= 1:
            self.map = medium.update(self.map, occupied, self.labeled, self.cfg.medium)
        cand = medium.candidates(self.map, occupied)
        win = windows(cand, pos[None], self.cfg.sensing.radius)[0]
        self.windows = {int(i): w for i, w in zip(ids, win)}
        self.step = tick.step
        return True

    def window(self, agent: int) -> wire.Window | None:
        """An agent's window of the current step; None for an agent not in its tick."""
        w = self.windows.get(agent)
        if w is None:
            return None
        return wire.Window(step=self.step, id=agent, side=w.shape[-1], data=wire.array_bytes(w, np.float32))


class PheromoneConfig(bus.BusConfig):
    pass


def serve(node: bus.Node) -> None:
    info = node.fetch_info()
    state = Medium(info.labeled_map(), SirlConfig.model_validate(info.config))
    keys = node.keys
    node.listen(keys.tick(), "tick", wire.Tick)
    token = node.token(keys.alive_service("pheromone_server"))
    try:
        while True:
            _, tick = node.recv()
            try:
                fresh = state.apply(tick)
            except ValueError as exc:
                node.counters.dropped("tick", str(exc))
                continue
            if fresh and not tick.done and not (tick.session and tick.session.phase == "place"):
                for agent in state.windows:
                    node.put(keys.sense(agent), state.window(agent))
    finally:
        token.undeclare()


def main(argv: list[str] | None = None) -> int:
    cfg = bus.parse_config(PheromoneConfig, argv, "python -m pheromone_server", __doc__.split("\n\n")[0])
    return bus.run_node("pheromone_server", cfg, serve)
