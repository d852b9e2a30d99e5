"""The world service: step clock, occupancy, labeled map, move arbitration and SI.

Protocol of step t (docs/distributed.md): the world publishes `tick` t with the cells of all
placed agents (also the result of step t - 1); each agent answers with one `intent` of step
t; when the intents of every agent of the tick that is still alive are in, the world resolves
all moves at once (world.rules.resolve_moves over arrays ordered by agent id), computes SI
and publishes tick t + 1. It never waits on an agent whose liveliness token is gone: that
agent is removed at once, its cell freed and a `left` event published.

Membership: ids 0..N-1 present at the start stand at world.simulator.random_start; any other
agent (added later, or late) is placed at the next tick on the first free cell of a
permutation drawn from (seed, START, id), and acts from that tick.
"""

from __future__ import annotations

import time

import numpy as np
from pydantic import Field

from deploy import bus, wire
from world import rng, rules
from world.config import SirlConfig
from world.shapes import load_shape
from world.simulator import random_start


class World:
    """The world's state machine, free of any transport (tested in-process)."""

    def __init__(self, labeled: np.ndarray, seed: int, agents: int, steps: int):
        self.labeled, self.seed, self.agents, self.steps = labeled, seed, agents, steps
        self.start = random_start(labeled, agents, seed)
        self.pos: dict[int, tuple[int, int]] = {}
        self.waiting: set[int] = set()      # alive agents whose tokens appeared, not yet placed
        self.intents: dict[int, wire.Intent] = {}
        self.expected: set[int] = set()     # agents of the current tick still to answer
        self.t = -1                          # no tick published yet
        self.si: list[float] = []
        self.moves: list[int] = []

    @property
    def running(self) -> bool:
        return 0 <= self.t < self.steps

    def join(self, agent: int) -> None:
        if agent not in self.pos:
            self.waiting.add(agent)

    def leave(self, agent: int) -> wire.Event | None:
        """Forget an agent whose token disappeared; the `left` event if it held a cell."""
        self.waiting.discard(agent)
        self.expected.discard(agent)
        self.intents.pop(agent, None)
        cell = self.pos.pop(agent, None)
        if cell is None:
            return None
        return wire.Event(kind="left", id=agent, step=max(self.t, 0), row=cell[0], col=cell[1])

    def ready_to_start(self) -> bool:
        return set(range(self.agents)) <= self.waiting

    def _place(self) -> list[wire.Event]:
        """Give every waiting agent a cell: its random_start cell at step 0, else the first
        free cell of its own permutation."""
        events = []
        taken = set(self.pos.values())
        for agent in sorted(self.waiting):
            if self.t == 0 and agent < self.agents:
                cell = tuple(int(x) for x in self.start[agent])
            else:
                order = np.random.default_rng([self.seed, rng.START, agent]).permutation(self.labeled.size)
                free = next(int(c) for c in order if divmod(int(c), self.labeled.shape[1]) not in taken)
                cell = divmod(free, self.labeled.shape[1])
            taken.add(cell)
            self.pos[agent] = cell
            events.append(wire.Event(kind="joined", id=agent, step=self.t, row=cell[0], col=cell[1]))
        self.waiting.clear()
        return events

    def next_tick(self) -> tuple[wire.Tick, list[wire.Event]]:
        """Advance the clock, place joiners, and the tick that starts the new step."""
        self.t += 1
        events = self._place() if self.t < self.steps else []
        ids = np.array(sorted(self.pos), dtype=np.int64)
        pos = np.array([self.pos[i] for i in ids], dtype=np.int64).reshape(-1, 2)
        self.expected = set(self.pos) if self.running else set()
        self.intents = {}
        tick = wire.Tick(step=self.t, ids=wire.array_bytes(ids, wire.IDS), pos=wire.array_bytes(pos, wire.POS),
                         si=self.si[-1] if self.si else None, moves=self.moves[-1] if self.moves else 0,
                         done=not self.running)
        return tick, events

    def intent(self, msg: wire.Intent) -> None:
        if msg.step == self.t and msg.id in self.expected:
            self.intents[msg.id] = msg

    def step_complete(self) -> bool:
        return self.running and self.expected <= set(self.intents)

    def resolve(self) -> None:
        """All moves of the step at once, then SI."""
        ids = np.array(sorted(self.pos), dtype=np.int64)
        n = len(ids)
        pos = np.array([self.pos[i] for i in ids], dtype=np.int64).reshape(1, n, 2)
        action = np.array([[self.intents[i].action for i in ids]], dtype=np.int64)
        priority = np.array([[self.intents[i].priority for i in ids]], dtype=np.float64)
        alive = np.ones((1, n), dtype=bool)
        occ = rules.occupancy(pos, alive, self.labeled.shape)
        new_pos, moved = rules.resolve_moves(pos, action, priority, ids, occ, alive)
        self.pos = {int(i): (int(r), int(c)) for i, (r, c) in zip(ids, new_pos[0])}
        self.moves.append(int(moved.sum()))
        self.si.append(float(rules.similarity(self.labeled, new_pos, alive)[0]))


