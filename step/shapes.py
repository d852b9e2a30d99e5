"""Target shapes: MNIST IDX files, the shapes shipped with the project, and user images.

One `--shape` syntax everywhere:
  `4`                 a paper digit (1, 4, 2, 0, 6, 8: the t10k images of docs/design.md §6)
  `mnist:<index>`     a t10k test image: shipped, or read from `--mnist-dir DIR`
  `png:PATH`          the user's own image; a pixel is labeled when its grey level >= 128
  `txt:PATH`          a text grid, `#` labeled and `.` free, one row per line
  `SPEC@K`            any of these scaled up by the integer K (each cell a K x K block, the
                      grid K times larger each way: `mnist:1679@3`, 84 x 84, 1,071 agents)
  `SPEC+RxC`          any of these tiled R rows by C columns (`1+2x2`: four 1s on 56 x 56,
                      260 agents): a larger swarm with the same neighbourhoods as the one
                      shape, where scaling up thickens its strokes
The operators apply left to right: `4@2+2x2` tiles the scaled 4, `4+2x2@2` scales the tiling.
No grid, however made, is larger than MAX_SIDE (224) each way.
Every failure raises `ShapeError` with one line saying what and where.
"""

from __future__ import annotations

import gzip
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from step.digits import natural

THRESHOLD = 128
MAX_SCALE = 8  # `@K`: a 28 x 28 digit up to 224 x 224
MAX_TILES = 8  # `+RxC`: up to 8 copies each way
MAX_SIDE = 28 * MAX_SCALE  # rows and columns of any grid, however made (`1@8@8` would be 1,792)
# digit -> t10k index of the paper's shape (docs/design.md §6)
PAPER_SHAPES = {1: 265, 4: 1679, 2: 1381, 0: 6264, 6: 1458, 8: 7524}
PAPER_ORDER = (1, 4, 2, 0, 6, 8)
IMAGES_MAGIC = 2051
IMAGES_NAMES = ("t10k-images-idx3-ubyte.gz", "t10k-images-idx3-ubyte", "t10k-images.idx3-ubyte")


class ShapeError(ValueError):
    """A shape that cannot be used; the message says which input and why."""


@dataclass(frozen=True)
class Shape:
    name: str
    labeled: np.ndarray  # (H, W) bool

    @property
    def agents(self) -> int:
        return int(self.labeled.sum())

    @property
    def grid(self) -> tuple[int, int]:
        return self.labeled.shape


def read_idx(path: str | Path) -> np.ndarray:
    """Read an IDX file (gzip or raw) of unsigned bytes into an array of its dimensions."""
    path = Path(path)
    try:
        raw = path.read_bytes()
        if raw[:2] == b"\x1f\x8b":
            raw = gzip.decompress(raw)
    except (OSError, EOFError, gzip.BadGzipFile) as exc:
        raise ShapeError(f"{path}: cannot read IDX file ({exc})") from exc
    if len(raw) < 4 or raw[0] != 0 or raw[1] != 0 or raw[2] != 0x08:
        raise ShapeError(f"{path}: not an unsigned-byte IDX file (magic {raw[:4].hex() or 'missing'})")
    ndim = raw[3]
    header = 4 + 4 * ndim
    if ndim == 0 or len(raw) < header:
        raise ShapeError(f"{path}: truncated IDX header")
    dims = tuple(int.from_bytes(raw[4 + 4 * i : 8 + 4 * i], "big") for i in range(ndim))
    need = math.prod(dims)  # Python ints: np.prod wraps round past 2**63
    if len(raw) - header != need:
        raise ShapeError(f"{path}: IDX body holds {len(raw) - header} bytes, dims {dims} need {need}")
    return np.frombuffer(raw, dtype=np.uint8, offset=header).reshape(dims)


def binarise(image: np.ndarray) -> np.ndarray:
    return np.asarray(image) >= THRESHOLD


def read_mnist_images(directory: str | Path) -> np.ndarray:
    """The t10k images (10000, 28, 28) from a directory holding the IDX file."""
    directory = Path(directory)
    for name in IMAGES_NAMES:
        if (directory / name).is_file():
            path = directory / name
            break
    else:
        raise ShapeError(f"--mnist-dir {directory}: no {' or '.join(IMAGES_NAMES)} there")
    images = read_idx(path)
    magic = 0x0800 + images.ndim  # unsigned bytes, then the number of dimensions
    if magic != IMAGES_MAGIC:
        raise ShapeError(f"{path}: wrong IDX magic {magic} (t10k images have {IMAGES_MAGIC})")
    return images


def shipped() -> dict[str, np.ndarray]:
    """The shipped subset of t10k: `index`, `label` and binarised `labeled` (K, 28, 28)."""
    with resources.files("step").joinpath("data/shapes.npz").open("rb") as fh:
        data = np.load(fh)
        bits = np.unpackbits(data["bits"], axis=1)[:, : 28 * 28].astype(bool)
        return {"index": data["index"], "label": data["label"], "labeled": bits.reshape(-1, 28, 28)}


def _mnist(index: int, mnist_dir: str | Path | None) -> np.ndarray:
    if mnist_dir is not None:
        images = read_mnist_images(mnist_dir)
        if not 0 <= index < len(images):
            raise ShapeError(f"mnist:{index}: index out of range 0..{len(images) - 1}")
        return binarise(images[index])
    table = shipped()
    hit = np.flatnonzero(table["index"] == index)
    if hit.size == 0:
        raise ShapeError(
            f"mnist:{index} is not shipped with the project; pass --mnist-dir DIR holding the t10k IDX files"
        )
    return table["labeled"][hit[0]]


