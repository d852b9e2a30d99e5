"""Shapes (world/shapes.py): the IDX reader, every `--shape` kind and its errors, the six
paper shapes, and the evaluation CLI's exit status, error line and determinism."""

from __future__ import annotations

import gzip
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from step.shapes import (
    MAX_SIDE,
    PAPER_ORDER,
    PAPER_SHAPES,
    Shape,
    ShapeError,
    load_shape,
    read_idx,
    read_mnist_images,
    shipped,
    validate,
)

ROOT = Path(__file__).resolve().parents[1]
# the t10k IDX files: $SIRL_MNIST_DIR, or the design notes' copy beside a developer's checkout
MNIST = Path(os.environ.get("SIRL_MNIST_DIR", ROOT.parent / "shared" / "data" / "mnist"))
needs_mnist = pytest.mark.skipif(not (MNIST / "t10k-images-idx3-ubyte.gz").is_file(), reason=f"no MNIST at {MNIST}")


def idx_bytes(array: np.ndarray) -> bytes:
    """An unsigned-byte IDX file: 0, 0, 0x08, ndim, big-endian dims, body."""
    array = np.asarray(array, dtype=np.uint8)
    head = bytes([0, 0, 0x08, array.ndim]) + b"".join(d.to_bytes(4, "big") for d in array.shape)
    return head + array.tobytes()


IMAGES = np.arange(2 * 3 * 4, dtype=np.uint8).reshape(2, 3, 4) * 10


# ---- IDX --------------------------------------------------------------------------------


def test_read_idx_raw_and_gzip(tmp_path: Path) -> None:
    raw, gz = tmp_path / "a.idx", tmp_path / "a.idx.gz"
    raw.write_bytes(idx_bytes(IMAGES))
    gz.write_bytes(gzip.compress(idx_bytes(IMAGES)))
    for path in (raw, gz):
        got = read_idx(path)
        assert got.dtype == np.uint8 and got.shape == (2, 3, 4)
        np.testing.assert_array_equal(got, IMAGES)
    labels = tmp_path / "l.idx"
    labels.write_bytes(idx_bytes([7, 1, 2]))
    assert read_idx(labels).tolist() == [7, 1, 2]


@pytest.mark.parametrize(
    "data, words",
    [
        (b"\x00\x00\x09\x03" + b"\x00" * 12, "magic 00000903"),  # signed-byte type
        (b"\x01\x00\x08\x01\x00\x00\x00\x01\x05", "magic 01000801"),
        (b"", "magic missing"),
        (b"\x00\x00", "magic 0000"),
    ],
)
def test_read_idx_wrong_magic(tmp_path: Path, data: bytes, words: str) -> None:
    path = tmp_path / "bad.idx"
    path.write_bytes(data)
    with pytest.raises(ShapeError, match=words):
        read_idx(path)


def test_read_idx_truncated(tmp_path: Path) -> None:
    full = idx_bytes(IMAGES)
    path = tmp_path / "t.idx"
    path.write_bytes(full[:-1])
    with pytest.raises(ShapeError, match="body holds 23 bytes"):
        read_idx(path)
    path.write_bytes(full[:10])  # header of 3 dims needs 16 bytes
    with pytest.raises(ShapeError, match="truncated IDX header"):
        read_idx(path)
    path.write_bytes(gzip.compress(full)[:-12])  # a cut gzip stream
    with pytest.raises(ShapeError, match="cannot read IDX"):
        read_idx(path)
    with pytest.raises(ShapeError, match="cannot read IDX"):
        read_idx(tmp_path / "missing.idx")


def test_read_mnist_images_wants_3d(tmp_path: Path) -> None:
    (tmp_path / "t10k-images-idx3-ubyte").write_bytes(idx_bytes([1, 2, 3]))  # a labels-like file
    with pytest.raises(ShapeError, match="wrong IDX magic 2049"):
        read_mnist_images(tmp_path)
    with pytest.raises(ShapeError, match="no t10k-images"):
        read_mnist_images(tmp_path / "nowhere")


