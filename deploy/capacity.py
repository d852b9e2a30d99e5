"""What a swarm will run at on hosts it was not measured on: the scaling model of
docs/scaling.md, from the costs that one run of benchmarks/swarm_bench.py measured.

N agents over H hosts of C cores each, one router per host (deploy.router), the world and the
pheromone server on one of them:

    step time  T = N·a / (H·C)  +  N·s  +  L  (+ 2 router-to-router hops across hosts)
    steps/s    = 1 / T

- a: an agent-step's CPU on its host: its process, its router's share (the launcher holds the
  router) and the virtual agent's; spread over every core of every host;
- s: the world's and the pheromone server's CPU per agent: one process each, handling every
  agent in turn, so it adds up whatever the hosts;
- L: the latency of a step's chain (tick and window, priorities, intent), taken as the step
  time of a 2-agent swarm on one host: an upper bound, since it includes their work.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

PARALLEL = ("agents", "launcher", "virtual_agent")  # processes whose work spreads over the hosts
SERIAL = ("world", "pheromone_server")  # one process each, every agent in turn
FROM_SERVICES = ("tick", "sense")  # what an agent's router brings it from the world's host
JOINING = ("info", "weights")  # asked once by each agent as it joins (a formation run sends weights only then)


@dataclass(frozen=True)
class Costs:
    """One agent's costs per agent-step, as a run measured them on one host."""

    parallel_s: float  # a
    serial_s: float  # s
    latency_s: float  # L
    pss_mb: float  # an agent process's memory
    router_msgs: float  # through the agent's router, in and out: its puts, its tick and window, what it receives
    router_bytes: float
    remote_bytes: float  # the tick and window the world's host sends an agent on another host

    @classmethod
    def measured(cls, row: dict, latency_s: float) -> Costs:
        """From a swarm_bench row: its CPU by process from step 0 on (the start-up left out),
        its agent-steps, PSS and load by key class."""
        n = row["agent_steps"]
        if n <= 0 or row["cpu_s_stepping"] is None:
            raise ValueError(f"{row['shape']} {row['method']}: a run without agent-steps measures no cost")
        cpu = {k: v or 0.0 for k, v in row["cpu_s_stepping"].items()}
        step = {c: v for c, v in row["by_key_class"].items() if c not in JOINING}
        services = [step[c] for c in FROM_SERVICES if c in step]
        return cls(
            parallel_s=sum(cpu.get(p, 0.0) for p in PARALLEL) / n,
            serial_s=sum(cpu.get(p, 0.0) for p in SERIAL) / n,
            latency_s=latency_s,
            pss_mb=row["agent_pss_mb"] or 0.0,
            router_msgs=sum(v["messages"] + v["received_messages"] for v in step.values())
            + sum(v["received_messages"] for v in services),
            router_bytes=sum(v["bytes"] + v["received_bytes"] for v in step.values())
            + sum(v["received_bytes"] for v in services),
            remote_bytes=sum(v["received_bytes"] for v in services),
        )


@dataclass(frozen=True)
class Projection:
    """The step of `agents` agents over `hosts` hosts of `cores` cores, term by term."""

    agents: int
    hosts: int
    cores: int
    hosts_cpu_s: float  # N·a/(H·C)
    serial_s: float  # N·s
    latency_s: float  # L, and the hops across hosts
    router_msgs_per_step: float  # through one host's router
    router_bytes_per_step: float
    world_host_egress_bytes: float  # per step, ticks and windows to the agents on other hosts

    @property
    def step_s(self) -> float:
        return self.hosts_cpu_s + self.serial_s + self.latency_s

    @property
    def steps_per_s(self) -> float:
        return 1.0 / self.step_s

    @property
    def binds(self) -> str:
        """The largest term: what a faster step needs first."""
        terms = {
            "the hosts' CPU": self.hosts_cpu_s,
            "the world and the pheromone server (serial)": self.serial_s,
            "latency": self.latency_s,
        }
        return max(terms, key=terms.__getitem__)


def project(costs: Costs, agents: int, hosts: int, cores: int, hop_s: float = 0.0) -> Projection:
    """The model at `agents` over `hosts` hosts of `cores` cores; `hop_s` one router-to-router
    hop (a step's chain crosses two when there is more than one host)."""
    if agents < 1 or hosts < 1 or cores < 1:
        raise ValueError(f"agents, hosts and cores must be at least 1, not {agents}, {hosts}, {cores}")
    per_host = agents / hosts
    return Projection(
        agents=agents,
        hosts=hosts,
        cores=cores,
        hosts_cpu_s=agents * costs.parallel_s / (hosts * cores),
        serial_s=agents * costs.serial_s,
        latency_s=costs.latency_s + (2 * hop_s if hosts > 1 else 0.0),
        router_msgs_per_step=per_host * costs.router_msgs,
        router_bytes_per_step=per_host * costs.router_bytes,
        world_host_egress_bytes=agents * (hosts - 1) / hosts * costs.remote_bytes,
    )


def host_capacity(costs: Costs, cores: int, memory_mb: float, steps_per_s: float) -> tuple[int, int]:
    """Agents one host holds: (by memory, by CPU at `steps_per_s`)."""
    by_memory = math.floor(memory_mb / costs.pss_mb) if costs.pss_mb > 0 else 0
    by_cpu = math.floor(cores / (costs.parallel_s * steps_per_s)) if costs.parallel_s > 0 else 0
    return by_memory, by_cpu
