"""The four service cores on the deterministic simulated bus (harness/): a distributed run in
one process equals the simulator step for step, whatever the delivery order, and a training
run equals the in-process trainer; deaths and joins keep the world's invariants."""

from __future__ import annotations

import itertools
from collections import Counter

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from small import SMALL

from agent.core import AgentCore
from harness.simbus import Faults, Process, SimBus, Subscriptions, intersects
from harness.swarm import build, formation, training
from learning.learned import VARIANTS
from sim import samples as sample_set
from sim.methods import make_policy
from sim.simulator import Simulator
from sim.training import Trainer
from step.config import SirlConfig
from step.shapes import Shape, load_shape
from transport import events, wire
from world.core import World


def simulated(shape: Shape, method: str, seed: int, steps: int):
    return Simulator(shape, SirlConfig(), [seed]).run(make_policy(method), steps, record=True)


def assert_same_run(rec, traj) -> None:
    assert len(rec.frames) == traj.frames.shape[1]
    for t, frame in enumerate(rec.frames):
        np.testing.assert_array_equal(frame, traj.frames[0, t], err_msg=f"step {t}")
    np.testing.assert_array_equal(rec.si, traj.si[0])
    assert rec.moves == traj.moves[0]


def assert_one_agent_per_cell(rec) -> None:
    for tick in rec.ticks:
        ids, pos = tick.arrays()
        assert len(set(ids.tolist())) == len(ids), tick.step
        assert len({tuple(p) for p in pos}) == len(pos), tick.step


def test_key_expressions_match_as_zenoh_does():
    assert intersects("sirl/s/alive/agent/*/*", "sirl/s/alive/agent/3/77")
    assert not intersects("sirl/s/alive/agent/*/*", "sirl/s/alive/agent/3")
    assert intersects("sirl/s/load/**", "sirl/s/load/agent-1") and intersects("sirl/**", "sirl")
    assert not intersects("sirl/s/coord/1/2", "sirl/s/coord/1/20")


CHUNKS = st.sampled_from(["a", "b", "1", "", "*", "**"])
EXPRS = st.lists(CHUNKS, min_size=1, max_size=4).map("/".join)


@settings(max_examples=300, deadline=None)
@given(
    ops=st.lists(st.tuples(st.integers(0, 3), EXPRS, st.booleans()), max_size=16),
    key=st.lists(CHUNKS, min_size=1, max_size=5),
)
def test_the_subscription_tree_finds_what_testing_every_expression_finds(ops, key):
    """Subscriptions.match against `intersects` over every declaration still held, order
    included: exact expressions first, then those with wildcards, each as first declared."""
    procs = [Process(f"p{i}", None, wire.Counters(f"p{i}")) for i in range(4)]  # type: ignore[arg-type]
    tree, held, order = Subscriptions(), {}, itertools.count()
    for who, expr, declare in ops:
        if declare:
            tree.add(procs[who], expr)
            held.setdefault((who, expr), next(order))
        else:
            tree.remove(procs[who].name, expr)
            held.pop((who, expr), None)
    concrete = "/".join(c for c in key if "*" not in c)
    want = sorted((h for h in held if intersects(h[1], concrete)), key=lambda h: ("*" in h[1], held[h]))
    assert [(int(p.name[1:]), expr) for p, expr in tree.match(concrete)] == want


@pytest.mark.parametrize("method,seed", [("dc", 0), ("dc", 3), ("sirl", 2), ("random", 1)])
def test_formation_equals_the_simulator(method, seed):
    assert_same_run(formation(SMALL, method, seed, 40), simulated(SMALL, method, seed, 40))


def test_paper_shape_with_the_bundled_checkpoint_equals_the_simulator():
    assert_same_run(formation(load_shape("1"), "sirl", 0, 25), simulated(load_shape("1"), "sirl", 0, 25))


@pytest.mark.parametrize("bus_seed", [1, 2])
def test_delivery_order_changes_nothing(bus_seed):
    """Deliveries overtake each other by up to 50 ms (far below the timeouts): same run."""
    rec = formation(SMALL, "dc", 5, 30, faults=Faults(delay=0.05), bus_seed=bus_seed)
    assert_same_run(rec, simulated(SMALL, "dc", 5, 30))


