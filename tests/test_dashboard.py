"""The live dashboard in a real browser: a swarm started with `run_swarm.py --dashboard`,
its page opened in headless Chromium (Debian's package, driven by Playwright for Python with
the system browser). The page must show the swarm's agents and a rising SI, lose a killed
agent from the grid and the process table within a second, show two added agents, stay up
through garbage on the bus (counted as dropped), draw the new target after a live change of
target (swarmctl shape), and show the launcher's report once it is stopped (SIGTERM, as
`kill` or a service manager stops it; it never ends on its own).

Without /usr/bin/chromium (scripts/setup.sh installs it where apt-get works) or the playwright
package, the test is skipped with the reason (pytest -rs lists it).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from test_distributed import PY, ROOT, Swarm
from test_retarget import SEVEN
from test_retarget_distributed import seven_file

CHROMIUM = Path("/usr/bin/chromium")
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
AGENT_ROWS = "#procs tr[data-process^='agent-']"
GONE_JS = """async (id) => {  // ms from the click to the agent's circle and process row gone
  const t0 = window.clickedAt, out = {grid: null, table: null};
  while ((out.grid === null || out.table === null) && performance.now() - t0 < 10000) {
    const t = performance.now() - t0;
    if (out.grid === null && !document.querySelector(`#grid circle[data-id="${id}"]`)) out.grid = t;
    if (out.table === null && !document.querySelector(`#procs tr[data-process="agent-${id}"]`)) out.table = t;
    await new Promise((r) => setTimeout(r, 5));
  }
  return out;
}"""
COUNT_JS = """async ([n, rows]) => {  // ms from the click to n circles and n agent rows
  const t0 = window.clickedAt, out = {grid: null, table: null};
  while ((out.grid === null || out.table === null) && performance.now() - t0 < 30000) {
    const t = performance.now() - t0;
    if (out.grid === null && document.querySelectorAll("#grid circle.agent").length === n) out.grid = t;
    if (out.table === null && document.querySelectorAll(rows).length === n) out.table = t;
    await new Promise((r) => setTimeout(r, 5));
  }
  return out;
}"""
SHAPE_JS = """() => {  // the grid cells drawn as the target shape's (the canvas, one pixel a cell)
  const c = document.getElementById("medium"), d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
  const out = [];
  for (let i = 0; i < d.length / 4; i++) if (d[4 * i] === 255 && d[4 * i + 1] === 233 && d[4 * i + 2] === 168) out.push(i);
  return out;
}"""
CLICK_CLOCK = "document.addEventListener('click', () => { window.clickedAt = performance.now(); }, true)"
BAD_TICK = """
import sys, time, zenoh
sys.path.insert(0, {tests!r})
from test_distributed import spray
from transport import bus, wire
spray({name!r}, 10, 10)  # garbage on every key, the dashboard's tick and event keys among them
session = zenoh.open(bus.client_config(bus.read_endpoint({name!r})))
nan = wire.encode(wire.Tick(step=0, ids=b"", pos=b"", si=float("nan")))  # stale for the swarm, no JSON
for _ in range(3):
    session.put(wire.Keys({name!r}).tick(), nan)
    time.sleep(0.2)
session.close()
"""


def chromium():
    """Playwright's sync API, or a skip that says what is missing."""
    if not CHROMIUM.exists():
        pytest.skip(f"no browser: {CHROMIUM} is missing (apt-get install chromium; scripts/setup.sh tries)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed (pip install -e '.[test]')")
    return sync_playwright


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def open_page(browser, url: str, timeout: float = 60.0):
    """The dashboard's page, once its server answers (it starts with the swarm)."""
    page = browser.new_page(viewport={"width": 1400, "height": 1300})
    deadline = time.monotonic() + timeout
    while True:
        try:
            page.goto(url, timeout=5000)
            return page
        except Exception:  # noqa: BLE001 - not listening yet: Playwright raises its own Error
            assert time.monotonic() < deadline, f"no dashboard at {url}"
            time.sleep(0.5)


def printed_url(swarm: Swarm, timeout: float = 30.0) -> str:
    """The dashboard's URL, secret included, as the launcher prints it."""
    deadline = time.monotonic() + timeout
    while not (found := [ln.split(": ", 1)[1].strip() for ln in swarm.lines if ln.startswith("dashboard: ")]):
        assert time.monotonic() < deadline and swarm.proc.poll() is None, "".join(swarm.lines[-8:])
        time.sleep(0.05)
    return found[0]


