"""Files and folders that are not what a command line expects (a file where a directory should
be, a directory where a file should be, a directory with nothing in it, a JSON that is not a
report): each refused with one line `error: ...` naming it, exit code 2, no traceback, and
nothing written. Real processes, as a user runs them (tests/test_cli.py's rules).
"""

from __future__ import annotations

import json
import subprocess
import uuid
from pathlib import Path

import pytest
import torch
from test_cli import ENV, run_side_by_side
from test_distributed import PY, ROOT

from deploy.evaluate import evaluate
from sim import methods
from sim import samples as sample_set
from step.config import SirlConfig, TrainConfig
from step.shapes import load_shape
from transport.credentials import Credentials

CRED = ["-m", "deploy.credentials", "--swarm", "fe"]
PLOTS = ["-m", "deploy.plots"]
SAMPLES = ["-m", "deploy.samples", "--runs", "1", "--steps", "2", "--every", "1"]
EVALUATE = ["-m", "deploy.evaluate", "--method", "dc", "--shape", "1", "--runs", "1", "--steps", "3"]
NOT_A_REPORT = "error: {tmp}/{name}.json: not a report of deploy.evaluate: "

# name -> (argv after `python`, the one line on stderr, whole or its start (ending in ...));
# {tmp}: the scratch folder `scratch` makes
REFUSED = {
    "export into the credentials": (
        CRED + ["--dir", "{tmp}/creds", "export", "--to", "{tmp}/creds/", "world"],
        "error: credentials: export to {tmp}/creds: that is the credentials directory itself",
    ),
    "export with none": (
        CRED + ["--dir", "{tmp}/empty", "export", "--to", "{tmp}/out", "world"],
        "error: credentials: {tmp}/empty/ca.crt: missing",
    ),
    "export to a file": (
        CRED + ["--dir", "{tmp}/creds", "export", "--to", "{tmp}/file.txt", "world"],
        "error: credentials: {tmp}/file.txt: not a directory",
    ),
    "make in a file": (
        CRED + ["--dir", "{tmp}/file.txt", "make"],
        "error: credentials: {tmp}/file.txt: not a directory",
    ),
    "issue a router name no client can dial": (  # it was written into the router's certificate
        CRED + ["--dir", "{tmp}/creds", "issue", "router", "--san", "not_a*name"],
        "error: argument --san: 'not_a*name' is neither an IP address nor a host name",
    ),
    "show none": (
        CRED + ["--dir", "{tmp}/empty", "show"],
        "error: credentials: {tmp}/empty: no certificates there (*.crt)",
    ),
    "run_swarm credentials in a file": (
        ["deploy/run_swarm.py", "--quiet", "--method", "dc", "--shape", "1", "--steps", "2"]
        + ["--swarm", f"fe{uuid.uuid4().hex[:8]}", "--credentials", "{tmp}/file.txt"],
        "error: credentials: {tmp}/file.txt: not a directory",
    ),
    "samples into a directory": (
        SAMPLES + ["--out", "{tmp}/empty"],
        "error: --out {tmp}/empty: names a directory, not a file",
    ),
    "samples under a file": (
        SAMPLES + ["--out", "{tmp}/file.txt/s.npz"],
        "error: --out {tmp}/file.txt/s.npz: {tmp}/file.txt is a file, not a directory",
    ),
    "plots a list": (
        PLOTS + ["{tmp}/list.json", "--out", "{tmp}/png"],
        NOT_A_REPORT.format(tmp="{tmp}", name="list") + "its top level is not a JSON object",
    ),
    "plots no runs": (
        PLOTS + ["{tmp}/report.json", "{tmp}/noruns.json", "--out", "{tmp}/png"],
        NOT_A_REPORT.format(tmp="{tmp}", name="noruns") + "runs: List should have at least 1 item ...",
    ),
    "plots off the grid": (
        PLOTS + ["{tmp}/offgrid.json", "--out", "{tmp}/png"],
        NOT_A_REPORT.format(tmp="{tmp}", name="offgrid")
        + "runs[0].final_positions: cell (28, 3) is off the 28x28 grid of target",
    ),
    "plots into a file": (
        PLOTS + ["{tmp}/report.json", "--out", "{tmp}/file.txt"],
        "error: --out {tmp}/file.txt: a file, not a directory",
    ),
    "evaluate into a directory": (  # before the runs: no table on stdout
        EVALUATE + ["--json", "{tmp}/empty"],
        "error: --json {tmp}/empty: names a directory, not a file",
    ),
    "evaluate a config nested too deep": (
        EVALUATE + ["--config", "{tmp}/deep.json"],
        "error: config {tmp}/deep.json: nested too deep to be a config",
    ),
    "evaluate a checkpoint whose method is a list": (
        ["-m", "deploy.evaluate", "--method", "sirl", "--shape", "1", "--runs", "1", "--steps", "3"]
        + ["--checkpoint", "{tmp}/listmethod.pt"],
        "error: checkpoint {tmp}/listmethod.pt: unknown method ['sirl']",
    ),
    "evaluate a checkpoint of a training that diverged": (  # it ran, at SI 0.059
        ["-m", "deploy.evaluate", "--method", "sirl", "--shape", "1", "--runs", "1", "--steps", "3"]
        + ["--checkpoint", "{tmp}/nan.pt"],
        "error: checkpoint {tmp}/nan.pt: v_e.2.bias is not finite (a training that diverged)",
    ),
    "evaluate an empty checkpoint path": (
        [
            "-m",
            "deploy.evaluate",
            "--method",
            "sirl",
            "--shape",
            "1",
            "--runs",
            "1",
            "--steps",
            "3",
            "--checkpoint",
            "",
        ],
        "error: --method sirl: --checkpoint is an empty path",
    ),
    "train into a file": (
        ["-m", "deploy.train", "--method", "sirl", "--rounds", "1", "--out", "{tmp}/file.txt"],
        "error: --out {tmp}/file.txt: File exists (a directory for log.jsonl and checkpoint.pt)",
    ),
    "train over a trained run": (  # as run_swarm.py --train: it overwrote checkpoint.pt and log.jsonl
        ["-m", "deploy.train", "--method", "sirl", "--rounds", "1", "--out", "{tmp}/trained"],
        "error: --out {tmp}/trained: checkpoint.pt exists; --resume goes on from it, or choose another --out",
    ),
    "reproduce no steps": (
        ["-m", "deploy.reproduce", "--steps", "0", "--out", "{tmp}/repro", "--train-dir", "{tmp}/repro-runs"],
        "error: argument --steps: must be >= 1 (got 0)",
    ),
}


