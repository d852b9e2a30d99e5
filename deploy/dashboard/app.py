"""The dashboard's web side: an ASGI app (Starlette) that serves the page and its assets from
the package and streams the feed to each page over a websocket.

Each page gets deltas (feed.Cursor) when the feed changes, at most one frame every FRAME_S:
a swarm stepping faster than that has its ticks coalesced, a slow page gets fewer frames, and
neither waits on the other. Only the dashboard's operator may ask (the page kills agents):
requests must name 127.0.0.1 or localhost as their Host (no DNS rebinding), come from the
page's own origin, and hold the dashboard's secret (the token of the URL it printed).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import secrets
import threading
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from pydantic import ValidationError
from starlette.applications import Starlette
from starlette.datastructures import Headers
from starlette.middleware import Middleware
from starlette.middleware.trustedhost import TrustedHostMiddleware
from starlette.requests import HTTPConnection, Request
from starlette.responses import FileResponse, JSONResponse, PlainTextResponse, Response
from starlette.routing import Mount, Route, WebSocketRoute
from starlette.staticfiles import StaticFiles
from starlette.websockets import WebSocket, WebSocketDisconnect

from deploy.dashboard.feed import REQUEST, Cursor, Feed, Finished, ShowPheromone
from transport import cli

log = logging.getLogger("sirl.dashboard")
STATIC = Path(__file__).parent / "static"  # assets anyone may fetch: the page itself is not among them
PAGE = Path(__file__).parent / "index.html"
FRAME_S = 0.05  # at most 20 frames a second to a page
REPORT_MAX = 64 << 20  # bytes of a report (a --record run's positions included)
DELIVER_S = 2.0  # how long the launcher's report waits for the pages to have it
DENIED = "no or a wrong token: open the URL the dashboard printed as it started (it holds ?token=...)"


class Hub:
    """Wakes every page's stream when the feed changed; `poke` is called from the bus thread."""

    def __init__(self, loop: asyncio.AbstractEventLoop):
        self.loop, self.version = loop, 0
        self.event = asyncio.Event()
        self.pending = False

    def poke(self) -> None:
        if self.pending:  # one wake-up at a time is enough: the frame reads the latest state
            return
        self.pending = True
        with contextlib.suppress(RuntimeError):  # the loop is closed: the server is going down
            self.loop.call_soon_threadsafe(self._bump)

    def _bump(self) -> None:
        self.pending = False
        self.version += 1
        self.event.set()
        self.event = asyncio.Event()

    async def wait(self, seen: int) -> None:
        if self.version == seen:
            await self.event.wait()


def as_json(frame: dict) -> str:
    """JSON a browser can parse: a NaN or infinity (a bad process's Proc times) becomes null."""
    try:
        return json.dumps(frame, allow_nan=False)
    except ValueError:
        return json.dumps(finite(frame), allow_nan=False)


def finite(x: Any) -> Any:
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [finite(v) for v in x]
    return x


def same_origin(headers: Headers) -> bool:
    """No Origin (not a browser: the launcher), or the page's own."""
    origin = headers.get("origin")
    return origin is None or urlsplit(origin).netloc == headers.get("host")


