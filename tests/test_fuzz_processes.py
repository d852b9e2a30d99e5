"""The forgeries and garbage of tests/test_fuzz.py, through a swarm of real processes.

A small swarm (deploy/run_swarm.py, the 18-agent shape of tests/small.py, 40 steps) runs on
127.0.0.1 with `--insecure`, so that nothing but the receivers' own checks (transport.checks)
stands between them and an outsider: a plain zenoh session in a process of its own (the pytest
process never opens one, tests/test_distributed.py). Hypothesis draws the whole attack of one
run from the strategies of tests/test_fuzz.py: on every key class the services and agents
listen to, garbage and well-formed messages that make no sense (ticks off the grid, with two
agents on a cell or far ahead; intents, priorities, gradients and announcements under another
agent's key or with NaN; priorities from a cell the sender does not stand on; windows of the
wrong side or with NaN; weights of the wrong names or with NaN), and a second liveliness token
for live members. Each message claims a step of the run and is put when the world's tick of
that step, or of the one before, reaches the outsider.

Then the invariants of the fault issue must hold: every process alive to the end, the run
finished with its report, one agent per cell on every tick, the ticks in sequence, every
refusal counted by receiver, sender and reason in the report's load (deploy.load), and the
run equal to the in-process simulator's with the same seed, step for step.

The agents' timeouts are real (0.5 s for a window or a neighbour's priority): a run in which
one was waited out before the first forgery was put, or the outsider came too late to put it,
says nothing of the attack and is skipped, with the warning.

Real processes are slow: three examples (one swarm each; the first is hypothesis's simplest, one
of each), derandomised, never shrunk: about 8 s an example on a quiet 2-core machine.
"""

from __future__ import annotations

import functools
import json
import queue
import re
import subprocess
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from small import SMALL_MAP, SMALL_TEXT
from test_distributed import PY, ROOT, Swarm, frames_of, simulated
from test_fuzz import FORGERIES, SIDE, Aim, cell_in, garbage

from step.config import SirlConfig
from transport import checks, wire
from virtual_agent.core import GradientLedger, WeightStore

STEPS, SEED = 40, 3
FIRST, LAST = 8, 28  # the steps the forgeries claim; the run goes on 12 steps after the last
AGENTS = int(SMALL_MAP.sum())
DRAWN = wire.Keys("drawn")  # the forgeries are drawn on these keys, and put on the swarm's (`inject`)
SECOND_TOKEN = "a second token for a member"  # world.core.WorldCore._presence
FAKE_PID = 99_999_999  # no process has it
HELD = 2  # steps a second token stays up
LATE = re.compile(r"agent \d+: no (?:pheromone window for|priority from .* at) step (\d+)")  # agent.core's warnings


@st.composite
def timed(draw, what: st.SearchStrategy) -> tuple[int, str, wire.Message | bytes]:
    """(the step on whose tick it is put, key, message). A message of a step of the run goes
    on the tick of that step or of the one before; a priority on the one before: one put after
    its sender's own would replace it in its neighbours' ears (agent.core.AgentLogic.hear keeps
    the last), which only the sender itself may do under the policy."""
    key, msg = draw(what)
    step = getattr(msg, "step", None)
    if step is None or not FIRST <= step <= LAST:  # garbage, weights, a tick far ahead, an announcement
        return draw(st.integers(FIRST - 1, LAST)), key, msg
    return (step - 1 if isinstance(msg, wire.Coord) else draw(st.sampled_from([step - 1, step]))), key, msg


def batch(aim: Aim) -> st.SearchStrategy[list]:
    """One to three of every forgery and of garbage, so that every key class is hit."""
    kinds = [make(aim) for make in FORGERIES] + [garbage(aim)]
    return st.tuples(*(st.lists(timed(kind), min_size=1, max_size=3) for kind in kinds)).map(
        lambda groups: [item for group in groups for item in group]
    )


def second_tokens(aim: Aim) -> st.SearchStrategy[list[tuple[int, int]]]:
    """(member, the step on whose tick a second token of its id goes up, for HELD steps)."""
    return st.lists(
        st.tuples(aim.ids(), st.integers(FIRST, LAST - HELD)), min_size=1, max_size=2, unique_by=lambda t: t[0]
    )


