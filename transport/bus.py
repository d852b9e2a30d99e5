"""Zenoh sessions for every process of the distributed backend: router and client configs,
the endpoint file of a local swarm, the `Node` each process talks through, `drive`, which runs
a sans-I/O service core (transport.events) on a node, and the thin command-line wrapper every
service shares.

Each process is a zenoh *client* of one router (peer mode builds a full TCP mesh that does
not scale to a swarm). Every zenoh callback hands its sample to the node's `deliver`: by
default a queue, the inbox, that an observer's main thread reads (`recv`). A service core runs
under `drive`, which takes the samples in the callback thread itself: one thread at a time
decodes (transport.wire), hands the events to the core and carries out what it returns, so the
counters and the core's state have one writer, and a message costs no second thread's
wake-up (docs/scaling.md). Every node answers load queries and obeys `ctl/stop`.
"""

from __future__ import annotations

import ctypes
import gc
import importlib
import json
import logging
import math
import os
import queue
import re
import resource
import select
import signal
import socket
import stat
import sys
import tempfile
import threading
import time
import typing
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol, TypeVar

import zenoh
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator
from setproctitle import setproctitle

from transport import cli, credentials, events, wire
from transport.credentials import Identity

log = logging.getLogger("sirl.bus")
BLOCK = zenoh.CongestionControl.BLOCK
CONNECT_TIMEOUT_S = 10.0  # how long a command line waits for its router by default
CONNECT_TIMEOUT_MAX_S = 86400.0  # a day: beyond it a wait is a mistake (and zenoh cannot count it in ms)
HOST = socket.gethostname()
Tag = str | tuple[str, str]  # what an inbox item is for: a name, or drive's (kind, key)
Item = tuple[Any, Any, Any, Any, Any]  # (tag, model, key class, payload, query) as a callback hands it over


class BusConfig(BaseModel):
    """What every process needs to join a swarm."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
    connect: str | None = Field(
        None,
        description="zenoh endpoint of a router, e.g. tcp/10.0.0.1:7447 "
        "(default: the endpoint file a local run_swarm wrote)",
    )
    swarm: str = Field("swarm", description="swarm name: the key namespace sirl/<swarm>/...")
    connect_timeout: float = Field(
        CONNECT_TIMEOUT_S,
        ge=0,
        le=CONNECT_TIMEOUT_MAX_S,
        description="seconds to wait for the router before giving up (0: wait forever)",
    )
    credentials: str | None = Field(
        None,
        description="directory of the swarm's credentials, for a tls/ endpoint; this process presents its own "
        "subject's certificate (default: the one the local run names, else ~/.sirl/<swarm>)",
    )

    @field_validator("swarm")
    @classmethod
    def _swarm(cls, swarm: str) -> str:
        return wire.check_swarm(swarm)  # refused here, before anything starts, not by wire.Keys later

    @field_validator("connect")
    @classmethod
    def _connect(cls, endpoint: str | None) -> str | None:
        return None if endpoint is None else check_endpoint(endpoint)

    def endpoint(self) -> str:
        return self.connect or read_endpoint(self.swarm)

    def identity(self, process: str) -> Identity | None:
        """What process `process` presents to its router: None unless the endpoint is tls/;
        ConnectError, naming the file, if its credentials are missing or bad."""
        endpoint = self.endpoint()
        if not endpoint.startswith("tls/"):
            return None
        where = self.credentials or (None if self.connect else read_endpoint_credentials(self.swarm))
        return identity(where or credentials.default_dir(self.swarm), process)


def identity(directory: str | os.PathLike[str], process: str) -> credentials.Identity:
    """The identity process `process` takes from a credentials directory, else ConnectError."""
    try:
        return credentials.Credentials(directory).identity_of(process)
    except credentials.CredentialError as exc:
        raise ConnectError(str(exc)) from None


def check_endpoint(endpoint: str) -> str:
    """`endpoint` if it has zenoh's form <protocol>/<address>, else ValueError."""
    if not re.fullmatch(r"[a-z][a-z0-9-]*/\S+", endpoint):
        raise ValueError("a zenoh endpoint is <protocol>/<address>, e.g. tcp/10.0.0.1:7447")
    return endpoint


