"""A change of target while the swarm runs (docs/retarget.md): in-process on schedule
(step.retarget, Simulator.retarget, deploy.evaluate --then), and on the distributed cores
(harness/) on schedule and live (ctl/target, as `swarmctl shape` asks it), step for step
equal to the simulator across the change."""

from __future__ import annotations

import json

import numpy as np
import pytest
from small import SMALL
from test_harness import assert_same_run

from deploy import evaluate
from deploy.run_swarm import RunConfig
from harness.swarm import Retargeter, build, formation
from sim.methods import make_policy
from sim.simulator import Simulator
from step import medium, retarget, rules
from step.config import SirlConfig
from step.retarget import Change
from step.shapes import Shape, ShapeError, load_shape
from transport import bus, checks, wire
from world.process import WorldConfig, make_core

# a 10 x 10 "7": 14 cells, fewer than SMALL's 18, partly on SMALL's cells
SEVEN = Shape(
    "seven",
    np.array(
        [[c == "#" for c in row] for row in [
            "..........", ".#######..", "......#...", ".....#....", ".....#....",
            "....#.....", "....#.....", "...#......", "...#......", ".........."]]
    ),
)  # fmt: skip
BIG = Shape("big", np.pad(SMALL.labeled, 1) | np.pad(SEVEN.labeled, 1))  # 12 x 12: another grid
WIDE = Shape("wide", SMALL.labeled | SEVEN.labeled | np.eye(10, dtype=bool))  # more cells than agents


def simulated(method: str, seed: int, steps: int, then: list[Change]):
    return Simulator(SMALL, SirlConfig(), [seed]).run(make_policy(method), steps, record=True, then=then)


def test_si_counts_the_cells_of_the_target_or_the_agents_if_fewer():
    labeled = SEVEN.labeled  # 14 cells
    cells = np.argwhere(labeled)
    pos = np.concatenate([cells, np.argwhere(~labeled)[:5]])[None]  # 14 inside, 5 outside: 19 agents
    alive = np.ones(pos.shape[:2], dtype=bool)
    assert rules.similarity(labeled, pos, alive)[0] == 1.0  # every cell covered
    alive[0, :7] = False  # 12 agents, 7 of them inside
    assert rules.similarity(labeled, pos, alive)[0] == pytest.approx(7 / 12)


def test_the_schedule_is_checked():
    with pytest.raises(ShapeError, match="grid"):
        retarget.schedule(SMALL, ["1@5"], 40)
    with pytest.raises(ShapeError, match="expected SHAPE@STEP"):
        retarget.parse("1")
    with pytest.raises(ShapeError, match="6@10: steps must increase, from 21 on"):
        retarget.schedule(retarget.parse("4@1").shape, ["1@20,6@10"], 40)
    with pytest.raises(ShapeError, match="1@0: steps must increase, from 1 on"):
        retarget.schedule(retarget.parse("4@1").shape, ["1@0"], 40)
    with pytest.raises(ShapeError, match="steps 0..39"):
        retarget.schedule(retarget.parse("4@1").shape, ["1@40"], 40)
    got = retarget.schedule(retarget.parse("4@1").shape, ["1@20,mnist:0@30", "6@35"], 40)
    assert [(c.step, c.shape.name) for c in got] == [(20, "1"), (30, "mnist:0"), (35, "6")]


def test_a_then_path_may_hold_commas(tmp_path):
    """A comma ends a change only after its @STEP: the path was split at its comma."""
    path = tmp_path / "a,seven.txt"
    path.write_text("\n".join("".join("#" if v else "." for v in row) for row in SEVEN.labeled))
    changes = retarget.schedule(SMALL, [f"txt:{path}@5,txt:{path}@12"])
    assert [c.step for c in changes] == [5, 12]
    assert all(np.array_equal(c.shape.labeled, SEVEN.labeled) for c in changes)


@pytest.mark.parametrize("spec", ["1@20,", ",1@20", "1@20,,6@30", "1@20, ", ""])
def test_an_empty_then_change_is_refused(spec):
    """A stray comma (or an empty value) was dropped silently."""
    with pytest.raises(ShapeError, match="an empty change"):
        retarget.schedule(retarget.parse("4@1").shape, [spec], 40)


