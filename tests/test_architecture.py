"""Architecture and hygiene: the layers contract (import-linter), ruff's lint and format,
mypy, each run as the venv's own tool on the configuration in pyproject.toml.

The layers, bottom to top: step, learning, sim, transport, the four services (agent,
pheromone_server, virtual_agent, world: independent of each other), harness, deploy. A
package imports only packages below it. The last test plants an upward import in a copy
of the tree and checks that the contract catches it, so a contract that checks nothing
cannot pass.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent  # the venv's scripts: lint-imports, ruff
PACKAGES = [
    "step",
    "learning",
    "sim",
    "transport",
    "agent",
    "pheromone_server",
    "virtual_agent",
    "world",
    "harness",
    "deploy",
]
CONTRACT = "layers: step < learning < sim < transport < services < harness < deploy"


def run(*cmd: str | Path, cwd: Path = ROOT, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(c) for c in cmd], cwd=cwd, capture_output=True, text=True, timeout=timeout)


def shown(proc: subprocess.CompletedProcess[str]) -> str:
    return f"`{' '.join(proc.args)}` exited {proc.returncode}\n{proc.stdout}\n{proc.stderr}"


def test_layers_contract_kept() -> None:
    proc = run(BIN / "lint-imports")
    assert proc.returncode == 0, shown(proc)
    assert f"{CONTRACT} KEPT" in proc.stdout, shown(proc)


def test_ruff_check() -> None:
    proc = run(BIN / "ruff", "check", "--no-fix", "--output-format", "concise", ".")
    assert proc.returncode == 0, shown(proc)


def test_ruff_format() -> None:
    proc = run(BIN / "ruff", "format", "--check", ".")
    assert proc.returncode == 0, shown(proc) + "\n(run `.venv/bin/ruff format .`)"


def test_mypy() -> None:
    proc = run(sys.executable, "-m", "mypy")  # the packages and options of [tool.mypy]; cache in .mypy_cache
    assert proc.returncode == 0, shown(proc)


def test_layers_contract_catches_an_upward_import(tmp_path: Path) -> None:
    """step (the bottom layer) importing deploy (the top one) breaks the contract."""
    for pkg in PACKAGES:
        shutil.copytree(
            ROOT / pkg,
            tmp_path / pkg,
            ignore=lambda d, names: [
                n for n in names if not (n.endswith(".py") or (Path(d) / n).is_dir()) or n == "__pycache__"
            ],
        )
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    rules = tmp_path / "step" / "rules.py"
    rules.write_text(rules.read_text() + "\nimport deploy.evaluate  # planted: an upward import\n")
    # lint-imports puts its working directory first on sys.path: it analyses the copy
    proc = run(BIN / "lint-imports", "--no-cache", cwd=tmp_path)
    assert proc.returncode != 0, shown(proc)
    assert f"{CONTRACT} BROKEN" in proc.stdout, shown(proc)
    assert "step.rules -> deploy.evaluate" in proc.stdout, shown(proc)


def test_a_formation_swarms_processes_never_import_torch_or_ndimage() -> None:
    """What a formation run's forkserver preloads (deploy.run_swarm.PRELOAD), so every agent,
    world and pheromone server forked from it, runs without torch: its mappings made each fork
    cost 5-6 ms and each process 0.6 MB of page tables (docs/scaling.md, "Start-up"); and
    without scipy.ndimage, which only sirl-w's agents use."""
    code = (
        "import importlib, sys; from deploy import run_swarm; "
        "[importlib.import_module(m) for m in run_swarm.PRELOAD]; "
        "print(sorted(m for m in sys.modules if m in ('torch', 'learning.nets', 'learning.training', 'scipy.ndimage')))"
    )
    proc = run(sys.executable, "-c", code)
    assert proc.returncode == 0 and proc.stdout.strip() == "[]", shown(proc)
