"""PNG figures from evaluation reports (the JSON of deploy.evaluate): SI over steps, one
figure per shape with a line per method (mean over runs, min-max band), and each report's
final formation for its first run (target cells shaded, agents on / off target coloured).
Reports with changes of target (`deploy.evaluate --then`, docs/retarget.md) get, in their
place, SI across the changes (a line per method, the changes marked) and each report's
formation before and after them (its final one included); `--gif` adds an animation of the
first run re-forming.

  python -m deploy.plots out/dc4.json out/cs4.json --out out/plots
  python -m deploy.plots out/sirl_4to1.json out/dc_4to1.json --out out/plots --gif
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only: no display, and the same output everywhere
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator  # noqa: E402

from step.rng import SEED_MAX  # noqa: E402
from transport import cli  # noqa: E402

DPI = 100
ON, OFF = "#2ca02c", "#d62728"

Cell = tuple[int, int]


class Run(BaseModel):
    """What the figures read of a run of a report."""

    seed: int = Field(ge=0, le=SEED_MAX)  # the GIF re-plays it
    final_si: float
    si: list[float] = Field(min_length=1)
    final_positions: list[Cell]


class TargetChange(BaseModel):
    """What the figures read of a change of target (deploy.evaluate --then)."""

    step: int = Field(ge=1)
    shape: str
    cells: int
    target: list[str] = Field(min_length=1)
    reform_95: list[int | None]
    positions_before: list[list[Cell]] = Field(min_length=1)


class Report(BaseModel):
    """A report of deploy.evaluate as far as the figures read it (the rest is kept as it is),
    checked whole before the first figure, so that a wrong one is one line naming what is
    wrong rather than a crash half-way through the figures."""

    model_config = ConfigDict(extra="allow")

    method: str
    shape: str
    agents: int
    steps: int = Field(ge=1)
    target: list[str] = Field(min_length=1)
    runs: list[Run] = Field(min_length=1)
    changes: list[TargetChange] = []
    config: dict[str, Any] = {}
    checkpoint: str | None = None  # the weights of a learned method's runs (None: its bundled ones)

    @model_validator(mode="after")
    def _consistent(self) -> Report:
        """The runs' SI curves of one length, each map a rectangle, each formation on its map
        (the one before each change, the last one at the end)."""
        if len({len(run.si) for run in self.runs}) > 1:
            raise ValueError("runs: their si lists are not all of one length")
        if len(self.runs[0].si) != self.steps:
            raise ValueError(f"steps: {self.steps}, but the runs' si lists hold {len(self.runs[0].si)}")
        if any(c.step >= self.steps for c in self.changes):
            raise ValueError(f"changes: a step not within the {self.steps} steps of the runs")
        maps = [("target", self.target), *((f"changes[{k}].target", c.target) for k, c in enumerate(self.changes))]
        placed = [
            [(f"changes[{k}].positions_before[{i}]", p) for i, p in enumerate(c.positions_before)]
            for k, c in enumerate(self.changes)
        ]
        placed.append([(f"runs[{i}].final_positions", run.final_positions) for i, run in enumerate(self.runs)])
        for (name, rows), formations in zip(maps, placed):
            h, w = len(rows), len(rows[0])
            if w == 0 or any(len(row) != w for row in rows):
                raise ValueError(f"{name}: its rows are not all of one length (> 0)")
            for where, cells in formations:
                off = [cell for cell in cells if not (0 <= cell[0] < h and 0 <= cell[1] < w)]
                if off:
                    raise ValueError(f"{where}: cell {off[0]} is off the {h}x{w} grid of {name}")
        return self


def _field(loc: tuple[int | str, ...]) -> str:
    """A place in a report: ("runs", 0, "si") is runs[0].si."""
    return "".join(f"[{part}]" if isinstance(part, int) else f".{part}" for part in loc).removeprefix(".")


def _check(model: type[BaseModel], data: Any, name: str, under: tuple[str, ...] = ()) -> Any:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        line = cli.validation_line(exc, lambda loc: _field((*under, *loc)))
        raise ValueError(f"{name}: not a report of deploy.evaluate: {line}") from None


def read_report(name: str, gif: bool = False) -> dict:
    """The report in file `name`, checked whole (and, with `gif`, the config its animation
    replays) before any figure is drawn: ValueError naming the file and what is wrong."""
    try:
        data = json.loads(Path(name).read_text())
    except OSError as exc:
        raise ValueError(f"{name}: cannot read it ({exc.strerror})") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{name}: not JSON ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{name}: not a report of deploy.evaluate: its top level is not a JSON object")
    report = _check(Report, data, name)
    if gif and report.changes:
        from step.config import SirlConfig

        _check(SirlConfig, report.config, name, ("config",))
    return report.model_dump()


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


def _map(rows: list[str]) -> np.ndarray:
    return np.array([[c == "#" for c in row] for row in rows], dtype=bool)


def _schedule(report: dict) -> str:
    """`4 -> 1@200`: the report's shape and its changes of target."""
    return " -> ".join([report["shape"], *(f"{c['shape']}@{c['step']}" for c in report["changes"])])


