"""The virtual agent service: the master copy of the nets, versioned, with checkpoints.

It serves the latest weights on `weights/latest` (late joiners ask there) and broadcasts them
on `weights` whenever they change. Weights travel as a dict name -> float32 array bytes with
its shape, plus the version (deploy.wire.Weights). Checkpoints are the project's one format
(virtual_agent.checkpoint), read at start and written after an update, never on exit: a
served, unchanged checkpoint (the bundled one) is never rewritten.
"""

from __future__ import annotations

from pathlib import Path

import torch
from pydantic import Field

from agent.nets import Brain
from agent.learned import VARIANTS
from deploy import bus, wire
from virtual_agent import checkpoint
from virtual_agent.federal import VirtualAgent
from world.config import SirlConfig


class WeightStore:
    """A VirtualAgent with its checkpoint file (virtual_agent.checkpoint), free of any transport."""

    def __init__(self, cfg: SirlConfig, method: str, seed: int, checkpoint_path: Path | None):
        self.cfg, self.method, self.seed, self.path = cfg, method, seed, checkpoint_path
        variant = VARIANTS.get(method, VARIANTS["sirl"])  # hand-set methods: nets nobody reads
        torch.manual_seed(seed)
        self.brain = Brain(variant.input_size, cfg.net)
        velocity, version = None, 0
        if checkpoint_path is not None and checkpoint_path.exists():
            self.brain, _, data = checkpoint.restore(checkpoint_path, method)
            if data["config"].net != cfg.net:
                raise checkpoint.CheckpointError(f"checkpoint {checkpoint_path}: nets {data['config'].net}, "
                                                 f"this swarm's config has {cfg.net}")
            velocity, version = data["velocity"], data["version"]
        self.va = VirtualAgent(self.brain.trainable(), cfg.train.lr, cfg.train.momentum)
        if velocity is not None:
            self.va.load_state({"params": self.brain.trainable(), "velocity": velocity, "version": version})

    def message(self) -> wire.Weights:
        return wire.Weights.of(self.va.params, self.va.version)

    def update(self, grads: list[dict[str, torch.Tensor]]) -> wire.Weights:
        """One federal update (eqs. 10-11), saved; the new weights to broadcast."""
        self.va.apply(grads)
        self.save()
        return self.message()

    def save(self) -> None:
        if self.path is None:
            return
        with torch.no_grad():
            for name, p in self.brain.trainable().items():
                p.copy_(self.va.params[name])
        checkpoint.save(self.path, method=self.method, cfg=self.cfg, brain=self.brain, va=self.va, round=0,
                        seed=self.seed, command="python -m virtual_agent")


class VirtualAgentConfig(bus.BusConfig):
    checkpoint: str | None = Field(None, description="checkpoint file: loaded at start if present, written on update")
    method: str = Field("sirl", description="the learned method whose nets are served")


def serve(cfg: VirtualAgentConfig, node: bus.Node) -> None:
    info = node.fetch_info()
    store = WeightStore(SirlConfig.model_validate(info.config), cfg.method, info.seed,
                        Path(cfg.checkpoint) if cfg.checkpoint else None)
    keys = node.keys
    node.serve(keys.weights_latest(), "latest", wire.Empty)
    token = node.token(keys.alive_service("virtual_agent"))
    latest = store.message()
    node.put(keys.weights(), latest)
    try:
        while True:
            _, (query, _) = node.recv()
            node.reply(query, keys.weights_latest(), latest)
    finally:
        token.undeclare()


def main(argv: list[str] | None = None) -> int:
    cfg = bus.parse_config(VirtualAgentConfig, argv, "python -m virtual_agent", __doc__.split("\n\n")[0])
    return bus.run_node("virtual_agent", cfg, lambda node: serve(cfg, node))
