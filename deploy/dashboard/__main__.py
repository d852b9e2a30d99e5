"""Serve a live web dashboard of a running swarm on 127.0.0.1.

  python -m deploy.dashboard --swarm NAME [--port 8050] [--connect ENDPOINT]

It joins the swarm through its router like swarmctl (--connect defaults to the local run's
endpoint file) and only reads the bus and asks the control queries: closing the page or
killing the dashboard never disturbs the swarm. --port 0 takes a free port.
"""

from __future__ import annotations

import socket
import sys

import uvicorn
from pydantic import Field

from deploy.dashboard import DEFAULT_PORT, HOST, bind, token, url
from deploy.dashboard.app import Dashboard
from deploy.dashboard.feed import NAME, Feed
from transport import bus


class DashboardConfig(bus.BusConfig):
    port: int = Field(DEFAULT_PORT, ge=0, le=65535, description=f"port on {HOST} (0: a free one)")
    token: str | None = Field(
        None, min_length=16, description="the secret of its URL (default: a fresh one; run_swarm passes its own)"
    )


def serve(node: bus.Node, sock: socket.socket, swarm: str, secret: str, show: bool) -> None:
    """Serve the page; `show`: print its URL (run_swarm, which passes its own secret, prints it)."""
    port = sock.getsockname()[1]
    sock.listen(128)  # before its URL is printed: a page opened at once waits in the backlog, not refused
    if show:
        print(f"dashboard of swarm {swarm!r}: {url(port, secret)}", file=sys.stderr, flush=True)
    config = uvicorn.Config(
        Dashboard(Feed(node), secret, port).app(), log_level="warning", access_log=False, timeout_graceful_shutdown=1
    )
    uvicorn.Server(config).run(sockets=[sock])


def main(argv: list[str] | None = None) -> int:
    cfg = bus.parse_config(DashboardConfig, argv, "python -m deploy.dashboard", __doc__.split("\n\n")[0])
    sock = bind(cfg.port)
    secret = cfg.token or token()
    return bus.run_node(NAME, cfg, lambda node: serve(node, sock, cfg.swarm, secret, show=cfg.token is None))


if __name__ == "__main__":
    sys.exit(main())
