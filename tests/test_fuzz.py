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

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import msgpack
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_faults import TINY, check

from harness.simbus import SimBus
from harness.swarm import build
from step.config import SirlConfig
from step.sessions import Kind, Phase
from transport import events, wire
from virtual_agent.core import GradientLedger, VirtualAgentCore, WeightStore

STEPS = 8
RUN_S = 0.003  # the virtual seconds an undisturbed run of STEPS takes (3.5 ms): attacks fall within it
SIDE = 2 * SirlConfig().sensing.radius + 1  # the candidate window of the default sensing radius
# By then every agent and the pheromone server have taken their first tick (at 0.4 ms with dc,
# 0.6 ms with sirl). Before it, the world's token has just appeared, and each believes its next
# tick however far ahead (checks.Clock.reopen): a lie on the world's keys, which only the
# access-control policy stops, so the harness sends no far-ahead tick or tick/<id> before it.
TICKED_S = 0.001

bad_floats = st.sampled_from([math.nan, math.inf, -math.inf])


@dataclass(frozen=True)
class Aim:
    """What the forgeries are drawn for: the swarm's keys, its grid and agent ids, the steps
    the messages claim (inclusive) and the side of the agents' windows. `stands(step, id)`, if
    known, is the cell agent `id` stands on at `step`: a priority from there under its own key
    is a lie only the access-control policy stops, so the forgeries never claim that cell.
    tests/test_fuzz_processes.py draws the same forgeries for a swarm of real processes."""

    keys: wire.Keys
    grid: tuple[int, int]
    agents: int
    steps: tuple[int, int] = (0, STEPS)
    side: int = SIDE
    stands: Callable[[int, int], tuple[int, int]] | None = None

    def ids(self) -> st.SearchStrategy[int]:
        return st.integers(0, self.agents - 1)

    def step(self) -> st.SearchStrategy[int]:
        return st.integers(*self.steps)


HARNESS = Aim(SimBus().keys, TINY.labeled.shape, TINY.agents)  # the harness's swarm (harness.swarm.build)


def tensor(shape, fill: float = 0.0) -> wire.Tensor:
    return wire.Tensor(shape=list(shape), data=np.full(shape, fill, np.float32).tobytes())


@st.composite
def bad_tick(draw, on: Aim = HARNESS) -> tuple[str, wire.Message]:
    h, w = on.grid
    n = draw(st.integers(2, on.agents))
    cells = [(r, c) for r in range(h) for c in range(w)]
    pos = np.array(cells[:n])
    kind = draw(st.sampled_from(["off", "twice", "unsorted", "ahead", "si", "medium"]))
    step, si, medium = draw(on.step()), None, None
    agents = np.arange(n)
    if kind == "off":
        pos[draw(st.integers(0, n - 1))] = draw(st.sampled_from([(h, 0), (0, w), (-1, 2), (500, 500)]))
    elif kind == "twice":
        pos[1] = pos[0]
    elif kind == "unsorted":
        agents = agents[::-1]
    elif kind == "ahead":  # never two in a row one step apart: two such ticks would move a receiver
        step = 1000 + 7 * draw(st.integers(0, 100))
    elif kind == "si":
        si = draw(st.sampled_from([-0.5, 1.5, math.nan]))
    else:
        medium = wire.array_bytes(np.full(draw(st.sampled_from([1, h * w])), -1.0), np.float64)
    tick = wire.Tick(
        step=step, ids=wire.array_bytes(agents, wire.IDS), pos=wire.array_bytes(pos, wire.POS), si=si, pheromone=medium
    )
    return on.keys.tick(), tick


@st.composite
def bad_agent_tick(draw, on: Aim = HARNESS) -> tuple[str, wire.Message]:
    """An agent's own tick (tick/<id>) that makes no sense to it."""
    (h, w), me = on.grid, draw(on.ids())
    kind = draw(st.sampled_from(["other", "off", "block", "side", "si", "ahead"]))
    step, cell, side, si = draw(on.step()), (0, 0), on.side, None
    block = np.full(9, -1)
    block[4] = me
    if kind == "other":
        block[4] = (me + 1) % on.agents
    elif kind == "off":
        cell = draw(st.sampled_from([(h, 0), (0, w), (-1, 2), (500, 500)]))
    elif kind == "block":
        block[0] = me  # twice in its own block
    elif kind == "side":
        side = 3
    elif kind == "si":
        si = draw(st.sampled_from([-0.5, 1.5, math.nan]))
    else:
        step = 1000 + 7 * draw(st.integers(0, 100))
    msg = wire.AgentTick(
        step=step,
        id=(me + 1) % on.agents if kind == "other" else me,
        wait=0.5,
        cell=cell,
        block=wire.array_bytes(block, wire.IDS),
        side=side,
        taken=bytes(wire.packed_size(side, side)),
        si=si,
    )
    return on.keys.agent_tick(me), msg