def inject(plan_file: str, out_file: str) -> None:
    """The outsider, in a process of its own: a plain zenoh session on the swarm's router that
    puts each message of the plan when the world's tick of its step arrives, declares and
    withdraws the second tokens, and writes every tick of the world it saw (as JSON)."""
    import zenoh

    from transport import bus

    plan = json.loads(Path(plan_file).read_text())
    keys = wire.Keys(plan["swarm"])
    on_swarm = lambda key: keys.base + key.removeprefix(DRAWN.base)  # noqa: E731
    due: dict[int, list[tuple[str, bytes]]] = {}
    for at, key, payload in plan["items"]:
        due.setdefault(at, []).append((on_swarm(key), bytes.fromhex(payload)))
    forged = {payload for items in due.values() for _, payload in items}
    deadline = time.monotonic() + 120
    file = bus.endpoint_file(plan["swarm"])
    while True:  # the launcher writes its endpoint once its router is up (whole: its three lines)
        try:
            if file.read_text().count("\n") >= 3:
                break
        except OSError:
            pass
        assert time.monotonic() < deadline, f"no {file}"
        time.sleep(0.05)
    endpoint = bus.read_endpoint(plan["swarm"])
    session = zenoh.open(bus.client_config(endpoint, 60))
    inbox: queue.Queue[bytes] = queue.Queue()
    sub = session.declare_subscriber(keys.tick(), lambda s: inbox.put(s.payload.to_bytes()))
    seen: list[list] = []
    tokens: dict[int, zenoh.LivelinessToken] = {}
    try:
        while True:
            raw = inbox.get(timeout=60)
            if raw in forged:  # its own, back
                continue
            tick = wire.decode(wire.Tick, raw, "tick", wire.Counters("outsider"))
            assert tick is not None, "the world published a tick that is not one"
            seen.append([tick.step, *(a.tolist() for a in tick.arrays()), tick.done])
            for key, payload in due.pop(tick.step, []):
                session.put(key, payload, congestion_control=bus.BLOCK, express=True)
            for agent, at in plan["tokens"]:
                if at == tick.step:
                    tokens[agent] = session.liveliness().declare_token(keys.alive_agent(agent, FAKE_PID))
                elif at + HELD == tick.step:
                    tokens.pop(agent).undeclare()
            if tick.done:
                break
    finally:
        Path(out_file).write_text(json.dumps({"ticks": seen, "unsent": sorted(due), "tokens_up": sorted(tokens)}))
        sub.undeclare()
        session.close()


@functools.cache
def ledger() -> GradientLedger:
    """The virtual agent's ledger of a run without training: what it says of every gradient."""
    return GradientLedger(WeightStore(SirlConfig(), "sirl", 0, None))


@functools.cache
def shapes() -> dict[str, tuple[int, ...]]:
    """The parameters a learned agent's weights must have."""
    return {name: tuple(p.shape) for name, p in ledger().store.va.params.items()}


def expected(items: list, tokens: list[tuple[int, int]]) -> tuple[Counter, set, Counter]:
    """What the receivers must refuse, from the checks themselves: exact counts of
    (process, class, sender, reason) for what every receiver sees whenever it comes; the
    (process or None: any, class, sender, reason) that may be refused, by whoever hears it
    then; and the least number of dropped messages per key class (refused or garbage)."""
    exact: Counter = Counter()
    maybe: set = set()
    least: Counter = Counter()
    grid = SMALL_MAP.shape
    for at, key, msg in items:
        match msg:
            case bytes():
                cls = wire.key_class(key)
                least[cls] += cls not in ("coord", "weights")  # nobody may listen on that cell; dc has no weights
            case wire.Tick():
                refused = checks.tick(msg, grid) or checks.Clock(last=at).take(msg.step)
                assert isinstance(refused, str), msg
                exact[("pheromone_server", "tick", "world", refused)] += 1
            case wire.AgentTick():
                me = DRAWN.speaker(key)
                assert me is not None, key
                refused = checks.agent_tick(msg, me, grid, SIDE) or checks.Clock(last=at).take(msg.step)
                assert isinstance(refused, str), msg
                exact[(f"agent-{me}", "tick", "world", refused)] += 1
            case wire.Intent():
                exact[("world", "intent", str(msg.id), checks.said(DRAWN, key, msg.id, msg.priority))] += 1
            case wire.Announce():
                exact[("world", "announce", str(msg.id), checks.said(DRAWN, key, msg.id))] += 1
            case wire.Grad():
                why = checks.speaker(DRAWN, key, msg.id) or ledger().grad(msg)
                exact[("virtual_agent", "grad", str(msg.id), why)] += 1
            case wire.Coord():
                why = checks.said(DRAWN, key, msg.id, msg.priority) or "a priority from a cell it does not stand on"
                maybe.add((None, "coord", str(msg.id), why))
            case wire.Window():  # an agent at a later step ignores it
                maybe.add((f"agent-{msg.id}", "sense", "pheromone_server", checks.window(msg, SIDE)))
            case wire.Weights():  # an agent whose weights are newer ignores it
                why = checks.params(msg.params, shapes())
                assert why is not None
                maybe.add((None, "weights", "virtual_agent", why))
    for agent, _ in tokens:
        exact[("world", "alive", str(agent), SECOND_TOKEN)] += 2  # when it comes, and when it goes
    for (_, cls, _, _), n in exact.items():
        least[cls] += n
    return exact, maybe, least


