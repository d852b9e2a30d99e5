"""Train a learned method with the paper's federal Algorithm 1 on the digit "4".

  python -m deploy.train --method sirl --seed 0 --out runs/sirl

Writes OUT/log.jsonl (one line per round; every --test-every rounds also `test_si`, the
greedy swarm's final SI from held-out random starts: the paper's Fig. 5a curve; the starts
never overlap the seeds deploy.evaluate tests on) and OUT/checkpoint.pt (every --test-every
rounds and at the end). The checkpoint deploys the mean of snapshots of the nets taken over
the last rounds (train.average_from, learning.federal.WeightAverage): online A2C is
noisy from round to round. `--resume` continues from OUT/checkpoint.pt and gives the same
result as an uninterrupted run with the same seed; without it, an OUT that holds a
checkpoint is refused (another run's work is never overwritten). The sample set is made on first use
(deploy.samples) and reused from --samples.
"""

from __future__ import annotations

import json
import shlex
import sys
import time
from pathlib import Path

from pydantic import ValidationError
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from learning import checkpoint
from sim import methods
from sim import samples as sample_set
from sim.training import Trainer
from step.config import ConfigError, SirlConfig
from step.shapes import load_shape
from transport import cli


def parser() -> cli.Parser:
    ap = cli.Parser(prog="python -m deploy.train", description=__doc__.split("\n\n")[0])
    ap.add_argument("--method", default="sirl", choices=sorted(methods.learned()))
    ap.add_argument("--seed", type=cli.seed, default=0)
    ap.add_argument("--out", required=True, help="directory for log.jsonl and checkpoint.pt")
    ap.add_argument("--rounds", type=cli.positive, help="default: the config's train.rounds")
    ap.add_argument("--gamma2", type=float, help="override train.gamma2 (the Fig. 7 sweep)")
    ap.add_argument("--config", help="JSON file overriding defaults of step.config.SirlConfig")
    ap.add_argument("--samples", default="runs/samples-4.npz", help="sample set; made with seed 0 if missing")
    ap.add_argument("--test-every", type=cli.positive, default=10)
    ap.add_argument("--test-runs", type=cli.positive, default=16, help="held-out starts of each test")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    return ap


def configure(args) -> SirlConfig:
    cfg = SirlConfig.load(args.config)
    train = cfg.train.model_dump()
    if args.rounds is not None:
        train["rounds"] = args.rounds
    if args.gamma2 is not None:
        train["gamma2"] = args.gamma2
    try:
        return SirlConfig.model_validate({**cfg.model_dump(), "train": train})
    except ValidationError as exc:  # --rounds or --gamma2: name the option, on one line
        raise ConfigError(cli.validation_line(exc, lambda loc: cli.flag(loc[-1:]))) from None


def logged_before(log_path: Path, next_round: int) -> list[str]:
    """The lines of a resumed run's log for the rounds its checkpoint holds. A missing log
    starts again empty (the checkpoint is what resumes) and a last line cut short by a crash
    is dropped; any other line that is not a round's record is refused, naming it."""
    try:
        lines = log_path.read_text().splitlines()
    except FileNotFoundError:
        return []
    kept = []
    for number, line in enumerate(lines, 1):
        try:
            row = json.loads(line)
            done = int(row["round"])
        except (ValueError, TypeError, KeyError):
            if number == len(lines):
                break
            raise ConfigError(f"{log_path} line {number}: not a round's record ({line[:60]!r})") from None
        if done < next_round:
            kept.append(line)
    return kept


def train(args, console: Console) -> Path:
    cfg = configure(args)
    out = Path(args.out)
    try:  # refused before any work, not after the sample set
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {out}: {exc.strerror} (a directory for log.jsonl and checkpoint.pt)") from None
    ckpt, log_path = out / "checkpoint.pt", out / "log.jsonl"
    if ckpt.exists() and not args.resume:  # as run_swarm.py --train: another run's work is never overwritten
        raise ConfigError(f"--out {out}: {ckpt.name} exists; --resume goes on from it, or choose another --out")
    resumed = checkpoint.resume(ckpt, args.method, cfg, args.seed) if args.resume else None  # before any work
    samples = sample_set.ensure(args.samples, cfg, "4", console.print)
    variant = methods.get(args.method).variant
    assert variant is not None  # --method offers the learned methods only
    trainer = Trainer(variant, cfg, samples, load_shape("4"), args.seed)
    if resumed is not None:
        trainer.brain, trainer.va, trainer.round, trainer.average = resumed
        kept = logged_before(log_path, trainer.round)
        log_path.write_text("".join(ln + "\n" for ln in kept))
    else:
        log_path.write_text("")
    command = "python -m deploy.train " + shlex.join(sys.argv[1:])
    start, rounds = time.perf_counter(), cfg.train.rounds
    columns = [
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[status]}"),
    ]
    with Progress(*columns, console=console, disable=args.quiet) as bar, log_path.open("a") as log:
        task = bar.add_task(f"train {args.method}", total=rounds, completed=trainer.round, status="")
        test_si = None
        while trainer.round < rounds:
            row = trainer.play_round()
            if (name := checkpoint.not_finite(trainer.brain)) is not None:  # the last checkpoint stays
                saved = f"{ckpt} holds the last round saved" if ckpt.exists() else "nothing was saved"
                raise ConfigError(
                    f"round {trainer.round}: {name} is not finite: the training diverged "
                    f"(lower train.lr or the rewards); {saved}"
                )
            if trainer.round % args.test_every == 0 or trainer.round == rounds:
                row["test_si"] = test_si = trainer.test(runs=args.test_runs)
                checkpoint.save(
                    ckpt,
                    method=args.method,
                    cfg=cfg,
                    brain=trainer.brain,
                    va=trainer.va,
                    round=trainer.round,
                    seed=args.seed,
                    command=command,
                    average=trainer.average,
                )
            row["wall_s"] = round(time.perf_counter() - start, 2)
            log.write(json.dumps(row) + "\n")
            log.flush()
            losses = " ".join(f"{k}={row[k]:.3f}" for k in ("eval_loss", "behavior_loss") if k in row)
            bar.update(
                task,
                completed=trainer.round,
                status=f"{losses} test SI={test_si:.3f}" if test_si is not None else losses,
            )
    deployed = (
        f"the mean of {trainer.average.count} snapshots of the nets" if trainer.average.count else "the last nets"
    )
    console.print(
        f"{args.method}: {rounds} rounds, {time.perf_counter() - start:.0f} s this run; {ckpt} deploys "
        f"{deployed}, test SI {trainer.test(runs=args.test_runs, deployed=True):.3f}"
    )
    return ckpt


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    console = Console(stderr=True)
    try:
        train(args, console)
    except (ConfigError, checkpoint.CheckpointError, ValueError, OSError) as exc:
        console.print(f"error: {exc}", style="bold red", highlight=False, markup=False, soft_wrap=True)
        return 2
    except KeyboardInterrupt:
        console.print(f"interrupted: --resume goes on from {Path(args.out) / 'checkpoint.pt'}, if one was saved")
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
