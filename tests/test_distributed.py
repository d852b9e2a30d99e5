"""The distributed backend over real processes and a real zenoh router on 127.0.0.1.

Each test starts deploy/run_swarm.py in its own session (process group) and kills that whole
session on the way out, so a failing test leaves nothing behind. The pytest process itself
never opens a zenoh session (a fork after one is open crashes the parent): it talks to the
swarm through the CLI tools, and a separate process sprays garbage.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import os
import re
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
import zenoh
from small import SMALL_TEXT as SMALL

from deploy import load, run_swarm, swarmctl
from sim.methods import make_policy
from sim.simulator import Simulator
from step.config import SirlConfig
from step.shapes import load_shape
from transport import bus, wire

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


class Swarm:
    """run_swarm.py in its own session, with its --quiet progress lines read as they come."""

    def __init__(self, tmp: Path, steps: int | None, *extra: str, every: int = 5):
        (tmp / "small.txt").write_text(SMALL)
        self.name = f"t{uuid.uuid4().hex[:8]}"
        self.shape = f"txt:{tmp / 'small.txt'}"
        self.report = tmp / "report.json"
        self.proc = subprocess.Popen(
            [
                PY,
                str(ROOT / "deploy/run_swarm.py"),
                "--swarm",
                self.name,
                "--shape",
                self.shape,
                *(["--steps", str(steps)] if steps is not None else []),  # None: the config's
                "--quiet",
                "--every",
                str(every),
                "--report",
                str(self.report),
                "--method",
                "dc",
                *extra,
            ],  # a later --method in extra wins
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        self.step, self.lines = -1, []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stderr:
            self.lines.append(line)
            if m := re.match(r"step (\d+)/", line):
                self.step = int(m.group(1))

    def wait_step(self, step: int, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while self.step < step:
            assert self.proc.poll() is None, "".join(self.lines[-20:])
            assert time.monotonic() < deadline, f"step {step} not reached: {''.join(self.lines[-20:])}"
            time.sleep(0.05)

    def ctl(self, *args: str) -> str:
        out = subprocess.run(
            [PY, "-m", "deploy.swarmctl", "--swarm", self.name, *args],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert out.returncode == 0, out.stderr
        return out.stdout

    def agents(self) -> dict[int, int]:
        return {int(a): int(p) for a, p in re.findall(r"agent (\d+) pid (\d+)", self.ctl("ls"))}

    def interrupt(self, snapshot: bool = True) -> dict:
        """Ctrl-C, after one more load snapshot (the launcher takes one every 5 s) if asked;
        the report of what was seen until then."""
        if snapshot:
            time.sleep(6.0)
        os.killpg(self.proc.pid, signal.SIGINT)  # what Ctrl-C in the terminal does
        assert self.proc.wait(15) == 130
        return json.loads(self.report.read_text())

    def finish(self, timeout: float = 90.0) -> dict:
        assert self.proc.wait(timeout) == 0, "".join(self.lines[-30:])
        return json.loads(self.report.read_text())

    def session_processes(self) -> list[int]:
        """Every process still in this swarm's session."""
        out = []
        for stat in Path("/proc").glob("[0-9]*/stat"):
            try:
                fields = stat.read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[3]) == self.proc.pid:  # field 6 of stat: the session id
                out.append(int(stat.parent.name))
        return out

    def kill_all(self) -> None:
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait(10)


@pytest.fixture
def swarm(tmp_path):
    made = []

    def start(steps, *extra, every=5):
        made.append(Swarm(tmp_path, steps, *extra, every=every))
        return made[-1]

    yield start
    for s in made:
        s.kill_all()


def simulated(shape: str, seed: int, steps: int, method: str = "dc"):
    sim = Simulator(load_shape(shape), SirlConfig(), [seed])
    return sim.run(make_policy(method), steps, record=True)


def frames_of(report: dict) -> list[np.ndarray]:
    return [np.array([p[1:] for p in step]).reshape(-1, 2) for step in report["positions"]]


