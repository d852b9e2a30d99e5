"""Message load of a running swarm: messages and payload bytes per agent per step, by key class.

Every process counts what it sends and receives (transport.wire.Counters) and answers queries on
`load/<process>`; this tap asks all of them, counts agent-steps from the ticks, and prints the
rates of each interval. Observers (names starting with `tap`) are left out of the figures.

  python -m deploy.load --swarm NAME [--connect ENDPOINT] [--interval 2] [--count 0]
"""

from __future__ import annotations

import sys
import time

from pydantic import Field
from rich.console import Console
from rich.table import Table

from transport import bus, wire

OBSERVER = "tap"


def collect(node: bus.Node, timeout: float = 3.0) -> list[wire.Load]:
    """The counters of every process of the swarm that answers."""
    loads = node.get(node.keys.load_all(), wire.Empty(), wire.Load, timeout, own=lambda m: node.keys.load(m.process))
    return [m for m in loads if not m.process.startswith(OBSERVER)]


class Book:
    """The latest counters of every process seen: a process killed during the run keeps the
    figures of its last answer (taken every few seconds) instead of vanishing from the load.
    `agent_steps`: the agent-steps seen when the latest answers were taken."""

    def __init__(self, every_s: float = 5.0):
        self.every_s, self.taken, self.agent_steps = every_s, -float("inf"), 0
        self.latest: dict[str, wire.Load] = {}

    def due(self) -> bool:
        return time.monotonic() - self.taken >= self.every_s

    def update(self, loads: list[wire.Load], agent_steps: int) -> None:
        self.latest.update({m.process: m for m in loads})
        self.taken, self.agent_steps = time.monotonic(), agent_steps

    def all(self) -> list[wire.Load]:
        return list(self.latest.values())


def totals(loads: list[wire.Load]) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for load in loads:
        for cls, row in load.counters.items():
            acc = out.setdefault(cls, [0] * 5)
            for i, x in enumerate(row[:5]):
                acc[i] += x
    return out


def refused(loads: list[wire.Load]) -> list[dict]:
    """Every refusal the processes counted (transport.checks), most frequent first: who
    refused what, from whom, why, how often. A NaN gradient names its agent here."""
    rows = []
    for load in loads:
        for entry, count in load.refused.items():
            cls, sender, why = entry.split("|", 2)
            rows.append({"process": load.process, "class": cls, "sender": sender, "reason": why, "count": count})
    return sorted(rows, key=lambda r: (-r["count"], r["process"], r["class"], r["sender"]))


def difference(now: dict[str, list[int]], before: dict[str, list[int]]) -> dict[str, list[int]]:
    return {cls: [a - b for a, b in zip(row, before.get(cls, [0] * 5))] for cls, row in now.items()}


def per_agent_step(table: dict[str, list[int]], agent_steps: int, processes: int) -> dict:
    """The figures of the report: messages (counted once, at the sender), payload bytes, and
    deliveries (counted at each receiver), per agent per step, by key class and in total."""
    n = max(agent_steps, 1)
    by_class = {
        cls: {
            "messages": row[wire.SENT_MSGS] / n,
            "bytes": row[wire.SENT_BYTES] / n,
            "received_messages": row[wire.RECV_MSGS] / n,
            "received_bytes": row[wire.RECV_BYTES] / n,
            "dropped": row[wire.DROPPED],
        }
        for cls, row in sorted(table.items())
    }
    total = lambda key: sum(v[key] for v in by_class.values())  # noqa: E731
    return {
        "messages_per_agent_step": total("messages"),
        "bytes_per_agent_step": total("bytes"),
        "received_messages_per_agent_step": total("received_messages"),
        "received_bytes_per_agent_step": total("received_bytes"),
        "dropped": total("dropped"),
        "agent_steps": agent_steps,
        "processes": processes,
        "by_key_class": by_class,
    }


def table(load: dict, title: str) -> Table:
    t = Table(title=title)
    for col in ("class", "msgs/agent/step", "bytes/agent/step", "recv msgs", "recv bytes", "dropped"):
        t.add_column(col, justify="right")
    for cls, v in load["by_key_class"].items():
        t.add_row(
            cls,
            f"{v['messages']:.2f}",
            f"{v['bytes']:.0f}",
            f"{v['received_messages']:.2f}",
            f"{v['received_bytes']:.0f}",
            str(v["dropped"]),
        )
    t.add_row(
        "total",
        f"{load['messages_per_agent_step']:.2f}",
        f"{load['bytes_per_agent_step']:.0f}",
        f"{load['received_messages_per_agent_step']:.2f}",
        f"{load['received_bytes_per_agent_step']:.0f}",
        str(load["dropped"]),
        style="bold",
    )
    return t


class LoadConfig(bus.BusConfig):
    interval: float = Field(2.0, gt=0, description="seconds between reports")
    count: int = Field(0, ge=0, description="reports to print (0: until Ctrl-C)")


def tap(cfg: LoadConfig, node: bus.Node) -> None:
    console = Console()
    node.listen(node.keys.tick(), "tick", wire.Tick)
    agent_steps, printed = 0, 0
    before = totals(collect(node))
    mark = time.monotonic()
    while cfg.count == 0 or printed < cfg.count:
        item = node.recv(timeout=max(0.0, mark + cfg.interval - time.monotonic()))
        if item is not None:
            tick = item[1]
            agent_steps += 0 if tick.done else tick.agents
            continue
        loads = collect(node)
        now = totals(loads)
        console.print(
            table(
                per_agent_step(difference(now, before), agent_steps, len(loads)),
                f"swarm {cfg.swarm}: last {cfg.interval:g} s, {agent_steps} agent-steps",
            )
        )
        before, agent_steps, printed, mark = now, 0, printed + 1, time.monotonic()


def main(argv: list[str] | None = None) -> int:
    cfg = bus.parse_config(LoadConfig, argv, "python -m deploy.load", __doc__.split("\n\n")[0])
    return bus.run_node("tap-load", cfg, lambda node: tap(cfg, node))


if __name__ == "__main__":
    sys.exit(main())
