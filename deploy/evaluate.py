"""Evaluate a method on a shape (the paper's Algorithm 2): R seeded runs from random starts,
a table on the terminal and a JSON report with the lower bounds of every start.

  python -m deploy.evaluate --method dc --shape 4 --runs 5 --steps 400 --seed 0 --json out/dc4.json
  python -m deploy.evaluate --method dc --shape 4 --then 1@200 --steps 400     (a change of target)
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from learning.checkpoint import CheckpointError
from sim import methods
from sim.bounds import lower_bounds
from sim.methods import MethodError, make_policy
from sim.simulator import Simulator, Trajectory
from step import retarget
from step.config import ConfigError, SirlConfig
from step.retarget import Change
from step.rng import SEED_MAX
from step.shapes import Shape, ShapeError, load_shape
from transport import cli

RUN_BYTES_PER_AGENT = 5_000  # a run of the batched simulator, measured: 4-5 kB per agent (shapes 1, 4@3)
WINDOW_BYTES_PER_CELL = 40  # sirl-w's reading of windows, per agent and grid cell: 34 measured (1@4, 8 runs)
BATCH_BYTES = 512 * 2**20  # the runs simulated at once hold about this much, whatever --runs asks


def batch_runs(shape: Shape, steps: int, recorded: bool, method: str = "dc") -> int:
    """How many runs are simulated at once: the batch's memory is bounded, not --runs' (a
    run's results do not depend on the others of its batch: every draw is its seed's). A
    method that reads its window (sirl-w, learning.window) holds grid-sized arrays per agent."""
    per_agent = RUN_BYTES_PER_AGENT + (16 * (steps + 1) if recorded else 0)  # + its positions at every step
    variant = methods.get(method).variant
    if variant is not None and variant.window:
        per_agent += WINDOW_BYTES_PER_CELL * shape.labeled.size
    return max(1, BATCH_BYTES // (per_agent * shape.agents))


def evaluate(
    method: str,
    shape: Shape,
    runs: int,
    steps: int,
    seed: int,
    cfg: SirlConfig,
    checkpoint: str | Path | None = None,
    then: list[Change] | None = None,
) -> dict:
    """The report of `runs` runs seeded seed, seed + 1, ...: deterministic in its arguments.
    With `then` (changes of target, step.retarget) it also tells, per change, the steps to
    re-form 95 % and 99 % after it."""
    policy = make_policy(method, checkpoint, cfg)
    batch = batch_runs(shape, steps, bool(then), method)
    rows: list[dict] = []
    changes: list[dict] = []
    for first in range(seed, seed + runs, batch):
        seeds = np.arange(first, min(first + batch, seed + runs))
        sim = Simulator(shape, cfg, seeds)
        start = sim.pos.copy()
        traj = sim.run(policy, steps, record=bool(then), then=then or ())
        s95, s99 = traj.steps_to(0.95), traj.steps_to(0.99)
        rows += [
            {
                "seed": int(s),
                "final_si": float(traj.si[i, -1]),
                "si": [round(float(v), 6) for v in traj.si[i]],
                "steps_to_95": s95[i],
                "steps_to_99": s99[i],
                "total_moves": int(traj.moves[i]),
                "lower_bound": lower_bounds(start[i], shape.labeled),
                "final_positions": sim.pos[i].tolist(),
            }
            for i, s in enumerate(seeds)
        ]
        if then and not changes:
            changes = changes_report(then, traj)
        elif then:  # a later batch: its runs' entries after the earlier ones'
            for whole, more in zip(changes, changes_report(then, traj)):
                for k in ("reform_95", "reform_99", "positions_before"):
                    whole[k] += more[k]
    report = {
        "method": method,
        "shape": shape.name,
        "agents": shape.agents,
        "grid": list(shape.grid),
        "steps": steps,
        "seed": seed,
        "target": _target(shape.labeled),
        "config": cfg.model_dump(),
        "checkpoint": None if checkpoint is None else str(checkpoint),  # None: the method's bundled one
        "runs": rows,
        "lower_bound": {k: [r["lower_bound"][k] for r in rows] for k in ("total_moves", "makespan")},
    }
    if then:
        report["changes"] = changes
    return report


def _target(labeled: np.ndarray) -> list[str]:
    return ["".join("#" if c else "." for c in row) for row in labeled]


def changes_report(then: list[Change], traj: Trajectory) -> list[dict]:
    """Per change of target: its step and shape, per run the steps to re-form 95 % and 99 %
    after it, and the positions just before it (the formation it started from)."""
    assert traj.frames is not None  # recorded with changes
    r95, r99 = retarget.reform(traj.si, then, 0.95), retarget.reform(traj.si, then, 0.99)
    return [
        {
            "step": c.step,
            "shape": c.shape.name,
            "cells": c.shape.agents,
            "target": _target(c.shape.labeled),
            "reform_95": [row[k] for row in r95],
            "reform_99": [row[k] for row in r99],
            "positions_before": [traj.frames[i, c.step].tolist() for i in range(len(traj.si))],
        }
        for k, c in enumerate(then)
    ]


def summary_table(report: dict, wall_s: float) -> Table:
    table = Table(
        title=f"{report['method']} on shape {report['shape']} ({report['agents']} agents, "
        f"{report['steps']} steps) in {wall_s:.2f} s"
    )
    for col in ("seed", "final SI", "steps to 95%", "steps to 99%", "moves", "bound moves", "bound makespan"):
        table.add_column(col, justify="right")
    changes = report.get("changes", [])
    for c in changes:
        table.add_column(f"re-form 95% after {c['shape']}@{c['step']}", justify="right")
    for i, run in enumerate(report["runs"]):
        table.add_row(
            str(run["seed"]),
            f"{run['final_si']:.3f}",
            str(run["steps_to_95"] or "-"),
            str(run["steps_to_99"] or "-"),
            str(run["total_moves"]),
            str(run["lower_bound"]["total_moves"]),
            str(run["lower_bound"]["makespan"]),
            *(str(c["reform_95"][i] or "-") for c in changes),
        )
    mean = lambda key: np.mean([r[key] for r in report["runs"]])
    table.add_row(
        "mean",
        f"{mean('final_si'):.3f}",
        "",
        "",
        f"{mean('total_moves'):.0f}",
        f"{np.mean(report['lower_bound']['total_moves']):.0f}",
        f"{np.mean(report['lower_bound']['makespan']):.1f}",
        *(_mean_steps(c["reform_95"]) for c in changes),
        style="bold",
    )
    return table


def _mean_steps(steps: list[int | None]) -> str:
    """Mean over the runs that re-formed, and how many did."""
    hit = [s for s in steps if s is not None]
    return f"{np.mean(hit):.1f} ({len(hit)}/{len(steps)})" if hit else f"- (0/{len(steps)})"


def parser() -> cli.Parser:
    ap = cli.Parser(prog="python -m deploy.evaluate", description=__doc__.split("\n\n")[0])
    bundled = ", ".join(m.name for m in methods.METHODS if m.bundled)
    ap.add_argument(
        "--method",
        required=True,
        help=f"learned: {', '.join(methods.learned())}; hand-set and central: {', '.join(methods.baselines())}",
    )
    ap.add_argument("--checkpoint", help=f"weights of a learned method (default for {bundled}: the bundled one)")
    ap.add_argument("--shape", default="4", help="4 | mnist:<index> | png:PATH | txt:PATH, [@K] [+RxC]")
    ap.add_argument("--mnist-dir", help="directory with the t10k IDX files, for mnist:<index> not shipped")
    ap.add_argument("--runs", type=cli.positive, default=5)
    ap.add_argument("--steps", type=cli.steps, default=None, help="default: the config's steps (400)")
    ap.add_argument("--seed", type=cli.seed, default=0)
    ap.add_argument(
        "--then",
        action="append",
        metavar="SHAPE@STEP",
        help="change the target to SHAPE from step STEP on (same grid; repeatable, steps increasing)",
    )
    ap.add_argument("--config", help="JSON file overriding defaults of step.config.SirlConfig")
    ap.add_argument("--json", help="write the report here")
    ap.add_argument("--plot", help="also draw the report's PNGs into this directory")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    console = Console(stderr=True)
    last = args.seed + args.runs - 1  # run i plays seed + i: each one a --seed takes
    if last > SEED_MAX:
        cli.fail(
            f"--seed {args.seed} --runs {args.runs}: run i plays seed + i, and {last} is past the largest seed, {SEED_MAX}"
        )
    try:
        cfg = SirlConfig.load(args.config)
        shape = load_shape(args.shape, args.mnist_dir)
        make_policy(args.method, args.checkpoint, cfg)
        steps = args.steps or cfg.steps
        then = retarget.schedule(shape, args.then, steps, args.mnist_dir)
        if args.json:  # refused before the runs, not after them
            cli.writable(args.json, "--json")
        if args.plot:
            cli.directory(args.plot, "--plot")
        t0 = time.perf_counter()
        report = evaluate(args.method, shape, args.runs, steps, args.seed, cfg, args.checkpoint, then)
        wall = time.perf_counter() - t0
    except (ShapeError, ConfigError, MethodError, CheckpointError, ValueError) as exc:
        console.print(f"error: {exc}", style="bold red", highlight=False, markup=False, soft_wrap=True)
        return 2
    Console().print(summary_table(report, wall))
    if args.json:
        try:
            Path(args.json).write_text(json.dumps(report, indent=1))
        except OSError as exc:
            console.print(
                f"error: --json {args.json}: {exc}", style="bold red", highlight=False, markup=False, soft_wrap=True
            )
            return 2
    if args.plot:
        from deploy.plots import plot_reports

        for path in plot_reports([report], args.plot):
            console.print(f"wrote {path}", markup=False, soft_wrap=True)
    return 0


if __name__ == "__main__":
    cli.exit_with(main, "interrupted: no report written")
