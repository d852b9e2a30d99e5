"""One swarm member as its own process.

Step t, as seen by an agent (docs/distributed.md):
  1. `tick` t gives every placed agent's cell: the agent finds its own, its 3x3 block of
     agent ids (rules.around) and its labeled bit (the shape comes from the world's `info`);
  2. with its candidate window of step t, which the pheromone server pushes to `sense/<id>`
     (it may arrive before the tick), step.view.perceive and policy.decide give its
     attractor, priority and action;
  3. it publishes its priority on `coord/<row>/<col>` of its cell and waits for the
     priorities of the neighbours it saw in its block (policy's neighbourhood; never for one
     that `left`, at most `coord_timeout` s for one that froze); rules.outranks says if it acts;
  4. it sends its `intent` (its action if it won, else STOP) to the world.

Subscriptions to coord cells follow the agent: before sending an intent to move it also
subscribes to the cells around its target, so the subscriptions are in place before any
neighbour can publish for the next step. An agent whose neighbourhood was not subscribed
before its tick arrived (it just joined) publishes its priority but stays put that step.
"""

from __future__ import annotations

import logging
import os
import time
from collections import deque

import numpy as np
from pydantic import Field

from learning.training import Learner, syncs_targets
from transport import bus, wire
from sim.methods import make_agent_policy
from step import rules
from step.config import SirlConfig
from step.view import Policy, View, perceive, random_start

log = logging.getLogger("sirl.agent")


class AgentLogic:
    """An agent's side of the step protocol, free of any transport (tested in-process)."""

    def __init__(self, agent: int, info: wire.Info, policy: Policy):
        self.id, self.policy = agent, policy
        self.labeled = info.labeled_map()
        self.cfg = SirlConfig.model_validate(info.config)
        self.seed = info.seed
        self.ids = np.array([agent], dtype=np.int64)
        self.offsets = rules.NEIGHBOURHOODS[policy.neighbourhood]
        self.start = tuple(random_start(self.labeled, info.agents, info.seed)[agent]) if agent < info.agents else None
        self.t = -1
        self.tick: wire.Tick | None = None
        self.pos: tuple[int, int] | None = None
        self.block = np.empty(0)
        self.gone: set[int] = set()
        self.heard: dict[tuple[int, int], float] = {}   # (step, id) -> priority
        self.waiting: list[int] = []
        self.priority, self.action, self.won = 0.0, rules.STOP, False

    @property
    def session(self) -> wire.Session | None:
        return self.tick.session if self.tick is not None else None

    @property
    def exchanges(self) -> bool:
        """Priorities are exchanged this step (never in an Evaluation session: every agent acts)."""
        return bool(self.offsets) and not (self.session is not None and self.session.kind == "evaluation")

    def ring(self, cell) -> set[tuple[int, int]]:
        """The coord cells this agent listens to when it stands on `cell`."""
        h, w = self.labeled.shape
        r, c = cell
        return {(r + dr, c + dc) for dr, dc in self.offsets if 0 <= r + dr < h and 0 <= c + dc < w}

    def on_tick(self, tick: wire.Tick) -> bool:
        """Take a tick; True when this agent is placed on it and the run goes on."""
        ids, pos = tick.arrays()
        mine = np.flatnonzero(ids == self.id)
        self.t, self.tick = tick.step, tick
        self.heard = {k: p for k, p in self.heard.items() if k[0] >= tick.step}
        if mine.size == 0 or tick.done:
            self.pos = None
            return False
        self.pos = tuple(int(x) for x in pos[mine[0]])
        alive = np.ones((1, len(ids)), dtype=bool)
        index = rules.occupancy(pos[None], alive, self.labeled.shape)
        occ = np.where(index != rules.EMPTY, ids[np.maximum(index, 0)], rules.EMPTY)
        self.block = rules.around(occ, np.array([[self.pos]]))  # agent ids, (1, 1, 9)
        return True

    def perceive(self, window: np.ndarray) -> View:
        """What the agent knows this step: attractor, neighbours, state (step.view.perceive).
        Draws use (seed, id, step), or in a training session (its seed, id, its t)."""
        seed, step = (self.seed, self.t) if self.session is None else (self.session.seed, self.session.t)
        seeds = np.array([seed], dtype=np.uint64)
        pos = np.array([[self.pos]], dtype=np.int64)
        alive = np.ones((1, 1), dtype=bool)
        inside = rules.on_labeled(self.labeled, pos)
        target, has, nbrs, state = perceive(step, seeds, self.ids, pos, alive, self.block, inside,
                                            window[None, None], self.cfg)
        return View(step, seeds, self.ids, pos, alive, None, self.block, None, None, target, has,
                    nbrs, inside, state, self.cfg.sensing.radius)

    def decide(self, view: View, coordinated: bool) -> wire.Coord:
        """Priority and action; the priority to publish. With `coordinated` False the agent
        will not wait for its neighbours and stays put this step."""
        priority, action = self.policy.decide(view)
        self.priority, self.action = float(priority[0, 0]), int(action[0, 0])
        block = self.block[0, 0].reshape(3, 3)
        offsets = self.offsets if self.exchanges else []
        self.waiting = [int(block[dr + 1, dc + 1]) for dr, dc in offsets if block[dr + 1, dc + 1] != rules.EMPTY]
        self.coordinated = coordinated
        if not coordinated:
            self.waiting = []
        return wire.Coord(step=self.t, id=self.id, priority=self.priority)

    def hear(self, msg: wire.Coord) -> None:
        if msg.step >= self.t:
            self.heard[(msg.step, msg.id)] = msg.priority

    def forget(self, agent: int) -> None:
        self.gone.add(agent)

    def missing(self) -> list[int]:
        return [i for i in self.waiting if (self.t, i) not in self.heard and i not in self.gone]

    def intent(self) -> wire.Intent:
        """Conflict avoidance over the priorities heard (a silent neighbour counts as absent)."""
        heard = [i for i in self.waiting if (self.t, i) in self.heard]
        their_p = np.array([self.heard[(self.t, i)] for i in heard], dtype=np.float64)
        self.won = self.coordinated and bool(rules.outranks(self.priority, self.id, their_p,
                                                            np.array(heard, dtype=np.int64),
                                                            np.ones(len(heard), dtype=bool)))
        return wire.Intent(step=self.t, id=self.id, action=self.action if self.won else rules.STOP,
                           priority=self.priority)

    def target(self, action: int) -> tuple[int, int]:
        dr, dc = rules.MOVES[action]
        return self.pos[0] + int(dr), self.pos[1] + int(dc)