class ConnectError(RuntimeError):
    """No router to talk to: no endpoint known, none answered in time, or zenoh refused."""


def zenoh_reason(exc: BaseException) -> str:
    """A zenoh error's message without the Rust source locations it carries."""
    return re.sub(r" at /\S+?\.rs:\d+\.?", "", " ".join(str(exc).split())).strip()


def connect(endpoint: str, timeout: float | None = None, tls: credentials.Identity | None = None) -> zenoh.Session:
    """A client session of the router at `endpoint`, after at most `timeout` seconds (None or
    0: however long it takes), else ConnectError. zenoh.open blocks in Rust, where Python never
    handles a signal, so it runs in a worker thread while this one waits: Ctrl-C (and SIGTERM)
    still end the wait at once, and a session that opens after that is closed. `tls`: the
    identity to present to a tls/ endpoint (client_config)."""
    config = client_config(endpoint, timeout, tls)
    done, lock = threading.Event(), threading.Lock()
    result: list[Any] = []  # the session or the exception, once known
    gave_up = False

    def work() -> None:
        try:
            out: Any = zenoh.open(config)
        except Exception as exc:  # noqa: BLE001 - handed to the waiting thread
            out = exc
        with lock:
            if gave_up and isinstance(out, zenoh.Session):
                out.close()
            result.append(out)
        done.set()

    threading.Thread(target=work, name="zenoh-open", daemon=True).start()
    deadline = None if not timeout else time.monotonic() + timeout + 5.0  # zenoh's own timeout comes first
    try:
        while not done.wait(0.1):
            if deadline is not None and time.monotonic() > deadline:
                raise ConnectError(f"no zenoh router at {endpoint} within {timeout:g} s")
    except BaseException:
        with lock:
            gave_up = True
            late = result[0] if result else None
        if isinstance(late, zenoh.Session):
            late.close()
        raise
    out = result[0]
    if isinstance(out, zenoh.Session):
        return out
    if "Timeout" in str(out):
        # a router that refuses our certificate (another swarm's CA) looks the same as none to zenoh
        why = " (or it refused these credentials)" if endpoint.startswith("tls/") else ""
        raise ConnectError(f"no zenoh router at {endpoint} within {timeout:g} s{why}")
    raise ConnectError(f"cannot connect to {endpoint}: {zenoh_reason(out)}")


MAX_SESSIONS = 20_000  # clients one router admits (zenoh's default, 1000, is below a large swarm's)
STALLED_LINK_S = 1.0  # a client that reads nothing for this long (a blocked observer) is cut off


# a lost router is tried again after 0.1 s, then every 0.2, 0.4, ... 1 s (zenoh's default: 1 s
# up to 4 s), so that the clients of a restarted router are back within about a second
RETRY = {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}


# zenoh's `app` runtime (the reactor its sockets are registered with) handed over to `rx`: an
# arriving batch then wakes one thread, not the reactor and then an rx worker (docs/scaling.md)
RUNTIME = "(app: (handover: rx))"


def tune_process() -> None:
    """How a swarm's process runs, set before its first session (which starts zenoh's
    threads, and they inherit it). ZENOH_RUNTIME as RUNTIME unless the user set their own;
    SCHED_BATCH, so that a thread woken mid-callback (a put wakes zenoh's `tx`) does not
    preempt the callback running a core, which would then go on after other processes, on
    cold caches. Each is 6-7 % more steps/s at 1,000 agents on 2 cores (docs/scaling.md)."""
    os.environ.setdefault("ZENOH_RUNTIME", RUNTIME)
    if hasattr(os, "SCHED_BATCH"):  # Linux
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))


_kept: set[int] = set()  # the zenoh threads that keep a Python thread state


def keep_thread_state() -> None:
    """Called in a zenoh callback: CPython makes and destroys a thread state around every call
    from a thread of zenoh's; one PyGILState_Ensure never released keeps this thread's for the
    process's life. At 1,000 agents on 2 cores, 3 % more steps/s (docs/scaling.md)."""
    thread = threading.get_ident()
    if thread not in _kept:
        ctypes.pythonapi.PyGILState_Ensure()
        _kept.add(thread)


