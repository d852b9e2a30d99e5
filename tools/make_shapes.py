"""Regenerate step/data/shapes.npz from the MNIST t10k IDX files (run once, output is shipped).

Keeps the six paper images and the first 15 test images of every digit class, binarised
with >= 128 and bit-packed. Usage: python tools/make_shapes.py DIR_WITH_T10K_FILES
"""

import sys
from pathlib import Path

import numpy as np

from step.shapes import PAPER_SHAPES, binarise, read_idx, read_mnist_images

PER_CLASS = 15


def main(directory: str) -> None:
    images = read_mnist_images(directory)
    labels = read_idx(Path(directory) / "t10k-labels-idx1-ubyte.gz")
    keep = set(PAPER_SHAPES.values())
    for digit in range(10):
        keep.update(np.flatnonzero(labels == digit)[:PER_CLASS].tolist())
    index = np.array(sorted(keep), dtype=np.int32)
    bits = np.packbits(binarise(images[index]).reshape(len(index), -1), axis=1)
    out = Path(__file__).resolve().parent.parent / "world" / "data" / "shapes.npz"
    np.savez_compressed(out, index=index, label=labels[index].astype(np.uint8), bits=bits)
    print(f"wrote {out}: {len(index)} shapes, {out.stat().st_size} bytes")


if __name__ == "__main__":
    main(sys.argv[1])
