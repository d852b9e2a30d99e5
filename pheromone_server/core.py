"""The pheromone server's core: the digital pheromone map (the medium) of a swarm and the
windows it pushes, free of any I/O (transport.events).

It reads the shape and config from the world (`info`), starts from step.medium.initial_map,
and on every tick t >= 1 applies step.medium.update once with the cells of that tick (the
positions after the moves of step t - 1): deposits, diffusion, decay. It then pushes to every
agent of the tick its candidate window of step t, step.grid.windows(step.medium.candidates(...)),
on `sense/<id>`: one message per agent and step. A tick that carries a pheromone map (the
start of a training session) replaces the map instead; one that carries a labeled map other
than its own (a change of target) restarts it from that shape's initial map.
"""

from __future__ import annotations

import numpy as np

from step import medium, rules
from step.config import SirlConfig
from step.grid import windows
from step.sessions import Phase
from transport import checks, events, wire


class PheromoneMap:
    """The map and the windows of the current step."""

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
        occupied = rules.occupancy(*rules.one_run(pos), self.labeled.shape) != rules.EMPTY
        restart = tick.pheromone_map(self.labeled.shape)
        target = tick.labeled_map(self.labeled.shape)
        if restart is not None:
            self.map = restart
        elif target is not None and not np.array_equal(target, self.labeled):
            self.retarget(target)  # the medium of the new target, as the simulator's retarget
        elif tick.step >= 1:
            self.map = medium.update(self.map, occupied, self.labeled, self.cfg.medium)
        cand = medium.candidates(self.map, occupied)
        win = windows(cand, pos[None], self.cfg.sensing.radius)[0]
        self.windows = {int(i): w for i, w in zip(ids, win)}
        self.step = tick.step
        return True

    def retarget(self, labeled: np.ndarray) -> None:
        """A change of target (docs/retarget.md): the medium restarts from the new shape's
        initial map, instead of the update of this tick (the old shape's traces would be
        attractors outside the new one, and its empty cells must be advertised)."""
        self.labeled = labeled
        self.map = medium.initial_map(labeled, 1, self.cfg.medium)

    def window(self, agent: int) -> wire.Window | None:
        """An agent's window of the current step; None for an agent not in its tick."""
        w = self.windows.get(agent)
        return None if w is None else wire.Window.of(self.step, agent, w)


class PheromoneCore:
    """The pheromone server's side of the protocol: info first, then a window per agent and
    tick. After every tick it saves the map (`snapshot`), so that a restarted server goes on
    from the map of its last tick rather than from the initial one."""

    def __init__(self, keys: wire.Keys, snapshot: bytes | None = None):
        self.keys, self.snapshot = keys, snapshot
        self.map: PheromoneMap | None = None
        self.clock = checks.Clock()

    def start(self) -> list[events.Effect]:
        return [events.Ask(self.keys.info(), wire.Empty(), wire.Info)]

    def handle(self, event: events.Event) -> list[events.Effect]:
        k = self.keys
        match event:
            case events.Answered(_, None):
                return [events.ask_later(k.info())]
            case events.Fired(timer) if timer == k.info():
                return self.start()
            case events.Answered(_, wire.Info() as info) if self.map is None:
                self.map = PheromoneMap(info.labeled_map(), info.sirl_config())
                return [
                    *self._restore(),
                    events.Subscribe(k.tick(), wire.Tick),
                    events.WatchLink(),
                    events.Watch(k.alive_service("world")),
                    events.Token(k.alive_service("pheromone_server")),
                ]
            case events.Presence(_, True) | events.Link(True):  # the world's token came (back), or this
                self.clock.reopen()  # server's own link did: the next tick however far ahead
            case events.Received(_, wire.Tick() as tick) if self.map is not None:
                why = checks.tick(tick, self.map.labeled.shape)
                taken = self.clock.take(tick.step) if why is None else why
                if isinstance(taken, str):
                    return [events.Drop("tick", taken, "world")]
                if not (taken and self.map.apply(tick)):
                    return []
                out: list[events.Effect] = [events.Save("medium", self._snapshot())]
                if not tick.done and not (tick.session and tick.session.phase == Phase.PLACE):
                    windows = (self.map.window(agent) for agent in self.map.windows)
                    out += [events.Put(k.sense(w.id), w) for w in windows if w is not None]
                return out
        return []

    def _snapshot(self) -> bytes:
        assert self.map is not None
        h, w = self.map.labeled.shape
        return wire.encode(wire.MediumSnapshot(step=self.map.step, rows=h, cols=w, data=self.map.map.tobytes()))

    def _restore(self) -> list[events.Effect]:
        """Start from the saved map when there is one that fits this swarm's grid."""
        assert self.map is not None
        if self.snapshot is None:
            return []
        saved = wire.decode(wire.MediumSnapshot, self.snapshot, "medium", wire.Counters("restore"))
        if saved is None or (saved.rows, saved.cols) != self.map.labeled.shape:
            return [events.Drop("medium", "a saved map that does not fit this swarm: starting from the initial one")]
        self.map.map, self.map.step = saved.array(), saved.step
        self.clock = checks.Clock(last=saved.step)
        return []