@pytest.fixture(scope="module")
def scratch(tmp_path_factory) -> Path:
    """A credentials directory, an empty one, a regular file, a trained run's, a report and three broken ones."""
    tmp = tmp_path_factory.mktemp("files")
    Credentials(tmp / "creds").make("fe")
    (tmp / "empty").mkdir()
    (tmp / "file.txt").write_text("a file\n")
    (tmp / "trained").mkdir()
    (tmp / "trained" / "checkpoint.pt").write_bytes(b"another run's")
    report = evaluate("dc", load_shape("1"), 1, 4, 0, SirlConfig())
    (tmp / "report.json").write_text(json.dumps(report))
    (tmp / "list.json").write_text("[]")
    (tmp / "noruns.json").write_text(json.dumps({**report, "runs": []}))
    run = report["runs"][0]
    off = {**run, "final_positions": [[28, 3], *run["final_positions"][1:]]}
    (tmp / "offgrid.json").write_text(json.dumps({**report, "runs": [off]}))
    (tmp / "deep.json").write_text("[" * 100_000 + "]" * 100_000)
    bundled = torch.load(methods.get("sirl").checkpoint, weights_only=True)
    torch.save({**bundled, "method": ["sirl"]}, tmp / "listmethod.pt")
    diverged = {k: p.clone() for k, p in bundled["average"]["params"].items()}
    diverged["v_e.2.bias"][0] = float("nan")  # what a training with train.lr 1e30 saved
    torch.save({**bundled, "average": {**bundled["average"], "params": diverged}}, tmp / "nan.pt")
    return tmp


def contents(where: Path) -> dict[str, bytes | None]:
    return {str(p.relative_to(where)): p.read_bytes() if p.is_file() else None for p in sorted(where.rglob("*"))}


@pytest.fixture(scope="module")
def before(scratch) -> dict[str, bytes | None]:
    """The scratch folder's contents before any case ran."""
    return contents(scratch)


@pytest.fixture(scope="module")
def refused(scratch, before) -> dict[str, tuple[str, subprocess.CompletedProcess]]:
    """Every case at once (they import numpy, matplotlib, torch: one after another is slow)."""
    return run_side_by_side(REFUSED, scratch)


@pytest.mark.parametrize("name", list(REFUSED))
def test_a_bad_file_is_one_error_line(refused, name):
    expected, done = refused[name]
    assert done.returncode == 2, (done.returncode, done.stderr)
    lines = done.stderr.splitlines()
    assert len(lines) == 1, done.stderr
    if expected.endswith("..."):
        assert lines[0].startswith(expected.removesuffix("...")), done.stderr
    else:
        assert lines[0] == expected
    assert done.stdout == ""


def test_nothing_is_written_when_refused(scratch, before, refused):
    """No export folder, no PNG folder, no sample set, no file changed: the scratch folder as it was."""
    assert len(refused) == len(REFUSED)
    assert contents(scratch) == before


@pytest.mark.parametrize("name", ["noext", "samples.npz"])
def test_samples_are_written_by_exactly_the_name_given(tmp_path, name):
    """numpy adds .npz to a name without it; deploy.samples writes (and says) the name given."""
    out = tmp_path / "sub" / name
    done = subprocess.run(
        [PY, *SAMPLES, "--out", str(out)], cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith(f"wrote {out}: 2 samples of ")
    assert sorted(p.name for p in out.parent.iterdir()) == [name]
    assert len(sample_set.load(out, SirlConfig(train=TrainConfig(runs=2)))) == 2  # a round of 2 at most