def test_mnist_dir_from_a_small_idx(tmp_path: Path) -> None:
    images = np.zeros((3, 4, 4), np.uint8)
    images[2, 1, 1:3] = [128, 127]  # the threshold is >= 128
    images[2, 3, 0] = 255
    (tmp_path / "t10k-images-idx3-ubyte.gz").write_bytes(gzip.compress(idx_bytes(images)))
    shape = load_shape("mnist:2", tmp_path)
    assert shape.name == "mnist:2" and shape.agents == 2
    assert np.argwhere(shape.labeled).tolist() == [[1, 1], [3, 0]]
    with pytest.raises(ShapeError, match="out of range 0..2"):
        load_shape("mnist:3", tmp_path)
    with pytest.raises(ShapeError, match="no labeled cell"):
        load_shape("mnist:0", tmp_path)


# ---- paper and shipped shapes -----------------------------------------------------------


def test_paper_shapes_agent_counts() -> None:
    counts = {d: load_shape(str(d)).agents for d in PAPER_ORDER}
    assert counts == {1: 65, 4: 119, 2: 161, 0: 179, 6: 128, 8: 163}
    assert load_shape("4").grid == (28, 28) and load_shape("4").labeled.dtype == bool


def test_shipped_table() -> None:
    table = shipped()
    assert set(PAPER_SHAPES.values()) <= set(table["index"].tolist())
    assert table["labeled"].shape == (len(table["index"]), 28, 28)
    i = int(np.flatnonzero(table["index"] == PAPER_SHAPES[4])[0])
    assert table["label"][i] == 4
    np.testing.assert_array_equal(load_shape(f"mnist:{PAPER_SHAPES[4]}").labeled, load_shape("4").labeled)


def test_mnist_not_shipped_needs_dir() -> None:
    assert 9999 not in shipped()["index"]
    with pytest.raises(ShapeError, match="not shipped.*--mnist-dir"):
        load_shape("mnist:9999")


@needs_mnist
def test_mnist_dir_real() -> None:
    for digit, index in PAPER_SHAPES.items():
        np.testing.assert_array_equal(load_shape(f"mnist:{index}", MNIST).labeled, load_shape(str(digit)).labeled)
    shape = load_shape("mnist:9999", MNIST)
    assert shape.grid == (28, 28) and 0 < shape.agents < 28 * 28


@pytest.mark.parametrize(
    "spec, words",
    [
        ("3", "expected a paper digit"),
        ("", "expected a paper digit"),
        ("four", "expected a paper digit"),
        ("mnist:-1", "non-negative integer"),
        ("mnist:x", "non-negative integer"),
        ("jpg:/x.jpg", "unknown kind 'jpg'"),
        ("\u00b2", "expected a paper digit"),  # '²' passes str.isdigit, not int()
        ("mnist:\u00b2", "non-negative integer"),
        ("4@\u00b2", "the scale after @"),
        ("4@\u0663", "the scale after @"),  # int() would read the Arabic-Indic 3
        ("4+\u00b2x1", "the tiling after +"),
        ("4@ 3", "the scale after @"),
    ],
)
def test_bad_specs(spec: str, words: str) -> None:
    with pytest.raises(ShapeError, match=words):
        load_shape(spec)


# ---- user shapes ------------------------------------------------------------------------


def test_txt_shape(tmp_path: Path) -> None:
    path = tmp_path / "s.txt"
    path.write_text(".#..\n\n##.#\r\n....\n")  # blank lines are skipped, CRLF is fine
    shape = load_shape(f"txt:{path}")
    assert shape.grid == (3, 4) and shape.agents == 4 and shape.name == f"txt:{path}"
    assert np.argwhere(shape.labeled).tolist() == [[0, 1], [1, 0], [1, 1], [1, 3]]


