"""What the live dashboard costs the swarm: steps/s of one run_swarm.py run (shape "4": 119
agents) without a dashboard, with the dashboard serving and no page, and with a page open in
headless Chromium (Debian's, through Playwright) for the whole run, in one invocation.

  .venv/bin/python benchmarks/dashboard_cost.py [--steps 150] [--shape 4] [--method sirl] [--repeats 1] [--screenshot docs/dashboard.png]

steps/s is the launcher's own figure (report `steps_per_s`: steps from the first tick to the
last). With --repeats R the three runs take turns R times and the median of each is shown. The
machine and every command are printed; on a shared 2-core machine run-to-run spread is 10-15 %
(docs/distributed.md), so compare the rows of one invocation only.
"""

from __future__ import annotations

import argparse
import json
import shlex
import socket
import statistics
import subprocess
import sys
import time
import uuid
from pathlib import Path

from sim_speed import machine  # benchmarks/: the same machine lines as the other benchmarks

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"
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
MODES = ("no dashboard", "dashboard, no page", "dashboard and a page")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def command(args: argparse.Namespace, mode: str, report: Path, port: int) -> list[str]:
    cmd = [sys.executable, str(ROOT / "deploy/run_swarm.py"), "--swarm", f"cost{uuid.uuid4().hex[:6]}"]
    cmd += ["--shape", args.shape, "--steps", str(args.steps), "--method", args.method, "--seed", "0"]
    cmd += ["--quiet", "--every", str(args.steps), "--report", str(report)]
    return cmd + (["--dashboard", str(port)] if mode != MODES[0] else [])


def watch(url: str, proc: subprocess.Popen, steps: int, screenshot: str | None) -> None:
    """A page on the dashboard until the run ends (a screenshot near the end, if asked)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        page = browser.new_page(viewport={"width": 1400, "height": 1300})
        while proc.poll() is None:
            try:
                page.goto(url, timeout=5000)
                break
            except Exception:  # noqa: BLE001 - not listening yet: Playwright raises its own Error
                time.sleep(0.5)
        shot = screenshot is None
        while proc.poll() is None:
            step = page.text_content("#step") or ""  # "-" until the first tick
            if not shot and step.isdigit() and int(step) >= 0.8 * steps:
                page.wait_for_timeout(1000)
                page.screenshot(path=screenshot, full_page=True)
                print(f"  wrote {screenshot}", flush=True)
                shot = True
            page.wait_for_timeout(500)
        browser.close()


def run(args: argparse.Namespace, mode: str, out: Path, screenshot: str | None) -> dict:
    report, port = out / f"dashboard_cost_{MODES.index(mode)}.json", free_port()
    cmd = command(args, mode, report, port)
    print(f"{mode}: {shlex.join(cmd)}", flush=True)
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    if mode == MODES[2]:
        watch(f"http://127.0.0.1:{port}/", proc, args.steps, screenshot)
    assert proc.wait(600) == 0, f"{mode}: run_swarm exited {proc.returncode}"
    r = json.loads(report.read_text())
    return {"mode": mode, "steps_per_s": r["steps_per_s"], "final_si": r["final_si"], "agents": r["agents"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--shape", default="4")
    ap.add_argument("--method", default="sirl")
    ap.add_argument("--repeats", type=int, default=1, help="rounds of the three runs, taking turns")
    ap.add_argument("--screenshot", help="save the page near the end of the run with a page here (PNG)")
    ap.add_argument("--json", default="out/dashboard_cost.json")
    args = ap.parse_args(argv)
    if not Path(CHROMIUM).exists():
        print(f"error: no browser at {CHROMIUM} (apt-get install chromium)", file=sys.stderr)
        return 2
    for key, value in machine():
        print(f"{key}: {value}")
    out = Path(args.json).parent
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for i in range(args.repeats):
        for mode in MODES:
            rows.append(run(args, mode, out, args.screenshot if i == 0 else None))
            print(f"  {rows[-1]['steps_per_s']:.2f} steps/s", flush=True)
    rates = {mode: [r["steps_per_s"] for r in rows if r["mode"] == mode] for mode in MODES}
    base = statistics.median(rates[MODES[0]])
    print(
        f"\n| run (shape {args.shape}, {rows[0]['agents']} agents, {args.method}, {args.steps} steps) | steps/s | vs none |"
    )
    print("|---|---|---|")
    for mode, each in rates.items():
        shown = " / ".join(f"{x:.2f}" for x in each) + (
            f" (median {statistics.median(each):.2f})" if len(each) > 1 else ""
        )
        print(f"| {mode} | {shown} | {100 * (statistics.median(each) / base - 1):+.1f} % |")
    Path(args.json).write_text(json.dumps(rows, indent=1))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
