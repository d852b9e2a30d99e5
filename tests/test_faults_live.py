"""One test per fault with real processes on 127.0.0.1 (the fault table of docs/faults.md):
a service killed and restarted, the launcher killed, an agent frozen, an observer that
blocks. Each checks that the swarm goes on and that the report says what happened."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import pytest
from test_distributed import PY, ROOT, swarm  # noqa: F401 - the fixture

from deploy import run_swarm

BLOCKED_TAP = """
import sys, threading, time
from transport import bus
session = bus.connect(bus.read_endpoint(sys.argv[1]), 10)
session.declare_subscriber("sirl/" + sys.argv[1] + "/**", lambda sample: time.sleep(3600))
print("subscribed", flush=True)
threading.Event().wait()
"""


def pids(s) -> dict:
    """(role, id) -> pid of every process of the swarm, from swarmctl ps."""
    return {(p["role"], p.get("id")): p["pid"] for p in json.loads(s.ctl("ps", "--json"))}


def restarted(s, service: str, killed: int, timeout: float) -> None:
    """Until swarmctl ps shows `service` again under a pid other than `killed`."""
    deadline = time.monotonic() + timeout
    while pids(s).get((service, None)) in (None, killed):
        assert time.monotonic() < deadline and s.proc.poll() is None, f"{service} not restarted within {timeout} s"
        time.sleep(0.2)


def descendant(pid: int, title: str) -> int | None:
    """The pid of a process titled `title` whose parent or grandparent (the forkserver) is `pid`."""
    parents = {}
    for entry in os.listdir("/proc"):
        try:
            parents[int(entry)] = int(open(f"/proc/{entry}/stat").read().rsplit(")", 1)[1].split()[1])
        except (ValueError, OSError):
            continue
    for child, parent in parents.items():
        try:
            named = open(f"/proc/{child}/cmdline", "rb").read().split(b"\0")[0].decode(errors="replace") == title
        except OSError:
            continue
        if named and pid in (parent, parents.get(parent)):
            return child
    return None


def forkserver_of(launcher: int) -> int:
    """The pid of the launcher's forkserver: its child running multiprocessing.forkserver."""
    for entry in filter(str.isdigit, os.listdir("/proc")):
        try:
            parent = int(open(f"/proc/{entry}/stat").read().rsplit(")", 1)[1].split()[1])
            if parent == launcher and b"forkserver" in open(f"/proc/{entry}/cmdline", "rb").read():
                return int(entry)
        except (OSError, ValueError):
            continue
    raise AssertionError(f"no forkserver under launcher {launcher}")


def one_agent_per_cell(report: dict) -> bool:
    return all(len({(r, c) for _, r, c in step}) == len(step) for step in report["positions"])


def alive(pid: int) -> bool:
    try:
        return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.parametrize("service", ["world", "pheromone_server", "virtual_agent"])
def test_a_killed_service_is_restarted_and_the_swarm_goes_on(swarm, service):  # noqa: F811
    s = swarm(100000, "--record", every=5)
    s.wait_step(15)
    killed = pids(s)[service, None]
    os.kill(killed, signal.SIGKILL)
    restarted(s, service, killed, 30)  # a swarm of 18 makes 30 steps before the restart
    s.wait_step(s.step + 30, timeout=60)
    report = s.interrupt(snapshot=False)
    kinds = [(e["kind"], e.get("process")) for e in report["timeline"]]
    assert ("exited", service) in kinds and ("restarted", service) in kinds
    assert report["restarts"][service] == 1 and one_agent_per_cell(report)
    assert len(report["si"]) == report["last_step"]  # by step, a restarted world's first tick (no SI) too
    ids = [sorted(i for i, _, _ in step) for step in report["positions"]]
    assert ids[-1] == list(range(18))  # nobody forgotten, nobody twice


