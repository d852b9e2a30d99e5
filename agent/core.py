"""One swarm member's core: its side of the step protocol, free of any I/O (transport.events).

Step t, as seen by an agent (docs/distributed.md):
  1. its own tick t (`tick/<id>`, wire.AgentTick) gives its cell, its 3x3 block of agent ids
     (rules.around) and which cells of its sensing window hold an agent; its labeled bit
     comes from the shape of the world's `info` (asked again after a change of target);
  2. with its candidate window of step t, which the pheromone server pushes to `sense/<id>`
     (it may arrive before the tick), step.view.perceive and policy.decide give its
     attractor, priority and action;
  3. it publishes its priority on `coord/<row>/<col>` of its cell and waits for the
     priorities of the neighbours it saw in its block (policy's neighbourhood; never for one
     that `left`, for one that froze at most `coord_timeout` s or the tick's `wait`, paced by
     the world to the swarm); rules.outranks says if it acts;
  4. it sends its `intent` (its action if it won, else STOP) to the world.

Subscriptions to coord cells follow the agent: before sending an intent to move that the
world can let through (to a cell on the grid, free at the start of the step) it also
subscribes to the cells around its target, so the subscriptions are in place before any
neighbour can publish for the next step. An agent whose neighbourhood was not subscribed
before its tick arrived (it just joined) publishes its priority but stays put that step.

Training (a tick with a session): the agent learns from each step it took once the next
tick shows the result (learning.training.Learner) and sends its gradient on `grad`; it
decides its next step only with the weights of the virtual agent's update that followed.
"""

from __future__ import annotations

import logging
from collections import deque
from typing import TYPE_CHECKING

import numpy as np

from learning.learned import LearnedPolicy
from learning.schedule import syncs_targets
from sim.methods import make_agent_policy
from step import rules
from step.sessions import Kind, Phase, session_neighbourhood
from step.view import Policy, View, random_start
from transport import checks, events, wire

if TYPE_CHECKING:
    from learning.training import Learner, Took

log = logging.getLogger("sirl.agent")
COORD_TIMEOUT_S = 0.5  # for a silent neighbour's priority (below the world's step deadline)
SENSE_TIMEOUT_S = 0.5  # for the pheromone server's window
FORGOTTEN_AFTER = 3  # ticks without its cell after which a placed agent knows it was removed
ANNOUNCE_S = 0.2  # a restarted world: how often the agent tells it its cell until its first tick
WEIGHTS_TIMEOUT_S = 0.8  # training: for the update after its gradient (the virtual agent may be restarting)


