"""The small test shape the distributed, harness and wire tests share: an 18-cell "8"-like
stroke on a 10 x 10 grid (fast, with neighbours to coordinate with)."""

from __future__ import annotations

import numpy as np

from step.shapes import Shape

SMALL_TEXT = "\n".join(
    ["..........", "..####....", "..#..#....", "..#..#....", "..####....",
     ".....#....", ".....#....", "..####....", "..........", ".........."]
)  # fmt: skip
SMALL_MAP = np.array([[c == "#" for c in row] for row in SMALL_TEXT.splitlines()])
SMALL = Shape("small", SMALL_MAP)