def test_lost_priorities_change_the_run_but_not_the_invariants():
    """The equality above can fail: with a third of the priorities lost, agents wait out the
    coordination timeout and act on what they heard; the world still keeps one agent a cell."""
    rec = formation(SMALL, "dc", 5, 30, faults=Faults(loss=0.3, classes=frozenset({"coord"})))
    assert len(rec.frames) == 31
    assert_one_agent_per_cell(rec)
    traj = simulated(SMALL, "dc", 5, 30)
    assert any(not np.array_equal(f, traj.frames[0, t]) for t, f in enumerate(rec.frames))


def test_a_step_deadline_paced_to_the_swarm_lets_slow_steps_through():
    """Every delivery takes 0.6 s, so a step takes about 2.4 s: past the 1.5 s deadline and
    past the agents' own 0.5 s waits. No intent comes in time, which the world takes for a
    stall of its own (nobody is evicted), but nobody moves. Paced to the swarm (the world's
    deadline per agent placed, a third of it each agent's wait, in its tick), the same run
    equals the simulator step for step."""
    slow, steps = Faults(latency=0.6), 12
    traj = simulated(SMALL, "dc", 1, steps)
    flat = formation(SMALL, "dc", 1, steps, faults=slow)
    assert len(flat.ticks[-1].arrays()[0]) == SMALL.agents  # a stall: nobody evicted
    assert all(np.array_equal(f, flat.frames[0]) for f in flat.frames)  # and nobody moved in time
    paced = formation(SMALL, "dc", 1, steps, faults=slow, deadline_per_agent=6.0 / SMALL.agents)
    assert_same_run(paced, traj)


def test_the_first_tick_waits_for_a_late_pheromone_server():
    """Every agent has joined long before the pheromone server is up: the world's first tick
    waits for the server's token (its subscription to the ticks is in place by then), so step 0
    has its windows and the run equals the simulator."""
    swarm = build(SMALL, "dc", 4, 20)
    swarm.bus.kill("pheromone_server")  # as it starts: it comes up 2 s later
    swarm.bus.at(2.0, lambda: swarm.bus.add("pheromone_server", swarm.services["pheromone_server"](False)))
    assert_same_run(swarm.run(), simulated(SMALL, "dc", 4, 20))


def test_a_dead_agent_leaves_and_a_joiner_takes_part():
    swarm = build(SMALL, "dc", 0, 60)
    bus = swarm.bus
    bus.run(lambda: len(swarm.tap.ticks) > 10)
    bus.kill("agent-3")
    swarm.add_agent(40)
    rec = swarm.run()
    assert rec.done and len(rec.ticks) == 61
    last = rec.ticks[-1].arrays()[0].tolist()
    assert 3 not in last and 40 in last and len(last) == SMALL.agents
    assert_one_agent_per_cell(rec)
    moved = {tuple(f[last.index(40)]) for f, t in zip(rec.frames, rec.ticks) if 40 in t.arrays()[0]}
    assert len(moved) > 1  # the joiner acts


def _membership_events(swarm) -> list[tuple[str, int]]:
    """(kind, id) of every membership event put from now on."""
    seen: list[tuple[str, int]] = []
    swarm.bus.observers.append(lambda _, __, m: seen.append((m.kind, m.id)) if isinstance(m, wire.Event) else None)
    return seen


@pytest.mark.parametrize("seconds", [0.05, 4.0])
def test_the_worlds_own_lost_link_is_not_the_swarm_leaving(seconds: float):
    """The world's link goes (a world frozen past its zenoh lease, then reconnecting at once,
    or its router gone for 4 s): it sees every member's token go and come back. Nobody
    leaves, joins again or is counted late, and every member is in the last tick."""
    swarm = build(SMALL, "dc", 0, 40)
    swarm.bus.run(lambda: len(swarm.tap.ticks) > 10)
    seen = _membership_events(swarm)
    swarm.bus.cut("world", seconds)
    rec = swarm.run()
    assert rec.done and seen == []
    assert rec.ticks[-1].arrays()[0].tolist() == list(range(SMALL.agents))
    assert_one_agent_per_cell(rec)


