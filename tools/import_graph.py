"""Print which top-level package imports which (grimp, the graph import-linter checks), each
arrow with the layer numbers of its ends, so an upward arrow stands out.

  .venv/bin/python tools/import_graph.py
"""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

import grimp

ROOT = Path(__file__).resolve().parents[1]


def layers() -> dict[str, int]:
    """Package -> layer number (1 = bottom) from the layers contract in pyproject.toml."""
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    (contract,) = [c for c in config["contracts"] if c["type"] == "layers"]
    top_down = contract["layers"]
    return {name.strip(): len(top_down) - i for i, layer in enumerate(top_down) for name in layer.split("|")}


def main() -> int:
    sys.path.insert(0, str(ROOT))
    level = layers()
    graph = grimp.build_graph(*level)
    upward = 0
    for importer in sorted(level, key=lambda p: (level[p], p)):
        for imported in sorted(level, key=lambda p: (level[p], p)):
            if importer != imported and graph.direct_import_exists(
                importer=importer, imported=imported, as_packages=True
            ):
                up = level[imported] >= level[importer]
                upward += up
                print(f"{importer} ({level[importer]}) -> {imported} ({level[imported]}){'  UPWARD' if up else ''}")
    print(f"{upward} arrows upward or sideways")
    return 1 if upward else 0


if __name__ == "__main__":
    sys.exit(main())
