"""A deterministic simulated bus for the sans-I/O cores (transport.events): a whole swarm in
one process, no zenoh, no threads, no wall clock.

It keeps zenoh's semantics where the cores can tell: key expressions with `*` (one chunk) and
`**` (any chunks), every matching subscriber gets each put (its own too), a query goes to
every matching queryable and the asker takes the first valid reply (none: an empty answer at
once when nobody serves the key, else after transport.bus.ASK_TIMEOUT_S), liveliness tokens
are seen by watchers with history and go when their process dies (after `lease` seconds) or
exits, and payloads travel as bytes through transport.wire, counted per process as the real
nodes count them. Time is virtual: each delivery takes `Faults.latency` plus a seeded extra
delay, timers fire at their virtual deadline, and events at the same instant are handled in
the order they were sent. Loss, duplication, delay (and so reordering) are drawn from the
bus's seed; `at` schedules anything, a process's death included, at a virtual time. What a
core `Save`s outlives it (`saved`), as a file in its state directory does.
"""

from __future__ import annotations

import heapq
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import numpy as np

from transport import events, wire
from transport.bus import ASK_TIMEOUT_S, Core

LINK_NEWS_S = 0.01  # a lost link is reported after the tokens it took with it (zenoh: by a few ms)


@dataclass(frozen=True)
class Faults:
    """What the simulated network does to each delivery (one put to one subscriber)."""

    latency: float = 1e-4  # seconds, every delivery
    delay: float = 0.0  # extra seconds, uniform in [0, delay]: deliveries overtake each other
    loss: float = 0.0  # probability that a delivery is lost
    duplicate: float = 0.0  # probability that a delivery arrives twice
    classes: frozenset[str] | None = None  # key classes the faults hit (None: all); others only see latency


def intersects(expr: str, key: str) -> bool:
    """Whether key expression `expr` (with * and **) matches the concrete key `key`."""
    return _match(expr.split("/"), key.split("/"))


def _match(e: list[str], k: list[str]) -> bool:
    if not e:
        return not k
    if e[0] == "**":
        return any(_match(e[1:], k[i:]) for i in range(len(k) + 1))
    return bool(k) and (e[0] == "*" or e[0] == k[0]) and _match(e[1:], k[1:])


@dataclass
class _Node:
    children: dict[str, _Node] = field(default_factory=dict)
    subs: dict[str, tuple[int, Process]] = field(default_factory=dict)  # name -> (declared as, subscriber)


class Subscriptions:
    """Subscribers by key expression, in a tree of chunks: a put finds its subscribers by
    walking its key's chunks, not by testing every expression (a swarm holds one or more per
    agent). The same matches as `intersects`, in the same order: exact expressions before
    those with wildcards, each in the order declared (a repeated declaration keeps its place)."""

    def __init__(self) -> None:
        self._root = _Node()
        self._declared = itertools.count()

    def add(self, proc: Process, expr: str) -> None:
        node = self._root
        for chunk in expr.split("/"):
            node = node.children.setdefault(chunk, _Node())
        held = node.subs.get(proc.name)
        node.subs[proc.name] = (next(self._declared) if held is None else held[0], proc)

    def remove(self, name: str, expr: str) -> None:
        path = [self._root]
        for chunk in expr.split("/"):
            if (node := path[-1].children.get(chunk)) is None:
                return
            path.append(node)
        path[-1].subs.pop(name, None)
        for parent, chunk, node in zip(reversed(path[:-1]), reversed(expr.split("/")), reversed(path[1:])):
            if node.subs or node.children:
                break
            del parent.children[chunk]  # no empty branches left behind by a moving swarm

    def match(self, key: str) -> list[tuple[Process, str]]:
        """Every (subscriber, expression) that matches the concrete `key`."""
        found: dict[tuple[str, str], tuple[bool, int, Process]] = {}
        self._walk(self._root, key.split("/"), 0, [], found)
        return [(proc, expr) for (_, expr), (_, _, proc) in sorted(found.items(), key=lambda kv: kv[1][:2])]

    def _walk(self, node: _Node, key: list[str], i: int, path: list[str], found: dict) -> None:
        if i == len(key):
            expr = "/".join(path)
            for name, (order, proc) in node.subs.items():
                found[name, expr] = ("*" in expr, order, proc)
        if (deep := node.children.get("**")) is not None:  # any number of chunks, none included
            for j in range(i, len(key) + 1):
                self._walk(deep, key, j, [*path, "**"], found)
        if i < len(key):
            for chunk in {key[i], "*"}:
                if chunk != "**" and (child := node.children.get(chunk)) is not None:
                    self._walk(child, key, i + 1, [*path, chunk], found)


@dataclass
class Process:
    """One core on the bus, with what it declared."""

    name: str
    core: Core
    counters: wire.Counters
    subs: dict[str, type[wire.Message]] = field(default_factory=dict)
    serves: dict[str, type[wire.Message]] = field(default_factory=dict)
    watches: list[str] = field(default_factory=list)
    tokens: list[str] = field(default_factory=list)
    timers: dict[str, int] = field(default_factory=dict)  # name -> generation armed
    alive: bool = True
    links: bool = False  # told of its own link (events.WatchLink)
    cut: bool = False  # its link to the router is down (SimBus.cut)
    frozen_until: float = -math.inf  # stopped until then (SimBus.freeze)