@pytest.mark.parametrize(
    "text, words",
    [
        ("", "no rows"),
        ("\n\n", "no rows"),
        ("..\n...\n", "row 2 has 3 cells, row 1 has 2"),
        ("#.\n#x\n", r"row 2 holds \['x'\]"),
        ("# .\n", r"row 1 holds \[' '\]"),
        ("....\n....\n", "no labeled cell"),
        ("##\n##\n", "do not fit a 2x2 grid"),
    ],
)
def test_txt_errors(tmp_path: Path, text: str, words: str) -> None:
    path = tmp_path / "s.txt"
    path.write_text(text)
    with pytest.raises(ShapeError, match=words):
        load_shape(f"txt:{path}")


def test_txt_unreadable(tmp_path: Path) -> None:
    with pytest.raises(ShapeError, match="cannot read text grid"):
        load_shape(f"txt:{tmp_path / 'missing.txt'}")
    (tmp_path / "b.txt").write_bytes(b"\xff\xfe#.")
    with pytest.raises(ShapeError, match="cannot read text grid"):
        load_shape(f"txt:{tmp_path / 'b.txt'}")


def test_png_shape(tmp_path: Path) -> None:
    grey = np.zeros((5, 6), np.uint8)
    grey[1, 2], grey[3, 4], grey[4, 0] = 128, 255, 127  # >= 128 is labeled
    Image.fromarray(grey).save(tmp_path / "g.png")
    shape = load_shape(f"png:{tmp_path / 'g.png'}")
    assert shape.grid == (5, 6) and np.argwhere(shape.labeled).tolist() == [[1, 2], [3, 4]]
    rgb = np.zeros((4, 4, 3), np.uint8)
    rgb[2, 2] = 255
    Image.fromarray(rgb).save(tmp_path / "c.png")
    assert np.argwhere(load_shape(f"png:{tmp_path / 'c.png'}").labeled).tolist() == [[2, 2]]


def test_png_16_bit_grey_is_scaled_and_a_transparent_pixel_is_free(tmp_path: Path) -> None:
    deep = np.full((4, 5), 20000, np.uint16)  # 31 % grey: free, though convert("L") clips it to white
    deep[1, 1], deep[2, 3], deep[3, 4] = 60000, 32896, 32895  # 128/255 of 65535 is 32896
    Image.fromarray(deep).save(tmp_path / "d.png")
    assert np.argwhere(load_shape(f"png:{tmp_path / 'd.png'}").labeled).tolist() == [[1, 1], [2, 3]]
    rgba = np.zeros((4, 4, 4), np.uint8)
    rgba[..., :3] = 255  # white everywhere, opaque only at (2, 1)
    rgba[2, 1, 3] = 255
    Image.fromarray(rgba, "RGBA").save(tmp_path / "a.png")
    assert np.argwhere(load_shape(f"png:{tmp_path / 'a.png'}").labeled).tolist() == [[2, 1]]


def test_a_huge_or_corrupt_image_is_refused_in_one_line(tmp_path: Path) -> None:
    Image.new("1", (MAX_SIDE + 1, 3)).save(tmp_path / "wide.png")
    with pytest.raises(ShapeError, match=f"a {MAX_SIDE + 1}x3 image; at most {MAX_SIDE}"):
        load_shape(f"png:{tmp_path / 'wide.png'}")
    Image.new("1", (20000, 20000)).save(tmp_path / "bomb.png")  # 48 kB, 400 M pixels
    with pytest.raises(ShapeError, match="cannot read image .DecompressionBombError"):
        load_shape(f"png:{tmp_path / 'bomb.png'}")
    (tmp_path / "p.png").write_bytes("P6\n2 2\n\u00b2\n".encode())  # a PPM header PIL reads with int()
    with pytest.raises(ShapeError, match="cannot read image .ValueError"):
        load_shape(f"png:{tmp_path / 'p.png'}")


