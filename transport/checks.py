"""What a schema cannot say: whether a well-formed message makes sense to its receiver (issue:
semantic validation, docs/security.md). Every check returns None for a message that may be
used, else the reason it is refused, in a few fixed words (a class of refusal, counted); the
cores drop such a message with `events.Drop(cls, why, sender)`, so that it is counted by sender
and reason, logged once in a while, and changes nothing.
"""

from __future__ import annotations

import math

import numpy as np

from transport import wire

MAX_AHEAD = 10  # a tick more steps ahead than this is believed only when the next one follows it


def tick(t: wire.Tick, shape: tuple[int, int]) -> str | None:
    """Cells on the grid, ids ascending (so each once), one agent per cell, a medium and a
    labeled map (after a change of target) that fit."""
    h, w = shape
    ids, pos = t.arrays()
    if len(ids) != len(pos):
        return "not as many ids as cells"
    if len(ids) > h * w:
        return "more agents than cells"
    if len(ids) > 1 and not bool(np.all(np.diff(ids) > 0)):
        return "ids not ascending"
    if len(ids) and (ids[0] < 0 or pos.min() < 0 or pos[:, 0].max() >= h or pos[:, 1].max() >= w):
        return "a cell off the grid"
    if len(np.unique(pos[:, 0] * w + pos[:, 1])) != len(ids):
        return "two agents on one cell"
    if t.pheromone is not None:
        medium = np.frombuffer(t.pheromone, np.float64) if len(t.pheromone) % 8 == 0 else None
        if medium is None or medium.size != h * w:
            return "a medium that does not fit the grid"
        if not (np.isfinite(medium).all() and (medium >= 0).all()):
            return "a medium with negative or non-finite values"
    if t.si is not None and not 0.0 <= t.si <= 1.0:
        return "SI outside [0, 1]"
    if t.labeled is not None and len(t.labeled) != wire.packed_size(h, w):
        return "a labeled map that does not fit the grid"
    return None


def agent_tick(t: wire.AgentTick, agent: int, shape: tuple[int, int], side: int) -> str | None:
    """An agent's own tick: for it, its cell on the grid at the centre of its block, block ids
    of agents, a window of its sensing side, an SI in [0, 1]."""
    if t.id != agent:
        return "another agent's tick"
    if t.si is not None and not 0.0 <= t.si <= 1.0:
        return "SI outside [0, 1]"
    if t.cell is None:
        return None
    (r, c), block = t.cell, t.block_ids()
    if not (0 <= r < shape[0] and 0 <= c < shape[1]):
        return "a cell off the grid"
    if t.side != side:
        return "a window of the wrong side"
    if block[4] != agent or block.min() < -1 or len(set(block[block >= 0].tolist())) != int((block >= 0).sum()):
        return "a block that does not hold it once at its centre"
    return None


def target(t: wire.Target, shape: tuple[int, int]) -> str | None:
    """A change of target: a labeled map of the swarm's grid (the schema checked its size
    against its own rows and cols) with at least one labeled cell."""
    if (t.rows, t.cols) != tuple(shape):
        return "a target on another grid"
    if not t.labeled_map().any():
        return "a target with no labeled cell"
    return None


class Clock:
    """The step window of a receiver of ticks: a newer step is taken, an older or repeated one
    ignored (not refused: a late copy), and one more than MAX_AHEAD steps ahead refused, unless
    the next out-of-window tick follows it (a receiver that was cut off, one that joins a
    running swarm, a world restarted far ahead): then the receiver goes on from there, one
    tick later. One forged tick cannot move it; the world's own ticks, one after another,
    always do. `last`: the step a receiver restarted from (else a fresh one, before step 0)."""

    def __init__(self, ahead: int = MAX_AHEAD, last: int = -1):
        self.ahead, self.last, self.candidate = ahead, last, -1
        self.reopened = False

    def reopen(self) -> None:
        """Take the next new step however far ahead: the sender's liveliness token appeared
        (the receiver joined) or came back (the receiver's router was restarted, or the sender
        was), which only the sender can declare (docs/security.md), so its next tick need not
        wait for a second one."""
        self.reopened = True

    def take(self, step: int) -> bool | str:
        """True: a new step, now the last; False: old, ignore it; a string: refused, why."""
        if step <= self.last:
            return False
        if step <= self.last + self.ahead or step == self.candidate + 1 or self.reopened:
            self.last, self.candidate, self.reopened = step, -1, False
            return True
        self.candidate = step
        return "a step too far ahead"


def params(given: dict[str, wire.Tensor], expected: dict[str, tuple[int, ...]]) -> str | None:
    """The parameter names and shapes of the nets, every value finite."""
    if set(given) != set(expected):
        return "parameters missing or unknown"
    for name, t in given.items():
        if tuple(t.shape) != tuple(expected[name]):
            return "a parameter of the wrong shape"
        if not np.isfinite(np.frombuffer(t.data, np.float32)).all():
            return "NaN or infinite values"
    return None


def window(w: wire.Window, side: int) -> str | None:
    if w.side != side:
        return "a window of the wrong side"
    values = w.dense
    if not (np.isfinite(values).all() and (values >= 0).all()):
        return "negative or non-finite pheromone"
    return None


def speaker(keys: wire.Keys, key: str, agent: int) -> str | None:
    """A per-agent message must be under its own id's key."""
    return None if keys.speaker(key) == agent else "an id on another agent's key"


def said(keys: wire.Keys, key: str, agent: int, priority: float = 0.0) -> str | None:
    """An agent's intent, priority or announcement: under its own key, with a finite priority."""
    return speaker(keys, key, agent) or (None if math.isfinite(priority) else "a non-finite priority")
