"""The virtual agent's core: the master copy of the nets, versioned, with checkpoints, free of
any bus I/O (transport.events).

It serves the latest weights on `weights/latest` (late joiners ask there) and broadcasts them
on `weights` whenever they change. Weights travel as a dict name -> float32 array bytes with
its shape, plus the version (transport.wire.Weights). Checkpoints are the project's one format
(learning.checkpoint), read at start and written after an update, never on exit: a
served, unchanged checkpoint (the bundled one) is never rewritten. It serves a checkpoint's
deployed nets (its weight average, when it has one); training over the bus continues from
them and writes checkpoints of the trained nets, without an average (a bus run has no fixed
last 30 % of rounds to average over).

Training (deploy/run_swarm.py --train): every agent of an `act` tick owes one `grad` for that
step (wire.Grad; no tensors if it did not act). When all are in, or their owners have left,
the mean of the gradients of the agents that acted is one federal update, broadcast at once:
the agents wait for it before their next decision, so the bus plays the in-process trainer's
online updates step for step. Target nets are copied when a round starts, as in process.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import torch

from learning import checkpoint
from learning.federal import FederalAverager
from learning.learned import VARIANTS
from learning.nets import Brain
from learning.schedule import syncs_targets
from step.config import SirlConfig
from step.sessions import Phase
from transport import checks, events, wire

GRAD_TIMEOUT_S = 0.5  # a step's gradients: then the update goes on without the missing ones


class WeightStore:
    """A FederalAverager with its checkpoint file (learning.checkpoint): the one piece of I/O of the
    core, a file it reads at start and writes after every update."""

    def __init__(self, cfg: SirlConfig, method: str, seed: int, checkpoint_path: Path | None):
        self.cfg, self.method, self.seed, self.path = cfg, method, seed, checkpoint_path
        variant = VARIANTS.get(method, VARIANTS["sirl"])  # hand-set methods: nets nobody reads
        torch.manual_seed(seed)
        self.brain = Brain(variant.input_size, cfg.net)
        velocity, version = None, 0
        if checkpoint_path is not None and checkpoint_path.exists():
            self.brain, _, data = checkpoint.restore(checkpoint_path, method)
            checkpoint.check_fits(data, cfg, checkpoint_path)
            velocity, version = data["velocity"], data["version"]
        self.va = FederalAverager.for_training(self.brain.trainable(), cfg.train)
        if velocity is not None:
            self.va.load_state({"params": self.brain.trainable(), "velocity": velocity, "version": version})

    def message(self, step: int | None = None) -> wire.Weights:
        return wire.Weights.of(self.va.params, self.va.version, step)

    def update(self, grads: list[dict[str, torch.Tensor]], step: int, round: int = 0) -> wire.Weights:
        """The federal update (eqs. 10-11) of act step `step`, saved; the new weights to broadcast."""
        self.va.apply(grads)
        self.save(round)
        return self.message(step)

    def _to_brain(self) -> None:
        self.brain.load_trainable(self.va.params)

    def sync_targets(self) -> None:
        self._to_brain()
        self.brain.sync_targets()

    def save(self, round: int = 0) -> None:
        if self.path is None:
            return
        self._to_brain()
        checkpoint.save(
            self.path,
            method=self.method,
            cfg=self.cfg,
            brain=self.brain,
            va=self.va,
            round=round,
            seed=self.seed,
            command=checkpoint.BUS_COMMAND,
        )


class GradientLedger:
    """Who owes a gradient for which step, and the federal updates once they are all in."""

    def __init__(self, store: WeightStore):
        self.store = store
        self.owed: dict[int, set[int]] = {}  # act step -> agents whose gradient is due
        self.grads: dict[int, dict[int, dict]] = {}  # act step -> agent -> gradient, of those that acted
        self.round_of: dict[int, int] = {}
        self.gone: set[int] = set()
        self.synced = 0
        self.updates = 0

    def tick(self, tick: wire.Tick) -> None:
        s = tick.session
        if s is not None and s.phase == Phase.ACT:
            self.owed[tick.step] = {int(i) for i in tick.arrays()[0]} - self.gone
            self.grads[tick.step], self.round_of[tick.step] = {}, s.round

    def leave(self, agent: int) -> None:
        self.gone.add(agent)
        for owed in self.owed.values():
            owed.discard(agent)

    def grad(self, g: wire.Grad) -> str | None:
        """Take one agent's gradient for any open step; the reason it is refused, if it is (its
        sender is counted with it: a NaN gradient names the agent that sent it). Every open step
        makes one update, oldest first, so a gradient of a later step than the oldest (a virtual
        agent catching up after a freeze) must be of the version the updates before it will
        give. A stale one is refused and its step owes it no longer: its sender decided without
        the update before (it timed out waiting for it) and sends no other for that step."""
        if not self.owed:
            return "no step is waiting for gradients"
        if g.id not in self.owed.get(g.step, ()):
            return "a gradient not owed"
        due = self.store.va.version + sum(step < g.step for step in self.owed)
        if g.acted and g.version != due:  # one that did not act sends nothing to date
            self.owed[g.step].discard(g.id)
            return "taken at another weights version"
        if not g.acted and g.params:
            return "tensors from an agent that did not act"
        params = self.store.va.params
        if any(name not in params or list(params[name].shape) != t.shape for name, t in g.params.items()):
            return "a parameter that does not fit the nets"
        if not all(np.isfinite(np.frombuffer(t.data, np.float32)).all() for t in g.params.values()):
            return "NaN or infinite values"
        if g.acted and not g.params:
            return "no tensors from an agent that acted"
        self.owed[g.step].discard(g.id)
        if g.acted:
            self.grads[g.step][g.id] = g.tensors()
        return None

    def expire(self) -> tuple[int, list[int]]:
        """The oldest open step waited too long: its update goes on without the gradients still owed."""
        step = min(self.owed)
        late, self.owed[step] = sorted(self.owed[step]), set()
        return step, late

    def ready(self) -> tuple[list[wire.Weights], list[int]]:
        """The updates of every step whose gradients are all in, oldest first, and the agents
        whose gradient was refused in them for holding other parameters than most agents' (one
        step's loss gives every agent the same ones: whoever came first must not set them)."""
        out, odd = [], []
        while self.owed and not self.owed[min(self.owed)]:
            step = min(self.owed)
            del self.owed[step]
            round = self.round_of.pop(step)
            if syncs_targets(round, self.store.cfg.train.target_period) and round > self.synced:
                self.store.sync_targets()
                self.synced = round
            grads = self.grads.pop(step)  # by agent id: the same sum whatever order they came in
            names = Counter(frozenset(g) for g in grads.values())
            most = max(names, key=lambda n: (names[n], len(n), sorted(n)), default=frozenset())
            odd += sorted(i for i, g in grads.items() if frozenset(g) != most)
            out.append(self.store.update([grads[i] for i in sorted(grads) if frozenset(grads[i]) == most], step, round))
            self.updates += 1
        return out, odd


