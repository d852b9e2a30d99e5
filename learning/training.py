"""Federal training of the learned methods: the paper's Algorithm 1, in-process.

Each round draws `train.runs` recorded configurations of the sample set and plays two
sessions from them, side by side as R runs:
  1. Evaluation session (variants with an Evaluation Module): the Behavior Module is frozen
     and greedy, every agent acts, and V_e learns the target r~ + gamma2 V_e'(s').
  2. Behavior session: the Evaluation Module is frozen and gives the priorities of conflict
     avoidance, actions are sampled, and the policy and V_b learn by one-step A2C with the
     target net V_b' (losses 6-8).
Both learn from the same per-agent reward (step.rules.medium_reward): eq. 9's approach
reward (inside the shape only for the step that reaches the attractor), plus si_weight times
the agent's own share of N * dSI (+1 entering the shape, -1 leaving it; SI is a sum over
agents, so the shares add up exactly to the global reward), less a cost per move; or
Table II's reward for the -O variants. With synchronous moves a priority that only sees dSI
ranks a blocked agent with one that can make room, and the edge of the shape deadlocks
(docs/parameters.md).
A run's session ends at t_max steps or as soon as its global reward (dSI since the start of
the session) is positive. Learning is online: after every step, the agents that acted in it
each compute the gradient of their loss; the mean of those gradients, which the virtual
agent applies with momentum (eqs. 10-11), is the gradient of the mean of their losses,
computed here in one backward pass. Over the bus (deploy/run_swarm.py --train) the same
functions run in each agent process and the virtual agent averages what they send.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from learning import window
from learning.federal import FederalAverager
from learning.learned import Variant, inputs
from learning.nets import Brain
from step import rules
from step.config import SirlConfig
from step.sessions import Kind
from step.view import View


@dataclass
class Step:
    """One step of a session, every run and agent: (R, N, ...) tensors."""

    x: torch.Tensor  # inputs
    action: torch.Tensor
    reward: torch.Tensor
    x_next: torch.Tensor
    mask: torch.Tensor  # the agent acted in a run whose session is still going


def step_reward(variant: Variant, cfg: SirlConfig, view, pos, now_in, dsi) -> np.ndarray:
    """Each agent's reward for the step it took from `view` to `pos` (see the module
    docstring); `dsi` (R,) is the step's change of SI, which only Table II reads; sirl-w learns
    from learning.window.reward."""
    if variant.window:
        return window.reward(view, pos, now_in, cfg)
    if variant.stigmergy:
        return rules.medium_reward(
            view.pos, pos, view.attractor, view.has_attractor, view.inside, now_in, view.radius, cfg.reward
        )
    return rules.table2_reward(view.inside, now_in, np.asarray(dsi, dtype=np.float64).reshape(-1), cfg.reward)


def gradients(brain: Brain, loss: torch.Tensor) -> dict[str, torch.Tensor]:
    """The gradient of `loss` for every trainable parameter that has one."""
    params = brain.trainable()
    for p in params.values():
        p.grad = None
    loss.backward()
    return {k: p.grad.detach().clone() for k, p in params.items() if p.grad is not None}


def mean_over_agents(loss: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of the per-agent losses over the agents that took part in the step."""
    return (loss * mask).sum() / mask.sum().clamp(min=1)


def evaluation_loss(brain: Brain, s: Step, gamma2: float) -> torch.Tensor:
    with torch.no_grad():
        target = s.reward + gamma2 * brain.v_e_target(s.x_next).squeeze(-1)
    value = brain.v_e(s.x).squeeze(-1)
    return mean_over_agents((value - target) ** 2, s.mask)


def behavior_loss(brain: Brain, s: Step, gamma: float, entropy: float) -> torch.Tensor:
    with torch.no_grad():
        target = s.reward + gamma * brain.v_b_target(s.x_next).squeeze(-1)
    value = brain.v_b(s.x).squeeze(-1)
    logp = torch.log_softmax(brain.policy(s.x), dim=-1)
    advantage = (target - value).detach()
    chosen = logp.gather(-1, s.action.unsqueeze(-1)).squeeze(-1)
    ent = -(logp.exp() * logp).sum(dim=-1)
    loss = -chosen * advantage - entropy * ent + 0.5 * (target - value) ** 2
    return mean_over_agents(loss, s.mask)


def federal_step(brain: Brain, va: FederalAverager, loss: torch.Tensor) -> None:
    """Average the agents' gradients (one backward pass) and apply the virtual agent's step;
    every agent then holds the new parameters."""
    grads = gradients(brain, loss)
    params = brain.trainable()
    new = va.step({k: grads.get(k, torch.zeros_like(p)) for k, p in params.items()})
    brain.load_trainable(new)


@dataclass
class Took:
    """What an agent remembers of the step it just took, to learn from once it sees the result."""

    step: int
    kind: Kind
    view: View
    action: int
    acted: bool
    si: float


class Learner:
    """One agent's side of federal training over the bus: from the step it took and the view
    after it, the gradient of its own loss, the in-process trainer's loss for one agent of
    one run (R = N = 1). An agent that did not act sends no gradient."""

    def __init__(self, brain: Brain, variant: Variant, cfg: SirlConfig):
        self.brain, self.variant, self.cfg = brain, variant, cfg

    def took(self, step: int, kind: Kind, view: View, action: int, acted: bool, si: float) -> Took:
        return Took(step, kind, view, action, acted, si)

    def gradient(self, took: Took, view: View, si: float) -> dict[str, torch.Tensor] | None:
        if not took.acted:
            return None
        reward = step_reward(self.variant, self.cfg, took.view, view.pos, view.inside, np.array([si - took.si]))
        s = Step(
            torch.from_numpy(inputs(took.view, self.variant)),
            torch.tensor([[took.action]]),
            torch.from_numpy(reward).float(),
            torch.from_numpy(inputs(view, self.variant)),
            torch.ones(1, 1),
        )
        tc = self.cfg.train
        loss = (
            evaluation_loss(self.brain, s, tc.gamma2)
            if took.kind == Kind.EVALUATION
            else behavior_loss(self.brain, s, tc.gamma, tc.entropy)
        )
        return gradients(self.brain, loss)
