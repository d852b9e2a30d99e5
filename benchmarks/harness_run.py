"""The deterministic harness at full size: a distributed formation run (the four service cores
on the simulated bus, in one process) against the simulator, and federal training over the
simulated bus against the in-process trainer; wall times and equality, with the machine named.

  .venv/bin/python benchmarks/harness_run.py [--shape 4] [--method sirl] [--steps 200] [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from harness.swarm import formation, training  # noqa: E402
from learning.learned import VARIANTS  # noqa: E402
from sim import samples as sample_set  # noqa: E402
from sim.methods import make_policy  # noqa: E402
from sim.simulator import Simulator  # noqa: E402
from sim.training import Trainer  # noqa: E402
from step.config import SirlConfig  # noqa: E402
from step.shapes import load_shape  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shape", default="4")
    ap.add_argument("--method", default="sirl")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    shape = load_shape(args.shape)
    print(
        f"machine: {platform.node()} {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}"
    )
    t0 = time.perf_counter()
    rec = formation(shape, args.method, args.seed, args.steps)
    wall = time.perf_counter() - t0
    t0 = time.perf_counter()
    traj = Simulator(shape, SirlConfig(), [args.seed]).run(make_policy(args.method), args.steps, record=True)
    sim_wall = time.perf_counter() - t0
    equal = len(rec.frames) == traj.frames.shape[1] and all(
        np.array_equal(f, traj.frames[0, t]) for t, f in enumerate(rec.frames)
    )
    print(
        json.dumps(
            {
                "formation": {
                    "shape": args.shape,
                    "agents": shape.agents,
                    "method": args.method,
                    "steps": args.steps,
                    "seed": args.seed,
                    "harness_wall_s": round(wall, 2),
                    "simulator_wall_s": round(sim_wall, 2),
                    "equal_step_for_step": equal,
                    "final_si": rec.si[-1],
                    "moves": rec.moves,
                    "simulator_final_si": float(traj.si[0, -1]),
                    "simulator_moves": int(traj.moves[0]),
                }
            }
        )
    )
    cfg = SirlConfig.model_validate({"train": {"runs": 1, "t_max": 6}})
    samples = sample_set.generate(0, cfg, "4", runs=2, steps=40, every=4)
    t0 = time.perf_counter()
    swarm = training(load_shape("4"), "sirl", samples, args.rounds, 4, cfg)
    wall = time.perf_counter() - t0
    trainer = Trainer(VARIANTS["sirl"], cfg, samples, load_shape("4"), 4)
    for _ in range(args.rounds):
        trainer.play_round()
    store = swarm.bus.procs["virtual_agent"].core.ledger.store
    diff = max(float((store.va.params[k] - p.detach()).abs().max()) for k, p in trainer.brain.trainable().items())
    print(
        json.dumps(
            {
                "training": {
                    "shape": "4",
                    "agents": load_shape("4").agents,
                    "rounds": args.rounds,
                    "harness_wall_s": round(wall, 2),
                    "versions": [store.va.version, trainer.va.version],
                    "max_abs_weight_difference": diff,
                }
            }
        )
    )


if __name__ == "__main__":
    main()