def test_png_errors(tmp_path: Path) -> None:
    (tmp_path / "n.png").write_text("not an image")
    with pytest.raises(ShapeError, match="cannot read image"):
        load_shape(f"png:{tmp_path / 'n.png'}")
    with pytest.raises(ShapeError, match="cannot read image"):
        load_shape(f"png:{tmp_path / 'missing.png'}")
    Image.fromarray(np.zeros((3, 3), np.uint8)).save(tmp_path / "e.png")
    with pytest.raises(ShapeError, match="no labeled cell"):
        load_shape(f"png:{tmp_path / 'e.png'}")


def test_validate() -> None:
    shape = Shape("x", np.array([[True, False, False]]))
    assert validate(shape) is shape and validate(shape, agents=2) is shape
    with pytest.raises(ShapeError, match="3 agents do not fit"):
        validate(shape, agents=3)


# ---- the CLI ----------------------------------------------------------------------------


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "deploy.evaluate", *args], cwd=ROOT, capture_output=True, text=True, timeout=120
    )


def _one_line_error(proc: subprocess.CompletedProcess, words: str) -> None:
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and words in lines[0], proc.stderr


def test_cli_bad_shape(tmp_path: Path) -> None:
    _one_line_error(_cli("--method", "dc", "--shape", "7"), "expected a paper digit")
    long = tmp_path / ("a_rather_long_directory_name_" * 3) / "[/red] and [bold]" / "shape.txt"
    _one_line_error(_cli("--method", "dc", "--shape", f"txt:{long}"), f"txt:{long}: cannot read text grid")
    (tmp_path / "bad.txt").write_text("#?\n")
    _one_line_error(_cli("--method", "dc", "--shape", f"txt:{tmp_path / 'bad.txt'}"), "holds ['?']")


def test_cli_bad_idx(tmp_path: Path) -> None:
    (tmp_path / "t10k-images-idx3-ubyte.gz").write_bytes(gzip.compress(idx_bytes(IMAGES))[:-12])
    _one_line_error(_cli("--method", "dc", "--shape", "mnist:1", "--mnist-dir", str(tmp_path)), "cannot read IDX")
    (tmp_path / "t10k-images-idx3-ubyte.gz").write_bytes(b"\x00\x00\x08\x03\x00")
    _one_line_error(_cli("--method", "dc", "--shape", "mnist:1", "--mnist-dir", str(tmp_path)), "truncated IDX header")


def test_cli_bad_config(tmp_path: Path) -> None:
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"medium": {"b1": 2.0, "nope": 1}, "steps": 0}))
    proc = _cli("--method", "dc", "--config", str(cfg))
    _one_line_error(proc, "medium.b1")
    assert "medium.nope" in proc.stderr and "steps" in proc.stderr
    cfg.write_text("{not json")
    _one_line_error(_cli("--method", "dc", "--config", str(cfg)), f"config {cfg}")
    _one_line_error(_cli("--method", "dc", "--config", str(tmp_path / "none.json")), "No such file")
    _one_line_error(_cli("--method", "nope"), "unknown; choose from")
    _one_line_error(_cli("--method", "dc", "--runs", "0"), "--runs")


def test_a_config_value_of_the_wrong_type_or_not_finite_is_refused_not_converted(tmp_path: Path) -> None:
    from step.config import ConfigError, SirlConfig

    for bad, where in (
        ({"steps": True}, "steps: Input should be a valid integer"),
        ({"medium": {"a1": "1.0"}}, "medium.a1: Input should be a valid number"),
        ({"medium": {"a1": float("inf")}}, "medium.a1: Input should be a finite number"),
        ({"sensing": {"c1": float("nan")}}, "sensing.c1: Input should be a finite number"),
        ({"sensing": {"c1": 1e300}}, "sensing.c1: Value error, 1e+300: too far from 1 to be squared"),  # OverflowError
        ({"sensing": {"c1": 1e-160}}, "sensing.c1: Value error, 1e-160: too far from 1"),  # every weight inf or 0
        ({"sensing": {"b2": -1e308}}, "sensing.b2: Value error, -1e+308: too far from 1"),
    ):
        (tmp_path / "c.json").write_text(json.dumps(bad))
        with pytest.raises(ConfigError, match=re.escape(f"config {tmp_path / 'c.json'}: {where}")):
            SirlConfig.load(tmp_path / "c.json")
    (tmp_path / "c.json").write_text(json.dumps({"medium": {"a1": 2}, "steps": 7}))  # an integer is a number
    assert SirlConfig.load(tmp_path / "c.json").medium.a1 == 2.0


