"""The world process: world.core on a zenoh node. It loads the shape, config and (training)
the sample set, and serves the swarm's description (`info`) to every process that joins.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydantic import Field

from learning.learned import VARIANTS
from learning.schedule import sessions
from sim import samples as sample_set
from step import retarget, rng
from step.config import STEPS_MAX, ConfigError, SirlConfig
from step.shapes import Shape, ShapeError, load_shape
from transport import bus, cli, wire
from world.core import DEADLINE_S, Plan, World, WorldCore


class SwarmSpec(bus.BusConfig):
    """What defines a swarm run: the world takes it, and run_swarm.py passes it on."""

    shape: str = Field("4", description="4 | mnist:<index> | png:PATH | txt:PATH, [@K] [+RxC] (step.shapes)")
    mnist_dir: str | None = Field(None, description="directory of the t10k IDX files")
    seed: int = Field(0, ge=0, le=rng.SEED_MAX, description="run seed")
    steps: int | None = Field(None, ge=1, le=STEPS_MAX, description="steps to run (default: the config's steps, 400)")
    agents: int | None = Field(None, ge=1, description="initial swarm size (default: the shape's cells)")
    config: str | None = Field(None, description="JSON file overriding step.config.SirlConfig")
    then: list[str] = Field(
        [],
        description="changes of target, SHAPE@STEP[,SHAPE@STEP...], repeatable: the shape from that step on (same grid)",
    )
    start_timeout: float = Field(
        120.0, gt=0, description="seconds to wait for the initial agents; then the run starts with whoever joined"
    )
    step_deadline: float = Field(
        DEADLINE_S,
        gt=0,
        description="seconds an agent has for its intent; later it stays put that step (raise it for a slow network)",
    )
    evict_after: int = Field(3, ge=1, description="deadlines missed running after which an agent is removed")

    def run_steps(self, sirl: SirlConfig) -> int:
        """`--steps`, else the config file's `steps`, as deploy.evaluate takes them: one config
        file gives one run length whichever backend runs it."""
        return sirl.steps if self.steps is None else self.steps


class WorldConfig(SwarmSpec):
    deadline_per_agent: float = Field(
        0.0,
        ge=0,
        description="seconds the step deadline grows by for each agent placed, where that is longer "
        "(deploy.run_swarm paces it to its host's cores)",
    )
    state_dir: str | None = Field(None, description="directory for the saved clock (a --resume goes on from it)")
    resume: bool = Field(
        False, description="take over a running swarm (a restart): start from the cells its members announce"
    )
    train: str | None = Field(None, description="train this learned method (Algorithm 1) instead of a formation run")
    rounds: int = Field(1, ge=1, description="with --train: rounds of Algorithm 1")
    samples: str | None = Field(None, description="with --train: the sample set (deploy.samples) of this shape")


def swarm_size(cfg: SwarmSpec, shape: Shape) -> int:
    """--agents, or the shape's cells; refused unless the grid holds them and a free cell to
    move into (as step.shapes.validate asks of a shape's own swarm)."""
    agents = cfg.agents or shape.agents
    if agents >= shape.labeled.size:
        rows, cols = shape.labeled.shape
        raise ShapeError(
            f"--agents {agents}: the {rows}x{cols} grid of shape {shape.name} has {shape.labeled.size} cells,"
            " and a swarm needs a free one"
        )
    return agents


def load_plan(cfg: WorldConfig, sirl: SirlConfig, labeled: np.ndarray, agents: int) -> Plan:
    """The training plan, refusing a sample set that does not fit the swarm."""
    if cfg.train not in VARIANTS or cfg.samples is None:
        raise ValueError(f"--train {cfg.train}: needs a learned method ({', '.join(VARIANTS)}) and --samples")
    samples = sample_set.load(cfg.samples, sirl)
    if samples.pos.shape[1] != agents or samples.pheromone.shape[1:] != labeled.shape:
        raise ValueError(
            f"sample set {cfg.samples}: {samples.pos.shape[1]} agents on a "
            f"{samples.pheromone.shape[1:]} grid; this swarm has {agents} on {labeled.shape}"
        )
    return Plan(samples, sessions(VARIANTS[cfg.train], cfg.rounds), cfg.seed, sirl.train.t_max)


def state_dir(cfg: WorldConfig) -> Path | None:
    """Where the world keeps its clock and a live change of target (a restart reads them)."""
    return Path(cfg.state_dir) if cfg.state_dir else None


def make_core(cfg: WorldConfig, keys: wire.Keys) -> WorldCore:
    shape = load_shape(cfg.shape, cfg.mnist_dir)
    sirl = SirlConfig.load(cfg.config)
    agents = swarm_size(cfg, shape)
    plan = load_plan(cfg, sirl, shape.labeled, agents) if cfg.train else None
    steps = cfg.run_steps(sirl)
    then = retarget.schedule(shape, cfg.then, steps, cfg.mnist_dir)
    if then and plan is not None:
        raise ValueError("--then: a training run keeps its shape")
    world = World(shape.labeled, cfg.seed, agents, steps, plan, cfg.evict_after, then)
    info = wire.Info.of(shape, cfg.seed, agents, steps, sirl)
    state = state_dir(cfg)
    clock, target = (
        (state / name).read_bytes() if state and (state / name).is_file() else None for name in ("clock", "target")
    )
    return WorldCore(
        world, info, keys, cfg.start_timeout, cfg.step_deadline, cfg.resume, clock, target, cfg.deadline_per_agent
    )


def main(argv: list[str] | None = None) -> int:
    cfg = bus.parse_config(WorldConfig, argv, "python -m world", __doc__.split("\n\n")[0])
    try:  # a bad shape, config or sample set is refused before the process joins the swarm
        core = make_core(cfg, wire.Keys(cfg.swarm))
    except (ShapeError, ConfigError, ValueError) as exc:
        cli.fail(str(exc))
    return bus.run_node("world", cfg, lambda node: bus.drive(node, core, state_dir(cfg)))
