"""A bare zenoh router, for the hosts of a swarm that spans several machines.

Each host runs one router; the routers connect to each other, and every process of the swarm
on a host connects to its own router (`--connect tcp/127.0.0.1:PORT`). The key expressions and
the code do not change: zenoh routes between the routers.

  python -m deploy.router --swarm lab --credentials DIR --listen tls/127.0.0.1:7447 --connect tls/10.0.0.1:7447
  python -m deploy.router --insecure --listen tcp/0.0.0.0:7447                     (a trusted network only)

With `--credentials` (the swarm's directory, transport.credentials; ~/.sirl/<swarm> when a
tls/ endpoint is given without it) the router takes mutual TLS on its tls/ endpoints with the
`router` certificate and enforces the swarm's access-control policy (transport.acl) for agent
ids below `--max-agents`; the swarm is `--swarm`, else the one the credentials' CA was made
for. A router listening beyond loopback without credentials is refused unless `--insecure`.

It runs until Ctrl-C or SIGTERM. The router itself is a child process, `sirl-router`, which
answers `swarmctl ps` of every swarm it routes (a queryable on `sirl/*/proc/router`); this
process, `sirl-router-supervisor`, restarts it when it dies, within the restart budget of
`deploy.supervise` (docs/faults.md). The host's clients reconnect to the new router by
themselves and declare their subscriptions and tokens again.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import time

import zenoh
from pydantic import BaseModel, ConfigDict, Field, field_validator

from deploy import supervise
from transport import acl, bus, cli, credentials, wire

RESTART_DELAY_S = 0.2  # between a router's death and its successor: the kernel frees the port
POLL_S = 0.1  # how often the router and its supervisor look for a stopping signal
STOP_S = 3.0  # a router not gone this long after its SIGTERM is killed


class RouterConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    listen: str = Field(description="endpoint to listen on, e.g. tls/127.0.0.1:7447")
    connect: str | None = Field(None, description="another host's router to connect to")
    swarm: str | None = Field(
        None,
        description="with credentials: the swarm whose access-control policy it enforces (default: the credentials' CA's)",
    )
    credentials: str | None = Field(
        None,
        description="the swarm's credentials directory: mutual TLS and access control (default with tls/: ~/.sirl/<swarm>)",
    )
    max_agents: int = Field(acl.MAX_AGENTS, ge=1, description="with credentials: agent ids admitted, 0..N-1")
    insecure: bool = Field(False, description="no credentials although --listen reaches other hosts")

    @field_validator("listen", "connect")
    @classmethod
    def _endpoint(cls, endpoint: str | None) -> str | None:
        return None if endpoint is None else bus.check_endpoint(endpoint)

    @field_validator("swarm")
    @classmethod
    def _swarm(cls, swarm: str | None) -> str | None:
        return None if swarm is None else wire.check_swarm(swarm)

    def secured(self) -> bool:
        return self.credentials is not None or any(e and e.startswith("tls/") for e in (self.listen, self.connect))


def security(cfg: RouterConfig) -> tuple[credentials.Identity | None, dict | None]:
    """The router's identity and access-control block, or (None, None) without credentials;
    one error line for a missing or bad credential file, or an open router beyond loopback."""
    if not cfg.secured():
        if not credentials.on_loopback(cfg.listen) and not cfg.insecure:
            cli.fail(
                f"--listen {cfg.listen} reaches other hosts: give --credentials DIR (tls/ endpoints) or --insecure"
            )
        return None, None
    for flag, e in (("--listen", cfg.listen), ("--connect", cfg.connect)):
        if e is not None and not e.startswith("tls/"):
            cli.fail(f"{flag} {e}: with credentials every endpoint is tls/")
    if cfg.credentials is None and cfg.swarm is None:
        cli.fail("a tls/ router: give --swarm NAME (its credentials in ~/.sirl/NAME) or --credentials DIR")
    try:
        creds = credentials.Credentials(cfg.credentials or credentials.default_dir(str(cfg.swarm)))
        made_for = creds.swarm()
        swarm = cfg.swarm or made_for
        if swarm is None:
            cli.fail(f"credentials: {creds.path(credentials.CA, 'crt')}: names no swarm; give --swarm NAME")
        if made_for is not None and made_for != swarm:  # a CA reused for another swarm is allowed, but said
            print(f"warning: --swarm {swarm}: {creds.dir} was made for swarm {made_for!r}", file=sys.stderr)
        # with the CA's key here, the routers' certificate also names the address this one listens on
        me = creds.router(credentials.router_names([cfg.listen])) if creds.has_ca() else creds.identity("router")
        return me, acl.policy(swarm, cfg.max_agents)
    except credentials.CredentialError as exc:
        cli.fail(str(exc))


def answer_proc(started: float):
    """Queries on `sirl/<swarm>/proc/...` of any swarm: this router, as a wire.Proc."""

    def on_query(query: zenoh.Query) -> None:
        with query:
            try:
                keys = wire.Keys(str(query.key_expr).split("/")[1])  # a wildcard swarm: no answer
            except (IndexError, ValueError):
                return
            me = wire.Proc(
                process="router", role="router", pid=os.getpid(), host=bus.HOST, started=started, seen=time.time()
            )
            query.reply(keys.proc("router"), wire.encode(me))

    return on_query


def stop_on_signals() -> list[int]:
    """A list that SIGINT and SIGTERM append to, for a loop that polls it every POLL_S. Not an
    Event: a handler runs between two bytecodes of the main thread, and one that took the
    Event's lock while the main thread held it (inside Event.wait) would never return; and a
    signal the kernel hands to one of zenoh's threads never wakes a main thread blocked on a
    lock. (A router waiting in Event.wait() was seen to outlive its SIGTERM, about one stop in
    eight with an agent connected; which of the two it was is not known.)"""
    got: list[int] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _: got.append(signum))
    return got


def serve(cfg: RouterConfig, up, supervisor: int, tls=None, access=None) -> None:
    """The router process: listen (failing at once if the address is taken or not this host's;
    connecting retries, in the background), answer `ps`, and end with its supervisor."""
    bus.watch_launcher(supervisor)
    bus.set_title("router")
    started, stopped = time.time(), stop_on_signals()
    zenoh.init_log_from_env_or("off")
    try:
        session = zenoh.open(bus.router_config([cfg.listen], [cfg.connect] if cfg.connect else [], tls, access))
    except zenoh.ZError as exc:
        cli.fail(f"router on {cfg.listen}: {bus.zenoh_reason(exc)}")
    with session:
        session.declare_queryable(
            f"{wire.ROOT}/*/proc/router", zenoh.handlers.Callback(answer_proc(started), indirect=False)
        )
        up.set()
        while not stopped:
            time.sleep(POLL_S)


def main(argv: list[str] | None = None) -> int:
    cfg = bus.parse_config(RouterConfig, argv, "python -m deploy.router", __doc__.split("\n\n")[0])
    tls, access = security(cfg)  # refused here, before the router starts
    bus.set_title("router-supervisor")
    bus.raise_open_files()  # a socket per client; its router child inherits the limit
    stopped = stop_on_signals()
    ctx, budget = multiprocessing.get_context("fork"), supervise.Budget()  # no session here yet: safe
    router = None
    try:
        while not stopped:
            up = ctx.Event()
            router = ctx.Process(target=serve, args=(cfg, up, os.getpid(), tls, access), name="router")
            router.start()
            while router.is_alive() and not up.wait(POLL_S) and not stopped:
                pass
            if not up.is_set():  # it never listened: the address, not a crash (its error line is out)
                router.join()
                return router.exitcode or cli.USAGE
            if budget.total == 0:
                print(
                    f"router listening on {cfg.listen}"
                    + (f", joining {cfg.connect} (retrying until it is up)" if cfg.connect else ""),
                    flush=True,
                )
            while router.is_alive() and not stopped:
                time.sleep(POLL_S)
            if stopped:
                break
            why = f"router (pid {router.pid}) exited (code {router.exitcode})"
            if not budget.spend():
                print(f"error: {why}, {budget.why()}: giving up", file=sys.stderr, flush=True)
                return 1
            print(f"{why}: restarting it ({budget.total} restarts)", file=sys.stderr, flush=True)
            time.sleep(RESTART_DELAY_S)
    finally:
        if router is not None and router.is_alive():
            router.terminate()
            router.join(STOP_S)
            if router.is_alive():  # else multiprocessing's exit would wait for it, and the port stay taken
                router.kill()
                router.join(STOP_S)
    return 0


if __name__ == "__main__":
    sys.exit(main())