def raise_open_files() -> None:
    """Lift this process's limit of open files to its hard limit: a router holds a socket for
    every process of its swarm, and the usual soft limit (1024) is below a large swarm's size."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != hard:
        resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))


def tls_config(me: credentials.Identity, listen: bool = False) -> dict:
    """zenoh's `transport/link/tls` for mutual TLS: this swarm's CA is the only root trusted,
    `me` is presented when connecting (and, for a router, when accepting), and a peer must
    present a certificate of that CA (enable_mtls). The name in the certificate of the router a
    client dials is checked (verify_name_on_connect, zenoh's default)."""
    out = {
        "root_ca_certificate": str(me.ca),
        "connect_private_key": str(me.key),
        "connect_certificate": str(me.cert),
        "enable_mtls": True,
    }
    if listen:
        out |= {"listen_private_key": str(me.key), "listen_certificate": str(me.cert)}
    return out


def router_config(
    listen: list[str],
    connect: Sequence[str] = (),
    tls: credentials.Identity | None = None,
    access: dict | None = None,
) -> zenoh.Config:
    """A router on `listen`, joined to the routers of other hosts on `connect` (retrying
    until they come up). Puts are BLOCKing, so a client whose queue stays full (its callback
    blocks) would hold up everybody's messages: the router closes such a link after
    STALLED_LINK_S instead of zenoh's 5 s (docs/faults.md). `tls`: the router's identity for
    tls/ endpoints (mutual TLS, tls_config); `access`: the `access_control` block
    (transport.acl.policy), enforced on every client and router link."""
    tune_process()
    block = {"wait_before_close": int(STALLED_LINK_S * 1e6)}  # microseconds
    link: dict[str, Any] = {"tx": {"queue": {"congestion_control": {"block": block}}}}
    if tls is not None:
        link["tls"] = tls_config(tls, listen=True)
    config: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect), "timeout_ms": -1, "retry": RETRY},
        "scouting": {"multicast": {"enabled": False}},
        # shared memory off as for clients; a session per process, and zenoh's default of 1000 is a swarm's size
        "transport": {"shared_memory": {"enabled": False}, "link": link, "unicast": {"max_sessions": MAX_SESSIONS}},
    }
    if access is not None:
        config["access_control"] = access
    return zenoh.Config.from_json5(json.dumps(config))


def client_config(endpoint: str, timeout: float | None = None, tls: credentials.Identity | None = None) -> zenoh.Config:
    """A client that waits `timeout` seconds for its router (None or 0: however late it
    starts, timeout_ms -1; zenoh.open then raises ZError). Shared memory is off: zenoh would
    move every payload over 3 kB (the weights) through a 16 MB pool with a watchdog thread in
    each receiver, about 3 MB more per agent process. A tls/ endpoint needs `tls`, the identity
    to present; without one, that of the local run whose endpoint file names `endpoint`
    (its operator's), else ConnectError."""
    tune_process()
    try:
        check_endpoint(endpoint)
    except ValueError as exc:
        raise ConnectError(f"--connect {endpoint}: {exc}") from None
    transport: dict[str, Any] = {"shared_memory": {"enabled": False}}
    if endpoint.startswith("tls/"):
        transport["link"] = {"tls": tls_config(tls or local_identity(endpoint))}
    return zenoh.Config.from_json5(
        json.dumps(
            {
                "mode": "client",
                "connect": {
                    "endpoints": [endpoint],
                    "timeout_ms": round(timeout * 1000) if timeout else -1,
                    "retry": RETRY,
                },
                "scouting": {"multicast": {"enabled": False}},
                "transport": transport,
            }
        )
    )


