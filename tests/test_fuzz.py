"""Forged and garbage messages of every type, driven through every service core on the
deterministic harness (docs/security.md). Hypothesis draws what an attacker injects and when:
random bytes on every key, and well-formed messages that make no sense (cells off the grid,
two agents on a cell, a step far ahead, an id under another agent's key, a priority from a
cell its sender does not stand on, NaN and infinity, parameters of the wrong names or shapes,
a second token for a member). Each must be dropped and counted, and change nothing: the run
equals the undisturbed one with the same seed, step for step.

What only the access-control policy stops (a message of the right sender on its own key that
lies: a tick of the next step, a `left` event with the right cell, a phantom member's token)
is tested against a real router in tests/test_security.py.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_faults import TINY, check

from harness.swarm import build
from step.config import SirlConfig
from step.sessions import Kind, Phase
from transport import events, wire
from virtual_agent.core import GradientLedger, VirtualAgentCore, WeightStore

STEPS = 8
RUN_S = 0.003  # the virtual seconds an undisturbed run of STEPS takes (3.5 ms): attacks fall within it
SIDE = 9  # the candidate window of the default sensing radius
H, W = TINY.labeled.shape
AGENTS = TINY.agents

ids = st.integers(0, AGENTS - 1)
bad_floats = st.sampled_from([math.nan, math.inf, -math.inf])


def tensor(shape, fill: float = 0.0) -> wire.Tensor:
    return wire.Tensor(shape=list(shape), data=np.full(shape, fill, np.float32).tobytes())


@st.composite
def bad_tick(draw) -> tuple[str, wire.Message]:
    n = draw(st.integers(2, AGENTS))
    cells = [(r, c) for r in range(H) for c in range(W)]
    pos = np.array(cells[:n])
    kind = draw(st.sampled_from(["off", "twice", "unsorted", "ahead", "si", "medium"]))
    step, si, medium = draw(st.integers(0, STEPS)), None, None
    agents = np.arange(n)
    if kind == "off":
        pos[draw(st.integers(0, n - 1))] = draw(st.sampled_from([(H, 0), (0, W), (-1, 2), (500, 500)]))
    elif kind == "twice":
        pos[1] = pos[0]
    elif kind == "unsorted":
        agents = agents[::-1]
    elif kind == "ahead":  # never two in a row one step apart: two such ticks would move a receiver
        step = 1000 + 7 * draw(st.integers(0, 100))
    elif kind == "si":
        si = draw(st.sampled_from([-0.5, 1.5, math.nan]))
    else:
        medium = wire.array_bytes(np.full(draw(st.sampled_from([1, H * W])), -1.0), np.float64)
    tick = wire.Tick(
        step=step, ids=wire.array_bytes(agents, wire.IDS), pos=wire.array_bytes(pos, wire.POS), si=si, pheromone=medium
    )
    return "tick", tick


@st.composite
def forged_intent(draw) -> tuple[str, wire.Message]:
    me, other = draw(ids), draw(ids)
    if me == other:  # its own key, with a priority that is not a number
        return f"intent/{me}", wire.Intent(step=draw(st.integers(0, STEPS)), id=me, action=1, priority=draw(bad_floats))
    return f"intent/{me}", wire.Intent(
        step=draw(st.integers(0, STEPS)), id=other, action=draw(st.integers(0, 4)), priority=1e9
    )


@st.composite
def forged_coord(draw) -> tuple[str, wire.Message]:
    me, r, c = draw(ids), draw(st.integers(0, H - 1)), draw(st.integers(0, W - 1))
    kind = draw(st.sampled_from(["other", "nan", "elsewhere"]))
    step = draw(st.integers(0, STEPS))
    if kind == "other":
        return f"coord/{r}/{c}/{(me + 1) % AGENTS}", wire.Coord(step=step, id=me, priority=1e9)
    if kind == "nan":
        return f"coord/{r}/{c}/{me}", wire.Coord(step=step, id=me, priority=draw(bad_floats))
    return f"coord/{r}/{c}/{me}", wire.Coord(step=step, id=me, priority=1e9)  # a cell it may not stand on


@st.composite
def bad_window(draw) -> tuple[str, wire.Message]:
    me, side = draw(ids), draw(st.sampled_from([SIDE, 3]))
    fill = draw(st.sampled_from([math.nan, math.inf, -1.0])) if side == SIDE else 1.0
    data = np.full(side * side, fill, np.float32).tobytes()
    return f"sense/{me}", wire.Window(step=draw(st.integers(0, STEPS)), id=me, side=side, data=data)


@st.composite
def bad_weights(draw) -> tuple[str, wire.Message]:
    kind = draw(st.sampled_from(["empty", "unknown", "nan"]))
    params = {} if kind == "empty" else {"behavior.0.weight": tensor((2, 2), math.nan if kind == "nan" else 0.0)}
    return "weights", wire.Weights(version=draw(st.integers(1, 10**6)), params=params)


@st.composite
def bad_grad(draw) -> tuple[str, wire.Message]:
    me = draw(ids)
    kind = draw(st.sampled_from(["other", "nan", "idle-with-tensors"]))
    g = wire.Grad(
        step=draw(st.integers(0, STEPS)),
        id=me,
        version=0,
        acted=kind != "idle-with-tensors",
        params={"x": tensor((1,), math.nan)},
    )
    return f"grad/{me if kind != 'other' else (me + 1) % AGENTS}", g


@st.composite
def forged_announce(draw) -> tuple[str, wire.Message]:
    me = draw(ids)
    return f"announce/{(me + 1) % AGENTS}", wire.Announce(id=me, step=3, row=0, col=0)


garbage = st.tuples(
    st.sampled_from(["tick", "intent/0", "coord/1/1/0", "sense/0", "weights", "grad/0", "announce/0", "event/left"]),
    st.one_of(st.binary(max_size=64), st.just(msgpack.packb({"v": 1, "step": -4})), st.just(msgpack.packb([1, 2]))),
)
forgery = st.one_of(
    bad_tick(), forged_intent(), forged_coord(), bad_window(), bad_weights(), bad_grad(), forged_announce()
)
attack = st.lists(st.tuples(st.floats(0.0, RUN_S), st.one_of(forgery, garbage)), min_size=1, max_size=25)


def run(method: str, seed: int, attacks=(), duplicate_token: float | None = None):
    swarm = build(TINY, method, seed, STEPS)
    bus = swarm.bus
    for at, (suffix, msg) in attacks:
        payload = msg if isinstance(msg, bytes) else wire.encode(msg)
        bus.at(at, lambda suffix=suffix, payload=payload: bus.inject(f"{bus.keys.base}/{suffix}", payload))
    if duplicate_token is not None:  # a second token for member 2 (after its own: before, the ACL's case), then gone
        token = bus.keys.alive_agent(2, 99_999)
        bus.at(duplicate_token, lambda: bus._presence(token, True))
        bus.at(duplicate_token + RUN_S / 8, lambda: bus._presence(token, False))
    rec = swarm.run()
    return rec, bus


BASE = {method: run(method, 3)[0] for method in ("dc", "sirl")}


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(attacks=attack, method=st.sampled_from(["dc", "sirl"]), token=st.one_of(st.none(), st.floats(RUN_S / 4, RUN_S)))
def test_forged_and_garbage_messages_change_nothing(attacks, method, token):
    rec, bus = run(method, 3, attacks, token)
    check(rec.ticks, TINY.labeled)
    base = BASE[method]
    assert len(rec.frames) == len(base.frames)
    for step, (got, want) in enumerate(zip(rec.frames, base.frames)):
        np.testing.assert_array_equal(got, want, err_msg=f"step {step}")


def test_each_forgery_is_counted_by_receiver_sender_and_reason():
    attacks = [
        (RUN_S / 2, ("tick", tick))
        for tick in (
            wire.Tick(step=900, ids=wire.array_bytes([0], wire.IDS), pos=wire.array_bytes([[0, 0]], wire.POS)),
            wire.Tick(step=1, ids=wire.array_bytes([0, 1], wire.IDS), pos=wire.array_bytes([[0, 0], [0, 0]], wire.POS)),
        )
    ] + [(RUN_S / 2, ("intent/1", wire.Intent(step=1, id=2, action=1, priority=0.0)))]
    rec, bus = run("dc", 3, attacks, duplicate_token=RUN_S / 2)
    refused = {p.counters.process: dict(p.counters.refused) for p in bus.procs.values()}
    assert refused["pheromone_server"] == {"tick|world|a step too far ahead": 1, "tick|world|two agents on one cell": 1}
    assert refused["agent-0"]["tick|world|two agents on one cell"] == 1
    assert refused["world"] == {"intent|2|an id on another agent's key": 1, "alive|2|a second token for a member": 2}
    assert [f.tolist() for f in rec.frames] == [f.tolist() for f in BASE["dc"].frames]


def test_a_nan_gradient_is_refused_and_its_sender_named():
    """In training, a gradient owed by agent 5 but with NaN in it is refused, counted under 5."""
    store = WeightStore(SirlConfig(), "sirl", 0, None)
    ledger = GradientLedger(store)
    session = wire.Session(kind=Kind.EVALUATION, phase=Phase.ACT, round=0, seed=0)
    ledger.tick(
        wire.Tick(
            step=4,
            ids=wire.array_bytes([5, 6], wire.IDS),
            pos=wire.array_bytes([[0, 0], [0, 1]], wire.POS),
            session=session,
        )
    )
    params = {name: tensor(tuple(p.shape)) for name, p in store.va.params.items()}
    poisoned = dict(params, **{next(iter(params)): tensor(tuple(next(iter(store.va.params.values())).shape), math.nan)})
    assert ledger.grad(wire.Grad(step=4, id=5, version=0, acted=True, params=poisoned)) == "NaN or infinite values"
    assert ledger.grad(wire.Grad(step=4, id=6, version=0, acted=True, params=params)) is None
    assert ledger.owed[4] == {5}  # still owed: the poisoned one counts as not sent
    core = VirtualAgentCore(wire.Keys("s"), "sirl", None)
    core.ledger = ledger
    out = core.handle(
        events.Received(core.keys.grad(5), wire.Grad(step=4, id=5, version=0, acted=True, params=poisoned))
    )
    assert events.Drop("grad", "NaN or infinite values", 5) in out
