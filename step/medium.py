"""The digital pheromone map: initial traces, deposits, diffusion, decay, sensing windows.

Pure functions over maps batched as (R, H, W), R independent runs. The pheromone server
process and the in-process simulator both call these, so the medium behaves identically.
Update of one step (after all moves of the step are resolved), in this order:
  1. every agent in the labeled area adds a1 at its cell and diffusion * a1 to each of its
     8 neighbours (traces superpose linearly);
  2. the cell of every agent outside the labeled area is multiplied by b1 (eq. 2);
  3. every occupied cell loses the fraction `decay`.
"""

from __future__ import annotations

import numpy as np

from step.config import MediumConfig

RING = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


def initial_map(labeled: np.ndarray, runs: int, cfg: MediumConfig) -> np.ndarray:
    """The target area is advertised before step 0: `initial` on every labeled cell."""
    return np.broadcast_to(labeled * cfg.initial, (runs, *labeled.shape)).astype(np.float64)


def _ring_sum(grid: np.ndarray) -> np.ndarray:
    """Sum of the 8 neighbours of every cell, zero beyond the edge, in a fixed order."""
    h, w = grid.shape[-2:]
    padded = np.pad(grid, [(0, 0)] * (grid.ndim - 2) + [(1, 1), (1, 1)])
    out = np.zeros_like(grid)
    for dr, dc in RING:
        out += padded[..., 1 + dr : 1 + dr + h, 1 + dc : 1 + dc + w]
    return out


def update(pheromone: np.ndarray, occupied: np.ndarray, labeled: np.ndarray, cfg: MediumConfig) -> np.ndarray:
    """One step of the medium; `occupied` (R, H, W) bool marks the cells agents stand on."""
    inside = (occupied & labeled).astype(np.float64)
    out = pheromone + cfg.a1 * inside + (cfg.diffusion * cfg.a1) * _ring_sum(inside)
    out[occupied & ~labeled] *= cfg.b1
    out[occupied] *= 1.0 - cfg.decay
    return out


def candidates(pheromone: np.ndarray, occupied: np.ndarray) -> np.ndarray:
    """Pheromone where a cell can be an attractor: it must be free (so never one's own cell).

    float32: sampling needs no more, and it halves the memory traffic of the hot path."""
    return np.where(occupied, 0.0, pheromone).astype(np.float32)
