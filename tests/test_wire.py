"""The wire layer and the state machines inside the service cores, in-process (the cores on a
simulated bus: tests/test_harness.py)."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
import torch
from small import SMALL_MAP as SMALL

from agent.core import AgentCore, AgentLogic
from deploy.load import difference, per_agent_step, totals
from learning.handset import DC
from pheromone_server.core import PheromoneMap
from step import rules
from step.config import SirlConfig
from step.shapes import Shape
from transport import events, wire
from virtual_agent.core import GradientLedger, WeightStore
from world.core import World

GARBAGE = [
    b"",
    b"\xff\x00garbage",
    b"\xc1",
    msgpack.packb([1, 2, 3]),
    msgpack.packb({"v": 2}),
    msgpack.packb({"v": 1, "step": "x", "id": -1}),
    msgpack.packb({"v": 1, "bogus": 1}),
    bytes(range(256)) * 40,
]


def info(labeled=SMALL, seed=0, steps=10) -> wire.Info:
    return wire.Info.of(Shape("small", labeled), seed, int(labeled.sum()), steps, SirlConfig())


def test_keys_are_spatial_and_namespaced():
    k = wire.Keys("s1")
    assert k.coord(3, 4, 7) == "sirl/s1/coord/3/4/7" and k.coord(3, 4) == "sirl/s1/coord/3/4/*"
    assert k.speaker(k.coord(3, 4, 7)) == 7 and k.speaker(k.intent(12)) == 12 and k.speaker(k.intent()) is None
    assert wire.key_class(k.coord(3, 4)) == "coord" and wire.key_class(k.tick()) == "tick"
    assert k.agent_of_token(k.alive_agent(17, 4242)) == (17, 4242)
    assert k.agent_of_token("sirl/s1/alive/agent/x/1") is None
    for odd in ("\u00b2", "\u0663", "1_0", " 7"):  # digits int() or isdigit alone would take
        assert k.speaker(f"sirl/s1/intent/{odd}") is None and k.coord_cell(f"sirl/s1/coord/{odd}/1/2") is None
        assert k.agent_of_token(f"sirl/s1/alive/agent/{odd}/1") is None and wire.role_of(f"agent-{odd}") == (
            f"agent-{odd}",
            None,
        )
    with pytest.raises(ValueError):
        wire.Keys("a/b")


def test_an_agent_id_is_one_a_tick_carries():
    """Ticks hold ids as int32: a larger id, from a key or a message, is no agent's."""
    k = wire.Keys("s1")
    assert k.agent_of_token(k.alive_agent(wire.MAX_ID, 1)) == (wire.MAX_ID, 1)
    assert k.agent_of_token(k.alive_agent(wire.MAX_ID + 1, 1)) is None and k.speaker(k.intent(2**31)) is None
    assert wire.role_of(f"agent-{2**31}") == (f"agent-{2**31}", None)
    counters = wire.Counters("test")
    for model in (wire.Intent, wire.Coord, wire.Announce, wire.Event, wire.AgentTick, wire.Window, wire.Grad):
        with pytest.raises(ValueError, match="id\n  Input should be less than or equal to 2147483647"):
            model.model_validate({"id": 2**31})
    raw = msgpack.packb({"v": 1, "step": 0, "id": 2**31, "action": 0, "priority": 0.0})
    assert wire.decode(wire.Intent, raw, "intent", counters) is None and counters.table["intent"][wire.DROPPED] == 1


@pytest.mark.parametrize(
    "model",
    [
        wire.Tick,
        wire.Intent,
        wire.Coord,
        wire.Window,
        wire.Info,
        wire.Event,
        wire.Weights,
        wire.AddRequest,
        wire.Empty,
        wire.Load,
    ],
)
def test_garbage_is_dropped_and_counted(model):
    c = wire.Counters("p")
    for raw in GARBAGE:
        if model is wire.Empty and raw == msgpack.packb({"v": 1, "bogus": 1}):
            continue
        assert wire.decode(model, raw, "x", c) is None or model is wire.Empty
    assert c.table["x"][wire.DROPPED] >= len(GARBAGE) - 3
    assert c.table["x"][wire.RECV_MSGS] == len(GARBAGE) - (model is wire.Empty)