def local_identity(endpoint: str, process: str = "tap-ctl") -> credentials.Identity:
    """The identity `process` takes for `endpoint` from the credentials of the live local run
    whose endpoint file names it, else ConnectError. A file a killed launcher left may name
    the same endpoint (its port given out again): its credentials may be gone, so it is passed
    over, as is a file removed while the directory is read."""
    for path in sorted(endpoint_dir().glob("*.endpoint")):
        try:
            named, pid, creds = _endpoint_fields(path.name.removesuffix(".endpoint"))
        except (OSError, UnicodeDecodeError):
            continue
        if named == endpoint and creds and (not pid.isdigit() or alive(int(pid))):
            return identity(creds, process)
    raise ConnectError(f"{endpoint}: a tls/ endpoint needs credentials (--credentials DIR)")


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def endpoint_dir() -> Path:
    """Where this user's local runs leave their endpoint files: `$TMPDIR/sirl-<uid>`, made 0700.
    One that another user owns, that others may write, or that is no directory is refused: its
    files could point this user's tools (and credentials) at someone else's router."""
    where = Path(tempfile.gettempdir()) / f"sirl-{os.getuid()}"
    try:
        where.mkdir(mode=0o700, exist_ok=True)
        st = os.lstat(where)
    except OSError as exc:
        raise ConnectError(f"{where}: {exc.strerror}") from None
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o022:
        mode = oct(stat.S_IMODE(st.st_mode))
        raise ConnectError(f"{where}: not this user's own directory (uid {st.st_uid}, mode {mode}); remove it")
    return where


def endpoint_file(swarm: str) -> Path:
    return endpoint_dir() / f"{swarm}.endpoint"


def write_endpoint(swarm: str, endpoint: str, creds: str | os.PathLike[str] | None = None) -> None:
    """The endpoint of a local swarm, with the launcher's pid (a file left by a killed launcher
    is known stale by its dead pid) and the directory of its credentials, if it has them."""
    fd = os.open(endpoint_file(swarm), os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, 0o600)
    with os.fdopen(fd, "w") as out:
        out.write(f"{endpoint}\n{os.getpid()}\n{Path(creds).resolve() if creds else ''}\n")


def _endpoint_fields(swarm: str) -> tuple[str, str, str]:
    """(endpoint, launcher pid, credentials directory) as write_endpoint wrote them, stripped,
    "" for a field the file lacks; OSError or UnicodeDecodeError if it cannot be read."""
    lines = [line.strip() for line in endpoint_file(swarm).read_text().splitlines()] + ["", "", ""]
    return lines[0], lines[1], lines[2]


def running_launcher(swarm: str) -> int | None:
    """The pid of the live launcher whose endpoint file names `swarm` on this host, if any."""
    try:
        pid = int(_endpoint_fields(swarm)[1])
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    return pid if alive(pid) else None


def read_endpoint_credentials(swarm: str) -> str | None:
    """The credentials directory the local run of `swarm` named in its endpoint file, if any."""
    try:
        return _endpoint_fields(swarm)[2] or None
    except (OSError, UnicodeDecodeError):
        return None


def read_endpoint(swarm: str) -> str:
    path = endpoint_file(swarm)
    try:
        endpoint, pid, _ = _endpoint_fields(swarm)
    except (OSError, UnicodeDecodeError):
        raise ConnectError(f"swarm {swarm!r}: no --connect given and no {path} (is run_swarm.py running?)") from None
    try:
        check_endpoint(endpoint)
        launcher = int(pid) if pid else None
    except ValueError as exc:
        raise ConnectError(f"swarm {swarm!r}: {path} is not an endpoint file of run_swarm.py ({exc})") from None
    if launcher is not None and not alive(launcher):
        path.unlink(missing_ok=True)
        raise ConnectError(f"swarm {swarm!r}: its launcher (pid {launcher}) is gone; removed the stale {path}")
    return endpoint


