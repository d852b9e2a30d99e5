"""The dashboard's zenoh side: what a page shows, gathered from the bus by one thread.

The feed is an observer like swarmctl and deploy.load (process `tap-dashboard`): its
subscriptions (ticks, membership events, agents' liveliness) only put into its node's inbox, so
a slow dashboard queues its own messages and never holds the swarm up; its queries are the ones
swarmctl and deploy.load ask (`proc/*`, `load/*`, `ctl/kill/<id>`, `ctl/add`). One thread owns
the node (the counters have one writer); pages read the state under a lock, as deltas since
their `Cursor`. A message that fails to decode, or a tick whose cells lie off the grid, is
dropped and counted, never raised.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import numpy as np
import zenoh
from pydantic import BaseModel, Field, TypeAdapter

from deploy import load, swarmctl
from deploy.dashboard.processes import Processes
from pheromone_server.core import PheromoneMap
from transport import bus, wire

log = logging.getLogger("sirl.dashboard")
NAME = "tap-dashboard"  # a tap: left out of the load figures and of its own process table
RECV_S = 0.05  # how often the bus thread looks at the page's requests between messages
PS_EVERY_S, PS_TIMEOUT_S = 1.0, 1.0  # process table: how often, and how long a process has to answer
LOAD_EVERY_S = 2.0  # load counters
FROZEN_STEPS = 2  # an agent that missed its deadline this recently is drawn frozen


def bits(labeled: np.ndarray) -> str:
    """A labeled map as the page reads it: row by row, 1 for a cell of the shape."""
    return "".join("1" if x else "0" for x in labeled.ravel())


def agent_ticks(loads: list[wire.Load]) -> int:
    """The ticks the agents of `loads` received: the agent-steps their counters cover."""
    return sum(m.counters.get("tick", [0] * 5)[wire.RECV_MSGS] for m in loads if m.process.startswith("agent-"))


class Kill(BaseModel):
    op: Literal["kill"]
    id: int = Field(ge=0)


class Add(BaseModel):
    op: Literal["add"]
    count: int = Field(ge=1, le=1000)  # wire.AddRequest's bound


class ShowPheromone(BaseModel):
    op: Literal["pheromone"]
    on: bool


class Finished(BaseModel):
    """The launcher's report at the end of a run, and where it writes it."""

    path: str
    report: dict[str, Any]


Request = Kill | Add | ShowPheromone
REQUEST: TypeAdapter[Request] = TypeAdapter(Annotated[Request, Field(discriminator="op")])


@dataclass
class Cursor:
    """What one page has been sent: the feed's frames are deltas from here."""

    hello: bool = False
    step: int = -1
    series: int = 0
    load: int = 0
    procs: int = 0
    notes: int = 0
    final: bool = False
    report: int = 0
    pheromone: bool = False  # the page asked for the map
    target: int = 0  # the version of the target it draws