def test_a_pheromone_server_cut_off_takes_the_next_tick_however_far_ahead():
    """Cut off for 15 s (the world runs on meanwhile, more steps ahead than a receiver takes),
    the server takes the first tick it hears once the world's token is back: none refused."""
    swarm = build(SMALL, "dc", 0, 200, faults=Faults(latency=0.05))
    swarm.bus.run(lambda: len(swarm.tap.ticks) > 10)
    swarm.bus.cut("pheromone_server", 15.0)
    assert swarm.run().done
    server = swarm.bus.procs["pheromone_server"]
    assert server.counters.table["tick"][wire.DROPPED] == 0 and not server.counters.refused


def test_a_member_cut_off_past_the_grace_leaves_and_comes_back():
    """An agent's own link goes for 4 s: the world frees its cell after the grace, and places
    it again when its token is back (every message 50 ms on its way: the run outlasts the cut)."""
    swarm = build(SMALL, "dc", 0, 60, faults=Faults(latency=0.05))
    swarm.bus.run(lambda: len(swarm.tap.ticks) > 10)
    seen = _membership_events(swarm)
    swarm.bus.cut("agent-3", 4.0)
    rec = swarm.run()
    assert rec.done and [e for e in seen if e[1] == 3 and e[0] != "missed"] == [("left", 3), ("joined", 3)]
    assert {i for _, i in seen} == {3}
    assert 3 in rec.ticks[-1].arrays()[0].tolist()
    assert_one_agent_per_cell(rec)


def test_a_member_restarted_within_the_grace_is_a_new_member():
    """Agent 3 dies and a new process of id 3 (another pid) is up before the grace ends: the
    old one leaves at once and the new one is placed."""
    swarm = build(SMALL, "dc", 0, 40)
    swarm.bus.run(lambda: len(swarm.tap.ticks) > 10)
    seen = _membership_events(swarm)
    swarm.bus.kill("agent-3")
    swarm.bus.add("agent-3", AgentCore(3, "dc", 777, swarm.bus.keys))
    rec = swarm.run()
    assert rec.done and seen == [("left", 3), ("joined", 3)]
    assert 3 in rec.ticks[-1].arrays()[0].tolist()
    assert_one_agent_per_cell(rec)


def test_training_over_the_bus_equals_the_in_process_trainer():
    """Three rounds of Algorithm 1: every agent's gradient over the bus, averaged by the
    virtual agent core, ends where the in-process trainer's one backward pass does."""
    cfg = SirlConfig.model_validate({"train": {"runs": 1, "t_max": 6}})
    samples = sample_set.generate(0, cfg, "4", runs=2, steps=40, every=4)
    swarm = training(load_shape("4"), "sirl", samples, 3, 4, cfg)
    trainer = Trainer(VARIANTS["sirl"], cfg, samples, load_shape("4"), 4)
    rows = [trainer.play_round() for _ in range(3)]
    store = swarm.bus.procs["virtual_agent"].core.ledger.store
    assert store.va.version == trainer.va.version == sum(r[k] for r in rows for k in ("eval_steps", "behavior_steps"))
    for name, p in trainer.brain.trainable().items():
        torch.testing.assert_close(store.va.params[name], p.detach(), atol=1e-6, rtol=0, msg=name)


class Echo:
    """A core that answers `ask` queries and records what it hears."""

    def __init__(self, keys: wire.Keys):
        self.keys, self.heard = keys, []

    def start(self):
        return [events.Serve(self.keys.info(), wire.Empty), events.Subscribe(self.keys.tick(), wire.Tick)]

    def handle(self, event):
        self.heard.append(event)
        if isinstance(event, events.Asked):
            return [events.Answer(event.query, event.key, wire.Killed(id=1, pid=2))]
        return []


