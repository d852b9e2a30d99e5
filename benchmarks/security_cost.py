"""What authentication and access control cost: the 119-agent swarm with mutual TLS and the
access-control policy (run_swarm's default) against the same run with --insecure (plain tcp),
in one invocation, and what the size of the policy does to a router.

  .venv/bin/python benchmarks/security_cost.py [--shape 4] [--steps 200] [--method sirl] [--rounds 2]
        [--acl-sizes 16 1024 4096] [--json out/security_cost.json]

Swarm part: `--rounds` rounds of the two runs of deploy/run_swarm.py (same seed), every other
round in the reverse order; each row is the median over the rounds of steps/s, CPU ms per
agent-step of the agents (the report's figure, as benchmarks/swarm_bench.py), and CPU ms per
agent-step of the whole swarm (agents, services and the launcher, which is the embedded router).

Policy part, in a child process: a router with TLS and the policy for N agent ids (and one
without a policy), then: the router's start, a session's opening, a put's round trip (agent 3
puts `intent/3`, the world answers on agent 3's own tick, `tick/3`: median of 2,000) and one-way throughput
(20,000 puts of 64 B on `intent/3`).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from sim_speed import machine  # noqa: E402 - benchmarks/: the same machine lines as the other benchmarks


def swarm(args: argparse.Namespace, mode: str, out: Path, creds: Path) -> dict:
    name = f"sec{uuid.uuid4().hex[:6]}"
    report = out / f"security_cost_{mode}.json"
    cmd = [sys.executable, str(ROOT / "deploy/run_swarm.py"), "--swarm", name, "--shape", args.shape]
    cmd += ["--steps", str(args.steps), "--seed", "0", "--method", args.method, "--quiet", "--every", "50"]
    cmd += ["--report", str(report)]
    cmd += ["--insecure"] if mode == "tcp" else ["--credentials", str(creds)]
    t0 = time.monotonic()
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=1800, start_new_session=True)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {done.returncode}: {done.stderr[-2000:]}")
    r = json.loads(report.read_text())
    agent_steps = max(r["message_load"]["agent_steps"], 1)
    total = sum(v for v in r["cpu_s"].values() if v is not None) if isinstance(r["cpu_s"], dict) else 0.0
    return {
        "mode": mode,
        "endpoint": r["endpoint"],
        "agents": r["agents"],
        "steps_per_s": r["steps_per_s"],
        "cpu_ms_per_agent_step": r["cpu_ms_per_agent_step"],
        "swarm_cpu_ms_per_agent_step": 1000 * total / agent_steps,
        "launcher_cpu_s": r["cpu_s"].get("launcher"),
        "final_si": r["final_si"],
        "total_moves": r["total_moves"],
        "wall_s": time.monotonic() - t0,
        "command": " ".join(cmd),
    }


def policy_probe(sizes: list[int], directory: str) -> None:
    """Child process: the router's costs by link and policy size; prints JSON rows."""
    from transport.credentials import Credentials

    creds = Credentials(directory).make("bench")
    creds.agent(3)
    rows = [router_cost(creds, link, size) for link, size in [("tcp", 0), ("tls", 0), *(("tls", n) for n in sizes)]]
    print(json.dumps(rows))


