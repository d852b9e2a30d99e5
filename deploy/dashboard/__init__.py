"""A live web dashboard of a running swarm (docs/dashboard.md).

  python -m deploy.dashboard --swarm NAME [--port 8050] [--connect ENDPOINT]
  python deploy/run_swarm.py --dashboard [PORT] ...

`feed` is the zenoh side: a client of the swarm like swarmctl, whose subscriptions only fill
its node's inbox (an observer never slows the swarm); `app` serves the page and its assets
(`static/`, uPlot vendored) on 127.0.0.1 and streams the feed to every page over a websocket.
This module stays light: run_swarm imports it for its command line only.
"""

from __future__ import annotations

import contextlib
import json
import secrets
import socket
import urllib.request
from pathlib import Path

from transport import cli

DEFAULT_PORT = 8050
HOST = "127.0.0.1"  # never another interface: the page can kill agents
FLAG = "--dashboard"
ENTRY = "deploy.dashboard.__main__:main"  # what the launcher forks
HAND_OVER_S = 3.0


def token() -> str:
    """A dashboard's secret: whoever opens its URL (printed where it starts) may use it, no other
    process of the host: the page can kill agents, and the swarm's credentials are its operator's."""
    return secrets.token_urlsafe(18)


def bind(port: int, option: str = "--port") -> socket.socket:
    """The dashboard's listening socket on HOST: a port in use is one error line naming
    `option`, before any zenoh session opens. SO_REUSEADDR, as any server sets it: the
    connections a page leaves in TIME_WAIT after a run held the port for a minute; a port
    another socket listens on is still refused."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((HOST, port))
    except OSError as exc:
        sock.close()
        cli.fail(f"{option} {port}: {exc.strerror}")
    return sock


def url(port: int, secret: str, path: str = "") -> str:
    return f"http://{HOST}:{port}/{path}?token={secret}"


def with_port(argv: list[str]) -> list[str]:
    """`argv` with a bare `--dashboard` (last, or followed by another option) given the default
    port, so that run_swarm's typed config sees `--dashboard PORT` either way."""
    out = []
    for i, arg in enumerate(argv):
        out.append(arg)
        if arg == FLAG and (i + 1 == len(argv) or argv[i + 1].startswith("--")):
            out.append(str(DEFAULT_PORT))
    return out


def hand_over(port: int, secret: str, path: str | Path, report: dict) -> None:
    """The launcher's report to its dashboard just before it stops it: the page keeps the
    report and its JSON after the dashboard has gone. A dashboard gone or stuck costs the
    launcher at most HAND_OVER_S, never the report (no proxy: it is this host)."""
    body = json.dumps({"path": str(path), "report": report}).encode()
    req = urllib.request.Request(url(port, secret, "report"), data=body, headers={"Content-Type": "application/json"})
    with contextlib.suppress(OSError):
        urllib.request.build_opener(urllib.request.ProxyHandler({})).open(req, timeout=HAND_OVER_S).close()
