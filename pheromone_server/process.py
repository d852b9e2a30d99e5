"""The pheromone server process: pheromone_server.core on a zenoh node. With --state-dir it
saves the map after every tick there and, restarted, goes on from it."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field

from pheromone_server.core import PheromoneCore
from transport import bus


class PheromoneConfig(bus.BusConfig):
    state_dir: str | None = Field(None, description="directory for the saved map (a restart goes on from it)")


def main(argv: list[str] | None = None) -> int:
    cfg = bus.parse_config(PheromoneConfig, argv, "python -m pheromone_server", "The pheromone server of a swarm.")
    state = Path(cfg.state_dir) if cfg.state_dir else None
    saved = state / "medium" if state is not None else None
    snapshot = saved.read_bytes() if saved is not None and saved.is_file() else None
    return bus.run_node(
        "pheromone_server", cfg, lambda node: bus.drive(node, PheromoneCore(node.keys, snapshot), state)
    )
