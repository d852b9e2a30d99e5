"""The Evaluation and Behavior modules without torch: the names and shapes of the nets'
parameters (learning.nets.Brain's, by construction) and their forward pass in numpy, for the
one agent of an agent process. A formation swarm's agents hold and use their nets through
this module alone, so their processes never import torch (docs/scaling.md, "Start-up")."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from step.config import NetConfig

ACTIONS = 5
NETS = {"v_e": 1, "policy": ACTIONS, "v_b": 1}  # each module's outputs, in Brain's order


def trainable_shapes(inputs: int, cfg: NetConfig) -> dict[str, tuple[int, ...]]:
    """Brain(inputs, cfg).trainable()'s names and shapes: every net an mlp of cfg.layers
    Linear + Tanh pairs and a last Linear (torch's Sequential numbers them 0, 2, 4, ...)."""
    out: dict[str, tuple[int, ...]] = {}
    for net, outputs in NETS.items():
        widths = [inputs] + [cfg.hidden] * cfg.layers + [outputs]
        for i, (w_in, w_out) in enumerate(zip(widths, widths[1:])):
            out[f"{net}.{2 * i}.weight"] = (w_out, w_in)
            out[f"{net}.{2 * i}.bias"] = (w_out,)
    return out


class OneRow:
    """V_e's and the policy's forward pass in numpy: on a (1, 7) input torch's dispatch costs
    several times the arithmetic (about 100 us a step against 20 us). Equal to the torch pass
    up to float32 rounding, as a one-row torch pass already is to the simulator's batched one:
    decisions compare outputs rounded to learning.learned.DECIMALS."""

    def __init__(self, inputs: int, cfg: NetConfig):
        self.inputs, self.cfg = inputs, cfg
        self.shapes = trainable_shapes(inputs, cfg)
        self.load({k: np.zeros(s, np.float32) for k, s in self.shapes.items()})

    def load(self, params: Mapping[str, np.ndarray]) -> None:
        """Take new parameters: every one of Brain.trainable()'s, by name."""
        self.params = {k: np.array(params[k], np.float32) for k in self.shapes}
        self.layers = [
            [(self.params[k].T.copy(), self.params[k[: -len("weight")] + "bias"]) for k in self._weights(net)]
            for net in ("v_e", "policy")
        ]

    def _weights(self, net: str) -> list[str]:
        return [k for k in self.shapes if k.startswith(net + ".") and k.endswith(".weight")]

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(priority (...,), logits (..., ACTIONS)) as float32, from x (..., inputs): mlp's
        layers, tanh between every two."""
        out = []
        for layers in self.layers:
            h = x
            for w, b in layers[:-1]:
                h = np.tanh(h @ w + b)
            out.append(h @ layers[-1][0] + layers[-1][1])
        return out[0][..., 0], out[1]
