"""A bare zenoh router, for the hosts of a swarm that spans several machines.

Each host runs one router; the routers connect to each other, and every process of the swarm
on a host connects to its own router (`--connect tcp/127.0.0.1:PORT`). The key expressions and
the code do not change: zenoh routes between the routers.

  python -m deploy.router --listen tcp/0.0.0.0:7447                               (first host)
  python -m deploy.router --listen tcp/127.0.0.1:7447 --connect tcp/10.0.0.1:7447  (others)

It runs until Ctrl-C or SIGTERM.
"""

from __future__ import annotations

import signal
import sys
import threading

import zenoh
from pydantic import BaseModel, ConfigDict, Field

from transport import bus


class RouterConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    listen: str = Field(description="endpoint to listen on, e.g. tcp/0.0.0.0:7447")
    connect: str | None = Field(None, description="another host's router to connect to")


def main(argv: list[str] | None = None) -> int:
    cfg = bus.parse_config(RouterConfig, argv, "python -m deploy.router", __doc__.split("\n\n")[0])
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    zenoh.init_log_from_env_or("off")
    with zenoh.open(bus.router_config([cfg.listen], [cfg.connect] if cfg.connect else [])):
        print(
            f"router listening on {cfg.listen}" + (f", connected to {cfg.connect}" if cfg.connect else ""), flush=True
        )
        stop.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
