"""Checkpoints of the virtual agent: nets (with target copies), momentum, version, config,
training state and the weight average (the deployed nets), in one torch file read back with
`weights_only=True` (no pickled code). A checkpoint deploys its average once it holds
snapshots (learning.federal.WeightAverage), else its trained nets; training resumes
from the trained nets.

Every way a file can be wrong (missing, not a checkpoint, another format, another method,
nets that do not fit) raises CheckpointError naming the file and the mismatch.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from pydantic import ValidationError

from learning.federal import FederalAverager, WeightAverage
from learning.learned import VARIANTS, LearnedPolicy, Variant
from learning.nets import Brain
from step.config import SirlConfig

FORMAT = 3  # 2: the state's attractor offset is divided by net.offset_scale; 3: the weight average
KEYS = {"format", "method", "config", "brain", "velocity", "version", "round", "seed", "command", "average"}
BUS_COMMAND = "python -m virtual_agent"  # the command of a bus training's checkpoints (run_swarm.py --train)


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file and why."""


def save(
    path: str | Path,
    *,
    method: str,
    cfg: SirlConfig,
    brain: Brain,
    va: FederalAverager,
    round: int,
    seed: int,
    command: str,
    average: WeightAverage | None = None,
) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(
        {
            "format": FORMAT,
            "method": method,
            "config": cfg.model_dump_json(),
            "brain": brain.state_dict(),
            "velocity": va.velocity,
            "version": va.version,
            "round": round,
            "seed": seed,
            "command": command,
            "average": (average or WeightAverage()).state(),
        },
        tmp,
    )
    tmp.replace(path)  # never leave a half-written checkpoint behind


def _why(exc: Exception) -> str:
    """One line of a torch.load error, whose text runs to a dozen lines: the weights-only
    unpickler's own reason if it gave one (its first line only advises weights_only=False),
    else the first line, to its first sentence."""
    text = str(exc)
    _, marker, rest = text.partition("WeightsUnpickler error:")
    lines = [line.strip() for line in (rest if marker else text).splitlines() if line.strip()]
    return lines[0].split(". ")[0].rstrip(".") if lines else "no reason given"


def _one_line(exc: Exception) -> str:
    return " ".join(str(exc).split())


def read(path: str | Path) -> dict:
    """The validated contents; the config comes back as a SirlConfig."""
    try:
        data = torch.load(Path(path), map_location="cpu", weights_only=True)
    except FileNotFoundError as exc:
        raise CheckpointError(f"checkpoint {path}: no such file") from exc
    except Exception as exc:  # torch raises many types for a file that is not a checkpoint
        raise CheckpointError(
            f"checkpoint {path}: not a readable torch checkpoint ({type(exc).__name__}: {_why(exc)})"
        ) from None
    if not isinstance(data, dict) or not KEYS <= set(data):
        missing = sorted(KEYS - set(data)) if isinstance(data, dict) else sorted(KEYS)
        raise CheckpointError(f"checkpoint {path}: not a SIRL checkpoint (missing {', '.join(missing)})")
    if data["format"] != FORMAT:
        raise CheckpointError(f"checkpoint {path}: format {data['format']}, this version reads {FORMAT}")
    if not isinstance(data["method"], str) or data["method"] not in VARIANTS:
        raise CheckpointError(f"checkpoint {path}: unknown method {data['method']!r}")
    try:
        data["config"] = SirlConfig.model_validate(json.loads(data["config"]))
    except (ValidationError, json.JSONDecodeError, TypeError) as exc:
        raise CheckpointError(f"checkpoint {path}: invalid config ({_one_line(exc)})") from exc
    average = data["average"]
    if not (
        isinstance(average, dict) and isinstance(average.get("params"), dict) and isinstance(average.get("count"), int)
    ):
        raise CheckpointError(f"checkpoint {path}: invalid weight average (want params and count)")
    return data


