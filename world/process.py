"""The world process: world.core on a zenoh node. It loads the shape, config and (training)
the sample set, and serves the swarm's description (`info`) to every process that joins.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from learning.learned import VARIANTS
from learning.training import sessions
from sim import samples as sample_set
from step.config import SirlConfig
from step.shapes import load_shape
from transport import bus, wire
from world.core import DEADLINE_S, Plan, World, WorldCore


class SwarmSpec(bus.BusConfig):
    """What defines a swarm run: the world takes it, and run_swarm.py passes it on."""

    shape: str = Field("4", description="4 | mnist:<index> | png:PATH | txt:PATH (step.shapes)")
    mnist_dir: str | None = Field(None, description="directory of the t10k IDX files")
    seed: int = Field(0, ge=0, description="run seed")
    steps: int = Field(400, ge=1, description="steps to run")
    agents: int | None = Field(None, ge=1, description="initial swarm size (default: the shape's cells)")
    config: str | None = Field(None, description="JSON file overriding step.config.SirlConfig")


class WorldConfig(SwarmSpec):
    start_timeout: float = Field(120.0, gt=0, description="seconds to wait for the initial agents")
    step_deadline: float = Field(
        DEADLINE_S, gt=0, description="seconds an agent has for its intent; later it stays put that step"
    )
    evict_after: int = Field(3, ge=1, description="deadlines missed running after which an agent is removed")
    train: str | None = Field(None, description="train this learned method (Algorithm 1) instead of a formation run")
    rounds: int = Field(1, ge=1, description="with --train: rounds of Algorithm 1")
    samples: str | None = Field(None, description="with --train: the sample set (deploy.samples) of this shape")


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


def make_core(cfg: WorldConfig, keys: wire.Keys) -> WorldCore:
    shape = load_shape(cfg.shape, cfg.mnist_dir)
    sirl = SirlConfig.load(cfg.config)
    agents = cfg.agents or shape.agents
    plan = load_plan(cfg, sirl, shape.labeled, agents) if cfg.train else None
    world = World(shape.labeled, cfg.seed, agents, cfg.steps, plan, cfg.evict_after)
    info = wire.Info.of(shape, cfg.seed, agents, cfg.steps, sirl)
    return WorldCore(world, info, keys, cfg.start_timeout, cfg.step_deadline)


def main(argv: list[str] | None = None) -> int:
    cfg = bus.parse_config(WorldConfig, argv, "python -m world", __doc__.split("\n\n")[0])
    return bus.run_node("world", cfg, lambda node: bus.drive(node, make_core(cfg, node.keys)))