def alive(pid: int) -> bool:
    """Whether process `pid` runs (a zombie, dead but not yet reaped, does not)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def watch_launcher(pid: int, grace_s: float = 3.0) -> None:
    """End this process when the launcher `pid` dies, however it dies (a thread waits on a
    pidfd: the forkserver, not the launcher, is this process's parent, so PR_SET_PDEATHSIG
    would never fire): SIGTERM first, then a hard exit if that has not ended it."""
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        raise SystemExit(0) from None

    def wait() -> None:
        select.select([fd], [], [])
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(grace_s)
        os._exit(1)

    threading.Thread(target=wait, name="watch-launcher", daemon=True).start()


def child(entry: str, argv: list[str], launcher: int) -> None:
    """Body of a process the launcher forks: `entry` is "module:function" taking argv. It
    ignores SIGINT: a Ctrl-C is the launcher's, which stops its children in order. (The first
    forkserver passes that on, but one multiprocessing starts again after the first was killed
    does not.)"""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    watch_launcher(launcher)
    gc.freeze()  # the forkserver's preloaded objects: never scanned, so never copied on write
    module, func = entry.split(":")
    sys.exit(getattr(importlib.import_module(module), func)(argv))


class Stopped(Exception):
    """A `ctl/stop` message arrived: the process ends cleanly."""


def _terminate(signum, frame):
    raise SystemExit(0)


class Node:
    """One process's zenoh session, inbox and counters."""

    def __init__(
        self,
        name: str,
        swarm: str,
        endpoint: str | None = None,
        session: zenoh.Session | None = None,
        connect_timeout: float | None = None,
        tls: credentials.Identity | None = None,
    ):
        self.name, self.keys = name, wire.Keys(swarm)
        self.counters = wire.Counters(name)
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.deliver: Callable[[Item], None] = self.inbox.put  # where callbacks hand their samples (drive's own)
        self.started = time.time()
        self._own = session is None
        if session is None:
            if endpoint is None:
                raise ValueError(f"node {name}: an endpoint or a session")
            session = connect(endpoint, connect_timeout, tls)
        self.session = session
        self._load = self.session.declare_queryable(
            self.keys.load(name), zenoh.handlers.Callback(self._answer_load, indirect=False)
        )
        self._proc = self.session.declare_queryable(
            self.keys.proc(name), zenoh.handlers.Callback(self._answer_proc, indirect=False)
        )
        self.listen(self.keys.stop(), "stop", wire.Empty)

    def _answer_load(self, query: zenoh.Query) -> None:
        with query:
            query.reply(self.keys.load(self.name), wire.encode(self.counters.snapshot()))

    def _answer_proc(self, query: zenoh.Query) -> None:
        """Who this process is (swarmctl ps), from the callback thread: it answers while the
        main thread is busy, and stops answering when the process is frozen or gone."""
        role, agent = wire.role_of(self.name)
        me = wire.Proc(
            process=self.name, role=role, id=agent, pid=os.getpid(), host=HOST, started=self.started, seen=time.time()
        )
        with query:
            query.reply(self.keys.proc(self.name), wire.encode(me))

    def listen(self, key: str, tag: Tag, model: type[wire.Message], keyed: bool = False) -> zenoh.Subscriber:
        """Messages on `key` arrive as (tag, message); `keyed`: as ((tag, the key each was
        published on), message), for a receiver that checks who speaks."""
        cls = wire.key_class(key)

        def on_sample(s: zenoh.Sample) -> None:
            keep_thread_state()
            self.deliver(((tag, str(s.key_expr)) if keyed else tag, model, cls, s.payload.to_bytes(), None))

        return self.session.declare_subscriber(key, zenoh.handlers.Callback(on_sample, indirect=False))

    def serve(self, key: str, tag: Tag, model: type[wire.Message]) -> zenoh.Queryable:
        """Queries on `key` arrive as (query, message); answer with `reply`."""
        cls = wire.key_class(key)

        def on_query(q: zenoh.Query) -> None:
            keep_thread_state()
            self.deliver((tag, model, cls, q.payload.to_bytes() if q.payload is not None else b"", q))

        return self.session.declare_queryable(key, zenoh.handlers.Callback(on_query, indirect=False))

    def watch(self, key: str, tag: Tag) -> zenoh.Subscriber:
        """Liveliness changes of tokens matching `key`: (appeared, key)."""
        return self.on_presence(key, lambda appeared, k: self.deliver((tag, None, None, (appeared, k), None)))

    def on_presence(self, key: str, callback: Callable[[bool, str], None]) -> zenoh.Subscriber:
        """`callback(appeared, key)` for each liveliness change of the tokens matching `key`
        (those already up first), in zenoh's thread."""

        def on_change(s: zenoh.Sample) -> None:
            callback(s.kind == zenoh.SampleKind.PUT, str(s.key_expr))

        return self.session.liveliness().declare_subscriber(
            key, zenoh.handlers.Callback(on_change, indirect=False), history=True
        )

    def on_link(self, callback: Callable[[bool], None]) -> Any:
        """`callback(up)` when this session's transport to a router closes or opens, in zenoh's thread."""

        def on_change(ev: zenoh.TransportEvent) -> None:
            if ev.transport.whatami == zenoh.WhatAmI.ROUTER:
                callback(ev.kind == zenoh.SampleKind.PUT)

        return self.session.info.declare_transport_events_listener(zenoh.handlers.Callback(on_change, indirect=False))

    def token(self, key: str) -> zenoh.LivelinessToken:
        return self.session.liveliness().declare_token(key)

    def recv(self, timeout: float | None = None):
        """The next valid (tag, message) of the inbox, (tag, (query, message)) for queries,
        or None when `timeout` seconds pass. Bad payloads are dropped and counted here."""
        while True:
            try:
                item = self.inbox.get(timeout=timeout)
            except queue.Empty:
                return None
            if (out := self.decode(item)) is not None:
                return out

    def decode(self, item: Item):
        """A delivered sample as (tag, message), (tag, (query, message)) for a query, (tag,
        (appeared, key)) for liveliness; None for a bad payload (dropped and counted);
        Stopped for a stop message."""
        tag, model, cls, raw, query = item
        if model is None:
            return tag, raw
        msg = wire.decode(model, raw, cls, self.counters)
        if msg is None:
            if query is not None:
                query.drop()
            return None
        if tag == "stop":
            raise Stopped
        return tag, (msg if query is None else (query, msg))

    def put(self, key: str, msg: wire.Message) -> None:
        payload = wire.encode(msg)
        self.counters.sent(wire.key_class(key), len(payload))
        self.session.put(key, payload, congestion_control=BLOCK, express=False)

    def reply(self, query: zenoh.Query, key: str, msg: wire.Message) -> None:
        payload = wire.encode(msg)
        self.counters.sent(wire.key_class(key), len(payload))
        with query:
            query.reply(key, payload)

    def get(
        self,
        key: str,
        msg: wire.Message,
        model: type[M],
        timeout: float = 5.0,
        every: bool = False,
        own: Callable[[M], str] | None = None,
    ) -> list[M]:
        """Every valid reply to a query on `key` carrying `msg`. `every`: no consolidation, so
        that two processes of one name (taps, routers) both answer. `own(m)`: the key `m` must
        have come on (the access-control policy lets each process answer on its own keys only,
        not say whose answer it is); one on another key is refused, counted under that key's."""
        payload = wire.encode(msg)
        cls = wire.key_class(key)
        self.counters.sent(cls, len(payload))
        mode = zenoh.ConsolidationMode.NONE if every else zenoh.ConsolidationMode.AUTO
        out = []
        for reply in self.session.get(
            key, payload=payload, timeout=timeout, congestion_control=BLOCK, consolidation=mode
        ):
            if reply.ok is None or (m := wire.decode(model, reply.ok.payload.to_bytes(), cls, self.counters)) is None:
                continue
            came_on, whose = str(reply.ok.key_expr), None if own is None else own(m)
            if whose is not None and came_on != whose:
                self.counters.dropped(
                    cls, f"an answer for {whose.rsplit('/', 1)[-1][:64]!r}", came_on.rsplit("/", 1)[-1]
                )
            else:
                out.append(m)
        return out

    def get_until(
        self,
        key: str,
        model: type[M],
        accept: Callable[[M], bool] = lambda _: True,
        timeout: float | None = None,
        retry_s: float = 0.2,
    ) -> M:
        """The first valid reply on `key` that `accept`s, asking again every `retry_s` until one
        comes (a get with no queryable up returns at once: without the pause this would spin);
        TimeoutError after `timeout` seconds, if given."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while deadline is None or time.monotonic() < deadline:
            replies = self.get(key, wire.Empty(), model, timeout=2.0)
            if replies and accept(replies[0]):
                return replies[0]
            time.sleep(retry_s)
        raise TimeoutError(f"no accepted reply on {key} within {timeout:.0f} s")

    def close(self) -> None:
        if self._own and not self.session.is_closed():
            self.session.close()


M = TypeVar("M", bound=wire.Message)
C = TypeVar("C", bound=BaseModel)
ASK_TIMEOUT_S = 2.0


class Core(Protocol):
    """A process's logic, free of any I/O (transport.events)."""

    def start(self) -> list[events.Effect]: ...

    def handle(self, event: events.Event) -> list[events.Effect]: ...


