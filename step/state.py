"""The 7-number local state shared by the Evaluation and Behavior modules.

[occupied Up, Right, Down, Left, attractor d_row / scale, attractor d_col / scale, labeled]
With no attractor in range the relative position is (0, 0). The scale is net.offset_scale
(3 cells): an adjacent attractor is 0.33 away from (0, 0) and one two cells off 0.67, a
difference the nets learn quickly; divided by the sensing radius (12) it was 0.08. The -O
variants of the paper replace the attractor by the agent's own coordinates, scaled to [0, 1].
"""

from __future__ import annotations

import numpy as np

SIZE = 7
ATTRACTOR = slice(4, 6)


def local_state(nbrs: np.ndarray, rel: np.ndarray, labeled: np.ndarray, scale: float) -> np.ndarray:
    """nbrs (..., 4) bool, rel (..., 2) cells to the attractor, labeled (...) bool -> (..., 7)."""
    return np.concatenate([nbrs, rel / scale, labeled[..., None]], axis=-1).astype(np.float32)


def own_coordinates(state: np.ndarray, pos: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """The -O input: the attractor replaced by the agent's own (row, col) / (H - 1, W - 1)."""
    out = state.copy()
    out[..., ATTRACTOR] = pos / (np.asarray(grid) - 1)
    return out
