"""The virtual agent process: virtual_agent.core on a zenoh node."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field

from transport import bus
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
    return bus.run_node(
        "virtual_agent",
        cfg,
        lambda node: bus.drive(node, VirtualAgentCore(node.keys, cfg.method, path, cfg.grad_timeout)),
    )