def _event(item: tuple[Any, Any]) -> events.Event:
    """An inbox item of a subscription `drive` made, as the core's event."""
    (kind, key), body = item
    if kind == "received":
        return events.Received(key, body)
    if kind == "asked":
        query, msg = body
        return events.Asked(key, msg, query)
    alive, token = body
    return events.Presence(token, alive)


def drive(node: Node, core: Core, state: Path | None = None) -> None:
    """Run `core` on `node` until it exits or a stop message comes: zenoh callbacks become
    events, effects become declarations and puts, timers run on the monotonic clock.

    The core runs in whichever zenoh callback thread brings a sample (the first to take the
    lock handles every event waiting, the others return at once), so a message wakes one
    thread, not two. The calling thread only fires timers and runs `Ask`s, a query that blocks
    for at most ASK_TIMEOUT_S (a get with no queryable returns at once; in a callback thread
    it would wait on the very thread that brings its reply). `Save` writes into the directory
    `state`, if given. An exception in the core ends the drive, raised in the calling thread."""
    lock = threading.Lock()  # held by the one thread running the core
    waiting: deque[Item | events.Event] = deque()  # samples and events the core has not had yet
    wake = threading.Condition()  # guards timers, asks and ended; wakes the calling thread
    timers: dict[str, float] = {}
    asleep = [-math.inf]  # until when the calling thread sleeps (-inf: awake, it looks at the timers again)
    asks: deque[events.Ask] = deque()
    ended: list[BaseException | None] = []  # [None] once the core exits, [exc] once something ends the drive
    subs: dict[str, zenoh.Subscriber] = {}
    tokens: list[zenoh.LivelinessToken] = []
    listeners: list[Any] = []  # link listeners (WatchLink), held for the drive's life

    def end(why: BaseException | None) -> None:
        with wake:
            if not ended:
                ended.append(why)
            wake.notify()

    def execute(effects: list[events.Effect]) -> None:
        """Carry out `effects` in order, until the core exits."""
        for e in effects:
            match e:
                case events.Put(key, msg):
                    node.put(key, msg)
                case events.Subscribe(key, model):
                    subs[key] = node.listen(key, "received", model, keyed=True)
                case events.Unsubscribe(key):
                    subs.pop(key).undeclare()
                case events.Serve(key, model):
                    node.serve(key, ("asked", key), model)
                case events.Watch(key):
                    node.watch(key, ("presence", key))
                case events.WatchLink():
                    listeners.append(node.on_link(lambda up: deliver(events.Link(up))))
                case events.Token(key):
                    tokens.append(node.token(key))
                case events.Answer(query, key, msg):
                    node.reply(query, key, msg)
                case events.Ask():
                    with wake:
                        asks.append(e)
                        wake.notify()
                case events.Arm(timer, seconds):
                    with wake:
                        timers[timer] = time.monotonic() + seconds
                        if timers[timer] < asleep[0]:
                            wake.notify()  # sooner than the calling thread wakes: else no wake-up
                case events.Disarm(timer):
                    with wake:
                        timers.pop(timer, None)
                case events.Drop(cls, why, sender):
                    node.counters.dropped(cls, why, sender)
                case events.Save(name, data) if state is not None:
                    state.mkdir(parents=True, exist_ok=True)
                    (state / f"{name}.tmp").write_bytes(data)
                    (state / f"{name}.tmp").replace(state / name)  # never a half-written file
                case events.Exit():
                    end(None)
                    return

    def handle(item: Item | events.Event) -> None:
        if isinstance(item, tuple):
            decoded = node.decode(item)  # raises Stopped
            if decoded is None:
                return
            item = _event(decoded)
        execute(core.handle(item))

    def pump() -> None:
        """Hand the core every event waiting, unless another thread is doing so (it will take
        this one too: it looks again after it lets go of the lock)."""
        while waiting and not ended:
            if not lock.acquire(blocking=False):
                return
            try:
                while waiting and not ended:
                    handle(waiting.popleft())
            except BaseException as exc:  # noqa: BLE001 - ends the drive in the calling thread
                end(exc)
            finally:
                lock.release()

    def deliver(item: Item | events.Event) -> None:
        waiting.append(item)
        pump()

    node.deliver = deliver
    try:
        with lock:
            execute(core.start())
        pump()
        while True:
            with wake:
                while not ended and not asks:
                    due = min(timers, key=timers.__getitem__, default=None)
                    if due is not None and timers[due] <= time.monotonic():
                        del timers[due]
                        break
                    asleep[0] = math.inf if due is None else timers[due]
                    wake.wait(None if due is None else timers[due] - time.monotonic())
                    asleep[0] = -math.inf
                else:
                    due = None
                if ended:
                    break
                ask = asks.popleft() if due is None else None
            if ask is not None:
                replies = node.get(ask.key, ask.msg, ask.model, timeout=ASK_TIMEOUT_S)
                waiting.append(events.Answered(ask.key, replies[0] if replies else None))
            elif due is not None:
                waiting.append(events.Fired(due))
            pump()
        if ended[0] is not None:
            raise ended[0]
    finally:
        node.deliver = node.inbox.put
        with lock:  # a callback thread may still be running the core
            for token in tokens:
                token.undeclare()