def test_garbage_costs_a_receiver_little_whatever_its_size(caplog):
    """A member's garbage on its own keys: refused unread past the class's size, msgpack's
    counts bounded, one validation error named for a million, the reason one short line."""
    intent = {"v": 1, "step": 0, "id": 5, "action": 0, "priority": 0.5}
    nils = {
        "v": 1,
        "step": 0,
        "id": 5,
        "version": 0,
        "acted": True,
        "params": {"a": {"shape": [None] * 60_000, "data": b""}},
    }
    cases = [
        (wire.Intent, msgpack.packb({**intent, "pad": "x" * wire.SMALL_BYTES}), "more than a Intent holds"),
        (wire.Grad, msgpack.packb({str(i): 0 for i in range(70_000)}), "exceeds max_map_len"),  # 0.5 MB
        (wire.Grad, msgpack.packb(nils), "params.a.shape: List should have at most 8 items"),
        (wire.Grad, msgpack.packb({**nils, "params": {"a": {"shape": [None] * 10**6}}}), "exceeds max_array_len"),
        (wire.Intent, msgpack.packb({k: [None] for k in "abcdefgh"}), "(and 11 more)"),  # 8 unknown fields, 4 missing
    ]
    for model, raw, words in cases:
        caplog.clear()
        assert wire.decode(model, raw, "x", wire.Counters("p")) is None
        (line,) = [r.getMessage() for r in caplog.records]
        assert words in line and len(line) < 400, line


def test_messages_round_trip_with_versions():
    c = wire.Counters("p")
    ids, pos = np.array([0, 4, 9]), np.array([[1, 2], [3, 4], [5, 6]])
    tick = wire.Tick(step=3, ids=wire.array_bytes(ids, wire.IDS), pos=wire.array_bytes(pos, wire.POS), si=0.5)
    back = wire.decode(wire.Tick, wire.encode(tick), "tick", c)
    assert back == tick and back.agents == 3
    np.testing.assert_array_equal(back.arrays()[1], pos)
    assert wire.decode(wire.Tick, msgpack.packb({**tick.model_dump(), "v": 1}), "tick", c) is None  # v1: no sessions
    bad = {**tick.model_dump(), "pos": b"\x00" * 5}
    assert wire.decode(wire.Tick, msgpack.packb(bad), "tick", c) is None
    params = {"a": torch.randn(3, 2), "b": torch.zeros(4)}
    w = wire.decode(wire.Weights, wire.encode(wire.Weights.of(params, 7)), "weights", c)
    assert w.version == 7 and all(torch.equal(w.tensors()[k], params[k]) for k in params)


def test_load_figures_per_agent_step():
    a = wire.Load(process="agent-1", counters={"coord": [2, 60, 8, 240, 1]})
    b = wire.Load(process="world", counters={"tick": [2, 400, 0, 0, 0], "coord": [0, 0, 0, 0, 0]})
    t = totals([a, b])
    assert t["coord"] == [2, 60, 8, 240, 1]
    fig = per_agent_step(difference(t, {"coord": [1, 30, 4, 120, 0]}), agent_steps=2, processes=2)
    assert fig["by_key_class"]["coord"]["messages"] == 0.5 and fig["messages_per_agent_step"] == 1.5
    assert fig["dropped"] == 1


