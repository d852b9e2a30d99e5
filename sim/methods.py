"""Every method of the paper behind one name, so that one harness runs them all.

METHODS is the one registry: an entry per method knows its kind (hand-set, central,
learned), whether it can run as one agent process, its bundled checkpoint, its line in the
README and how to make its policy. Adding a method is one entry here (and, for a learned
one, its Variant in learning.learned); the command lines, deploy.reproduce and the README's
table (`python -m sim.methods` prints it; tests/test_methods.py checks it) read it from here.

Hand-set and central methods need nothing; learned ones load a checkpoint: `--checkpoint
FILE`, or for SIRL the checkpoint bundled with the project (learning/data/sirl.pt, see
docs/learning.md).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Literal

from learning.handset import DC, RandomWalk
from learning.learned import VARIANTS, LearnedPolicy, Variant
from sim.central import CS, Oracle
from step.config import NetConfig, SirlConfig
from step.view import Policy

Kind = Literal["hand-set", "central", "learned"]
PACKAGE = "learning"  # bundled checkpoints are resources of this package


class MethodError(ValueError):
    """An unknown method, or a learned method with no checkpoint to load."""


@dataclass(frozen=True)
class Method:
    name: str
    kind: Kind
    description: str  # one line, for the README's table
    make: Callable[[], Policy] | None = None  # hand-set and central: a fresh policy
    variant: Variant | None = None  # learned: what its nets see and learn
    bundled: str | None = None  # learned: a checkpoint shipped in PACKAGE, e.g. "data/sirl.pt"

    def __post_init__(self):
        if (self.kind == "learned") != (self.variant is not None) or (self.variant is None) == (self.make is None):
            raise TypeError(f"method {self.name}: a learned method has a variant, any other a make")
        if self.bundled is not None and self.kind != "learned":
            raise TypeError(f"method {self.name}: only a learned method has a bundled checkpoint")

    @property
    def learned(self) -> bool:
        return self.kind == "learned"

    @property
    def one_agent(self) -> bool:
        """Whether it runs as one agent process: a central method sees the whole world, and a
        learned one whose input is the Moore block of states needs its neighbours' states."""
        return self.kind != "central" and not (self.variant is not None and self.variant.block)

    @property
    def checkpoint(self) -> Path | None:
        """The bundled checkpoint, if there is one."""
        return None if self.bundled is None else Path(str(resources.files(PACKAGE).joinpath(self.bundled)))

    def policy(self, checkpoint_path: str | Path | None = None, cfg: SirlConfig | None = None) -> Policy:
        """A fresh policy for one evaluation (some keep per-run plans, like the Oracle)."""
        if not self.learned:
            if checkpoint_path is not None:
                raise MethodError(f"--method {self.name}: a {self.kind} method takes no --checkpoint")
            assert self.make is not None  # __post_init__: any method but a learned one has a make
            return self.make()
        if checkpoint_path is not None and not str(checkpoint_path).strip():
            raise MethodError(f"--method {self.name}: --checkpoint is an empty path")
        path = self.checkpoint if checkpoint_path is None else checkpoint_path
        if path is None:
            raise MethodError(
                f"--method {self.name}: no bundled checkpoint; train one (python -m deploy.train "
                f"--method {self.name} --out DIR) and pass --checkpoint DIR/checkpoint.pt"
            )
        from learning import checkpoint  # torch: not for the agent processes, which take the virtual agent's weights

        return checkpoint.policy(path, self.name, cfg)

    def agent_policy(self, net: NetConfig) -> Policy:
        """The policy of one agent process: a learned one starts from fresh nets and takes its
        weights from the virtual agent."""
        if not self.one_agent:
            raise MethodError(
                f"--method {self.name}: needs more than one agent can sense; it runs in-process only "
                f"(python -m deploy.evaluate)"
            )
        if self.variant is not None:  # learned (__post_init__: exactly the learned ones have a variant)
            return LearnedPolicy.for_agent(self.variant, net)
        assert self.make is not None
        return self.make()


