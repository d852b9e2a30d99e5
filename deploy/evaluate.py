"""Evaluate a method on a shape (the paper's Algorithm 2): R seeded runs from random starts,
a table on the terminal and a JSON report with the lower bounds of every start.

  python -m deploy.evaluate --method dc --shape 4 --runs 5 --steps 400 --seed 0 --json out/dc4.json
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from learning.checkpoint import CheckpointError
from sim import methods
from sim.bounds import lower_bounds
from sim.methods import MethodError, make_policy
from sim.simulator import Simulator
from step.config import ConfigError, SirlConfig
from step.shapes import Shape, ShapeError, load_shape
from transport import cli


def evaluate(
    method: str, shape: Shape, runs: int, steps: int, seed: int, cfg: SirlConfig, checkpoint: str | Path | None = None
) -> dict:
    """The report of `runs` runs seeded seed, seed + 1, ...: deterministic in its arguments."""
    seeds = np.arange(seed, seed + runs)
    sim = Simulator(shape, cfg, seeds)
    start = sim.pos.copy()
    traj = sim.run(make_policy(method, checkpoint, cfg), steps)
    bounds = [lower_bounds(p, shape.labeled) for p in start]
    s95, s99 = traj.steps_to(0.95), traj.steps_to(0.99)
    return {
        "method": method,
        "shape": shape.name,
        "agents": shape.agents,
        "grid": list(shape.grid),
        "steps": steps,
        "seed": seed,
        "target": ["".join("#" if c else "." for c in row) for row in shape.labeled],
        "config": cfg.model_dump(),
        "runs": [
            {
                "seed": int(s),
                "final_si": float(traj.si[i, -1]),
                "si": [round(float(v), 6) for v in traj.si[i]],
                "steps_to_95": s95[i],
                "steps_to_99": s99[i],
                "total_moves": int(traj.moves[i]),
                "lower_bound": bounds[i],
                "final_positions": sim.pos[i].tolist(),
            }
            for i, s in enumerate(seeds)
        ],
        "lower_bound": {k: [b[k] for b in bounds] for k in ("total_moves", "makespan")},
    }


def summary_table(report: dict, wall_s: float) -> Table:
    table = Table(
        title=f"{report['method']} on shape {report['shape']} ({report['agents']} agents, "
        f"{report['steps']} steps) in {wall_s:.2f} s"
    )
    for col in ("seed", "final SI", "steps to 95%", "steps to 99%", "moves", "bound moves", "bound makespan"):
        table.add_column(col, justify="right")
    for run in report["runs"]:
        table.add_row(
            str(run["seed"]),
            f"{run['final_si']:.3f}",
            str(run["steps_to_95"] or "-"),
            str(run["steps_to_99"] or "-"),
            str(run["total_moves"]),
            str(run["lower_bound"]["total_moves"]),
            str(run["lower_bound"]["makespan"]),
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
        style="bold",
    )
    return table


def parser() -> cli.Parser:
    ap = cli.Parser(prog="python -m deploy.evaluate", description=__doc__.split("\n\n")[0])
    bundled = ", ".join(m.name for m in methods.METHODS if m.bundled)
    ap.add_argument(
        "--method",
        required=True,
        help=f"learned: {', '.join(methods.learned())}; hand-set and central: {', '.join(methods.baselines())}",
    )
    ap.add_argument("--checkpoint", help=f"weights of a learned method (default for {bundled}: the bundled one)")
    ap.add_argument("--shape", default="4", help="4 | mnist:<index> | png:PATH | txt:PATH")
    ap.add_argument("--mnist-dir", help="directory with the t10k IDX files, for mnist:<index> not shipped")
    ap.add_argument("--runs", type=cli.positive, default=5)
    ap.add_argument("--steps", type=cli.positive, default=None, help="default: the config's steps (400)")
    ap.add_argument("--seed", type=cli.natural, default=0)
    ap.add_argument("--config", help="JSON file overriding defaults of step.config.SirlConfig")
    ap.add_argument("--json", help="write the report here")
    ap.add_argument("--plot", help="also draw the report's PNGs into this directory")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    console = Console(stderr=True)
    try:
        cfg = SirlConfig.load(args.config)
        shape = load_shape(args.shape, args.mnist_dir)
        make_policy(args.method, args.checkpoint, cfg)
        outputs = {"--json": Path(args.json).parent if args.json else None, "--plot": args.plot}
        for option, folder in outputs.items():  # refused before the runs, not after them
            try:
                if folder:
                    Path(folder).mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise ValueError(f"{option}: {exc}") from None
        t0 = time.perf_counter()
        report = evaluate(args.method, shape, args.runs, args.steps or cfg.steps, args.seed, cfg, args.checkpoint)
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
    sys.exit(main())
