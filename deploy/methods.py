"""Every method of the paper behind one name, so that one harness runs them all."""

from __future__ import annotations

from agent.handset import DC, RandomWalk
from world.central import CS, Oracle
from world.simulator import Policy

HANDSET = {"dc": DC, "cs": CS, "oracle": Oracle, "random": RandomWalk}


class MethodError(ValueError):
    """An unknown method, or a checkpoint that does not fit it."""


def names() -> list[str]:
    return sorted(HANDSET)


def make_policy(name: str) -> Policy:
    """A fresh policy for one evaluation (some keep per-run plans, like the Oracle)."""
    key = name.lower()
    if key in HANDSET:
        return HANDSET[key]()
    raise MethodError(f"--method {name!r}: unknown; choose from {', '.join(names())}")
