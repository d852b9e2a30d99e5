"""Make the training sample set of Algorithm 1 (sim.samples): DC runs of the digit "4".

python -m deploy.samples --seed 0 --out runs/samples-4.npz
"""

from __future__ import annotations

import argparse
from pathlib import Path

from sim import samples as sample_set
from step.config import SirlConfig


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m deploy.samples", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/samples-4.npz")
    ap.add_argument("--runs", type=int, default=75)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--every", type=int, default=4)
    ap.add_argument("--config", help="JSON file overriding step.config.SirlConfig (as for deploy.train)")
    args = ap.parse_args(argv)
    cfg = SirlConfig.load(args.config)
    samples = sample_set.generate(args.seed, cfg, runs=args.runs, steps=args.steps, every=args.every)
    sample_set.save(samples, args.out, args.seed)
    print(
        f"wrote {args.out}: {len(samples)} samples of {samples.pos.shape[1]} agents, "
        f"{Path(args.out).stat().st_size / 1e6:.1f} MB"
    )


if __name__ == "__main__":
    main()
