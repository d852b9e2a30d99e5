"""A soak of the distributed runtime: one real swarm for `--minutes`, an agent killed or added
every `--churn` seconds (alternately) and a service killed every `--service-every` seconds
(world, pheromone server, virtual agent in turn; the launcher restarts it), then Ctrl-C. It
prints the memory (PSS of every process of the swarm) at the start and the end, and checks
the report: every step one agent per cell, no agent twice, the restarts and exits it noted.

  .venv/bin/python benchmarks/soak.py [--minutes 10] [--shape 4] [--method dc]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from fault_table import PY, ROOT, Run  # noqa: E402

SERVICES = ["world", "pheromone_server", "virtual_agent"]


def pss_mb(pids: list[int]) -> float:
    total = 0.0
    for pid in pids:
        try:
            for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
                if line.startswith("Pss:"):
                    total += int(line.split()[1]) / 1024
        except OSError:
            continue
    return total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--shape", default="4")
    ap.add_argument("--method", default="dc")
    ap.add_argument("--churn", type=float, default=5.0)
    ap.add_argument("--service-every", type=float, default=60.0)
    args = ap.parse_args()
    print(f"machine: {platform.node()}, {os.cpu_count()} cores; command: {' '.join(sys.argv)}", flush=True)
    draw = random.Random(0)
    with tempfile.TemporaryDirectory() as tmp:
        run = Run(Path(tmp), args.shape, 10**7, ["--method", args.method])
        try:
            run.wait_step(20)
            start_pss, start_n = pss_mb(run.session_pids()), len(run.session_pids())
            t0 = time.monotonic()
            kills = adds = services = 0
            next_service = t0 + args.service_every
            while time.monotonic() - t0 < args.minutes * 60:
                time.sleep(args.churn)
                agents = [p for p in run.ps() if p["role"] == "agent" and p.get("state") == "running"]
                if (kills + adds) % 2 == 0 and len(agents) > 10:
                    os.kill(draw.choice(agents)["pid"], signal.SIGKILL)
                    kills += 1
                else:
                    subprocess.run(
                        [PY, "-m", "deploy.swarmctl", "--swarm", run.name, "add", "1"],
                        cwd=ROOT,
                        capture_output=True,
                        timeout=30,
                    )
                    adds += 1
                if time.monotonic() >= next_service:
                    name = SERVICES[services % len(SERVICES)]
                    os.kill(run.pid(name), signal.SIGKILL)
                    services += 1
                    next_service += args.service_every
            end_pss, end_n = pss_mb(run.session_pids()), len(run.session_pids())
            last = run.steps[-1][1]
            os.killpg(run.proc.pid, signal.SIGINT)
            run.proc.wait(60)
            report = json.loads(run.report.read_text())
        finally:
            run.kill_all()
    steps = report.get("positions", [])
    one_per_cell = all(len({(r, c) for _, r, c in s}) == len(s) for s in steps)
    no_twice = all(len({i for i, _, _ in s}) == len(s) for s in steps)
    kinds: dict[str, int] = {}
    for e in report["timeline"]:
        kinds[e["kind"]] = kinds.get(e["kind"], 0) + 1
    print(
        json.dumps(
            {
                "minutes": args.minutes,
                "shape": args.shape,
                "method": args.method,
                "agents_killed": kills,
                "agents_added": adds,
                "services_killed": services,
                "restarts": report["restarts"],
                "ended": report["ended"],
                "steps": last,
                "steps_per_s": round(report["steps_per_s"], 2),
                "final_agents": report["final_agents"],
                "pss_mb_start": round(start_pss),
                "processes_start": start_n,
                "pss_mb_end": round(end_pss),
                "processes_end": end_n,
                "timeline": kinds,
                "one_agent_per_cell": one_per_cell,
                "no_agent_twice": no_twice,
            }
        )
    )


if __name__ == "__main__":
    main()