@pytest.mark.parametrize("method", ["dc", "sirl"])
def test_conformance_with_the_simulator(swarm, method):
    """Same shape, seed and weights: the same positions at every step (sirl: the bundled
    checkpoint, served by the virtual agent over the bus)."""
    s = swarm(40, "--record", "--seed", "2", "--method", method)
    report = s.finish()
    traj = simulated(s.shape, 2, 40, method)
    frames = frames_of(report)
    assert len(frames) == 41
    for t, f in enumerate(frames):
        np.testing.assert_array_equal(f, traj.frames[0, t], err_msg=f"step {t}")
    assert report["final_si"] == traj.si[0, -1] and report["total_moves"] == traj.moves[0]
    assert report["memory"]["agent_pss_mb"]["n"] == len(frames[-1])  # read once the steps were done
    load = report["message_load"]
    per_step = sum(load["by_key_class"][c]["messages"] for c in ("tick", "sense", "coord", "intent"))
    assert load["dropped"] == 0 and 2 <= per_step <= 8  # (start-up queries, info and weights, aside)
    assert {"tick", "sense", "coord", "intent"} <= set(load["by_key_class"])
    assert load["by_key_class"]["sense"]["messages"] == pytest.approx(1.0)  # one pushed window per agent-step
    assert report["agent_steps"] == 40 * report["agents"]
    whole, stepping = report["cpu_s"], report["cpu_s_stepping"]  # the start-up left out of the second
    assert set(whole) == set(stepping) == {"agents", "launcher", "world", "pheromone_server", "virtual_agent"}
    # (a process's start-up may take less than the clock's tick of 10 ms: equal, then; seen for
    # the agents' sum too, on a fast hour of the 2-core VM: 0.53 s both)
    assert all(0 <= stepping[p] <= whole[p] for p in whole) and stepping["agents"] > 0, (
        whole,
        stepping,
    )


