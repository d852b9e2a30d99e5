"""The PettingZoo ParallelEnv (world/pettingzoo_env.py): PettingZoo's own API test, seeding,
equality with the simulator, rewards, termination, truncation and rendering."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from learning.handset import DC
from sim.central import Oracle
from sim.pettingzoo_env import SirlParallelEnv, parallel_env
from sim.simulator import Simulator
from step import rules
from step.config import RewardConfig, SirlConfig
from step.rng import SEED_MAX
from step.shapes import load_shape

GRID = "........\n.###....\n.#.#....\n.###..#.\n......#.\n........\n"


@pytest.fixture
def shape_spec(tmp_path: Path) -> str:
    path = tmp_path / "s.txt"
    path.write_text(GRID)
    return f"txt:{path}"


@pytest.mark.parametrize("neighbourhood", [None, "moore", "von_neumann"])
def test_parallel_api(shape_spec: str, neighbourhood) -> None:
    env = SirlParallelEnv(shape_spec, SirlConfig(steps=25), neighbourhood=neighbourhood, render_mode="ansi")
    parallel_api_test(env, num_cycles=40)


def test_parallel_api_paper_shape() -> None:
    parallel_api_test(parallel_env(shape="1", cfg=SirlConfig(steps=20), priority="id"), num_cycles=30)


def _play(env: SirlParallelEnv, seed: int, steps: int, action_seed: int = 0):
    obs, infos = env.reset(seed=seed)
    gen = np.random.default_rng(action_seed)
    history = [(obs, infos)]
    for _ in range(steps):
        actions = {a: int(gen.integers(5)) for a in env.agents}
        history.append(env.step(actions))
    return history


def _equal(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    return bool(np.array_equal(a, b))


def test_seeded_determinism(shape_spec: str) -> None:
    cfg = SirlConfig(steps=30)
    one = _play(SirlParallelEnv(shape_spec, cfg, neighbourhood="moore"), 7, 20)
    two = _play(SirlParallelEnv(shape_spec, cfg, neighbourhood="moore"), 7, 20)
    assert _equal(one, two)
    other = _play(SirlParallelEnv(shape_spec, cfg, neighbourhood="moore"), 8, 20)
    assert not _equal([h[0] for h in one[1:]], [h[0] for h in other[1:]])
    # reset(seed) replays, whatever happened before
    env = SirlParallelEnv(shape_spec, cfg, neighbourhood="moore")
    _play(env, 3, 5, action_seed=9)
    assert _equal(_play(env, 7, 20), one)


def test_resets_without_seed_count_up(shape_spec: str) -> None:
    env = SirlParallelEnv(shape_spec)
    assert env.reset(seed=11)[1]["agent_0"]["seed"] == 11
    assert env.reset()[1]["agent_0"]["seed"] == 12
    assert env.reset()[1]["agent_0"]["seed"] == 13
    assert env.reset(seed=SEED_MAX)[1]["agent_0"]["seed"] == SEED_MAX and env.reset()[1]["agent_0"]["seed"] == 0
    drawn = SirlParallelEnv(shape_spec).reset()[1]["agent_0"]["seed"]  # none given: one it takes back
    assert env.reset(seed=drawn)[1]["agent_0"]["seed"] == drawn  # it drew from 2**63 (refused by reset)


@pytest.mark.parametrize("seed", [-1, 2**32, 2**70, 1.5, True, "3"])
def test_a_refused_seed_leaves_the_env_as_it_was(shape_spec: str, seed) -> None:
    """reset(seed=-1) stored it before gymnasium refused it, and every later reset failed."""
    env = SirlParallelEnv(shape_spec)
    env.reset(seed=11)
    with pytest.raises(ValueError, match="an integer from 0 to 4294967295"):
        env.reset(seed=seed)
    assert env.reset()[1]["agent_0"]["seed"] == 12


@pytest.mark.parametrize("action", [2.7, "3", True, None, np.array([3]), float("nan"), float("inf"), 5, -1])
def test_an_action_not_in_the_space_is_refused_naming_the_agent(shape_spec: str, action) -> None:
    """int(act) took 2.7 as 2, "3" as 3 and True as 1, and gave bare TypeErrors for the rest."""
    env = SirlParallelEnv(shape_spec)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="agent_1: action .* is not in Discrete"):
        env.step({"agent_0": 4, "agent_1": action})
    env.step({"agent_0": np.int64(2), "agent_1": np.array(1)})  # numpy's integers are actions
    with pytest.raises(TypeError, match="a dict of agent name -> action, not a list"):
        env.step([4])


@pytest.mark.parametrize(
    "rule, why",
    [(lambda view: np.zeros(3), "gave 3 values for 10 agents"), (lambda view: np.full(10, np.nan), "NaN or infinite")],
)
def test_a_priority_rule_of_the_wrong_shape_or_nan_is_refused(shape_spec: str, rule, why) -> None:
    env = SirlParallelEnv(shape_spec)
    env.reset(seed=0, options={"priority": rule})
    with pytest.raises(ValueError, match=why):
        env.step({})


def test_matches_the_simulator() -> None:
    """DC's actions and Table IV priorities with Moore conflict avoidance: the env plays the
    run Simulator(shape, cfg, [seed]) plays with the DC policy."""
    shape, cfg, seed, steps = load_shape("4"), SirlConfig(), 5, 40
    traj = Simulator(shape, cfg, [seed]).run(DC(), steps, record=True)
    env = SirlParallelEnv(shape, cfg, neighbourhood="moore", priority="table_iv")
    obs, _ = env.reset(seed=seed)
    policy = DC()
    for t in range(steps):
        np.testing.assert_array_equal(env.sim.pos[0], traj.frames[0, t])
        assert np.array_equal(np.stack([obs[a] for a in env.possible_agents]), env.view.state[0])
        priority, action = policy.decide(env.view)
        obs, _, _, _, infos = env.step({a: int(action[0, i]) for i, a in enumerate(env.agents)})
        assert infos["agent_0"]["si"] == pytest.approx(traj.si[0, t])
        assert [infos[a]["priority"] for a in env.possible_agents] == priority[0].tolist()  # one Table IV
    np.testing.assert_array_equal(env.sim.pos[0], traj.frames[0, steps])


def test_rewards(shape_spec: str) -> None:
    """With rho1 = 0 the reward is si_weight * (+1 in, -1 out) less the move cost: without
    the cost its sum is si_weight * N * dSI. With si_weight = 0 and no move cost it is eq. 9
    toward the attractor of the observation acted on."""
    env = SirlParallelEnv(shape_spec, SirlConfig(reward=RewardConfig(rho1=0.0, si_weight=2.5, move_cost=0.5)))
    env.reset(seed=1)
    n = env.shape.agents
    gen = np.random.default_rng(1)
    si = env.sim.si()[0]
    moves = 0
    for _ in range(20):
        _, rew, _, _, infos = env.step({a: int(gen.integers(5)) for a in env.agents})
        without_cost = {a: r + 0.5 * infos[a]["moved"] for a, r in rew.items()}
        assert set(without_cost.values()) <= {-2.5, 0.0, 2.5}
        now = infos["agent_0"]["si"]
        assert sum(without_cost.values()) == pytest.approx(2.5 * n * (now - si))
        moves += sum(i["moved"] for i in infos.values())
        si = now
    assert moves > 0
    env = SirlParallelEnv(
        shape_spec, SirlConfig(reward=RewardConfig(rho1=3.0, si_weight=0.0, inside_approach="always", move_cost=0.0))
    )
    env.reset(seed=2)
    for _ in range(10):
        view = env.view
        prev = view.pos[0].copy()
        _, rew, _, _, _ = env.step({a: int(gen.integers(5)) for a in env.agents})
        new = env.sim.pos[0]
        for i, a in enumerate(env.possible_agents):
            expect = 0.0
            if view.has_attractor[0, i]:
                d0 = np.hypot(*(prev[i] - view.attractor[0, i])) / env.cfg.sensing.radius
                d1 = np.hypot(*(new[i] - view.attractor[0, i])) / env.cfg.sensing.radius
                expect = 3.0 * max(d0 - d1, 0.0)
            assert rew[a] == pytest.approx(expect)


def test_terminates_at_si_one(shape_spec: str) -> None:
    oracle, chosen = Oracle(), {}
    env = SirlParallelEnv(shape_spec, SirlConfig(steps=200), priority=lambda view: chosen["priority"])
    env.reset(seed=0)
    for t in range(200):  # noqa: B007 (t is read after the loop)
        chosen["priority"], action = oracle.decide(env.view)
        _, _, term, trunc, infos = env.step({a: int(action[0, i]) for i, a in enumerate(env.agents)})
        if any(term.values()):
            break
    assert all(term.values()) and not any(trunc.values()) and infos["agent_0"]["si"] == 1.0
    assert env.agents == [] and t < 199
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_truncates_at_cfg_steps(shape_spec: str) -> None:
    env = SirlParallelEnv(shape_spec, SirlConfig(steps=3))
    env.reset(seed=0)
    for _ in range(3):
        assert env.agents
        _, _, term, trunc, _ = env.step({})  # no action given: every agent stops
    assert all(trunc.values()) and not any(term.values()) and env.agents == []


def test_conflict_avoidance_option(shape_spec: str) -> None:
    env = SirlParallelEnv(shape_spec, neighbourhood="moore", priority="id")
    env.reset(seed=4)
    view = env.view
    _, _, _, _, infos = env.step({a: rules.UP for a in env.agents})
    expect = rules.winners(np.zeros((1, env.shape.agents)), env.sim.ids, view.block, view.alive, "moore")[0]
    assert [infos[a]["acted"] for a in env.possible_agents] == expect.tolist()
    # a priority from the reset options replaces the env's own
    env.reset(seed=4, options={"priority": lambda v: -v.ids.astype(float)})
    _, _, _, _, infos = env.step({a: rules.UP for a in env.agents})
    assert infos["agent_0"]["priority"] == 0.0 and infos["agent_1"]["priority"] == -1.0
    everyone = SirlParallelEnv(shape_spec)
    everyone.reset(seed=4)
    _, _, _, _, infos = everyone.step({a: rules.UP for a in everyone.agents})
    assert all(i["acted"] for i in infos.values())


def test_spaces_and_observations(shape_spec: str) -> None:
    env = SirlParallelEnv(shape_spec)
    obs, _ = env.reset(seed=0)
    assert env.possible_agents == [f"agent_{i}" for i in range(10)]
    for a in env.possible_agents:
        assert env.observation_space(a).contains(obs[a]) and obs[a].dtype == np.float32
        assert env.action_space(a).n == 5
    for _ in range(10):
        obs, *_ = env.step({a: env.action_space(a).sample() for a in env.agents})
        assert all(env.observation_space(a).contains(o) for a, o in obs.items())


def test_bad_input(shape_spec: str) -> None:
    env = SirlParallelEnv(shape_spec)
    env.reset(seed=0)
    with pytest.raises(KeyError, match="agent_99"):
        env.step({"agent_99": 0})
    with pytest.raises(ValueError, match="Discrete"):
        env.step({"agent_0": 5})
    with pytest.raises(ValueError, match="neighbourhood"):
        SirlParallelEnv(shape_spec, neighbourhood="hex")
    with pytest.raises(ValueError, match="priority"):
        SirlParallelEnv(shape_spec, priority="loudest")
    with pytest.raises(ValueError, match="render_mode"):
        SirlParallelEnv(shape_spec, render_mode="human")


def test_render_ansi(shape_spec: str) -> None:
    env = SirlParallelEnv(shape_spec, SirlConfig(steps=50), render_mode="ansi")
    env.reset(seed=0)
    env.step({})
    text = env.render()
    lines = text.splitlines()
    assert lines[0].startswith("step 1/50  SI ")
    assert len(lines) == 7 and all(len(row) == 8 for row in lines[1:])
    body = "".join(lines[1:])
    assert body.count("O") + body.count("x") == 10
    assert body.count("O") + body.count("#") == 10  # every labeled cell is either
    pos = env.sim.pos[0]
    for r, c in pos:
        assert lines[1 + r][c] in "Ox"
    with pytest.warns(UserWarning, match="render_mode"):
        assert SirlParallelEnv(shape_spec).render() is None