def check_ticks(ticks: list[list], traj, late: str = "") -> None:
    """Every tick of the world the outsider saw: in sequence to the last, one agent per cell,
    and the simulator's cells."""
    h, w = SMALL_MAP.shape
    steps = [t[0] for t in ticks]
    assert steps == list(range(steps[0], STEPS + 1)) and ticks[-1][3], f"ticks out of sequence: {steps}"
    for step, ids, pos, _ in ticks:
        pos = np.array(pos).reshape(-1, 2)
        assert ids == sorted(set(ids)), f"step {step}: ids {ids}"
        assert len({(r, c) for r, c in pos.tolist()}) == len(pos), f"step {step}: two agents in one cell"
        assert ((pos >= 0) & (pos < (h, w))).all(), f"step {step}: off the grid"
        np.testing.assert_array_equal(pos, traj.frames[0, step], err_msg=f"step {step}\n{late}")


@settings(
    max_examples=3,
    derandomize=True,
    database=None,
    phases=[Phase.generate],  # no shrinking: every example is a swarm
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(data=st.data())
def test_forged_and_garbage_messages_change_nothing_in_a_real_swarm(tmp_path_factory, data):
    method = data.draw(st.sampled_from(["sirl", "dc"]), label="method")
    tmp = tmp_path_factory.mktemp("fuzz")
    (tmp / "small.txt").write_text(SMALL_TEXT)
    traj = simulated(f"txt:{tmp / 'small.txt'}", SEED, STEPS, method)
    aim = Aim(DRAWN, SMALL_MAP.shape, AGENTS, (FIRST, LAST), SIDE, cell_in(traj.frames[0]))
    items = data.draw(batch(aim), label="attack")
    tokens = data.draw(second_tokens(aim), label="second tokens")

    plan, out = tmp / "plan.json", tmp / "seen.json"
    payloads = [p if isinstance(p, bytes) else wire.encode(p) for _, _, p in items]
    doc = {"items": [[at, key, p.hex()] for (at, key, _), p in zip(items, payloads)], "tokens": tokens}
    outsider = None
    s = Swarm(tmp, STEPS, "--record", "--seed", str(SEED), "--method", method, "--insecure", every=10)
    try:
        plan.write_text(json.dumps({"swarm": s.name, **doc}))
        outsider = subprocess.Popen(
            [
                PY,
                "-c",
                f"import sys; sys.path.insert(0, {str(ROOT / 'tests')!r}); from test_fuzz_processes import "
                f"inject; inject({str(plan)!r}, {str(out)!r})",
            ],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        report = s.finish(timeout=120)
        assert outsider.wait(30) == 0, outsider.communicate()[1][-3000:]
    finally:
        s.kill_all()
        if outsider is not None and outsider.poll() is None:
            outsider.kill()
            outsider.wait(10)
    seen = json.loads(out.read_text())
    assert seen["tokens_up"] == [], seen

    # An outsider that came after the first step of its attack, or an agent that waited out a
    # timeout (its window, a neighbour's priority: 0.5 s) before the first forgery was put: a
    # machine too busy to say anything of the attack.
    if seen["unsent"]:
        pytest.skip(f"too busy to judge: the outsider came at step {seen['ticks'][0][0]}")
    late = "".join(line for line in s.lines if LATE.search(line))
    waited = [int(m.group(1)) for m in LATE.finditer(late)]
    waited += [e["at"] for e in report["timeline"] if e["kind"] == "missed"]
    if waited and min(waited) < FIRST - 1:
        pytest.skip(f"too busy to judge: before any forgery, at step {min(waited)}: {late[:300]}")

    # every process alive to the end, the run finished with its report
    assert report["ended"] == "finished" and not report["interrupted"]
    assert report["message_load"]["processes"] == AGENTS + 3  # all answered the last load query
    assert {e["kind"] for e in report["timeline"]} == {"joined"}, report["timeline"]  # nobody left, missed, exited
    assert not any(report["restarts"].values())

    # the ticks in sequence, one agent per cell, and the simulator's run step for step
    check_ticks(seen["ticks"], traj, late)
    frames = frames_of(report)
    assert len(frames) == STEPS + 1
    for t, f in enumerate(frames):
        np.testing.assert_array_equal(f, traj.frames[0, t], err_msg=f"step {t}\n{late}")
    assert report["final_si"] == traj.si[0, -1] and report["total_moves"] == traj.moves[0]

    # every refusal counted by receiver, sender and reason, and nothing else refused
    exact, maybe, least = expected(items, tokens)
    got = {(r["process"], r["class"], r["sender"], r["reason"]): r["count"] for r in report["refused"]}
    assert {k: got.get(k, 0) for k in exact} == dict(exact)
    for (process, cls, sender, why), n in got.items():
        assert (process, cls, sender, why) in exact or {
            (process, cls, sender, why),
            (None, cls, sender, why),
        } & maybe, f"refused and not forged: {process} {cls} from {sender}: {why} ({n})"
    by = report["message_load"]["by_key_class"]
    for cls, n in least.items():
        assert by.get(cls, {}).get("dropped", 0) >= n, (cls, n, by.get(cls))
