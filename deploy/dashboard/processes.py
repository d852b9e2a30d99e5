"""The dashboard's process table: `swarmctl ps` (every process answers for itself), with the
PSS and CPU of the processes on this host, joined with the agents' liveliness tokens, so that
a killed agent leaves the table and a new one enters it when its token goes or comes, not at
the next poll. Kept by the feed's bus thread; `token`, `take` and the reads under its lock.
"""

from __future__ import annotations

from deploy.run_swarm import cpu_s, pss_mb
from transport import bus

PSS_EVERY_S = 5.0  # smaps_rollup costs the kernel a walk of every mapping: not every poll


class Processes:
    def __init__(self) -> None:
        self.tokens: dict[int, int] = {}  # agent -> pid, from liveliness
        self.polled: list[dict] = []
        self.silent: set[int] = set()  # agents whose token is up that did not answer the last poll
        self.rows: list[dict] = []
        self.version = 0
        self.cpu: dict[int, tuple[float, float]] = {}  # pid -> (monotonic, cpu seconds)
        self.pss: dict[int, float | None] = {}
        self.seen: dict[tuple[str, int], float] = {}  # (process, pid) -> its last answer
        self.pss_due = 0.0

    def measure(self, polled: list[dict], now: float) -> list[dict]:
        """`polled` with PSS (MB) and CPU (% since the last poll) of this host's processes, and
        the last answer of a process that is silent now."""
        read_pss = now >= self.pss_due
        if read_pss:
            self.pss_due = now + PSS_EVERY_S
        for p in polled:
            pid, local = p["pid"], p["host"] == bus.HOST
            if p["seen"] is not None:
                self.seen[p["process"], pid] = p["seen"]
            p["seen"] = self.seen.get((p["process"], pid))
            if local and (read_pss or pid not in self.pss):
                self.pss[pid] = pss_mb(pid)
            p["pss_mb"] = self.pss.get(pid) if local else None
            p["cpu_pct"] = self.cpu_pct(pid, now) if local else None
        return polled

    def cpu_pct(self, pid: int, now: float) -> float | None:
        used = cpu_s(pid)
        if used is None:
            return None
        t0, used0 = self.cpu.get(pid, (now, used))
        self.cpu[pid] = (now, used)
        return 100 * (used - used0) / (now - t0) if now > t0 else None

    def take(self, polled: list[dict]) -> None:
        self.polled = polled
        self.silent = {p["id"] for p in polled if p["role"] == "agent" and p["state"] == "silent"}
        self.merge()

    def token(self, agent: int, pid: int, appeared: bool) -> None:
        if appeared:
            self.tokens[agent] = pid
        elif self.tokens.get(agent) == pid:
            del self.tokens[agent]
        self.merge()

    def merge(self) -> None:
        """The services as polled, then the agents whose token is up."""
        agents = {(p["id"], p["pid"]): p for p in self.polled if p["role"] == "agent"}
        rows = [p for p in self.polled if p["role"] != "agent"]
        for agent, pid in sorted(self.tokens.items()):
            rows.append(
                agents.get((agent, pid))
                or {"process": f"agent-{agent}", "role": "agent", "id": agent, "pid": pid, "state": "starting"}
            )
        self.rows, self.version = rows, self.version + 1