class Dashboard:
    """The routes, the pages connected (their cursors) and the bus thread's lifetime. Every
    route but the static assets wants the dashboard's secret: in the URL's `token` (the page
    opened from the printed URL; the launcher's report), or the cookie that page then holds."""

    def __init__(self, feed: Feed, secret: str, port: int):
        self.feed, self.secret = feed, secret
        self.cookie = f"sirl-dashboard-{port}"  # cookies go by host, not port: one per dashboard
        self.pages: dict[int, Cursor] = {}
        self.hub: Hub | None = None

    @contextlib.asynccontextmanager
    async def lifespan(self, app: Starlette) -> AsyncIterator[None]:
        hub = self.hub = Hub(asyncio.get_running_loop())
        self.feed.on_change = hub.poke
        thread = threading.Thread(target=self.feed.run, name="dashboard-bus", daemon=True)
        thread.start()
        try:
            yield
        finally:
            self.feed.stopping.set()
            thread.join(3.0)

    def allowed(self, conn: HTTPConnection) -> bool:
        given = conn.query_params.get("token") or conn.cookies.get(self.cookie) or ""
        return secrets.compare_digest(given.encode(), self.secret.encode())

    async def page(self, request: Request) -> Response:
        if not self.allowed(request):
            return PlainTextResponse(DENIED, 403)
        response = FileResponse(PAGE)
        response.set_cookie(self.cookie, self.secret, httponly=True, samesite="strict")
        return response

    def app(self) -> Starlette:
        return Starlette(
            routes=[
                Route("/", self.page),
                Route("/report.json", self.report_json),
                Route("/report", self.take_report, methods=["POST"]),
                WebSocketRoute("/ws", self.stream),
                Mount("/static", StaticFiles(directory=STATIC)),
            ],
            middleware=[Middleware(TrustedHostMiddleware, allowed_hosts=["127.0.0.1", "localhost"])],
            lifespan=self.lifespan,
        )

    async def stream(self, ws: WebSocket) -> None:
        if not (same_origin(ws.headers) and self.allowed(ws)):
            await ws.close(code=1008)
            return
        assert self.hub is not None
        await ws.accept()
        cur = self.pages[id(ws)] = Cursor()
        reader = asyncio.create_task(self.read(ws, cur))
        try:
            while not reader.done():
                seen = self.hub.version
                frame = self.feed.frame(cur)
                if frame is not None:
                    await ws.send_text(as_json(frame))
                waiter = asyncio.create_task(self.hub.wait(seen))
                await asyncio.wait({reader, waiter}, return_when=asyncio.FIRST_COMPLETED)
                waiter.cancel()
                await asyncio.sleep(FRAME_S)
        except (WebSocketDisconnect, OSError, RuntimeError):  # the page went away mid-send
            pass
        finally:
            reader.cancel()
            del self.pages[id(ws)]

    async def read(self, ws: WebSocket, cur: Cursor) -> None:
        """A page's requests: kill, add (to the bus thread), the pheromone toggle (this page's)."""
        assert self.hub is not None
        with contextlib.suppress(WebSocketDisconnect):
            async for text in ws.iter_text():
                try:
                    req = REQUEST.validate_json(text)
                except ValidationError as exc:
                    log.warning("a bad request from a page, dropped: %s", str(exc).splitlines()[0])
                    continue
                if isinstance(req, ShowPheromone):
                    cur.pheromone, cur.step = req.on, -1  # the next frame carries the grid (and map)
                    self.hub.poke()
                else:
                    self.feed.requests.put(req)

    async def report_json(self, request: Request) -> Response:
        if not self.allowed(request):
            return PlainTextResponse(DENIED, 403)
        if self.feed.report is None:
            return PlainTextResponse("no report yet: the launcher sends it when the run ends", 404)
        return JSONResponse(self.feed.report.report)

    async def take_report(self, request: Request) -> Response:
        """The launcher's report at the end of the run; answered once every page has it (the
        launcher stops the dashboard right after), or after DELIVER_S."""
        if not same_origin(request.headers):
            return PlainTextResponse("cross-origin", 403)
        if not self.allowed(request):
            return PlainTextResponse(DENIED, 403)
        body = bytearray()  # appended in place: `bytes +=` copies it all at every chunk
        async for chunk in request.stream():
            body += chunk
            if len(body) > REPORT_MAX:
                return PlainTextResponse(f"a report of over {REPORT_MAX} bytes", 413)
        try:
            version = self.feed.finished(Finished.model_validate_json(bytes(body)))
        except ValidationError as exc:
            return PlainTextResponse(cli.validation_line(exc), 400)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + DELIVER_S
        while any(c.report < version for c in self.pages.values()) and loop.time() < deadline:
            await asyncio.sleep(0.02)
        return JSONResponse({"pages": len(self.pages)})
