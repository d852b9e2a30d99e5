"""One swarm member as its own process: agent.core on a zenoh node."""

from __future__ import annotations

import os

from pydantic import Field

from agent.core import COORD_TIMEOUT_S, SENSE_TIMEOUT_S, AgentCore
from sim import methods
from sim.methods import MethodError
from step.config import NetConfig
from transport import bus, cli, credentials, wire

PROG, DOC = "python -m agent", "One agent of a swarm."


class AgentConfig(bus.BusConfig):
    id: int = Field(
        ge=0, le=wire.MAX_ID, description="agent id: never reused within a swarm (drives draws and tie-breaks)"
    )
    method: str = Field("dc", description="policy, by sim.methods.make_agent_policy")
    coord_timeout: float = Field(COORD_TIMEOUT_S, gt=0, description="seconds to wait for a silent neighbour's priority")
    sense_timeout: float = Field(SENSE_TIMEOUT_S, gt=0, description="seconds to wait for the pheromone server")


def main(argv: list[str] | None = None) -> int:
    cfg = bus.parse_config(AgentConfig, argv, PROG, DOC)
    try:  # an unknown method, or one no single agent can run, is refused before the agent joins
        method = methods.get(cfg.method)
        if not method.one_agent:
            method.agent_policy(NetConfig())  # raises, naming why
    except MethodError as exc:
        cli.fail(str(exc))
    return run(cfg)


def warm() -> None:
    """Build, once in the launcher's forkserver, what every agent process otherwise builds for
    itself as it joins, before any session is open: OpenSSL's state (credentials.warm), its
    command line's parser and a learned policy's nets (learning.forward, in numpy). Each child
    forked after it shares these pages instead of faulting in its own (docs/scaling.md)."""
    credentials.warm()
    bus.parse_config(AgentConfig, ["--id", "0"], PROG, DOC)
    next(m for m in methods.METHODS if m.learned and m.one_agent).agent_policy(NetConfig())


def run(cfg: AgentConfig) -> int:
    def body(node: bus.Node) -> None:
        bus.drive(node, AgentCore(cfg.id, cfg.method, os.getpid(), node.keys, cfg.coord_timeout, cfg.sense_timeout))

    return bus.run_node(f"agent-{cfg.id}", cfg, body)
