"""The pheromone map against a 5x5 step worked out by hand (pheromone_server/medium.py):
deposit a1 at the cell and diffusion * a1 on the 8 neighbours, then b1 at the cells of
agents outside the labeled area, then decay at every occupied cell."""

from __future__ import annotations

import numpy as np
import pytest

from step import medium
from step.config import MediumConfig

# a1, b1, diffusion and decay chosen so that every term is visible and exact in binary
CFG = MediumConfig(a1=2.0, b1=0.5, diffusion=0.25, decay=0.1, initial=1.0)


def _grid(cells, shape=(5, 5)) -> np.ndarray:
    g = np.zeros(shape, dtype=bool)
    for r, c in cells:
        g[r, c] = True
    return g


def test_update_by_hand() -> None:
    labeled = _grid([(1, 1), (1, 2), (2, 2), (4, 0)])
    # A (1,1) and B (1,2) inside and side by side; C (2,3) outside; D (4,0) inside, a corner
    occupied = _grid([(1, 1), (1, 2), (2, 3), (4, 0)])
    before = np.zeros((5, 5))
    before[0, 4] = 3.0  # free, far: untouched
    before[2, 2] = 1.0  # free labeled cell: gets diffusion from A and B, no decay
    before[2, 3] = 1.5  # C's cell
    # 1. deposits: A and B add 2 at their cells and 0.5 on their rings; D adds 2 and 0.5
    #    on the 3 ring cells inside the grid. Sums: (0,1) (0,2) (2,1) get 0.5 from both.
    # 2. C's cell: (1.5 + 0.5 from B) * b1 = 1.0.   3. decay 0.9 on A, B, C, D.
    expected = np.array(
        [
            [0.5, 1.0, 1.0, 0.5, 3.0],
            [0.5, (2 + 0.5) * 0.9, (2 + 0.5) * 0.9, 0.5, 0.0],
            [0.5, 1.0, 1.0 + 0.5 + 0.5, 1.0 * 0.9, 0.0],
            [0.5, 0.5, 0.0, 0.0, 0.0],
            [2 * 0.9, 0.5, 0.0, 0.0, 0.0],
        ]
    )
    got = medium.update(before[None], occupied[None], labeled, CFG)
    np.testing.assert_allclose(got[0], expected, rtol=0, atol=1e-12)
    assert before[2, 3] == 1.5, "update must not write into its input"


def test_order_deposit_before_b1_before_decay() -> None:
    """An outside agent next to an inside one: the neighbour's deposit is multiplied by b1
    and decayed, which would not happen if deposits came last."""
    labeled = _grid([(0, 0)], (1, 2))
    occupied = _grid([(0, 0), (0, 1)], (1, 2))
    got = medium.update(np.array([[[4.0, 4.0]]]), occupied[None], labeled, CFG)[0, 0]
    assert got[0] == pytest.approx((4 + 2) * 0.9)
    assert got[1] == pytest.approx((4 + 0.5) * 0.5 * 0.9)  # not 4 * 0.5 * 0.9 + 0.5


def test_runs_are_independent() -> None:
    labeled = _grid([(2, 2)])
    occ = np.zeros((2, 5, 5), dtype=bool)
    occ[0, 2, 2] = True
    got = medium.update(np.zeros((2, 5, 5)), occ, labeled, CFG)
    assert got[0, 2, 2] == pytest.approx(2 * 0.9) and got[0, 1, 1] == pytest.approx(0.5)
    assert not got[1].any()


def test_initial_map_and_candidates() -> None:
    labeled = _grid([(0, 0), (3, 4)])
    ph = medium.initial_map(labeled, 3, MediumConfig(initial=2.5))
    assert ph.shape == (3, 5, 5) and ph.dtype == np.float64
    assert ph.sum() == pytest.approx(3 * 2 * 2.5)
    ph[0, 0, 0] = 9.0  # writable and not shared between runs
    assert ph[1, 0, 0] == 2.5
    occupied = np.zeros((3, 5, 5), dtype=bool)
    occupied[:, 3, 4] = True
    cand = medium.candidates(ph, occupied)
    assert cand.dtype == np.float32
    assert (cand[:, 3, 4] == 0).all() and cand[1, 0, 0] == 2.5


def test_ring_sum_edges() -> None:
    grid = np.ones((1, 3, 3))
    np.testing.assert_array_equal(medium._ring_sum(grid)[0], [[3, 5, 3], [5, 8, 5], [3, 5, 3]])