class VirtualAgentCore:
    """The virtual agent's side of the protocol: info first, then the weights it serves and
    broadcasts, and the federal updates of a training run."""

    def __init__(
        self, keys: wire.Keys, method: str, checkpoint_path: Path | None, grad_timeout: float = GRAD_TIMEOUT_S
    ):
        self.keys, self.method, self.path, self.grad_timeout = keys, method, checkpoint_path, grad_timeout
        self.ledger: GradientLedger | None = None
        self.latest: wire.Weights | None = None
        self.timed: int | None = None  # the open step whose gradient deadline is armed

    def start(self) -> list[events.Effect]:
        return [events.Ask(self.keys.info(), wire.Empty(), wire.Info)]

    def handle(self, event: events.Event) -> list[events.Effect]:
        k = self.keys
        out: list[events.Effect] = []
        match event:
            case events.Answered(_, None):
                return [events.ask_later(k.info())]
            case events.Fired(timer) if timer == k.info():
                return self.start()
            case events.Answered(_, wire.Info() as info) if self.ledger is None:
                store = WeightStore(info.sirl_config(), self.method, info.seed, self.path)
                self.ledger, self.latest = GradientLedger(store), store.message()
                return [
                    events.Serve(k.weights_latest(), wire.Empty),
                    events.Subscribe(k.tick(), wire.Tick),
                    events.Subscribe(k.grad(), wire.Grad),
                    events.Subscribe(k.event("left"), wire.Event),
                    events.Token(k.alive_service("virtual_agent")),
                    events.Put(k.weights(), self.latest),
                ]
            case events.Asked(key, _, query) if self.latest is not None:
                out.append(events.Answer(query, key, self.latest))
            case events.Received(_, wire.Tick() as tick) if self.ledger is not None:
                self.ledger.tick(tick)
            case events.Received(_, wire.Event() as ev) if self.ledger is not None:
                self.ledger.leave(ev.id)
            case events.Received(key, wire.Grad() as grad) if self.ledger is not None:
                if (why := checks.speaker(k, key, grad.id) or self.ledger.grad(grad)) is not None:
                    out.append(events.Drop("grad", why, grad.id))
            case events.Fired("grads") if self.ledger is not None and self.ledger.owed:
                _, late = self.ledger.expire()
                self.timed = None
                out += [events.Drop("grad", "no gradient in time", agent) for agent in late]
        if self.ledger is not None:
            updates, odd = self.ledger.ready()
            out += [events.Drop("grad", "parameters that differ from most agents'", agent) for agent in odd]
            for weights in updates:
                self.latest = weights
                out.append(events.Put(k.weights(), weights))
            out += self._deadline()
        return out

    def _deadline(self) -> list[events.Effect]:
        """The oldest open step has grad_timeout seconds for its gradients (a frozen agent
        must not hold up every other agent's next decision)."""
        oldest = min(self.ledger.owed) if self.ledger is not None and self.ledger.owed else None
        if oldest == self.timed:
            return []
        self.timed = oldest
        return [events.Disarm("grads")] if oldest is None else [events.Arm("grads", self.grad_timeout)]
