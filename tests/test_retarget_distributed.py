"""A change of target over real processes and a real zenoh router on 127.0.0.1
(docs/retarget.md): `run_swarm.py --then` on schedule and `swarmctl shape` live make the same
moves as the simulator across the change, step for step (tests/test_distributed.py's harness)."""

from __future__ import annotations

import os
import re
import signal

import numpy as np
import pytest
from test_distributed import frames_of, swarm  # noqa: F401 - the fixture
from test_faults_live import pids, restarted
from test_retarget import SEVEN

from sim.methods import make_policy
from sim.simulator import Simulator
from step import rules
from step.config import SirlConfig
from step.retarget import Change
from step.shapes import load_shape


def seven_file(tmp_path) -> str:
    path = tmp_path / "seven.txt"
    path.write_text("\n".join("".join("#" if c else "." for c in row) for row in SEVEN.labeled))
    return f"txt:{path}"


def simulated(shape: str, seed: int, steps: int, method: str, then: list[Change]):
    sim = Simulator(load_shape(shape), SirlConfig(), [seed])
    return sim.run(make_policy(method), steps, record=True, then=then)


def assert_same(report: dict, traj) -> None:
    frames = frames_of(report)
    assert len(frames) == traj.frames.shape[1]
    for t, f in enumerate(frames):
        np.testing.assert_array_equal(f, traj.frames[0, t], err_msg=f"step {t}")
    np.testing.assert_array_equal(report["si"], traj.si[0])
    assert report["total_moves"] == traj.moves[0]


@pytest.mark.parametrize("method", ["dc", "sirl"])
def test_a_scheduled_change_equals_the_simulator(swarm, tmp_path, method):  # noqa: F811
    seven = seven_file(tmp_path)
    s = swarm(40, "--record", "--seed", "2", "--method", method, "--then", f"{seven}@15")
    report = s.finish()
    assert_same(report, simulated(s.shape, 2, 40, method, [Change(15, load_shape(seven))]))
    assert report["changes"] == [{"step": 15, "shape": seven, "cells": 14}]
    assert report["final_target"][1] == ".#######.."


def test_a_live_change_equals_the_simulator(swarm, tmp_path):  # noqa: F811
    """swarmctl shape asks the launcher, which asks the world: the answer names the step the
    new target applies from, and the run equals the simulator's with that change."""
    seven = seven_file(tmp_path)
    s = swarm(100000, "--record", "--seed", "3", every=5)  # with credentials: the policy lets ctl/shape, ctl/target
    s.wait_step(10)
    said = s.ctl("shape", seven)
    m = re.match(r"target (\S+) \(14 cells\) from step (\d+)", said)
    assert m is not None and m.group(1) == seven, said
    step = int(m.group(2))
    s.wait_step(step + 30)
    report = s.interrupt(snapshot=False)
    frames = frames_of(report)
    traj = simulated(s.shape, 3, len(frames) - 1, "dc", [Change(step, load_shape(seven))])
    for t, f in enumerate(frames):
        np.testing.assert_array_equal(f, traj.frames[0, t], err_msg=f"step {t} (change at {step})")
    assert report["changes"] == [{"step": step, "shape": seven, "cells": 14}]
    assert any(e["kind"] == "retarget" and e["at"] == step for e in report["timeline"])


def test_a_restarted_world_keeps_a_live_change(swarm, tmp_path):  # noqa: F811
    """The world saves a live change (and its clock) in its state directory: killed after it,
    the restarted world scores the new target. Before, a world process saved nothing, and its
    successor scored the old shape while the agents formed the new one."""
    seven = seven_file(tmp_path)
    s = swarm(100000, "--record", "--seed", "3", every=5)
    s.wait_step(10)
    m = re.match(r"target \S+ \(14 cells\) from step (\d+)", said := s.ctl("shape", seven))
    assert m is not None, said
    s.wait_step(int(m.group(1)) + 5)
    killed = pids(s)["world", None]
    os.kill(killed, signal.SIGKILL)
    restarted(s, "world", killed, 30)
    s.wait_step(s.step + 10, timeout=60)
    report = s.interrupt(snapshot=False)
    assert report["restarts"]["world"] == 1
    final = np.array([p[1:] for p in report["final_positions"]])[None]  # the last tick's: its SI scores them
    seven_si = rules.similarity(SEVEN.labeled, final, np.ones(final.shape[:2], bool))[0]
    assert report["final_si"] == pytest.approx(seven_si, abs=1e-4), (report["final_si"], seven_si)


def test_a_change_the_frozen_world_makes_late_is_not_reported_refused(swarm, tmp_path):  # noqa: F811
    """The world frozen (within its lease) when the change is asked: the launcher stops waiting
    after 5 s, but the world makes the change when it goes on. Before, swarmctl and the
    timeline said `retarget refused` while the ticks carried the new target."""
    import subprocess

    from test_distributed import PY, ROOT

    seven = seven_file(tmp_path)
    s = swarm(100000, "--record", "--seed", "3", every=5)
    s.wait_step(10)
    world = pids(s)["world", None]
    os.kill(world, signal.SIGSTOP)
    try:
        out = subprocess.run(
            [PY, "-m", "deploy.swarmctl", "--swarm", s.name, "shape", seven],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=30,
        )
    finally:
        os.kill(world, signal.SIGCONT)
    assert out.returncode == 1 and "it may still make the change" in out.stderr, out.stderr
    s.wait_step(s.step + 10, timeout=60)
    report = s.interrupt(snapshot=False)
    (change,) = report["changes"]
    kinds = [(e["kind"], e.get("at")) for e in report["timeline"] if e["kind"].startswith("retarget")]
    assert kinds == [("retarget unanswered", None), ("retarget", change["step"])], kinds


def test_a_change_onto_another_grid_is_refused(swarm, tmp_path):  # noqa: F811
    s = swarm(100000, "--insecure", every=5)
    s.wait_step(3)
    import subprocess

    from test_distributed import PY, ROOT

    out = subprocess.run(
        [PY, "-m", "deploy.swarmctl", "--swarm", s.name, "shape", "4"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert out.returncode == 1 and out.stderr.startswith("shape 4: a 28x28 grid; this swarm runs on 10x10")
    out = subprocess.run(  # a shape's own error named --shape, an option swarmctl has not
        [PY, "-m", "deploy.swarmctl", "--swarm", s.name, "shape", "9"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert out.returncode == 1 and out.stderr.startswith("shape '9': expected a paper digit"), out.stderr
    seven = seven_file(tmp_path)
    m = re.match(r"target \S+ \(14 cells\) from step (\d+)", s.ctl("shape", seven))
    assert m is not None
    s.wait_step(int(m.group(1)))
    out = subprocess.run(  # named the shape the swarm was launched with, not the one it forms
        [PY, "-m", "deploy.swarmctl", "--swarm", s.name, "shape", "4"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert out.returncode == 1 and out.stderr.strip().endswith(f"on 10x10 (shape {seven})"), out.stderr
    report = s.interrupt(snapshot=False)
    assert [c["shape"] for c in report["changes"]] == [seven]
