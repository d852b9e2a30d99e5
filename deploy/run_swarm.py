"""Run a swarm as one process per agent over Zenoh, with the world, pheromone server and
virtual agent services, showing the grid and SI live; a JSON report and a PNG at the end.

  python deploy/run_swarm.py --shape 4 --steps 200 --seed 0
  python deploy/run_swarm.py --connect tcp/10.0.0.1:7447 --swarm lab ...   (join a network)
  python deploy/run_swarm.py --listen tcp/10.0.0.1:7447 ...                  (hosts join this one)
  python deploy/run_swarm.py --train --rounds 20 --out runs/bus-sirl          (federal training)
  python deploy/run_swarm.py --shape 4 --then 1@200 --steps 400              (a change of target)

With --train the swarm runs the paper's Algorithm 1 instead of one formation run: the world
plays the sessions from the sample set, each agent computes the gradient of its own loss, and
the virtual agent averages them and broadcasts the new weights after every step; its
checkpoint (OUT/checkpoint.pt) is the project's format, for deploy.evaluate --checkpoint.

With no --connect it starts an embedded zenoh router on 127.0.0.1 and a free port, and writes
that endpoint where deploy.swarmctl and deploy.load find it. Every link is mutual TLS with the
swarm's credentials (made on first use in --credentials, default ~/.sirl/<swarm>; an agent's
certificate is minted as it is started) under the swarm's access-control policy
(transport.acl, agent ids below --max-agents); --insecure (loopback only) runs plain tcp. Agents and services are forked
from a forkserver that imported zenoh and this module (and torch, for --train) but never opened
a session (copy-on-write memory); each opens its own session after the fork.
"""

from __future__ import annotations

import collections
import contextlib
import json
import math
import multiprocessing
import multiprocessing.connection
import multiprocessing.forkserver
import multiprocessing.process
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import zenoh  # noqa: E402
from pydantic import Field  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.live import Live  # noqa: E402
from rich.text import Text  # noqa: E402

from deploy import dashboard, load, supervise  # noqa: E402
from sim import methods  # noqa: E402
from sim import samples as sample_set  # noqa: E402
from sim.methods import MethodError  # noqa: E402
from step import retarget  # noqa: E402
from step.config import ConfigError, NetConfig, SirlConfig  # noqa: E402
from step.shapes import Shape, ShapeError, load_shape  # noqa: E402
from transport import acl, bus, checks, cli, credentials, wire  # noqa: E402
from world.process import SwarmSpec, WorldConfig, load_plan, swarm_size  # noqa: E402

PRELOAD = [
    "numpy",
    "numpy.random",  # numpy imports it on first use, and every process draws from it: each would hold its own
    "zenoh",
    "transport.bus",
    "agent.process",
    "world.process",
    "pheromone_server.process",
    "deploy.forkserver_main",  # last: see there
]
# torch only where a process trains: its 130 MB of mappings made every fork copy 0.6 MB of
# page tables and cost 5-6 ms; a formation swarm's agents never load it, and its virtual agent
# (the one process that needs torch to serve a checkpoint) imports it after the fork
TRAINING_PRELOAD = ["torch", "learning.training", "virtual_agent.process"]
# scipy.ndimage only where the agents read their window (sirl-w, learning.window): 15 MB of
# mappings in the forkserver, about 1.2 ms more for every fork
WINDOW_PRELOAD = ["scipy.ndimage"]
SERVICES = {
    "world": "world.process:main",
    "pheromone_server": "pheromone_server.process:main",
    "virtual_agent": "virtual_agent.process:main",
}
AGENT = "agent.process:main"
GRACE_S = 3.0
JOINING_PER_CORE = 4  # agents forked and not yet joined at once, per core (Joining)
JOIN_POLL_S = 0.05  # how often the launcher looks for room while agents wait to be forked
JOIN_WAIT_S = 10.0  # the longest the launcher waits for a joiner before it forks the next anyway
CHILD_CONNECT_TIMEOUT_S = 60.0  # a forked child's router is known to be up: only a swamped machine makes it wait
SUPERVISE_S = 0.5  # how often the launcher looks for children that ended
EXIT_CODE_WAIT_S = 0.5  # how long an ended child's exit code may take to come through the forkserver
TARGET_S = 5.0  # for the world's answer to a change of target
UNANSWERED = f"the world did not answer within {TARGET_S:.0f} s: it may still make the change when it goes on"
SETTLE_S = 5.0  # training: how long the virtual agent's version stands still before it is the final one


AGENT_MB = 10.0  # what a memory cgroup counts for each agent process, its page tables included (docs/scaling.md)
STEP_CPU_S = 0.007  # CPU of one agent-step, every process together, at 1,000 agents on 2 cores (docs/scaling.md)


def deadline_per_agent() -> float:
    """The world's step deadline for each agent placed, on this host. A step costs every agent
    STEP_CPU_S of CPU spread over the cores, and a wait that healthy agents outlast detects no
    fault: an agent's wait for its window and for a silent neighbour, a third of the deadline
    each (in its tick), is twice a step. Up to about 35 agents per core the deadline is the
    world's default (1.5 s); beyond, it grows with the swarm as it runs, `swarmctl add`
    included, so a frozen member of a large swarm costs more."""
    return 6 * STEP_CPU_S / (os.cpu_count() or 1)