class SimBus:
    def __init__(self, swarm: str = "sim", seed: int = 0, faults: Faults = Faults(), lease: float = 0.0):
        self.keys = wire.Keys(swarm)
        self.faults, self.lease = faults, lease
        self.draw = np.random.default_rng([seed, 0x5B05])
        self.now = 0.0
        self.procs: dict[str, Process] = {}
        self._queue: list[tuple[float, int, Callable[[], None]]] = []
        self._seq = itertools.count()
        self._queries = itertools.count()
        self._pending: dict[int, tuple[str, str, type[wire.Message]]] = {}  # query -> asker, key, model
        self._subs = Subscriptions()
        self.saved: dict[tuple[str, str], bytes] = {}  # (process, name) -> what its Save kept, across restarts
        self.observers: list[Callable[[str, str, wire.Message], None]] = []  # see every put as sent

    # ------------------------------------------------------------ driving

    def add(self, name: str, core: Core) -> None:
        """Start `core` now as process `name`."""
        if name in self.procs and self.procs[name].alive:
            raise ValueError(f"process {name!r} is already running")
        self.procs[name] = Process(name, core, wire.Counters(name))
        self._execute(self.procs[name], core.start())

    def kill(self, name: str) -> None:
        """`name` dies at once: nothing it declared answers any more; its tokens go after the lease."""
        proc = self.procs[name]
        if not proc.alive:
            return
        proc.alive = False
        for token in proc.tokens:
            self.at(self.now + self.lease, partial(self._presence, token, False))
        self._forget(proc)

    def cut(self, name: str, seconds: float) -> None:
        """`name`'s link to the router goes for `seconds`, as a zenoh session's does when its
        lease runs out: what it puts and what is put for it meanwhile is lost, it sees every
        other token go and the others see its tokens go, then all come back."""
        self._link(self.procs[name], False)
        self.at(self.now + seconds, partial(self._link, self.procs[name], True))

    def freeze(self, name: str, seconds: float) -> None:
        """`name` stops for `seconds` (SIGSTOP, then SIGCONT, within the lease): its link and
        tokens stay, and what comes for it meanwhile, its timers' firing included, it handles
        when it goes on, in the order it came."""
        self.procs[name].frozen_until = self.now + seconds

    def at(self, time: float, action: Callable[[], None]) -> None:
        """Run `action` at virtual time `time` (not before now)."""
        heapq.heappush(self._queue, (max(time, self.now), next(self._seq), action))

    def run(self, until: Callable[[], bool], timeout: float = math.inf) -> bool:
        """Handle events until `until()` holds (True), the bus is quiet or `timeout` virtual
        seconds pass (False)."""
        end = self.now + timeout
        while not until():
            if not self._queue or self._queue[0][0] > end:
                return False
            self.now, _, action = heapq.heappop(self._queue)
            action()
        return True

    def inject(self, key: str, payload: bytes) -> None:
        """Publish raw bytes on `key` from outside the swarm (garbage, forgeries)."""
        self._put(None, key, payload)

    # ------------------------------------------------------------ effects

    def _execute(self, proc: Process, effects: list[events.Effect]) -> None:
        for e in effects:
            if not proc.alive:
                return
            match e:
                case events.Put(key, msg):
                    for observe in self.observers:
                        observe(proc.name, key, msg)
                    payload = wire.encode(msg)
                    proc.counters.sent(wire.key_class(key), len(payload))
                    self._put(proc, key, payload)
                case events.Subscribe(key, model):
                    self._subscribe(proc, key, model)
                case events.Unsubscribe(key):
                    self._unsubscribe(proc, key)
                case events.Serve(key, model):
                    proc.serves[key] = model
                case events.Watch(key):
                    proc.watches.append(key)
                    for token in self._tokens_seen_by(proc):
                        if intersects(key, token):
                            self._deliver(proc, events.Presence(token, True))
                case events.WatchLink():
                    proc.links = True
                case events.Token(key):
                    proc.tokens.append(key)
                    self._presence(key, True)
                case events.Answer(query, key, msg):
                    self._answer(proc, query, key, msg)
                case events.Ask(key, msg, model):
                    self._ask(proc, key, msg, model)
                case events.Arm(timer, seconds):
                    gen = proc.timers[timer] = next(self._seq)
                    self.at(self.now + seconds, partial(self._fire, proc, timer, gen))
                case events.Disarm(timer):
                    proc.timers.pop(timer, None)
                case events.Drop(cls, why, sender):
                    proc.counters.dropped(cls, why, sender)
                case events.Save(name, data):
                    self.saved[proc.name, name] = data
                case events.Exit():
                    self._exit(proc)

    def _handle(self, proc: Process, event: events.Event) -> None:
        if proc.frozen_until > self.now:
            self.at(proc.frozen_until, partial(self._handle, proc, event))
        elif proc.alive:
            self._execute(proc, proc.core.handle(event))

    def _deliver(self, proc: Process, event: events.Event, delay: float | None = None) -> None:
        self.at(self.now + (self.faults.latency if delay is None else delay), lambda: self._handle(proc, event))

    def _delays(self, cls: str) -> list[float]:
        """The delivery times of one put to one subscriber: none (lost), one, or two."""
        f = self.faults
        if f.classes is not None and cls not in f.classes:
            return [f.latency]
        if f.loss and self.draw.random() < f.loss:
            return []
        copies = 2 if f.duplicate and self.draw.random() < f.duplicate else 1
        return [f.latency + (self.draw.random() * f.delay if f.delay else 0.0) for _ in range(copies)]

    def _tokens_seen_by(self, proc: Process) -> list[str]:
        return [] if proc.cut else [t for p in self.procs.values() if p.alive and not p.cut for t in p.tokens]

    def _link(self, proc: Process, up: bool) -> None:
        """`proc`'s link goes or comes back; zenoh reports the tokens before a lost link (by
        LINK_NEWS_S) and after one that came back."""
        if not proc.alive:
            return
        proc.cut = False
        others = [t for t in self._tokens_seen_by(proc) if t not in proc.tokens]
        proc.cut = not up
        if up and proc.links:
            self._deliver(proc, events.Link(True))
        for token in others:
            if any(intersects(w, token) for w in proc.watches):
                self._deliver(proc, events.Presence(token, up))
        for token in proc.tokens:
            self._presence(token, up)
        if not up and proc.links:
            self._deliver(proc, events.Link(False), self.faults.latency + LINK_NEWS_S)

    def _put(self, sender: Process | None, key: str, payload: bytes) -> None:
        if sender is not None and sender.cut:
            return
        for proc, sub in self._subs.match(key):
            for delay in self._delays(wire.key_class(key)):
                self.at(self.now + delay, partial(self._receive, proc, sub, key, payload))

    def _receive(self, proc: Process, sub: str, key: str, payload: bytes) -> None:
        """Decoded by the receiver, as a node does: a bad payload is counted and dropped there."""
        model = proc.subs.get(sub) if proc.alive and not proc.cut else None
        if model is not None and (msg := wire.decode(model, payload, wire.key_class(key), proc.counters)) is not None:
            self._handle(proc, events.Received(key, msg))

    def _presence(self, token: str, alive: bool) -> None:
        for proc in self.procs.values():
            for watch in proc.watches if proc.alive and not proc.cut else ():
                if intersects(watch, token):
                    self._deliver(proc, events.Presence(token, alive))

    def _ask(self, asker: Process, key: str, msg: wire.Message, model: type[wire.Message]) -> None:
        payload = wire.encode(msg)
        cls = wire.key_class(key)
        asker.counters.sent(cls, len(payload))
        servers = [
            (p, model_in)
            for p in self.procs.values()
            if p.alive and not p.cut and not asker.cut
            for served, model_in in p.serves.items()
            if intersects(served, key)
        ]
        if not servers:
            self._deliver(asker, events.Answered(key, None))
            return
        query = next(self._queries)
        self._pending[query] = (asker.name, key, model)
        for server, model_in in servers:

            def arrive(server=server, model_in=model_in):
                if not server.alive:
                    return
                got = wire.decode(model_in, payload, cls, server.counters)
                if got is not None:
                    self._handle(server, events.Asked(key, got, query))

            self.at(self.now + self.faults.latency, arrive)
        self.at(self.now + ASK_TIMEOUT_S, lambda: self._resolve(query, None))

    def _answer(self, server: Process, query: Any, key: str, msg: wire.Message) -> None:
        payload = wire.encode(msg)
        server.counters.sent(wire.key_class(key), len(payload))
        if query not in self._pending:
            return
        asker, asked, model = self._pending[query]
        got = wire.decode(model, payload, wire.key_class(asked), self.procs[asker].counters)
        if got is not None:
            self.at(self.now + self.faults.latency, lambda: self._resolve(query, got))

    def _resolve(self, query: int, msg: wire.Message | None) -> None:
        """The first valid answer to `query`, or None at its timeout; later ones are ignored."""
        if query in self._pending:
            asker, key, _ = self._pending.pop(query)
            self._handle(self.procs[asker], events.Answered(key, msg))

    def _fire(self, proc: Process, timer: str, gen: int) -> None:
        if proc.alive and proc.timers.get(timer) == gen:
            del proc.timers[timer]
            self._handle(proc, events.Fired(timer))

    def _exit(self, proc: Process) -> None:
        """A clean exit: tokens are undeclared at once (no lease to wait for)."""
        proc.alive = False
        for token in proc.tokens:
            self._presence(token, False)
        self._forget(proc)

    def _forget(self, proc: Process) -> None:
        for key in list(proc.subs):
            self._unsubscribe(proc, key)
        proc.serves.clear()
        proc.timers.clear()

    def _subscribe(self, proc: Process, key: str, model: type[wire.Message]) -> None:
        proc.subs[key] = model
        self._subs.add(proc, key)

    def _unsubscribe(self, proc: Process, key: str) -> None:
        if proc.subs.pop(key, None) is not None:
            self._subs.remove(proc.name, key)
