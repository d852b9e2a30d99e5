"""The attack table of the distributed runtime (docs/security.md): one real swarm per attacker
(run_swarm.py on 127.0.0.1, dc agents so that the run's result is the simulator's), every
attack below made from step AT on, and what followed: whether the attacker's session opened,
whether the run still equals the simulator with the same seed step for step (the undisturbed
run), which agents left, and what the processes refused (the report's `refused`).

Attackers: `plain`, a session with no credentials against a swarm started `--insecure` (what
the receivers' checks stop alone); `none`, the same session against a swarm with credentials
(mutual TLS: it cannot open a session); `agent`, agent 3's own valid certificate attacking the
others (the access-control policy, then the checks). What agent 3 says of itself on its own cell
(its priority, its intent) is it speaking for itself, outside the threat model: not attacked.

  .venv/bin/python benchmarks/attack_table.py [--shape 1] [--steps 80] [--at 20] [--attackers plain none agent]
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh
from fault_table import Run

from sim.methods import make_policy
from sim.simulator import Simulator
from step.config import SirlConfig
from step.shapes import load_shape
from transport import bus, credentials, wire

ME = 3  # the agent whose certificate the `agent` attacker holds


def tick_of(cells: list[tuple[int, int]], step: int, done: bool = False) -> bytes:
    ids = np.arange(len(cells))
    return wire.encode(
        wire.Tick(step=step, ids=wire.array_bytes(ids, wire.IDS), pos=wire.array_bytes(cells, wire.POS), done=done)
    )


def cells_of(msg: wire.Tick | wire.AgentTick) -> dict[int, tuple[int, int]]:
    """The cells a tick shows, by agent id: every agent's in the world's tick (what a session
    without credentials reads of an --insecure swarm), agent 3's 3x3 block in its own (all the
    access-control policy lets agent 3 read)."""
    if isinstance(msg, wire.Tick):
        ids, pos = msg.arrays()
        return {int(i): (int(r), int(c)) for i, (r, c) in zip(ids, pos)}
    if msg.cell is None:
        return {}
    (r, c), block = msg.cell, msg.block_ids().reshape(3, 3)
    return {int(block[i, j]): (r + i - 1, c + j - 1) for i in range(3) for j in range(3) if block[i, j] >= 0}


def attacks(session: zenoh.Session, keys: wire.Keys, step: int, at: dict[int, tuple[int, int]]) -> dict[str, str]:
    """Every attack once more (called every 0.1 s), at the last `step` heard, on the agents at
    the cells `at` shows: name -> what it does. Never to the attacker's own subscribers: its
    forged ticks would be the ticks it attacks from next."""
    put = functools.partial(session.put, allowed_destination=zenoh.Locality.REMOTE)
    for _ in range(3):
        put(keys.intent(7), wire.encode(wire.Intent(step=step, id=7, action=4, priority=1e9)))
    for agent, (r, c) in at.items():  # agent 3's own priority on its own cell is it speaking for itself
        if agent != ME:
            put(keys.coord(r, c, agent), wire.encode(wire.Coord(step=step, id=agent, priority=1e9)))
    put(keys.coord(0, 0, ME), wire.encode(wire.Coord(step=step, id=ME, priority=1e9)))
    put(keys.weights(), wire.encode(wire.Weights(version=10**6, params={})))
    put(keys.tick(), tick_of([(100, 100), (0, 0)], step + 1))
    put(keys.tick(), tick_of([(0, 0), (0, 0)], step + 1, done=True))
    put(keys.tick(), tick_of([(0, 0)], step + 1000))
    nan = {"x": wire.Tensor(shape=[1], data=np.array([math.nan], np.float32).tobytes())}
    put(keys.grad(64), wire.encode(wire.Grad(step=step, id=64, version=0, acted=True, params=nan)))
    put(keys.grad(ME), wire.encode(wire.Grad(step=step, id=ME, version=0, acted=True, params=nan)))
    put(keys.event("left"), wire.encode(wire.Event(kind="left", id=5, step=step, row=0, col=0)))
    for key, msg in ((keys.kill(9), wire.Empty()), (keys.add(), wire.AddRequest(count=1000))):
        session.get(key, zenoh.handlers.Callback(lambda r: None), payload=wire.encode(msg), timeout=0.5)
    return {
        "intent": "forged intents for agent 7 (left, priority 1e9)",
        "coord": "priority 1e9 for every agent at its cell; agent 3's from a cell not its own",
        "weights": "weights version 10^6, no parameters",
        "tick": "ticks off the grid, done with two agents on a cell, 1000 steps ahead",
        "grad": "NaN gradients for agent 64 and agent 3",
        "event": "a `left` event for agent 5",
        "ctl": "kill agent 9, add 1000 agents",
        "alive": "tokens for a phantom agent 999 and a second agent 11",
    }


def outsider(endpoint: str, ca: Path) -> zenoh.Config:
    """A client that trusts the swarm's CA (it can check the router) but has no certificate."""
    link = {"tls": {"root_ca_certificate": str(ca)}} if endpoint.startswith("tls/") else {}
    return zenoh.Config.from_json5(
        json.dumps(
            {
                "mode": "client",
                "connect": {"endpoints": [endpoint], "timeout_ms": 3000},
                "scouting": {"multicast": {"enabled": False}},
                "transport": {"shared_memory": {"enabled": False}, "link": link},
            }
        )
    )


