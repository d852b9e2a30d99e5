"""Counter-based random numbers: a draw depends on (run seed, agent id, step, stream) only.

Both backends need the same draws whatever order agents are processed or messages arrive
in, and a separate agent process must reproduce its own draws alone. A stateless hash
(SplitMix64's finaliser) gives that, vectorised, with no generator objects per agent.
"""

from __future__ import annotations

import numpy as np

# Streams separate independent uses of randomness at the same (seed, agent, step).
ATTRACTOR = 1
ACTION = 2
START = 3
CENTRAL = 4

# A run seed fits 32 bits, so that the seeds derived from it (run i: seed + i; a sample set's
# runs: seed * 1000 + i) stay well inside the 64-bit integers the draws are made with.
SEED_MAX = 2**32 - 1

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def _mix(x: np.ndarray) -> np.ndarray:
    x = x ^ (x >> np.uint64(30))
    x = x * _M1
    x = x ^ (x >> np.uint64(27))
    x = x * _M2
    return x ^ (x >> np.uint64(31))


_MASK = (1 << 64) - 1


def _mix_one(x: int) -> int:
    """_mix of one 64-bit value in Python ints (modulo 2**64, as uint64 arithmetic)."""
    x ^= x >> 30
    x = (x * 0xBF58476D1CE4E5B9) & _MASK
    x ^= x >> 27
    x = (x * 0x94D049BB133111EB) & _MASK
    return x ^ (x >> 31)


def uniform(seed, agent, step, stream: int) -> np.ndarray:
    """Uniform floats in [0, 1), broadcast over the shapes of seed, agent and step. One draw
    (an agent process: R = N = 1) takes the same arithmetic in Python ints, bit for bit, at a
    fraction of the cost of numpy's calls on 1-element arrays."""
    seed, agent, step = np.asarray(seed), np.asarray(agent), np.asarray(step)
    if seed.size == agent.size == step.size == 1:
        g = 0x9E3779B97F4A7C15
        one = _mix_one((int(seed.flat[0]) + g * stream) & _MASK)
        one = _mix_one(one ^ ((int(agent.flat[0]) + g) & _MASK))
        one = _mix_one(one ^ ((int(step.flat[0]) * g) & _MASK))
        shape = np.broadcast_shapes(seed.shape, agent.shape, step.shape)
        return np.full(shape, (one >> 11) * (1.0 / (1 << 53)))
    with np.errstate(over="ignore"):
        h = _mix(np.asarray(seed, dtype=np.uint64) + _GOLDEN * np.uint64(stream))
        h = _mix(h ^ (np.asarray(agent, dtype=np.uint64) + _GOLDEN))
        h = _mix(h ^ (np.asarray(step, dtype=np.uint64) * _GOLDEN))
    return (h >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


def per_agent(seeds, ids, step, stream: int) -> np.ndarray:
    """(R, N) draws of `stream` at `step`: run seeds (R,) by agent ids (N,), one per agent of
    every run (what each agent draws for itself from (its run's seed, its id, step))."""
    return uniform(np.asarray(seeds)[:, None], np.asarray(ids)[None, :], step, stream)
