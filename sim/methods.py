"""Every method of the paper behind one name, so that one harness runs them all.

Hand-set methods need nothing; learned ones load a checkpoint: `--checkpoint FILE`, or for
SIRL the checkpoint bundled with the project (learning/data/sirl.pt, see docs/learning.md).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from learning.handset import DC, RandomWalk
from learning.learned import VARIANTS, LearnedPolicy
from learning.nets import Brain
from learning import checkpoint
from sim.central import CS, Oracle
from step.config import NetConfig, SirlConfig
from step.view import Policy

HANDSET = {"dc": DC, "cs": CS, "oracle": Oracle, "random": RandomWalk}
BUNDLED = {"sirl": "data/sirl.pt"}


class MethodError(ValueError):
    """An unknown method, or a learned method with no checkpoint to load."""


def names() -> list[str]:
    return sorted(HANDSET) + sorted(VARIANTS)


def default_checkpoint(name: str) -> Path | None:
    if name not in BUNDLED:
        return None
    return Path(str(resources.files("learning").joinpath(BUNDLED[name])))


def make_policy(name: str, checkpoint_path: str | Path | None = None, cfg: SirlConfig | None = None) -> Policy:
    """A fresh policy for one evaluation (some keep per-run plans, like the Oracle)."""
    key = name.lower()
    if key in HANDSET:
        if checkpoint_path is not None:
            raise MethodError(f"--method {name}: a hand-set method takes no --checkpoint")
        return HANDSET[key]()
    if key not in VARIANTS:
        raise MethodError(f"--method {name!r}: unknown; choose from {', '.join(names())}")
    path = checkpoint_path or default_checkpoint(key)
    if path is None:
        raise MethodError(f"--method {name}: no bundled checkpoint; train one (python -m deploy.train "
                          f"--method {key} --out DIR) and pass --checkpoint DIR/checkpoint.pt")
    return checkpoint.policy(path, key, cfg)


def make_agent_policy(name: str, net: NetConfig) -> Policy:
    """The policy of one agent process: a learned one starts from fresh nets and takes its
    weights from the virtual agent; methods that need more than the agent's own
    neighbourhood (central ones, JL's neighbour states) cannot run as separate agents."""
    key = name.lower()
    if key in ("cs", "oracle") or (key in VARIANTS and VARIANTS[key].block):
        raise MethodError(f"--method {name}: needs more than one agent can sense; it runs in-process only "
                          f"(python -m deploy.evaluate)")
    if key in VARIANTS:
        return LearnedPolicy(Brain(VARIANTS[key].input_size, net), VARIANTS[key])
    return make_policy(key)
