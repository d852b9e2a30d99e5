"""Speed of the in-process simulator, printed as markdown (a script, not a test).

1. agent-steps per second for the shape "0" swarm (179 agents) with R = 1, 16 and 64 runs
   stepped together, for the DC policy and the random walk;
2. wall time of a Table-III-sized evaluation (6 paper shapes x 5 runs x 400 steps) for
   dc, cs, oracle and random through deploy.evaluate.evaluate, with the final SI it gets.

  .venv/bin/python benchmarks/sim_speed.py [--steps 100] [--repeats 3] [--no-table3]

The machine is named in the output; figures from a shared machine are lower bounds.
"""

from __future__ import annotations

import argparse
import os
import platform
import shlex
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deploy.evaluate import evaluate  # noqa: E402
from sim.methods import make_policy  # noqa: E402
from sim.simulator import Simulator  # noqa: E402
from step.config import SirlConfig  # noqa: E402
from step.shapes import PAPER_ORDER, load_shape  # noqa: E402


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine() -> list[tuple[str, str]]:
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    load = " / ".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"
    return [
        ("command", shlex.join([sys.executable, *sys.argv])),
        ("platform", platform.platform()),
        ("CPU", cpu_model()),
        ("cores", f"{os.cpu_count()} (usable by this process: {usable})"),
        ("load average 1/5/15 min at start", load),
        ("python", platform.python_version()),
        ("numpy", np.__version__),
    ]


def sim_speed(method: str, runs: int, steps: int, repeats: int, cfg: SirlConfig) -> tuple[float, float]:
    """Best of `repeats` timings of `steps` steps after a short warm-up: (agent-steps/s, s/step)."""
    shape = load_shape("0")
    best = float("inf")
    for _ in range(repeats):
        sim = Simulator(shape, cfg, np.arange(runs))
        policy = make_policy(method)
        sim.run(policy, 3)
        t0 = time.perf_counter()
        sim.run(policy, steps)
        best = min(best, time.perf_counter() - t0)
    return runs * shape.agents * steps / best, best / steps


def table3(method: str, cfg: SirlConfig) -> tuple[float, list[float]]:
    """Wall time of 6 shapes x 5 runs x 400 steps, and the mean final SI of each shape."""
    si = []
    t0 = time.perf_counter()
    for digit in PAPER_ORDER:
        report = evaluate(method, load_shape(str(digit)), 5, 400, 0, cfg)
        si.append(float(np.mean([r["final_si"] for r in report["runs"]])))
    return time.perf_counter() - t0, si


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=100, help="timed steps per measurement")
    ap.add_argument("--repeats", type=int, default=3, help="take the best of this many timings")
    ap.add_argument("--no-table3", action="store_true", help="skip the Table-III-sized evaluations")
    args = ap.parse_args()
    cfg = SirlConfig()

    print("## Machine\n")
    print("| | |\n|---|---|")
    for key, value in machine():
        print(f"| {key} | `{value}` |" if key == "command" else f"| {key} | {value} |")
    print("\nOther processes may share these cores: figures are lower bounds of what the code does.\n")

    print(f'## Simulator speed, shape "0" (179 agents), best of {args.repeats} x {args.steps} steps\n')
    print("| policy | R (runs) | agent-steps / s | ms per step (all R runs) |")
    print("|---|---:|---:|---:|")
    for method in ("dc", "random"):
        for runs in (1, 16, 64):
            rate, per_step = sim_speed(method, runs, args.steps, args.repeats, cfg)
            print(f"| {method} | {runs} | {rate:,.0f} | {per_step * 1e3:.2f} |", flush=True)

    if args.no_table3:
        return
    print("\n## Table-III-sized evaluation (6 shapes x 5 runs x 400 steps, deploy.evaluate.evaluate)\n")
    head = " | ".join(f"SI {d} ({load_shape(str(d)).agents})" for d in PAPER_ORDER)
    print(f"| method | wall s | {head} |")
    print("|---|---:|" + "---:|" * len(PAPER_ORDER))
    for method in ("dc", "cs", "oracle", "random"):
        wall, si = table3(method, cfg)
        print(f"| {method} | {wall:.1f} | " + " | ".join(f"{100 * s:.1f}" for s in si) + " |", flush=True)


if __name__ == "__main__":
    main()
