"""Regenerate the paper's Table III and Figs. 5, 7, 8-9, 10 and 11 into docs/reproduction/.

  python -m deploy.reproduce            # trains what is missing under runs/repro, then evaluates
  python -m deploy.reproduce --rounds 300 --runs 5 --steps 400

Every learned method is trained on "4" only (deploy.train, seed 0) and tested on the six
paper shapes, next to the hand-set baselines, 5 seeded runs each. Reports (JSON) land in
docs/reproduction/reports/, figures and README.md beside them. A training run already in
--train-dir is resumed (deploy.train --resume): one cut short is finished, one made with other
settings (another --rounds) is refused, and a finished one is only re-evaluated.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from deploy import train as trainer  # noqa: E402
from deploy.evaluate import evaluate  # noqa: E402
from deploy.plots import plot_reports  # noqa: E402
from learning import checkpoint  # noqa: E402
from sim import methods  # noqa: E402
from step.config import SirlConfig  # noqa: E402
from step.shapes import PAPER_ORDER, load_shape  # noqa: E402
from transport import cli  # noqa: E402

LEARNED = methods.learned()  # sirl, sirl-a, sirl-ws, irl, jl, irl-o, jl-o
HANDSET = methods.baselines()  # dc, cs, oracle, random (the central ones with the hand-set)
GAMMA2 = [0.0, 0.9]
# Paper's Table III, final SI in %, by shape digit
PAPER = {
    "sirl": {1: 96.6, 4: 97.5, 2: 97.5, 0: 95.1, 6: 96.0, 8: 96.4},
    "jl": {1: 84.3, 4: 85.7, 2: 82.1},
    "irl": {1: 84.9, 4: 83.2, 2: 81.9},
    "jl-o": {1: 35.4, 4: 49.6, 2: 41.0},
    "irl-o": {1: 33.9, 4: 46.7, 2: 37.9},
    "dc": {1: 99.7, 4: 98.3, 2: 94.5, 0: 84.8, 6: 88.4, 8: 86.9},
    "cs": {1: 94.2, 4: 95.1, 2: 87.8, 0: 57.2, 6: 74.4, 8: 75.3},
    "sirl-a": {0: 97.0, 6: 95.4, 8: 95.3},
    "sirl-ws": {0: 85.7, 6: 87.8, 8: 88.7},
}


def ensure_trained(method: str, out: Path, rounds: int, gamma2: float | None = None) -> Path:
    """The final checkpoint of a training run (it deploys the run's weight average): made if
    missing, else resumed, so that a run cut short is finished and one trained with other
    settings (another --rounds) is refused, never taken as this one."""
    ckpt = out / "checkpoint.pt"
    argv = ["--method", method, "--out", str(out), "--rounds", str(rounds), "--quiet"]
    if gamma2 is not None:
        argv += ["--gamma2", str(gamma2)]
    if ckpt.exists():
        args = trainer.parser().parse_args(argv)
        try:
            done = checkpoint.resume(ckpt, method, trainer.configure(args), args.seed)[2]
        except (checkpoint.CheckpointError, trainer.ConfigError) as exc:
            raise SystemExit(f"error: {exc}") from None
        if done >= rounds:
            return ckpt
        argv.append("--resume")
    code = trainer.main(argv)
    if code == 130:
        raise KeyboardInterrupt
    if code != 0:
        raise SystemExit(f"training {method} in {out} failed (above)")
    return ckpt


def mean_si(report: dict) -> float:
    return 100 * float(np.mean([r["final_si"] for r in report["runs"]]))


def table_iii(reports: dict) -> str:
    head = "| method | " + " | ".join(f"{d} ({load_shape(str(d)).agents})" for d in PAPER_ORDER) + " |"
    lines = [head, "|" + "---|" * (len(PAPER_ORDER) + 1)]
    for method in LEARNED + HANDSET:
        cells = []
        for d in PAPER_ORDER:
            ours = mean_si(reports[method, d])
            paper = PAPER.get(method, {}).get(d)
            cells.append(f"{ours:.1f} ({paper})" if paper is not None else f"{ours:.1f}")
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def moves_table(reports: dict) -> str:
    lines = [
        "| shape | SIRL moves | Oracle moves | optimal bound | SIRL / bound | Oracle / bound |",
        "|---|---|---|---|---|---|",
    ]
    for d in PAPER_ORDER:
        s = np.mean([r["total_moves"] for r in reports["sirl", d]["runs"]])
        o = np.mean([r["total_moves"] for r in reports["oracle", d]["runs"]])
        b = np.mean(reports["oracle", d]["lower_bound"]["total_moves"])
        lines.append(f"| {d} | {s:.0f} | {o:.0f} | {b:.0f} | {s / b:.2f} | {o / b:.2f} |")
    return "\n".join(lines)


def curves(runs: dict[str, Path], path: Path, title: str) -> Path:
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, log in runs.items():
        rows = [json.loads(ln) for ln in log.read_text().splitlines()]
        pts = [(r["round"] + 1, r["test_si"]) for r in rows if "test_si" in r]
        ax.plot(*zip(*pts), label=label)
    ax.set(xlabel="training round", ylabel="test SI (held-out starts of '4')", title=title, ylim=(0, 1.02))
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def moves_figure(reports: dict, path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(7, 4))
    x = np.arange(len(PAPER_ORDER))
    for i, (label, get) in enumerate(
        [
            ("SIRL", lambda d: np.mean([r["total_moves"] for r in reports["sirl", d]["runs"]])),
            ("Oracle", lambda d: np.mean([r["total_moves"] for r in reports["oracle", d]["runs"]])),
            ("optimal bound", lambda d: np.mean(reports["oracle", d]["lower_bound"]["total_moves"])),
        ]
    ):
        ax.bar(x + (i - 1) * 0.27, [get(d) for d in PAPER_ORDER], width=0.27, label=label)
    ax.set_xticks(x, [str(d) for d in PAPER_ORDER])
    ax.set(xlabel="shape", ylabel="total successful moves (mean of runs)", title="Fig. 11: total moves")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    ap = cli.Parser(prog="python -m deploy.reproduce", description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=cli.positive, default=SirlConfig().train.rounds)
    ap.add_argument("--runs", type=cli.positive, default=5)
    ap.add_argument("--steps", type=cli.steps, default=400)
    ap.add_argument(
        "--seed", type=cli.seed, default=0, help="the tests' first seed (run k: seed + k); training: seed 0"
    )
    ap.add_argument("--train-dir", default="runs/repro")
    ap.add_argument("--out", default="docs/reproduction")
    args = ap.parse_args(argv)
    try:
        return reproduce(args)
    except KeyboardInterrupt:
        print(f"interrupted: a second run goes on from the training in {args.train_dir}", file=sys.stderr)
        return 130


def reproduce(args) -> int:
    out, train_dir = Path(args.out), Path(args.train_dir)
    (out / "reports").mkdir(parents=True, exist_ok=True)
    ckpts = {m: ensure_trained(m, train_dir / m, args.rounds) for m in LEARNED}
    sweep = {
        g: (train_dir / "sirl" if g == SirlConfig().train.gamma2 else train_dir / f"sirl-gamma2-{g}") for g in GAMMA2
    }
    for g, run_dir in sweep.items():
        ensure_trained("sirl", run_dir, args.rounds, g)
    cfg = SirlConfig()
    reports = {}
    for method in LEARNED + HANDSET:
        for d in PAPER_ORDER:
            rep = evaluate(method, load_shape(str(d)), args.runs, args.steps, args.seed, cfg, ckpts.get(method))
            (out / "reports" / f"{method}_{d}.json").write_text(json.dumps(rep))
            reports[method, d] = rep
            print(f"{method:8s} shape {d}: final SI {mean_si(rep):5.1f}%", flush=True)
    figs = out / "figures"
    figs.mkdir(exist_ok=True)
    curves({"sirl": train_dir / "sirl" / "log.jsonl"}, figs / "fig5_training.png", "Fig. 5a: SIRL training on '4'")
    curves({f"gamma2 = {g}": d / "log.jsonl" for g, d in sweep.items()}, figs / "fig7_gamma2.png", "Fig. 7: gamma2")
    for d in PAPER_ORDER:  # Figs. 8-9: SI per step, every method, one figure per shape
        plot_reports([reports[m, d] for m in LEARNED + HANDSET], figs / f"shape_{d}")
    plot_reports([reports["sirl", d] for d in PAPER_ORDER], figs / "fig10_sirl_formations")
    moves_figure(reports, figs / "fig11_moves.png")
    write_readme(out, reports, args)
    print(f"wrote {out}/README.md")
    return 0


def write_readme(out: Path, reports: dict, args) -> None:
    verdicts = []
    for d in PAPER_ORDER:
        ours, paper = mean_si(reports["sirl", d]), PAPER["sirl"][d]
        verdicts.append(
            f"shape {d}: SIRL {ours:.1f}% vs paper {paper}% ({'at or above' if ours >= paper else 'below'})"
        )
    notes = out / "notes.md"  # the hand-written why, kept beside the generated tables
    analysis = notes.read_text() if notes.exists() else ""
    text = f"""# Reproduction of the paper's results

Generated by `python -m deploy.reproduce --rounds {args.rounds} --runs {args.runs} --steps {args.steps} --seed {args.seed} --train-dir {args.train_dir}`
(every learned method trained on "4" only, seed 0; tests: seeds {args.seed}..{args.seed + args.runs - 1}, {args.steps} steps).

## Table III: final SI in % (mean of {args.runs} runs; the paper's value in brackets)

{table_iii(reports)}

{chr(10).join("- " + v for v in verdicts)}

## Fig. 11: total moves of SIRL, the Oracle and the optimal lower bound

{moves_table(reports)}

![moves](figures/fig11_moves.png)

## Figures

- Fig. 5a, SIRL's test SI during training: `figures/fig5_training.png`
- Fig. 7, the gamma2 sweep: `figures/fig7_gamma2.png`
- Figs. 8-9, SI per step of every method: `figures/shape_<digit>/si_<digit>.png`
- Fig. 10, SIRL's final formations: `figures/fig10_sirl_formations/`

{analysis}
"""
    (out / "README.md").write_text(text)


if __name__ == "__main__":
    sys.exit(main())
