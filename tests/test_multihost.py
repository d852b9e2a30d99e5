"""A swarm across two hosts: two network namespaces joined by a veth pair, each with its own
loopback and its own zenoh router (docs/design.md §4). Host A runs run_swarm.py, whose embedded router
also listens on A's veth address; host B runs `python -m deploy.router` connected to it, and
three agents connected to B's router. Nothing leaves the machine: the link is a private veth.
Every link is mutual TLS with the swarm's credentials (one directory, which the namespaces share
as hosts would share copies), under the swarm's access-control policy.

Needs root and iproute2 (`ip netns`); skipped where they are missing.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from test_distributed import SMALL, frames_of, simulated

from transport.credentials import Credentials

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
A_IP, PORT = "10.78.0.1", 7447  # host A's end of its link to host B
# Longer than zenoh's 10 s lease, so that both routers have dropped their session before the
# link is back: a cut of 10 s ends just as C's lease runs out, and in about a third of full
# test runs A never listed C's agents again (docs/faults.md, "A host's link cut").
CUT_S = 15.0


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


def make_hosts(count: int):
    """`count` network namespaces: host A (index 0) and a veth pair from A to each other host,
    A at 10.78.<k>.1 and host k at 10.78.<k>.2; yields (names, start, link) where `link(k)` is
    host k's end of its link (to cut it)."""
    tag = uuid.uuid4().hex[:6]
    names = [f"sirl{chr(65 + k)}{tag}" for k in range(count)]
    made = []
    try:
        for ns in names:
            ip("netns", "add", ns)
            made.append(ns)
            ip("netns", "exec", ns, "ip", "link", "set", "lo", "up")
        for k in range(1, count):
            hub, end = f"va{k}{tag}", f"vb{k}{tag}"
            ip("link", "add", hub, "type", "veth", "peer", "name", end)
            for ns, dev, addr in ((names[0], hub, f"10.78.{k - 1}.1"), (names[k], end, f"10.78.{k - 1}.2")):
                ip("link", "set", dev, "netns", ns)
                ip("netns", "exec", ns, "ip", "addr", "add", f"{addr}/24", "dev", dev)
                ip("netns", "exec", ns, "ip", "link", "set", dev, "up")
    except (OSError, subprocess.SubprocessError) as exc:
        for ns in made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        pytest.skip(f"network namespaces unavailable here (need root and iproute2): {exc}")
    procs: list[subprocess.Popen] = []

    def start(ns: str, *cmd: str, **kw) -> subprocess.Popen:
        procs.append(
            subprocess.Popen(
                ["ip", "netns", "exec", ns, PY, *cmd],
                cwd=ROOT,
                start_new_session=True,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
                **kw,
            )
        )
        return procs[-1]

    try:
        yield names, start, lambda k: f"vb{k}{tag}"
    finally:
        for p in procs:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait(10)
        for ns in made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


@pytest.fixture
def hosts():
    for names, start, _ in make_hosts(2):
        yield names[0], names[1], start


@pytest.fixture
def three_hosts():
    yield from make_hosts(3)


def credentials(tmp_path: Path, name: str, agents) -> list[str]:
    """The swarm's credentials, with the certificates of the agents started by hand (run_swarm
    mints its own), and the option that hands them to a process."""
    made = Credentials(tmp_path / "creds").make(name, ["10.78.0.1", "10.78.1.1"])
    for i in agents:
        made.agent(i)
    return ["--credentials", str(made.dir)]


def ended(p: subprocess.Popen, within: float) -> tuple[int | None, str]:
    """`p`'s exit code, or None and its stderr if it has not exited `within` s (then killed)."""
    try:
        return p.wait(max(within, 0.1)), ""
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        return None, p.communicate(timeout=10)[1]


