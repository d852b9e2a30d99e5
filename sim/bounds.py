"""Lower bounds on the work of forming a shape from a start, ignoring collisions.

Every agent must end on a distinct labeled cell (or, with more agents than cells, the
cells must all be filled), and a successful move changes Manhattan distance by one, so
  - total moves >= the optimal assignment cost (Hungarian, linear_sum_assignment);
  - steps (makespan) >= the bottleneck assignment: the least T such that agents can be
    matched to cells with every distance <= T.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import maximum_bipartite_matching


def _costs(pos: np.ndarray, labeled: np.ndarray) -> np.ndarray:
    cells = np.argwhere(labeled)
    return np.abs(pos[:, None, :] - cells[None, :, :]).sum(axis=-1)


def optimal_total_moves(pos: np.ndarray, labeled: np.ndarray) -> int:
    cost = _costs(pos, labeled)
    rows, cols = linear_sum_assignment(cost)
    return int(cost[rows, cols].sum())


def optimal_makespan(pos: np.ndarray, labeled: np.ndarray) -> int:
    cost = _costs(pos, labeled)
    need = min(cost.shape)
    levels = np.unique(cost)
    lo, hi = 0, len(levels) - 1
    while lo < hi:
        mid = (lo + hi) // 2
        match = maximum_bipartite_matching(csr_matrix(cost <= levels[mid]), perm_type="column")
        if (match >= 0).sum() >= need:
            hi = mid
        else:
            lo = mid + 1
    return int(levels[lo])


def lower_bounds(pos: np.ndarray, labeled: np.ndarray) -> dict[str, int]:
    return {"total_moves": optimal_total_moves(pos, labeled), "makespan": optimal_makespan(pos, labeled)}