class AgentLogic:
    """What one agent computes in a step, from the tick, its window and its neighbours'
    priorities (R = N = 1 calls of the shared rules)."""

    def __init__(self, agent: int, info: wire.Info, policy: Policy):
        self.id, self.policy = agent, policy
        self.labeled = info.labeled_map()
        self.cfg = info.sirl_config()
        self.seed = info.seed
        self.ids = np.array([agent], dtype=np.int64)
        self.offsets = rules.NEIGHBOURHOODS[policy.neighbourhood]
        self.changed = info.changed  # the step of the change of target its map is from
        self.start = tuple(random_start(self.labeled, info.agents, info.seed)[agent]) if agent < info.agents else None
        self.t = -1
        self.tick: wire.AgentTick | None = None
        self.pos: tuple[int, int] | None = None
        self.block: np.ndarray = np.empty(0)
        self.taken = np.zeros((1, 1, 1, 1), dtype=bool)  # which cells of its window hold an agent, from the tick
        self.gone: dict[int, int] = {}  # neighbour that left -> the step of its `left`
        # (step, id, cell it was published from) -> priority: one from the wrong cell never
        # hides the sender's own (docs/security.md)
        self.heard: dict[tuple[int, int, tuple[int, int] | None], float] = {}
        self.where: dict[int, tuple[int, int]] = {}  # neighbour waited for -> the cell the tick places it on
        self.priority, self.action, self.won, self.coordinated = 0.0, rules.STOP, False, False

    @property
    def session(self) -> wire.Session | None:
        return self.tick.session if self.tick is not None else None

    @property
    def exchanges(self) -> bool:
        """Priorities are exchanged this step (step.sessions.session_neighbourhood)."""
        kind = self.session.kind if self.session is not None else None
        return bool(rules.NEIGHBOURHOODS[session_neighbourhood(self.policy.neighbourhood, kind)])

    def ring(self, cell) -> set[tuple[int, int]]:
        """The coord cells this agent listens to when it stands on `cell`."""
        h, w = self.labeled.shape
        r, c = cell
        return {(r + dr, c + dc) for dr, dc in self.offsets if 0 <= r + dr < h and 0 <= c + dc < w}

    def on_tick(self, tick: wire.AgentTick) -> bool:
        """Take its tick; True when this agent is placed on it and the run goes on."""
        self.t, self.tick = tick.step, tick
        self.heard = {k: p for k, p in self.heard.items() if k[0] >= tick.step}
        if tick.cell is None or tick.done:
            self.pos = None
            return False
        self.pos = tick.cell
        self.block = tick.block_ids().reshape(1, 1, 9)
        back = set(self.block.ravel().tolist()) & {i for i, step in self.gone.items() if step < tick.step}
        for agent in back:  # placed again since it left (a member whose router came back)
            del self.gone[agent]
        self.taken = tick.taken_map()[None, None]  # (1, 1, side, side): View.taken
        return True

    def take_target(self, info: wire.Info) -> None:
        """A change of target (docs/retarget.md): the world's info names the map in force."""
        self.labeled, self.changed = info.labeled_map(), info.changed

    def perceive(self, window: np.ndarray) -> View:
        """What the agent knows this step: attractor, neighbours, state (step.view.perceive).
        Draws use (seed, id, step), or in a training session (its seed, id, its t)."""
        seed, step = (self.seed, self.t) if self.session is None else (self.session.seed, self.session.t)
        return View.perceived(
            step=step,
            seeds=np.array([seed], dtype=np.uint64),
            ids=self.ids,
            pos=np.array([[self.pos]], dtype=np.int64),
            block=self.block,
            window=window[None, None],
            labeled=self.labeled,
            cfg=self.cfg,
            taken=self.taken,
        )

    def decide(self, view: View, coordinated: bool) -> wire.Coord:
        """Priority and action; the priority to publish. With `coordinated` False the agent
        will not wait for its neighbours and stays put this step."""
        priority, action = self.policy.decide(view)
        self.priority, self.action = float(priority[0, 0]), int(action[0, 0])
        block, (r, c) = self.block[0, 0].reshape(3, 3), self.pos or (0, 0)
        offsets = self.offsets if self.exchanges and coordinated else []
        self.where = {
            int(block[dr + 1, dc + 1]): (r + dr, c + dc) for dr, dc in offsets if block[dr + 1, dc + 1] != rules.EMPTY
        }
        self.coordinated = coordinated
        return wire.Coord(step=self.t, id=self.id, priority=self.priority)

    def hear(self, msg: wire.Coord, cell: tuple[int, int] | None) -> None:
        """A priority published on `cell`'s key, of this step or the next (kept until then)."""
        if self.t <= msg.step <= self.t + 1:
            self.heard.setdefault((msg.step, msg.id, cell), msg.priority)

    def _heard(self, agent: int) -> bool:
        """Its priority of this step came, from the cell the tick places it on."""
        return (self.t, agent, self.where[agent]) in self.heard

    def misplaced(self) -> list[int]:
        """Neighbours whose priority came from another cell than theirs (refused, not heard)."""
        wrong = {i for t, i, cell in self.heard if t == self.t and i in self.where and cell != self.where[i]}
        return sorted(wrong)

    def forget(self, agent: int, step: int) -> None:
        self.gone[agent] = step

    def missing(self) -> list[int]:
        return [i for i in self.where if not self._heard(i) and i not in self.gone]

    def intent(self) -> wire.Intent:
        """Conflict avoidance over the priorities heard (a silent neighbour counts as absent)."""
        heard = [i for i in self.where if self._heard(i)]
        their_p = np.array([self.heard[(self.t, i, self.where[i])] for i in heard], dtype=np.float64)
        self.won = self.coordinated and bool(
            rules.outranks(
                self.priority, self.id, their_p, np.array(heard, dtype=np.int64), np.ones(len(heard), dtype=bool)
            )
        )
        return wire.Intent(
            step=self.t, id=self.id, action=self.action if self.won else rules.STOP, priority=self.priority
        )

    def target(self, action: int) -> tuple[int, int]:
        assert self.pos is not None, "target of an agent not placed"
        dr, dc = rules.MOVES[action]
        return self.pos[0] + int(dr), self.pos[1] + int(dc)

    def may_move(self, action: int) -> bool:
        """Whether the world can let `action` through: its target on the grid, and free at the
        start of the step as its tick's block shows, or held by an agent that has left since
        (rules.resolve_moves refuses any other move, whatever the priorities). A departure it
        hears of only after it acts can still free the target: then it arrives unsubscribed
        and stays put one step, as a newcomer does."""
        (r, c), (dr, dc) = self.target(action), rules.MOVES[action]
        h, w = self.labeled.shape
        occupant = int(self.block[0, 0, (dr + 1) * 3 + dc + 1])
        return 0 <= r < h and 0 <= c < w and (occupant == rules.EMPTY or occupant in self.gone)