@st.composite
def forged_intent(draw, on: Aim = HARNESS) -> tuple[str, wire.Message]:
    me, other = draw(on.ids()), draw(on.ids())
    if me == other:  # its own key, with a priority that is not a number
        return on.keys.intent(me), wire.Intent(step=draw(on.step()), id=me, action=1, priority=draw(bad_floats))
    return on.keys.intent(me), wire.Intent(step=draw(on.step()), id=other, action=draw(st.integers(0, 4)), priority=1e9)


@st.composite
def forged_coord(draw, on: Aim = HARNESS) -> tuple[str, wire.Message]:
    (h, w), me = on.grid, draw(on.ids())
    r, c = draw(st.integers(0, h - 1)), draw(st.integers(0, w - 1))
    kind = draw(st.sampled_from(["other", "nan", "elsewhere"]))
    step = draw(on.step())
    if kind == "other":
        return on.keys.coord(r, c, (me + 1) % on.agents), wire.Coord(step=step, id=me, priority=1e9)
    if kind == "nan":
        return on.keys.coord(r, c, me), wire.Coord(step=step, id=me, priority=draw(bad_floats))
    if on.stands is not None and on.stands(step, me) == (r, c):
        r = (r + 1) % h  # not the cell it stands on
    return on.keys.coord(r, c, me), wire.Coord(step=step, id=me, priority=1e9)  # a cell it may not stand on


@st.composite
def bad_window(draw, on: Aim = HARNESS) -> tuple[str, wire.Message]:
    me, side = draw(on.ids()), draw(st.sampled_from([on.side, 3]))
    fill = draw(st.sampled_from([math.nan, math.inf, -1.0])) if side == on.side else 1.0
    return on.keys.sense(me), wire.Window.of(draw(on.step()), me, np.full((side, side), fill, np.float32))


@st.composite
def bad_weights(draw, on: Aim = HARNESS) -> tuple[str, wire.Message]:
    kind = draw(st.sampled_from(["empty", "unknown", "nan"]))
    params = {} if kind == "empty" else {"behavior.0.weight": tensor((2, 2), math.nan if kind == "nan" else 0.0)}
    return on.keys.weights(), wire.Weights(version=draw(st.integers(1, 10**6)), params=params)


@st.composite
def bad_grad(draw, on: Aim = HARNESS) -> tuple[str, wire.Message]:
    me = draw(on.ids())
    kind = draw(st.sampled_from(["other", "nan", "idle-with-tensors"]))
    g = wire.Grad(
        step=draw(on.step()),
        id=me,
        version=0,
        acted=kind != "idle-with-tensors",
        params={"x": tensor((1,), math.nan)},
    )
    return on.keys.grad(me if kind != "other" else (me + 1) % on.agents), g


@st.composite
def forged_announce(draw, on: Aim = HARNESS) -> tuple[str, wire.Message]:
    me = draw(on.ids())
    return on.keys.announce((me + 1) % on.agents), wire.Announce(id=me, step=3, row=0, col=0)


def garbage(on: Aim = HARNESS) -> st.SearchStrategy[tuple[str, bytes]]:
    """Bytes that are no message (not msgpack, not a map, not the schema) on every key class."""
    k = on.keys
    keys = [k.tick(), k.intent(0), k.coord(1, 1, 0), k.sense(0), k.weights(), k.grad(0), k.announce(0), k.event("left")]
    return st.tuples(
        st.sampled_from(keys),
        st.one_of(st.binary(max_size=64), st.just(msgpack.packb({"v": 1, "step": -4})), st.just(msgpack.packb([1, 2]))),
    )


FORGERIES = (bad_tick, bad_agent_tick, forged_intent, forged_coord, bad_window, bad_weights, bad_grad, forged_announce)


