"""deploy/plots.py: the PNGs exist, are valid images of sensible size and carry content,
from the API, its CLI and deploy.evaluate --plot."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from deploy.evaluate import evaluate
from deploy.plots import plot_reports
from step.config import SirlConfig
from step.shapes import load_shape

ROOT = Path(__file__).resolve().parents[1]


def _check_png(path: Path) -> np.ndarray:
    assert path.is_file() and path.suffix == ".png"
    with Image.open(path) as img:
        img.verify()
    with Image.open(path) as img:
        assert img.format == "PNG"
        w, h = img.size
        assert 300 <= w <= 2000 and 300 <= h <= 2000, img.size
        pixels = np.asarray(img.convert("RGB"))
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 10, "an empty canvas"
    return pixels


@pytest.fixture(scope="module")
def reports() -> list[dict]:
    shape = load_shape("1")
    cfg = SirlConfig()
    return [evaluate(m, shape, 2, 60, 0, cfg) for m in ("dc", "oracle")] + [evaluate("dc", shape, 1, 10, 9, cfg)]


def test_plot_reports(tmp_path: Path, reports: list[dict]) -> None:
    paths = plot_reports(reports, tmp_path / "png")
    names = [p.name for p in paths]
    assert names == ["si_1.png", "formation_dc_1.png", "formation_oracle_1.png", "formation_dc_1_2.png"]
    for path in paths:
        _check_png(path)


def test_formation_colours(tmp_path: Path, reports: list[dict]) -> None:
    """The Oracle run is fully formed: agents on target (green), none off (red)."""
    oracle = reports[1]
    assert oracle["runs"][0]["final_si"] == 1.0
    pixels = _check_png(plot_reports([oracle], tmp_path)[1]).astype(int)
    green = (pixels[..., 1] > 100) & (pixels[..., 0] < 80) & (pixels[..., 2] < 80)
    red = (pixels[..., 0] > 180) & (pixels[..., 1] < 80) & (pixels[..., 2] < 80)
    assert green.sum() > 200
    assert red.sum() < green.sum() / 4  # only the legend's marker


def test_txt_shape_names_are_safe(tmp_path: Path) -> None:
    path = tmp_path / "my shape.txt"
    path.write_text("......\n.##...\n.##...\n......\n")
    report = evaluate("dc", load_shape(f"txt:{path}"), 2, 12, 0, SirlConfig())
    paths = plot_reports([report], tmp_path / "out")
    assert all(p.parent == tmp_path / "out" for p in paths) and len(paths) == 2
    for p in paths:
        _check_png(p)


def test_no_reports(tmp_path: Path) -> None:
    with pytest.raises(ValueError):
        plot_reports([], tmp_path)


def test_cli(tmp_path: Path, reports: list[dict]) -> None:
    files = []
    for i, report in enumerate(reports[:2]):
        files.append(tmp_path / f"r{i}.json")
        files[-1].write_text(json.dumps(report))
    proc = subprocess.run(
        [sys.executable, "-m", "deploy.plots", *map(str, files), "--out", str(tmp_path / "o")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    written = [Path(line.removeprefix("wrote ")) for line in proc.stdout.splitlines()]
    assert len(written) == 3
    for p in written:
        _check_png(p)
    (tmp_path / "bad.json").write_text("{")
    proc = subprocess.run(
        [sys.executable, "-m", "deploy.plots", str(tmp_path / "bad.json"), "--out", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert proc.stderr.startswith(f"error: {tmp_path / 'bad.json'}: not JSON (Expecting"), proc.stderr


def test_evaluate_plot_flag(tmp_path: Path) -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "deploy.evaluate",
            "--method",
            "oracle",
            "--shape",
            "1",
            "--runs",
            "1",
            "--steps",
            "20",
            "--plot",
            str(tmp_path / "p"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in (tmp_path / "p").iterdir()) == ["formation_oracle_1.png", "si_1.png"]
    for p in (tmp_path / "p").iterdir():
        _check_png(p)


def test_the_gif_replays_the_run_with_the_report_s_own_checkpoint(tmp_path: Path) -> None:
    """The GIF re-plays a report's first run: with the checkpoint the report names, not the
    method's bundled one (it drew another run than the report's, under its title); a re-play
    that does not end where the report's run did is refused."""
    import torch

    from deploy.plots import retarget_gif
    from sim import methods
    from step.retarget import Change

    def noisy(x, g):
        if isinstance(x, dict):
            return {k: noisy(v, g) for k, v in x.items()}
        if isinstance(x, torch.Tensor) and x.is_floating_point():
            return x + 0.5 * torch.randn(x.shape, generator=g, dtype=x.dtype)
        return x

    other = tmp_path / "other.pt"
    torch.save(
        noisy(torch.load(methods.get("sirl").checkpoint, weights_only=True), torch.Generator().manual_seed(0)), other
    )
    then = [Change(20, load_shape("1"))]
    report = json.loads(json.dumps(evaluate("sirl", load_shape("4"), 1, 40, 5, SirlConfig(), other, then)))
    assert report["checkpoint"] == str(other)
    with Image.open(retarget_gif(report, tmp_path / "own.gif")) as gif:
        assert gif.n_frames > 10
    bundled = evaluate("sirl", load_shape("4"), 1, 40, 5, SirlConfig(), None, then)["runs"][0]["final_si"]
    assert bundled != report["runs"][0]["final_si"]  # the checkpoint makes another run
    with pytest.raises(ValueError, match="not the run it reports"):
        retarget_gif({**report, "checkpoint": None}, tmp_path / "bundled.gif")
