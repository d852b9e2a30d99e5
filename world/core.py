"""The world's core: step clock, occupancy, labeled map, move arbitration and SI, free of any
I/O (transport.events); world.process runs it on a zenoh node, harness.simbus on a simulated bus.

Protocol of step t (docs/distributed.md): the world publishes `tick` t with the cells of all
placed agents (also the result of step t - 1), for the services and observers, and to each
member its own part of it on `tick/<id>` (wire.AgentTick: its cell, block and window
occupancy; what it needs does not grow with the swarm); each agent answers with one `intent`
of step t; when the intents of every agent of the tick that is still alive are in, the world resolves
all moves at once (step.rules.resolve_moves over arrays ordered by agent id), computes SI
and publishes tick t + 1. It never waits long on an agent whose liveliness token is gone: that
agent is removed once its token has stayed gone for GRACE_S (its cell freed, a `left` event
published). The grace tells a member's departure from the world's own lost link: zenoh
reports every remote token gone just before the world's session finds its link to the router
closed (a world frozen past its lease), and back just after it reconnects; while the link is
down nobody is removed, and once it is back the tokens have RELINK_S to come back.

Membership: ids 0..N-1 present at the start stand at sim.simulator.random_start; any other
agent (added later, or late) is placed at the next tick on the first free cell of a
permutation drawn from (seed, START, id), and acts from that tick.

Training (a `Plan`): the world plays the sessions of Algorithm 1 (learning.schedule.sessions),
one recorded configuration per round drawn as the in-process trainer draws it
(learning.schedule.round_draw with one run). Each session starts with a `place` tick with the
sample's cells (ids 0..N-1; others on free cells), answered by STOP; then `act` ticks, the
first carrying the sample's pheromone map, until t_max steps or until SI is above its start;
then one `learn` tick gives the result of the last step, from which the agents learn
without acting (wire.Session).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from learning.schedule import round_draw
from sim.samples import Samples
from step import rng, rules
from step.grid import windows
from step.retarget import Change
from step.sessions import Kind, Phase
from step.view import random_start
from transport import checks, events, wire

log = logging.getLogger("sirl.world")
RESUME_S = 2.0  # a restarted world: after the first announcement, time for the other members' ones
DEADLINE_S = 1.5  # an agent's time for its intent: above its own sense + coordination timeouts
WAITS_PER_DEADLINE = 3  # an agent's wait for its window and for a silent neighbour add up below the deadline
WAITED = ("pheromone_server", "virtual_agent")  # the services the first tick waits for
GRACE_S = 0.25  # a gone token's time before its agent leaves: zenoh reports a lost link just after its tokens
RELINK_S = 2.0  # the tokens' time to come back once the world's own link is back (its router resends them)
GOING = "going/"  # the timer of a member's grace: going/<id>


def _going(agent: int) -> str:
    return f"{GOING}{agent}"


@dataclass
class Plan:
    """What a training world plays: the sessions of Algorithm 1 from one sample each round."""

    samples: Samples
    sessions: Iterator[tuple[int, Kind]]  # (round, kind), learning.schedule.sessions
    seed: int
    t_max: int


class World:
    """The world's state machine, free of any transport (tested in-process)."""

    def __init__(
        self,
        labeled: np.ndarray,
        seed: int,
        agents: int,
        steps: int,
        plan: Plan | None = None,
        evict_after: int = 3,
        then: Sequence[Change] = (),
    ):
        self.labeled, self.seed, self.agents, self.steps, self.plan = labeled, seed, agents, steps, plan
        # changes of target (docs/retarget.md): step -> (labeled map, shape name); `then` and live ones
        self.changes: dict[int, tuple[np.ndarray, str]] = {c.step: (c.shape.labeled, c.shape.name) for c in then}
        self.applied = -1  # the step of the last change applied
        self.target: str | None = None  # the name of the target after a change, None before any
        self.evict_after = evict_after
        self.misses: dict[int, int] = {}  # agent -> steps running it missed the deadline
        self.evicted: set[int] = set()  # removed for missing deadlines: never placed again
        self.start = random_start(labeled, agents, seed)
        self.pos: dict[int, tuple[int, int]] = {}
        self.waiting: set[int] = set()  # alive agents whose tokens appeared, not yet placed
        self.departed: dict[int, tuple[int, int]] = {}  # cell of each member whose token went: it may come back
        self.intents: dict[int, wire.Intent] = {}
        self.expected: set[int] = set()  # agents of the current tick still to answer
        self.t = -1  # no tick published yet
        self.si: list[float] = []
        self.moves: list[int] = []
        self.session: wire.Session | None = None
        self.si0 = 0.0  # SI at the start of the current session
        self.sample_pheromone: bytes | None = None
        self.finished = False

    @property
    def running(self) -> bool:
        return self.t >= 0 and not self.finished

    @property
    def acting(self) -> bool:
        """Agents act on the current tick (not the learn-only end of a session)."""
        return self.running and not (self.session is not None and self.session.phase == Phase.LEARN)

    def retarget(self, labeled: np.ndarray, name: str) -> int:
        """A change of target asked while the swarm runs: it applies from the next tick (whose
        step is returned) and replaces a scheduled one of that step."""
        step = self.t + 1
        self.changes[step] = (labeled, name)
        return step

    def _change_target(self) -> None:
        """Apply the newest change due by now (a restarted world may have jumped past several)."""
        due = [s for s in self.changes if self.applied < s <= self.t]
        if due:
            self.applied = max(due)
            self.labeled, self.target = self.changes[self.applied]

    def join(self, agent: int) -> None:
        if agent not in self.pos and agent not in self.evicted:
            self.waiting.add(agent)

    def leave(self, agent: int) -> wire.Event | None:
        """Forget an agent whose token disappeared; the `left` event if it held a cell."""
        self.waiting.discard(agent)
        self.expected.discard(agent)
        self.intents.pop(agent, None)
        cell = self.pos.pop(agent, None)
        if cell is None:
            return None
        self.departed[agent] = cell
        return wire.Event(kind="left", id=agent, step=max(self.t, 0), row=cell[0], col=cell[1])

    def ready_to_start(self) -> bool:
        return set(range(self.agents)) <= self.waiting

    @staticmethod
    def credible(
        cells: dict[int, tuple[int, tuple[int, int]]], clock: int = -1
    ) -> dict[int, tuple[int, tuple[int, int]]]:
        """The announcements a restarted world may believe: none from after the step it saved
        (`clock`: the last step it published; the next one, if it died between publishing and
        saving), or, with nothing saved, none more than a step after the median announcement.
        An agent speaks only for itself, but a step far ahead would move the whole swarm's clock."""
        steps = sorted(step for step, _ in cells.values())
        newest = clock + 1 if clock >= 0 else steps[len(steps) // 2] + 1 if steps else -1
        return {agent: said for agent, said in cells.items() if said[0] <= newest}

    def resume(self, cells: dict[int, tuple[int, tuple[int, int]]], clock: int = -1) -> None:
        """A restarted world takes over from the members' own cells (agent -> (step of its last
        tick, cell)) and its clock goes on after the newest step (or the step it saved, `clock`,
        if that is newer: with no member left to tell). Of two agents that claim one
        cell, the one that saw the newer tick keeps it (then the lower id); the other, like any
        member that announced nothing, is placed on a free cell at the next tick."""
        h, w = self.labeled.shape
        taken: set[tuple[int, int]] = set()
        for agent, (_, cell) in sorted(cells.items(), key=lambda kv: (-kv[1][0], kv[0])):
            if cell not in taken and 0 <= cell[0] < h and 0 <= cell[1] < w and agent not in self.evicted:
                taken.add(cell)
                self.pos[agent] = cell
                self.waiting.discard(agent)
        self.t = max([clock, *(step for step, _ in cells.values())])

    def _place(self, cells: dict[int, tuple[int, int]]) -> list[wire.Event]:
        """Give every waiting agent a cell: its cell in `cells` if it has one, else the cell it
        left (a member back after its host's router or link came back) if that is free, else
        the first free cell of its own permutation."""
        events = []
        taken = set(self.pos.values())
        for agent in sorted(self.waiting):
            back = self.departed.pop(agent, None)
            if agent in cells:
                cell = cells[agent]
            elif back is not None and back not in taken:
                cell = back
            else:
                order = np.random.default_rng([self.seed, rng.START, agent]).permutation(self.labeled.size)
                free = next(int(c) for c in order if divmod(int(c), self.labeled.shape[1]) not in taken)
                cell = divmod(free, self.labeled.shape[1])
            taken.add(cell)
            self.pos[agent] = cell
            events.append(wire.Event(kind="joined", id=agent, step=self.t, row=cell[0], col=cell[1]))
        self.waiting.clear()
        return events

    def next_tick(self) -> tuple[wire.Tick, list[wire.Event]]:
        """Advance the clock, place joiners, and the tick that starts the new step."""
        self.t += 1
        pheromone, si = None, self.si[-1] if self.si else None
        if self.plan is None:
            self._change_target()
            self.finished = self.t >= self.steps
            start = (
                {i: (int(self.start[i][0]), int(self.start[i][1])) for i in range(self.agents)} if self.t == 0 else {}
            )
            events = [] if self.finished else self._place(start)
        elif self.session is None or self.session.phase == Phase.LEARN:
            events = self._start_session()
            si = si if self.finished else self.si0
        elif self.session.phase == Phase.PLACE:
            self.session = self.session.model_copy(update={"phase": Phase.ACT})
            pheromone, si = self.sample_pheromone, self.si0
            events = self._place({})
        else:
            ended = self.si[-1] - self.si0 > 0 or self.session.t + 1 >= self.plan.t_max
            self.session = self.session.model_copy(
                update={"t": self.session.t + 1, "phase": Phase.LEARN if ended else Phase.ACT}
            )
            events = self._place({})
        ids, pos = self._arrays()
        self.expected = set(self.pos) if self.acting else set()
        self.intents = {}
        tick = wire.Tick(
            step=self.t,
            ids=wire.array_bytes(ids, wire.IDS),
            pos=wire.array_bytes(pos, wire.POS),
            si=si,
            moves=self.moves[-1] if self.moves else 0,
            done=not self.running,
            session=self.session,
            pheromone=pheromone,
            labeled=None if self.target is None else np.packbits(self.labeled).tobytes(),
            target=self.target,
        )
        return tick, events

    def _start_session(self) -> list[wire.Event]:
        """The next session of the plan: the round's sample (cells by id) and its pheromone."""
        assert self.plan is not None, "a session without a training plan"
        nxt = next(self.plan.sessions, None)
        if nxt is None:
            self.finished, self.session = True, None
            return []
        round, kind = nxt
        idx, seeds = round_draw(self.plan.seed, round, len(self.plan.samples), 1)
        sample = self.plan.samples.pos[idx[0]]
        cells = {i: (int(r), int(c)) for i, (r, c) in enumerate(sample)}
        placed, self.pos = self.pos, {i: cells[i] for i in self.pos if i in cells}
        self.waiting |= set(placed) - set(self.pos)  # agents the sample has no cell for
        events = self._place(cells)
        self.session = wire.Session(kind=kind, phase=Phase.PLACE, round=round, seed=int(seeds[0]))
        self.si0 = self._si()
        self.sample_pheromone = wire.array_bytes(self.plan.samples.pheromone[idx[0]], np.float64)
        return events

    def intent(self, msg: wire.Intent) -> None:
        if msg.step == self.t and msg.id in self.expected and msg.id not in self.intents:
            self.intents[msg.id] = msg
            self.misses.pop(msg.id, None)

    def late(self) -> list[wire.Event]:
        """The step's deadline passed: every agent still owing its intent stays put this step;
        one that missed `evict_after` deadlines running is removed (its cell freed). When not
        one of several agents answered, the stall is the world's own (it, or its router, was
        frozen or cut off: its intents are still on their way), and none of them is counted
        late: a stalled bus must not evict the swarm. A member that stays silent alone is."""
        owing = sorted(self.expected - set(self.intents)) if self.acting else []
        stalled = len(owing) > 1 and not set(self.intents) & self.expected
        if stalled:
            log.warning("world: no intent at all by the deadline of step %d: a stall, nobody counted late", self.t)
        out = []
        for agent in owing:
            if stalled:
                self.intents[agent] = wire.Intent(step=self.t, id=agent, action=rules.STOP, priority=0.0)
                continue
            self.misses[agent] = self.misses.get(agent, 0) + 1
            r, c = self.pos[agent]
            out.append(wire.Event(kind="missed", id=agent, step=self.t, row=r, col=c))
            if self.misses[agent] < self.evict_after:
                self.intents[agent] = wire.Intent(step=self.t, id=agent, action=rules.STOP, priority=0.0)
            elif (ev := self.leave(agent)) is not None:
                self.evicted.add(agent)
                out.append(ev)
        return out

    def step_complete(self) -> bool:
        return self.acting and self.expected <= set(self.intents)

    def resolve(self) -> None:
        """All moves of the step at once, then SI."""
        ids, cells = self._arrays()
        pos, alive = rules.one_run(cells)
        action = np.array([[self.intents[i].action for i in ids]], dtype=np.int64)
        if self.session is not None and self.session.phase == Phase.PLACE:
            action[:] = rules.STOP  # placing only: nobody moves
        priority = np.array([[self.intents[i].priority for i in ids]], dtype=np.float64)
        occ = rules.occupancy(pos, alive, self.labeled.shape)
        new_pos, moved = rules.resolve_moves(pos, action, priority, ids, occ, alive)
        self.pos = {int(i): (int(r), int(c)) for i, (r, c) in zip(ids, new_pos[0])}
        self.moves.append(int(moved.sum()))
        self.si.append(self._si())

    def agent_ticks(self, tick: wire.Tick, radius: int, members: Iterable[int], wait: float) -> list[wire.AgentTick]:
        """Each member's own part of `tick`: a placed agent its cell, 3x3 block of ids and the
        occupancy of its sensing window of `radius` (what the agent process used to compute from
        the whole tick); a member with no cell (waiting, or evicted) only the step. `wait`: how
        long an agent waits this step for its window and for a silent neighbour."""
        ids, cells = self._arrays()
        side = 2 * radius + 1
        common = {
            "step": tick.step,
            "wait": wait,
            "side": side,
            "si": tick.si,
            "moves": tick.moves,
            "done": tick.done,
            "session": tick.session,
            "changed": self.applied if self.target is not None else None,
        }
        out = []
        if len(ids):
            pos, alive = rules.one_run(cells)
            index = rules.occupancy(pos, alive, self.labeled.shape)
            block = rules.around(np.where(index != rules.EMPTY, ids[np.maximum(index, 0)], rules.EMPTY), pos)[0]
            taken = np.packbits(windows(index != rules.EMPTY, pos, radius, fill=False)[0].reshape(len(ids), -1), axis=1)
            for i, agent in enumerate(ids.tolist()):
                out.append(
                    wire.AgentTick(
                        id=agent,
                        cell=(int(cells[i, 0]), int(cells[i, 1])),
                        block=wire.array_bytes(block[i], wire.IDS),
                        taken=taken[i].tobytes(),
                        **common,
                    )
                )
        out += [wire.AgentTick(id=agent, **common) for agent in sorted(set(members) - set(self.pos))]
        return out

    def _arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """Ids (ascending) and their cells (n, 2): the order of ticks and of move arbitration."""
        ids = np.array(sorted(self.pos), dtype=np.int64)
        return ids, np.array([self.pos[i] for i in ids], dtype=np.int64).reshape(-1, 2)

    def _si(self) -> float:
        return float(rules.similarity(self.labeled, *rules.one_run(self._arrays()[1]))[0])


class WorldCore:
    """The world's side of the protocol: answers `info`, tracks members by their liveliness
    tokens, collects intents and publishes ticks and membership events."""

    def __init__(
        self,
        world: World,
        info: wire.Info,
        keys: wire.Keys,
        start_timeout: float,
        step_deadline: float,
        resume: bool = False,
        clock: bytes | None = None,
        target: bytes | None = None,
        deadline_per_agent: float = 0.0,
    ):
        """With `resume` it takes over a running swarm (a restart): it starts from the cells the
        members announce, and `clock` (what it saved: the last step it published), never from
        the start cells; `target` (what it saved: the last live change of target) is applied
        again from its step. A step's deadline is `step_deadline`, or `deadline_per_agent` for
        each agent placed if that is longer: a swarm that grows as it runs (`swarmctl add`)
        takes longer per step without being faulty."""
        self.world, self.info, self.keys = world, info, keys
        self.radius = info.sirl_config().sensing.radius
        self.start_timeout, self.step_deadline, self.resume = start_timeout, step_deadline, resume
        self.deadline_per_agent = deadline_per_agent
        self.clock = int(clock) if clock is not None and clock.strip().isdigit() else -1
        self.announced: dict[int, tuple[int, tuple[int, int]]] = {}  # agent -> (step, cell)
        self.tokens: dict[int, int] = {}  # member -> the pid of its token: only that token counts
        self.going: dict[int, int] = {}  # member -> the pid of its token that went, within the grace
        self.linked = True  # the world's own link to its router (events.Link)
        self.gathering = False
        # the services whose tokens are up (each declares its token after its subscriptions): the
        # first tick waits for both, or step 0 would have no windows, and a short hand-set run
        # could end before its virtual agent (which imports torch after its fork) had joined
        self.services = {keys.alive_service(name): False for name in WAITED}
        saved = wire.decode(wire.Target, target, "ctl", wire.Counters("restore")) if target is not None else None
        if saved is not None and saved.step is not None and saved.rows * saved.cols == world.labeled.size:
            world.changes[saved.step] = (saved.labeled_map(), saved.shape)

    def start(self) -> list[events.Effect]:
        k = self.keys
        return [
            *([events.Arm("gather", RESUME_S)] if self.resume else []),
            events.Serve(k.info(), wire.Empty),
            events.Serve(k.target(), wire.Target),
            events.Subscribe(k.intent(), wire.Intent),
            events.Subscribe(k.announce(), wire.Announce),
            events.WatchLink(),
            events.Watch(k.alive_agents()),
            *(events.Watch(key) for key in self.services),
            events.Token(k.alive_service("world")),
            events.Arm("start", self.start_timeout),
        ]

    def handle(self, event: events.Event) -> list[events.Effect]:
        world, start = self.world, False
        out: list[events.Effect] = []
        match event:
            case events.Asked(key, _, query) if key == self.keys.info():
                out.append(events.Answer(query, key, self.info))
            case events.Asked(key, wire.Target() as target, query) if key == self.keys.target():
                out += self._retarget(query, target)
            case events.Presence(key, alive) if key in self.services:
                self.services[key] = alive
            case events.Presence(key, alive):
                out += self._presence(key, alive)
            case events.Link(up):
                self.linked = up
                out += [events.Arm(_going(agent), RELINK_S) for agent in self.going] if up else []
            case events.Fired(timer) if timer.startswith(GOING) and self.linked:
                out += self._depart(int(timer.removeprefix(GOING)))
            case events.Received(key, wire.Intent() as intent):
                if (why := checks.said(self.keys, key, intent.id, intent.priority)) is not None:
                    return [events.Drop("intent", why, intent.id)]
                world.intent(intent)
            case events.Received(key, wire.Announce() as a) if (why := checks.said(self.keys, key, a.id)) is not None:
                return [events.Drop("announce", why, a.id)]
            case events.Received(_, wire.Announce() as a) if self.resume and world.t < 0:
                if not self.announced:  # the others have RESUME_S to be heard
                    out += [events.Disarm("start"), events.Arm("gather", RESUME_S)]
                self.announced[a.id] = (a.step, (a.row, a.col))
                if world.waiting <= set(self.announced):
                    out += self._resume()
            case events.Fired("start") if not self.resume:
                start = True  # whoever has joined by now starts
            case events.Fired("gather") if self.resume and world.t < 0 and (self.announced or self.clock >= 0):
                out += self._resume()
            case events.Fired("gather") if self.resume:
                self.resume = False  # no tick was ever published: a fresh start after all
            case events.Fired("deadline"):
                out += [events.Put(self.keys.event(ev.kind), ev) for ev in world.late()]
        if world.t < 0 and not self.resume and (start or (world.ready_to_start() and all(self.services.values()))):
            out += [events.Disarm("start"), *self._publish()]
        if world.step_complete():
            world.resolve()
            out += self._publish()
        return out

    def _retarget(self, query, target: wire.Target) -> list[events.Effect]:
        """A change of target from the launcher (ctl/target): refused if it does not fit the
        grid or comes with no run to change (training, or over); else it applies from the next
        tick, which carries the new labeled map (docs/retarget.md). Saved, so that a restarted
        world applies it again."""
        world, key = self.world, self.keys.target()
        why = checks.target(target, world.labeled.shape)
        if why is None and world.plan is not None:
            why = "a training run keeps its shape"
        if why is None and world.finished:
            why = "the run is over"
        if why is not None:
            return [events.Drop("ctl", why, "launcher"), events.Answer(query, key, wire.Retargeted(error=why))]
        labeled = target.labeled_map()
        step = world.retarget(labeled, target.shape)
        saved = target.model_copy(update={"step": step})
        answer = wire.Retargeted(step=step, shape=target.shape, cells=int(labeled.sum()))
        return [events.Save("target", wire.encode(saved)), events.Answer(query, key, answer)]

    def _presence(self, key: str, alive: bool) -> list[events.Effect]:
        """A member is the first token of its id; another token of that id (a forgery, or a
        process started twice) is refused. Only the member's own token leaving frees its
        cell, once it has stayed gone for the grace; a new token of a member whose token went
        (the agent restarted) ends the old one's grace at once."""
        who = self.keys.agent_of_token(key)
        if who is None:
            return []
        agent, pid = who
        out: list[events.Effect] = []
        if alive and self.going.get(agent, pid) != pid:
            out += self._depart(agent)
        if self.tokens.get(agent, pid) != pid:
            return [*out, events.Drop("alive", "a second token for a member", agent)]
        if alive:
            if self.going.pop(agent, None) is not None:
                out.append(events.Disarm(_going(agent)))
            self.tokens[agent] = pid
            self.world.join(agent)
            return out
        self.going[agent] = pid
        return [*out, events.Arm(_going(agent), GRACE_S)]

    def _depart(self, agent: int) -> list[events.Effect]:
        """A member whose token stayed gone leaves: its cell freed, `left` published."""
        if self.going.pop(agent, None) is None:
            return []
        self.tokens.pop(agent, None)
        ev = self.world.leave(agent)
        return [events.Disarm(_going(agent)), *([] if ev is None else [events.Put(self.keys.event(ev.kind), ev)])]

    def _resume(self) -> list[events.Effect]:
        believed = World.credible(self.announced, self.clock)
        drops: list[events.Effect] = [
            events.Drop("announce", f"step {step} is after the world's last", agent)
            for agent, (step, _) in sorted(self.announced.items())
            if agent not in believed
        ]
        self.world.resume(believed, self.clock)
        return [*drops, events.Disarm("gather"), *self._publish()]

    def _publish(self) -> list[events.Effect]:
        """The next tick and its events; after a learn-only tick (nobody acts), the one after it at once."""
        out: list[events.Effect] = []
        while True:
            tick, evs = self.world.next_tick()
            if tick.target is not None and self.info.changed != self.world.applied:  # joiners' info: the new target
                update = {"shape": tick.target, "labeled": tick.labeled, "changed": self.world.applied}
                self.info = self.info.model_copy(update=update)
            out += [events.Put(self.keys.event(ev.kind), ev) for ev in evs]
            out.append(events.Put(self.keys.tick(), tick))
            deadline = max(self.step_deadline, self.deadline_per_agent * len(self.world.pos))
            wait = min(deadline / WAITS_PER_DEADLINE, wire.MAX_WAIT_S)
            mine = self.world.agent_ticks(tick, self.radius, self.tokens, wait)
            out += [events.Put(self.keys.agent_tick(t.id), t) for t in mine]
            out.append(events.Save("clock", str(tick.step).encode()))
            if self.world.acting:
                return [*out, events.Arm("deadline", deadline)]
            if not self.world.running:
                return [*out, events.Disarm("deadline")]
