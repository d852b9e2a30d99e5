"""What the live dashboard costs the swarm: steps/s of one run_swarm.py run (shape "4": 119
agents) without a dashboard, with the dashboard serving and no page, and with a page open in
headless Chromium (Debian's, through Playwright) for the whole run, in one invocation.

  .venv/bin/python benchmarks/dashboard_cost.py [--steps 150] [--shape 4] [--method sirl] [--repeats 1] [--screenshot docs/dashboard.png]

steps/s is the launcher's own figure (report `steps_per_s`: steps from the first tick to the
last). With --repeats R the three runs take turns R times (every other round in reverse
order) and the median of each is shown. The machine and every command are printed; on a shared
2-core machine run-to-run spread is 10-15 % (docs/distributed.md), so compare the rows of one
invocation only.
"""

from __future__ import annotations

import argparse
import json
import queue
import shlex
import socket
import statistics
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sim_speed import machine  # noqa: E402 - benchmarks/: the same machine lines as the other benchmarks

from deploy.run_swarm import cpu_s  # noqa: E402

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


def parent(pid: int) -> int | None:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, ValueError, IndexError):
        return None


def dashboard_of(launcher: int) -> int | None:
    """The pid of the launcher's dashboard: titled sirl-tap-dashboard, a child of its forkserver."""
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            titled = cmdline.read_bytes().startswith(b"sirl-tap-dashboard")
        except OSError:
            continue
        pid = int(cmdline.parent.name)
        if titled and (fork := parent(pid)) is not None and parent(fork) == launcher:
            return pid
    return None


def printed_url(lines: queue.Queue[str]) -> str:
    """The dashboard's URL, its secret included, from the launcher's `dashboard: URL` line."""
    while not (line := lines.get(timeout=60)).startswith("dashboard: "):
        pass
    return line.split(": ", 1)[1].strip()


def dashboard_cpu(proc: subprocess.Popen, used: list[float]) -> None:
    """The CPU seconds of the run's dashboard, read every 0.5 s until the run ends."""
    pid = None
    while proc.poll() is None:
        pid = pid or dashboard_of(proc.pid)
        if pid is not None and (c := cpu_s(pid)) is not None:
            used[:] = [c]
        time.sleep(0.5)


def run(args: argparse.Namespace, mode: str, out: Path, screenshot: str | None) -> dict:
    report, port = out / f"dashboard_cost_{MODES.index(mode)}.json", free_port()
    cmd = command(args, mode, report, port)
    print(f"{mode}: {shlex.join(cmd)}", flush=True)
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    lines: queue.Queue[str] = queue.Queue()  # the launcher's, read as they come (a full pipe would stop it)

    def read() -> None:
        for line in proc.stderr or ():
            lines.put(line)

    threading.Thread(target=read, daemon=True).start()
    used: list[float] = []
    sampler = threading.Thread(target=dashboard_cpu, args=(proc, used), daemon=True)
    sampler.start()
    if mode == MODES[2]:
        watch(printed_url(lines), proc, args.steps, screenshot)
    assert proc.wait(600) == 0, f"{mode}: run_swarm exited {proc.returncode}"
    sampler.join()
    r = json.loads(report.read_text())
    return {
        "mode": mode,
        "steps_per_s": r["steps_per_s"],
        "wall_s": r["wall_s"],
        "dashboard_cpu_s": used[0] if used else None,
        "final_si": r["final_si"],
        "agents": r["agents"],
    }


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
        for mode in MODES if i % 2 == 0 else MODES[::-1]:  # every other round backwards: no order bias
            rows.append(run(args, mode, out, args.screenshot if i == 0 else None))
            print(f"  {rows[-1]['steps_per_s']:.2f} steps/s", flush=True)
    rates = {mode: [r["steps_per_s"] for r in rows if r["mode"] == mode] for mode in MODES}
    base = statistics.median(rates[MODES[0]])
    head = f"run (shape {args.shape}, {rows[0]['agents']} agents, {args.method}, {args.steps} steps)"
    print(f"\n| {head} | steps/s | vs none | dashboard CPU (s of the run's wall time) |")
    print("|---|---|---|---|")
    for mode, each in rates.items():
        shown = " / ".join(f"{x:.2f}" for x in each)
        shown += f" (median {statistics.median(each):.2f})" if len(each) > 1 else ""
        mine = [r for r in rows if r["mode"] == mode and r["dashboard_cpu_s"] is not None]
        cpu = " / ".join(f"{r['dashboard_cpu_s']:.1f} of {r['wall_s']:.0f}" for r in mine) or "-"
        print(f"| {mode} | {shown} | {100 * (statistics.median(each) / base - 1):+.1f} % | {cpu} |")
    Path(args.json).write_text(json.dumps(rows, indent=1))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
