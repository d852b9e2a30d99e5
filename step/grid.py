"""Windows around agents on (R, H, W) grids: the one gather every rule senses through."""

from __future__ import annotations

from functools import cache

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view


@cache
def window_offsets(radius: int) -> np.ndarray:
    """(K, 2) row/col offsets of the (2r+1)^2 window, row-major (K // 2 is the centre).
    Cached and read-only: an agent process asks for it every step."""
    span = np.arange(-radius, radius + 1)
    off = np.stack(np.meshgrid(span, span, indexing="ij"), axis=-1).reshape(-1, 2)
    off.flags.writeable = False
    return off


def windows(grid: np.ndarray, pos: np.ndarray, radius: int, fill=0) -> np.ndarray:
    """Each agent's (2r+1, 2r+1) window of a (R, H, W) grid; cells off the grid read `fill`.

    pos is (R, N, 2) row/col; the result is (R, N, 2r+1, 2r+1), row-major like
    `window_offsets`. A sliding-window view indexed once per agent: the simulator's
    hottest gather.
    """
    side = 2 * radius + 1
    runs, h, w = grid.shape
    padded = np.full((runs, h + 2 * radius, w + 2 * radius), fill, dtype=grid.dtype)
    padded[:, radius : radius + h, radius : radius + w] = grid
    view = sliding_window_view(padded, (side, side), axis=(1, 2))
    return view[np.arange(grid.shape[0])[:, None], pos[..., 0], pos[..., 1]]
