"""The training sample set of Algorithm 1: swarm configurations (positions and pheromone
map) recorded at many steps of formation runs of the digit "4".

Produced by the DC baseline (a hand-set policy, so the set does not depend on any net) from
random starts: `runs` runs of `steps` steps, keeping every `every`-th step from step 0,
which spans fresh random starts to well-formed swarms. Stored compactly in an .npz: cells
as uint8, pheromone as float16, and the medium and sensing config the runs used (a set made
under another config is refused: its swarms are not what this one would record). Same
seed, same file.

Command line: python -m deploy.samples --seed 0 --out runs/samples-4.npz; `ensure` makes the
set on first use (deploy.train, deploy/run_swarm.py --train).
"""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from learning.handset import DC
from sim.simulator import Simulator
from step.config import SirlConfig
from step.shapes import load_shape

FORMAT = 2


@dataclass
class Samples:
    shape: str
    pos: np.ndarray  # (S, N, 2) int64
    pheromone: np.ndarray  # (S, H, W) float64
    made_with: str = ""  # the medium and sensing config of the runs, JSON

    def __len__(self) -> int:
        return len(self.pos)


def generate(seed: int, cfg: SirlConfig, shape: str = "4", runs: int = 75, steps: int = 400, every: int = 4) -> Samples:
    sim = Simulator(load_shape(shape), cfg, np.arange(runs) + seed * 1000)
    policy, pos, pher = DC(), [], []
    for t in range(steps):
        if t % every == 0:
            pos.append(sim.pos.copy())
            pher.append(sim.pheromone.copy())
        view = sim.sense()
        sim.advance(view, *policy.decide(view), policy.neighbourhood)
    n = sim.pos.shape[1]
    return Samples(
        shape,
        np.concatenate(pos).reshape(-1, n, 2),
        np.concatenate(pher).reshape(-1, *sim.labeled.shape),
        made_with(cfg),
    )


def made_with(cfg: SirlConfig) -> str:
    return json.dumps({"medium": cfg.medium.model_dump(), "sensing": cfg.sensing.model_dump()}, sort_keys=True)


def save(samples: Samples, path: str | Path, seed: int) -> Path:
    """Write the set to exactly `path` (given a name, numpy would add .npz to one without it),
    whole or not at all (through a temporary file beside it); return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            np.savez_compressed(
                f,
                format=FORMAT,
                shape=samples.shape,
                seed=seed,
                pos=samples.pos.astype(np.uint8),
                pheromone=samples.pheromone.astype(np.float16),
                made_with=samples.made_with,
            )
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def load(path: str | Path, cfg: SirlConfig) -> Samples:
    """The sample set at `path`, refused unless it was made under cfg's medium and sensing and
    holds a round's samples (cfg.train.runs, drawn without replacement)."""
    if Path(path).is_file() and not zipfile.is_zipfile(path):
        raise ValueError(f"sample set {path}: not an .npz file (python -m deploy.samples makes one)")
    try:
        with np.load(path) as data:
            if int(data["format"]) != FORMAT:
                raise ValueError(
                    f"format {int(data['format'])}, expected {FORMAT} (remake it: python -m deploy.samples)"
                )
            samples = Samples(
                str(data["shape"]),
                data["pos"].astype(np.int64),
                data["pheromone"].astype(np.float64),
                str(data["made_with"]),
            )
    except (OSError, KeyError, ValueError) as exc:
        raise ValueError(f"sample set {path}: {exc}") from exc
    if samples.made_with != made_with(cfg):
        raise ValueError(
            f"sample set {path}: made with {samples.made_with}, this config has {made_with(cfg)} "
            "(give another --samples path, or move this one away: a missing set is made under this config)"
        )
    if len(samples) < cfg.train.runs:
        raise ValueError(
            f"sample set {path}: {len(samples)} samples; a round plays {cfg.train.runs} (train.runs), "
            "each a different one"
        )
    return samples


def ensure(path: str | Path, cfg: SirlConfig, shape: str = "4", say: Callable[[str], object] = print) -> Samples:
    """The sample set at `path`, made first (seed 0, DC runs of `shape`) if there is none
    there; refused, as by `load`, unless it was made under cfg's medium and sensing."""
    if not Path(path).exists():
        say(f"making the sample set {path} (deploy.samples, seed 0, DC runs of shape {shape}) ...")
        save(generate(0, cfg, shape), path, 0)
    return load(path, cfg)