class AgentCore:
    """The agent's protocol: join (info, then the weights for a learned policy), then the
    steps, each waiting in turn for its tick, its window, its neighbours' priorities and,
    in training, the weights of the last update."""

    def __init__(
        self,
        agent: int,
        method: str,
        pid: int,
        keys: wire.Keys,
        coord_timeout: float = COORD_TIMEOUT_S,
        sense_timeout: float = SENSE_TIMEOUT_S,
    ):
        self.id, self.method, self.pid, self.keys = agent, method, pid, keys
        self.coord_timeout, self.sense_timeout = coord_timeout, sense_timeout
        self.logic: AgentLogic | None = None
        self.joined: dict[str, np.ndarray] | None = None  # a policy with nets: the weights it joined with
        self.learner: Learner | None = None  # training: made at its first session (_learner)
        self.listening: set[tuple[int, int]] = set()  # coord cells subscribed
        self.ticks: deque[wire.AgentTick] = deque()  # a tick waits until the step before it is done
        self.asking = False  # for the info of a change of target its next tick is decided on
        self.clock = checks.Clock()  # the newest step taken or queued
        self.windows: dict[int, np.ndarray] = {}  # step -> window, of this step or the next
        self.sensing = self.sense_late = False  # waiting for the window / it did not come
        self.listening_for = self.coord_late = False  # waiting for the neighbours / they did not all answer
        self.view: View | None = None  # perceived, not yet decided
        self.decided: View | None = None  # the view of the step being decided
        self.took: Took | None = None  # training: the step to learn from
        self.owed: int | None = None  # training, an agent without nets: the step it answers for
        # training: the act step whose update it decides with (it sent that step's gradient),
        # the newest step whose update it holds, and its target nets' round
        self.need, self.updated, self.synced_round = -1, -1, 0
        self.coordinated = False
        self.announcing: int | None = None  # the step of the cell announced to a restarted world
        self.was_placed, self.absent = False, 0  # a member once; ticks running without its cell

    @property
    def policy(self) -> Policy:
        return self._logic().policy

    @property
    def nets(self) -> LearnedPolicy:
        """The policy, when it has nets (it takes the virtual agent's weights)."""
        assert isinstance(self.policy, LearnedPolicy), f"{self.method}: a policy without nets"
        return self.policy

    def _logic(self) -> AgentLogic:
        """The step logic, there from the swarm's `info` on (every event of a member)."""
        assert self.logic is not None, f"agent {self.id}: not joined yet"
        return self.logic

    def start(self) -> list[events.Effect]:
        return [events.Ask(self.keys.info(), wire.Empty(), wire.Info)]

    def handle(self, event: events.Event) -> list[events.Effect]:
        k, logic = self.keys, self.logic
        match event:
            case events.Answered(key, None):
                return [events.ask_later(key)]
            case events.Fired(timer) if timer == k.info():
                return self.start()
            case events.Fired(timer) if timer == k.weights_latest():
                return [events.Ask(k.weights_latest(), wire.Empty(), wire.Weights)]
            case events.Answered(_, wire.Info() as info) if logic is None:
                return self._joined(info)
            case events.Answered(key, wire.Info() as info) if self.asking:
                if info.changed is None or not self.ticks or info.changed < (self.ticks[0].changed or 0):
                    return [events.ask_later(key)]  # not yet the world's info of that change
                self.asking = False
                self._logic().take_target(info)
            case events.Answered(key, wire.Weights() as w) if self.joined is None:
                if (why := checks.params(w.params, self.nets.shapes())) is not None:
                    return [events.Drop("weights", why, "virtual_agent"), events.ask_later(key)]
                self.joined = w.arrays()
                self.nets.load_parameters(self.joined, w.version)
                self.updated = -1 if w.step is None else w.step
                return self._member()
            case events.Presence(_, True):  # the world came back (its restart, or this agent's router's)
                self.clock.reopen()
                if logic is not None and logic.pos is not None and logic.t >= 0:
                    self.announcing = logic.t  # where this agent stands, for a restarted world
                    return self._announce()
            case events.Fired("announce") if self.announcing is not None and self.clock.last <= self.announcing:
                return self._announce()  # until the restarted world's first tick comes
            case events.Asked(key, _, query) if key == k.kill(self.id):
                return [events.Answer(query, key, wire.Killed(id=self.id, pid=self.pid)), events.Exit()]
            case events.Received(_, wire.AgentTick() as tick):
                side = 2 * self._logic().cfg.sensing.radius + 1
                taken = checks.agent_tick(tick, self.id, self._logic().labeled.shape, side) or self.clock.take(
                    tick.step
                )
                if isinstance(taken, str):
                    return [events.Drop("tick", taken, "world")]
                if taken:
                    self.ticks.append(tick)  # a repeated or stale tick is never acted on twice
            case events.Received(_, wire.Window() as w) if w.id == self.id and w.step >= self._logic().t:
                if (why := checks.window(w, 2 * self._logic().cfg.sensing.radius + 1)) is not None:
                    return [events.Drop("sense", why, "pheromone_server")]
                self.windows[w.step] = w.dense
                if len(self.windows) > 2:
                    del self.windows[min(self.windows)]
            case events.Received(key, wire.Coord() as c):
                if (why := checks.said(k, key, c.id, c.priority)) is not None:
                    return [events.Drop("coord", why, c.id)]
                self._logic().hear(c, k.coord_cell(key))
            case events.Received(_, wire.Event() as ev) if ev.id == self.id:
                if self._logic().pos != (ev.row, ev.col):  # not placed yet: its predecessor of that id left
                    return [events.Drop("event", "a departure from a cell it does not stand on", "world")]
                log.warning("agent %d: evicted at step %d (deadlines missed): leaving", self.id, ev.step)
                return [events.Exit()]
            case events.Received(_, wire.Event() as ev):
                self._logic().forget(ev.id, ev.step)
            case events.Received(_, wire.Weights() as w) if w.version > self.nets.version:
                if (why := checks.params(w.params, self.nets.shapes())) is not None:
                    return [events.Drop("weights", why, "virtual_agent")]
                self.nets.load_parameters(w.arrays(), w.version)
                self.updated = max(self.updated, -1 if w.step is None else w.step)
            case events.Fired("sense") if self.sensing:
                self.sense_late = True
            case events.Fired("coord") if self.listening_for:
                self.coord_late = True
            case events.Fired("weights") if self.joined is not None and self.updated < self.need:
                log.warning(
                    "agent %d: no weights update of step %d; deciding with version %d",
                    self.id,
                    self.need,
                    self.nets.version,
                )
                self.need = self.updated
        return self._advance() if logic is not None and self._is_member() else []

    def _announce(self) -> list[events.Effect]:
        """The cell of the last tick seen, to a restarted world, again every ANNOUNCE_S."""
        r, c = self._logic().pos or (0, 0)
        msg = wire.Announce(id=self.id, step=self._logic().t, row=r, col=c)
        return [events.Put(self.keys.announce(self.id), msg), events.Arm("announce", ANNOUNCE_S)]

    def _learner(self) -> Learner:
        """Training: what learns with its nets, made when its first session needs it, so that a
        formation swarm's agents never load torch (docs/scaling.md). Its target nets start as
        the weights it joined with, as they did when the agent made its nets on joining."""
        if self.learner is None:
            from learning.training import Learner

            assert self.joined is not None, "a member with nets"
            self.learner = Learner(self.nets.torch_brain(self.joined), self.nets.variant, self._logic().cfg)
        return self.learner

    def _joined(self, info: wire.Info) -> list[events.Effect]:
        """The swarm's description is in: the policy, then its weights if it has nets."""
        self.logic = AgentLogic(self.id, info, make_agent_policy(self.method, info.sirl_config().net))
        if self._has_nets():  # a policy with nets takes the virtual agent's weights
            return [events.Ask(self.keys.weights_latest(), wire.Empty(), wire.Weights)]
        return self._member()

    def _has_nets(self) -> bool:
        return isinstance(self.policy, LearnedPolicy)

    def _is_member(self) -> bool:
        """Joined: it has the swarm's info and, if its policy has nets, their weights."""
        return self.joined is not None or not self._has_nets()

    def _member(self) -> list[events.Effect]:
        """Subscribe to what a member needs, then show itself to the world (its token)."""
        k, logic = self.keys, self._logic()
        out: list[events.Effect] = []
        if self.joined is not None:
            out.append(events.Subscribe(k.weights(), wire.Weights))
        out += [
            events.Subscribe(k.agent_tick(self.id), wire.AgentTick),
            events.Subscribe(k.sense(self.id), wire.Window),
            events.Subscribe(k.event("left"), wire.Event),
            events.Watch(k.alive_service("world")),
            events.Serve(k.kill(self.id), wire.Empty),
        ]
        if logic.start is not None:
            out += self._listen(logic.ring(logic.start), keep=False)
        return out + [events.Token(k.alive_agent(self.id, self.pid))]

    def _listen(self, cells: set[tuple[int, int]], keep: bool) -> list[events.Effect]:
        """Subscribe to the coord cells `cells`; with `keep`, drop every other one."""
        out: list[events.Effect] = [
            events.Subscribe(self.keys.coord(*c), wire.Coord) for c in sorted(cells - self.listening)
        ]
        self.listening |= cells
        if keep:
            out += [events.Unsubscribe(self.keys.coord(*c)) for c in sorted(self.listening - cells)]
            self.listening &= cells
        return out

    def _advance(self) -> list[events.Effect]:
        """Go as far through the step as what has arrived allows."""
        out: list[events.Effect] = []
        while self._next(out):
            pass
        return out

    def _next(self, out: list[events.Effect]) -> bool:
        """One move of the step protocol, appended to `out`; False when it must wait."""
        k, logic = self.keys, self._logic()
        if not (self.sensing or self.view is not None or self.listening_for or self.asking) and self.ticks:
            changed = self.ticks[0].changed  # a change of target applies from its tick on
            if changed is not None and (logic.changed is None or changed > logic.changed):
                self.asking = True
                out.append(events.Ask(k.info(), wire.Empty(), wire.Info))
                return False
            tick = self.ticks.popleft()
            placed = logic.on_tick(tick)
            self.absent = 0 if placed or tick.done else self.absent + 1
            if self.absent >= FORGOTTEN_AFTER and self.was_placed:
                log.warning("agent %d: not placed for %d ticks (evicted unheard): leaving", self.id, self.absent)
                out.append(events.Exit())
                return False
            self.was_placed |= placed
            if placed:
                assert logic.pos is not None  # placed on this tick
                ring = logic.ring(logic.pos)
                self.coordinated = ring <= self.listening
                out += self._listen(ring, keep=True)
                if logic.session is not None and logic.session.phase == Phase.PLACE:
                    out.append(
                        events.Put(
                            k.intent(self.id), wire.Intent(step=logic.t, id=self.id, action=rules.STOP, priority=0.0)
                        )
                    )
                else:
                    self.sensing = True
                    out.append(events.Arm("sense", max(self.sense_timeout, tick.wait)))
            return True
        if self.sensing and (logic.t in self.windows or self.sense_late):
            self._perceive(out)
            return True
        if self.view is not None and (self.joined is None or self.updated >= self.need):
            self._decide(out)
            return True
        if self.listening_for and (self.coord_late or not logic.missing()):
            self._act(out)
            return True
        return False

    def _perceive(self, out: list[events.Effect]) -> None:
        """The window is in (or late): the view; in training, the gradient of the step before."""
        k, logic = self.keys, self._logic()
        if logic.t not in self.windows:
            log.warning("agent %d: no pheromone window for step %d", self.id, logic.t)
        side = 2 * logic.cfg.sensing.radius + 1
        view = logic.perceive(self.windows.pop(logic.t, np.zeros((side, side), np.float32)))
        self.sensing = self.sense_late = False
        out.append(events.Disarm("sense"))
        if self.owed is not None:  # no nets to learn with: it still answers for its step
            out.append(events.Put(k.grad(self.id), wire.Grad.of(self.owed, self.id, 0, None)))
            self.owed = None
        if self.took is not None:  # the result of the step it took: its gradient to the virtual agent
            assert self.learner is not None and logic.tick is not None and logic.tick.si is not None
            grads = self.learner.gradient(self.took, view, logic.tick.si)
            out.append(events.Put(k.grad(self.id), wire.Grad.of(self.took.step, self.id, self.nets.version, grads)))
            self.need, self.took = self.took.step, None  # the update of that step, or of a later one
            out.append(events.Arm("weights", WEIGHTS_TIMEOUT_S))
        self.view = None if logic.session is not None and logic.session.phase == Phase.LEARN else view

    def _decide(self, out: list[events.Effect]) -> None:
        logic = self._logic()
        session = logic.session
        if session is not None and self.joined is not None:  # Evaluation: greedy; Behavior: sampled
            self.nets.greedy = session.kind == Kind.EVALUATION
            if syncs_targets(session.round, logic.cfg.train.target_period) and session.round > self.synced_round:
                self._learner().brain.sync_targets()
                self.synced_round = session.round
        assert self.view is not None and logic.pos is not None  # perceived, on a placed cell
        coord = logic.decide(self.view, self.coordinated)
        if logic.exchanges:
            out.append(events.Put(self.keys.coord(*logic.pos, self.id), coord))
        self.decided, self.view = self.view, None
        if self.joined is not None:
            out.append(events.Disarm("weights"))
        self.listening_for = True
        assert logic.tick is not None  # deciding on a tick
        out.append(events.Arm("coord", max(self.coord_timeout, logic.tick.wait)))

    def _act(self, out: list[events.Effect]) -> None:
        """Conflict avoidance is settled (or timed out): the intent, and what training remembers."""
        logic = self._logic()
        if logic.missing():
            log.warning("agent %d: no priority from %s at step %d", self.id, logic.missing(), logic.t)
        out += [events.Drop("coord", "a priority from a cell it does not stand on", i) for i in logic.misplaced()]
        intent = logic.intent()
        if intent.action != rules.STOP and logic.may_move(intent.action):  # a refused move would drop them again
            out += self._listen(logic.ring(logic.target(intent.action)), keep=False)
        out.append(events.Put(self.keys.intent(self.id), intent))
        if logic.session is not None and self.joined is None:
            self.owed = logic.t
        elif logic.session is not None:
            assert self.decided is not None and logic.tick is not None and logic.tick.si is not None
            self.took = self._learner().took(
                logic.t, logic.session.kind, self.decided, logic.action, logic.won, logic.tick.si
            )
        self.listening_for = self.coord_late = False
        out.append(events.Disarm("coord"))
