"""How a swarm's processes run (transport.bus.tune_process, keep_thread_state), on real zenoh
sessions on loopback: SCHED_BATCH and the `app` runtime handed over to `rx` from the first
session on, a user's own ZENOH_RUNTIME kept, and zenoh's callback threads keeping their Python
thread state from one sample to the next."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from transport import bus, wire

ROOT = Path(__file__).resolve().parents[1]

# a process of ours: its first session, then each of its threads' name and scheduling policy
THREADS = """
import json, os, sys, time
from transport import bus
with bus.connect(sys.argv[1], 10):
    time.sleep(0.3)
    threads = {}
    for tid in os.listdir("/proc/self/task"):
        name = open(f"/proc/self/task/{tid}/comm").read().strip()
        threads[f"{name} {tid}"] = os.sched_getscheduler(int(tid))
    print(json.dumps({"runtime": os.environ.get("ZENOH_RUNTIME"), "threads": threads}))
"""

pytestmark = pytest.mark.skipif(not hasattr(os, "SCHED_BATCH"), reason="SCHED_BATCH is Linux's")


def threads_of_a_process(endpoint: str, runtime: str | None) -> dict:
    """What THREADS prints, in a process whose ZENOH_RUNTIME is `runtime` (None: unset)."""
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"} | {"PYTHONPATH": str(ROOT)}
    if runtime is not None:
        env["ZENOH_RUNTIME"] = runtime
    out = subprocess.run(
        [sys.executable, "-c", THREADS, endpoint], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


@pytest.fixture
def endpoint():
    where = f"tcp/127.0.0.1:{bus.free_port()}"
    with zenoh.open(bus.router_config([where])):
        yield where


def test_a_process_runs_batched_with_the_app_runtime_handed_over(endpoint):
    got = threads_of_a_process(endpoint, None)
    assert got["runtime"] == bus.RUNTIME
    zenoh_threads = {t: policy for t, policy in got["threads"].items() if t.split("-")[0] in ("rx", "tx", "net", "app")}
    assert any(t.startswith("rx-") for t in zenoh_threads), got
    assert not any(t.startswith("app-") for t in zenoh_threads), got  # handed over to rx
    assert set(zenoh_threads.values()) == {os.SCHED_BATCH}, got


def test_a_users_own_zenoh_runtime_is_kept(endpoint):
    got = threads_of_a_process(endpoint, "(rx: (worker_threads: 3))")
    assert got["runtime"] == "(rx: (worker_threads: 3))"
    names = [t.split()[0] for t in got["threads"]]
    assert {"rx-0", "rx-1", "rx-2"} <= set(names) and any(n.startswith("app-") for n in names), names


def test_zenoh_callback_threads_keep_their_python_thread_state(endpoint):
    """A `threading.local` set in one callback is still there in the next one on that thread:
    CPython made a new thread state for every call before (keep_thread_state)."""
    with zenoh.open(bus.client_config(endpoint, 10)) as s1, zenoh.open(bus.client_config(endpoint, 10)) as s2:
        node = bus.Node("tap-tuning", "tuning", session=s1)
        mine, kept, calls, done = threading.local(), [], [], threading.Event()

        def deliver(item) -> None:
            kept.append(getattr(mine, "here", False))
            mine.here = True
            calls.append(item)
            if len(calls) == 50:
                done.set()

        node.deliver = deliver
        key = node.keys.event("tuning")
        node.listen(key, "tuning", wire.Event)
        time.sleep(0.3)
        for _ in range(50):
            s2.put(key, b"x")
            time.sleep(0.002)
        assert done.wait(10), len(calls)
        threads = len(bus._kept)
        assert sum(kept) >= 50 - threads, (kept, threads)  # only each thread's first call is new