def refused_without_the_secret(url: str) -> None:
    """Another process of the host, without the URL's token: no page, no report, no websocket
    (it would kill agents), and the same with a wrong token."""
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    bare = url.split("?", 1)[0]
    for path in ("", "?token=" + "x" * 24, "report.json"):
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.build_opener(urllib.request.ProxyHandler({})).open(bare + path, timeout=10)
        assert err.value.code == 403
    with pytest.raises(urllib.error.HTTPError) as err:  # the page is no static asset
        urllib.request.build_opener(urllib.request.ProxyHandler({})).open(bare + "static/index.html", timeout=10)
    assert err.value.code == 404
    with pytest.raises(InvalidStatus), connect(bare.replace("http://", "ws://") + "ws", open_timeout=10):
        pass


def until(page, swarm: Swarm, condition: str, timeout_s: float) -> None:
    """Wait for `condition` in the page; on a timeout, fail with what the page and the swarm showed."""
    from playwright.sync_api import TimeoutError as PageTimeout

    try:
        page.wait_for_function(condition, timeout=timeout_s * 1000)
    except PageTimeout:
        shown = page.evaluate(
            "['step', 'si', 'agents-count', 'status'].map((id) => document.getElementById(id).textContent)"
        )
        pytest.fail(
            f"not within {timeout_s} s: {condition}; the page shows {shown}; the swarm: {''.join(swarm.lines[-8:])}"
        )


def test_the_dashboard_in_a_browser(tmp_path):
    sync_playwright = chromium()
    port = free_port()
    swarm = Swarm(tmp_path, 100000, "--dashboard", str(port), every=100)
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=ARGS, headless=True)
            url = printed_url(swarm)
            assert url.startswith(f"http://127.0.0.1:{port}/?token=")
            page = open_page(browser, url)
            refused_without_the_secret(url)
            page.evaluate(CLICK_CLOCK)
            t0 = time.monotonic()
            until(page, swarm, "document.querySelectorAll('#grid circle.agent').length === 18", 60)
            until(page, swarm, f'document.querySelectorAll("{AGENT_ROWS}").length === 18', 30)
            assert page.text_content("#agents-count") == "18"
            print(
                f"\n18 agents on the grid and in the process table {time.monotonic() - t0:.1f} s after the page opened"
            )
            rise = "Number(document.getElementById('si').textContent) > Number(document.getElementById('si').dataset.first)"
            until(page, swarm, rise, 60)
            si, first = page.text_content("#si"), page.get_attribute("#si", "data-first")
            since = page.evaluate("page.series[0][0]")  # the dashboard, forked first, saw every tick
            print(f"SI rose from {float(first or 0):.3f} at step {since} to {si}")
            assert since == 1

            victim = 5
            page.click(f"button.kill[data-id='{victim}']")
            gone = page.evaluate(GONE_JS, victim)
            print(
                f"kill agent {victim}: gone from the grid after {gone['grid']:.0f} ms, from the table after {gone['table']:.0f} ms"
            )
            assert gone["grid"] is not None and gone["grid"] < 1000, gone
            assert gone["table"] is not None and gone["table"] < 1000, gone

            page.fill("#add-count", "2")
            page.click("#add-button")
            seen = page.evaluate(COUNT_JS, [19, AGENT_ROWS])
            print(f"add 2 agents: on the grid after {seen['grid']:.0f} ms, in the table after {seen['table']:.0f} ms")
            assert seen["grid"] is not None and seen["table"] is not None, seen
            assert page.locator("#grid circle[data-id='18']").count() == 1
            assert page.locator("#grid circle[data-id='19']").count() == 1
            assert page.locator("#notes li", has_text="killed agent 5").count() == 1
            assert page.get_attribute("link[rel='icon']", "href") == "data:,"  # no /favicon.ico to 404
            for bad in ("0", "1001", "2.5"):  # refused on the page, saying why (it was silent)
                page.fill("#add-count", bad)
                page.click("#add-button")
                assert page.locator("#notes li", has_text=f'add: "{bad}" is not a number of agents').count() == 1

            out = subprocess.run(
                [PY, "-c", BAD_TICK.format(tests=str(ROOT / "tests"), name=swarm.name)],
                cwd=ROOT,
                capture_output=True,
                text=True,
                timeout=90,
            )
            assert out.returncode == 0, out.stderr
            step = int(page.text_content("#step") or 0)
            until(page, swarm, f"Number(document.getElementById('step').textContent) > {step + 20}", 30)
            dropped = int(page.text_content("#dropped") or 0)
            print(f"garbage on the bus: the dashboard dropped {dropped} messages and went on")
            assert dropped > 0

            seven = seven_file(tmp_path)  # a live change of target: the page draws the new shape
            print(swarm.ctl("shape", seven).strip())
            until(page, swarm, f"document.getElementById('shape').textContent === {json.dumps(seven)}", 10)
            assert page.evaluate(SHAPE_JS) == np.flatnonzero(SEVEN.labeled).tolist()

            page.check("#show-pheromone")
            page.wait_for_timeout(500)
            shot = tmp_path / "dashboard.png"
            page.screenshot(path=str(shot), full_page=True)

            os.kill(swarm.proc.pid, signal.SIGTERM)  # the launcher alone: it stops the rest
            until(page, swarm, "!document.getElementById('report').hidden", 60)
            assert page.text_content("#report-path") == str(swarm.report)
            href = page.get_attribute("#report-link", "href") or ""
            shown = page.evaluate("async (href) => (await fetch(href)).json()", href)
            assert href.startswith("blob:") and shown["interrupted"] and shown["ended"] == "SIGTERM", shown["ended"]
            assert shown["steps"] == 100000 and shown["final_agents"] == 19
            page.screenshot(path=str(tmp_path / "dashboard-end.png"), full_page=True)
            browser.close()
        assert swarm.proc.wait(60) == 130, "".join(swarm.lines[-20:])
        assert [ln for ln in swarm.lines if "?token=" in ln] == [f"dashboard: {url}\n"]  # once (it came twice)
        report = json.loads(swarm.report.read_text())
        assert report["final_si"] == shown["final_si"]
        assert any(e["kind"] == "exited" and e["process"] == "agent-5" for e in report["timeline"])
        print(f"screenshots: {shot} and {tmp_path / 'dashboard-end.png'}")
    finally:
        swarm.kill_all()