def test_world_frees_cells_and_places_joiners_on_free_cells():
    w = World(SMALL, 0, 3, 10)
    for i in range(3):
        w.join(i)
    tick, events = w.next_tick()
    assert [e.id for e in events] == [0, 1, 2] and w.expected == {0, 1, 2}
    ev = w.leave(1)
    assert ev.kind == "left" and (ev.row, ev.col) == tuple(w.start[1]) and w.expected == {0, 2}
    w.join(7)
    for i in (0, 2):
        w.intent(wire.Intent(step=0, id=i, action=rules.STOP, priority=0.0))
    assert w.step_complete()
    w.resolve()
    tick, events = w.next_tick()
    ids, pos = tick.arrays()
    assert list(ids) == [0, 2, 7] and [e.id for e in events] == [7]
    assert len({tuple(p) for p in pos}) == 3
    w.intent(wire.Intent(step=0, id=0, action=rules.UP, priority=1.0))  # stale step: ignored
    assert not w.intents


def test_a_member_that_left_comes_back_to_its_cell_if_it_is_free():
    w = World(SMALL, 0, 3, 10)
    for i in range(3):
        w.join(i)
    w.next_tick()
    w.pos[0] = (0, 0)  # it moved there
    cells = dict(w.pos)
    w.leave(0), w.leave(1)  # their host's router died
    w.join(2)  # still placed: nothing happens
    w.pos[5] = cells[1]  # a newcomer took agent 1's cell meanwhile
    w.join(0), w.join(1)
    w.next_tick()
    assert w.pos[0] == cells[0] and w.pos[1] != cells[1] and len(set(w.pos.values())) == 4


def test_medium_parks_nothing_and_rejects_bad_ticks():
    m = PheromoneMap(SMALL, SirlConfig())
    tick = wire.Tick(step=0, ids=wire.array_bytes([0], wire.IDS), pos=wire.array_bytes([[50, 0]], wire.POS))
    with pytest.raises(ValueError):
        m.apply(tick)
    good = wire.Tick(step=0, ids=wire.array_bytes([0], wire.IDS), pos=wire.array_bytes([[1, 1]], wire.POS))
    assert m.apply(good) and not m.apply(good)
    assert m.window(5) is None
    side = 2 * SirlConfig().sensing.radius + 1
    assert m.window(0).dense.shape == (side, side) and m.window(0).id == 0


def test_newcomer_stays_put_on_its_first_step():
    inf = info()
    a = AgentLogic(40, inf, DC())
    assert a.start is None
    side = 2 * SirlConfig().sensing.radius + 1
    assert a.on_tick(agent_tick(5, 40, (8, 8)))
    a.decide(a.perceive(np.ones((side, side), np.float32)), coordinated=False)
    assert a.intent().action == rules.STOP and not a.missing()