def router_cost(creds, link: str, size: int, puts: int = 20000, trips: int = 2000) -> dict:
    """One router on `link` with the policy for `size` agent ids (0: none) and two clients."""
    import threading

    import zenoh

    from transport import acl, bus

    base, tls = "sirl/bench", link == "tls"
    ep = f"{link}/127.0.0.1:{bus.free_port()}"
    block = acl.policy("bench", size) if size else None
    t0 = time.perf_counter()
    router = zenoh.open(bus.router_config([ep], tls=creds.identity("router") if tls else None, access=block))
    start_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    world = bus.connect(ep, 10, creds.identity("world") if tls else None)
    agent = bus.connect(ep, 10, creds.identity("agent-3") if tls else None)
    open_s = (time.perf_counter() - t0) / 2
    got, pong, all_in = [0], threading.Event(), threading.Event()

    def on_intent(s):
        got[0] += 1
        if got[0] == puts:
            all_in.set()

    # agent 3 reads its own tick only (the policy denies it the world's `tick`)
    echo = world.declare_subscriber(f"{base}/intent/3", lambda s: world.put(f"{base}/tick/3", b"t", express=True))
    back = agent.declare_subscriber(f"{base}/tick/3", lambda s: pong.set())
    time.sleep(0.5)
    rtt = []
    for _ in range(trips):
        pong.clear()
        t0 = time.perf_counter()
        agent.put(f"{base}/intent/3", b"i", express=True)
        if not pong.wait(2.0):
            raise RuntimeError(f"{link}, policy of {size}: no answer to a put within 2 s")
        rtt.append(time.perf_counter() - t0)
    echo.undeclare()
    count = world.declare_subscriber(f"{base}/intent/3", on_intent)
    time.sleep(0.3)
    payload = b"x" * 64
    t0 = time.perf_counter()
    for _ in range(puts):
        agent.put(f"{base}/intent/3", payload, congestion_control=zenoh.CongestionControl.BLOCK)
    all_in.wait(30)
    thr = got[0] / (time.perf_counter() - t0)
    for x in (count, back):
        x.undeclare()
    world.close()
    agent.close()
    router.close()
    return {
        "link": link,
        "agent_subjects": size,
        "policy_json_bytes": len(json.dumps(block)) if block else 0,
        "router_start_ms": 1000 * start_s,
        "session_open_ms": 1000 * open_s,
        "round_trip_us_median": 1e6 * statistics.median(rtt),
        "delivered": got[0],
        "puts_per_s": thr,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shape", default="4")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--method", default="sirl")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--acl-sizes", type=int, nargs="*", default=[16, 1024, 4096])
    ap.add_argument("--json", default="out/security_cost.json")
    ap.add_argument("--policy-probe", nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.policy_probe:
        policy_probe([int(x) for x in args.policy_probe[1:]], args.policy_probe[0])
        return 0
    for k, v in machine():
        print(f"{k}: {v}", flush=True)
    out = Path(args.json).parent
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="security-cost-"))
    runs: list[dict] = []
    for rnd in range(args.rounds):
        for mode in ("tls", "tcp") if rnd % 2 == 0 else ("tcp", "tls"):
            row = swarm(args, mode, out, tmp / "creds")
            runs.append(row | {"round": rnd})
            print(
                f"round {rnd} {mode}: {row['steps_per_s']:.2f} steps/s, CPU {row['cpu_ms_per_agent_step']:.2f} ms "
                f"per agent-step (agents), {row['swarm_cpu_ms_per_agent_step']:.2f} (whole swarm), "
                f"SI {row['final_si']:.4f}, {row['total_moves']} moves  [{row['command']}]",
                flush=True,
            )
    summary = {}
    for mode in ("tls", "tcp"):
        mine = [r for r in runs if r["mode"] == mode]
        summary[mode] = {
            k: statistics.median(r[k] for r in mine)
            for k in ("steps_per_s", "cpu_ms_per_agent_step", "swarm_cpu_ms_per_agent_step")
        }
    tls, tcp = summary["tls"], summary["tcp"]
    print(
        f"\nmedian of {args.rounds}: TLS+ACL {tls['steps_per_s']:.2f} steps/s, {tls['cpu_ms_per_agent_step']:.2f} ms "
        f"({tls['swarm_cpu_ms_per_agent_step']:.2f} whole swarm); plain tcp {tcp['steps_per_s']:.2f} steps/s, "
        f"{tcp['cpu_ms_per_agent_step']:.2f} ms ({tcp['swarm_cpu_ms_per_agent_step']:.2f}); "
        f"steps/s {100 * (tls['steps_per_s'] / tcp['steps_per_s'] - 1):+.1f} %, agents' CPU "
        f"{100 * (tls['cpu_ms_per_agent_step'] / tcp['cpu_ms_per_agent_step'] - 1):+.1f} %",
        flush=True,
    )
    policy: list[dict] = []
    if args.acl_sizes:
        cmd = [sys.executable, __file__, "--policy-probe", str(tmp / "policy"), *map(str, args.acl_sizes)]
        done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
        if done.returncode != 0:
            raise RuntimeError(f"policy probe failed: {done.stderr[-2000:]}")
        policy = json.loads(done.stdout.strip().splitlines()[-1])
        print("\nlink and policy size (agent subjects; 0: no policy) against the router:")
        for p in policy:
            print(
                f"  {p['link']} {p['agent_subjects']:5d} agents ({p['policy_json_bytes'] / 1e6:5.2f} MB of JSON): router start "
                f"{p['router_start_ms']:7.1f} ms, session open {p['session_open_ms']:6.1f} ms, put round trip "
                f"{p['round_trip_us_median']:6.0f} us (median), {p['puts_per_s']:8.0f} puts/s",
                flush=True,
            )
    Path(args.json).write_text(
        json.dumps({"machine": dict(machine()), "runs": runs, "median": summary, "policy": policy}, indent=1)
    )
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
