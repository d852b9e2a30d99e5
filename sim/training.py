"""Federal training in-process (the paper's Algorithm 1, learning.training): sessions played
by the simulator, R runs side by side, with one federal update after every step.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator

import numpy as np
import torch

from learning.federal import FederalAverager, WeightAverage
from learning.learned import LearnedPolicy, Variant, inputs
from learning.nets import Brain
from learning.schedule import TEST_SEED, averages_at, round_draw, syncs_targets
from learning.training import Step, behavior_loss, evaluation_loss, federal_step, step_reward
from sim.samples import Samples
from sim.simulator import Simulator
from step.config import SirlConfig
from step.sessions import Kind, session_neighbourhood
from step.shapes import Shape


def play(
    brain: Brain, variant: Variant, shape: Shape, cfg: SirlConfig, seeds, start, pheromone, kind: Kind
) -> Iterator[Step]:
    """One session from recorded configurations, a step at a time (see the module
    docstring); the caller learns from each step before the next is played."""
    sim = Simulator(shape, cfg, seeds, start=start, pheromone=pheromone)
    policy = LearnedPolicy(brain, variant, greedy=kind == Kind.EVALUATION)
    neighbourhood = session_neighbourhood(variant.neighbourhood, kind)
    si0 = prev_si = sim.si()
    done = np.zeros(len(sim.seeds), dtype=bool)
    view = sim.sense()
    x = inputs(view, variant)
    for _ in range(cfg.train.t_max):
        priority, action = policy.decide(view)
        out = sim.advance(view, priority, action, neighbourhood)
        reward = step_reward(variant, cfg, view, out.pos, out.now_in, out.si - prev_si)
        view = sim.sense()
        x_next = inputs(view, variant)
        yield Step(
            torch.from_numpy(x),
            torch.from_numpy(action).long(),
            torch.from_numpy(reward).float(),
            torch.from_numpy(x_next),
            torch.from_numpy(out.acted & ~done[:, None]).float(),
        )
        done |= out.si - si0 > 0
        prev_si = out.si
        x = x_next
        if done.all():
            return


class Trainer:
    """Algorithm 1 for one variant; the round index seeds everything a round draws, so a
    resumed run repeats exactly what an uninterrupted one does."""

    def __init__(self, variant: Variant, cfg: SirlConfig, samples: Samples, shape: Shape, seed: int):
        self.variant, self.cfg, self.samples, self.shape, self.seed = variant, cfg, samples, shape, seed
        torch.manual_seed(seed)
        self.brain = Brain(variant.input_size, cfg.net)
        self.va = FederalAverager.for_training(self.brain.trainable(), cfg.train)
        self.average = WeightAverage()
        self.round = 0

    def play_round(self) -> dict:
        tc = self.cfg.train
        idx, seeds = round_draw(self.seed, self.round, len(self.samples), tc.runs)
        args = (self.shape, self.cfg, seeds, self.samples.pos[idx], self.samples.pheromone[idx])
        row: dict[str, float] = {"round": self.round}
        if self.variant.evaluation:
            losses = [
                self._learn(evaluation_loss(self.brain, step, tc.gamma2))
                for step in play(self.brain, self.variant, *args, kind=Kind.EVALUATION)
            ]
            row.update(eval_loss=float(np.mean(losses)), eval_steps=len(losses))
        losses = [
            self._learn(behavior_loss(self.brain, step, tc.gamma, tc.entropy))
            for step in play(self.brain, self.variant, *args, kind=Kind.BEHAVIOR)
        ]
        row.update(behavior_loss=float(np.mean(losses)), behavior_steps=len(losses), version=self.va.version)
        self.round += 1
        if syncs_targets(self.round, tc.target_period):
            self.brain.sync_targets()
        if averages_at(self.round, tc):
            self.average.fold(self.brain.trainable())
        return row

    def _learn(self, loss: torch.Tensor) -> float:
        federal_step(self.brain, self.va, loss)
        return float(loss.detach())

    def deployed(self) -> Brain:
        """The nets a checkpoint of this run deploys: the average of the snapshots so far, or
        the current nets before the first snapshot."""
        if not self.average.count:
            return self.brain
        brain = copy.deepcopy(self.brain)
        brain.load_trainable(self.average.params)
        return brain

    def test(self, runs: int = 16, steps: int = 200, deployed: bool = False) -> float:
        """Mean final SI of the greedy swarm from held-out random starts of the training shape,
        with the current nets or the deployed ones."""
        sim = Simulator(self.shape, self.cfg, TEST_SEED + np.arange(runs))
        brain = self.deployed() if deployed else self.brain
        return float(sim.run(LearnedPolicy(brain, self.variant), steps).si[:, -1].mean())
