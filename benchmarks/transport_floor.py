"""What the transport alone costs an agent-step on this machine: the floor under
docs/scaling.md's CPU per agent-step.

A swarm of null agents, one process each, through one zenoh router on 127.0.0.1 (plain tcp,
bus.router_config and bus.client_config as run_swarm --insecure uses them), with the step's
messages and their order but none of the work: a world process puts each agent's tick
(`tick/<i>`) and a cue for a pheromone-server process, which puts each agent's window
(`sense/<i>`); an agent, once it has both, puts its priority on `coord/<i>`, and once it has
heard its `--neighbours` neighbours' (on a ring: i±1, i±2, ...), its intent; the world
starts the next step when every intent is in. Payloads are zero bytes of the sizes a
65-agent sirl swarm sends (a tick 218 B, a window 188 B, a priority 32 B, an intent 40 B),
headed by the step. Each callback runs in zenoh's thread, as transport.bus.drive's do, and
does nothing but count and put. CPU is every process's, the router's (this one) included, read from
/proc over `--steps` steps after `--warmup` steps, with the times an agent's threads went
to sleep (each a wake-up; benchmarks/thread_cpu.py counts the same in a real swarm).

How the priorities are keyed, to tell what the swarm's own keys cost the router
(docs/scaling.md): `--coord exact` puts agent i's on `coord/<i>` and its neighbours subscribe
to that key; `--coord wildcard` puts it on `coord/<i>/<i>` and they subscribe to `coord/<i>/*`,
as a swarm's agents subscribe to `coord/<row>/<col>/*` for the sender's id. `--churn N`: each
agent declares N subscriptions and withdraws N a step (keyed as `--coord`, from a pool of as
many keys as agents that nobody puts on), as a swarm's agents follow their cells. `--anchor`:
each agent also subscribes to its own priority's key, remote puts only (none come), which makes
that key one of the router's resources.

  .venv/bin/python benchmarks/transport_floor.py [--agents 65 119 179] [--neighbours 4] [--steps 200] [--warmup 20]
      [--coord exact|wildcard] [--churn N] [--anchor]
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import sys
import threading
import time
from collections import Counter, deque
from pathlib import Path
from typing import NamedTuple

import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.swarm_bench import machine  # noqa: E402
from transport import bus  # noqa: E402

TICK_B, WINDOW_B, COORD_B, INTENT_B = 218, 188, 32, 40
HZ = os.sysconf("SC_CLK_TCK")
STALL_S = 60.0


def payload(step: int, size: int) -> bytes:
    return step.to_bytes(4, "little") + bytes(size - 4)


def step_of(sample: zenoh.Sample) -> int:
    return int.from_bytes(sample.payload.to_bytes()[:4], "little")


def on(session: zenoh.Session, key: str, callback) -> zenoh.Subscriber:
    return session.declare_subscriber(key, zenoh.handlers.Callback(callback, indirect=False))


def put(session: zenoh.Session, key: str, data: bytes) -> None:
    session.put(key, data, congestion_control=bus.BLOCK, express=False)  # as bus.Node.put


class Keying(NamedTuple):
    """How priorities are keyed (`--coord`, `--churn`, `--anchor`)."""

    coord: str
    churn: int
    anchor: bool

    def put_key(self, agent: int) -> str:
        return f"floor/coord/{agent}" if self.coord == "exact" else f"floor/coord/{agent}/{agent}"

    def sub_key(self, agent: int | str) -> str:
        """A subscription to `agent`'s priority (or to a key of --churn's pool)."""
        return f"floor/coord/{agent}" if self.coord == "exact" else f"floor/coord/{agent}/*"


def agent(endpoint: str, me: int, n: int, k: int, keying: Keying, ready) -> None:
    """Priority once its tick and window are in, intent once its k neighbours' priorities are."""
    s = zenoh.open(bus.client_config(endpoint))
    lock = threading.Lock()
    have = {"tick": -1, "sense": -1}
    sent, acted = [-1], [-1]
    heard: Counter[int] = Counter()  # priorities heard, by step
    churned: deque[zenoh.Subscriber] = deque()  # --churn: the subscriptions declared and not yet withdrawn

    def advance() -> None:
        t = have["tick"]
        if t == have["sense"] and sent[0] < t:
            put(s, keying.put_key(me), payload(t, COORD_B))
            for j in range(keying.churn):  # after the put, as a moving agent subscribes
                pool = f"churn/{(me + 7 * t + j) % n}"  # n keys subscribed in turn, as a grid's cells are
                churned.append(on(s, keying.sub_key(pool), lambda _: None))
                if len(churned) > 2 * keying.churn:
                    churned.popleft().undeclare()
            sent[0] = t
        if sent[0] == t and acted[0] < t and heard[t] >= k:
            put(s, f"floor/intent/{me}", payload(t, INTENT_B))
            acted[0] = t
            del heard[t]

    def arrived(kind: str):
        def callback(sample: zenoh.Sample) -> None:
            with lock:
                if kind == "coord":
                    heard[step_of(sample)] += 1
                else:
                    have[kind] = step_of(sample)
                advance()

        return callback

    offsets = [d for j in range(1, k // 2 + 2) for d in (j, -j)][:k]
    subs = [on(s, f"floor/tick/{me}", arrived("tick")), on(s, f"floor/sense/{me}", arrived("sense"))]
    subs += [on(s, keying.sub_key((me + d) % n), arrived("coord")) for d in offsets]
    if keying.anchor:
        ignore: zenoh.handlers.Callback[zenoh.Sample] = zenoh.handlers.Callback(lambda _: None, indirect=False)
        subs.append(s.declare_subscriber(keying.put_key(me), ignore, allowed_origin=zenoh.Locality.REMOTE))
    ready.release()
    threading.Event().wait()  # until terminated


def pheromone_server(endpoint: str, n: int, ready) -> None:
    s = zenoh.open(bus.client_config(endpoint))

    def cue(sample: zenoh.Sample) -> None:
        window = payload(step_of(sample), WINDOW_B)
        for i in range(n):
            put(s, f"floor/sense/{i}", window)

    sub = on(s, "floor/tick", cue)  # noqa: F841 (held)
    ready.release()
    threading.Event().wait()


def world(endpoint: str, n: int, steps: int, go, done) -> None:
    s = zenoh.open(bus.client_config(endpoint))
    intents = [0]
    arrived = threading.Condition()

    def intent(sample: zenoh.Sample) -> None:
        with arrived:
            intents[0] += 1
            arrived.notify()

    sub = on(s, "floor/intent/*", intent)  # noqa: F841 (held)
    go.wait()
    for t in range(steps):
        tick = payload(t, TICK_B)
        put(s, "floor/tick", tick)
        for i in range(n):
            put(s, f"floor/tick/{i}", tick)
        want = n * (t + 1)
        with arrived:
            arrived.wait_for(lambda: intents[0] >= want)  # noqa: B023 (called before the loop goes on)
        done.value = t + 1
    threading.Event().wait()  # read by /proc until terminated


def cpu_s(pid: int) -> float:
    """As deploy.run_swarm.cpu_s, which is not imported: every forkserver child imports this
    module, and a null agent should not carry the launcher's imports."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / HZ


def by_role(roles: dict[str, list[int]]) -> dict[str, float]:
    return {role: sum(map(cpu_s, pids)) for role, pids in roles.items()}


def sleeps(pids: list[int]) -> int:
    """Times the threads of `pids` went to sleep (voluntary context switches): one wake-up each."""
    total = 0
    for pid in pids:
        for tid in os.listdir(f"/proc/{pid}/task"):
            try:
                status = Path(f"/proc/{pid}/task/{tid}/status").read_text()
            except FileNotFoundError:  # a thread that ended since the listing (zenoh's come and go)
                continue
            total += int(status.split("voluntary_ctxt_switches:")[1].split()[0])
    return total


def until(step: int, done, procs: list) -> None:
    """Until the world has finished `step` steps; SystemExit naming a process that ended, or
    after STALL_S with no step (a step waits for every agent)."""
    last, since = done.value, time.monotonic()
    while done.value < step:
        if gone := [p.name for p in procs if not p.is_alive()]:
            raise SystemExit(f"{len(gone)} processes ended at step {done.value}: {', '.join(gone[:5])}")
        if done.value != last:
            last, since = done.value, time.monotonic()
        elif time.monotonic() - since > STALL_S:
            raise SystemExit(f"no step for {STALL_S:.0f} s after step {done.value}")
        time.sleep(0.01)


def measure(n: int, k: int, steps: int, warmup: int, keying: Keying) -> dict:
    ctx = multiprocessing.get_context("forkserver")
    endpoint = f"tcp/127.0.0.1:{bus.free_port()}"
    with zenoh.open(bus.router_config([endpoint])):
        ready, go, done = ctx.Semaphore(0), ctx.Event(), ctx.Value("i", 0)
        procs = [
            ctx.Process(target=agent, args=(endpoint, i, n, k, keying, ready), name=f"agent-{i}", daemon=True)
            for i in range(n)
        ]
        procs.append(
            ctx.Process(target=pheromone_server, args=(endpoint, n, ready), name="pheromone-server", daemon=True)
        )
        procs.append(ctx.Process(target=world, args=(endpoint, n, warmup + steps, go, done), name="world", daemon=True))
        try:
            for p in procs:
                p.start()
            for _ in range(n + 1):
                if not ready.acquire(timeout=120):
                    raise SystemExit(f"{n} agents: not all joined within 120 s")
            time.sleep(1.0)  # their subscriptions reach the router
            go.set()
            pids = [p.pid for p in procs if p.pid is not None]
            roles = {"agents": pids[:n], "world and pheromone server": pids[n:], "router": [os.getpid()]}
            until(warmup, done, procs)
            c0, t0, z0 = by_role(roles), time.monotonic(), sleeps(roles["agents"])
            until(warmup + steps, done, procs)
            wall, c1, z1 = time.monotonic() - t0, by_role(roles), sleeps(roles["agents"])
        finally:
            for p in procs:
                p.terminate()
            for p in procs:
                p.join(timeout=10)
    ms = {role: 1000 * (c1[role] - c0[role]) / (n * steps) for role in roles}
    return {
        "agents": n,
        "neighbours": k,
        "steps_per_s": steps / wall,
        "agent_sleeps_per_agent_step": (z1 - z0) / (n * steps),
        "cpu_ms_per_agent_step": sum(ms.values()),
        "by_role": ms,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agents", nargs="+", type=int, default=[65, 119, 179])
    ap.add_argument("--neighbours", type=int, default=4, help="priorities each agent waits for in a step")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--coord", choices=["exact", "wildcard"], default="exact", help="how priorities are keyed")
    ap.add_argument("--churn", type=int, default=0, help="subscriptions each agent declares and withdraws a step")
    ap.add_argument("--anchor", action="store_true", help="each agent also subscribes to its own priority's key")
    args = ap.parse_args(argv)
    if args.neighbours < 0 or min(args.agents) <= args.neighbours:
        ap.error(f"--neighbours {args.neighbours}: between 0 and one less than the smallest --agents")
    if args.churn < 0:
        ap.error(f"--churn {args.churn}: at least 0")
    keying = Keying(args.coord, args.churn, args.anchor)
    multiprocessing.set_forkserver_preload(["zenoh", "transport.bus"])
    print(machine(), "·", " ".join([sys.executable, *sys.argv]), flush=True)
    for n in args.agents:
        r = measure(n, args.neighbours, args.steps, args.warmup, keying)
        print(
            f"  {n:5d} null agents, {args.neighbours} neighbours: {r['steps_per_s']:.2f} steps/s, "
            f"{r['cpu_ms_per_agent_step']:.3f} ms CPU per agent-step, all processes ("
            + ", ".join(f"{role} {ms:.3f}" for role, ms in r["by_role"].items())
            + f"); an agent's threads slept {r['agent_sleeps_per_agent_step']:.1f} times an agent-step",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
