"""The fault table of the distributed runtime: one real swarm per fault (run_swarm.py on
127.0.0.1), the fault injected at a step, and what followed, read from the launcher's progress
lines and its report: time to detect (the fault to the first line of the report's timeline
about it), time to recover (to the first step after the fault that took no longer than the
steps before it), steps lost (steps that took over a second), what the report says, and
whether two agents ever shared a cell.

  .venv/bin/python benchmarks/fault_table.py [--shape 1] [--steps 300] [--at 70] [--faults agent world ...]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
FAULTS = [
    "agent",
    "world",
    "pheromone_server",
    "virtual_agent",
    "virtual_agent_train",
    "launcher",
    "sigstop",
    "world_sigstop",
    "blocked_observer",
]
FROZEN_S = {"sigstop": 20, "world_sigstop": 15}  # both past zenoh's 10 s lease
BLOCKED_TAP = """
import sys, threading, time, zenoh
from transport import bus
session = bus.connect(bus.read_endpoint(sys.argv[1]), 10)
session.declare_subscriber("sirl/" + sys.argv[1] + "/**", lambda sample: time.sleep(3600))  # blocks for good
print("subscribed", flush=True)
threading.Event().wait()
"""


class Run:
    """run_swarm.py with a progress line every step, timestamped as read."""

    def __init__(self, out: Path, shape: str, steps: int, extra: list[str]):
        self.name, self.report = f"f{uuid.uuid4().hex[:6]}", out / "report.json"
        argv = [
            PY,
            str(ROOT / "deploy/run_swarm.py"),
            "--swarm",
            self.name,
            "--shape",
            shape,
            "--steps",
            str(steps),
            "--quiet",
            "--every",
            "1",
            "--record",
            "--report",
            str(self.report),
            *extra,
        ]
        self.proc = subprocess.Popen(
            argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True
        )
        self.steps: list[tuple[float, int]] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            if m := re.match(r"step (\d+)/", line):
                self.steps.append((time.monotonic(), int(m.group(1))))

    def wait_step(self, step: int, timeout: float = 120) -> None:
        deadline = time.monotonic() + timeout
        while not self.steps or self.steps[-1][1] < step:
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"step {step} not reached")
            time.sleep(0.02)

    def ps(self) -> list[dict]:
        out = subprocess.run(
            [PY, "-m", "deploy.swarmctl", "--swarm", self.name, "ps", "--json"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=30,
        )
        return json.loads(out.stdout)

    def pid(self, role: str, agent: int | None = None) -> int:
        return next(p["pid"] for p in self.ps() if p["role"] == role and (agent is None or p.get("id") == agent))

    def session_pids(self) -> list[int]:
        out = []
        for stat in Path("/proc").glob("[0-9]*/stat"):
            try:
                if int(stat.read_text().rsplit(")", 1)[1].split()[3]) == self.proc.pid:
                    out.append(int(stat.parent.name))
            except (OSError, IndexError, ValueError):
                continue
        return out

    def kill_all(self) -> None:
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def slow_steps(steps: list[tuple[float, int]], after: float, limit: float = 1.0) -> tuple[int, float | None]:
    """Steps after `after` that took over `limit` seconds, and when the first normal one came."""
    lost, recovered = 0, None
    for (t0, _), (t1, _) in zip(steps, steps[1:]):
        if t1 < after:
            continue
        if t1 - t0 > limit:
            lost, recovered = lost + 1, None
        elif recovered is None:
            recovered = t1
    return lost, recovered


def blocked_observer(run: Run, started: float) -> dict:
    """A foreign subscriber to every key whose callback blocks for good, until the run ends."""
    tap = subprocess.Popen([PY, "-c", BLOCKED_TAP, run.name], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    code = run.proc.wait(600)
    tap.kill()
    report = json.loads(run.report.read_text())
    lost, recovered = slow_steps(run.steps, started)
    after = [b - a for (a, _), (b, _) in zip(run.steps, run.steps[1:]) if b >= started]
    return {
        "fault": "blocked_observer",
        "exit": code,
        "ended": report.get("ended"),
        "steps_seen": len(report["si"]),
        "steps_lost": lost,
        "recover_s": None if recovered is None else round(recovered - started, 2),
        "slowest_step_s": round(max(after), 2),
    }


def one(fault: str, shape: str, steps: int, at: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        extra = ["--method", "dc"] if fault not in ("virtual_agent", "virtual_agent_train") else ["--method", "sirl"]
        if fault == "virtual_agent_train":
            extra += ["--train", "--rounds", "6", "--out", str(Path(tmp) / "train")]
        run = Run(Path(tmp), shape, steps, extra)
        try:
            run.wait_step(at)
            started = time.monotonic()
            if fault == "launcher":
                children = [p for p in run.session_pids() if p != run.proc.pid]
                os.kill(run.proc.pid, signal.SIGKILL)
                deadline = time.monotonic() + 15
                while (
                    any(
                        Path(f"/proc/{p}").exists() and "Z" not in Path(f"/proc/{p}/stat").read_text().split()[2]
                        for p in children
                    )
                    and time.monotonic() < deadline
                ):
                    time.sleep(0.05)
                gone = time.monotonic() - started
                ctl = subprocess.run(
                    [PY, "-m", "deploy.swarmctl", "--swarm", run.name, "ls"],
                    cwd=ROOT,
                    capture_output=True,
                    text=True,
                    timeout=30,
                )
                return {
                    "fault": fault,
                    "children": len(children),
                    "all_exited_s": round(gone, 2),
                    "swarmctl_after": (ctl.stderr or ctl.stdout).strip().splitlines()[-1:],
                }
            if fault == "blocked_observer":
                return blocked_observer(run, time.monotonic())
            role, agent = {"agent": ("agent", 5), "sigstop": ("agent", 5), "world_sigstop": ("world", None)}.get(
                fault, (fault.replace("_train", ""), None)
            )
            pid = run.pid(role, agent)
            started, killed_at = time.monotonic(), time.time()
            os.kill(pid, signal.SIGSTOP if fault in FROZEN_S else signal.SIGKILL)
            if fault in FROZEN_S:
                time.sleep(FROZEN_S[fault])
                with contextlib.suppress(ProcessLookupError):  # the run may have ended meanwhile
                    os.kill(pid, signal.SIGCONT)
            code = run.proc.wait(600)
            report = json.loads(run.report.read_text())
        finally:
            run.kill_all()
    fault_t = killed_at - report["started_at"]  # the fault, on the report's clock (seconds since launch)
    since = [e for e in report.get("timeline", []) if e["t"] >= fault_t]
    after = [e for e in since if e["kind"] != "joined"]
    lost, recovered = slow_steps(run.steps, started)
    cells_ok = all(len({(r, c) for _, r, c in s}) == len(s) for s in report.get("positions", []))
    return {
        "fault": fault,
        "exit": code,
        "ended": report.get("ended"),
        "final_si": report.get("final_si"),
        "steps_seen": len(report["si"]),
        "steps_lost": lost,
        "detect_s": round(after[0]["t"] - fault_t, 2) if after else None,
        "recover_s": None if recovered is None else round(recovered - started, 2),
        "timeline": [{k: e[k] for k in e if k != "cell"} for e in after][:6],
        "joined_since": sum(e["kind"] == "joined" for e in since),
        "one_agent_per_cell": cells_ok,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shape", default="1")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--at", type=int, default=70)
    ap.add_argument("--faults", nargs="*", default=FAULTS, choices=FAULTS)
    args = ap.parse_args()
    print(f"machine: {platform.node()}, {os.cpu_count()} cores; command: {' '.join(sys.argv)}")
    for fault in args.faults:
        print(json.dumps(one(fault, args.shape, args.steps, args.at)), flush=True)


if __name__ == "__main__":
    main()
