"""Seeded fault schedules on the deterministic harness: message loss, delay (reordering),
duplication, agents dying and joining, services dying and restarting, at random virtual
times. Every run must finish, and every tick the world publishes must keep the invariants:
one agent per cell, on the grid, each step once and in order, no step decided twice by an
agent; at the end every live member is placed."""

from __future__ import annotations

import numpy as np
import pytest

from harness.simbus import Faults
from harness.swarm import build
from step.shapes import Shape
from transport import wire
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
            (float(draw.uniform(0, 8)), s)
            for s in ("world", "pheromone_server", "virtual_agent")
            if draw.random() < 0.3
        ],
        "restart_after": float(draw.choice([0.05, 0.5, 3.0, np.inf])),  # as the launcher's supervisor does
        "joins": [(float(draw.uniform(0, 8)), 100 + j) for j in range(int(draw.integers(0, 3)))],
    }


def check(ticks: list, labeled: np.ndarray, restarts: set[int] = frozenset()) -> None:
    """`ticks` as published; a restarted world's first one (index in `restarts`) goes on after
    the newest step its members saw, which may repeat a step none of them saw."""
    for t, tick in enumerate(ticks):
        if t in restarts:
            assert tick.step >= ticks[t - 1].step, f"a restarted world went back to step {tick.step}"
        else:
            assert tick.step == (ticks[t - 1].step + 1 if t else 0), f"step {tick.step} published as tick {t}"
        ids, pos = tick.arrays()
        assert len(set(ids.tolist())) == len(ids), f"step {t}: an agent twice"
        assert len({(int(r), int(c)) for r, c in pos}) == len(pos), f"step {t}: two agents in one cell"
        assert (pos >= 0).all() and (pos < labeled.shape).all(), f"step {t}: off the grid"


def run_schedule(seed: int) -> None:
    plan = schedule(seed)
    swarm = build(TINY, "dc", seed, STEPS, faults=plan["faults"], bus_seed=seed)
    bus, published, restarts, worlds = swarm.bus, [], set(), []
    decided: dict[tuple[int, int], set] = {}  # (agent, step) -> the distinct intents it sent

    def observe(sender: str, key: str, msg) -> None:
        if isinstance(msg, wire.Tick) and sender == "world":
            world = bus.procs["world"].core
            if worlds and world is not worlds[-1]:
                restarts.add(len(published))
            worlds.append(world)
            published.append((bus.now, msg))  # every tick the world publishes, before any loss
        elif isinstance(msg, wire.Intent):
            decided.setdefault((msg.id, msg.step), set()).add(msg)

    bus.observers.append(observe)
    for at, name in plan["kills"] + plan["services"]:
        bus.at(at, lambda name=name: bus.kill(name))
    for at, name in plan["services"]:
        bus.at(at + plan["restart_after"], lambda name=name: swarm.restart(name))
    for at, agent in plan["joins"]:
        bus.at(at, lambda agent=agent: swarm.add_agent(agent))
    started = {a: 0.0 for a in range(TINY.agents)} | {agent: at for at, agent in plan["joins"]}
    # the world never waits longer than its deadline per step, nor the start for its agents
    budget = 130 + STEPS * (DEADLINE_S + 1)
    finished = bus.run(lambda: swarm.world.finished, timeout=budget)
    lost_world = any(name == "world" for _, name in plan["services"]) and plan["restart_after"] == np.inf
    assert finished or lost_world, f"seed {seed}: stalled at step {swarm.world.t} ({plan})"
    check([tick for _, tick in published], TINY.labeled, restarts)
    if not finished:
        return  # the world is gone for good: the launcher ends such a run with its report
    world = swarm.world
    twice = {k: v for k, v in decided.items() if len(v) > 1}
    assert not twice, f"seed {seed}: a step decided twice {twice}"
    # every member alive at the end, not evicted, and started a while before the last step is placed
    last_at, last = published[-2]
    alive = {int(n.split("-")[1]) for n, p in bus.procs.items() if n.startswith("agent-") and p.alive}
    up = published[max(restarts)][0] if restarts else 0.0  # since when the last world has run
    due = {a for a in alive - world.evicted if max(started[a], up) < last_at - 1.0}
    placed = set(last.arrays()[0].tolist()) | set(world.pos)
    assert due <= placed, (seed, plan, due - placed)


@pytest.mark.parametrize("block", range(10))
def test_seeded_fault_schedules_keep_the_invariants(block):
    for seed in range(block, SCHEDULES, 10):
        run_schedule(seed)


def test_the_invariant_check_can_fail():
    ids = np.array([0, 1], dtype=np.int32).tobytes()

    twice = wire.Tick(step=0, ids=ids, pos=np.array([[1, 1], [1, 1]], dtype=np.int16).tobytes())
    with pytest.raises(AssertionError, match="two agents in one cell"):
        check([twice], TINY.labeled)
    skipped = wire.Tick(step=1, ids=b"", pos=b"")
    with pytest.raises(AssertionError, match="published as tick 0"):
        check([skipped], TINY.labeled)
