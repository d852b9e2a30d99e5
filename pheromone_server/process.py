"""The pheromone server process: pheromone_server.core on a zenoh node."""

from __future__ import annotations

from pheromone_server.core import PheromoneCore
from transport import bus


class PheromoneConfig(bus.BusConfig):
    pass


def main(argv: list[str] | None = None) -> int:
    cfg = bus.parse_config(PheromoneConfig, argv, "python -m pheromone_server", "The pheromone server of a swarm.")
    return bus.run_node("pheromone_server", cfg, lambda node: bus.drive(node, PheromoneCore(node.keys)))
