"""Command lines that refuse bad input the same way everywhere: one line `error: WHAT` on
stderr, exit code 2, before anything starts (no usage block, no traceback, no wrapping).

`Parser` is an argparse parser whose errors are such a line; `validation_line` turns a
pydantic ValidationError of a command line's config into one, naming the option.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn

from pydantic import ValidationError

from step import rng
from step.config import STEPS_MAX

USAGE = 2  # exit code of a command line refused


def fail(message: str, code: int = USAGE) -> NoReturn:
    """Print `error: message` (on one line, whatever it holds) to stderr and exit."""
    print(f"error: {' '.join(str(message).split())}", file=sys.stderr, flush=True)
    raise SystemExit(code)


class Parser(argparse.ArgumentParser):
    """argparse, with its errors (unknown option, missing or malformed value) as one line."""

    def error(self, message: str) -> NoReturn:
        fail(message)


def exit_with(main: Callable[[], int], interrupted: str = "interrupted") -> NoReturn:
    """sys.exit(main()); a Ctrl-C ends it with status 130 and one line, `interrupted`, not a traceback."""
    try:
        code = main()
    except KeyboardInterrupt:
        print(interrupted, file=sys.stderr)
        code = 130
    sys.exit(code)


def flag(loc: tuple[int | str, ...]) -> str:
    """The option of a config field: ("steps",) is --steps, ("train", "rounds") --train.rounds."""
    return "--" + ".".join(str(part).replace("_", "-") for part in loc)


def _shown(value: Any) -> str:
    return value if isinstance(value, str) and value and value.strip() == value else repr(value)


def validation_line(exc: ValidationError, name: Callable[[tuple[int | str, ...]], str] = flag) -> str:
    """One clause per wrong field: `--steps: Input should be greater than or equal to 1 (got -5)`."""
    clauses = []
    for e in exc.errors():
        msg = e["msg"].removeprefix("Value error, ")
        where = f"{name(e['loc'])}: " if e["loc"] else ""
        got = e.get("input")
        if e["type"] != "missing" and e["loc"] and repr(got) not in msg:
            msg += f" (got {_shown(got)})"
        clauses.append(where + msg)
    return "; ".join(clauses)


def writable(name: str, option: str) -> Path:
    """The file `option` names, its directory made: refused now, not after the work, where it
    is a directory (or ends in /), a file stands where its directory would be, or it cannot
    be written (tried: a file made for the try is removed again)."""
    out = Path(name)
    if out.is_dir() or name.endswith("/"):
        fail(f"{option} {name}: names a directory, not a file")
    directory(str(out.parent), option, of=out)
    existed = out.exists()
    try:
        with out.open("a"):
            pass
    except OSError as exc:
        fail(f"{option} {out}: cannot write ({exc.strerror})")
    if not existed:
        out.unlink()
    return out


def directory(name: str, option: str, of: Path | None = None) -> Path:
    """The directory `option` names (or the one of the file `of`), made: refused now where a
    file stands in its place or it cannot be made."""
    out = Path(name)
    said = f"{option} {of or out}"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        fail(f"{said}: {out} is a file, not a directory" if out.exists() else f"{said}: a file stands in its path")
    except OSError as exc:
        fail(f"{said}: cannot make the directory {out} ({exc.strerror})")
    return out


def natural(text: str) -> int:
    """An argparse type: an integer >= 0."""
    return _within(text, 0)


def positive(text: str) -> int:
    """An argparse type: an integer >= 1."""
    return _within(text, 1)


def seed(text: str) -> int:
    """An argparse type: a run seed (step.rng.SEED_MAX)."""
    return _within(text, 0, rng.SEED_MAX)


def steps(text: str) -> int:
    """An argparse type: a run's steps (step.config.STEPS_MAX)."""
    return _within(text, 1, STEPS_MAX)


def _within(text: str, low: int, high: int | None = None) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"must be >= {low} (got {value})")
    if high is not None and value > high:
        raise argparse.ArgumentTypeError(f"must be <= {high} (got {value})")
    return value
