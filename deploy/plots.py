"""PNG figures from evaluation reports (the JSON of deploy.evaluate): SI over steps, one
figure per shape with a line per method (mean over runs, min-max band), and each report's
final formation for its first run (target cells shaded, agents on / off target coloured).

  python -m deploy.plots out/dc4.json out/cs4.json --out out/plots
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display, and the same output everywhere
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

DPI = 100
ON, OFF = "#2ca02c", "#d62728"


def _slug(text: str) -> str:
    """A file-name-safe form of a method or shape name (shapes may be `txt:/some/path`)."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", str(text)).strip("_") or "shape"


def _si_figure(shape: str, reports: list[dict], path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=DPI)
    for report in reports:
        si = np.array([run["si"] for run in report["runs"]], dtype=float)
        steps = np.arange(1, si.shape[1] + 1)
        (line,) = ax.plot(steps, si.mean(axis=0), label=f"{report['method']} ({len(si)} runs)")
        ax.fill_between(steps, si.min(axis=0), si.max(axis=0), color=line.get_color(), alpha=0.2, linewidth=0)
    ax.set(
        xlabel="step",
        ylabel="SI",
        ylim=(0, 1.02),
        title=f"SI over steps, shape {shape} ({reports[0]['agents']} agents)",
    )
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _formation_figure(report: dict, path: Path) -> Path:
    target = np.array([[c == "#" for c in row] for row in report["target"]], dtype=bool)
    run = report["runs"][0]
    pos = np.asarray(run["final_positions"], dtype=int).reshape(-1, 2)
    on = target[pos[:, 0], pos[:, 1]]
    h, w = target.shape
    fig, ax = plt.subplots(figsize=(5, 5 * h / w + 0.6), dpi=DPI)
    ax.imshow(target, cmap="Greys", vmin=0, vmax=2.5, interpolation="nearest", extent=(-0.5, w - 0.5, h - 0.5, -0.5))
    ax.scatter(pos[on, 1], pos[on, 0], s=max(4.0, 1800 / max(h, w) ** 1.5), c=ON, label=f"on target ({on.sum()})")
    ax.scatter(
        pos[~on, 1], pos[~on, 0], s=max(4.0, 1800 / max(h, w) ** 1.5), c=OFF, label=f"off target ({(~on).sum()})"
    )
    ax.set(
        xlim=(-0.5, w - 0.5),
        ylim=(h - 0.5, -0.5),
        xticks=[],
        yticks=[],
        title=f"{report['method']} on {report['shape']}: SI {run['final_si']:.3f} after {report['steps']} steps"
        f" (seed {run['seed']})",
    )
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.01), ncol=2, frameon=False)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_reports(reports: list[dict], out_dir: str | Path) -> list[Path]:
    """Write the SI figure of every shape and the formation of every report; return the paths."""
    if not reports:
        raise ValueError("no reports to plot")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    by_shape: dict[str, list[dict]] = {}
    for report in reports:
        by_shape.setdefault(report["shape"], []).append(report)
    paths = [_si_figure(shape, group, out / f"si_{_slug(shape)}.png") for shape, group in by_shape.items()]
    used: set[str] = set()
    for report in reports:
        stem = f"formation_{_slug(report['method'])}_{_slug(report['shape'])}"
        name, k = stem, 1
        while name in used:  # two reports of one method and shape (other seeds): keep both
            k += 1
            name = f"{stem}_{k}"
        used.add(name)
        paths.append(_formation_figure(report, out / f"{name}.png"))
    return paths


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy.plots", description=__doc__.split("\n\n")[0])
    ap.add_argument("reports", nargs="+", help="JSON reports written by deploy.evaluate --json")
    ap.add_argument("--out", required=True, help="directory for the PNGs")
    args = ap.parse_args(argv)
    try:
        reports = []
        for name in args.reports:
            try:
                reports.append(json.loads(Path(name).read_text()))
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise ValueError(f"{name}: cannot read report ({exc})") from exc
        paths = plot_reports(reports, args.out)
    except (ValueError, KeyError, TypeError, IndexError) as exc:
        print(f"error: {exc if not isinstance(exc, KeyError) else f'report lacks key {exc}'}", file=sys.stderr)
        return 2
    for path in paths:
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