def test_a_joined_dashboard_ends_a_run_stopped_by_swarmctl(tmp_path):
    """`swarmctl stop` ends a run before its last tick, so no `done` tick comes: a dashboard
    that joined the swarm (python -m deploy.dashboard) stayed live at its last step for good.
    Now the run is over on its page, summed up as far as the ticks told it, stopped once (the
    launcher's own ctl/stop as it ends is no news)."""
    import asyncio

    import websockets

    swarm = Swarm(tmp_path, 100000, "--insecure", every=5)
    swarm.wait_step(5)  # its endpoint file written
    port = free_port()
    dash = subprocess.Popen(
        [PY, "-m", "deploy.dashboard", "--swarm", swarm.name, "--port", str(port)],
        cwd=ROOT,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert dash.stderr is not None
        printed = next(line for line in dash.stderr if "?token=" in line)  # its URL, once it serves
        token = printed.strip().split("?token=")[1]

        async def follow() -> tuple[list[dict], list[str]]:
            seen: list[dict] = []

            async def read(seconds: float, until: str | None) -> None:
                """Frames for `seconds`, or until one has the key `until`."""
                end = time.monotonic() + seconds
                with contextlib.suppress(TimeoutError, websockets.ConnectionClosed):
                    while time.monotonic() < end and not (until and any(until in f for f in seen)):
                        seen.append(json.loads(await asyncio.wait_for(ws.recv(), end - time.monotonic())))

            async with websockets.connect(f"ws://127.0.0.1:{port}/ws?token={token}") as ws:
                await read(20, "step")
                await asyncio.to_thread(swarm.ctl, "stop")
                await read(20, "final")
                await read(3, None)  # the launcher's own stop, as it ends
            return seen, [n for f in seen for n in f.get("notes", [])]

        frames, notes = asyncio.run(follow())
        (final,) = [f["final"] for f in frames if "final" in f]  # before: none, the page live at its last step
        assert final["step"] >= 5 and final["agents"] == 18 and 0 <= final["si"] <= 1, final
        assert notes.count("the swarm was stopped (ctl/stop)") == 1, notes
        assert swarm.proc.wait(15) == 130
    finally:
        dash.kill()
        dash.wait(10)
        swarm.kill_all()