def _retarget_si_figure(reports: list[dict], path: Path) -> Path:
    """SI across the changes of target: a line per method (mean over runs, min-max band), a
    dashed line at each change, the mean steps to re-form 95 % in the legend."""
    fig, ax = plt.subplots(figsize=(8, 5), dpi=DPI)
    for report in reports:
        si = np.array([run["si"] for run in report["runs"]], dtype=float)
        steps = np.arange(1, si.shape[1] + 1)
        reform = []
        for c in report["changes"]:
            hit = [k for k in c["reform_95"] if k is not None]
            reform.append(f"{np.mean(hit):.0f} steps ({len(hit)}/{len(si)} runs)" if hit else f"never ({len(si)} runs)")
        label = f"{report['method']}: 95 % again in {', '.join(reform)}"
        (line,) = ax.plot(steps, si.mean(axis=0), label=label)
        ax.fill_between(steps, si.min(axis=0), si.max(axis=0), color=line.get_color(), alpha=0.15, linewidth=0)
    for c in reports[0]["changes"]:
        ax.axvline(c["step"], color="k", linestyle="--", linewidth=1)
        ax.text(c["step"] + 3, 0.03, f"target {c['shape']} ({c['cells']} cells)", fontsize=9)
    first = reports[0]
    ax.set(
        xlabel="step",
        ylabel="SI",
        ylim=(0, 1.02),
        title=f"SI across a change of target: {_schedule(first)} ({first['agents']} agents)",
    )
    ax.grid(alpha=0.3)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2, fontsize=8, frameon=False)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _draw(ax, target: np.ndarray, pos: np.ndarray, title: str) -> None:
    h, w = target.shape
    on = target[pos[:, 0], pos[:, 1]]
    size = max(4.0, 1800 / max(h, w) ** 1.5)
    ax.imshow(target, cmap="Greys", vmin=0, vmax=2.5, interpolation="nearest", extent=(-0.5, w - 0.5, h - 0.5, -0.5))
    ax.scatter(pos[on, 1], pos[on, 0], s=size, c=ON, label=f"on target ({on.sum()})")
    ax.scatter(pos[~on, 1], pos[~on, 0], s=size, c=OFF, label=f"off target ({(~on).sum()})")
    ax.set(xlim=(-0.5, w - 0.5), ylim=(h - 0.5, -0.5), xticks=[], yticks=[], title=title)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.01), ncol=2, frameon=False, fontsize=8)


