"""The distributed runtime's speed and scale, in one command (docs/scaling.md).

Every run is deploy/run_swarm.py (embedded router on 127.0.0.1, credentials as by default)
of a source tree: this one, and with --baseline DIR the same runs of another checkout
(`git worktree add /tmp/base <commit>`), so that each figure comes with its ratio against a
baseline measured in the same invocation, on the same machine. Each pair of runs goes the
other way round from the pair of the shape or the method before (baseline first, then this
tree first), after a short unmeasured run of each tree (--warmup-steps): a machine's first
run after a pause is its slowest (docs/scaling.md). For each run it prints steps per
second, the time from launch to step 1, CPU ms per agent-step counting every process
(agents, world, pheromone server, virtual agent, and the launcher with its router), PSS per
agent process and in all, and what the agent processes receive and send per agent-step, in
messages and bytes by key class. Missed deadlines (the world's `missed`
events) and the agents' timeouts (their log lines) are counted, and with --check the
positions of every step are compared with the in-process simulator's.

Three parts, each optional, then the model:
  --shapes/--methods  before and after: each shape with each method (default 1, 4, 0: 65,
                      119, 179 agents; sirl and dc);
  --flat              the per-agent load at other sizes (SPEC or SPEC:AGENTS, e.g. 6@2:500
                      4@3:1000): it should not grow with the swarm;
  --largest           one large run with --check (e.g. 4@3:1000);
  the model           (deploy.capacity) for each method, its costs from this tree's run
                      nearest --per-host agents and a 2-agent run for the latency: its
                      prediction for every run of this tree against what it measured, then
                      --project sizes over hosts of --per-host agents. --from FILE prints
                      it from an earlier invocation's JSON instead of running anything.

  .venv/bin/python benchmarks/swarm_bench.py [--baseline DIR] [--shapes 1 4 0] [--methods sirl dc] [--steps 100]
      [--flat 1 0 6@2:500 4@3:1000] [--flat-steps 30] [--largest 4@3:1000] [--largest-steps 50] [--json FILE]
      [--project 1000 10000 100000] [--per-host 125] [--hop-ms 0] [--from FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from deploy import capacity  # noqa: E402

TIMEOUTS = ("no priority from", "no pheromone window", "no weights update")  # an agent that waited out a timeout


def memory_mb() -> float:
    kb = next(line.split()[1] for line in Path("/proc/meminfo").read_text().splitlines() if line.startswith("MemTotal"))
    return int(kb) / 1024


def machine() -> str:
    return f"{platform.node()}: {os.cpu_count()} CPUs, {memory_mb() / 1024:.1f} GiB, Python {platform.python_version()}"


def run(tree: Path, spec: str, method: str, steps: int, out: Path, check: bool = False) -> dict:
    """One run_swarm of `tree`; its figures (docs/scaling.md)."""
    shape, _, agents = spec.partition(":")
    name = f"bench{uuid.uuid4().hex[:6]}"
    report = (out / f"{name}.json").resolve()  # the run's cwd is its tree
    cmd = [sys.executable, str(tree / "deploy/run_swarm.py"), "--swarm", name, "--shape", shape, "--steps", str(steps)]
    cmd += ["--quiet", "--every", "1", "--report", str(report), "--method", method, "--seed", "0"]
    cmd += ["--agents", agents] if agents else []
    cmd += ["--max-agents", agents] if agents and int(agents) > 1024 else []  # the policy's ids (transport.acl)
    cmd += ["--record"] if check else []
    env = dict(os.environ, PYTHONPATH=str(tree))
    launched = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=tree, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    first, timeouts, tail = [None], [], []

    def read() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            if first[0] is None and re.match(r"step [1-9]\d*/", line):
                first[0] = time.monotonic() - launched
            if any(t in line for t in TIMEOUTS):
                timeouts.append(line.strip())
            tail[:] = [*tail[-20:], line]

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        code = proc.wait(timeout=3600)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)  # as Ctrl-C; a background job ignores SIGINT
            proc.wait(timeout=60)
    reader.join(timeout=5)
    if code != 0 or not report.exists():
        raise RuntimeError(f"{' '.join(cmd)}: exit {code}\n{''.join(tail)}")
    r = json.loads(report.read_text())
    report.unlink()
    report.with_suffix(".png").unlink(missing_ok=True)
    mine = r["agent_load"]
    n = max(mine["agent_steps"], 1)
    mem = r["memory"]
    pss = mem.get("agent_pss_mb") or {}
    steady = {c: v for c, v in mine["by_key_class"].items() if c not in capacity.JOINING}  # what every step brings
    row = {
        "tree": str(tree),
        "shape": shape,
        "method": method,
        "agents": r["agents"],
        "steps": r["steps"],
        "steps_per_s": r["steps_per_s"],
        "start_s": first[0],
        "cpu_ms_per_agent_step": 1000 * sum(v for v in r["cpu_s"].values() if v is not None) / n,
        "cpu_s": r["cpu_s"],
        "cpu_s_stepping": r.get("cpu_s_stepping"),  # (a baseline's report may predate these two)
        "agent_steps": r.get("agent_steps"),
        "agent_pss_mb": pss.get("mean"),
        "total_pss_mb": (pss.get("mean") or 0) * r["agents"] + sum((mem.get("service_pss_mb") or {}).values()),
        "received_messages": mine["received_messages_per_agent_step"],
        "received_bytes": mine["received_bytes_per_agent_step"],
        "step_received_messages": sum(v["received_messages"] for v in steady.values()),
        "step_received_bytes": sum(v["received_bytes"] for v in steady.values()),
        "sent_messages": mine["messages_per_agent_step"],
        "sent_bytes": mine["bytes_per_agent_step"],
        "by_key_class": {
            cls: {k: round(v[k], 3) for k in ("received_messages", "received_bytes", "messages", "bytes")}
            for cls, v in mine["by_key_class"].items()
        },
        "missed": sum(e.get("kind") == "missed" for e in r["timeline"]),
        "timeouts": len(timeouts),
        "timeout_lines": timeouts[:5],  # the first, for where and when
        "final_si": r["final_si"],
    }
    if check:
        row["equal_to_simulator"] = equal_to_simulator(r, shape, method, steps)
    return row


def equal_to_simulator(report: dict, shape: str, method: str, steps: int) -> bool:
    """Every step's positions as the in-process simulator's (seed 0, the report's agents)."""
    from sim.methods import make_policy
    from sim.simulator import Simulator
    from step.config import SirlConfig
    from step.shapes import load_shape
    from step.view import random_start

    grid = load_shape(shape)
    sim = Simulator(grid, SirlConfig(), [0], start=random_start(grid.labeled, report["agents"], 0)[None])
    traj = sim.run(make_policy(method), steps, record=True)
    frames = [np.array([p[1:] for p in step]).reshape(-1, 2) for step in report["positions"]]
    return len(frames) == steps + 1 and all(np.array_equal(f, traj.frames[0, t]) for t, f in enumerate(frames))


def line(row: dict, base: dict | None = None) -> str:
    def f(key: str, fmt: str) -> str:
        v = row[key]
        text = "-" if v is None else format(v, fmt)
        if base is not None and v and base.get(key):
            text += f" ({v / base[key]:.2f}x)"
        return text

    return (
        f"{row['shape']:>7} {row['method']:>4} {row['agents']:5d} agents: {f('steps_per_s', '.2f')} steps/s, "
        f"step 1 after {f('start_s', '.1f')} s, CPU {f('cpu_ms_per_agent_step', '.2f')} ms/agent-step, "
        f"PSS {f('agent_pss_mb', '.1f')} MB/agent ({f('total_pss_mb', '.0f')} MB in all), "
        f"received {f('received_messages', '.2f')} msgs {f('received_bytes', '.0f')} B "
        f"(each step: {f('step_received_messages', '.2f')} msgs {f('step_received_bytes', '.0f')} B), "
        f"sent {f('sent_messages', '.2f')} msgs {f('sent_bytes', '.0f')} B per agent-step; "
        f"missed {row['missed']}, timeouts {row['timeouts']}"
        + (f", equal to the simulator: {row['equal_to_simulator']}" if "equal_to_simulator" in row else "")
    )


def classes(row: dict) -> str:
    """The load by key class, then the first timeouts the agents logged."""
    return "\n".join(
        [
            f"      {cls:8s} received {v['received_messages']:6.3f} msgs {v['received_bytes']:7.1f} B, "
            f"sent {v['messages']:6.3f} msgs {v['bytes']:7.1f} B"
            for cls, v in row["by_key_class"].items()
        ]
        + [f"      timeout: {t}" for t in row["timeout_lines"]]
    )


def measured_rows(out: dict) -> list[dict]:
    """Every run of this tree in an invocation's figures."""
    return [r["this tree"] for r in out["compare"]] + out["flat"] + ([out["largest"]] if "largest" in out else [])


def latencies(out: dict, json_dir: Path) -> dict[str, float]:
    """Each method's step time at 2 agents (the model's L), on the shape of its smallest run."""
    found: dict[str, float] = {}
    for row in sorted(measured_rows(out), key=lambda r: r["agents"]):
        if row["method"] not in found:
            found[row["method"]] = 1.0 / run(ROOT, f"{row['shape']}:2", row["method"], 200, json_dir)["steps_per_s"]
    return found


def model(out: dict, args: argparse.Namespace) -> None:
    """For each method, the model's costs from this tree's run nearest --per-host agents (an
    agent-step costs more the more processes share a core), its prediction for every run of
    this tree, then the projections (deploy.capacity; docs/scaling.md, "The model")."""
    cores, mem = out["cores"], out["memory_mb"]
    rows = measured_rows(out)
    for method, latency in out["latency_s"].items():
        mine = sorted((r for r in rows if r["method"] == method), key=lambda r: r["agents"])
        ref = min(mine, key=lambda r: abs(math.log(r["agents"] / args.per_host)))  # a host's load, as projected
        costs = capacity.Costs.measured(ref, latency)
        print(
            f"\n== the model, {method}: from {ref['shape']} ({ref['agents']} agents) a = {1000 * costs.parallel_s:.2f} ms, "
            f"s = {1000 * costs.serial_s:.3f} ms, L = {1000 * costs.latency_s:.1f} ms (a 2-agent swarm's step), "
            f"{costs.router_msgs:.2f} msgs / {costs.router_bytes:.0f} B through the agent's router per agent-step; "
            f"{cores} cores",
            flush=True,
        )
        for row in mine:
            p = capacity.project(costs, row["agents"], 1, cores)
            err = p.steps_per_s / row["steps_per_s"] - 1
            own = capacity.Costs.measured(row, latency)
            print(
                f"  {row['shape']:>7} {row['agents']:5d} agents, 1 host: predicted {p.steps_per_s:.2f} steps/s, "
                f"measured {row['steps_per_s']:.2f} ({100 * err:+.0f} %); its own a = {1000 * own.parallel_s:.2f} ms, "
                f"s = {1000 * own.serial_s:.3f} ms"
            )
        by_memory, by_cpu = capacity.host_capacity(costs, cores, mem, 1.0)
        print(f"  a host like this one holds {by_memory} agents by memory, {by_cpu} by CPU at 1 step/s")
        for n in args.project:
            hosts = max(1, -(-n // args.per_host))
            p = capacity.project(costs, n, hosts, cores, args.hop_ms / 1000)
            print(
                f"  {n:7d} agents on {hosts:4d} hosts: T = {p.hosts_cpu_s:.3f} + {p.serial_s:.3f} + {p.latency_s:.3f} s "
                f"(hosts' CPU + serial + latency), {p.steps_per_s:.3f} steps/s; bound by {p.binds}; "
                f"each router {p.router_msgs_per_step:.0f} msgs / {p.router_bytes_per_step / 1e3:.0f} kB a step, "
                f"the world's host sends {p.world_host_egress_bytes / 1e6:.1f} MB a step to the other hosts"
            )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", type=Path, help="a checkout to run the same shapes with, for the ratios")
    ap.add_argument("--shapes", nargs="*", default=["1", "4", "0"])
    ap.add_argument("--methods", nargs="+", default=["sirl", "dc"])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--warmup-steps", type=int, default=5, help="an unmeasured run of each tree first (0: none)")
    ap.add_argument("--flat", nargs="*", default=[], help="SPEC or SPEC:AGENTS (method: the first of --methods)")
    ap.add_argument("--flat-steps", type=int, default=30)
    ap.add_argument("--largest", help="SPEC or SPEC:AGENTS, run with --check")
    ap.add_argument("--largest-steps", type=int, default=50)
    ap.add_argument("--json", type=Path, default=Path("out/swarm_bench.json"))
    ap.add_argument("--project", nargs="*", type=int, default=[1000, 10000, 100000], help="swarm sizes to project")
    ap.add_argument("--per-host", type=int, default=125, help="agents per host in the projections")
    ap.add_argument("--hop-ms", type=float, default=0.0, help="one router-to-router hop, across hosts")
    ap.add_argument("--from", dest="source", type=Path, help="the model from this earlier JSON; run nothing")
    args = ap.parse_args(argv)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    if args.source is not None:
        out = json.loads(args.source.read_text())
        if "latency_s" not in out or any("cpu_s_stepping" not in r for r in measured_rows(out)):
            raise SystemExit(f"{args.source}: written before the model's figures were kept; run the benchmark again")
        print(out["machine"], "·", out["command"])
        model(out, args)
        return 0
    out: dict = {
        "machine": machine(),
        "cores": os.cpu_count(),
        "memory_mb": memory_mb(),
        "command": " ".join([sys.executable, *sys.argv]),
        "load_at_start": os.getloadavg(),
    }
    print(out["machine"], f"load {os.getloadavg()[0]:.1f}", flush=True)
    tag = lambda tree: "baseline" if tree == args.baseline else "this tree"  # noqa: E731
    trees = [t for t in (args.baseline, ROOT) if t is not None]
    out["compare"] = []
    if args.warmup_steps > 0:
        spec = next(iter(args.shapes or args.flat or [args.largest or "1"]))
        print(f"warm-up: {spec} for {args.warmup_steps} steps, unmeasured, in each tree", flush=True)
        for t in trees:
            run(t, spec, args.methods[0], args.warmup_steps, args.json.parent)
    if args.shapes:
        print(f"\n== before and after ({args.steps} steps; ratios: this tree / baseline)", flush=True)
    pairs = [(i + j, shape, method) for i, shape in enumerate(args.shapes) for j, method in enumerate(args.methods)]
    for flip, shape, method in pairs:
        turn = trees[::-1] if flip % 2 else trees  # neither tree always first, for a shape or a method
        rows = {tag(t): run(t, shape, method, args.steps, args.json.parent) for t in turn}
        rows = {name: rows[name] for name in map(tag, trees)}  # printed baseline first
        out["compare"].append(rows)
        for name, row in rows.items():
            print(f"  {name:9s} " + line(row, rows.get("baseline") if name == "this tree" else None), flush=True)
            print(classes(row), flush=True)
    out["flat"] = []
    if args.flat:
        print(f"\n== per-agent load by swarm size ({args.flat_steps} steps, {args.methods[0]}; ratio to the first)")
    for spec in args.flat:
        row = run(ROOT, spec, args.methods[0], args.flat_steps, args.json.parent)
        out["flat"].append(row)
        first = out["flat"][0]
        msgs, nbytes = row["step_received_messages"], row["step_received_bytes"]
        print(
            f"  {row['shape']:>7} {row['agents']:5d} agents: each step received {msgs:.2f} msgs "
            f"({msgs / first['step_received_messages']:.2f}x), {nbytes:.0f} B "
            f"({nbytes / first['step_received_bytes']:.2f}x) per agent-step (with joining: "
            f"{row['received_messages']:.2f} msgs, {row['received_bytes']:.0f} B); {row['steps_per_s']:.2f} steps/s, "
            f"step 1 after {row['start_s']:.1f} s, CPU {row['cpu_ms_per_agent_step']:.2f} ms/agent-step, "
            f"missed {row['missed']}, timeouts {row['timeouts']}",
            flush=True,
        )
        print(classes(row), flush=True)
    if args.largest:
        print(f"\n== the largest swarm ({args.largest_steps} steps, {args.methods[0]})", flush=True)
        row = run(ROOT, args.largest, args.methods[0], args.largest_steps, args.json.parent, check=True)
        out["largest"] = row
        print("  " + line(row), flush=True)
        print(classes(row), flush=True)
    out["latency_s"] = latencies(out, args.json.parent)
    model(out, args)
    out["load_at_end"] = os.getloadavg()
    args.json.write_text(json.dumps(out, indent=1))
    print(f"\nload average at the end {os.getloadavg()[0]:.1f}; wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