def test_garbage_is_counted_and_queries_without_a_server_answer_empty():
    bus = SimBus()
    echo = Echo(bus.keys)
    bus.add("echo", echo)
    bus.inject(bus.keys.tick(), b"\xff garbage")
    bus.run(lambda: False)
    assert echo.heard == [] and bus.procs["echo"].counters.table["tick"][wire.DROPPED] == 1
    asker = Echo(bus.keys)
    bus.add("asker", asker)
    bus._execute(
        bus.procs["asker"],
        [
            events.Ask(bus.keys.weights_latest(), wire.Empty(), wire.Weights),
            events.Ask(bus.keys.info(), wire.Empty(), wire.Killed),
        ],
    )
    bus.run(lambda: False)
    answers = [e for e in asker.heard if isinstance(e, events.Answered)]
    assert answers[0] == events.Answered(bus.keys.weights_latest(), None)
    assert answers[1] == events.Answered(bus.keys.info(), wire.Killed(id=1, pid=2))


def test_delay_reorders_deliveries():
    """The delivery-order test above can fail: with `delay`, later puts overtake earlier ones."""
    bus = SimBus(seed=3, faults=Faults(delay=0.05))
    echo = Echo(bus.keys)
    bus.add("echo", echo)
    sender = Echo(bus.keys)
    bus.add("sender", sender)
    ticks = [wire.Tick(step=t, ids=b"", pos=b"") for t in range(50)]
    bus._execute(bus.procs["sender"], [events.Put(bus.keys.tick(), t) for t in ticks])
    bus.run(lambda: False)
    steps = [e.msg.step for e in echo.heard if isinstance(e, events.Received)]
    assert sorted(steps) == list(range(50)) and steps != list(range(50))


def test_a_restarted_pheromone_server_goes_on_from_its_saved_map():
    swarm = build(SMALL, "dc", 1, 40)
    bus = swarm.bus
    bus.run(lambda: len(swarm.tap.ticks) > 15)
    bus.kill("pheromone_server")
    saved = bus.saved["pheromone_server", "medium"]
    step = wire.decode(wire.MediumSnapshot, saved, "medium", wire.Counters("t")).step
    assert step >= 14
    bus.at(bus.now + 0.3, lambda: swarm.restart("pheromone_server"))
    rec = swarm.run()
    assert rec.done and len(rec.ticks) == 41
    assert_one_agent_per_cell(rec)
    bus.run(lambda: False)  # the last tick reaches every subscriber
    restarted = bus.procs["pheromone_server"].core
    assert restarted.map is not None and restarted.map.step == 40  # it took every tick since


@pytest.mark.parametrize("lie", [10**12, 2**64 - 1])
def test_a_restarted_world_believes_no_announcement_from_after_its_last_step(lie):
    """Agent 5's process replaced by one that announces, on agent 5's own key, a step far
    ahead as the world restarts: believed, it took the swarm's clock there (the run jumped to
    its end; past 2**63 the world died packing its tick, at every restart). Refused now, named."""
    swarm = build(SMALL, "dc", 1, 40)
    bus = swarm.bus
    bus.run(lambda: len(swarm.tap.ticks) > 15)
    bus.kill("agent-5")
    bus.kill("world")

    def restart_and_lie() -> None:
        swarm.restart("world")
        bus.inject(bus.keys.announce(5), wire.encode(wire.Announce(id=5, step=lie, row=0, col=0)))

    bus.at(bus.now + 0.3, restart_and_lie)
    rec = swarm.run(timeout=bus.now + 60)
    steps = [t.step for t in rec.ticks]
    assert rec.done and steps[-1] == 40 and steps == list(range(steps[0], 41))
    assert bus.procs["world"].counters.refused == {f"announce|5|step {lie} is after the world's last": 1}


def test_with_no_saved_clock_a_restarted_world_believes_the_median_announcement_and_the_step_after():
    said = {1: (15, (0, 0)), 2: (15, (0, 1)), 3: (14, (0, 2)), 4: (10**12, (0, 3)), 5: (16, (0, 4))}
    assert sorted(World.credible(said)) == [1, 2, 3, 5]
    assert sorted(World.credible(said, clock=14)) == [1, 2, 3]  # the saved clock rules when there is one
    assert World.credible({}) == {}