def test_repeated_then_options_all_count_in_run_swarm_and_the_world():
    """docs/retarget.md: several changes comma-separated or in repeated options; run_swarm and
    the world kept only the last repeated one, where evaluate took them all."""
    cfg = bus.parse_config(RunConfig, ["--shape", "1", "--then", "4@5", "--then", "0@10,2@15"], "run_swarm", "")
    assert cfg.then == ["4@5", "0@10,2@15"]
    world = bus.parse_config(WorldConfig, ["--shape", "1", "--then", "4@5", "--then", "0@10,2@15"], "world", "")
    changes = make_core(world, wire.Keys("t")).world.changes
    assert [(step, name) for step, (_, name) in sorted(changes.items())] == [(5, "4"), (10, "0"), (15, "2")]


def test_the_simulator_restarts_the_medium_and_scores_the_new_target():
    sim = Simulator(SMALL, SirlConfig(), [0, 1])
    traj = sim.run(make_policy("dc"), 30, then=[Change(20, SEVEN)])
    np.testing.assert_array_equal(sim.labeled, SEVEN.labeled)
    assert (sim.pheromone[:, ~SEVEN.labeled] == 0).all()  # only the new shape's cells hold pheromone
    assert traj.si[:, -1] == pytest.approx(rules.similarity(SEVEN.labeled, sim.pos, sim.alive))
    fresh = Simulator(SMALL, SirlConfig(), [0, 1])
    fresh.retarget(SEVEN)
    np.testing.assert_array_equal(fresh.pheromone, medium.initial_map(SEVEN.labeled, 2, SirlConfig().medium))


@pytest.mark.parametrize("method", ["dc", "oracle", "sirl"])
def test_evaluate_reports_the_steps_to_re_form(tmp_path, method):
    out = tmp_path / "r.json"
    argv = ["--method", method, "--shape", "4", "--runs", "2", "--steps", "160", "--then", "1@80", "--json", str(out)]
    assert evaluate.main(argv) == 0
    report = json.loads(out.read_text())
    (change,) = report["changes"]
    assert change["step"] == 80 and change["shape"] == "1" and change["cells"] == 65
    assert len(change["positions_before"]) == 2 and len(change["positions_before"][0]) == 119
    for run, k in zip(report["runs"], change["reform_95"]):
        si = np.array(run["si"])
        if k is not None:
            assert si[80 + k - 1] >= 0.95 and (si[80 : 80 + k - 1] < 0.95).all()
        else:
            assert (si[80:] < 0.95).all()
    if method == "oracle":
        assert all(k is not None for k in change["reform_95"])  # a centre that plans again re-forms


@pytest.mark.parametrize("method", ["dc", "sirl", "oracle", "cs", "random"])
def test_evaluate_in_batches_equals_evaluate_at_once(monkeypatch, method):
    """Runs are simulated a batch at a time, so that --runs does not bound the memory: a run's
    results are its seed's alone, changes of target included."""
    then = retarget.schedule(load_shape("4"), ["1@30"], 60)
    whole = evaluate.evaluate(method, load_shape("4"), 5, 60, 3, SirlConfig(), then=then)
    monkeypatch.setattr(evaluate, "batch_runs", lambda *_: 2)
    assert evaluate.evaluate(method, load_shape("4"), 5, 60, 3, SirlConfig(), then=then) == whole


def test_a_method_that_reads_its_window_is_batched_by_its_grid():
    """sirl-w holds grid-sized arrays per agent (learning.window): batched as every other
    method, `--runs 8` on 1@4 took 3.8 GB where one run takes 0.73 (0.75 now)."""
    shape = load_shape("1@4")
    assert evaluate.batch_runs(shape, 2, False, "sirl-w") == 1 < evaluate.batch_runs(shape, 2, False, "dc")


def test_evaluate_refuses_another_grid(capsys):
    assert evaluate.main(["--method", "dc", "--shape", "4", "--then", "1@2@100"]) == 2
    err = capsys.readouterr().err
    assert "error: shape 1@2: a 56x56 grid; this swarm runs on 28x28 (shape 4)" in err and len(err.splitlines()) == 1


