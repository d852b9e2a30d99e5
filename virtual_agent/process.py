"""The virtual agent process: virtual_agent.core on a zenoh node."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field

from learning import checkpoint
from learning.learned import VARIANTS
from sim import methods
from sim.methods import MethodError
from transport import bus, cli
from virtual_agent.core import GRAD_TIMEOUT_S, VirtualAgentCore


class VirtualAgentConfig(bus.BusConfig):
    checkpoint: str | None = Field(None, description="checkpoint file: loaded at start if present, written on update")
    method: str = Field("sirl", description="the learned method whose nets are served")
    grad_timeout: float = Field(
        GRAD_TIMEOUT_S, gt=0, description="training: seconds a step waits for its gradients before its update"
    )


def main(argv: list[str] | None = None) -> int:
    cfg = bus.parse_config(VirtualAgentConfig, argv, "python -m virtual_agent", __doc__.split("\n\n")[0])
    path = Path(cfg.checkpoint) if cfg.checkpoint else None
    try:  # refused before it joins the swarm (whether its nets fit the swarm's config, the world's info tells)
        methods.get(cfg.method)
        if path is not None and path.exists():
            checkpoint.restore(path, cfg.method if cfg.method in VARIANTS else None)
    except (MethodError, checkpoint.CheckpointError) as exc:
        cli.fail(str(exc))
    return bus.run_node(
        "virtual_agent",
        cfg,
        lambda node: bus.drive(node, VirtualAgentCore(node.keys, cfg.method, path, cfg.grad_timeout)),
    )