def forgery(on: Aim = HARNESS) -> st.SearchStrategy[tuple[str, wire.Message]]:
    """A well-formed message of any type that its receivers' checks must refuse."""
    return st.one_of(*(make(on) for make in FORGERIES))


def attack(on: Aim) -> st.SearchStrategy[list]:
    return st.lists(st.tuples(st.floats(0.0, RUN_S), st.one_of(forgery(on), garbage())), min_size=1, max_size=25)


def run(method: str, seed: int, attacks=(), duplicate_token: float | None = None):
    swarm = build(TINY, method, seed, STEPS)
    bus = swarm.bus
    assert bus.keys.base == HARNESS.keys.base  # the keys the forgeries are drawn on
    for at, (key, msg) in attacks:
        if isinstance(msg, (wire.AgentTick, wire.Tick)) and msg.step > STEPS:
            at = max(at, TICKED_S)
        payload = msg if isinstance(msg, bytes) else wire.encode(msg)
        bus.at(at, lambda key=key, payload=payload: bus.inject(key, payload))
    if duplicate_token is not None:  # a second token for member 2 (after its own: before, the ACL's case), then gone
        token = bus.keys.alive_agent(2, 99_999)
        bus.at(duplicate_token, lambda: bus._presence(token, True))
        bus.at(duplicate_token + RUN_S / 8, lambda: bus._presence(token, False))
    rec = swarm.run()
    return rec, bus


@functools.cache
def base(method: str):
    """The undisturbed run (seed 3), made once, when first needed (not on import)."""
    return run(method, 3)[0]


def cell_in(frames) -> Callable[[int, int], tuple[int, int]]:
    """Where each agent stands at each step of a run, from its frames (step -> (id, 2) cells)."""
    return lambda step, agent: (int(frames[step][agent][0]), int(frames[step][agent][1]))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), method=st.sampled_from(["dc", "sirl"]), token=st.one_of(st.none(), st.floats(RUN_S / 4, RUN_S)))
def test_forged_and_garbage_messages_change_nothing(data, method, token):
    """Forgeries never claim the cell their agent stands on in the undisturbed run: on the
    harness, with no access-control policy, such a priority would be the agent's own."""
    attacks = data.draw(attack(replace(HARNESS, stands=cell_in(base(method).frames))), label="attacks")
    rec, bus = run(method, 3, attacks, token)
    check(rec.ticks, TINY.labeled)
    want_run = base(method)
    assert len(rec.frames) == len(want_run.frames)
    for step, (got, want) in enumerate(zip(rec.frames, want_run.frames)):
        np.testing.assert_array_equal(got, want, err_msg=f"step {step}")


def test_each_forgery_is_counted_by_receiver_sender_and_reason():
    taken = bytes(wire.packed_size(SIDE, SIDE))
    forged_block = wire.AgentTick(
        step=1, id=0, wait=0.5, cell=(0, 0), block=bytes(36), side=SIDE, taken=taken
    )  # nine agent 0s
    attacks = [
        (RUN_S / 2, (HARNESS.keys.tick(), tick))
        for tick in (
            wire.Tick(step=900, ids=wire.array_bytes([0], wire.IDS), pos=wire.array_bytes([[0, 0]], wire.POS)),
            wire.Tick(step=1, ids=wire.array_bytes([0, 1], wire.IDS), pos=wire.array_bytes([[0, 0], [0, 0]], wire.POS)),
        )
    ] + [
        (RUN_S / 2, (HARNESS.keys.intent(1), wire.Intent(step=1, id=2, action=1, priority=0.0))),
        (RUN_S / 2, (HARNESS.keys.agent_tick(0), forged_block)),
    ]
    rec, bus = run("dc", 3, attacks, duplicate_token=RUN_S / 2)
    refused = {p.counters.process: dict(p.counters.refused) for p in bus.procs.values()}
    assert refused["pheromone_server"] == {"tick|world|a step too far ahead": 1, "tick|world|two agents on one cell": 1}
    assert refused["agent-0"] == {"tick|world|a block that does not hold it once at its centre": 1}
    assert refused["world"] == {"intent|2|an id on another agent's key": 1, "alive|2|a second token for a member": 2}
    assert [f.tolist() for f in rec.frames] == [f.tolist() for f in base("dc").frames]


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