def _retarget_formation_figure(report: dict, path: Path) -> Path:
    """The first run's formation just before each change (on the target it had) and at the
    end (on the last target)."""
    run, changes = report["runs"][0], report["changes"]
    targets = [_map(report["target"]), *(_map(c["target"]) for c in changes)]
    panels = [
        (targets[k], c["positions_before"][0], f"step {c['step']}: before {c['shape']}") for k, c in enumerate(changes)
    ]
    panels.append((targets[-1], run["final_positions"], f"step {report['steps']}: SI {run['final_si']:.3f}"))
    h, w = targets[0].shape
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 4.2 * h / w + 0.9), dpi=DPI, squeeze=False)
    for ax, (target, pos, title) in zip(axes[0], panels):
        _draw(ax, target, np.asarray(pos, dtype=int).reshape(-1, 2), title)
    fig.suptitle(f"{report['method']}, {_schedule(report)} (seed {run['seed']})")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def retarget_gif(report: dict, path: str | Path, every: int = 2, scale: int = 8, fps: int = 12) -> Path:
    """An animation of the report's first run (re-played in-process from its method, shape,
    seed, config and changes: deterministic), every `every` steps: target cells shaded, agents
    on target green, off target red, the step and SI in the title bar."""
    from PIL import Image, ImageDraw

    from sim.methods import make_policy
    from sim.simulator import Simulator
    from step.config import SirlConfig
    from step.retarget import Change
    from step.shapes import Shape

    cfg = SirlConfig.model_validate(report["config"])
    shape = Shape(report["shape"], _map(report["target"]))
    then = [Change(c["step"], Shape(c["shape"], _map(c["target"]))) for c in report.get("changes", [])]
    sim = Simulator(shape, cfg, [report["runs"][0]["seed"]])
    policy = make_policy(report["method"], report.get("checkpoint"), cfg=cfg)
    traj = sim.run(policy, report["steps"], record=True, then=then)
    assert traj.frames is not None
    run = report["runs"][0]
    if round(float(traj.si[0, -1]), 6) != round(run["final_si"], 6):  # another checkpoint, or another tree's rules
        raise ValueError(
            f"{report['method']} re-played on seed {run['seed']} ends at SI {traj.si[0, -1]:.6f}, "
            f"not the report's {run['final_si']:.6f}: not the run it reports"
        )
    targets = [(0, shape.labeled), *((c.step, c.shape.labeled) for c in then)]
    h, w = shape.labeled.shape
    bar = 16
    frames = []
    for t in range(0, traj.frames.shape[1], every):
        target = [m for s, m in targets if s <= t][-1]  # frame t: the positions after step t - 1
        img = np.full((h, w, 3), 255, dtype=np.uint8)
        img[target] = (255, 230, 150)
        pos = traj.frames[0, t]
        on = target[pos[:, 0], pos[:, 1]]
        img[pos[on, 0], pos[on, 1]] = (30, 140, 60)
        img[pos[~on, 0], pos[~on, 1]] = (200, 40, 40)
        big = Image.new("RGB", (w * scale, h * scale + bar), "white")
        big.paste(Image.fromarray(img.repeat(scale, 0).repeat(scale, 1)), (0, bar))
        si = traj.si[0, t - 1] if t else float("nan")
        ImageDraw.Draw(big).text((3, 2), f"{report['method']} step {t} SI {si:.2f}", fill=(0, 0, 0))
        frames.append(big.convert("P", palette=Image.Palette.ADAPTIVE, colors=16))
    path = Path(path)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0, optimize=True)
    return path


def plot_reports(reports: list[dict], out_dir: str | Path, gif: bool = False) -> list[Path]:
    """Write the SI figure of every shape and the formation of every report; return the paths.
    Reports with changes of target get the figures across them instead (and, with `gif`, an
    animation of each one's first run)."""
    if not reports:
        raise ValueError("no reports to plot")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    retargeted = [r for r in reports if r.get("changes")]
    reports = [r for r in reports if not r.get("changes")]
    paths = _retarget_paths(retargeted, out, gif)
    by_shape: dict[str, list[dict]] = {}
    for report in reports:
        by_shape.setdefault(report["shape"], []).append(report)
    paths += [_si_figure(shape, group, out / f"si_{_slug(shape)}.png") for shape, group in by_shape.items()]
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


def _retarget_paths(reports: list[dict], out: Path, gif: bool) -> list[Path]:
    by_schedule: dict[str, list[dict]] = {}
    for report in reports:
        by_schedule.setdefault(_schedule(report), []).append(report)
    paths = []
    for schedule, group in by_schedule.items():
        slug = _slug(schedule.replace(" -> ", "_to_"))
        paths.append(_retarget_si_figure(group, out / f"retarget_si_{slug}.png"))
        for report in group:
            stem = f"retarget_{_slug(report['method'])}_{slug}"
            paths.append(_retarget_formation_figure(report, out / f"{stem}.png"))
            if gif:
                paths.append(retarget_gif(report, out / f"{stem}.gif"))
    return paths


def main(argv: list[str] | None = None) -> int:
    ap = cli.Parser(prog="python -m deploy.plots", description=__doc__.split("\n\n")[0])
    ap.add_argument("reports", nargs="+", help="JSON reports written by deploy.evaluate --json")
    ap.add_argument("--out", required=True, help="directory for the PNGs (made if missing)")
    ap.add_argument("--gif", action="store_true", help="also animate the first run of each report with --then changes")
    args = ap.parse_args(argv)
    try:
        reports = [read_report(name, args.gif) for name in args.reports]
    except ValueError as exc:
        cli.fail(str(exc))
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        cli.fail(f"--out {out}: a file, not a directory")
    except OSError as exc:
        cli.fail(f"--out {out}: cannot make the directory ({exc.strerror})")
    try:
        paths = plot_reports(reports, out, args.gif)
    except OSError as exc:
        cli.fail(f"--out {out}: cannot write ({exc.strerror or exc})")
    except ValueError as exc:  # the method of an animated report unknown here, say
        cli.fail(str(exc))
    for path in paths:
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
