"""A swarm across two hosts: two network namespaces joined by a veth pair, each with its own
loopback and its own zenoh router (docs/design.md §4). Host A runs run_swarm.py, whose embedded router
also listens on A's veth address; host B runs `python -m deploy.router` connected to it, and
three agents connected to B's router. Nothing leaves the machine: the link is a private veth.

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

import pytest
from test_distributed import SMALL

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
A_IP, PORT = "10.78.0.1", 7447


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


@pytest.fixture
def hosts():
    tag = uuid.uuid4().hex[:6]
    a, b = f"sirlA{tag}", f"sirlB{tag}"
    made = []
    try:
        for ns in (a, b):
            ip("netns", "add", ns)
            made.append(ns)
        ip("link", "add", f"va{tag}", "type", "veth", "peer", "name", f"vb{tag}")
        for ns, dev, addr in ((a, f"va{tag}", A_IP), (b, f"vb{tag}", "10.78.0.2")):
            ip("link", "set", dev, "netns", ns)
            ip("netns", "exec", ns, "ip", "addr", "add", f"{addr}/24", "dev", dev)
            ip("netns", "exec", ns, "ip", "link", "set", dev, "up")
            ip("netns", "exec", ns, "ip", "link", "set", "lo", "up")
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

    yield a, b, start
    for p in procs:
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        p.wait(10)
    for ns in made:
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def test_swarm_spans_two_hosts(hosts, tmp_path):
    a, b, start = hosts
    (tmp_path / "small.txt").write_text(SMALL)
    name, report_path = f"m{uuid.uuid4().hex[:6]}", tmp_path / "report.json"
    swarm = start(
        a,
        "deploy/run_swarm.py",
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
        f"tcp/{A_IP}:{PORT}",
        "--report",
        str(report_path),
    )
    start(b, "-m", "deploy.router", "--listen", f"tcp/127.0.0.1:{PORT}", "--connect", f"tcp/{A_IP}:{PORT}")
    remote = {
        i: start(
            b, "-m", "agent", "--connect", f"tcp/127.0.0.1:{PORT}", "--swarm", name, "--id", str(i), "--method", "dc"
        )
        for i in (100, 101, 102)
    }

    def listed() -> set[int]:
        out = subprocess.run(
            ["ip", "netns", "exec", a, PY, "-m", "deploy.swarmctl", "--swarm", name, "ls"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=30,
        )
        return {int(x) for x in re.findall(r"agent (\d+) pid", out.stdout)}

    deadline = time.monotonic() + 90
    while not {100, 101, 102} <= listed():
        assert swarm.poll() is None and time.monotonic() < deadline, swarm.stderr.read() if swarm.poll() else listed()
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
