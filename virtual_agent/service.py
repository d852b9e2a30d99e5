"""The virtual agent service: the master copy of the nets, versioned, with checkpoints.

It serves the latest weights on `weights/latest` (late joiners ask there) and broadcasts them
on `weights` whenever they change. Weights travel as a dict name -> float32 array bytes with
its shape, plus the version (deploy.wire.Weights). A checkpoint is torch.save of
VirtualAgent.state(); it is loaded with weights_only=True.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from pydantic import Field

from agent.nets import Brain
from agent.state import SIZE
from deploy import bus, wire
from virtual_agent.federal import VirtualAgent
from world.config import SirlConfig


class WeightStore:
    """A VirtualAgent with its checkpoint file, free of any transport."""

    def __init__(self, cfg: SirlConfig, inputs: int, seed: int, checkpoint: Path | None):
        torch.manual_seed(seed)
        self.va = VirtualAgent(Brain(inputs, cfg.net).trainable(), cfg.train.lr, cfg.train.momentum)
        self.checkpoint = checkpoint
        if checkpoint is not None and checkpoint.exists():
            self.va.load_state(torch.load(checkpoint, weights_only=True))

    def message(self) -> wire.Weights:
        return wire.Weights.of(self.va.params, self.va.version)

    def update(self, grads: list[dict[str, torch.Tensor]]) -> wire.Weights:
        """One federal update (eqs. 10-11), saved; the new weights to broadcast."""
        self.va.apply(grads)
        self.save()
        return self.message()

    def save(self) -> None:
        if self.checkpoint is None:
            return
        self.checkpoint.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.checkpoint.with_suffix(self.checkpoint.suffix + ".tmp")
        torch.save(self.va.state(), tmp)
        os.replace(tmp, self.checkpoint)


class VirtualAgentConfig(bus.BusConfig):
    checkpoint: str | None = Field(None, description="checkpoint file: loaded at start if present, written on change")
    inputs: int = Field(SIZE, ge=1, description="state size the nets take (7: own state; 63: JL)")


def serve(cfg: VirtualAgentConfig, node: bus.Node) -> None:
    info = node.fetch_info()
    store = WeightStore(SirlConfig.model_validate(info.config), cfg.inputs, info.seed,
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
        store.save()


def main(argv: list[str] | None = None) -> int:
    cfg = bus.parse_config(VirtualAgentConfig, argv, "python -m virtual_agent", __doc__.split("\n\n")[0])
    return bus.run_node("virtual_agent", cfg, lambda node: serve(cfg, node))
