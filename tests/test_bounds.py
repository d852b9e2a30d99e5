"""Lower bounds (world/bounds.py) on cases small enough to solve by hand, a brute-force
cross-check, and that real runs never beat them."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import maximum_bipartite_matching

from deploy.evaluate import evaluate
from sim.bounds import lower_bounds, optimal_makespan, optimal_total_moves
from step.config import SirlConfig
from step.shapes import Shape


def _labeled(cells, shape=(4, 5)) -> np.ndarray:
    g = np.zeros(shape, dtype=bool)
    for r, c in cells:
        g[r, c] = True
    return g


def test_one_agent() -> None:
    assert lower_bounds(np.array([[2, 3]]), _labeled([(0, 0)])) == {"total_moves": 5, "makespan": 5}


def test_already_formed() -> None:
    assert lower_bounds(np.array([[1, 1], [0, 4]]), _labeled([(0, 4), (1, 1)])) == {"total_moves": 0, "makespan": 0}


def test_total_and_makespan_from_different_assignments() -> None:
    """Agents (0,0), (0,3); cells (0,0), (2,1). Keeping agent 0 in place costs 0 + 4 = 4
    moves but takes 4 steps; swapping costs 3 + 3 = 6 moves in 3 steps. The bounds are 4
    moves and 3 steps: each the best of its own kind."""
    pos = np.array([[0, 0], [0, 3]])
    labeled = _labeled([(0, 0), (2, 1)])
    assert optimal_total_moves(pos, labeled) == 4
    assert optimal_makespan(pos, labeled) == 3


def test_a_line() -> None:
    # cells at columns 1..3 of row 0, agents at columns 0, 4 and (3, 2): 1 + 1 + 3 moves
    pos = np.array([[0, 0], [0, 4], [3, 2]])
    labeled = _labeled([(0, 1), (0, 2), (0, 3)])
    assert lower_bounds(pos, labeled) == {"total_moves": 5, "makespan": 3}


def test_more_agents_than_cells() -> None:
    pos = np.array([[3, 4], [0, 1], [2, 2]])
    assert lower_bounds(pos, _labeled([(0, 0)])) == {"total_moves": 1, "makespan": 1}


@pytest.mark.parametrize("seed", range(12))
def test_brute_force(seed: int) -> None:
    """Every plan of n cells filled by n of m >= n agents, against the two bounds."""
    gen = np.random.default_rng(seed)
    n = int(gen.integers(1, 6))
    m = n + int(gen.integers(0, 3)) if seed % 2 else n
    labeled = np.zeros(20, bool)
    labeled[gen.permutation(20)[:n]] = True
    labeled = labeled.reshape(4, 5)
    pos = np.stack(np.unravel_index(gen.permutation(20)[:m], (4, 5)), axis=-1)
    cost = np.abs(pos[:, None] - np.argwhere(labeled)[None]).sum(-1)
    plans = [cost[list(p), np.arange(n)] for p in itertools.permutations(range(m), n)]
    assert optimal_total_moves(pos, labeled) == min(int(p.sum()) for p in plans)
    assert optimal_makespan(pos, labeled) == min(int(p.max()) for p in plans)


def test_makespan_against_a_matching_on_larger_cases() -> None:
    """The 0/1-assignment search agrees with a level-by-level maximum matching."""
    gen = np.random.default_rng(0)
    for _ in range(20):
        labeled = gen.random((12, 12)) < 0.3
        m = int(gen.integers(1, 60))
        pos = np.stack(np.unravel_index(gen.permutation(144)[:m], (12, 12)), axis=-1)
        cost = np.abs(pos[:, None] - np.argwhere(labeled)[None]).sum(-1)
        need = min(cost.shape)
        fits = [t for t in np.unique(cost) if (maximum_bipartite_matching(csr_matrix(cost <= t)) >= 0).sum() >= need]
        assert optimal_makespan(pos, labeled) == fits[0]


def test_runs_never_beat_the_bounds() -> None:
    shape = Shape("small", _labeled([(1, 1), (1, 2), (2, 1), (2, 2), (3, 3)], (6, 6)))
    for method in ("oracle", "dc"):
        report = evaluate(method, shape, 4, 40, 0, SirlConfig())
        for run in report["runs"]:
            assert run["total_moves"] >= run["lower_bound"]["total_moves"]
            if run["steps_to_99"] is not None:
                assert run["steps_to_99"] >= run["lower_bound"]["makespan"]
