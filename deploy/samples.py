"""Make the training sample set of Algorithm 1 (sim.samples): DC runs of the digit "4".

python -m deploy.samples --seed 0 --out runs/samples-4.npz
"""

from __future__ import annotations

from sim import samples as sample_set
from step.config import ConfigError, SirlConfig
from transport import cli


def main(argv: list[str] | None = None) -> int:
    ap = cli.Parser(prog="python -m deploy.samples", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=cli.seed, default=0)
    ap.add_argument(
        "--out",
        default="runs/samples-4.npz",
        help="the file to write, by exactly this name (no .npz is added); its folder is made (default: %(default)s)",
    )
    ap.add_argument("--runs", type=cli.positive, default=75)
    ap.add_argument("--steps", type=cli.steps, default=400)
    ap.add_argument("--every", type=cli.positive, default=4)
    ap.add_argument("--config", help="JSON file overriding step.config.SirlConfig (as for deploy.train)")
    args = ap.parse_args(argv)
    try:
        cfg = SirlConfig.load(args.config)
    except ConfigError as exc:
        cli.fail(str(exc))
    out = cli.writable(args.out, "--out")
    samples = sample_set.generate(args.seed, cfg, runs=args.runs, steps=args.steps, every=args.every)
    try:
        sample_set.save(samples, out, args.seed)
    except OSError as exc:
        cli.fail(f"--out {out}: cannot write ({exc.strerror})")
    print(f"wrote {out}: {len(samples)} samples of {samples.pos.shape[1]} agents, {out.stat().st_size / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    cli.exit_with(main, "interrupted: no sample set written")