def listed(ns: str, name: str) -> set[int]:
    """Agent ids swarmctl sees, run from host `ns`."""
    out = subprocess.run(
        ["ip", "netns", "exec", ns, PY, "-m", "deploy.swarmctl", "--swarm", name, "ls"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
    )
    return {int(x) for x in re.findall(r"agent (\d+) pid", out.stdout)}


def test_swarm_spans_two_hosts(hosts, tmp_path):
    a, b, start = hosts
    (tmp_path / "small.txt").write_text(SMALL)
    name, report_path = f"m{uuid.uuid4().hex[:6]}", tmp_path / "report.json"
    creds = credentials(tmp_path, name, (100, 101, 102))
    swarm = start(
        a,
        "deploy/run_swarm.py",
        *creds,
        "--swarm",
        name,
        "--shape",
        f"txt:{tmp_path / 'small.txt'}",
        "--method",
        "dc",
        "--steps",
        "500",
        "--record",
        "--quiet",
        "--every",
        "5",
        "--listen",
        f"tls/{A_IP}:{PORT}",
        "--report",
        str(report_path),
    )
    start(b, "-m", "deploy.router", "--listen", f"tls/127.0.0.1:{PORT}", "--connect", f"tls/{A_IP}:{PORT}",
          "--swarm", name, *creds)  # fmt: skip
    remote = {
        i: start(
            b,
            "-m",
            "agent",
            "--connect",
            f"tls/127.0.0.1:{PORT}",
            "--swarm",
            name,
            "--id",
            str(i),
            "--method",
            "dc",
            *creds,
        )  # fmt: skip
        for i in (100, 101, 102)
    }

    deadline = time.monotonic() + 90
    while not {100, 101, 102} <= listed(a, name):
        assert swarm.poll() is None and time.monotonic() < deadline, swarm.stderr.read() if swarm.poll() else "late"
        time.sleep(0.5)
    time.sleep(2.0)
    os.kill(remote[101].pid, signal.SIGKILL)  # a remote agent dies: host A's world frees its cell
    assert swarm.wait(240) == 0, swarm.stderr.read()
    report = json.loads(report_path.read_text())
    steps = [{i: (r, c) for i, r, c in step} for step in report["positions"]]
    assert set(steps[-1]) == set(range(18)) | {100, 102}
    for i in (100, 102):  # placed, and moving: they act from host B
        cells = {s[i] for s in steps if i in s}
        assert len(cells) > 1, (i, cells)
    assert all(len(set(s.values())) == len(s) for s in steps)  # one agent per cell throughout
    # formed across hosts: the late joiners' arrival times vary, so the final SI does too
    # (0.5 to 0.6 seen); from a random start (about 0.2) it must rise well above it
    assert report["final_si"] > report["si"][0] + 0.2, report["si"][:: len(report["si"]) // 10]


def test_a_cut_host_link_leaves_the_other_hosts_going(three_hosts, tmp_path):
    """Three hosts, a router on each, agents on all three; host C's link is cut for CUT_S and
    restored. The swarm on A and B goes on stepping through the cut; C's agents miss their
    deadlines, are evicted (their cells freed) and leave cleanly: no agent twice, one per cell."""
    (a, b, c), start, link = three_hosts
    (tmp_path / "small.txt").write_text(SMALL)
    name, report_path = f"m{uuid.uuid4().hex[:6]}", tmp_path / "report.json"
    creds = credentials(tmp_path, name, (100, 101, 200, 201))
    swarm = start(
        a, "deploy/run_swarm.py", "--swarm", name, "--shape", f"txt:{tmp_path / 'small.txt'}", "--method", "dc",
        "--steps", "100000", "--record", "--quiet", "--every", "1000", "--report", str(report_path),
        "--listen", f"tls/0.0.0.0:{PORT}", *creds,
    )  # fmt: skip
    remote = {}
    for host, hub, ids in ((b, "10.78.0.1", (100, 101)), (c, "10.78.1.1", (200, 201))):
        start(host, "-m", "deploy.router", "--listen", f"tls/127.0.0.1:{PORT}", "--connect", f"tls/{hub}:{PORT}",
              "--swarm", name, *creds)  # fmt: skip
        for i in ids:
            remote[i] = start(host, "-m", "agent", "--connect", f"tls/127.0.0.1:{PORT}", "--swarm", name,
                              "--id", str(i), "--method", "dc", *creds)  # fmt: skip
    deadline = time.monotonic() + 120
    while not {100, 101, 200, 201} <= listed(a, name):
        assert swarm.poll() is None and time.monotonic() < deadline, swarm.stderr.read() if swarm.poll() else "late"
        time.sleep(0.5)
    time.sleep(3.0)
    ip("netns", "exec", c, "ip", "link", "set", link(2), "down")
    time.sleep(CUT_S)
    ip("netns", "exec", c, "ip", "link", "set", link(2), "up")
    back = time.monotonic() + 45
    for i in (200, 201):  # back on the network, evicted agents leave by themselves while the swarm goes on
        code, err = ended(remote[i], back - time.monotonic())
        assert code == 0, f"agent {i} (exit {code}): {err}"
        assert swarm.poll() is None, swarm.stderr.read()
    time.sleep(2.0)
    os.killpg(swarm.pid, signal.SIGINT)
    assert swarm.wait(60) == 130, swarm.stderr.read()
    report = json.loads(report_path.read_text())
    steps = [{i: (r, c) for i, r, c in step} for step in report["positions"]]
    assert all(len(set(s.values())) == len(s) for s in steps)  # one agent per cell throughout
    left = {e["id"] for e in report["timeline"] if e["kind"] == "left"}
    assert {200, 201} <= left, report["timeline"][-10:]
    assert {100, 101} <= set(steps[-1]) and not {200, 201} & set(steps[-1])
    missed = [e["at"] for e in report["timeline"] if e["kind"] == "missed" and e["id"] in (200, 201)]
    evicted = max(e["at"] for e in report["timeline"] if e["kind"] == "left" and e["id"] in (200, 201))
    assert missed and len(steps) > evicted + 20  # they missed deadlines; the others went on stepping


def test_three_hosts_with_credentials_equal_one_host(three_hosts, tmp_path):
    """Agents 15 and 16 on host B, 17 on host C, the rest with the launcher on host A, every link
    mutual TLS under the policy: the run equals the simulator (one host, one process) step for step."""
    (a, b, c), start, _ = three_hosts
    shape = tmp_path / "small.txt"
    shape.write_text(SMALL)
    name, report_path = f"m{uuid.uuid4().hex[:6]}", tmp_path / "report.json"
    creds = credentials(tmp_path, name, (15, 16, 17))
    swarm = start(
        a, "deploy/run_swarm.py", "--swarm", name, "--shape", f"txt:{shape}", "--method", "dc", "--seed", "0",
        "--steps", "60", "--record", "--quiet", "--every", "20", "--report", str(report_path),
        "--listen", f"tls/0.0.0.0:{PORT}", "--remote", "15,16,17", *creds,
    )  # fmt: skip
    for host, hub, ids in ((b, "10.78.0.1", (15, 16)), (c, "10.78.1.1", (17,))):
        start(host, "-m", "deploy.router", "--listen", f"tls/127.0.0.1:{PORT}", "--connect", f"tls/{hub}:{PORT}",
              "--swarm", name, *creds)  # fmt: skip
        for i in ids:
            start(host, "-m", "agent", "--connect", f"tls/127.0.0.1:{PORT}", "--swarm", name, "--id", str(i),
                  "--method", "dc", *creds)  # fmt: skip
    assert swarm.wait(240) == 0, swarm.stderr.read()
    report = json.loads(report_path.read_text())
    frames, traj = frames_of(report), simulated(f"txt:{shape}", 0, 60)
    assert len(frames) == 61 and not [e for e in report["timeline"] if e["kind"] in ("missed", "left")]
    for step, frame in enumerate(frames):
        np.testing.assert_array_equal(frame, traj.frames[0, step], err_msg=f"step {step}")


def router_of(supervisor: subprocess.Popen, besides: int = 0) -> int:
    """The pid of the router (other than `besides`) that `python -m deploy.router` runs now."""
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        for child in Path(f"/proc/{supervisor.pid}/task/{supervisor.pid}/children").read_text().split():
            title = Path(f"/proc/{child}/cmdline").read_bytes().split(b"\0")[0]
            if title == b"sirl-router" and int(child) != besides:
                return int(child)
        time.sleep(0.2)
    raise AssertionError("deploy.router started no sirl-router")


def test_a_killed_host_router_is_restarted_and_its_agents_rejoin(hosts, tmp_path):
    """kill -9 of host B's router: its supervisor (deploy.router) starts a new one, B's agents
    reconnect by themselves, and the world, which saw them leave, places them again (on the cell
    each left where it is still free). Host A steps on throughout; no agent process is lost."""
    a, b, start = hosts
    (tmp_path / "small.txt").write_text(SMALL)
    name, report_path = f"m{uuid.uuid4().hex[:6]}", tmp_path / "report.json"
    creds = credentials(tmp_path, name, (100, 101, 102))
    swarm = start(
        a, "deploy/run_swarm.py", "--swarm", name, "--shape", f"txt:{tmp_path / 'small.txt'}", "--method", "dc",
        "--steps", "100000", "--record", "--quiet", "--every", "1000", "--report", str(report_path),
        "--listen", f"tls/{A_IP}:{PORT}", *creds,
    )  # fmt: skip
    router = start(b, "-m", "deploy.router", "--listen", f"tls/127.0.0.1:{PORT}", "--connect", f"tls/{A_IP}:{PORT}",
                   "--swarm", name, *creds)  # fmt: skip
    remote = {
        i: start(
            b,
            "-m",
            "agent",
            "--connect",
            f"tls/127.0.0.1:{PORT}",
            "--swarm",
            name,
            "--id",
            str(i),
            "--method",
            "dc",
            *creds,
        )  # fmt: skip
        for i in (100, 101, 102)
    }
    deadline = time.monotonic() + 90
    while not {100, 101, 102} <= listed(a, name):
        assert swarm.poll() is None and time.monotonic() < deadline, swarm.stderr.read() if swarm.poll() else "late"
        time.sleep(0.5)
    time.sleep(2.0)
    first = router_of(router)
    os.kill(first, signal.SIGKILL)
    killed = time.monotonic()
    router_of(router, besides=first)
    print(f"host B's router killed: a new one runs after {time.monotonic() - killed:.2f} s")
    deadline = time.monotonic() + 30
    while not {100, 101, 102} <= listed(a, name):
        assert time.monotonic() < deadline, "B's agents did not come back"
        time.sleep(0.5)
    print(f"host B's router killed: its agents listed again after {time.monotonic() - killed:.1f} s")
    time.sleep(3.0)
    assert all(p.poll() is None for p in remote.values())  # no agent process was lost
    os.killpg(swarm.pid, signal.SIGINT)
    assert swarm.wait(60) == 130, swarm.stderr.read()
    report = json.loads(report_path.read_text())
    steps = [{i: (r, c) for i, r, c in step} for step in report["positions"]]
    assert all(len(set(s.values())) == len(s) for s in steps)  # one agent per cell throughout
    timeline = [e for e in report["timeline"] if e.get("id") in remote]
    for e in (e for e in timeline if e["kind"] == "left"):  # each that left (*) joined again
        assert any(j["kind"] == "joined" and j["id"] == e["id"] and j["at"] >= e["at"] for j in timeline), timeline
    # (*) the world sees them leave unless the new router is up before host A's router has noticed
    # the old one's death: zenoh then keeps their tokens (one key, declared again) and they never left
    back = max([e["at"] for e in timeline if e["kind"] == "joined"], default=0)
    placed = [set(remote) <= set(s) for s in steps[back:]]  # from their last (re)join on, until the run stops
    assert any(all(placed[k : k + 20]) for k in range(len(placed) - 20)), timeline  # members again, 20 steps running
    gone = [k for k, s in enumerate(steps) if not set(remote) <= set(s) and k > 0]
    print(f"router killed: B's agents out of {len(gone)} of {len(steps)} steps; timeline: {timeline[3:]}")