class Joining:
    """The agents asked for and not yet forked, and those forked whose token has not appeared
    yet. The launcher forks the next agent only while fewer than `limit` are joining, as a
    swarm starts and for `swarmctl add`: every joiner opens its session with the router this
    very process holds, and a thousand joiners forked at once took the CPU the router needed
    to let them in (from 2,200 agents some waited out their connect timeout; docs/scaling.md,
    "Start-up"). A joiner that has not joined after JOIN_WAIT_S, or has exited, no longer
    holds its place."""

    def __init__(self, node: bus.Node, limit: int):
        self.limit, self.keys = limit, node.keys
        self.waiting: collections.deque[int] = collections.deque()  # asked for, not yet forked
        self.joined: set[int] = set()
        self.pending: dict[int, tuple[float, multiprocessing.Process]] = {}  # agent -> (forked at, process)
        self.changed = threading.Condition()
        self.sub = node.on_presence(self.keys.alive_agents(), self._presence)

    def _presence(self, appeared: bool, key: str) -> None:
        who = self.keys.agent_of_token(key)
        if appeared and who is not None:
            with self.changed:
                self.joined.add(who[0])
                self.changed.notify()

    def ask(self, agents: list[int]) -> None:
        self.waiting.extend(agents)

    def due(self) -> list[int]:
        """The agents to fork now, as many as there is room for; the caller forks each and
        calls `forked`."""
        with self.changed:
            room = self._room() if self.waiting else 0
            return [self.waiting.popleft() for _ in range(min(room, len(self.waiting)))]

    def forked(self, agent: int, proc: multiprocessing.Process) -> None:
        with self.changed:
            self.pending[agent] = (time.monotonic(), proc)

    def wait_for_room(self, timeout: float | None = None) -> None:
        """Until fewer than `limit` agents are joining, or `timeout` seconds have passed."""
        end = math.inf if timeout is None else time.monotonic() + timeout
        with self.changed:
            while self._room() <= 0 and (left := end - time.monotonic()) > 0:
                oldest = min(t for t, _ in self.pending.values())
                wait = max(0.0, oldest + JOIN_WAIT_S - time.monotonic())
                self.changed.wait(min(SUPERVISE_S, wait, left))  # an exit notifies nobody

    def _room(self) -> int:
        now = time.monotonic()
        self.pending = {
            a: (t, p)
            for a, (t, p) in self.pending.items()
            if a not in self.joined and now - t < JOIN_WAIT_S and p.is_alive()
        }
        return self.limit - len(self.pending)

    def close(self) -> None:
        self.sub.undeclare()


class RunError(RuntimeError):
    """The run could not go on; `report` is what was seen until then."""

    def __init__(self, why: str, report: dict):
        super().__init__(why)
        self.report = report


def _terminated(signum, frame):
    """SIGTERM or SIGHUP ends the launcher as Ctrl-C does: every process stops, the report is written."""
    raise KeyboardInterrupt(signal.Signals(signum).name)


class RunConfig(SwarmSpec):
    method: str = Field("sirl", description="policy of every agent (sim.methods.make_agent_policy)")
    checkpoint: str | None = Field(
        None, description="weights the virtual agent serves (default for a method with one: its bundled checkpoint)"
    )
    listen: str | None = Field(
        None,
        description="also let the embedded router listen here for other hosts' "
        "routers (python -m deploy.router), e.g. tls/10.0.0.1:7447",
    )
    report: str = Field("out/run_swarm.json", description="JSON report; the PNG goes next to it")
    record: bool = Field(False, description="put the positions of every step in the report")
    quiet: bool = Field(False, description="no live grid: one line every --every steps")
    every: int = Field(50, ge=1, description="steps between lines with --quiet")
    measure_load: bool = Field(False, description="show the message load live")
    train: bool = Field(False, description="federal training (Algorithm 1) over the bus instead of a formation run")
    rounds: int = Field(10, ge=1, description="with --train: rounds of Algorithm 1")
    samples: str | None = Field(
        None, description="with --train: sample set (default runs/samples-<shape>.npz, made if missing)"
    )
    out: str = Field("runs/bus-train", description="with --train: directory for the virtual agent's checkpoint.pt")
    dashboard: int | None = Field(
        None,
        ge=0,
        le=65535,
        description=f"serve the live dashboard on 127.0.0.1:PORT ({dashboard.DEFAULT_PORT} "
        "if no PORT is given, 0: a free one; docs/dashboard.md)",
    )
    insecure: bool = Field(
        False, description="no credentials: plain tcp, no access control (refused with a --listen beyond loopback)"
    )
    max_agents: int = Field(
        acl.MAX_AGENTS,
        ge=1,
        description="with credentials: the agent ids the router admits, 0..N-1 (its policy is fixed when it starts)",
    )
    remote: str = Field(
        "",
        pattern=r"^(\d+(,\d+)*)?$",
        description="ids of the first agents started on other hosts, e.g. 15,16 (python -m agent --id 15 ...): "
        "the launcher does not start them, the world waits for them as for the others",
    )

    @property
    def remote_ids(self) -> set[int]:
        return {int(i) for i in self.remote.split(",") if i}


