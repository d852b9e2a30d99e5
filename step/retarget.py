"""A change of target while a swarm runs (docs/retarget.md): from step `step` on, the labeled
map is `shape`'s. Both backends apply it the same way: the medium restarts from the new
shape's initial map (step.medium.initial_map), the agents see the new labeled bits from that
step on, and SI counts the new shape's cells (step.rules.similarity).

One `--then` syntax everywhere: `SPEC@STEP` (`1@200`, `mnist:12@300`, `txt:PATH@50`; the
last `@` parts the step off, so `mnist:1679@2@100` is the scaled shape from step 100), several
comma-separated or in repeated options, steps increasing. The new shape must have the grid of
the one the swarm runs on.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from step.digits import natural
from step.shapes import Shape, ShapeError, load_shape


@dataclass(frozen=True)
class Change:
    step: int  # the first step decided on the new shape
    shape: Shape


def parse(spec: str, mnist_dir: str | Path | None = None) -> Change:
    """One `--then SPEC@STEP`; ShapeError with one line if it is not one."""
    shape_spec, at, step = str(spec).strip().rpartition("@")
    at_step = natural(step)
    if not at or not shape_spec or at_step is None:
        raise ShapeError(f"--then {spec!r}: expected SHAPE@STEP, e.g. 1@200")
    return Change(at_step, load_shape(shape_spec, mnist_dir))


def split(spec: str) -> list[str]:
    """The `SHAPE@STEP` items of one `--then` value: a comma ends an item only after its
    `@STEP`, so that a path may hold commas (`txt:a,b.txt@50,1@90` is two)."""
    items: list[str] = []
    part = ""
    for piece in spec.split(","):
        if not (part or piece.strip()):
            raise ShapeError(f"--then {spec!r}: an empty change (expected SHAPE@STEP[,SHAPE@STEP...])")
        part = f"{part},{piece}" if part else piece
        if re.search(r"@\s*\d+\s*$", part):
            items.append(part)
            part = ""
    return items + [part] if part else items


def fits(base: Shape, new: Shape) -> None:
    """A new target must lie on the swarm's grid: ShapeError naming both grids if not."""
    if new.labeled.shape != base.labeled.shape:
        (h, w), (bh, bw) = new.labeled.shape, base.labeled.shape
        raise ShapeError(f"shape {new.name}: a {h}x{w} grid; this swarm runs on {bh}x{bw} (shape {base.name})")


def schedule(base: Shape, specs: list[str] | None, steps: int | None = None, mnist_dir=None) -> list[Change]:
    """The changes of `--then` options, checked: each on the base grid, steps increasing,
    each within the run (below `steps`, when given) and after step 0."""
    changes = [parse(one, mnist_dir) for s in specs or [] for one in split(s)]
    last = 0
    for c in changes:
        fits(base, c.shape)
        if c.step <= last:
            raise ShapeError(f"--then {c.shape.name}@{c.step}: steps must increase, from {last + 1} on")
        if steps is not None and c.step >= steps:
            raise ShapeError(f"--then {c.shape.name}@{c.step}: the run has steps 0..{steps - 1}")
        last = c.step
    return changes


def reform(si: np.ndarray, changes: list[Change], level: float) -> list[list[int | None]]:
    """Per run (rows of si, SI after each step) and change: the steps after the change until SI
    reached `level` (1: the step of the change itself), None if not before the next change or
    the end."""
    bounds = [c.step for c in changes] + [si.shape[1]]
    out = []
    for row in si:
        per = []
        for c, end in zip(changes, bounds[1:]):
            hit = np.flatnonzero(row[c.step : end] >= level - 1e-12)
            per.append(int(hit[0]) + 1 if hit.size else None)
        out.append(per)
    return out
