"""Hand-set and central baselines: DC's Table IV priorities and circular path, CS's fixed
number of movers, the Oracle's greedy fill reaching SI 1.0, and the method registry."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from deploy.evaluate import evaluate
from learning.handset import DC, DC_PRIORITY, RandomWalk, random_actions, step_toward
from sim.central import CS, Oracle, greedy_fill
from sim.methods import MethodError, make_policy, names
from sim.simulator import Simulator
from step import rules
from step.config import SirlConfig
from step.rules import DOWN, LEFT, RIGHT, STOP, UP
from step.shapes import Shape, load_shape

# Table IV of the paper, as written there: (occupied 4-neighbours, inside) -> priority
TABLE_IV = {
    (4, True): 0,
    (4, False): 0,
    (3, True): 4,
    (3, False): 12,
    (2, True): 8,
    (2, False): 8,
    (1, True): 8,
    (1, False): 12,
    (0, True): 12,
    (0, False): 12,
}
FOUR = [(-1, 0), (0, 1), (1, 0), (0, -1)]


def test_dc_priority_table() -> None:
    for (count, inside), p in TABLE_IV.items():
        assert DC_PRIORITY[count, int(inside)] == p


@pytest.mark.parametrize("count", range(5))
@pytest.mark.parametrize("inside", [True, False])
def test_dc_priorities_in_a_view(count: int, inside: bool) -> None:
    """Agent 0 at (2,2) with `count` 4-neighbours and two diagonal agents that must not count."""
    labeled = np.zeros((5, 5), bool)
    labeled[2, 2] = inside
    labeled[0, 0] = True
    cells = [(2, 2)] + [(2 + dr, 2 + dc) for dr, dc in FOUR[:count]] + [(1, 1), (3, 3)]
    sim = Simulator(Shape("t", labeled), SirlConfig(), [0], start=np.array([cells]))
    priority, _ = DC().decide(sim.sense())
    assert priority[0, 0] == TABLE_IV[(count, inside)]


def test_dc_acts_only_as_moore_winner() -> None:
    shape = load_shape("1")
    sim = Simulator(shape, SirlConfig(), [0, 1])
    policy = DC()
    assert policy.neighbourhood == "moore"
    for _ in range(10):
        view, priority, _, out = sim.step(policy)
        expect = rules.winners(priority, sim.ids, view.block, view.alive, "moore")
        np.testing.assert_array_equal(out.acted, expect)
        assert not (out.moved & ~out.acted).any()


def _toward(delta, blocked=(), circle=False) -> int:
    nbrs = np.zeros((1, 1, 4), bool)
    for a in blocked:
        nbrs[0, 0, a] = True
    return int(step_toward(np.array([[delta]]), nbrs, circle)[0, 0])


def test_step_toward() -> None:
    assert _toward((-3, 1)) == UP and _toward((1, -3)) == LEFT and _toward((0, 2)) == RIGHT
    assert _toward((2, 2)) == DOWN  # equal axes: the row first
    assert _toward((0, 0)) == STOP and _toward((0, 0), circle=True) == STOP
    assert _toward((-3, 1), blocked=[UP]) == RIGHT  # the shorter axis next
    assert _toward((-3, 1), blocked=[UP, RIGHT]) == STOP
    assert _toward((-3, 1), blocked=[UP, RIGHT], circle=True) == DOWN  # clockwise from Up
    assert _toward((-3, 0), blocked=[UP]) == STOP  # no shorter axis to use
    assert _toward((-3, 0), blocked=[UP], circle=True) == RIGHT
    assert _toward((0, -2), blocked=[LEFT, UP], circle=True) == RIGHT
    assert _toward((1, 0), blocked=[DOWN, LEFT, UP, RIGHT], circle=True) == STOP


def test_random_walk_is_uniform_and_seeded() -> None:
    sim = Simulator(load_shape("0"), SirlConfig(), np.arange(40))
    view = sim.sense()
    acts = random_actions(view)
    share = np.bincount(acts.ravel(), minlength=5) / acts.size
    assert np.allclose(share, 0.2, atol=0.02)
    assert RandomWalk.neighbourhood == "none"
    p1, a1 = RandomWalk().decide(view)
    p2, a2 = RandomWalk().decide(view)
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(p1, p2)


def test_cs_moves_a_fixed_number() -> None:
    shape = load_shape("1")  # 65 agents: round(0.1 * 65) = 6 movers a step
    sim = Simulator(shape, SirlConfig(), [0, 1, 2])
    policy = CS()
    for _ in range(15):
        _, _, action, out = sim.step(policy)
        assert ((action != STOP).sum(axis=-1) <= 6).all()
        assert (out.moved.sum(axis=-1) <= 6).all()
    # at the start most agents are outside the shape: exactly 6 are chosen in every run
    first = Simulator(shape, SirlConfig(), [0, 1, 2]).sense()
    key, _ = CS().decide(first)
    assert (np.isfinite(key).sum(axis=-1) >= 6).all()


def test_greedy_fill_by_hand() -> None:
    labeled = np.zeros((3, 4), bool)
    labeled[0, 0] = labeled[0, 3] = True
    # A (0,1) outside, B (0,3) inside, C (2,0) outside: B keeps its cell, the vacancy (0,0)
    # takes A (1 away, C is 2 away), C is left over and keeps its cell
    pos = np.array([[0, 1], [0, 3], [2, 0]])
    assert greedy_fill(pos, labeled).tolist() == [[0, 0], [0, 3], [2, 0]]
    # a tie in distance goes to the lower agent
    pos = np.array([[1, 0], [0, 1], [0, 3]])
    assert greedy_fill(pos, labeled).tolist() == [[0, 0], [0, 1], [0, 3]]


def test_oracle_reaches_si_one(tmp_path: Path) -> None:
    path = tmp_path / "s.txt"
    path.write_text("........\n.###....\n.#.#....\n.###..#.\n......#.\n........\n")
    shape = load_shape(f"txt:{path}")
    report = evaluate("oracle", shape, 6, 80, 0, SirlConfig())
    assert [r["final_si"] for r in report["runs"]] == [1.0] * 6
    for run in report["runs"]:
        assert run["total_moves"] >= run["lower_bound"]["total_moves"]
        cells = {tuple(p) for p in run["final_positions"]}
        assert cells == {tuple(c) for c in np.argwhere(shape.labeled).tolist()}


def test_oracle_reaches_si_one_on_a_paper_shape() -> None:
    report = evaluate("oracle", load_shape("1"), 2, 200, 5, SirlConfig())
    assert [r["final_si"] for r in report["runs"]] == [1.0, 1.0]


def test_registry() -> None:
    assert names() == "cs dc oracle random irl irl-o jl jl-o sirl sirl-a sirl-w sirl-ws".split()
    assert isinstance(make_policy("DC"), DC) and isinstance(make_policy("oracle"), Oracle)
    assert make_policy("oracle") is not make_policy("oracle")
    with pytest.raises(MethodError, match="choose from cs, dc, oracle, random, irl"):
        make_policy("sirl-zz")


@pytest.mark.parametrize("method", ["dc", "cs", "oracle", "random"])
def test_every_method_runs_from_the_harness(method: str) -> None:
    report = evaluate(method, load_shape("1"), 2, 30, 0, SirlConfig())
    assert report["method"] == method and len(report["runs"]) == 2
    for run in report["runs"]:
        assert 0.0 <= run["final_si"] <= 1.0 and len(run["si"]) == 30
        assert len({tuple(p) for p in run["final_positions"]}) == 65