def _png(path: Path) -> np.ndarray:
    """A pixel is labeled when its grey level, times its opacity, is at least THRESHOLD of 255
    (16-bit greys scaled, not clipped; a transparent pixel is free). The size is checked from
    the header before any pixel is decoded."""
    from PIL import Image

    try:
        with Image.open(path) as img:
            if max(img.size) > MAX_SIDE:
                w, h = img.size
                raise ShapeError(f"png:{path}: a {w}x{h} image; at most {MAX_SIDE} pixels each way")
            if img.mode.startswith("I"):  # 16-bit grey (PNG's deepest)
                return np.asarray(img).astype(np.int64) * 255 >= THRESHOLD * 65535
            grey_alpha = np.asarray(img.convert("LA")).astype(np.int64)
            return grey_alpha[..., 0] * grey_alpha[..., 1] >= THRESHOLD * 255
    except ShapeError:
        raise
    except Exception as exc:  # noqa: BLE001 - PIL's decoders raise many kinds on a bad file
        raise ShapeError(f"png:{path}: cannot read image ({type(exc).__name__}: {exc})") from exc


def _text(path: Path) -> np.ndarray:
    try:
        lines = [ln.rstrip("\r\n") for ln in path.read_text().splitlines() if ln.strip()]
    except (OSError, UnicodeDecodeError) as exc:
        raise ShapeError(f"txt:{path}: cannot read text grid ({exc})") from exc
    if not lines:
        raise ShapeError(f"txt:{path}: the grid has no rows")
    width = len(lines[0])
    for row, line in enumerate(lines, 1):
        if len(line) != width:
            raise ShapeError(f"txt:{path}: row {row} has {len(line)} cells, row 1 has {width}")
        bad = set(line) - {"#", "."}
        if bad:
            raise ShapeError(f"txt:{path}: row {row} holds {sorted(bad)}; only '#' and '.' are allowed")
    return np.array([[c == "#" for c in line] for line in lines], dtype=bool)


def load_shape(spec: str, mnist_dir: str | Path | None = None) -> Shape:
    """Parse one `--shape` value (see the module docstring)."""
    spec = str(spec).strip()
    whole_path = spec.startswith(("png:", "txt:")) and Path(spec[4:]).is_file()  # a file named with @ or +
    cut = -1 if whole_path else max(spec.rfind("@"), spec.rfind("+"))  # the last operator applies last
    if cut >= 0:
        base, op, arg = spec[:cut], spec[cut], spec[cut + 1 :]
        if op == "@":
            k = natural(arg)
            if k is None or not 1 <= k <= MAX_SCALE:
                raise ShapeError(f"--shape {spec!r}: the scale after @ must be an integer from 1 to {MAX_SCALE}")
            return validate(Shape(spec, np.kron(load_shape(base, mnist_dir).labeled, np.ones((k, k), dtype=bool))))
        rows_, x, cols_ = arg.partition("x")
        rows, cols = natural(rows_), natural(cols_)
        if not (x and rows is not None and cols is not None and 1 <= rows <= MAX_TILES and 1 <= cols <= MAX_TILES):
            raise ShapeError(f"--shape {spec!r}: the tiling after + must be RxC, each from 1 to {MAX_TILES}")
        return validate(Shape(spec, np.tile(load_shape(base, mnist_dir).labeled, (rows, cols))))
    kind, _, arg = spec.partition(":")
    if not arg:
        digit = natural(spec)
        if digit not in PAPER_SHAPES:
            raise ShapeError(
                f"--shape {spec!r}: expected a paper digit {sorted(PAPER_SHAPES)}, mnist:<index>, png:PATH or txt:PATH"
            )
        labeled, name = _mnist(PAPER_SHAPES[digit], None), spec
    elif kind == "mnist":
        index = natural(arg)
        if index is None:
            raise ShapeError(f"--shape {spec!r}: the t10k index must be a non-negative integer")
        labeled, name = _mnist(index, mnist_dir), spec
    elif kind == "png":
        labeled, name = _png(Path(arg)), spec
    elif kind == "txt":
        labeled, name = _text(Path(arg)), spec
    else:
        raise ShapeError(f"--shape {spec!r}: unknown kind {kind!r} (use mnist:, png: or txt:)")
    return validate(Shape(name, labeled))


def validate(shape: Shape, agents: int | None = None) -> Shape:
    """A usable shape has a labeled cell, a grid of at most MAX_SIDE each way, and room for its
    swarm (`agents`, default one per labeled cell) plus one free cell to move into."""
    count = shape.agents if agents is None else agents
    (rows, cols), cells = shape.grid, shape.labeled.size
    if max(rows, cols) > MAX_SIDE:
        raise ShapeError(f"shape {shape.name}: a {rows}x{cols} grid; at most {MAX_SIDE} cells each way")
    if shape.agents == 0:
        raise ShapeError(f"shape {shape.name}: no labeled cell (nothing to form)")
    if count >= cells:
        swarm = f"{count} agent{'s' if count != 1 else ''}" + (" (one per labeled cell)" if agents is None else "")
        raise ShapeError(f"shape {shape.name}: {swarm} do not fit a {rows}x{cols} grid with a free cell")
    return shape
