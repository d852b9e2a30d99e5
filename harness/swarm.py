"""A whole distributed swarm in one process: the four cores (world, pheromone server, virtual
agent, one agent core per member) on a harness.simbus.SimBus, from a seed, with no zenoh
and no processes. A formation run or a training run (Algorithm 1 over the bus), what
deploy/run_swarm.py starts as processes, with the faults a test chooses.

    run = formation(load_shape("4"), "sirl", seed=0, steps=200)
    run.frames, run.si, run.moves
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agent.core import AgentCore
from harness.simbus import Faults, SimBus
from learning.schedule import sessions
from pheromone_server.core import PheromoneCore
from sim import methods
from sim.samples import Samples
from step.config import SirlConfig
from step.retarget import Change
from step.shapes import Shape
from transport import checks, events, wire
from transport.bus import Core
from virtual_agent.core import VirtualAgentCore
from world.core import DEADLINE_S, Plan, World, WorldCore

START_TIMEOUT_S = 120.0


@dataclass
class Recorder:
    """An observer core: every tick, as the launcher sees them (and refuses them: transport.checks)."""

    keys: wire.Keys
    shape: tuple[int, int]
    ticks: list[wire.Tick] = field(default_factory=list)
    clock: checks.Clock = field(default_factory=checks.Clock)

    def start(self) -> list[events.Effect]:
        return [events.Subscribe(self.keys.tick(), wire.Tick)]

    def handle(self, event: events.Event) -> list[events.Effect]:
        match event:
            case events.Received(_, wire.Tick() as tick):
                if (checks.tick(tick, self.shape) or self.clock.take(tick.step)) is True:
                    self.ticks.append(tick)
        return []

    @property
    def done(self) -> bool:
        return bool(self.ticks) and self.ticks[-1].done

    @property
    def frames(self) -> list[np.ndarray]:
        """Positions (n, 2) by id at every tick."""
        return [t.arrays()[1] for t in self.ticks]

    @property
    def si(self) -> list[float]:
        return [t.si for t in self.ticks if t.si is not None]

    @property
    def moves(self) -> int:
        return sum(t.moves for t in self.ticks)


@dataclass
class Retargeter:
    """An operator core: on the tick of step `at` it asks the world to change the target to
    `shape` (ctl/target, as the launcher does for `swarmctl shape`); `answer` is the reply."""

    keys: wire.Keys
    shape: Shape
    at: int
    answer: wire.Retargeted | None = None
    asked: bool = False

    def start(self) -> list[events.Effect]:
        return [events.Subscribe(self.keys.tick(), wire.Tick)]

    def handle(self, event: events.Event) -> list[events.Effect]:
        match event:
            case events.Received(_, wire.Tick() as tick) if tick.step >= self.at and not self.asked:
                self.asked = True
                return [events.Ask(self.keys.target(), wire.Target.of(self.shape), wire.Retargeted)]
            case events.Answered(_, wire.Retargeted() as answer):
                self.answer = answer
        return []


@dataclass
class Swarm:
    """The bus, the world's state and the recorder of one harness run."""

    bus: SimBus
    tap: Recorder
    method: str
    services: dict[str, Callable[[bool], Core]]  # how each service starts (True: a restart)

    @property
    def world(self) -> World:
        """The state of the world process now running (a restarted one starts anew)."""
        core = self.bus.procs["world"].core
        assert isinstance(core, WorldCore)
        return core.world

    def restart(self, name: str) -> None:
        """Start service `name` anew (after its death), from what it saved."""
        self.bus.kill(name)
        self.bus.add(name, self.services[name](True))

    def add_agent(self, agent: int) -> None:
        self.bus.add(f"agent-{agent}", AgentCore(agent, self.method, 10_000 + agent, self.bus.keys))

    def run(self, timeout: float = 1e6) -> Recorder:
        """Until the world's last tick (or `timeout` virtual seconds)."""
        self.bus.run(lambda: self.tap.done, timeout)
        return self.tap


def build(
    shape: Shape,
    method: str,
    seed: int,
    steps: int,
    cfg: SirlConfig | None = None,
    agents: int | None = None,
    checkpoint: str | Path | None = None,
    plan: Plan | None = None,
    faults: Faults = Faults(),
    bus_seed: int = 0,
    step_deadline: float = DEADLINE_S,
    deadline_per_agent: float = 0.0,
    evict_after: int = 3,
    then: Sequence[Change] = (),
) -> Swarm:
    """A swarm as run_swarm.py starts it: the services, then agents 0..agents-1. A learned
    method's virtual agent serves `checkpoint` (default: the bundled one; a training run
    starts from fresh nets seeded by `seed`); `then`, changes of target on schedule."""
    cfg = cfg or SirlConfig()
    entry = methods.get(method)
    agents = agents or shape.agents
    bus = SimBus(seed=bus_seed, faults=faults)
    info = wire.Info.of(shape, seed, agents, steps, cfg)
    if plan is None and entry.learned:
        checkpoint = checkpoint or entry.checkpoint
    path = Path(checkpoint) if checkpoint else None

    def world(resume: bool) -> WorldCore:
        state = World(shape.labeled, seed, agents, steps, plan, evict_after, then)
        clock, target = bus.saved.get(("world", "clock")), bus.saved.get(("world", "target"))
        return WorldCore(
            state, info, bus.keys, START_TIMEOUT_S, step_deadline, resume, clock, target, deadline_per_agent
        )

    services: dict[str, Callable[[bool], Core]] = {
        "world": world,
        "pheromone_server": lambda _: PheromoneCore(bus.keys, bus.saved.get(("pheromone_server", "medium"))),
        "virtual_agent": lambda _: VirtualAgentCore(bus.keys, entry.name, path),
    }
    for name, make in services.items():
        bus.add(name, make(False))
    tap = Recorder(bus.keys, shape.labeled.shape)
    bus.add("tap", tap)
    swarm = Swarm(bus, tap, entry.name, services)
    for i in range(agents):
        swarm.add_agent(i)
    return swarm


def formation(shape: Shape, method: str, seed: int, steps: int, **kwargs) -> Recorder:
    """One formation run to its end."""
    return build(shape, method, seed, steps, **kwargs).run()


def training(
    shape: Shape,
    method: str,
    samples: Samples,
    rounds: int,
    seed: int,
    cfg: SirlConfig,
    checkpoint: str | Path | None = None,
    **kwargs,
) -> Swarm:
    """Federal training over the simulated bus: `rounds` rounds of Algorithm 1 from fresh nets,
    the virtual agent writing `checkpoint` if given; returns once its last update is made."""
    variant = methods.get(method).variant
    if variant is None:
        raise methods.MethodError(f"--method {method}: has no nets to train")
    plan = Plan(samples, sessions(variant, rounds), seed, cfg.train.t_max)
    swarm = build(shape, method, seed, 1, cfg=cfg, checkpoint=checkpoint, plan=plan, **kwargs)
    swarm.run()
    swarm.bus.run(lambda: False)  # the last gradients, and the update they make
    return swarm
