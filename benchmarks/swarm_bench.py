"""Benchmark of the distributed backend on the paper's shapes 1, 4 and 0 (65, 119, 179 agents).

For each shape it runs deploy/run_swarm.py (--method, default dc; embedded router on 127.0.0.1) and reports
steps per second, PSS per agent process (/proc/<pid>/smaps_rollup, sampled mid-run), messages
and bytes per agent per step by key class, CPU ms per agent per step, and the latency from a
SIGKILL of an agent to the world's `left` event (its cell freed), over a few agents killed
mid-run by a probe process.

  .venv/bin/python benchmarks/swarm_bench.py [--steps 100] [--shapes 1 4 0] [--kills 3] [--method dc] [--json out/swarm_bench.json]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import statistics
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def probe(swarm: str, kills: int) -> None:
    """Kill `kills` agents one by one and time each SIGKILL -> `left` event; prints JSON."""
    import queue

    import zenoh

    from transport import bus, wire

    keys = wire.Keys(swarm)
    session = zenoh.open(bus.client_config(bus.read_endpoint(swarm)))
    left: queue.SimpleQueue = queue.SimpleQueue()
    counters = wire.Counters("tap-bench")
    sub = session.declare_subscriber(
        keys.event("left"),
        zenoh.handlers.Callback(lambda s: left.put((time.perf_counter(), s.payload.to_bytes())), indirect=False),
    )
    latencies = []
    try:
        agents = sorted(
            w
            for r in session.liveliness().get(keys.alive_agents(), timeout=3.0)
            if r.ok is not None and (w := keys.agent_of_token(r.ok.key_expr)) is not None
        )
        for agent, pid in agents[-kills:]:
            t0 = time.perf_counter()
            os.kill(pid, signal.SIGKILL)
            while True:
                t, raw = left.get(timeout=10.0)
                ev = wire.decode(wire.Event, raw, "event", counters)
                if ev is not None and ev.kind == "left" and ev.id == agent:
                    latencies.append((t - t0) * 1000)
                    break
            time.sleep(0.5)
    finally:
        sub.undeclare()
        session.close()
    print(json.dumps({"kill_to_freed_ms": latencies}))


def bench_shape(shape: str, steps: int, kills: int, out: Path, method: str) -> dict:
    name = f"bench{uuid.uuid4().hex[:6]}"
    report = out / f"swarm_bench_{method}_{shape}.json"
    proc = subprocess.Popen(
        [
            sys.executable,
            str(ROOT / "deploy/run_swarm.py"),
            "--swarm",
            name,
            "--shape",
            shape,
            "--steps",
            str(steps),
            "--quiet",
            "--every",
            "5",
            "--report",
            str(report),
            "--method",
            method,
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    step = [-1]

    def read():
        for line in proc.stderr:
            if m := re.match(r"step (\d+)/", line):
                step[0] = int(m.group(1))

    threading.Thread(target=read, daemon=True).start()
    try:
        while step[0] < min(steps // 4, 20):
            if proc.poll() is not None:
                raise RuntimeError(f"run_swarm on shape {shape} exited with {proc.returncode}")
            time.sleep(0.1)
        lat = {"kill_to_freed_ms": []}
        if kills:
            res = subprocess.run(
                [sys.executable, __file__, "--probe", name, "--kills", str(kills)],
                cwd=ROOT,
                capture_output=True,
                text=True,
                timeout=120,
            )
            lat = json.loads(res.stdout.strip().splitlines()[-1]) if res.returncode == 0 else lat
        if proc.wait(timeout=1200) != 0:
            raise RuntimeError(f"run_swarm on shape {shape} failed")
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    r = json.loads(report.read_text())
    ml = r["message_load"]
    return {
        "shape": shape,
        "method": method,
        "agents": r["agents"],
        "steps": r["steps"],
        "steps_per_s": r["steps_per_s"],
        "final_si": r["final_si"],
        "agent_pss_mb": r["memory"].get("agent_pss_mb"),
        "service_pss_mb": r["memory"].get("service_pss_mb"),
        "cpu_ms_per_agent_step": r["cpu_ms_per_agent_step"],
        "cpu_s": r["cpu_s"],
        "messages_per_agent_step": ml["messages_per_agent_step"],
        "bytes_per_agent_step": ml["bytes_per_agent_step"],
        "received_messages_per_agent_step": ml["received_messages_per_agent_step"],
        "by_key_class": {
            k: {
                "messages": round(v["messages"], 3),
                "bytes": round(v["bytes"], 1),
                "received_messages": round(v["received_messages"], 3),
            }
            for k, v in ml["by_key_class"].items()
        },
        "kill_to_freed_ms": lat["kill_to_freed_ms"],
        "wall_s": r["wall_s"],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--shapes", nargs="+", default=["1", "4", "0"])
    ap.add_argument("--kills", type=int, default=3, help="agents SIGKILLed mid-run per shape, to time the freeing")
    ap.add_argument("--method", default="dc", help="any method one agent can run (deploy/run_swarm.py)")
    ap.add_argument("--json", default="out/swarm_bench.json")
    ap.add_argument("--probe", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.probe:
        probe(args.probe, args.kills)
        return 0
    out = Path(args.json).parent
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for shape in args.shapes:
        row = bench_shape(shape, args.steps, args.kills, out, args.method)
        rows.append(row)
        lat = row["kill_to_freed_ms"]
        pss = row["agent_pss_mb"] or {}
        print(
            f"shape {shape}: {row['agents']} agents, {row['steps_per_s']:.2f} steps/s, "
            f"PSS/agent {pss.get('mean', float('nan')):.1f} MB (max {pss.get('max', float('nan')):.1f}), "
            f"{row['messages_per_agent_step']:.2f} msgs and {row['bytes_per_agent_step']:.0f} B sent per agent-step "
            f"({row['received_messages_per_agent_step']:.2f} delivered), "
            f"CPU {row['cpu_ms_per_agent_step']:.2f} ms per agent-step, "
            f"kill->freed {statistics.median(lat) if lat else float('nan'):.1f} ms median of {len(lat)}",
            flush=True,
        )
        for cls, v in row["by_key_class"].items():
            print(
                f"    {cls:8s} {v['messages']:6.3f} msgs {v['bytes']:7.1f} B  {v['received_messages']:6.3f} delivered"
            )
    Path(args.json).write_text(json.dumps({"load_average_at_end": os.getloadavg(), "rows": rows}, indent=1))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