@pytest.mark.parametrize("service", ["world", "virtual_agent"])
def test_a_service_killed_during_the_start_up_is_restarted_at_once(swarm, service):  # noqa: F811
    """Killed while the agents are forked: the launcher supervised only once they all were, so
    each batch of joiners waited JOIN_WAIT_S for the swarm's info (or weights) first, and
    swarmctl went unanswered meanwhile."""
    s = swarm(100000, "--record", "--method", "sirl", every=5)  # a sirl agent needs both to join
    while (killed := descendant(s.proc.pid, f"sirl-{service}")) is None:  # swarmctl ps would come too late
        assert s.proc.poll() is None
        time.sleep(0.01)
    os.kill(killed, signal.SIGKILL)
    t0 = time.monotonic()
    assert s.ctl("add", "1").startswith("added 18")
    restarted(s, service, killed, 30)
    assert time.monotonic() - t0 < run_swarm.JOIN_WAIT_S / 2  # before: after JOIN_WAIT_S for each batch of joiners
    s.wait_step(10, timeout=60)
    report = s.interrupt(snapshot=False)
    assert report["restarts"][service] == 1 and report["final_agents"] == 19


def ignores_sigint(pid: int) -> bool:
    with open(f"/proc/{pid}/status") as status:
        mask = next(line.split()[1] for line in status if line.startswith("SigIgn:"))
    return bool(int(mask, 16) & 1 << (signal.SIGINT - 1))


def test_a_killed_forkserver_kills_nobody_and_the_launcher_still_forks(swarm):  # noqa: F811
    """Every child's exit reached the launcher through the forkserver's pipe: killed, it made
    every running child look dead, and each service was started twice. The launcher watches each
    child through a pidfd: nobody is taken for dead, and multiprocessing starts a new forkserver
    for the next agent."""
    s = swarm(100000, "--record", every=5)
    s.wait_step(10)
    forkserver = forkserver_of(s.proc.pid)
    os.kill(forkserver, signal.SIGKILL)
    s.wait_step(s.step + 10)
    os.kill(pids(s)["agent", 3], signal.SIGKILL)
    assert s.ctl("add", "1").startswith("added 18")
    deadline = time.monotonic() + 60
    while ("agent", 18) not in pids(s):
        assert time.monotonic() < deadline, "agent 18 not forked by a new forkserver"
        time.sleep(0.2)
    assert ignores_sigint(pids(s)["agent", 18])  # the new forkserver's child: a Ctrl-C is the launcher's
    s.wait_step(s.step + 10)
    report = s.interrupt(snapshot=False)
    exited = [e["process"] for e in report["timeline"] if e["kind"] == "exited"]
    assert exited == ["agent-3"] and sum(report["restarts"].values()) == 0 and report["final_agents"] == 18


def test_a_frozen_service_is_listed_silent(swarm):  # noqa: F811
    """swarmctl ps listed a frozen agent as silent but left a frozen service out altogether."""
    s = swarm(100000, every=5)
    s.wait_step(5)
    world = pids(s)["world", None]
    os.kill(world, signal.SIGSTOP)
    try:
        listed = {p["process"]: p for p in json.loads(s.ctl("ps", "--json"))}
    finally:
        os.kill(world, signal.SIGCONT)
    assert listed["world"]["state"] == "silent" and listed["world"]["pid"] is None
    assert listed["pheromone_server"]["state"] == "running"
    s.interrupt(snapshot=False)


def test_a_stopped_launcher_is_in_the_report(swarm):  # noqa: F811
    """SIGSTOP of the launcher stops its router with it while the world steps on alone. The
    report said nothing of it, and the launcher refused the world's first tick after it as a
    step too far ahead."""
    s = swarm(100000, "--record", every=5)
    s.wait_step(10)
    os.kill(s.proc.pid, signal.SIGSTOP)
    time.sleep(4.0)
    os.kill(s.proc.pid, signal.SIGCONT)
    s.wait_step(s.step + 10, timeout=60)
    report = s.interrupt(snapshot=False)
    (stopped,) = [e for e in report["timeline"] if e["kind"] == "stopped"]
    assert stopped["process"] == "launcher" and 3.5 <= stopped["seconds"] <= 5.0, stopped
    assert report["message_load"]["dropped"] == 0 and len(report["si"]) == report["last_step"]