def test_federal_training_over_the_bus_equals_in_process(swarm, tmp_path):
    """run_swarm --train: agents compute their gradients, the virtual agent averages them; the
    sessions play the same steps and the weights end where the in-process trainer's do."""
    import torch

    from learning import checkpoint
    from learning.learned import VARIANTS
    from sim import samples as sample_set
    from sim.training import Trainer

    (tmp_path / "small.txt").write_text(SMALL)
    cfg = SirlConfig.model_validate({"train": {"runs": 1, "t_max": 6}})
    (tmp_path / "cfg.json").write_text(cfg.model_dump_json())
    shape = load_shape(f"txt:{tmp_path / 'small.txt'}")
    samples = sample_set.generate(0, cfg, shape.name, runs=2, steps=40, every=4)
    sample_set.save(samples, tmp_path / "samples.npz", 0)
    s = swarm(
        1,
        "--train",
        "--method",
        "sirl",
        "--rounds",
        "3",
        "--samples",
        str(tmp_path / "samples.npz"),
        "--config",
        str(tmp_path / "cfg.json"),
        "--out",
        str(tmp_path / "out"),
        "--seed",
        "4",
    )
    report = s.finish()
    trainer = Trainer(VARIANTS["sirl"], cfg, sample_set.load(tmp_path / "samples.npz", cfg), shape, 4)
    rows = [trainer.play_round() for _ in range(3)]
    steps = [r[k] for r in rows for k in ("eval_steps", "behavior_steps")]
    assert [len(si) - 1 for si in report["training"]["session_si"]] == steps
    assert report["steps"] is None  # its rounds set them (it said the formation run's 400)
    assert report["training"]["updates"] == sum(steps) == trainer.va.version
    brain, _, data = checkpoint.restore(tmp_path / "out" / "checkpoint.pt", "sirl")
    assert data["version"] == trainer.va.version
    for name, p in trainer.brain.state_dict().items():
        torch.testing.assert_close(brain.state_dict()[name], p, atol=1e-6, rtol=0, msg=name)
    a_file = tmp_path / "a_file"  # an --out the checkpoint cannot go in: refused before anything starts
    a_file.write_text("")
    argv = ["--train", "--method", "sirl", "--shape", s.shape, "--samples", str(tmp_path / "samples.npz")]
    again = subprocess.run(
        [PY, "deploy/run_swarm.py", *argv, "--config", str(tmp_path / "cfg.json"), "--out", str(a_file), "--quiet"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert (again.returncode, again.stderr) == (2, f"error: --out {a_file}: {a_file} is a file, not a directory\n")


def test_a_config_files_steps_are_the_runs_without_steps(swarm, tmp_path):
    """One config file, one run length: run_swarm took 400 steps whatever its `steps` said,
    where deploy.evaluate took the file's."""
    (tmp_path / "cfg.json").write_text(json.dumps({"steps": 12}))
    s = swarm(None, "--record", "--config", str(tmp_path / "cfg.json"))
    report = s.finish()
    traj = simulated(s.shape, 0, 12)
    assert report["steps"] == report["last_step"] == 12 and len(report["positions"]) == 13
    assert report["final_si"] == traj.si[0, -1] and report["total_moves"] == traj.moves[0]


def test_measure_load_with_quiet_gives_the_load_on_each_line(swarm):
    """--measure-load showed the load on the live grid only: with --quiet it did nothing."""
    s = swarm(20, "--measure-load", every=5)
    s.finish()
    lines = [line for line in s.lines if line.startswith("step ")]
    assert len(lines) == 5 and all(re.search(r"  load: \d+\.\d\d msgs, \d+ B per agent-step$", x) for x in lines[1:]), (
        lines
    )


def test_swarmctl_stop_ends_the_run_with_its_report(swarm):
    """`swarmctl stop` puts `ctl/stop`: every process exits, the launcher after its report
    (before, a foreign ctl/stop ended the launcher with a traceback, and a swarm started by
    hand had no way to end but a signal to each process)."""
    s = swarm(100000, every=5)
    s.wait_step(10)
    assert s.ctl("stop") == f"stop sent to swarm {s.name!r}\n"
    assert s.proc.wait(15) == 130
    report = json.loads(s.report.read_text())
    assert report["interrupted"] and report["ended"] == "ctl/stop (swarmctl stop)"
    deadline = time.monotonic() + 10
    while s.session_processes():
        assert time.monotonic() < deadline, s.session_processes()
        time.sleep(0.1)


def test_kill_and_add_agents_mid_run(swarm):
    s = swarm(100000, "--record", every=10)  # stopped with Ctrl-C once the changes are seen
    s.wait_step(30)
    pids = s.agents()
    assert sorted(pids) == list(range(18))
    os.kill(pids[3], signal.SIGKILL)
    os.kill(pids[11], signal.SIGKILL)
    assert "killed agent 7" in s.ctl("kill", "7")
    assert s.ctl("add", "2").split() == ["added", "18", "19"]
    deadline = time.monotonic() + 10
    while sorted(s.agents()) != sorted(set(range(20)) - {3, 7, 11}):
        assert time.monotonic() < deadline, s.agents()
        time.sleep(0.2)
    s.wait_step(s.step + 50)  # the newcomers act for a while
    report = s.interrupt()
    assert report["final_agents"] == 17
    ids_per_step = [[p[0] for p in step] for step in report["positions"]]
    assert sorted(ids_per_step[-1]) == sorted(set(range(20)) - {3, 7, 11})
    for step, ids in zip(report["positions"], ids_per_step):
        assert len(set(ids)) == len(ids)  # nobody duplicated
        assert len({(r, c) for _, r, c in step}) == len(step)  # one agent per cell
    last_seen = {i: max(t for t, ids in enumerate(ids_per_step) if i in ids) for i in (3, 7, 11)}
    assert all(t < len(ids_per_step) - 1 for t in last_seen.values())
    assert report["final_si"] > 0.5
    # the killed agents' counters stay in the load, from their last answer before the kill
    assert report["message_load"]["processes"] == 20 + 3


def test_a_remote_agent_that_never_joins_is_waited_for_then_named(swarm):
    """--remote: the world waits --start-timeout for it, then starts without it, and the
    launcher says so, as it waits and in its report and last lines."""
    s = swarm(5, "--remote", "17", "--start-timeout", "2")
    report = s.finish()
    assert report["absent_at_start"] == [17] and report["agents"] == 18 and report["final_agents"] == 17
    text = "".join(s.lines)
    assert "waiting for agents 17 of other hosts (--remote) to join; after 2 s (--start-timeout)" in text
    assert "started without agents 17: not joined by --start-timeout" in text


def test_add_leaves_a_cell_free(swarm, tmp_path):
    """As --agents does: a grid with every cell taken cannot move."""
    (tmp_path / "tiny.txt").write_text("##..\n#...\n....")  # 12 cells, 3 agents
    s = swarm(100000, "--record", "--shape", f"txt:{tmp_path / 'tiny.txt'}", every=1)
    s.wait_step(3)
    add = [PY, "-m", "deploy.swarmctl", "--swarm", s.name, "add", "20"]
    out = subprocess.run(add, cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert out.returncode == 1 and out.stdout.split() == ["added", *map(str, range(3, 11))], out
    assert "add: 12 not added" in out.stderr
    again = subprocess.run(add, cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert again.returncode == 1 and again.stdout == "" and "add: 20 not added" in again.stderr
    deadline = time.monotonic() + 30
    while len(s.agents()) < 11:
        assert time.monotonic() < deadline, s.agents()
        time.sleep(0.2)
    s.wait_step(s.step + 20)
    report = s.interrupt(snapshot=False)
    assert report["final_agents"] == 11 and report["steps"] == 100000 and 20 < report["last_step"] < 100000
    assert all(len(step) <= 11 for step in report["positions"])


def spray(swarm_name: str, rows: int, cols: int) -> None:
    """Publish garbage on every key the services and agents listen to, and query every
    queryable with garbage (run in its own process)."""
    import msgpack
    import zenoh

    from transport import bus, wire

    keys = wire.Keys(swarm_name)
    garbage = [
        b"",
        b"\xff\x00garbage",
        msgpack.packb([1, 2]),
        msgpack.packb({"v": 9}),
        msgpack.packb({"v": 1, "step": -4, "id": "x"}),
        os.urandom(3000),
    ]
    session = zenoh.open(bus.client_config(bus.read_endpoint(swarm_name)))
    try:
        subs = [keys.tick(), keys.event("left"), keys.event("joined"), keys.weights(), keys.stop()]
        subs += (
            [keys.sense(i) for i in range(20)] + [keys.intent(i) for i in range(20)] + [keys.grad(i) for i in (0, 7)]
        )
        subs += [keys.coord(r, c, 3) for r in range(rows) for c in range(cols)] + [keys.announce(2)]
        queries = [keys.info(), keys.weights_latest(), keys.add(), keys.kill(0), keys.kill(5)]
        for _ in range(3):
            for raw in garbage:
                for key in subs:
                    session.put(key, raw)
                for key in queries:
                    session.get(key, zenoh.handlers.Callback(lambda r: None), payload=raw, timeout=0.5)
            time.sleep(0.3)
        time.sleep(1.0)
    finally:
        session.close()


def test_garbage_on_every_key_is_dropped(swarm):
    # --insecure: the spray must reach the receivers' own checks (with credentials the router's
    # access-control policy stops it first: tests/test_security.py)
    s = swarm(100000, "--record", "--seed", "1", "--insecure", every=10)  # stopped with Ctrl-C after the spray
    s.wait_step(10)
    out = subprocess.run(
        [
            PY,
            "-c",
            f"import sys; sys.path.insert(0, {str(ROOT / 'tests')!r}); "
            f"from test_distributed import spray; spray({s.name!r}, 10, 10)",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert s.proc.poll() is None and len(s.agents()) == 18
    after = s.step
    s.wait_step(after + 20)  # still stepping
    report = s.interrupt()  # its load snapshot is taken after the spray
    by = report["message_load"]["by_key_class"]
    for cls in ("tick", "intent", "coord", "sense", "info", "weights", "ctl", "grad"):
        assert by[cls]["dropped"] > 0, (cls, by.get(cls))
    frames = frames_of(report)
    traj = simulated(s.shape, 1, len(frames) - 1)  # garbage changed nothing
    np.testing.assert_array_equal(frames[-1], traj.frames[0, -1])


def test_sigint_stops_every_process(swarm):
    s = swarm(100000, every=10)
    s.wait_step(20)
    assert len(s.session_processes()) >= 18 + 4
    t0 = time.monotonic()
    report = s.interrupt(snapshot=False)
    assert report["interrupted"] and len(report["si"]) >= 20 and report["message_load"]["agent_steps"] > 0
    assert report["memory"]["agent_pss_mb"]["n"] == 18  # read as it stopped
    deadline = time.monotonic() + 5
    while s.session_processes():
        assert time.monotonic() < deadline, s.session_processes()
        time.sleep(0.1)
    assert time.monotonic() - t0 < 10


@contextlib.contextmanager
def joining_on_a_router(limit: int):
    """run_swarm.Joining with room for `limit`, on a real router on loopback, and a real process
    that stands for a forked agent; yields (joining, endpoint, the process)."""
    spawn = multiprocessing.get_context("spawn")
    endpoint = f"tcp/127.0.0.1:{bus.free_port()}"
    with zenoh.open(bus.router_config([endpoint])) as router:
        joining = run_swarm.Joining(bus.Node("tap-launcher", "joining", session=router), limit)
        sleeper = spawn.Process(target=time.sleep, args=(30,))
        sleeper.start()
        try:
            yield joining, endpoint, sleeper
        finally:
            joining.close()
            sleeper.kill()
            sleeper.join(5)


def test_the_launcher_forks_the_next_agent_only_once_a_joiner_is_in():
    """run_swarm.Joining, with room for one joiner (a real router on loopback, real processes):
    the next agent waits until the first one's token is up, and a joiner that exits frees its
    place; neither takes anything near JOIN_WAIT_S."""
    with joining_on_a_router(limit=1) as (joining, endpoint, sleeper):
        quitter = multiprocessing.get_context("spawn").Process(target=time.sleep, args=(1,))
        try:
            joining.forked(0, sleeper)

            def join_late() -> None:
                time.sleep(1.0)
                with zenoh.open(bus.client_config(endpoint, 10)) as agent:
                    token = agent.liveliness().declare_token(joining.keys.alive_agent(0, sleeper.pid or 0))
                    time.sleep(2.0)
                    token.undeclare()

            late = threading.Thread(target=join_late)
            t0 = time.monotonic()
            late.start()
            joining.wait_for_room()
            waited = time.monotonic() - t0
            assert 0.9 < waited < run_swarm.JOIN_WAIT_S / 2, waited
            quitter.start()
            joining.forked(1, quitter)
            t0 = time.monotonic()
            joining.wait_for_room()
            waited = time.monotonic() - t0
            assert 0.5 < waited < run_swarm.JOIN_WAIT_S / 2, waited
            late.join(10)
        finally:
            quitter.kill()
            quitter.join(5)


def test_agents_asked_for_are_forked_only_as_joiners_make_room():
    """run_swarm.Joining's queue, which the start and `swarmctl add` both go through (a real
    router on loopback): with room for two, a third agent asked for waits until a joiner's
    token is up, and no agent is handed out twice."""
    with joining_on_a_router(limit=2) as (joining, endpoint, sleeper):
        joining.ask([5, 6, 7])
        handed = joining.due()
        for agent in handed:
            joining.forked(agent, sleeper)
        assert handed == [5, 6] and list(joining.waiting) == [7] and joining.due() == []
        with zenoh.open(bus.client_config(endpoint, 10)) as agent_session:
            token = agent_session.liveliness().declare_token(joining.keys.alive_agent(5, sleeper.pid or 0))
            deadline = time.monotonic() + run_swarm.JOIN_WAIT_S / 2
            while not (handed := joining.due()):
                assert time.monotonic() < deadline, "agent 7 never had room"
                time.sleep(0.02)
            token.undeclare()
        assert handed == [7] and not joining.waiting and joining.due() == []


def test_an_answer_on_load_or_proc_counts_only_for_the_process_whose_key_it_came_on():
    """The access-control policy lets agent 30 answer on its own load/ and proc/ keys only, but
    what it answers named any process: the launcher's report then showed the virtual agent
    refusing 777 NaN gradients, and swarmctl ps a world of pid 1. Each answer now counts for the
    process its key names, or not at all."""
    endpoint = f"tcp/127.0.0.1:{bus.free_port()}"
    with zenoh.open(bus.router_config([endpoint])) as router, zenoh.open(bus.client_config(endpoint, 10)) as liar:
        keys = wire.Keys("answers")
        forged_load = wire.Load(process="virtual_agent", counters={}, refused={"grad|12|NaN or infinite values": 777})
        forged_proc = wire.Proc(process="world", role="world", pid=1, host="h", started=0.0, seen=0.0)
        for key, msg in ((keys.load("agent-30"), forged_load), (keys.proc("agent-30"), forged_proc)):
            liar.declare_queryable(key, lambda q, key=key, msg=msg: q.reply(key, wire.encode(msg)))
        tap = bus.Node("tap-launcher", "answers", session=router)
        loads, procs = load.collect(tap, timeout=10.0), swarmctl.processes(tap, timeout=10.0)  # a busy machine
        assert "virtual_agent" not in {m.process for m in loads} and "world" not in {p["process"] for p in procs}
        assert tap.counters.refused == {
            "load|agent-30|an answer for 'virtual_agent'": 1,
            "proc|agent-30|an answer for 'world'": 1,
        }