class WeightsSeen:
    """An observer of the weights broadcasts."""

    def __init__(self, keys: wire.Keys):
        self.keys, self.versions = keys, []

    def start(self):
        return [events.Subscribe(self.keys.weights(), wire.Weights)]

    def handle(self, event):
        if isinstance(event, events.Received):
            self.versions.append(event.msg.version)
        return []


def training_under_way(tmp_path):
    """A training run of shape 4 on the harness, past the virtual agent's eighth update; and
    the tap that sees every weights version."""
    cfg = SirlConfig.model_validate({"train": {"runs": 1, "t_max": 6}})
    samples = sample_set.generate(0, cfg, "4", runs=2, steps=40, every=4)
    from learning.schedule import sessions
    from world.core import Plan

    plan = Plan(samples, sessions(VARIANTS["sirl"], 4), 4, cfg.train.t_max)
    swarm = build(load_shape("4"), "sirl", 4, 1, cfg=cfg, checkpoint=tmp_path / "va.pt", plan=plan)
    seen = WeightsSeen(swarm.bus.keys)
    swarm.bus.add("weights-tap", seen)
    swarm.bus.run(lambda: len(seen.versions) > 8)
    return swarm, seen


def gradients_refused(swarm) -> tuple[Counter, Counter]:
    """The virtual agent's refused gradients, by reason and by sender."""
    reasons: Counter = Counter()
    per_agent: Counter = Counter()
    for key, n in swarm.bus.procs["virtual_agent"].counters.refused.items():
        _, sender, why = key.split("|")  # class|sender|reason
        reasons[why] += n
        per_agent[sender] += n
    return reasons, per_agent


def test_training_goes_on_through_a_virtual_agent_restart(tmp_path):
    """Killed mid-training, the virtual agent restarts from its checkpoint: the weights version
    never goes backwards, the gradients are back in step within a few steps, and the run ends.
    Before updates named their step, the agents took the first update after the restart (made
    without any gradient, the timeout's) for that of the step before: from then on the
    virtual agent waited for each step's gradients while the agents sent the step before's,
    and every update for the rest of the run was the timeout's, without a gradient in it."""
    swarm, seen = training_under_way(tmp_path)
    swarm.bus.kill("virtual_agent")
    swarm.bus.at(swarm.bus.now + 0.3, lambda: swarm.restart("virtual_agent"))
    swarm.run(timeout=600)
    swarm.bus.run(lambda: False, timeout=30)
    assert swarm.world.finished
    assert seen.versions == sorted(seen.versions) and seen.versions[-1] > 8
    assert swarm.bus.procs["virtual_agent"].core.ledger.store.va.version == seen.versions[-1]
    _, refused = gradients_refused(swarm)
    assert len(refused) == 119 and max(refused.values()) <= 3, refused.most_common(3)  # a step or two lost


def test_a_frozen_virtual_agent_catches_up_on_the_steps_made_without_it(tmp_path):
    """Frozen 3 s mid-training, the virtual agent comes back to the ticks and gradients of the
    steps the agents made meanwhile (each deciding with the weights it had, once its wait ran
    out). It takes each step's gradients whenever they come, refuses the stale ones (made
    without the update before) and waits for them no longer. Before, it took gradients of its
    oldest open step only and refused the rest as not owed, so every step of the backlog
    waited out the gradient timeout with nothing in it."""
    swarm, seen = training_under_way(tmp_path)
    swarm.bus.freeze("virtual_agent", 3.0)
    swarm.run(timeout=600)
    swarm.bus.run(lambda: False, timeout=30)
    assert swarm.world.finished and seen.versions == sorted(seen.versions)
    reasons, per_agent = gradients_refused(swarm)
    assert reasons["no gradient in time"] <= 119, reasons  # one step at most (before: 6 steps, 12 refused each)
    assert len(per_agent) == 119 and max(per_agent.values()) <= 4, reasons
