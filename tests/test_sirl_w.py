"""sirl-w (learning.window): what it reads is local, its reward pays no back and forth, and the
bundled checkpoint forms a shape."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from learning import window
from learning.learned import VARIANTS, inputs
from sim.methods import get, make_policy
from sim.simulator import Simulator
from step import medium, rules
from step.config import SirlConfig
from step.grid import windows
from step.shapes import load_shape
from step.view import View

VARIANT = VARIANTS["sirl-w"]


def swarm(shape: str = "4", seeds=(0, 1), steps: int = 8) -> Simulator:
    sim = Simulator(load_shape(shape), SirlConfig(), list(seeds))
    policy = make_policy("sirl-w")
    for _ in range(steps):
        sim.step(policy)
    return sim


def test_input_size_and_registry():
    view = swarm().sense()
    x = inputs(view, VARIANT)
    assert x.shape == (2, view.pos.shape[1], VARIANT.input_size) and x.dtype == np.float32
    assert np.isfinite(x).all()
    method = get("sirl-w")
    assert method.one_agent and method.checkpoint is not None and method.checkpoint.is_file()


def test_depth_is_one_at_the_outer_edge_and_grows_inward():
    labeled = load_shape("8").labeled
    depth = window.depth_map(labeled)
    assert (depth[~labeled] == 0).all() and (depth[labeled] >= 1).all()
    pad = np.pad(labeled, 1)
    # every labeled cell of depth k > 1 has a neighbour of depth k - 1
    for r, c in zip(*np.nonzero(labeled & (depth > 1) & (depth < window.FAR))):
        around = [depth[r + dr, c + dc] for dr, dc in ((-1, 0), (0, 1), (1, 0), (0, -1)) if pad[r + 1 + dr, c + 1 + dc]]
        assert min(around) == depth[r, c] - 1


def test_the_decision_does_not_read_the_whole_world():
    """With View.occ and View.pheromone None (an agent process's view) the decisions are the same."""
    view = swarm().sense()
    policy = make_policy("sirl-w")
    local = dataclasses.replace(view, occ=None, pheromone=None)
    for got, want in zip(policy.decide(local), policy.decide(view)):
        np.testing.assert_array_equal(got, want)


def test_one_agent_view_gives_its_row_of_the_batched_input():
    """An agent process perceives with R = N = 1 from its cell, block and window: its input
    is its row of the simulator's."""
    cfg = SirlConfig()
    sim = swarm("8", seeds=(3, 4), steps=12)
    view = sim.sense()
    x = inputs(view, VARIANT)
    cand = windows(medium.candidates(view.pheromone, view.occ != rules.EMPTY), view.pos, cfg.sensing.radius)
    for r in range(2):
        for i in range(0, view.pos.shape[1], 9):
            one = View.perceived(
                step=view.step,
                seeds=view.seeds[r : r + 1],
                ids=view.ids[i : i + 1],
                pos=view.pos[r : r + 1, i : i + 1],
                block=view.block[r : r + 1, i : i + 1],
                window=cand[r : r + 1, i : i + 1],
                labeled=view.labeled,
                cfg=cfg,
                occupied=view.occ[r : r + 1] != rules.EMPTY,
            )
            np.testing.assert_array_equal(inputs(one, VARIANT)[0, 0], x[r, i])


def test_the_window_occupancy_is_the_agents_in_the_window():
    """View.taken: each agent's window of the cells that hold an agent, its own cell included;
    cells off the grid hold none."""
    view = swarm("1", seeds=(5,), steps=3).sense()
    radius = view.radius
    assert view.taken is not None and view.taken.shape == (1, view.pos.shape[1], 2 * radius + 1, 2 * radius + 1)
    pos = view.pos[0]
    for i in range(0, len(pos), 7):
        near = (np.abs(pos - pos[i]) <= radius).all(axis=-1)
        assert view.taken[0, i].sum() == near.sum()
        assert view.taken[0, i, radius, radius]
        for r, c in pos[near] - pos[i] + radius:
            assert view.taken[0, i, r, c]


def test_a_waiting_agent_heads_for_a_vacancy_no_other_is_nearer_to():
    """Two vacancies, two agents outside: the first is the nearer to both (Manhattan) and
    heads for the nearer of them; the second, nearest to none, for the nearest."""
    shape = load_shape("txt:" + str(_small("......\n......\n.##...\n......\n")))
    start = np.array([[[0, 0], [0, 5]]])
    view = Simulator(shape, SirlConfig(), [0], start=start).sense()
    f = window.features(view)
    assert f.claim[0].tolist() == [True, False] and (f.kind[0] == 1).all()
    assert f.dist[0].tolist() == [3.0, 5.0]  # (2, 1) from (0, 0); (2, 2) from (0, 5)


def test_an_agent_that_sees_no_vacancy_goes_to_the_lookout():
    view = swarm("1", seeds=(0,), steps=0).sense()
    f = window.features(view)
    lost = ~view.inside & (f.kind == 4)
    assert lost.any() and (~view.has_attractor[lost]).all()
    ahead = np.take_along_axis(f.dist4, f.progress4().argmax(axis=-1)[..., None], axis=-1)[..., 0]
    assert (ahead[lost] == f.dist[lost] - 1).all()


def test_a_cells_potential_is_the_same_for_every_agent_next_to_it():
    """Inside, the potential a vacancy is carried down (Features.sink) is a cell's, not the
    reader's: every agent that reads it for a cell (its own or a neighbour) reads the same, so
    two agents cannot pass a vacancy back and forth while the agents outside stay put."""
    view = swarm("8", seeds=(3, 4), steps=12).sense()
    f = window.features(view)
    h, w = view.labeled.shape
    seen: dict[tuple[int, int, int], set[float]] = {}
    for r, i in zip(*np.nonzero(view.inside & f.vac4.any(axis=-1))):
        pos = view.pos[r, i]
        for (dr, dc), value in zip([(0, 0), *window._FOUR], [f.sink[r, i], *f.sink4[r, i]]):
            cell = (int(r), int(pos[0] + dr), int(pos[1] + dc))
            if 0 <= cell[1] < h and 0 <= cell[2] < w:
                seen.setdefault(cell, set()).add(float(value))
    assert len(seen) > 50 and all(len(v) == 1 for v in seen.values())


def test_a_step_and_its_way_back_cost_more_than_two_moves():
    """An agent outside the shape steps toward a vacancy and back: the first step earns its
    cell less the move cost, the way back costs two cells and LOSS more, so the two together
    cost more than their two moves."""
    cfg = SirlConfig()
    shape = load_shape("txt:" + str(_small()))
    start = np.array([[[0, 0], [2, 3]]])  # one agent outside, far from the single vacancy, one inside
    sim = Simulator(shape, cfg, [0], start=start)
    got = []
    for action in (rules.RIGHT, rules.LEFT):
        view = sim.sense()
        out = sim.advance(view, np.zeros((1, 2)), np.array([[action, rules.STOP]]), "none")
        assert out.moved[0, 0]
        got.append(float(window.reward(view, out.pos, out.now_in, cfg)[0, 0]))
    cell, cost = cfg.reward.rho1 / cfg.sensing.radius, cfg.reward.move_cost
    assert got == pytest.approx([cell - cost, -(2 + window.LOSS) * cell - cost])
    assert sum(got) < -2 * cost


def _small(text: str = "......\n......\n...##.\n......\n"):
    import tempfile
    from pathlib import Path

    path = Path(tempfile.mkdtemp()) / "small.txt"
    path.write_text(text)
    return path


def test_the_bundled_checkpoint_forms_a_shape():
    sim = Simulator(load_shape("1"), SirlConfig(), [0])
    traj = sim.run(make_policy("sirl-w"), 100)
    assert traj.si[0, -1] >= 0.9


def test_the_distributed_cores_equal_the_simulator():
    """The four service cores on the simulated bus (harness/), every agent its own AgentCore
    with the bundled nets served by the virtual agent: the simulator's run, step for step."""
    from harness.swarm import formation

    shape = load_shape("1")
    rec = formation(shape, "sirl-w", 0, 20)
    traj = Simulator(shape, SirlConfig(), [0]).run(make_policy("sirl-w"), 20, record=True)
    assert len(rec.frames) == traj.frames.shape[1]
    for t, frame in enumerate(rec.frames):
        np.testing.assert_array_equal(frame, traj.frames[0, t], err_msg=f"step {t}")
    assert rec.moves == traj.moves[0]