def restore(path: str | Path, method: str | None = None, deployed: bool = True) -> tuple[Brain, Variant, dict]:
    """Nets of a checkpoint, checked against the method asked for (if any): the deployed
    ones (the average, when it holds snapshots), or with `deployed=False` the trained ones."""
    data = read(path)
    if method is not None and data["method"] != method:
        raise CheckpointError(f"checkpoint {path}: trained for {data['method']!r}, not {method!r}")
    variant = VARIANTS[data["method"]]
    brain = Brain(variant.input_size, data["config"].net)
    average = data["average"]
    try:
        brain.load_state_dict(data["brain"])
        trainable = brain.trainable()
        if average["count"]:
            held = average["params"]
            wrong = sorted(set(held) ^ set(trainable)) or [
                k for k, p in trainable.items() if getattr(held[k], "shape", None) != p.shape
            ]
            if wrong:
                raise KeyError(f"the weight average does not fit at {wrong[0]!r}")
        if deployed and average["count"]:
            brain.load_trainable(average["params"])
    except (RuntimeError, KeyError, TypeError, AttributeError, ValueError) as exc:  # a dict of anything in `brain`
        raise CheckpointError(
            f"checkpoint {path}: nets do not fit {variant.name} with {data['config'].net} ({_one_line(exc)})"
        ) from exc
    if (name := not_finite(brain)) is not None:
        raise CheckpointError(f"checkpoint {path}: {name} is not finite (a training that diverged)")
    return brain, variant, data


def not_finite(brain: Brain) -> str | None:
    """The first of the nets' parameters holding a NaN or an infinity, None if none does."""
    return next((k for k, p in brain.trainable().items() if not torch.isfinite(p).all()), None)


def _differences(then: SirlConfig, now: SirlConfig) -> str:
    """The settings that differ, each as section.name then -> now (not whole sections)."""

    def flat(d: dict, at: str = "") -> dict[str, object]:
        out: dict[str, object] = {}
        for k, v in d.items():
            out.update(flat(v, f"{at}{k}.") if isinstance(v, dict) else {f"{at}{k}": v})
        return out

    a, b = flat(then.model_dump()), flat(now.model_dump())
    return ", ".join(f"{k} {a.get(k)!r} -> {b.get(k)!r}" for k in sorted(a.keys() | b.keys()) if a.get(k) != b.get(k))


def resume(
    path: str | Path, method: str, cfg: SirlConfig, seed: int
) -> tuple[Brain, FederalAverager, int, WeightAverage]:
    """Trained nets, virtual agent, next round and weight average of a training run, refusing
    a checkpoint made with another method, config or seed (resuming it would silently train
    something else)."""
    brain, variant, data = restore(path, method, deployed=False)
    if data["command"] == BUS_COMMAND:  # its rounds are the bus's (a sample each), not train.rounds of train.runs
        raise CheckpointError(
            f"checkpoint {path}: made by a training over the bus (run_swarm.py --train --resume goes on from it)"
        )
    if data["config"] != cfg:
        raise CheckpointError(f"checkpoint {path}: trained with another config: {_differences(data['config'], cfg)}")
    if data["seed"] != seed:
        raise CheckpointError(f"checkpoint {path}: trained with --seed {data['seed']}, not {seed}")
    va = FederalAverager.for_training(brain.trainable(), cfg.train)
    try:
        va.load_state({"params": brain.trainable(), "velocity": data["velocity"], "version": data["version"]})
    except ValueError as exc:
        raise CheckpointError(f"checkpoint {path}: {_one_line(exc)}") from exc
    return brain, va, int(data["round"]), WeightAverage(data["average"]["params"], int(data["average"]["count"]))


def check_fits(data: dict, cfg: SirlConfig, path: str | Path) -> None:
    """Refuse to run a checkpoint under a config whose nets or sensing differ from its own:
    another sensing radius or kernel, or another net.offset_scale, means another input to
    the same nets."""
    for section in ("net", "sensing"):
        mine, theirs = getattr(data["config"], section), getattr(cfg, section)
        if mine != theirs:
            raise CheckpointError(
                f"checkpoint {path}: trained with {section} {mine}; this run has {theirs} "
                f"(pass a --config with the checkpoint's, or train for this one)"
            )


def policy(path: str | Path, method: str | None = None, cfg: SirlConfig | None = None) -> LearnedPolicy:
    """The greedy policy of a checkpoint; with `cfg`, refused unless it fits (check_fits)."""
    brain, variant, data = restore(path, method)
    if cfg is not None:
        check_fits(data, cfg, path)
    return LearnedPolicy(brain, variant)
