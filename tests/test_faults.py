"""Seeded fault schedules on the deterministic harness: message loss, delay (reordering),
duplication, agents and services dying and joining at random virtual times. Every run must
finish, and every tick the world publishes must keep the invariants: one agent per cell, on
the grid, each step once and in order; at the end every live member is placed."""

from __future__ import annotations

import numpy as np
import pytest

from harness.simbus import Faults
from harness.swarm import build
from step.shapes import Shape
from world.core import DEADLINE_S

TINY = Shape("tiny", np.array([[c == "#" for c in row] for row in ["......", ".###..", ".#.#..", ".###..", "......"]]))
SCHEDULES = 1000  # per CI run; each is a 10-step swarm of 8 agents
STEPS = 10


def schedule(seed: int) -> dict:
    """The faults of one run, drawn from its seed."""
    draw = np.random.default_rng([seed, 0xFA])
    return {
        "faults": Faults(
            delay=float(draw.choice([0.0, 0.01, 0.2, 2.0])),
            loss=float(draw.choice([0.0, 0.0, 0.02, 0.2])),
            duplicate=float(draw.choice([0.0, 0.05, 0.3])),
        ),
        "kills": [
            (float(draw.uniform(0, 8)), f"agent-{a}") for a in draw.choice(8, draw.integers(0, 4), replace=False)
        ],
        "services": [
            (float(draw.uniform(0, 8)), s) for s in ("pheromone_server", "virtual_agent") if draw.random() < 0.2
        ],
        "joins": [(float(draw.uniform(0, 8)), 100 + j) for j in range(int(draw.integers(0, 3)))],
    }


def check(ticks: list, labeled: np.ndarray) -> None:
    for t, tick in enumerate(ticks):
        assert tick.step == t, f"step {tick.step} published as tick {t}"
        ids, pos = tick.arrays()
        assert len(set(ids.tolist())) == len(ids), f"step {t}: an agent twice"
        assert len({(int(r), int(c)) for r, c in pos}) == len(pos), f"step {t}: two agents in one cell"
        assert (pos >= 0).all() and (pos < labeled.shape).all(), f"step {t}: off the grid"


def run_schedule(seed: int) -> None:
    plan = schedule(seed)
    swarm = build(TINY, "dc", seed, STEPS, faults=plan["faults"], bus_seed=seed)
    bus, world, published = swarm.bus, swarm.world, []
    next_tick = world.next_tick

    def recorded():
        tick, evs = next_tick()
        published.append(tick)
        return tick, evs

    world.next_tick = recorded  # every tick the world publishes, before any loss
    decided: dict[tuple[int, int], set] = {}  # (agent, step) -> the distinct intents the world got
    take = world.intent

    def intent(msg):
        decided.setdefault((msg.id, msg.step), set()).add(msg)
        take(msg)

    world.intent = intent
    for at, name in plan["kills"] + plan["services"]:
        bus.at(at, lambda name=name: bus.kill(name))
    for at, agent in plan["joins"]:
        bus.at(at, lambda agent=agent: swarm.add_agent(agent))
    # the world never waits longer than its deadline per step, nor the start for its agents
    budget = 130 + STEPS * (DEADLINE_S + 1)
    assert bus.run(lambda: world.finished, timeout=budget), f"seed {seed}: stalled at step {world.t} ({plan})"
    check(published, TINY.labeled)
    twice = {k: v for k, v in decided.items() if len(v) > 1}
    assert not twice, f"seed {seed}: a step decided twice {twice}"
    alive = {int(n.split("-")[1]) for n, p in bus.procs.items() if n.startswith("agent-") and p.alive}
    placed = set(published[-2].arrays()[0].tolist()) | set(world.pos)
    assert alive - world.evicted <= placed | world.waiting, (seed, plan, alive, placed)


@pytest.mark.parametrize("block", range(10))
def test_seeded_fault_schedules_keep_the_invariants(block):
    for seed in range(block, SCHEDULES, 10):
        run_schedule(seed)


def test_the_invariant_check_can_fail():
    ids = np.array([0, 1], dtype=np.int32).tobytes()
    from transport import wire

    twice = wire.Tick(step=0, ids=ids, pos=np.array([[1, 1], [1, 1]], dtype=np.int16).tobytes())
    with pytest.raises(AssertionError, match="two agents in one cell"):
        check([twice], TINY.labeled)
    skipped = wire.Tick(step=1, ids=b"", pos=b"")
    with pytest.raises(AssertionError, match="published as tick 0"):
        check([skipped], TINY.labeled)
