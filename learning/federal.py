"""Federal averaging, the maths of the virtual agent (eqs. 10-11): average the gradients of the N_t participating
agents, then momentum SGD, v <- rho v - lr mean_i(g_i), theta <- theta + v. With `max_norm`
the mean is first scaled down to that norm when it is longer (train.max_grad_norm): without
it a training run diverged to NaN (docs/sirl-recipe-lab.md).

Parameters carry a version that grows by one per update, so a late joiner or a bus
subscriber can tell stale weights from fresh ones. virtual_agent.core serves this class.
WeightAverage keeps the mean of snapshots of the nets: the nets an offline training run
deploys (train.average_from).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

from step.config import TrainConfig


class FederalAverager:
    """The master copy of the nets and the momentum step on the mean of the agents' gradients."""

    def __init__(
        self,
        params: Mapping[str, torch.Tensor],
        lr: float,
        momentum: float,
        version: int = 0,
        max_norm: float | None = None,
    ):
        self.params = {k: v.detach().clone() for k, v in params.items()}
        self.velocity = {k: torch.zeros_like(v) for k, v in self.params.items()}
        self.lr, self.momentum, self.version, self.max_norm = lr, momentum, version, max_norm

    @classmethod
    def for_training(cls, params: Mapping[str, torch.Tensor], train: TrainConfig) -> FederalAverager:
        return cls(params, train.lr, train.momentum, max_norm=train.max_grad_norm)

    def apply(self, grads: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
        """One federal update from the gradients of the participating agents. A parameter no
        agent sent is one its loss does not reach (the Evaluation session trains V_e only): its
        gradient is zero, and with no participant at all the whole mean is; momentum still
        moves every parameter, as in the in-process trainer."""
        for i, g in enumerate(grads):
            if unknown := sorted(set(g) - set(self.params)):
                raise ValueError(f"gradient of agent #{i} has unknown parameter {unknown[0]!r}")
        names = {k for g in grads for k in g}
        mean = {}
        for name, theta in self.params.items():
            missing = [i for i, g in enumerate(grads) if name not in g]
            if name in names and missing:
                raise ValueError(f"gradient of agent #{missing[0]} lacks parameter {name!r}")
            mean[name] = (
                torch.stack([g[name].to(theta.dtype) for g in grads]).mean(dim=0)
                if name in names
                else torch.zeros_like(theta)
            )
        return self.step(mean)

    def step(self, mean: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Momentum SGD on an already averaged gradient (the in-process trainer computes
        the mean over agents in one backward pass, which is the same quantity)."""
        for name, theta in self.params.items():
            if mean[name].shape != theta.shape:
                raise ValueError(
                    f"gradient for {name!r} has shape {tuple(mean[name].shape)}, parameter {tuple(theta.shape)}"
                )
        scale = 1.0
        if self.max_norm is not None:
            norm = float(
                torch.sqrt(sum(((g.double() ** 2).sum() for g in mean.values()), torch.zeros((), dtype=torch.float64)))
            )
            scale = min(1.0, self.max_norm / max(norm, 1e-12))
        for name, theta in self.params.items():
            self.velocity[name].mul_(self.momentum).sub_(self.lr * scale * mean[name])
            theta.add_(self.velocity[name])
        self.version += 1
        return self.params

    def state(self) -> dict:
        return {"params": self.params, "velocity": self.velocity, "version": self.version}

    def load_state(self, state: dict) -> None:
        for key in ("params", "velocity"):
            if set(state[key]) != set(self.params):
                raise ValueError(f"checkpoint {key} hold {sorted(state[key])}, the nets need {sorted(self.params)}")
            for name, value in state[key].items():
                if value.shape != self.params[name].shape:
                    raise ValueError(
                        f"checkpoint {key}[{name!r}] has shape {tuple(value.shape)}, "
                        f"the nets need {tuple(self.params[name].shape)}"
                    )
        self.params = {k: v.clone() for k, v in state["params"].items()}
        self.velocity = {k: v.clone() for k, v in state["velocity"].items()}
        self.version = int(state["version"])


class WeightAverage:
    """Stochastic weight averaging (Izmailov et al., 2018): the running mean of snapshots of
    the nets, taken every train.average_every rounds of the last rounds of a training run.
    Online A2C keeps circling a good policy (the held-out SI of one run swings by a point or
    two from one test to the next, and which test scores best on "4" says nothing about the
    other shapes); the mean of the late snapshots sits nearer the middle of that circle."""

    def __init__(self, params: Mapping[str, torch.Tensor] | None = None, count: int = 0):
        self.params = {k: v.detach().clone() for k, v in (params or {}).items()}
        self.count = count

    def fold(self, params: Mapping[str, torch.Tensor]) -> None:
        self.count += 1
        if self.count == 1:
            self.params = {k: v.detach().clone() for k, v in params.items()}
            return
        for k, v in params.items():
            self.params[k] += (v.detach() - self.params[k]) / self.count

    def state(self) -> dict:
        return {"params": self.params, "count": self.count}