def _learned(name: str, description: str, bundled: str | None = None) -> Method:
    return Method(name, "learned", description, variant=VARIANTS[name], bundled=bundled)


METHODS: tuple[Method, ...] = (
    _learned(
        "sirl",
        "the paper's method: stigmergy (attractor from the pheromone map), learned priorities "
        "for Moore conflict avoidance, federal training",
        bundled="data/sirl.pt",
    ),
    _learned("sirl-a", "SIRL with conflict avoidance among the 4 (von Neumann) neighbours"),
    _learned("sirl-ws", "SIRL without conflict avoidance: every agent acts every step"),
    _learned("irl", "independent RL: Behavior Module only, no conflict avoidance"),
    _learned("jl", "joint learning: the input is the Moore block of 9 local states (63 numbers)"),
    _learned("irl-o", "IRL without stigmergy: own coordinates replace the attractor, Table II reward"),
    _learned("jl-o", "JL without stigmergy: own coordinates replace the attractor, Table II reward"),
    _learned(
        "sirl-w",
        "SIRL that reads its window (not in the paper): which cells hold an agent, the path round them to "
        "the nearest vacancy no other waiting agent is nearer to, each neighbouring cell's potential (how "
        "near a waiting agent is to it), labels of the cells around; a reward that pays no back and forth "
        "(docs/learning.md)",
        bundled="data/sirl-w.pt",
    ),
    Method(
        "dc",
        "hand-set",
        "distributed control: Table IV priorities, Moore conflict avoidance, circular approach to the attractor",
        make=DC,
    ),
    Method(
        "cs",
        "central",
        "central selection: 10 % of the agents a step, by a response-threshold rule, step toward their attractors",
        make=CS,
    ),
    Method(
        "oracle",
        "central",
        "a centre that knows every position fills each vacancy with the nearest free agent (greedy)",
        make=Oracle,
    ),
    Method("random", "hand-set", "the floor: a uniformly random action every step", make=RandomWalk),
)
_BY_NAME = {m.name: m for m in METHODS}


def names() -> list[str]:
    """Every method name: hand-set and central ones, then learned ones, each sorted."""
    return sorted(m.name for m in METHODS if not m.learned) + sorted(m.name for m in METHODS if m.learned)


def learned() -> list[str]:
    """The learned methods, in registry order."""
    return [m.name for m in METHODS if m.learned]


def baselines() -> list[str]:
    """The hand-set and central methods, in registry order."""
    return [m.name for m in METHODS if not m.learned]


def get(name: str) -> Method:
    """The method called `name` (any case); MethodError naming the choices if there is none."""
    method = _BY_NAME.get(name.lower())
    if method is None:
        raise MethodError(f"--method {name!r}: unknown; choose from {', '.join(names())}")
    return method


def default_checkpoint(name: str) -> Path | None:
    method = _BY_NAME.get(name.lower())
    return None if method is None else method.checkpoint


def make_policy(name: str, checkpoint_path: str | Path | None = None, cfg: SirlConfig | None = None) -> Policy:
    """A fresh policy for one evaluation (some keep per-run plans, like the Oracle)."""
    return get(name).policy(checkpoint_path, cfg)


def make_agent_policy(name: str, net: NetConfig) -> Policy:
    """The policy of one agent process: a learned one starts from fresh nets and takes its
    weights from the virtual agent; methods that need more than the agent's own
    neighbourhood (central ones, JL's neighbour states) cannot run as separate agents."""
    return get(name).agent_policy(net)


def table() -> str:
    """The README's table of methods, in markdown."""
    lines = ["| method | kind | runs as one agent process | bundled checkpoint | what it is |", "|---|---|---|---|---|"]
    for m in METHODS:
        bundled = f"`{PACKAGE}/{m.bundled}`" if m.bundled else ("-" if not m.learned else "no: `--checkpoint FILE`")
        lines.append(f"| `{m.name}` | {m.kind} | {'yes' if m.one_agent else 'no'} | {bundled} | {m.description} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(table())
