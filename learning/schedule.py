"""What Algorithm 1 plays and when (learning.training): the sessions of every round, the
samples a round draws, when the target nets are copied and when the deployed average takes a
snapshot. No nets here, so the world and the agents of a formation swarm use it without
importing torch (docs/scaling.md, "Start-up")."""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import TYPE_CHECKING

import numpy as np

from step.config import TrainConfig
from step.sessions import Kind

if TYPE_CHECKING:
    from learning.learned import Variant

TEST_SEED = 1_000_000  # held-out starts: the sample set is drawn from seeds below this


def round_draw(seed: int, round: int, samples: int, runs: int) -> tuple[np.ndarray, np.ndarray]:
    """The samples a round plays (indices) and the run seed of each: fixed by (seed, round)."""
    draw = np.random.default_rng([seed, round])
    return draw.choice(samples, size=runs, replace=False), draw.integers(0, TEST_SEED, size=runs)


def sessions(variant: Variant, rounds: int) -> Iterator[tuple[int, Kind]]:
    """(round, kind) of every session of Algorithm 1, in order."""
    kinds = ([Kind.EVALUATION] if variant.evaluation else []) + [Kind.BEHAVIOR]
    for k in range(rounds):
        for kind in kinds:
            yield k, kind


def syncs_targets(round: int, period: int) -> bool:
    """Target nets are copied when round `round` starts (after period rounds, and so on)."""
    return round > 0 and round % period == 0


def averages_at(round: int, train: TrainConfig) -> bool:
    """A snapshot of the nets joins the deployed average when round `round` has ended: every
    average_every rounds from the share average_from of the run on."""
    return round >= math.ceil(train.average_from * train.rounds) and round % train.average_every == 0