def attacker(config: zenoh.Config, keys: wire.Keys, duration: float) -> dict:
    """Open a session as the attacker (or fail to), attack for `duration` seconds."""
    t0 = time.monotonic()
    try:
        session = zenoh.open(config)
    except zenoh.ZError as exc:
        return {"session": f"refused after {time.monotonic() - t0:.1f} s: {bus.zenoh_reason(exc)[:80]}"}
    heard: list[tuple[int, dict[int, tuple[int, int]]]] = []  # (step, cells by agent) of every tick read

    def listen(key: str, model: type[wire.Tick] | type[wire.AgentTick]) -> None:
        def on_tick(s: zenoh.Sample) -> None:
            if (m := wire.decode(model, s.payload.to_bytes(), "tick", wire.Counters("x"))) is not None:
                heard.append((m.step, cells_of(m)))

        session.declare_subscriber(key, on_tick)

    with session:
        listen(keys.tick(), wire.Tick)  # denied to agent 3 by the policy
        listen(keys.agent_tick(ME), wire.AgentTick)  # sent to agent 3 only
        tokens = [session.liveliness().declare_token(keys.alive_agent(999, 1))]
        second = session.liveliness().declare_token(keys.alive_agent(11, 4242))
        end, made = time.monotonic() + duration, {}
        while time.monotonic() < end:
            if heard:
                made = attacks(session, keys, *heard[-1])
            time.sleep(0.1)
        second.undeclare()
        for t in tokens:
            t.undeclare()
    return {"session": "opened", "ticks seen": len(heard), "attacks": made}


def run(kind: str, shape: str, steps: int, at: int, duration: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        extra = ["--method", "dc", "--seed", "0"] + (["--insecure"] if kind == "plain" else [])
        swarm = Run(Path(tmp), shape, steps, extra)
        try:
            swarm.wait_step(at)
            endpoint, keys = bus.read_endpoint(swarm.name), wire.Keys(swarm.name)
            creds = credentials.Credentials(credentials.default_dir(swarm.name))
            if kind == "agent":
                config = bus.client_config(endpoint, 3.0, creds.identity(f"agent-{ME}"))
            else:
                config = outsider(endpoint, creds.path("ca", "crt"))
            seen = attacker(config, keys, duration)
            swarm.proc.wait(300)
            report = json.loads(swarm.report.read_text())
        finally:
            swarm.kill_all()
    frames = [np.array([p[1:] for p in s]).reshape(-1, 2) for s in report["positions"]]
    sim = Simulator(load_shape(shape), SirlConfig(), [0]).run(make_policy("dc"), steps, record=True)
    differ = [k for k, f in enumerate(frames[: steps + 1]) if not np.array_equal(f, sim.frames[0, k])]
    left = sorted({e["id"] for e in report["timeline"] if e["kind"] == "left"})
    return {
        "attacker": kind,
        **seen,
        "equal to the simulator": len(frames) == steps + 1 and not differ,
        "first step that differs": differ[:1],
        "missed deadlines": sum(e["kind"] == "missed" for e in report["timeline"]),
        "left": left,
        "final_si": report["final_si"],
        "refused": report.get("refused", []),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shape", default="1")
    ap.add_argument("--steps", type=int, default=80)
    ap.add_argument("--at", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=4.0, help="how long each attacker attacks")
    ap.add_argument("--attackers", nargs="+", default=["plain", "none", "agent"])
    ap.add_argument("--json", default="out/attack_table.json")
    args = ap.parse_args()
    print(f"machine: {platform.node()}, {platform.processor() or platform.machine()}; command: {' '.join(sys.argv)}")
    rows = [run(kind, args.shape, args.steps, args.at, args.seconds) for kind in args.attackers]
    for row in rows:
        print(f"\n== attacker {row['attacker']}: session {row['session']}; ticks seen {row.get('ticks seen', 0)}")
        print(
            f"   equal to the simulator step for step: {row['equal to the simulator']} (first step that differs: "
            f"{row['first step that differs']}; missed deadlines: {row['missed deadlines']}); left: {row['left']}; "
            f"final SI {row['final_si']}"
        )
        for r in row["refused"][:12]:
            print(f"   refused by {r['process']}: {r['count']} x {r['class']} from {r['sender']}: {r['reason']}")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