class Children:
    """The processes this launcher forked (through the forkserver), by name. Each is watched
    through a pidfd of its own: the forkserver's pipe says a child ended also when the forkserver
    itself died, leaving every child running (taken for dead, every service started twice)."""

    def __init__(self, ctx, endpoint: str, swarm: str, creds: Path | None = None):
        self.ctx = ctx
        self.common = ["--connect", endpoint, "--swarm", swarm, "--connect-timeout", str(CHILD_CONNECT_TIMEOUT_S)]
        self.common += ["--credentials", str(creds)] if creds is not None else []
        self.procs: dict[str, multiprocessing.Process] = {}
        self.args: dict[str, tuple[str, list[str]]] = {}
        self.fds: dict[str, int] = {}  # name -> pidfd, readable once that process has ended
        self.ended: set[str] = set()  # exits already seen

    def start(self, name: str, entry: str, argv: list[str]) -> int:
        p = self.ctx.Process(target=bus.child, args=(entry, self.common + argv, os.getpid()), name=name, daemon=False)
        with sigint_deferred():
            p.start()
        # multiprocessing polls every child it lists at each start (process._cleanup), a selector
        # each: half a million polls for a thousand agents, a quarter of a start-up's launcher
        # CPU. This launcher reaps its own (exited, stop), and its children end with it.
        vars(multiprocessing.process)["_children"].discard(p)  # (a private set, so not in typeshed)
        if name in self.fds:
            os.close(self.fds.pop(name))
        with contextlib.suppress(ProcessLookupError):  # gone already: its sentinel says so
            self.fds[name] = os.pidfd_open(p.pid or 0)
        self.procs[name], self.args[name] = p, (entry, argv)
        self.ended.discard(name)
        return p.pid or 0

    def restart(self, name: str, extra: list[str]) -> int:
        self.procs[name].join(0)
        entry, argv = self.args[name]
        return self.start(name, entry, argv + [a for a in extra if a not in argv])

    def exited(self) -> list[tuple[str, multiprocessing.Process]]:
        """Children that ended since the last call: one poll over the pidfds of those not yet
        seen to end (is_alive on each would make a selector of its own, every SUPERVISE_S). An
        exit code the forkserver could not pass on (it died first) reads 255, as multiprocessing
        gives it."""
        running = {self.fds.get(n, p.sentinel): (n, p) for n, p in self.procs.items() if n not in self.ended}
        out = [running[fd] for fd in multiprocessing.connection.wait(list(running), timeout=0) if isinstance(fd, int)]
        for _, p in out:
            p.join(EXIT_CODE_WAIT_S)  # the forkserver reaps it, then passes its exit code on
        self.ended |= {n for n, _ in out}
        return out

    def running(self, name: str) -> bool:
        fd = self.fds.get(name)
        if fd is None:
            return self.procs[name].is_alive()
        return not multiprocessing.connection.wait([fd], timeout=0)

    def agents(self) -> dict[str, multiprocessing.Process]:
        return {k: p for k, p in self.procs.items() if k.startswith("agent-")}

    def stop(self) -> None:
        """SIGTERM whoever is left, wait a little, SIGKILL the rest, reap all."""
        left = [n for n in self.procs if self.running(n)]
        for name in left:
            with contextlib.suppress(ProcessLookupError):
                self.procs[name].terminate()
        self._wait(left, GRACE_S)
        for name in [n for n in left if self.running(n)]:
            with contextlib.suppress(ProcessLookupError):
                self.procs[name].kill()
        self._wait(left, 1.0)
        for name, p in self.procs.items():
            p.join(0)
            if name in self.fds:
                os.close(self.fds.pop(name))

    def _wait(self, names: list[str], seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while (waiting := [n for n in names if self.running(n)]) and (left := deadline - time.monotonic()) > 0:
            multiprocessing.connection.wait([self.fds.get(n, self.procs[n].sentinel) for n in waiting], left)


@contextlib.contextmanager
def sigint_deferred():
    """A Ctrl-C during the block is raised once it ends: a fork request cut short leaves the
    forkserver half a message, and it dies of it with a traceback on the terminal."""
    if threading.current_thread() is not threading.main_thread():  # only the main thread is interrupted
        yield
        return
    got: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: got.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if got and callable(previous):
        previous(signal.SIGINT, None)


def pss_mb(pid: int | None) -> float | None:
    if pid is None:  # a process not started
        return None
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def available_mb() -> float | None:
    """Memory the processes this launcher starts may still take: the kernel's MemAvailable, or
    less where the launcher's memory cgroup (v1 or v2) is limited; None if neither is readable."""
    found: list[float] = []
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                found.append(int(line.split()[1]) / 1024)
        for line in Path("/proc/self/cgroup").read_text().splitlines():
            _, controllers, path = line.split(":", 2)
            if controllers == "memory":  # v1
                where, limit, usage = (
                    Path("/sys/fs/cgroup/memory", path.lstrip("/")),
                    "limit_in_bytes",
                    "usage_in_bytes",
                )
            elif controllers == "":  # v2
                where, limit, usage = Path("/sys/fs/cgroup", path.lstrip("/")), "max", "current"
            else:
                continue
            try:
                cap = (where / f"memory.{limit}").read_text().strip()
                if cap != "max":
                    found.append((int(cap) - int((where / f"memory.{usage}").read_text())) / 2**20)
            except (OSError, ValueError):
                pass  # that hierarchy not mounted here
    except (OSError, ValueError):
        pass
    return min(found) if found else None


def cpu_s(pid: int | None) -> float | None:
    """User + system CPU seconds of a process so far."""
    if pid is None:  # a process not started
        return None
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def stats(values: list[float]) -> dict | None:
    return {"mean": float(np.mean(values)), "max": float(np.max(values)), "n": len(values)} if values else None


def render(labeled: np.ndarray, tick: wire.Tick | None, line: str) -> Text:
    occupied = np.zeros(labeled.shape, dtype=bool)
    if tick is not None:
        _, pos = tick.arrays()
        occupied[pos[:, 0], pos[:, 1]] = True
    text = Text()
    for r in range(labeled.shape[0]):
        for c in range(labeled.shape[1]):
            if occupied[r, c]:
                text.append("● ", style="green" if labeled[r, c] else "red")
            else:
                text.append("· " if labeled[r, c] else "  ", style="yellow")
        text.append("\n")
    text.append(line)
    return text


def write_png(path: Path, labeled: np.ndarray, pos: np.ndarray, scale: int = 12) -> None:
    from PIL import Image

    img = np.full((*labeled.shape, 3), 255, dtype=np.uint8)
    img[labeled] = (255, 230, 150)
    if len(pos):
        inside = labeled[pos[:, 0], pos[:, 1]]
        img[pos[inside, 0], pos[inside, 1]] = (30, 140, 60)
        img[pos[~inside, 0], pos[~inside, 1]] = (200, 40, 40)
    Image.fromarray(img.repeat(scale, 0).repeat(scale, 1)).save(path)


class Run:
    """What the launcher sees of the run, from the ticks, for the display and the report."""

    def __init__(self, steps: int | None, shape: tuple[int, int], labeled: np.ndarray | None = None):
        self.steps = steps  # None: training, as many as the sessions take
        self.shape, self.clock = shape, checks.Clock()
        self.labeled = np.zeros(shape, dtype=bool) if labeled is None else labeled  # the target now
        self.changes: list[dict] = []  # changes of target seen on the ticks: step, shape, cells
        self.si: list[float | None] = []  # by step: tick t carries step t-1's; None where no tick said
        self.moves = 0
        self.agent_steps = 0
        self.positions: list[list[list[int]]] = []
        self.last: wire.Tick | None = None
        self.first: set[int] | None = None  # the ids placed at step 0
        self.t0: float | None = None
        self.t_end: float | None = None
        self.training: dict[str, Any] = {"sessions": 0, "updates": 0, "session_si": []}

    def tick(self, tick: wire.Tick, record: bool) -> str | None:
        """Take a tick of the world; why it is refused, if it is (a stale one is ignored)."""
        taken = checks.tick(tick, self.shape) or self.clock.take(tick.step)
        if taken is not True:
            return taken or None
        if tick.step == 0:
            self.t0 = time.monotonic()
            self.first = set(tick.arrays()[0].tolist())
        target = tick.labeled_map(self.shape)
        if target is not None and not np.array_equal(target, self.labeled):  # a change of target
            self.labeled = target
            self.changes.append({"step": tick.step, "shape": tick.target, "cells": int(target.sum())})
        if tick.si is not None:  # a restarted world's first tick has none, nor has a tick not seen
            self.si += [None] * (tick.step - 1 - len(self.si))
            self.si.append(tick.si)
            self.moves += tick.moves
        if not tick.done:
            self.agent_steps += tick.agents
        else:
            self.t_end = time.monotonic()
        if record:
            ids, pos = tick.arrays()
            self.positions.append([[int(i), int(r), int(c)] for i, (r, c) in zip(ids, pos)])
        s = tick.session
        if s is not None and s.phase != "place":  # training: sessions, their steps and SI
            if s.phase == "act" and s.t == 0:
                self.training["sessions"] += 1
                self.training["session_si"].append([tick.si])
            elif self.training["session_si"]:
                self.training["session_si"][-1].append(tick.si)
            self.training["updates"] += s.phase == "act"
        self.last = tick
        return None

    @property
    def done(self) -> bool:
        return self.last is not None and self.last.done

    def absent_at_start(self, agents: int) -> list[int] | None:
        """The initial agents (0..agents-1) the run started without (they had not joined by
        the world's start timeout); None before step 0."""
        return None if self.first is None else sorted(set(range(agents)) - self.first)

    def rate(self) -> float:
        if self.t0 is None or self.last is None or self.last.step == 0:
            return 0.0
        return self.last.step / ((self.t_end or time.monotonic()) - self.t0)

    def line(self) -> str:
        t = self.last
        if t is None:
            return "waiting for the world's first tick..."
        si = f"{t.si:.3f}" if t.si is not None else "-"
        where = f"  round {t.session.round} {t.session.kind} {t.session.phase} t={t.session.t}" if t.session else ""
        return (
            f"step {t.step}/{self.steps or '?'}{where}  SI {si}  moves {self.moves}  agents {t.agents}  "
            f"{self.rate():.1f} steps/s"
        )


def training_files(cfg: RunConfig, sirl: SirlConfig, shape, console: Console) -> tuple[str, Path]:
    """The sample set (made if missing) and the checkpoint a --train run writes, checked
    before any process starts."""
    if not methods.get(cfg.method).learned:
        raise MethodError(f"--train: --method {cfg.method} has no nets to train; choose a learned method")
    if cfg.checkpoint:
        raise MethodError("--train starts from fresh nets (seeded by --seed); --checkpoint is for formation runs")
    path = cfg.samples or f"runs/samples-{Path(shape.name).stem}.npz"
    try:
        sample_set.ensure(path, sirl, cfg.shape, console.print)
        load_plan(WorldConfig(train=cfg.method.lower(), samples=path), sirl, shape.labeled, cfg.agents or shape.agents)
    except ValueError as exc:
        raise MethodError(str(exc)) from exc
    ckpt = cli.directory(cfg.out, "--out") / "checkpoint.pt"
    if ckpt.exists():
        raise MethodError(f"--train: {ckpt} exists; a bus run trains from scratch, choose another --out")
    return path, ckpt


def final_weights(node: bus.Node, version: int, timeout: float = 30.0) -> int:
    """Wait until the virtual agent has applied the update of the last step (one per step) and
    return its version. One that was down or cut off for some steps (restarted, or frozen past
    its lease) never makes their updates: once its version has stood still for SETTLE_S, that
    is the final one (the report shows both)."""
    still = [-1, time.monotonic()]  # the version last answered, and since when

    def final(w: wire.Weights) -> bool:
        if w.version != still[0]:
            still[:] = [w.version, time.monotonic()]
        return w.version >= version or time.monotonic() - still[1] >= SETTLE_S

    try:
        return node.get_until(node.keys.weights_latest(), wire.Weights, final, timeout).version
    except TimeoutError:
        raise RuntimeError(f"the virtual agent did not reach version {version} within {timeout:.0f} s") from None


@dataclass
class Prepared:
    """What the checks before any process starts established."""

    shape: Shape
    sirl: SirlConfig
    agents: int
    checkpoint: str | Path | None
    samples: str | None = None
    creds: credentials.Credentials | None = None  # None: --insecure, or joining a router over tcp/


def secure(cfg: RunConfig, agents: int) -> credentials.Credentials | None:
    """The swarm's credentials, made in --credentials (default ~/.sirl/<swarm>) on first use;
    None with --insecure (loopback only) or when joining a router over tcp/. A --listen must
    then be a tls/ endpoint, named in the router's certificate."""
    where = Path(cfg.credentials) if cfg.credentials else credentials.default_dir(cfg.swarm)
    try:
        if cfg.connect:
            if not cfg.connect.startswith("tls/"):
                return None
            creds = credentials.Credentials(where)
            if not creds.has_ca():  # the launcher mints its agents' certificates
                cli.fail(f"credentials: {creds.path(credentials.CA, 'key')}: missing (the launcher mints its agents)")
            return creds
        if cfg.insecure:
            if cfg.listen and (cfg.listen.startswith("tls/") or not credentials.on_loopback(cfg.listen)):
                cli.fail(f"--insecure: --listen {cfg.listen} is not a tcp/ endpoint on loopback")
            return None
        if cfg.listen and not cfg.listen.startswith("tls/"):
            cli.fail(f"--listen {cfg.listen}: with credentials the router listens on tls/ (or --insecure on loopback)")
        if agents > cfg.max_agents:
            cli.fail(f"--max-agents {cfg.max_agents}: the swarm starts with {agents} agents")
        names = credentials.router_names([cfg.listen] if cfg.listen else [])
        return credentials.Credentials(where).make(cfg.swarm, names)
    except credentials.CredentialError as exc:
        cli.fail(str(exc))


def reach(cfg: RunConfig) -> None:
    """With --connect: a router answers there within --connect-timeout, or one error line
    and exit code 2 (Ctrl-C while waiting: 130), before the forkserver or any child starts."""
    assert cfg.connect is not None
    try:
        bus.connect(cfg.connect, cfg.connect_timeout, cfg.identity("tap-launcher")).close()
    except bus.ConnectError as exc:
        cli.fail(str(exc))
    except KeyboardInterrupt:
        raise SystemExit(130) from None


def prepare(cfg: RunConfig, console: Console) -> Prepared:
    """Refuse a bad shape, config, method, checkpoint or sample set before anything starts."""
    cli.writable(cfg.report, "--report")
    if cfg.dashboard:  # the user's port: one in use is refused now (the dashboard binds it as it starts)
        dashboard.bind(cfg.dashboard, "--dashboard").close()
    if not cfg.connect and (pid := bus.running_launcher(cfg.swarm)) is not None:
        cli.fail(f"--swarm {cfg.swarm}: already running on this host (launcher pid {pid}); choose another name")
    shape = load_shape(cfg.shape, cfg.mnist_dir)
    method = methods.get(cfg.method)
    method.agent_policy(NetConfig())  # refuses a method no single agent can run
    sirl = SirlConfig.load(cfg.config)
    agents = swarm_size(cfg, shape)
    if beyond := sorted(i for i in cfg.remote_ids if i >= agents):
        raise ShapeError(f"--remote {cfg.remote}: the swarm starts with agents 0..{agents - 1}, not {beyond[0]}")
    if (free := available_mb()) is not None and agents * AGENT_MB > free:
        cli.fail(
            f"--agents {agents}: their processes need about {agents * AGENT_MB / 1024:.1f} GiB "
            f"({AGENT_MB:.0f} MB each), and {free / 1024:.1f} GiB is available here"
        )
    if cfg.then and cfg.train:
        raise ShapeError("--then: a training run keeps its shape")
    retarget.schedule(shape, cfg.then, cfg.run_steps(sirl), cfg.mnist_dir)
    creds = secure(cfg, agents)
    if cfg.connect:
        reach(cfg)
    if cfg.train:
        samples, fresh = training_files(cfg, sirl, shape, console)
        return Prepared(shape, sirl, agents, fresh, samples, creds)
    ckpt = cfg.checkpoint or method.checkpoint
    if cfg.checkpoint and not method.learned:
        raise MethodError(f"--method {cfg.method}: a {method.kind} method takes no --checkpoint")
    if method.learned:
        if ckpt is None:
            raise MethodError(f"--method {cfg.method}: no bundled checkpoint; pass --checkpoint FILE")
        from learning import checkpoint  # torch, here only: the forkserver imports this module, not torch

        try:
            _, _, data = checkpoint.restore(ckpt, cfg.method.lower())
            checkpoint.check_fits(data, sirl, ckpt)
        except checkpoint.CheckpointError as exc:
            raise MethodError(str(exc)) from None
    return Prepared(shape, sirl, agents, ckpt, creds=creds)


class Launcher:
    """The embedded router (or a client of another), the forked services and agents, and what
    the launcher sees of the run: the live display, `ctl/add`, load and memory figures, the report."""

    def __init__(self, cfg: RunConfig, prep: Prepared, console: Console):
        self.cfg, self.prep, self.console = cfg, prep, console
        ctx = multiprocessing.get_context("forkserver")
        variant = methods.get(cfg.method).variant
        reads_window = variant is not None and variant.window
        ctx.set_forkserver_preload(
            (TRAINING_PRELOAD if cfg.train else []) + (WINDOW_PRELOAD if reads_window else []) + PRELOAD
        )
        # before any zenoh session exists in this process; with SIGINT ignored, which the
        # forkserver and its children inherit: a Ctrl-C is the launcher's to handle (it stops
        # them in order), not a traceback from a preload it cuts short
        interrupt = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            multiprocessing.forkserver.ensure_running()
        finally:
            signal.signal(signal.SIGINT, interrupt)
        self.started, self.started_at = time.monotonic(), time.time()
        creds = prep.creds
        if cfg.connect:
            me = cfg.identity("tap-launcher")
            self.endpoint, self.session = cfg.connect, open_session(bus.client_config(cfg.connect, tls=me), cfg)
        else:  # with credentials: mutual TLS and the swarm's access-control policy (transport.acl)
            self.endpoint = f"{'tls' if creds else 'tcp'}/127.0.0.1:{bus.free_port()}"
            self.session = open_session(
                bus.router_config(
                    [self.endpoint] + ([cfg.listen] if cfg.listen else []),
                    tls=creds.identity(credentials.ROUTER) if creds else None,
                    access=acl.policy(cfg.swarm, cfg.max_agents) if creds else None,
                ),
                cfg,
            )
            bus.write_endpoint(cfg.swarm, self.endpoint, creds.dir if creds else None)
        self.state = Path(tempfile.mkdtemp(prefix=f"sirl-{cfg.swarm}-"))  # what restarted services go on from
        self.node = bus.Node("tap-launcher", cfg.swarm, session=self.session)
        self.keys = self.node.keys
        self.children = Children(ctx, self.endpoint, cfg.swarm, creds.dir if creds else None)
        self.run = Run(None if cfg.train else cfg.run_steps(prep.sirl), prep.shape.labeled.shape, prep.shape.labeled)
        self.book = load.Book()
        self.memory: dict = {}
        self.cpu_at_start: dict[str, dict[int, float]] | None = None  # each process's CPU at step 0
        self.next_id = prep.agents
        self.joining = Joining(self.node, JOINING_PER_CORE * (os.cpu_count() or 1))
        self.live: Live | None = None
        self.shown = 0.0
        self.before_load: tuple[dict, int] | None = None
        self.timeline: list[dict] = []  # joins, departures, missed deadlines, exits and restarts
        self.unanswered: list[str] = []  # changes of target the world did not answer: it may still make them
        self.budgets = {name: supervise.Budget() for name in SERVICES}  # a service that cannot stay up ends the run
        self.supervised = 0.0
        self.looked = time.monotonic()  # the last look after the run (tend)
        self.continued: list[float] = []  # SIGCONTs since: the launcher, its router with it, was stopped

    def note(self, kind: str, **what: Any) -> None:
        """One line of the report's timeline, with the step and the time since launch."""
        step = self.run.last.step if self.run.last is not None else -1
        self.timeline.append({"t": round(time.monotonic() - self.started, 3), "step": step, "kind": kind, **what})

    def start(self) -> None:
        """The services, then agents 0..N-1."""
        cfg, prep = self.cfg, self.prep
        signal.signal(signal.SIGCONT, lambda signum, frame: self.continued.append(time.monotonic()))
        self.node.listen(self.keys.tick(), "tick", wire.Tick)
        self.node.listen(self.keys.event("*"), "event", wire.Event)
        self.node.serve(self.keys.add(), "add", wire.AddRequest)
        self.node.serve(self.keys.shape(), "shape", wire.ShapeRequest)
        self.dashboard_port = None if cfg.dashboard is None else cfg.dashboard or bus.free_port()
        self.dashboard_token = dashboard.token()
        if self.dashboard_port is not None:  # first, to see every tick; not restarted: the swarm never needs it
            argv = ["--port", str(self.dashboard_port), "--token", self.dashboard_token]  # forked: in no cmdline
            self.children.start("dashboard", dashboard.ENTRY, argv)
            self.console.print(
                f"dashboard: {dashboard.url(self.dashboard_port, self.dashboard_token)}", highlight=False
            )
        world = [
            "--shape",
            cfg.shape,
            "--seed",
            str(cfg.seed),
            "--steps",
            str(cfg.run_steps(prep.sirl)),
            "--agents",
            str(prep.agents),
        ]
        world += ["--mnist-dir", cfg.mnist_dir] if cfg.mnist_dir else []
        world += ["--config", cfg.config] if cfg.config else []
        world += [arg for then in cfg.then for arg in ("--then", then)]
        world += ["--state-dir", str(self.state / "world"), "--deadline-per-agent", f"{deadline_per_agent():g}"]
        world += ["--start-timeout", f"{cfg.start_timeout:g}", "--step-deadline", f"{cfg.step_deadline:g}"]
        world += ["--evict-after", str(cfg.evict_after)]
        if cfg.train:
            world += ["--train", cfg.method.lower(), "--rounds", str(cfg.rounds), "--samples", str(prep.samples)]
        self.children.start("world", SERVICES["world"], world)
        self.children.start(
            "pheromone_server", SERVICES["pheromone_server"], ["--state-dir", str(self.state / "pheromone_server")]
        )
        va = ["--method", cfg.method.lower()] + (["--checkpoint", str(prep.checkpoint)] if prep.checkpoint else [])
        self.children.start("virtual_agent", SERVICES["virtual_agent"], va)
        self.joining.ask(sorted(set(range(prep.agents)) - cfg.remote_ids))
        if cfg.remote_ids:
            self.console.print(
                f"waiting for agents {cfg.remote} of other hosts (--remote) to join; "
                f"after {cfg.start_timeout:g} s (--start-timeout) the run starts with whoever has joined",
                highlight=False,
                soft_wrap=True,
            )
        while self.joining.waiting:  # forked as joiners make room; meanwhile a death is seen, swarmctl answered
            self.joining.wait_for_room(SUPERVISE_S)
            while (item := self.node.recv(timeout=0)) is not None:
                self.tend(item)
            self.tend(None)

    def fork_waiting(self) -> None:
        """Fork as many of the agents asked for as there is room for among the joiners (Joining)."""
        for agent in self.joining.due():
            self.joining.forked(agent, self.add_agent(agent))

    def hand_over(self, report: dict) -> dict:
        """The report to the dashboard, if one runs, before close stops it: its pages keep it."""
        if self.dashboard_port is not None:
            dashboard.hand_over(self.dashboard_port, self.dashboard_token, self.cfg.report, report)
        return report

    def add_agent(self, agent: int) -> multiprocessing.Process:
        if self.prep.creds is not None:
            self.prep.creds.agent(agent)  # its certificate, minted before it starts
        name = f"agent-{agent}"
        self.children.start(name, AGENT, ["--id", str(agent), "--method", self.cfg.method])
        return self.children.procs[name]

    def follow(self) -> None:
        """Until the world's last tick: ticks, add requests, the display."""
        if not self.cfg.quiet:
            self.live = Live(
                render(self.prep.shape.labeled, None, self.run.line()),
                console=self.console,
                auto_refresh=False,
                transient=False,
            )
        try:
            with self.live or contextlib.nullcontext():
                while not self.run.done:
                    self.tend(self.node.recv(timeout=JOIN_POLL_S if self.joining.waiting else SUPERVISE_S))
        finally:  # rich ends its last frame without a newline where the output is not a terminal
            if self.live is not None and not self.console.is_terminal:
                self.console.print()
        if self.cfg.train:
            self.run.training["weights_version"] = final_weights(self.node, self.run.training["updates"])
        self.book.update(load.collect(self.node), self.run.agent_steps)

    def tend(self, item) -> None:
        """One look after the run: the children (every SUPERVISE_S), the agents waiting to be
        forked, and `item` from the inbox, if any: a tick, an event, or a swarmctl request."""
        if self.continued:  # stopped (SIGSTOP) since the last look: the world stepped on alone
            self.note("stopped", process="launcher", seconds=round(self.continued[-1] - self.looked, 1))
            self.continued.clear()
            self.run.clock.reopen()  # its next tick however far ahead
        self.looked = time.monotonic()
        if time.monotonic() - self.supervised >= SUPERVISE_S:
            self.supervise()
        self.fork_waiting()
        if item is not None and item[0] == "add":
            self.on_add(*item[1])
        elif item is not None and item[0] == "shape":
            self.on_shape(*item[1])
        elif item is not None and item[0] == "event":
            ev = item[1]
            self.note(ev.kind, id=ev.id, at=ev.step, cell=[ev.row, ev.col])
        elif item is not None:
            self.on_tick(item[1])

    def note_exits(self) -> list[tuple[str, multiprocessing.Process]]:
        """Every child that ended since the last look, noted in the timeline."""
        ended = self.children.exited()
        for name, proc in ended:
            self.note("exited", process=name, pid=proc.pid, code=proc.exitcode)
        return ended

    def supervise(self) -> None:
        """Note every child that ended; restart a service that died, within its restart budget
        (deploy.supervise: a service that cannot stay up ends the run)."""
        self.supervised = time.monotonic()
        for name, proc in self.note_exits():
            if name not in SERVICES:
                continue
            why = f"the {name} process exited (code {proc.exitcode})"
            if name == "world" and self.cfg.train:
                why += " during training (a training world is not restarted)"
                raise RunError(why, self.report(interrupted=False, ended=why))
            budget = self.budgets[name]
            if not budget.spend():
                why += f", {budget.why()}"
                raise RunError(why, self.report(interrupted=False, ended=why))
            pid = self.children.restart(name, ["--resume"] if name == "world" else [])
            self.note("restarted", process=name, pid=pid, restarts=budget.total)

    def on_add(self, query, req: wire.AddRequest) -> None:
        """Fresh ids for `req.count` agents, no more than the grid holds with a cell left free
        (as --agents: a full grid cannot move), answered at once; they are forked a few at a
        time (Joining), as at the start. The members counted: those the last tick placed, on
        any host, and this launcher's own that are running or waiting to be forked."""
        local = {int(n.removeprefix("agent-")) for n in self.children.agents() if self.children.running(n)}
        placed = set(self.run.last.arrays()[0].tolist()) if self.run.last is not None else set()
        members = len(local | placed) + len(self.joining.waiting)
        count = max(0, min(req.count, self.prep.shape.labeled.size - 1 - members))
        if self.prep.creds is not None:  # the router's policy admits ids below --max-agents only
            count = max(0, min(count, self.cfg.max_agents - self.next_id))
        ids = list(range(self.next_id, self.next_id + count))
        self.note("added", asked=req.count, ids=ids)  # an operator's request: swarmctl says what was not added
        self.next_id += count
        self.joining.ask(ids)
        self.node.reply(query, self.keys.add(), wire.Added(ids=ids))
        self.fork_waiting()

    def on_shape(self, query, req: wire.ShapeRequest) -> None:
        """`swarmctl shape SPEC`: the shape read here (this host's files and --mnist-dir),
        refused unless it lies on the swarm's grid, then asked of the world (ctl/target), which
        answers the step it applies from; its answer, or why not, goes back to swarmctl."""
        try:
            shape = load_shape(req.spec, self.cfg.mnist_dir)
            changes = self.run.changes  # the refusal names the target now, not the one launched with
            retarget.fits(Shape(changes[-1]["shape"], self.run.labeled) if changes else self.prep.shape, shape)
        except ShapeError as exc:
            answer = wire.Retargeted(error=str(exc))
        else:
            if self.cfg.train:
                replies = [wire.Retargeted(error="a training run keeps its shape")]
            else:
                replies = self.node.get(self.keys.target(), wire.Target.of(shape), wire.Retargeted, timeout=TARGET_S)
            if not replies:  # a frozen world handles the request when it goes on: a tick will show it
                self.unanswered.append(shape.name)
            answer = replies[0] if replies else wire.Retargeted(error=UNANSWERED)
        if answer.error is None:
            self.note("retarget", shape=answer.shape, cells=answer.cells, at=answer.step)
        else:  # an operator's request, not a bad message: swarmctl prints why
            self.note(
                "retarget refused" if answer.error != UNANSWERED else "retarget unanswered",
                spec=req.spec,
                why=answer.error,
            )
        self.node.reply(query, self.keys.shape(), answer)

    def on_tick(self, tick: wire.Tick) -> None:
        run = self.run
        changes = len(run.changes)
        if (why := run.tick(tick, self.cfg.record)) is not None:
            self.node.counters.dropped("tick", why, "world")
            return
        if len(run.changes) > changes and run.changes[-1]["shape"] in self.unanswered:
            change = run.changes[-1]  # a change the world made after the launcher stopped waiting
            self.unanswered.remove(change["shape"])
            self.note("retarget", shape=change["shape"], cells=change["cells"], at=change["step"], answered=False)
        if self.book.due():
            self.book.update(load.collect(self.node, timeout=1.0), run.agent_steps)
        if tick.step == 0 and self.cpu_at_start is None:
            self.cpu_at_start = self.cpu()
        if self.cfg.train and tick.step == 20 and not self.memory:
            self.memory = self.pss()
        if self.cfg.quiet:
            if tick.step % self.cfg.every == 0 or tick.done:
                self.console.print(run.line() + self.load_line("  "), highlight=False, soft_wrap=True)
        elif time.monotonic() - self.shown > 0.1 or tick.done:
            self.show(tick)

    def show(self, tick: wire.Tick) -> None:
        """The live grid, with the message load since the last frame if asked."""
        assert self.live is not None  # not quiet
        self.live.update(render(self.run.labeled, tick, self.run.line() + self.load_line("\n")), refresh=True)
        self.shown = time.monotonic()

    def load_line(self, before: str) -> str:
        """With --measure-load, the message load since the last call (`before` it), else ''."""
        if not self.cfg.measure_load:
            return ""
        now, line = load.totals(load.collect(self.node, timeout=0.5)), ""
        if self.before_load is not None:
            diff = load.difference(now, self.before_load[0])
            lp = load.per_agent_step(diff, self.run.agent_steps - self.before_load[1], 0)
            line = f"{before}load: {lp['messages_per_agent_step']:.2f} msgs, {lp['bytes_per_agent_step']:.0f} B per agent-step"
        self.before_load = (now, self.run.agent_steps)
        return line

    def cpu(self) -> dict[str, dict[int, float]]:
        """CPU seconds so far of every live process, by role (`agents`, the launcher with its
        router, each service) and pid; a process gone is left out, as its /proc is."""
        procs = {"agents": list(self.children.agents().values())}
        procs |= {n: [self.children.procs[n]] for n in SERVICES}
        out = {
            role: {p.pid: c for p in ps if p.pid is not None and (c := cpu_s(p.pid)) is not None}
            for role, ps in procs.items()
        }
        return {**out, "launcher": {os.getpid(): cpu_s(os.getpid()) or 0.0}}

    def pss(self) -> dict:
        """The PSS of every live agent and service. A formation run's is read for its report,
        once the steps are done and its CPU counted: at 1,000 agents the reading takes the
        launcher about a second of CPU, which mid-run held the swarm up. A training run's is
        read at its step 20."""
        agents = [m for p in self.children.agents().values() if (m := pss_mb(p.pid)) is not None]
        return {
            "agent_pss_mb": stats(agents),
            "service_pss_mb": {n: pss_mb(self.children.procs[n].pid) for n in SERVICES},
        }

    def report(self, interrupted: bool, ended: str = "finished") -> dict:
        cfg, run = self.cfg, self.run
        loads = self.book.all()
        cpu, start = self.cpu(), self.cpu_at_start or {}
        total = {role: sum(by_pid.values()) if by_pid else None for role, by_pid in cpu.items()}
        last = run.last
        agents = [m for m in loads if m.process.startswith("agent-")]  # what the agents send and receive
        out = {
            "shape": self.prep.shape.name,
            "method": cfg.method,
            "seed": cfg.seed,
            "steps": None if cfg.train else cfg.run_steps(self.prep.sirl),  # a training run's are its rounds
            "agents": self.prep.agents,
            "final_agents": last.agents if last else 0,
            "last_step": last.step if last else None,  # `steps` is what was asked for
            "absent_at_start": run.absent_at_start(self.prep.agents),
            "final_si": run.si[-1] if run.si else None,
            "si": run.si,
            "total_moves": run.moves,
            "steps_per_s": run.rate(),
            "wall_s": time.monotonic() - self.started,
            "endpoint": self.endpoint,
            "message_load": load.per_agent_step(load.totals(loads), self.book.agent_steps, len(loads)),
            "agent_load": load.per_agent_step(load.totals(agents), self.book.agent_steps, len(agents)),
            "refused": load.refused(loads),
            "memory": self.memory or self.pss(),
            "cpu_ms_per_agent_step": 1000 * total["agents"] / run.agent_steps  # None: not known, or no step
            if total["agents"] is not None and run.agent_steps
            else None,
            "cpu_s": total,
            "agent_steps": run.agent_steps,
            "cpu_s_stepping": {  # from step 0 on: a process started later counts whole, one gone not at all
                role: sum(c - start.get(role, {}).get(pid, 0.0) for pid, c in by_pid.items()) if by_pid else None
                for role, by_pid in cpu.items()
            }
            if self.cpu_at_start is not None
            else None,  # no step 0: nothing but start-up
            "final_positions": [[int(i), int(r), int(c)] for i, (r, c) in zip(*last.arrays())] if last else [],
            "interrupted": interrupted,
            "ended": ended,
            "started_at": self.started_at,
            "timeline": self.timeline,
            "restarts": {name: b.total for name, b in self.budgets.items()},
            "changes": run.changes,
        }
        if run.changes:  # the target the final positions are scored on
            out["final_target"] = ["".join("#" if c else "." for c in row) for row in run.labeled]
        if cfg.record:
            out["positions"] = run.positions
        if cfg.train:
            out["training"] = {"rounds": cfg.rounds, "checkpoint": str(self.prep.checkpoint), **run.training}
        return out

    def close(self) -> None:
        """Stop every process (ctl/stop, then signals), close the session, remove the endpoint file."""
        try:
            self.node.put(self.keys.stop(), wire.Empty())
        except zenoh.ZError:
            pass
        self.children.stop()
        self.joining.close()
        self.node.close()
        self.session.close()
        if not self.cfg.connect:
            bus.endpoint_file(self.cfg.swarm).unlink(missing_ok=True)
        shutil.rmtree(self.state, ignore_errors=True)


def open_session(config: zenoh.Config, cfg: RunConfig) -> zenoh.Session:
    """The launcher's session (its router, or its client of --connect's); one error line if
    zenoh refuses an endpoint (no port, an address not this host's, a port in use)."""
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        what = f"--connect {cfg.connect}" if cfg.connect else f"--listen {cfg.listen}" if cfg.listen else "the router"
        cli.fail(f"{what}: {bus.zenoh_reason(exc)}")


def launch(cfg: RunConfig, console: Console) -> dict:
    launcher = Launcher(cfg, prepare(cfg, console), console)
    try:
        launcher.start()
        launcher.follow()
        return launcher.hand_over(launcher.report(interrupted=False))
    except (KeyboardInterrupt, bus.Stopped) as stop:  # the report of what was seen, with the last load figures taken
        console.print("interrupted: stopping every process", style="bold yellow")
        launcher.note_exits()  # a child that died since the last supervision (SUPERVISE_S) is in the report
        ended = "ctl/stop (swarmctl stop)" if isinstance(stop, bus.Stopped) else str(stop) or "SIGINT"
        return launcher.hand_over(launcher.report(interrupted=True, ended=ended))
    except RunError as exc:
        launcher.hand_over(exc.report)
        raise
    except (RuntimeError, zenoh.ZError) as exc:
        raise RunError(str(exc), launcher.hand_over(launcher.report(interrupted=False, ended=f"error: {exc}"))) from exc
    finally:
        launcher.close()


def write_report(cfg: RunConfig, report: dict) -> Path:
    path = Path(cfg.report)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(report, indent=1))
    except OSError as exc:  # checked before the run; gone or full since
        cli.fail(f"--report {path}: cannot write ({exc.strerror or exc})")
    return path