def test_cli_same_seed_same_json(tmp_path: Path) -> None:
    shape = tmp_path / "s.txt"
    shape.write_text("......\n.##...\n.##...\n..#...\n......\n")
    outs = []
    for name, seed in (("a", "3"), ("b", "3"), ("c", "4")):
        out = tmp_path / f"{name}.json"
        proc = _cli(
            "--method",
            "dc",
            "--shape",
            f"txt:{shape}",
            "--runs",
            "2",
            "--steps",
            "15",
            "--seed",
            seed,
            "--json",
            str(out),
        )
        assert proc.returncode == 0, proc.stderr
        outs.append(out.read_bytes())
    assert outs[0] == outs[1]
    assert outs[0] != outs[2]
    report = json.loads(outs[0])
    assert report["seed"] == 3 and [r["seed"] for r in report["runs"]] == [3, 4]
    assert len(report["runs"][0]["si"]) == 15 and report["target"][1] == ".##..."


def test_a_shape_scaled_up_by_an_integer_factor():
    base, big = load_shape("4"), load_shape("mnist:1679@3")
    assert big.labeled.shape == (84, 84) and big.agents == 9 * base.agents == 1071
    assert (big.labeled[::3, ::3] == base.labeled).all() and (big.labeled[1::3, 2::3] == base.labeled).all()
    for bad in ("4@0", "4@x", "4@9", "4@"):
        with pytest.raises(ShapeError, match="scale after @"):
            load_shape(bad)


def test_a_shape_tiled_rows_by_columns():
    one, tiled = load_shape("1"), load_shape("1+2x3")
    assert tiled.labeled.shape == (56, 84) and tiled.agents == 6 * one.agents == 390 and tiled.name == "1+2x3"
    for r in range(2):
        for c in range(3):
            assert (tiled.labeled[28 * r : 28 * (r + 1), 28 * c : 28 * (c + 1)] == one.labeled).all()
    # left to right: the scaled 4 tiled, the tiled 4 scaled (the same cells here, not the same spec)
    a, b = load_shape("4@2+2x1"), load_shape("4+2x1@2")
    assert a.labeled.shape == b.labeled.shape == (112, 56) and (a.labeled == b.labeled).all()
    assert (a.labeled[:56] == load_shape("4@2").labeled).all()
    for bad in ("1+2", "1+0x2", "1+2x9", "1+x2", "1+2x", "1+", "1+2y2"):
        with pytest.raises(ShapeError, match="tiling after \\+ must be RxC"):
            load_shape(bad)


def test_operators_chained_past_the_largest_grid_are_refused(tmp_path):
    assert load_shape("1@4+2x2").labeled.shape == (224, 224)  # the largest grid, reached by chaining
    for bad, grid in (("1@8@8", "1792x1792"), ("1+8x8+2x1", "448x224"), ("1@2@2@2@2", "448x448")):
        with pytest.raises(ShapeError, match=f"shape {re.escape(bad)}: a {grid} grid; at most 224 cells each way"):
            load_shape(bad)
    (tmp_path / "wide.txt").write_text("#" + "." * 224 + "\n")  # a file too, not only the operators
    with pytest.raises(ShapeError, match="a 1x225 grid"):
        load_shape(f"txt:{tmp_path / 'wide.txt'}")


def test_a_file_whose_name_holds_an_operator_is_read_whole(tmp_path):
    path = tmp_path / "a+2x2@3.txt"
    path.write_text("..#\n.##\n...\n")
    assert load_shape(f"txt:{path}").labeled.shape == (3, 3)
    assert load_shape(f"txt:{path}+1x2").labeled.shape == (3, 6)  # and tiled when the operator follows it
