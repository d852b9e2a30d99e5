"""World rules by hand: local state, occupancy, move resolution, conflict avoidance, SI and
rewards (world/rules.py, agent/state.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.simulator import Simulator
from step import rules
from step.config import NetConfig, RewardConfig, SensingConfig, SirlConfig
from step.rules import DOWN, EMPTY, LEFT, RIGHT, STOP, UP
from step.shapes import Shape
from step.state import SIZE, local_state, own_coordinates


def _labeled(cells, shape=(5, 5)) -> np.ndarray:
    g = np.zeros(shape, dtype=bool)
    for r, c in cells:
        g[r, c] = True
    return g


# ---- local state ----------------------------------------------------------------------


def test_local_state_by_hand() -> None:
    """Agents 0 (2,2) labeled, 1 (1,2) above it, 2 (2,1) left of it, 3 (3,3) diagonal to
    it; the only pheromone is at (0,4); sensing radius 2, offsets in the state over 2 cells."""
    cfg = SirlConfig(sensing=SensingConfig(radius=2), net=NetConfig(offset_scale=2.0))
    shape = Shape("hand", _labeled([(2, 2), (0, 4)]))
    start = np.array([[[2, 2], [1, 2], [2, 1], [3, 3]]])
    sim = Simulator(shape, cfg, [0], start=start)
    sim.pheromone[:] = 0.0
    sim.pheromone[0, 0, 4] = 1.0
    view = sim.sense()
    expected = np.array(
        [
            [1, 0, 0, 1, -1.0, 1.0, 1],  # up and left occupied; attractor (-2, +2) / 2 cells; labeled
            [0, 0, 1, 0, -0.5, 1.0, 0],  # agent 0 below; attractor (-1, +2) / 2
            [0, 1, 0, 0, 0.0, 0.0, 0],  # agent 0 to the right; (0,4) is 3 columns away: none
            [0, 0, 0, 0, 0.0, 0.0, 0],  # a diagonal neighbour is not a 4-neighbour bit
        ],
        dtype=np.float32,
    )
    assert view.state.shape == (1, 4, SIZE) and view.state.dtype == np.float32
    np.testing.assert_array_equal(view.state[0], expected)
    assert view.has_attractor[0].tolist() == [True, True, False, False]
    assert view.attractor[0, 0].tolist() == [0, 4] and view.attractor[0, 1].tolist() == [0, 4]
    assert view.inside[0].tolist() == [True, False, False, False]


def test_local_state_at_grid_edge() -> None:
    """The edge of the grid is not a neighbour: the corner agent's Up and Left bits are 0."""
    cfg = SirlConfig(sensing=SensingConfig(radius=1))
    sim = Simulator(Shape("edge", _labeled([(4, 4)])), cfg, [0], start=np.array([[[0, 0], [0, 1]]]))
    view = sim.sense()
    np.testing.assert_array_equal(view.state[0, 0], [0, 1, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(view.state[0, 1], [0, 0, 0, 1, 0, 0, 0])


def test_local_state_and_own_coordinates() -> None:
    nbrs = np.array([[True, False, True, False]])
    state = local_state(nbrs, np.array([[3, -5]]), np.array([True]), 5)
    np.testing.assert_allclose(state[0], [1, 0, 1, 0, 0.6, -1.0, 1])
    own = own_coordinates(state, np.array([[27, 9]]), (28, 28))
    np.testing.assert_allclose(own[0], [1, 0, 1, 0, 1.0, 9 / 27, 1], rtol=1e-6)
    assert state[0, 4] == pytest.approx(0.6), "own_coordinates must not write into its input"


# ---- occupancy and blocks -------------------------------------------------------------


def test_occupancy_around_and_counts() -> None:
    pos = np.array([[[0, 0], [0, 1], [1, 1], [2, 2]]])
    alive = np.array([[True, True, True, False]])
    occ = rules.occupancy(pos, alive, (3, 3))
    np.testing.assert_array_equal(occ[0], [[0, 1, EMPTY], [EMPTY, 2, EMPTY], [EMPTY, EMPTY, EMPTY]])
    block = rules.around(occ, pos)
    np.testing.assert_array_equal(block[0, 0], [EMPTY, EMPTY, EMPTY, EMPTY, 0, 1, EMPTY, EMPTY, 2])
    assert rules.neighbours(block)[0, 0].tolist() == [False, True, False, False]  # U R D L
    assert rules.neighbours(block)[0, 2].tolist() == [True, False, False, False]


# ---- move resolution ------------------------------------------------------------------


def _resolve(pos, action, priority, ids=None, alive=None, grid=(3, 4)):
    pos = np.asarray(pos)[None]
    n = pos.shape[1]
    alive = np.ones((1, n), bool) if alive is None else np.asarray(alive)[None]
    ids = np.arange(n) if ids is None else np.asarray(ids)
    occ = rules.occupancy(pos, alive, grid)
    new, moved = rules.resolve_moves(pos, np.asarray(action)[None], np.asarray(priority, float)[None], ids, occ, alive)
    return new[0].tolist(), moved[0].tolist()


def test_move_into_free_cell() -> None:
    assert _resolve([[1, 1]], [UP], [0]) == ([[0, 1]], [True])
    assert _resolve([[1, 1]], [RIGHT], [0]) == ([[1, 2]], [True])
    assert _resolve([[1, 1]], [DOWN], [0]) == ([[2, 1]], [True])
    assert _resolve([[1, 1]], [LEFT], [0]) == ([[1, 0]], [True])
    assert _resolve([[1, 1]], [STOP], [0]) == ([[1, 1]], [False])


def test_target_must_be_free_at_start_of_step() -> None:
    # agent 0 follows agent 1, which leaves (0,1) in the same step: 0 stays
    assert _resolve([[0, 0], [0, 1]], [RIGHT, RIGHT], [9, 0]) == ([[0, 0], [0, 2]], [False, True])
    # two agents trying to swap: both stay
    assert _resolve([[0, 0], [0, 1]], [RIGHT, LEFT], [0, 0]) == ([[0, 0], [0, 1]], [False, False])


def test_two_claims_higher_priority_wins() -> None:
    pos = [[2, 0], [2, 2]]  # both claim (2,1)
    assert _resolve(pos, [RIGHT, LEFT], [1.0, 2.0]) == ([[2, 0], [2, 1]], [False, True])
    assert _resolve(pos, [RIGHT, LEFT], [2.0, 1.0]) == ([[2, 1], [2, 2]], [True, False])


def test_two_claims_tie_lower_id_wins() -> None:
    pos = [[2, 0], [2, 2]]
    assert _resolve(pos, [RIGHT, LEFT], [1.0, 1.0]) == ([[2, 1], [2, 2]], [True, False])
    # the rule uses agent ids, not array positions
    assert _resolve(pos, [RIGHT, LEFT], [1.0, 1.0], ids=[7, 3]) == ([[2, 0], [2, 1]], [False, True])


def test_three_claims() -> None:
    # (1,1) claimed from above (id 0, p 1), the left (id 1, p 3) and the right (id 2, p 3)
    new, moved = _resolve([[0, 1], [1, 0], [1, 2]], [DOWN, RIGHT, LEFT], [1, 3, 3])
    assert moved == [False, True, False] and new[1] == [1, 1]


def test_off_grid_fails() -> None:
    corners = [[0, 0], [0, 3], [2, 3], [2, 0]]
    assert _resolve(corners, [UP, RIGHT, DOWN, LEFT], [0] * 4) == (corners, [False] * 4)
    assert _resolve(corners, [LEFT, UP, RIGHT, DOWN], [0] * 4) == (corners, [False] * 4)


def test_dead_agents_neither_move_nor_block() -> None:
    # dead agent 0 claims (0,1) with a higher priority; alive agent 1 still gets it
    new, moved = _resolve([[0, 0], [0, 2]], [RIGHT, LEFT], [5, 1], alive=[False, True])
    assert moved == [False, True] and new[1] == [0, 1]
    # a dead agent's cell is free
    new, moved = _resolve([[0, 0], [0, 1]], [STOP, LEFT], [0, 0], alive=[False, True])
    assert moved == [False, True]


# ---- conflict avoidance ---------------------------------------------------------------


def _winners(priority, neighbourhood, ids=None, alive=None):
    """0 at (2,2); 1 at (1,1), diagonal to 0; 2 at (2,3), right of 0; 3 alone at (4,4)."""
    pos = np.array([[[2, 2], [1, 1], [2, 3], [4, 4]]])
    alive = np.ones((1, 4), bool) if alive is None else np.asarray([alive])
    ids = np.arange(4) if ids is None else np.asarray(ids)
    block = rules.around(rules.occupancy(pos, alive, (5, 5)), pos)
    return rules.winners(np.asarray([priority], float), ids, block, alive, neighbourhood)[0].tolist()


def test_winners_moore() -> None:
    assert _winners([5, 7, 3, 0], "moore") == [False, True, False, True]
    assert _winners([8, 7, 3, 0], "moore") == [True, False, False, True]


def test_winners_von_neumann() -> None:
    # 1 is diagonal to 0: not a von Neumann neighbour, so 0 only has to beat 2
    assert _winners([5, 7, 3, 0], "von_neumann") == [True, True, False, True]
    assert _winners([5, 7, 6, 0], "von_neumann") == [False, True, True, True]


def test_winners_none() -> None:
    assert _winners([5, 7, 3, 0], "none") == [True] * 4
    assert _winners([5, 7, 3, 0], "none", alive=[True, False, True, True]) == [True, False, True, True]


def test_winners_ties() -> None:
    assert _winners([5, 5, 5, 5], "moore") == [True, False, False, True]  # 0 has the lowest id
    assert _winners([5, 5, 5, 5], "von_neumann") == [True, True, False, True]
    # ids decide, not array positions: 0 has id 9, 2 has id 4
    assert _winners([5, 5, 5, 5], "von_neumann", ids=[9, 1, 4, 3]) == [False, True, True, True]
    assert _winners([5, 5, 5, 5], "moore", ids=[9, 1, 4, 3]) == [False, True, True, True]


def test_winners_dead_neighbour_does_not_count() -> None:
    assert _winners([5, 7, 3, 0], "moore", alive=[True, False, True, True]) == [True, False, False, True]


# ---- SI -------------------------------------------------------------------------------


def test_similarity() -> None:
    labeled = _labeled([(0, 0), (0, 1)], (2, 2))
    pos = np.array([[[0, 0], [0, 1], [1, 0], [1, 1]], [[0, 0], [1, 1], [1, 0], [0, 1]]])
    alive = np.array([[True] * 4, [False, True, True, True]])
    # more agents than the 2 labeled cells: covered cells / 2 (run 0: both; run 1: one)
    np.testing.assert_allclose(rules.similarity(labeled, pos, alive), [1.0, 0.5])
    few = np.array([[True, False, False, True]])  # fewer agents than cells: agents inside / agents
    np.testing.assert_allclose(rules.similarity(_labeled([(0, 0), (0, 1), (1, 0)], (2, 2)), pos[:1], few), [0.5])
    assert rules.similarity(labeled, pos, np.zeros_like(alive)).tolist() == [0.0, 0.0]


# ---- rewards --------------------------------------------------------------------------


def test_distance_is_euclidean_over_radius() -> None:
    assert rules.distance(np.array([[0, 0]]), np.array([[3, 4]]), 5)[0] == pytest.approx(1.0)
    assert rules.distance(np.array([[[1, 1]]]), np.array([[[1, 3]]]), 2)[0, 0] == pytest.approx(1.0)


def test_approach_reward_eq9() -> None:
    cfg = RewardConfig(rho1=2.0)
    prev = np.array([[[0, 0], [0, 1], [0, 0], [0, 0]]])
    new = np.array([[[0, 1], [0, 0], [1, 0], [0, 1]]])
    attractor = np.array([[[0, 3], [0, 3], [3, 4], [0, 3]]])
    has = np.array([[True, True, True, False]])
    got = rules.approach_reward(prev, new, attractor, has, 2, cfg)[0]
    # 1: d 3/2 -> 2/2, gain 0.5 * rho1 2 = 1.0;  2: moving away: 0;
    # 3: d 5/2 -> sqrt(20)/2; 4: no attractor chosen at t-1: 0
    np.testing.assert_allclose(got, [1.0, 0.0, 2 * (2.5 - math.sqrt(20) / 2), 0.0])
    assert rules.approach_reward(prev, prev, attractor, has, 2, cfg).tolist() == [[0.0] * 4]


def test_si_share_sums_to_n_dsi() -> None:
    was = np.array([[True, True, False, False]])
    now = np.array([[True, False, True, False]])
    share = rules.si_share(was, now)
    assert share.tolist() == [[0.0, -1.0, 1.0, 0.0]]
    labeled = _labeled([(0, 0)], (1, 2))
    before = np.array([[[0, 1], [0, 0]]])
    after = np.array([[[0, 0], [0, 1]]])
    alive = np.ones((1, 2), bool)
    dsi = rules.similarity(labeled, after, alive) - rules.similarity(labeled, before, alive)
    share = rules.si_share(rules.on_labeled(labeled, before), rules.on_labeled(labeled, after))
    assert share.sum() == pytest.approx(2 * dsi[0]) == 0.0
    assert share.tolist() == [[1.0, -1.0]]


def test_table2_reward() -> None:
    cfg = RewardConfig(a3=1.5, b3=10.0)
    was = np.array([[False, True, True, False]] * 2)
    now = np.array([[True, True, False, False]] * 2)
    dsi = np.array([0.1, -0.2])
    got = rules.table2_reward(was, now, dsi, cfg)
    np.testing.assert_allclose(got, [[1.5 + 1.0, 1.0, 0.0, 0.0], [1.5, 0.0, 0.0, 0.0]])


def test_medium_reward_adds_eq9_the_si_share_and_the_move_cost() -> None:
    # agent 0 steps from outside into the shape toward its attractor, agent 1 stands still
    prev = np.array([[[0, 0], [2, 2]]])
    new = np.array([[[0, 1], [2, 2]]])
    attractor = np.array([[[0, 2], [0, 0]]])
    has = np.array([[True, True]])
    was, now = np.array([[False, True]]), np.array([[True, True]])
    got = rules.medium_reward(
        prev,
        new,
        attractor,
        has,
        was,
        now,
        2,
        RewardConfig(rho1=2.0, si_weight=2.0, inside_approach="always", move_cost=0.25),
    )[0]
    np.testing.assert_allclose(got, [1.0 + 2.0 - 0.25, 0.0])


def test_medium_reward_inside_pays_eq9_only_on_arrival() -> None:
    # both start inside; agent 0 steps onto its attractor, agent 1 only toward a distant one
    prev = np.array([[[0, 0], [3, 0]]])
    new = np.array([[[0, 1], [3, 1]]])
    attractor = np.array([[[0, 1], [3, 4]]])
    has = np.array([[True, True]])
    inside = np.array([[True, True]])
    always = rules.medium_reward(
        prev, new, attractor, has, inside, inside, 2, RewardConfig(rho1=2.0, inside_approach="always", move_cost=0.0)
    )[0]
    arrival = rules.medium_reward(
        prev, new, attractor, has, inside, inside, 2, RewardConfig(rho1=2.0, inside_approach="arrival", move_cost=0.0)
    )[0]
    np.testing.assert_allclose(always, [1.0, 1.0])
    np.testing.assert_allclose(arrival, [1.0, 0.0])
    outside = np.array([[False, False]])  # outside agents keep eq. 9 on every step
    np.testing.assert_allclose(
        rules.medium_reward(
            prev,
            new,
            attractor,
            has,
            outside,
            outside,
            2,
            RewardConfig(rho1=2.0, inside_approach="arrival", move_cost=0.0),
        )[0],
        [1.0, 1.0],
    )