def parse_config(model: type[C], argv: list[str] | None, prog: str, doc: str) -> C:
    """Command line -> pydantic config: one option per field (`--field-name`), help from the
    field's description; a bad option or value exits with one line naming it (transport.cli),
    exit code 2, before anything starts."""
    ap = cli.Parser(prog=prog, description=doc)
    for name, field in model.model_fields.items():
        flag = "--" + name.replace("_", "-")
        if field.annotation is bool:
            ap.add_argument(flag, action="store_true", help=field.description)
        elif typing.get_origin(field.annotation) is list:  # repeatable
            ap.add_argument(flag, action="append", default=None, help=f"{field.description or ''} (repeatable)")
        else:
            default = None if field.is_required() else field.default
            ap.add_argument(
                flag,
                required=field.is_required(),
                default=default,
                help=f"{field.description or ''} (default: {default})",
            )
    args = {k: v for k, v in vars(ap.parse_args(argv)).items() if v is not None}
    try:
        return model.model_validate(args)
    except ValidationError as exc:
        cli.fail(cli.validation_line(exc))


def set_title(name: str) -> None:
    """The process title `sirl-<name>` (ps, top, /proc/PID/cmdline)."""
    setproctitle(f"sirl-{name}")


def run_node(name: str, bus: BusConfig, body: Callable[[Node], None]) -> int:
    """Open a node, run `body` until it returns, a stop message, SIGINT or SIGTERM, then
    close the session (a zenoh callback thread otherwise keeps the interpreter alive).
    No router within `bus.connect_timeout`: one error line, exit code 2; Ctrl-C while
    waiting for it: 130."""
    set_title(name)
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s {name} %(levelname)s %(message)s", stream=sys.stderr)
    zenoh.init_log_from_env_or("off")  # RUST_LOG=zenoh=warn shows zenoh's own log
    signal.signal(signal.SIGTERM, _terminate)
    node = None
    try:
        node = Node(name, bus.swarm, bus.endpoint(), connect_timeout=bus.connect_timeout, tls=bus.identity(name))
        body(node)
    except ConnectError as exc:
        if node is not None:
            raise
        print(f"error: {exc}", file=sys.stderr, flush=True)
        return cli.USAGE
    except (Stopped, KeyboardInterrupt):
        if node is None:
            return 130
    finally:  # on its way out: a SIGTERM now (the launcher stopping everyone) would only
        # interrupt Python's own exit with a traceback; the launcher's SIGKILL still ends it
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        if node is not None:
            node.close()
    return 0
