"""Attractor selection (eq. 1): pick a pheromone cell in the sensing window with
probability C_ij = D(d_ij) eps_j / sum_k D(d_ik) eps_k, D(d) = a2 exp(-(d - b2)^2 / (2 c1^2)).

d is the Euclidean distance in cells divided by the sensing radius. Candidates hold
pheromone and are free; the agent's own cell is never one. Where every weight of a window
underflows (a tiny c1), that window is redone in the log domain shifted by its maximum.
"""

from __future__ import annotations

from functools import cache

import numpy as np

from step.config import SensingConfig
from step.grid import window_offsets

NONE = -1


@cache
def log_kernel(cfg: SensingConfig) -> np.ndarray:
    """log D(d) for every offset of the window: constant, since d depends on the offset only
    (cached, read-only)."""
    off = window_offsets(cfg.radius)
    d = np.hypot(off[:, 0], off[:, 1]) / cfg.radius
    out = np.log(cfg.a2) - (d - cfg.b2) ** 2 / (2 * cfg.c1**2)
    out.flags.writeable = False
    return out


@cache
def _kernel(cfg: SensingConfig, dtype: np.dtype) -> np.ndarray:
    side = 2 * cfg.radius + 1
    out = np.exp(log_kernel(cfg)).astype(dtype).reshape(side, side)
    out.flags.writeable = False
    return out


def choose(window: np.ndarray, u: np.ndarray, cfg: SensingConfig) -> np.ndarray:
    """Flat index (row * side + col) of each agent's attractor in its window, or NONE.

    window: (..., side, side) pheromone of candidate cells (0 where a cell cannot be
    chosen, see step.medium.candidates); u: (...) uniforms in [0, 1) from
    step.rng. Inverse-CDF sampling in two levels (window row, then cell in the row) draws
    from the same distribution as one cumulative sum over all cells, at a fraction of its
    cost.
    """
    side = window.shape[-1]
    kernel = _kernel(cfg, window.dtype)
    row_w = np.einsum("...ij,ij->...i", window, kernel)  # unplanned: a plan costs more than one row
    row_cum = np.cumsum(row_w, axis=-1)
    total = row_cum[..., -1]
    x = (u * total).astype(window.dtype)
    row = _last_positive_clip(_count_below(row_cum, x), row_w)
    cells = _pick(window, row) * kernel[row]
    before = np.where(row > 0, _pick(row_cum, np.maximum(row - 1, 0)), 0)
    col = _last_positive_clip(_count_below(np.cumsum(cells, axis=-1), x - before), cells)
    pick = row * side + col
    valid = total > 0
    empty = ~valid
    if empty.any():  # no weight: either no candidate, or every D(d) eps underflowed (tiny c1)
        flat = window.reshape(*window.shape[:-2], side * side)
        underflow = flat[empty].max(axis=-1) > 0
        if underflow.any():
            where = tuple(ix[underflow] for ix in np.nonzero(empty))
            pick[where] = _choose_log(flat[where], u[where], cfg)
            valid[where] = True
    return np.where(valid, pick, NONE)


def _pick(a: np.ndarray, index: np.ndarray) -> np.ndarray:
    """a[..., index, ...]: entry `index[p]` of the axis after the leading ones, at each
    leading position p (a's shape is index's, then that axis, then the rest). One fancy index
    over the flattened positions: np.take_along_axis builds its index arrays in Python."""
    flat = a.reshape(index.size, *a.shape[index.ndim :])
    return flat[np.arange(index.size), index.ravel()].reshape(*index.shape, *a.shape[index.ndim + 1 :])


def _count_below(cum: np.ndarray, x: np.ndarray) -> np.ndarray:
    """How many entries of each row of `cum` are <= x: the inverse-CDF index. `<=`, not `<`,
    so that x = 0 (u = 0) skips leading zero weights instead of picking a non-candidate."""
    below = (cum <= x[..., None]).view(np.uint8)
    return (below @ np.ones(cum.shape[-1], dtype=np.int64)).astype(np.int64)


def _last_positive_clip(index: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Keep a rounding error from landing past the last positive weight of a row."""
    last = weights.shape[-1] - 1 - np.argmax(weights[..., ::-1] > 0, axis=-1)
    return np.minimum(index, last)


def _choose_log(window: np.ndarray, u: np.ndarray, cfg: SensingConfig) -> np.ndarray:
    with np.errstate(divide="ignore"):
        logw = np.log(window) + log_kernel(cfg)
    w = np.exp(logw - logw.max(axis=-1, keepdims=True))
    cum = np.cumsum(w, axis=-1)
    return np.minimum((cum <= (u * cum[..., -1])[..., None]).sum(axis=-1), window.shape[-1] - 1)


def probabilities(window: np.ndarray, cfg: SensingConfig) -> np.ndarray:
    """C_ij of eq. 1 for one candidate window (side, side), flattened, for inspection and tests."""
    w = window.reshape(-1) * np.exp(log_kernel(cfg))
    return w / w.sum() if w.sum() > 0 else w