def test_a_run_without_changes_is_unchanged():
    a = Simulator(SMALL, SirlConfig(), [3]).run(make_policy("dc"), 30, record=True)
    b = Simulator(SMALL, SirlConfig(), [3]).run(make_policy("dc"), 30, record=True, then=[])
    np.testing.assert_array_equal(a.frames, b.frames)
    np.testing.assert_array_equal(a.si, b.si)


@pytest.mark.parametrize(
    "method,seed,then",
    [
        ("dc", 0, [Change(15, SEVEN)]),  # fewer cells than agents
        ("dc", 3, [Change(10, WIDE), Change(25, SMALL)]),  # more cells, then back
        ("sirl", 2, [Change(12, SEVEN)]),
        ("random", 1, [Change(5, SEVEN)]),
    ],
)
def test_cores_equal_the_simulator_across_a_scheduled_change(method, seed, then):
    rec = formation(SMALL, method, seed, 40, then=then)
    assert_same_run(rec, simulated(method, seed, 40, then))
    for tick in rec.ticks:  # every tick from the first change on carries the target
        assert (tick.labeled is not None) == (tick.step >= then[0].step), tick.step


@pytest.mark.parametrize("method", ["dc", "sirl"])
def test_cores_equal_the_simulator_across_a_live_change(method):
    """An operator asks the world for a new target (ctl/target, what the launcher does for
    `swarmctl shape`) on the tick of step 12: it applies from the step the world answers."""
    swarm = build(SMALL, method, 4, 40)
    asker = Retargeter(swarm.bus.keys, SEVEN, at=12)
    swarm.bus.add("operator", asker)
    rec = swarm.run()
    assert asker.answer is not None and asker.answer.error is None and asker.answer.cells == 14
    assert asker.answer.step == 13
    assert_same_run(rec, simulated(method, 4, 40, [Change(asker.answer.step, SEVEN)]))
    info = swarm.world  # a late joiner reads the new target in the world's info
    assert np.array_equal(info.labeled, SEVEN.labeled)


def test_the_world_refuses_a_target_on_another_grid():
    swarm = build(SMALL, "dc", 4, 20)
    asker = Retargeter(swarm.bus.keys, BIG, at=3)
    swarm.bus.add("operator", asker)
    rec = swarm.run()
    assert asker.answer is not None and asker.answer.error == "a target on another grid"
    assert all(t.labeled is None for t in rec.ticks)
    assert swarm.bus.procs["world"].counters.refused["ctl|launcher|a target on another grid"] == 1


def test_a_restarted_world_keeps_a_live_change():
    swarm = build(SMALL, "dc", 4, 60)
    asker = Retargeter(swarm.bus.keys, SEVEN, at=5)
    swarm.bus.add("operator", asker)
    swarm.bus.run(lambda: len(swarm.tap.ticks) > 20)
    swarm.restart("world")
    rec = swarm.run()
    assert np.array_equal(swarm.world.labeled, SEVEN.labeled)
    assert rec.ticks[-1].labeled == np.packbits(SEVEN.labeled).tobytes()


def test_checks_refuse_a_labeled_map_of_the_wrong_size():
    ids, pos = wire.array_bytes([0], wire.IDS), wire.array_bytes([[1, 1]], wire.POS)
    tick = wire.Tick(step=3, ids=ids, pos=pos, labeled=b"\x00" * 5, target="x")
    assert checks.tick(tick, (10, 10)) == "a labeled map that does not fit the grid"
    good = tick.model_copy(update={"labeled": np.packbits(SEVEN.labeled).tobytes()})
    assert checks.tick(good, (10, 10)) is None
    assert checks.target(wire.Target.of(SEVEN), (10, 10)) is None
    assert checks.target(wire.Target.of(BIG), (10, 10)) == "a target on another grid"
    empty = Shape("empty", np.zeros((10, 10), dtype=bool))
    assert checks.target(wire.Target.of(empty), (10, 10)) == "a target with no labeled cell"
    back = wire.decode(wire.Tick, wire.encode(good), "tick", wire.Counters("t"))
    assert back is not None and np.array_equal(back.labeled_map((10, 10)), SEVEN.labeled)