def main(argv: list[str] | None = None) -> int:
    bus.set_title("launcher")
    bus.raise_open_files()  # its embedded router holds a socket per process
    argv = dashboard.with_port(sys.argv[1:] if argv is None else argv)  # a bare --dashboard takes the default port
    cfg = bus.parse_config(RunConfig, argv, "deploy/run_swarm.py", __doc__.split("\n\n")[0])
    console = Console(stderr=cfg.quiet)
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, _terminated)
    try:
        report = launch(cfg, console)
    except RunError as exc:  # it ended on an error: the report still tells what was seen
        write_report(cfg, exc.report)
        err = Console(stderr=True)
        err.print(f"error: {exc}; wrote {cfg.report}", style="bold red", highlight=False, markup=False, soft_wrap=True)
        return 2
    except (ShapeError, MethodError, ConfigError) as exc:
        Console(stderr=True).print(f"error: {exc}", style="bold red", highlight=False, markup=False, soft_wrap=True)
        return 2
    except KeyboardInterrupt:  # before the launcher was up: nothing ran, nothing to report
        print("interrupted while starting: no report", file=sys.stderr)
        return 130
    path = write_report(cfg, report)
    labeled = load_shape(cfg.shape, cfg.mnist_dir).labeled
    if "final_target" in report:  # after a change of target
        labeled = np.array([[c == "#" for c in row] for row in report["final_target"]], dtype=bool)
    pos = np.array([p[1:] for p in report["final_positions"]], dtype=np.int64).reshape(-1, 2)
    write_png(path.with_suffix(".png"), labeled, pos)
    ml = report["message_load"]
    si = f"{report['final_si']:.4f}" if report["final_si"] is not None else "-"
    if absent := report["absent_at_start"]:
        ids = ",".join(map(str, absent))
        console.print(f"started without agents {ids}: not joined by --start-timeout", highlight=False, soft_wrap=True)
    console.print(
        f"{'interrupted: last' if report['interrupted'] else 'final'} SI {si}, {report['total_moves']} moves, "
        f"{report['steps_per_s']:.1f} steps/s, {ml['messages_per_agent_step']:.2f} msgs and "
        f"{ml['bytes_per_agent_step']:.0f} B per agent-step; wrote {path} and {path.with_suffix('.png')}",
        highlight=False,
        soft_wrap=True,  # one line, also where the output is not a terminal
    )
    return 130 if report["interrupted"] else 0


if __name__ == "__main__":
    sys.exit(main())
