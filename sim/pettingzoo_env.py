"""The swarm as a PettingZoo ParallelEnv: one run (R = 1) of sim.simulator.Simulator, so
that outside multi-agent RL code can train on exactly the project's rules.

- agents: "agent_<id>", one per swarm member; none leaves before the episode ends.
- observation: the 7-number local state (step/state.py), a float32 Box: bits in [0, 1],
  the attractor offset within +-radius / net.offset_scale (+-4 by default).
- action: Discrete(5), Up, Right, Down, Left, Stop (step.rules); an agent missing from the
  actions dict stops.
- reward: eq. 9's approach reward toward the attractor of the observation the action was
  taken on, plus `si_weight` times the agent's own share of N * dSI (+1 entering the shape,
  -1 leaving it), weights from cfg.reward.
- conflict avoidance: off by default (every agent acts); `neighbourhood="moore"` or
  `"von_neumann"` keeps only the agents whose priority beats every neighbour's.
- priorities: they decide conflict avoidance and two claims on one cell (the higher wins,
  ties go to the lower agent id). Default rule "table_iv": the paper's hand-set Table IV
  priority (the DC baseline's), which lets crowded and placed agents yield. "id": all equal,
  so the lower id always wins. A callable View -> (1, N) or (N,) array is used as given.
  Set per env (`priority=`) or per episode (`reset(options={"priority": ...})`).
- episode: terminated when SI reaches 1.0, truncated at cfg.steps steps.
- seeding: reset(seed=s) plays run seed s, exactly the run `Simulator(shape, cfg, [s])`
  plays; later resets without a seed play s + 1, s + 2, ... (like deploy.evaluate's runs;
  after SEED_MAX, 0), each of them one that reset(seed=...) takes.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from learning.handset import table_iv_priority
from sim.simulator import Simulator
from step import rules
from step.config import Neighbourhood, SirlConfig
from step.rng import SEED_MAX
from step.shapes import Shape, load_shape, validate
from step.state import SIZE
from step.view import View

PriorityRule = Callable[[View], np.ndarray]


def id_priority(view: View) -> np.ndarray:
    """Every priority equal: the tie rule (lower agent id first) decides."""
    return np.zeros(view.alive.shape)


PRIORITIES: dict[str, PriorityRule] = {"table_iv": table_iv_priority, "id": id_priority}


class SirlParallelEnv(ParallelEnv):
    metadata: dict[str, Any] = {"name": "sirl_swarm_v0", "render_modes": ["ansi"], "is_parallelizable": True}

    def __init__(
        self,
        shape: str | Shape = "4",
        cfg: SirlConfig | None = None,
        neighbourhood: Neighbourhood | None = None,
        priority: str | PriorityRule = "table_iv",
        render_mode: str | None = None,
        mnist_dir: str | Path | None = None,
    ):
        self.shape = validate(shape) if isinstance(shape, Shape) else load_shape(shape, mnist_dir)
        self.cfg = cfg or SirlConfig()
        if neighbourhood not in (None, *rules.NEIGHBOURHOODS):
            raise ValueError(f"neighbourhood {neighbourhood!r}: use one of {sorted(rules.NEIGHBOURHOODS)} or None")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode {render_mode!r}: only 'ansi' is supported")
        self.neighbourhood: Neighbourhood = neighbourhood or "none"
        self.render_mode = render_mode
        self._default_priority = self._rule(priority)
        self.possible_agents = [f"agent_{i}" for i in range(self.shape.agents)]
        self.agent_name_mapping = {name: i for i, name in enumerate(self.possible_agents)}
        self.agents: list[str] = []
        reach = self.cfg.sensing.radius / self.cfg.net.offset_scale  # the farthest attractor offset
        low = np.array([0, 0, 0, 0, -reach, -reach, 0], dtype=np.float32)
        box = spaces.Box(low, np.where(low < 0, reach, 1).astype(np.float32), (SIZE,), np.float32)
        self._obs_spaces = {a: box for a in self.possible_agents}
        self._act_spaces = {a: spaces.Discrete(5) for a in self.possible_agents}
        self._next_seed: int | None = None
        self.sim: Simulator | None = None
        self.view: View | None = None

    @staticmethod
    def _rule(priority: str | PriorityRule) -> PriorityRule:
        if callable(priority):
            return priority
        if priority not in PRIORITIES:
            raise ValueError(f"priority {priority!r}: use one of {sorted(PRIORITIES)} or a callable(View)")
        return PRIORITIES[priority]

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        return self._act_spaces[agent]

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:  # checked first: a refused seed leaves the env as it was
            if not _integer(seed) or not 0 <= seed <= SEED_MAX:
                raise ValueError(f"seed {seed!r}: an integer from 0 to {SEED_MAX}")
            self._next_seed = int(seed)
            for i, agent in enumerate(self.possible_agents):
                self._act_spaces[agent].seed(int(seed) * 1_000_003 + i)
        elif self._next_seed is None:
            entropy = np.random.SeedSequence().entropy  # an int when none is given (numpy's stub is wider)
            assert isinstance(entropy, int)
            self._next_seed = int(entropy % (SEED_MAX + 1))  # a seed reset(seed=...) takes back
        run_seed, self._next_seed = self._next_seed, (self._next_seed + 1) % (SEED_MAX + 1)
        options = options or {}
        self._priority = self._rule(options["priority"]) if "priority" in options else self._default_priority
        self.sim = Simulator(self.shape, self.cfg, [run_seed])
        self.agents = self.possible_agents[:]
        self.view = self.sim.sense()
        si = float(self.sim.si()[0])
        return self._observations(), {a: {"si": si, "seed": run_seed} for a in self.agents}

    def step(self, actions: dict[str, int]):
        if not self.agents:
            raise RuntimeError("the episode is over (or never started): call reset()")
        if not isinstance(actions, Mapping):
            raise TypeError(f"actions: a dict of agent name -> action, not a {type(actions).__name__}")
        action = np.full((1, self.shape.agents), rules.STOP, dtype=np.int64)
        for agent, act in actions.items():
            if agent not in self.agent_name_mapping:
                raise KeyError(f"unknown agent {agent!r}")
            if not _integer(act) or not 0 <= act < 5:  # 2.7, "3" or True are no action
                raise ValueError(f"{agent}: action {act!r} is not in Discrete(5)")
            action[0, self.agent_name_mapping[agent]] = int(act)
        assert self.sim is not None and self.view is not None  # agents: reset() made them
        view, cfg = self.view, self.cfg
        priority = np.asarray(self._priority(view), dtype=np.float64)
        if priority.size != self.shape.agents:
            raise ValueError(f"priority: the rule gave {priority.size} values for {self.shape.agents} agents")
        if not np.isfinite(priority).all():
            raise ValueError("priority: the rule gave NaN or infinite values")
        priority = priority.reshape(1, -1)
        out = self.sim.advance(view, priority, action, self.neighbourhood)
        reward = rules.medium_reward(
            out.prev_pos,
            out.pos,
            view.attractor,
            view.has_attractor,
            out.was_in,
            out.now_in,
            cfg.sensing.radius,
            cfg.reward,
        )
        self.view = self.sim.sense()
        si = float(out.si[0])
        terminated = si >= 1.0
        truncated = self.sim.t >= cfg.steps and not terminated
        agents = self.agents
        obs = self._observations()
        rewards = {a: float(reward[0, i]) for i, a in enumerate(agents)}
        infos = {
            a: {
                "si": si,
                "acted": bool(out.acted[0, i]),
                "moved": bool(out.moved[0, i]),
                "priority": float(priority[0, i]),
            }
            for i, a in enumerate(agents)
        }
        terms = dict.fromkeys(agents, terminated)
        truncs = dict.fromkeys(agents, truncated)
        if terminated or truncated:
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def _observations(self) -> dict[str, np.ndarray]:
        assert self.view is not None
        state = self.view.state[0]
        return {a: state[i].copy() for i, a in enumerate(self.possible_agents)}

    def render(self) -> str | None:
        """ANSI text: '#' a free labeled cell, '.' a free cell, 'O' an agent in the shape,
        'x' an agent outside it."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without render_mode='ansi'")
            return None
        if self.sim is None:
            return "(not reset)"
        chars = np.where(self.shape.labeled, "#", ".").astype("<U1")
        pos = self.sim.pos[0]
        inside = rules.on_labeled(self.shape.labeled, pos)
        chars[pos[:, 0], pos[:, 1]] = np.where(inside, "O", "x")
        head = f"step {self.sim.t}/{self.cfg.steps}  SI {float(self.sim.si()[0]):.3f}"
        return "\n".join([head, *("".join(row) for row in chars)])

    def close(self) -> None:
        pass


def parallel_env(**kwargs) -> SirlParallelEnv:
    """PettingZoo's conventional constructor name."""
    return SirlParallelEnv(**kwargs)


def _integer(value: Any) -> bool:
    """An int or a numpy integer, not a bool (a 0-d integer array counts as one)."""
    return (isinstance(value, (int, np.integer)) and not isinstance(value, bool)) or (
        isinstance(value, np.ndarray) and value.shape == () and np.issubdtype(value.dtype, np.integer)
    )