class Feed:
    """The state every page shows, kept by the bus thread (`run`)."""

    def __init__(self, node: bus.Node):
        self.node, self.keys = node, node.keys
        self.requests: queue.SimpleQueue[Kill | Add] = queue.SimpleQueue()
        self.on_change: Callable[[], None] = lambda: None
        self.stopping = threading.Event()
        self.lock = threading.Lock()
        self.info: wire.Info | None = None
        self.medium: PheromoneMap | None = None
        self.target: dict[str, str] = {}  # the shape's name and its labeled map as a string of 0 and 1
        self.target_version = 0  # one more at every change of target the ticks carry
        self.target_packed: bytes | None = None  # the last tick's `labeled`, as it came
        self.step, self.done = -1, False
        self.agents: list[list[int | str]] = []  # [id, row, col, code] of the last tick
        self.cells: dict[int, tuple[int, int]] = {}
        self.series: list[list[float]] = []  # [step, si, moves]
        self.first: tuple[int, float] | None = None  # (step, monotonic) of the first tick seen
        self.final: dict[str, Any] | None = None
        self.missed: dict[int, int] = {}  # agent -> step of its last missed deadline
        self.table = Processes()
        self.load_points: list[dict] = []
        self.book = load.Book(LOAD_EVERY_S)
        self.notes: list[str] = []
        self.dropped = 0  # bad messages this dashboard dropped (node.counters)
        self.report: Finished | None = None
        self.report_version = 0
        self.ps_due = 0.0

    # ------------------------------------------------------------ the bus thread

    def run(self) -> None:
        """Subscribe, learn the swarm's shape from the world's `info`, then follow it until `stop`."""
        node = self.node
        node.listen(self.keys.tick(), "tick", wire.Tick)
        node.listen(self.keys.event("*"), "event", wire.Event)
        node.watch(self.keys.alive_agents(), "alive")
        while self.info is None and not self.stopping.is_set():
            replies = node.get(self.keys.info(), wire.Empty(), wire.Info, timeout=1.0)
            try:
                if replies:
                    self.hello(replies[0])
            except ValueError as exc:  # a config that is not a SirlConfig: asked again
                node.counters.dropped("info", str(exc))
            if self.info is None:
                self.stopping.wait(0.2)
        while not self.stopping.is_set():
            try:
                self.turn()
            except zenoh.ZError as exc:  # the router went away (the run ended): keep the last state
                log.warning("bus: %s", bus.zenoh_reason(exc))
                self.stopping.wait(1.0)

    def turn(self) -> None:
        try:
            item = self.node.recv(timeout=RECV_S)
        except bus.Stopped:
            item = None
            self.stopped()
        if item is not None:
            self.take(*item)
        dropped = sum(row[wire.DROPPED] for row in self.node.counters.table.values())
        if dropped != self.dropped:
            with self.lock:
                self.dropped = dropped
            self.on_change()
        while not self.requests.empty():
            self.ask(self.requests.get())
        now = time.monotonic()
        if now >= self.ps_due:
            self.ps_due = now + PS_EVERY_S
            self.poll_processes(now)
        if self.book.due():
            self.poll_load()

    def hello(self, info: wire.Info) -> None:
        with self.lock:
            self.info = info
            self.medium = PheromoneMap(info.labeled_map(), info.sirl_config())
            self.target = {"shape": info.shape, "labeled": bits(self.medium.labeled)}
        self.on_change()

    def take(self, tag: str, msg: Any) -> None:
        if tag == "tick":
            try:
                self.on_tick(msg)
            except ValueError as exc:  # cells off the grid (the pheromone server drops it too), SI not a number
                self.node.counters.dropped("tick", str(exc))
        elif tag == "event":
            self.on_event(msg)
        elif tag == "alive":
            appeared, key = msg
            who = self.keys.agent_of_token(key)
            if who is not None:
                with self.lock:
                    self.table.token(*who, appeared)
                self.on_change()

    def on_tick(self, tick: wire.Tick) -> None:
        assert self.medium is not None
        if tick.si is not None and not math.isfinite(tick.si):  # no page could read it (JSON has no NaN)
            raise ValueError(f"tick {tick.step}: SI {tick.si}")
        if tick.step <= self.step:
            return
        self.medium.apply(tick)  # raises on cells off the grid, before anything is kept
        ids, pos = tick.arrays()
        labeled = self.medium.labeled
        retargeted = tick.labeled is not None and tick.labeled != self.target_packed
        agents = []
        for i, (r, c) in zip(ids.tolist(), pos.tolist()):
            before = self.cells.get(i)
            if self.missed.get(i, -FROZEN_STEPS - 1) >= tick.step - FROZEN_STEPS or i in self.table.silent:
                code = "f"
            elif before is not None and before != (r, c):
                code = "m"
            else:
                code = "i" if labeled[r, c] else "o"
            agents.append([i, r, c, code])
        with self.lock:
            self.step, self.agents = tick.step, agents
            self.done = self.done or tick.done  # a tick still on its way after a ctl/stop does not reopen the run
            self.cells = {i: (r, c) for i, r, c, _ in agents}
            if retargeted:  # a change of target (docs/retarget.md): the pages draw the new shape
                self.target_packed, self.target_version = tick.labeled, self.target_version + 1
                self.target = {"shape": tick.target or "", "labeled": bits(labeled)}
            if self.first is None:
                self.first = (tick.step, time.monotonic())
            if tick.si is not None:
                self.series.append([tick.step, tick.si, tick.moves])
            if tick.done:
                self.final = self.summary(tick)
        self.on_change()

    def summary(self, tick: wire.Tick) -> dict[str, Any]:
        """The end of the run as the ticks told it (the launcher's report may follow)."""
        return self.summary_at(tick.step, tick.si, tick.agents)

    def summary_at(self, step: int, si: float | None, agents: int) -> dict[str, Any]:
        """The summary of the ticks seen up to `step`; its moves are those of the ticks this
        dashboard saw (one that joined late saw fewer than the run made)."""
        assert self.first is not None
        took = time.monotonic() - self.first[1]
        return {
            "step": step,
            "si": si,
            "moves": int(sum(m for _, _, m in self.series)),
            "agents": agents,
            "steps_per_s": (step - self.first[0]) / took if took > 0 else None,
        }

    def stopped(self) -> None:
        """`ctl/stop` (swarmctl stop, or the launcher as it ends): a run stopped before its last
        tick sends no `done` one, so its summary is the last tick's. A run already over (the
        launcher's own stop after its last tick) is no news."""
        with self.lock:
            if self.done:
                return
            self.done = True
            if self.first is not None:
                self.final = self.summary_at(self.step, self.series[-1][1] if self.series else None, len(self.agents))
        self.noted("the swarm was stopped (ctl/stop)")

    def on_event(self, ev: wire.Event) -> None:
        if ev.kind == "missed":
            self.missed[ev.id] = ev.step
        elif ev.kind == "left" or ev.step > 0:  # not the placing of the initial swarm
            self.noted(f"step {ev.step}: agent {ev.id} {ev.kind} at ({ev.row}, {ev.col})")

    def ask(self, req: Kill | Add) -> None:
        """A page's kill or add, asked as swarmctl asks it."""
        node = self.node
        if isinstance(req, Kill):
            killed = node.get(self.keys.kill(req.id), wire.Empty(), wire.Killed, timeout=3.0)
            self.noted(f"killed agent {req.id} (pid {killed[0].pid})" if killed else f"agent {req.id}: no answer")
        else:
            added = node.get(self.keys.add(), wire.AddRequest(count=req.count), wire.Added, timeout=10.0)
            ids = [i for r in added for i in r.ids]
            if not added:
                self.noted("add: no launcher answered")
            elif ids:
                self.noted("added agents " + " ".join(map(str, ids)))
            if added and len(ids) < req.count:  # as swarmctl says it
                self.noted(f"add: {req.count - len(ids)} not added: {swarmctl.NO_ROOM}")

    def noted(self, line: str) -> None:
        with self.lock:
            self.notes.append(line)
        self.on_change()

    def poll_processes(self, now: float) -> None:
        polled = self.table.measure(swarmctl.processes(self.node, timeout=PS_TIMEOUT_S), now)
        with self.lock:
            self.table.take(polled)
        self.on_change()

    def poll_load(self) -> None:
        """The swarm's load since the last poll, by key class, from the latest counters of every
        process (deploy.load.Book: one that answered late this time still counts), per agent-step
        as the agents count them (the ticks they received, in the same answers): a late answer
        then skews neither side, where the ticks this dashboard saw would be off by a poll's wait."""
        loads = []
        for m in load.collect(self.node, timeout=1.0):
            if all(len(row) == 5 for row in m.counters.values()):
                loads.append(m)
            else:
                self.node.counters.dropped("load", f"{m.process}: a counter row that is not 5 numbers")
        before, ticks = load.totals(self.book.all()), agent_ticks(self.book.all())
        self.book.update(loads, 0)  # the agent-steps come from the agents' own counters
        steps = agent_ticks(self.book.all()) - ticks
        if not before or steps <= 0:
            return
        diff = load.difference(load.totals(self.book.all()), before)
        rates = load.per_agent_step(diff, steps, len(self.book.latest))
        by = {c: [v[k] for k in ("messages", "bytes", "received_messages", "received_bytes", "dropped")]
              for c, v in rates["by_key_class"].items()}  # fmt: skip
        with self.lock:
            self.load_points.append({"step": self.step, "by": by})
        self.on_change()

    # ------------------------------------------------------------ the pages' side

    def finished(self, report: Finished) -> int:
        """The launcher's report, for every page; its version."""
        with self.lock:
            self.report = report
            self.report_version += 1
            version = self.report_version
        self.on_change()
        return version

    def frame(self, cur: Cursor) -> dict | None:
        """What is new for the page at `cur` (None: nothing), moving `cur` on."""
        with self.lock:
            out: dict[str, Any] = {}
            if self.info is not None and not cur.hello:
                info, cur.hello, cur.target = self.info, True, self.target_version
                out["hello"] = {
                    "shape": self.target["shape"],
                    "rows": info.rows,
                    "cols": info.cols,
                    "labeled": self.target["labeled"],
                    "steps": info.steps,
                    "agents": info.agents,
                    "host": bus.HOST,
                }
            if self.target_version != cur.target:
                out["target"], cur.target = self.target, self.target_version
            if self.step != cur.step:
                cur.step = self.step
                out |= {"step": self.step, "done": self.done, "agents": self.agents}
                if cur.pheromone and self.medium is not None:
                    out["pheromone"] = np.round(self.medium.map[0], 3).ravel().tolist()
            if len(self.series) > cur.series:
                out["series"], cur.series = self.series[cur.series :], len(self.series)
            if len(self.load_points) > cur.load:
                out["load"], cur.load = self.load_points[cur.load :], len(self.load_points)
            if self.table.version != cur.procs:
                out["procs"], cur.procs = self.table.rows, self.table.version
            if len(self.notes) > cur.notes:
                out["notes"], cur.notes = self.notes[cur.notes :], len(self.notes)
            if self.final is not None and not cur.final:
                out["final"], cur.final = self.final, True
            if self.report is not None and self.report_version != cur.report:
                out["report"], cur.report = self.report.model_dump(), self.report_version
            if not out:
                return None
            return out | {"now": time.time(), "dropped": self.dropped}