def agent_tick(step: int, me: int, cell: tuple[int, int], left: int | None = None) -> wire.AgentTick:
    """Agent `me`'s own tick on `cell`, with agent `left` (if any) on the cell to its left."""
    side = 2 * SirlConfig().sensing.radius + 1
    block, taken = np.full(9, rules.EMPTY), np.zeros((side, side), bool)
    block[4], taken[side // 2, side // 2] = me, True
    if left is not None:
        block[3], taken[side // 2, side // 2 - 1] = left, True
    ids = wire.array_bytes(block, wire.IDS)
    return wire.AgentTick(
        step=step, id=me, wait=0.5, cell=cell, block=ids, side=side, taken=np.packbits(taken).tobytes()
    )


def test_an_agent_listens_around_a_target_only_where_the_world_may_let_it_move():
    """rules.resolve_moves refuses a move off the grid or to a cell taken at the start of the
    step (unless its agent left since), so the agent subscribes around no such target (it
    would drop them at its next tick)."""
    a = AgentLogic(1, info(), DC())
    a.on_tick(agent_tick(3, 1, (5, 5), left=2))
    assert not a.may_move(rules.LEFT) and a.may_move(rules.RIGHT) and a.may_move(rules.UP)
    a.forget(2, 3)  # it left during the step: the world resolves without it
    assert a.may_move(rules.LEFT)
    a.on_tick(agent_tick(4, 1, (0, 9)))
    assert not a.may_move(rules.UP) and not a.may_move(rules.RIGHT) and a.may_move(rules.DOWN)
    assert a.may_move(rules.LEFT)


def test_a_priority_from_the_wrong_cell_hides_nothing_and_a_member_back_is_waited_for():
    """A neighbour's priority from its own cell counts, whatever comes after it from another
    one; a neighbour that left and is placed again is waited for again."""
    a = AgentLogic(1, info(), DC())
    side = 2 * SirlConfig().sensing.radius + 1
    a.on_tick(agent_tick(3, 1, (5, 5), left=2))
    a.decide(a.perceive(np.ones((side, side), np.float32)), coordinated=True)
    a.hear(wire.Coord(step=3, id=2, priority=0.5), (5, 4))
    a.hear(wire.Coord(step=3, id=2, priority=9.0), (0, 0))  # after it, from a cell it does not stand on
    assert a.missing() == [] and a.misplaced() == [2]
    a.forget(2, 3)  # it left during step 3
    a.on_tick(agent_tick(4, 1, (5, 5)))
    a.on_tick(agent_tick(6, 1, (5, 5), left=2))  # back on a cell next to it
    a.decide(a.perceive(np.ones((side, side), np.float32)), coordinated=True)
    assert a.missing() == [2]


def test_weight_store_versions_and_checkpoints(tmp_path):
    cfg = SirlConfig()
    path = tmp_path / "va.pt"
    store = WeightStore(cfg, "sirl", 0, path)
    first = store.message()
    grads = [{k: torch.ones_like(v) for k, v in store.va.params.items()}]
    second = store.update(grads, step=4)
    assert second.version == first.version + 1 and second.step == 4 and path.exists()
    again = WeightStore(cfg, "sirl", 0, path)
    assert again.message() == second.model_copy(update={"step": None})  # weights of no update


def test_federal_takes_owed_gradients_only_and_updates_when_all_are_in(tmp_path):
    unclipped = SirlConfig().train.model_copy(update={"max_grad_norm": None})
    store = WeightStore(SirlConfig(train=unclipped), "sirl", 0, None)
    fed = GradientLedger(store)
    session = wire.Session(kind="behavior", phase="act", round=0, seed=1)
    tick = wire.Tick(
        step=4,
        ids=wire.array_bytes([0, 1, 2, 3], wire.IDS),
        pos=wire.array_bytes([[1, 1], [1, 2], [1, 3], [1, 4]], wire.POS),
        session=session,
    )
    fed.tick(tick)
    ones = {k: torch.ones_like(v) for k, v in store.va.params.items() if k.startswith("policy.")}
    assert fed.grad(wire.Grad.of(3, 0, 0, ones)) is not None  # not the step waited for
    assert fed.grad(wire.Grad.of(4, 9, 0, ones)) is not None  # owes nothing
    assert fed.grad(wire.Grad.of(4, 3, 5, ones)) is not None and 3 not in fed.owed[4]  # stale: no other comes
    assert fed.grad(wire.Grad.of(4, 0, 0, {"nope": torch.ones(2)})) is not None
    assert fed.grad(wire.Grad.of(4, 0, 0, {"policy.0.bias": torch.ones(3)})) is not None  # wrong shape
    assert fed.grad(wire.Grad.of(4, 0, 0, ones)) is None
    assert fed.grad(wire.Grad.of(4, 0, 0, ones)) is not None  # twice
    assert fed.grad(wire.Grad.of(4, 0, 0, {})) is not None  # acted, and no tensor
    assert fed.grad(wire.Grad.of(4, 1, 0, {"v_b.0.bias": torch.ones(64)})) is None  # other modules: see ready()
    assert fed.grad(wire.Grad.of(4, 2, 0, None)) is None  # did not act
    before = {k: v.clone() for k, v in store.va.params.items()}
    (weights,), odd = fed.ready()  # one against one: the larger set (agent 0's) is the step's
    assert weights.version == 1 and fed.owed == {} and odd == [1]
    for k, v in store.va.params.items():  # the mean over the agent that acted: lr * 1 on policy
        expect = before[k] - store.cfg.train.lr if k in ones else before[k]
        torch.testing.assert_close(v, expect)


def test_a_later_step_s_gradients_are_taken_before_the_oldest_step_is_complete():
    """A virtual agent catching up after a freeze holds several open steps. A gradient of the
    later one, of the version the update before it will give, is kept, not refused (each of
    those steps then waited out the gradient timeout with nothing, one after the other); one
    of its current version is stale."""
    unclipped = SirlConfig().train.model_copy(update={"max_grad_norm": None})
    store = WeightStore(SirlConfig(train=unclipped), "sirl", 0, None)
    fed = GradientLedger(store)
    ids, pos = wire.array_bytes([0, 1], wire.IDS), wire.array_bytes([[1, 1], [1, 2]], wire.POS)
    for step in (4, 5):
        fed.tick(
            wire.Tick(step=step, ids=ids, pos=pos, session=wire.Session(kind="behavior", phase="act", round=0, seed=1))
        )
    ones = {k: torch.ones_like(v) for k, v in store.va.params.items()}
    assert fed.grad(wire.Grad.of(5, 1, 0, ones)) == "taken at another weights version"
    assert fed.grad(wire.Grad.of(5, 0, 1, ones)) is None
    assert fed.ready() == ([], [])  # step 4 first
    assert fed.grad(wire.Grad.of(4, 0, 0, None)) is None and fed.grad(wire.Grad.of(4, 1, 0, None)) is None
    before = {k: v.clone() for k, v in store.va.params.items()}
    updates, odd = fed.ready()
    assert [(w.step, w.version) for w in updates] == [(4, 1), (5, 2)] and odd == [] and fed.owed == {}
    for k, v in store.va.params.items():  # step 4 moved nothing (no gradient, no momentum yet); 5: agent 0's
        torch.testing.assert_close(v, before[k] - store.cfg.train.lr)


def test_the_first_gradient_of_a_step_does_not_set_its_parameters_for_the_others():
    """Agent 0 sends first a gradient of one parameter: the honest ones of agents 1 and 2, of
    every parameter, were refused for differing from it, and the update was agent 0's alone."""
    unclipped = SirlConfig().train.model_copy(update={"max_grad_norm": None})
    store = WeightStore(SirlConfig(train=unclipped), "sirl", 0, None)
    fed = GradientLedger(store)
    ids, pos = wire.array_bytes([0, 1, 2], wire.IDS), wire.array_bytes([[1, 1], [1, 2], [1, 3]], wire.POS)
    fed.tick(wire.Tick(step=4, ids=ids, pos=pos, session=wire.Session(kind="behavior", phase="act", round=0, seed=1)))
    every = {k: torch.ones_like(v) for k, v in store.va.params.items()}
    one = dict(list(every.items())[:1])
    assert all(fed.grad(wire.Grad.of(4, agent, 0, g)) is None for agent, g in [(0, one), (1, every), (2, every)])
    before = {k: v.clone() for k, v in store.va.params.items()}
    (weights,), odd = fed.ready()
    assert odd == [0] and weights.version == 1
    for k, v in store.va.params.items():  # the mean of agents 1 and 2: lr * 1 everywhere
        torch.testing.assert_close(v, before[k] - store.cfg.train.lr)


def test_an_agent_back_from_a_cut_believes_the_first_tick_after_the_world_s_token():
    """A tick far ahead is refused until the next one follows it, unless the world's token has
    just come back (the agent's router restarted): then the first is taken, no deadline lost."""
    keys = wire.Keys("s")
    core = AgentCore(1, "dc", 1, keys)
    core.handle(events.Answered(keys.info(), info(steps=1000)))

    def refused(step: int) -> bool:
        return any(isinstance(e, events.Drop) for e in core.handle(events.Received("", agent_tick(step, 1, (5, 5)))))

    assert not refused(0) and refused(50) and not refused(51)  # the second one follows the first
    assert refused(100)
    core.handle(events.Presence(keys.alive_service("world"), True))
    assert not refused(200) and core.clock.last == 200
    assert refused(300)  # once only