def test_a_death_just_before_ctrl_c_is_in_the_report(swarm):  # noqa: F811
    """The launcher looks for ended children every half second, and once more as it stops."""
    s = swarm(100000, every=5)
    s.wait_step(10)
    killed = pids(s)["agent", 5]
    os.kill(killed, signal.SIGKILL)
    while os.path.exists(f"/proc/{killed}"):  # until its parent, the forkserver, has reaped it
        time.sleep(0.01)
    time.sleep(0.1)  # and told the launcher: still well within the launcher's half second
    report = s.interrupt(snapshot=False)
    assert {"process": "agent-5", "pid": killed, "code": -9}.items() <= next(
        e for e in report["timeline"] if e["kind"] == "exited"
    ).items()


def test_nothing_outlives_a_killed_launcher(swarm):  # noqa: F811
    s = swarm(100000, every=5)
    s.wait_step(10)
    children = [p for p in s.session_processes() if p != s.proc.pid]
    assert len(children) >= 18 + 3
    os.kill(s.proc.pid, signal.SIGKILL)
    deadline = time.monotonic() + 10
    while any(alive(p) for p in children):
        assert time.monotonic() < deadline, [p for p in children if alive(p)]
        time.sleep(0.1)
    out = subprocess.run([PY, "-m", "deploy.swarmctl", "--swarm", s.name, "ls"], cwd=ROOT, capture_output=True,
                         text=True, timeout=30)  # fmt: skip
    assert out.returncode == 2 and "is gone" in out.stderr, out.stderr


@pytest.mark.parametrize("evict_after", [3, 2])
def test_a_frozen_agent_is_evicted_and_nobody_waits_for_it(swarm, evict_after):  # noqa: F811
    """run_swarm.py passes the world's --evict-after on (and --step-deadline: it had neither)."""
    s = swarm(100000, "--record", "--evict-after", str(evict_after), "--step-deadline", "1.2", every=5)
    s.wait_step(15)
    frozen = pids(s)["agent", 3]
    os.kill(frozen, signal.SIGSTOP)
    try:
        s.wait_step(s.step + 30, timeout=30)  # 3 slow steps (the deadline), then the usual pace
    finally:
        os.kill(frozen, signal.SIGCONT)
    report = s.interrupt(snapshot=False)
    mine = [e["kind"] for e in report["timeline"] if e.get("id") == 3 and e["kind"] in ("missed", "left")]
    assert mine == ["missed"] * evict_after + ["left"], mine
    assert 3 not in {i for i, _, _ in report["positions"][-1]} and one_agent_per_cell(report)


def test_a_blocked_observer_does_not_stop_the_swarm(swarm):  # noqa: F811
    """A foreign subscriber to every key whose callback never returns: the router cuts its link
    after 1 s (with zenoh's default 5 s, steps of 10 s were seen at 65 agents)."""
    s = swarm(100000, "--shape", "1", every=1)  # 65 agents: traffic enough to fill the tap's queue
    s.wait_step(10, timeout=120)
    tap = subprocess.Popen([PY, "-c", BLOCKED_TAP, s.name], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert tap.stdout is not None and tap.stdout.readline().strip() == "subscribed"
        first, last, seen, gap = s.step, time.monotonic(), s.step, 0.0
        end = last + 25
        while time.monotonic() < end:
            if s.step != seen:
                gap, last, seen = max(gap, time.monotonic() - last), time.monotonic(), s.step
            time.sleep(0.02)
    finally:
        tap.kill()
        tap.wait(10)
    s.interrupt(snapshot=False)
    assert seen - first > 50 and gap < 4.0, (seen - first, gap)


def test_a_service_that_cannot_stay_up_ends_the_run_with_its_report(swarm):  # noqa: F811
    s = swarm(100000, every=5)
    s.wait_step(10)
    for restarts in range(4):  # the 4th death within a minute of the 3rd restart is one too many
        pid = pids(s)["pheromone_server", None]
        os.kill(pid, signal.SIGKILL)
        if restarts < 3:
            restarted(s, "pheromone_server", pid, 20)
    assert s.proc.wait(30) == 2
    report = json.loads(s.report.read_text())
    assert report["restarts"]["pheromone_server"] == 3 and "4th death within 60 s" in report["ended"], report["ended"]
    assert "error:" in "".join(s.lines[-3:])