class SwarmSpec(bus.BusConfig):
    """What defines a swarm run: the world takes it, and run_swarm.py passes it on."""

    shape: str = Field("4", description="4 | mnist:<index> | png:PATH | txt:PATH (world.shapes)")
    mnist_dir: str | None = Field(None, description="directory of the t10k IDX files")
    seed: int = Field(0, ge=0, description="run seed")
    steps: int = Field(400, ge=1, description="steps to run")
    agents: int | None = Field(None, ge=1, description="initial swarm size (default: the shape's cells)")
    config: str | None = Field(None, description="JSON file overriding world.config.SirlConfig")


class WorldConfig(SwarmSpec):
    start_timeout: float = Field(120.0, gt=0, description="seconds to wait for the initial agents")


def serve(cfg: WorldConfig, node: bus.Node) -> None:
    shape = load_shape(cfg.shape, cfg.mnist_dir)
    sirl = SirlConfig.load(cfg.config) if cfg.config else SirlConfig()
    world = World(shape.labeled, cfg.seed, cfg.agents or shape.agents, cfg.steps)
    keys = node.keys
    info = wire.Info(shape=shape.name, rows=shape.grid[0], cols=shape.grid[1],
                     labeled=np.packbits(shape.labeled).tobytes(), seed=cfg.seed, agents=world.agents,
                     steps=cfg.steps, config=sirl.model_dump())
    node.serve(keys.info(), "info", wire.Empty)
    node.listen(keys.intent(), "intent", wire.Intent)
    node.watch(keys.alive_agents(), "alive")
    token = node.token(keys.alive_service("world"))
    deadline = time.monotonic() + cfg.start_timeout

    def publish_tick() -> None:
        tick, events = world.next_tick()
        for ev in events:
            node.put(keys.event(ev.kind), ev)
        node.put(keys.tick(), tick)

    try:
        while True:
            if world.t < 0 and (world.ready_to_start() or time.monotonic() > deadline):
                publish_tick()
            item = node.recv(timeout=0.2)
            if item is None:
                continue
            tag, msg = item
            if tag == "info":
                node.reply(msg[0], keys.info(), info)
            elif tag == "alive":
                appeared, key = msg
                who = keys.agent_of_token(key)
                if who is None:
                    continue
                if appeared:
                    world.join(who[0])
                else:
                    ev = world.leave(who[0])
                    if ev is not None:
                        node.put(keys.event(ev.kind), ev)
            elif tag == "intent":
                world.intent(msg)
            if world.step_complete():
                world.resolve()
                publish_tick()
    finally:
        token.undeclare()


def main(argv: list[str] | None = None) -> int:
    cfg = bus.parse_config(WorldConfig, argv, "python -m world", __doc__.split("\n\n")[0])
    return bus.run_node("world", cfg, lambda node: serve(cfg, node))
