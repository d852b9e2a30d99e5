"""Property tests on random small grids, shapes, configs and policies: the invariants of
one step (docs/design.md §2), a slow per-agent reference of conflict avoidance and move resolution,
and seeding (same seed, same trajectory; another seed, another one)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sim.methods import make_policy
from sim.simulator import Simulator
from step import rng, rules
from step.config import MediumConfig, SensingConfig, SirlConfig
from step.shapes import Shape
from step.view import View

SETTINGS = settings(max_examples=75, deadline=None, suppress_health_check=[HealthCheck.too_slow])
OFFSETS = {
    "moore": [(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if (dr, dc) != (0, 0)],
    "von_neumann": [(-1, 0), (0, 1), (1, 0), (0, -1)],
    "none": [],
}


@dataclass
class UniformPolicy:
    """Random priorities from a few levels (so ties happen) and uniform actions, drawn from
    (own seed ^ run seed, agent, step) so that a rerun, or the run in another batch, draws
    the same."""

    seed: int
    neighbourhood: str

    def decide(self, view: View):
        key = view.seeds ^ np.uint64(self.seed)
        level = rng.per_agent(key, view.ids, view.step, rng.CENTRAL)
        act = rng.per_agent(key, view.ids, view.step, rng.ACTION)
        return np.floor(level * 3), np.minimum((act * 5).astype(np.int64), 4)


@st.composite
def worlds(draw, min_side: int = 3, max_side: int = 7):
    h, w = draw(st.integers(min_side, max_side)), draw(st.integers(min_side, max_side))
    bits = np.array(draw(st.lists(st.booleans(), min_size=h * w, max_size=h * w))).reshape(h, w)
    bits.flat[draw(st.integers(0, h * w - 1))] = True
    if bits.all():
        bits.flat[draw(st.integers(0, h * w - 1))] = False
    cfg = SirlConfig(
        medium=MediumConfig(
            a1=draw(st.floats(0.1, 3)),
            b1=draw(st.floats(0.05, 0.95)),
            diffusion=draw(st.floats(0, 1)),
            decay=draw(st.floats(0, 0.95)),
        ),
        sensing=SensingConfig(radius=draw(st.integers(1, 3)), c1=draw(st.sampled_from([0.25, 0.05, 1e-3]))),
    )
    return Shape("prop", bits), cfg


policies = st.one_of(
    st.sampled_from(["dc", "cs", "oracle", "random"]).map(make_policy),
    st.builds(UniformPolicy, st.integers(0, 2**31), st.sampled_from(["moore", "von_neumann", "none"])),
)


def reference_winners(pos, priority, ids, alive, neighbourhood) -> np.ndarray:
    """Conflict avoidance agent by agent: silent when any alive neighbour outranks it."""
    out = alive.copy()
    for r in range(pos.shape[0]):
        for a in np.flatnonzero(alive[r]):
            for b in np.flatnonzero(alive[r]):
                if b != a and tuple(pos[r, b] - pos[r, a]) in OFFSETS[neighbourhood]:
                    if priority[r, b] > priority[r, a] or (priority[r, b] == priority[r, a] and ids[b] < ids[a]):
                        out[r, a] = False
    return out


def reference_moves(pos, action, priority, ids, alive, grid) -> np.ndarray:
    """Move resolution claim by claim: a free-at-start target on the grid, best claimant wins."""
    new = pos.copy()
    for r in range(pos.shape[0]):
        taken = {tuple(p) for p, a in zip(pos[r], alive[r]) if a}
        claims: dict[tuple, list[int]] = {}
        for a in np.flatnonzero(alive[r]):
            if action[r, a] == rules.STOP:
                continue
            t = tuple(pos[r, a] + rules.MOVES[action[r, a]])
            if 0 <= t[0] < grid[0] and 0 <= t[1] < grid[1] and t not in taken:
                claims.setdefault(t, []).append(a)
        for t, who in claims.items():
            best = max(who, key=lambda a: (priority[r, a], -ids[a]))
            new[r, best] = t
    return new


@SETTINGS
@given(worlds(), policies, st.integers(1, 3), st.integers(0, 2**40), st.integers(1, 12))
def test_step_invariants(world, policy, runs, seed, steps) -> None:
    shape, cfg = world
    sim = Simulator(shape, cfg, np.arange(seed, seed + runs))
    n, grid = shape.agents, shape.grid
    for _ in range(steps):
        view = sim.sense()
        before_ph = sim.pheromone.copy()
        priority, action = policy.decide(view)
        out = sim.advance(view, priority, action, policy.neighbourhood)
        # the reference agrees with the vectorised rules
        acted = reference_winners(view.pos, priority, sim.ids, view.alive, policy.neighbourhood)
        np.testing.assert_array_equal(out.acted, acted)
        expect = reference_moves(view.pos, np.where(acted, action, rules.STOP), priority, sim.ids, view.alive, grid)
        np.testing.assert_array_equal(out.pos, expect)
        # agents conserved, on the grid, one per cell, at most one cell per step
        assert sim.pos.shape == (runs, n, 2) and sim.alive.all()
        assert ((sim.pos >= 0) & (sim.pos < np.array(grid))).all()
        cells = sim.pos[..., 0] * grid[1] + sim.pos[..., 1]
        assert all(len(np.unique(c)) == n for c in cells)
        step = np.abs(out.pos - out.prev_pos).sum(axis=-1)
        np.testing.assert_array_equal(step, out.moved.astype(int))
        assert not (out.moved & ~out.acted).any()
        # the medium stays non-negative and finite; free cells only gain
        assert np.isfinite(sim.pheromone).all() and (sim.pheromone >= 0).all()
        free = sim.occ == rules.EMPTY
        assert (sim.pheromone[free] >= before_ph[free] - 1e-12).all()
        # SI is the share of agents in the labeled area
        assert ((out.si >= 0) & (out.si <= 1)).all()
        np.testing.assert_allclose(out.si, shape.labeled[sim.pos[..., 0], sim.pos[..., 1]].mean(axis=-1))


def _trajectory(shape, cfg, seeds, policy_factory, steps):
    sim = Simulator(shape, cfg, seeds)
    traj = sim.run(policy_factory(), steps, record=True)
    return traj, sim.pheromone


@SETTINGS
@given(
    worlds(), st.sampled_from(["dc", "cs", "oracle", "random", "uniform"]), st.integers(0, 2**40), st.integers(1, 10)
)
def test_same_seed_same_trajectory(world, name, seed, steps) -> None:
    shape, cfg = world
    factory = (lambda: UniformPolicy(seed % 1000, "moore")) if name == "uniform" else (lambda: make_policy(name))
    a, pa = _trajectory(shape, cfg, [seed, seed + 1], factory, steps)
    b, pb = _trajectory(shape, cfg, [seed, seed + 1], factory, steps)
    np.testing.assert_array_equal(a.frames, b.frames)
    np.testing.assert_array_equal(a.si, b.si)
    np.testing.assert_array_equal(a.moves, b.moves)
    np.testing.assert_array_equal(pa, pb)
    # a run does not depend on the other runs it is batched with
    c, pc = _trajectory(shape, cfg, [seed + 1], factory, steps)
    np.testing.assert_array_equal(a.frames[1], c.frames[0])
    np.testing.assert_array_equal(pa[1], pc[0])


@SETTINGS
@given(worlds(min_side=4), st.integers(0, 2**40), st.integers(1, 2**20))
def test_different_seed_different_trajectory(world, seed, delta) -> None:
    """Random walks of >= 3 agents over 12 steps: two seeds give the same trajectory with a
    probability far below anything a test run can meet."""
    shape, cfg = world
    if not 3 <= shape.agents <= shape.labeled.size // 2:
        labeled = np.zeros(shape.grid, bool)
        labeled.flat[:3] = True
        shape = Shape("three", labeled)
    a, _ = _trajectory(shape, cfg, [seed], lambda: make_policy("random"), 12)
    b, _ = _trajectory(shape, cfg, [seed + delta], lambda: make_policy("random"), 12)
    assert not np.array_equal(a.frames, b.frames)


@SETTINGS
@given(st.integers(0, 2**63), st.integers(0, 2**20), st.integers(0, 10**6), st.integers(1, 4))
def test_rng_depends_on_every_key(seed, agent, step, stream) -> None:
    u = rng.uniform(seed, agent, step, stream)
    assert 0.0 <= float(u) < 1.0
    assert float(rng.uniform(seed, agent, step, stream)) == float(u)
    others = [
        rng.uniform(seed ^ 1, agent, step, stream),
        rng.uniform(seed, agent + 1, step, stream),
        rng.uniform(seed, agent, step + 1, stream),
        rng.uniform(seed, agent, step, stream % 4 + 1),
    ]
    assert all(float(o) != float(u) for o in others[:3])
    if stream % 4 + 1 != stream:
        assert float(others[3]) != float(u)


@SETTINGS
@given(
    st.lists(st.integers(0, 2**63), min_size=1, max_size=4), st.integers(1, 6), st.integers(0, 10**6), st.integers(1, 4)
)
def test_per_agent_draws_are_each_agents_own(seeds, agents, step, stream) -> None:
    """rng.per_agent (View.uniform) is (R, N) of the one-agent draws (seed, id, step)."""
    ids = np.arange(agents, dtype=np.int64) * 3
    u = rng.per_agent(np.asarray(seeds, dtype=np.uint64), ids, step, stream)
    assert u.shape == (len(seeds), agents)
    for r, seed in enumerate(seeds):
        for n, agent in enumerate(ids):
            assert u[r, n] == float(rng.uniform(seed, agent, step, stream))


@SETTINGS
@given(
    seed=st.integers(0, 2**64 - 1),
    agent=st.integers(0, 2**31),
    step=st.integers(0, 2**40),
    stream=st.sampled_from([rng.ATTRACTOR, rng.ACTION, rng.START, rng.CENTRAL]),
)
def test_one_draw_is_the_vectorised_draw_bit_for_bit(seed, agent, step, stream):
    """An agent process draws alone (Python ints), the simulator for all agents at once (numpy
    uint64): the same numbers, or the backends would part."""
    alone = rng.per_agent(np.array([seed], np.uint64), np.array([agent]), step, stream)
    batch = rng.per_agent(np.array([seed, 1], np.uint64), np.array([agent, 0]), step, stream)[:1, :1]
    assert alone.shape == (1, 1) and alone.tobytes() == batch.tobytes()