class AgentConfig(bus.BusConfig):
    id: int = Field(ge=0, description="agent id: never reused within a swarm (drives draws and tie-breaks)")
    method: str = Field("dc", description="policy, by sim.methods.make_policy")
    coord_timeout: float = Field(2.0, gt=0, description="seconds to wait for a silent neighbour's priority")
    sense_timeout: float = Field(5.0, gt=0, description="seconds to wait for the pheromone server")


class Listening:
    """The coord subscriptions of one agent, one per cell."""

    def __init__(self, node: bus.Node):
        self.node, self.subs = node, {}

    def covers(self, cells: set) -> bool:
        return cells <= set(self.subs)

    def add(self, cells: set) -> None:
        for cell in cells - set(self.subs):
            self.subs[cell] = self.node.listen(self.node.keys.coord(*cell), "coord", wire.Coord)

    def keep(self, cells: set) -> None:
        self.add(cells)
        for cell in set(self.subs) - cells:
            self.subs.pop(cell).undeclare()


def serve(cfg: AgentConfig, node: bus.Node) -> None:
    info = node.fetch_info()
    policy = make_agent_policy(cfg.method, SirlConfig.model_validate(info.config).net)
    logic = AgentLogic(cfg.id, info, policy)
    keys = node.keys
    learner = None
    if hasattr(policy, "load_parameters"):  # a policy with nets takes the virtual agent's weights
        latest = node.get_until(keys.weights_latest(), wire.Weights)
        policy.load_parameters(latest.tensors(), latest.version)
        policy.brain.sync_targets()  # the target nets start as the weights served, as in process
        learner = Learner(policy.brain, policy.variant, logic.cfg)
        node.listen(keys.weights(), "weights", wire.Weights)
    node.listen(keys.tick(), "tick", wire.Tick)
    node.listen(keys.sense(cfg.id), "window", wire.Window)
    node.listen(keys.event("left"), "event", wire.Event)
    node.serve(keys.kill(cfg.id), "kill", wire.Empty)
    listening = Listening(node)
    if logic.start is not None:
        listening.add(logic.ring(logic.start))
    token = node.token(keys.alive_agent(cfg.id, os.getpid()))
    side = 2 * logic.cfg.sensing.radius + 1
    windows: dict[int, np.ndarray] = {}   # step -> window, of this step or the next
    sensing = deadline = None             # waiting for the window / for the neighbours until
    view = decided = took = None          # perceived, not yet decided / deciding / to learn from
    owed = None                           # training, an agent without nets: the step it answers for
    need, synced_round = 0, 0             # training: weights version to decide with; targets' round
    ticks: deque[wire.Tick] = deque()     # a tick waits until the step before it is done
    try:
        while True:
            idle = sensing is None and view is None and deadline is None
            wait = 0.0 if idle and ticks else min((d for d in (sensing, deadline) if d is not None), default=None)
            item = node.recv(None if wait is None else max(0.0, wait - time.monotonic()))
            if item is not None:
                tag, msg = item
                if tag == "tick":
                    ticks.append(msg)
                elif tag == "window" and msg.id == cfg.id and msg.step >= logic.t:
                    windows[msg.step] = msg.array()
                    if len(windows) > 2:
                        del windows[min(windows)]
                elif tag == "coord":
                    logic.hear(msg)
                elif tag == "event":
                    logic.forget(msg.id)
                elif tag == "weights" and msg.version > policy.version:
                    policy.load_parameters(msg.tensors(), msg.version)
                elif tag == "kill":
                    node.reply(msg[0], keys.kill(cfg.id), wire.Killed(id=cfg.id, pid=os.getpid()))
                    return
            if idle and ticks and logic.on_tick(ticks.popleft()):
                ring = logic.ring(logic.pos)
                coordinated = listening.covers(ring)
                listening.keep(ring)
                if logic.session is not None and logic.session.phase == "place":
                    node.put(keys.intent(), wire.Intent(step=logic.t, id=cfg.id, action=rules.STOP, priority=0.0))
                else:
                    sensing = time.monotonic() + cfg.sense_timeout
            if sensing is not None and (logic.t in windows or time.monotonic() >= sensing):
                if logic.t not in windows:
                    log.warning("agent %d: no pheromone window for step %d", cfg.id, logic.t)
                view, sensing = logic.perceive(windows.pop(logic.t, np.zeros((side, side), np.float32))), None
                if owed is not None:  # no nets to learn with: it still answers for its step
                    node.put(keys.grad(), wire.Grad.of(owed, cfg.id, 0, None))
                    owed = None
                if took is not None:  # the result of the step it took: its gradient to the virtual agent
                    grads = learner.gradient(took, view, logic.tick.si)
                    node.put(keys.grad(), wire.Grad.of(took.step, cfg.id, policy.version, grads))
                    need, took = policy.version + 1, None
                if logic.session is not None and logic.session.phase == "learn":
                    view = None
            if view is not None and (learner is None or policy.version >= need):
                session = logic.session
                if session is not None and learner is not None:  # Evaluation: greedy; Behavior: sampled
                    policy.greedy = session.kind == "evaluation"
                    if syncs_targets(session.round, logic.cfg.train.target_period) and session.round > synced_round:
                        policy.brain.sync_targets()
                        synced_round = session.round
                coord = logic.decide(view, coordinated)
                if logic.exchanges:
                    node.put(keys.coord(*logic.pos), coord)
                decided, view, deadline = view, None, time.monotonic() + cfg.coord_timeout
            if deadline is not None and (time.monotonic() >= deadline or not logic.missing()):
                if logic.missing():
                    log.warning("agent %d: no priority from %s at step %d", cfg.id, logic.missing(), logic.t)
                intent = logic.intent()
                if intent.action != rules.STOP:
                    listening.add(logic.ring(logic.target(intent.action)))
                node.put(keys.intent(), intent)
                if logic.session is not None and learner is None:
                    owed = logic.t
                elif logic.session is not None:
                    took = learner.took(logic.t, logic.session.kind, decided, logic.action, logic.won, logic.tick.si)
                deadline = None
    finally:
        token.undeclare()


def main(argv: list[str] | None = None) -> int:
    cfg = bus.parse_config(AgentConfig, argv, "python -m agent", __doc__.split("\n\n")[0])
    return run(cfg)


def run(cfg: AgentConfig) -> int:
    return bus.run_node(f"agent-{cfg.id}", cfg, lambda node: serve(cfg, node))
