"""Federal training of the learned methods: the paper's Algorithm 1, in-process.

Each round draws `train.runs` recorded configurations of the sample set and plays two
sessions from them, side by side as R runs:
  1. Evaluation session (variants with an Evaluation Module): the Behavior Module is frozen
     and greedy, every agent acts, and V_e learns the target r~ + gamma2 V_e'(s').
  2. Behavior session: the Evaluation Module is frozen and gives the priorities of conflict
     avoidance, actions are sampled, and the policy and V_b learn by one-step A2C with the
     target net V_b' (losses 6-8).
Both learn from the same per-agent reward: eq. 9's approach reward plus si_weight times the
agent's own share of N * dSI (+1 entering the shape, -1 leaving it; SI is a sum over
agents, so the shares add up exactly to the global reward), or Table II's reward for the
-O variants. With synchronous moves a priority that only sees dSI ranks a blocked agent
with one that can make room, and the edge of the shape deadlocks (docs/parameters.md).
A run's session ends at t_max steps or as soon as its global reward (dSI since the start of
the session) is positive. Learning is online: after every step, the agents that acted in it
each compute the gradient of their loss; the mean of those gradients, which the virtual
agent applies with momentum (eqs. 10-11), is the gradient of the mean of their losses,
computed here in one backward pass.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch

from agent.learned import LearnedPolicy, Variant, inputs
from agent.nets import Brain
from deploy.samples import Samples
from virtual_agent.federal import VirtualAgent
from world import rules
from world.config import SirlConfig
from world.shapes import Shape
from world.simulator import Simulator

TEST_SEED = 1_000_000  # held-out starts: the sample set is drawn from seeds below this


@dataclass
class Step:
    """One step of a session, every run and agent: (R, N, ...) tensors."""

    x: torch.Tensor       # inputs
    action: torch.Tensor
    reward: torch.Tensor
    x_next: torch.Tensor
    mask: torch.Tensor    # the agent acted in a run whose session is still going


def play(brain: Brain, variant: Variant, shape: Shape, cfg: SirlConfig, seeds, start, pheromone,
         evaluation: bool) -> Iterator[Step]:
    """One session from recorded configurations, a step at a time (see the module
    docstring); the caller learns from each step before the next is played."""
    sim = Simulator(shape, cfg, seeds, start=start, pheromone=pheromone)
    policy = LearnedPolicy(brain, variant, greedy=evaluation)
    neighbourhood = "none" if evaluation else variant.neighbourhood
    si0 = prev_si = sim.si()
    done = np.zeros(len(sim.seeds), dtype=bool)
    view = sim.sense()
    x = inputs(view, variant)
    for _ in range(cfg.train.t_max):
        priority, action = policy.decide(view)
        out = sim.advance(view, priority, action, neighbourhood)
        if variant.stigmergy:
            approach = rules.approach_reward(out.prev_pos, out.pos, view.attractor, view.has_attractor,
                                             view.radius, cfg.reward)
            reward = approach + cfg.reward.si_weight * rules.si_share(out.was_in, out.now_in)
        else:
            reward = rules.table2_reward(out.was_in, out.now_in, out.si - prev_si, cfg.reward)
        view = sim.sense()
        x_next = inputs(view, variant)
        yield Step(torch.from_numpy(x), torch.from_numpy(action).long(), torch.from_numpy(reward).float(),
                   torch.from_numpy(x_next), torch.from_numpy(out.acted & ~done[:, None]).float())
        done |= out.si - si0 > 0
        prev_si = out.si
        x = x_next
        if done.all():
            return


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


def federal_step(brain: Brain, va: VirtualAgent, loss: torch.Tensor) -> None:
    """Average the agents' gradients (one backward pass) and apply the virtual agent's step;
    every agent then holds the new parameters."""
    params = brain.trainable()
    for p in params.values():
        p.grad = None
    loss.backward()
    mean = {k: (p.grad if p.grad is not None else torch.zeros_like(p)).detach() for k, p in params.items()}
    new = va.step(mean)
    with torch.no_grad():
        for k, p in params.items():
            p.copy_(new[k])


class Trainer:
    """Algorithm 1 for one variant; the round index seeds everything a round draws, so a
    resumed run repeats exactly what an uninterrupted one does."""

    def __init__(self, variant: Variant, cfg: SirlConfig, samples: Samples, shape: Shape, seed: int):
        self.variant, self.cfg, self.samples, self.shape, self.seed = variant, cfg, samples, shape, seed
        torch.manual_seed(seed)
        self.brain = Brain(variant.input_size, cfg.net)
        self.va = VirtualAgent(self.brain.trainable(), cfg.train.lr, cfg.train.momentum)
        self.round = 0

    def play_round(self) -> dict:
        tc = self.cfg.train
        draw = np.random.default_rng([self.seed, self.round])
        idx = draw.choice(len(self.samples), size=tc.runs, replace=False)
        seeds = draw.integers(0, TEST_SEED, size=tc.runs)
        args = (self.shape, self.cfg, seeds, self.samples.pos[idx], self.samples.pheromone[idx])
        row = {"round": self.round}
        if self.variant.evaluation:
            losses = [self._learn(evaluation_loss(self.brain, step, tc.gamma2))
                      for step in play(self.brain, self.variant, *args, evaluation=True)]
            row.update(eval_loss=float(np.mean(losses)), eval_steps=len(losses))
        losses = [self._learn(behavior_loss(self.brain, step, tc.gamma, tc.entropy))
                  for step in play(self.brain, self.variant, *args, evaluation=False)]
        row.update(behavior_loss=float(np.mean(losses)), behavior_steps=len(losses), version=self.va.version)
        self.round += 1
        if self.round % tc.target_period == 0:
            self.brain.sync_targets()
        return row

    def _learn(self, loss: torch.Tensor) -> float:
        federal_step(self.brain, self.va, loss)
        return float(loss.detach())

    def test(self, runs: int = 4, steps: int = 200) -> float:
        """Mean final SI of the greedy swarm from held-out random starts of the training shape."""
        sim = Simulator(self.shape, self.cfg, TEST_SEED + np.arange(runs))
        return float(sim.run(LearnedPolicy(self.brain, self.variant), steps).si[:, -1].mean())
