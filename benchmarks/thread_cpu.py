"""Where a running swarm's CPU goes, by process role and thread (docs/scaling.md).

Starts deploy/run_swarm.py, waits `--warmup` seconds (past the start-up), then reads every
`sirl-*` process's threads from /proc twice, `--window` seconds apart: user and system CPU
and context switches (the thread going to sleep, or preempted), summed by role (agent,
world, launcher with its router, ...) and by thread (zenoh's rx, tx, app, acc and net
runtimes, the Python main thread), and per agent-step over the steps the launcher's
progress lines counted in the window.

  .venv/bin/python benchmarks/thread_cpu.py [--shape 1] [--agents N] [--method sirl] [--steps 250] [--warmup 9] [--window 10]
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time
import uuid
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.swarm_bench import machine  # noqa: E402

HZ = os.sysconf("SC_CLK_TCK")


def snapshot() -> tuple[Counter, Counter, Counter, Counter, Counter]:
    """(user ticks, system ticks, voluntary and involuntary context switches) by (role,
    thread), and processes by role, over the sirl-* processes. A voluntary switch is the
    thread going to sleep: one wake-up later; an involuntary one, the thread preempted."""
    user, system, voluntary, involuntary, processes = Counter(), Counter(), Counter(), Counter(), Counter()
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            title = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0].decode()
            tasks = os.listdir(f"/proc/{pid}/task")
        except (OSError, UnicodeDecodeError):
            continue
        if not title.startswith("sirl-"):
            continue
        role = re.sub(r"-\d+$", "", title.removeprefix("sirl-"))
        processes[role] += 1
        for tid in tasks:
            try:
                comm = Path(f"/proc/{pid}/task/{tid}/comm").read_text().strip()
                stat = Path(f"/proc/{pid}/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
                status = Path(f"/proc/{pid}/task/{tid}/status").read_text()
            except OSError:  # a thread or process that ended in between
                continue
            thread = "main" if comm.startswith("sirl-") else re.sub(r"-\d+$", "", comm)
            user[role, thread] += int(stat[11])
            system[role, thread] += int(stat[12])
            fields = dict(ln.split(":\t", 1) for ln in status.splitlines() if "ctxt_switches" in ln)
            voluntary[role, thread] += int(fields["voluntary_ctxt_switches"])
            involuntary[role, thread] += int(fields["nonvoluntary_ctxt_switches"])
    return user, system, voluntary, involuntary, processes


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shape", default="1")
    ap.add_argument("--agents", type=int, help="fewer or more agents than the shape's cells (run_swarm --agents)")
    ap.add_argument("--method", default="sirl")
    ap.add_argument("--steps", type=int, default=250)
    ap.add_argument("--warmup", type=float, default=9.0)
    ap.add_argument("--window", type=float, default=10.0)
    args = ap.parse_args()
    swarm = f"threads{uuid.uuid4().hex[:6]}"
    cmd = [sys.executable, str(ROOT / "deploy/run_swarm.py"), "--swarm", swarm, "--shape", args.shape]
    cmd += ["--method", args.method, "--steps", str(args.steps), "--seed", "0", "--quiet", "--every", "1"]
    cmd += ["--agents", str(args.agents)] if args.agents else []
    print(machine(), "|", " ".join(cmd))
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    started = time.monotonic()
    marks: list[tuple[float, int, tuple[Counter, Counter, Counter, Counter, Counter]]] = []  # (time, step, snapshot)
    for line in proc.stderr:  # the launcher's progress lines: "step N/M ..."
        if (m := re.match(r"step (\d+)/", line)) and len(marks) < 2:
            now = time.monotonic() - started
            if now >= args.warmup + (args.window if marks else 0):
                marks.append((now, int(m.group(1)), snapshot()))
    proc.wait()
    if len(marks) < 2:
        print(f"error: the run ended before {args.warmup + args.window:g} s; give it more --steps", file=sys.stderr)
        return 1
    (t0, k0, (u0, s0, v0, i0, _)), (t1, k1, (u1, s1, v1, i1, procs)) = marks
    system, voluntary, involuntary = s1 - s0, v1 - v0, i1 - i0
    cpu = (u1 - u0) + system
    agents = procs["agent"]
    agent_steps = max((k1 - k0) * agents, 1)
    total = sum(cpu.values())
    print(f"{k1 - k0} steps in {t1 - t0:.1f} s, {agents} agents: {total / HZ:.2f} s of CPU,", end=" ")
    print(f"{total / HZ * 1000 / agent_steps:.2f} ms per agent-step")
    print(f"{'role':18s} {'thread':8s} {'CPU s':>7s} {'of it system':>12s} {'ms/agent-step':>14s}", end=" ")
    print(f"{'sleeps/agent-step':>17s} {'preempted/agent-step':>20s}")
    for key in sorted(set(cpu) | set(voluntary), key=lambda k: -cpu[k]):
        if cpu[key] == 0 and voluntary[key] + involuntary[key] < 100:
            continue
        ms = cpu[key] / HZ * 1000 / agent_steps
        print(f"{key[0]:18s} {key[1]:8s} {cpu[key] / HZ:7.2f} {system[key] / HZ:12.2f} {ms:14.3f}", end=" ")
        print(f"{voluntary[key] / agent_steps:17.2f} {involuntary[key] / agent_steps:20.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
