"""The vocabulary of the sans-I/O service cores: what happens to a process (events) and what
it asks for (effects).

A core (world.core, pheromone_server.core, virtual_agent.core, agent.core) is an object with
`start() -> effects` and `handle(event) -> effects`. It never touches zenoh, a clock or a
thread: a driver turns the bus into events and carries out the effects, in order. Two drivers
exist: transport.bus.drive (real zenoh sessions, wall-clock timers) and harness.simbus (one
process, a simulated bus and a virtual clock, with the delivery order, delays, loss and
deaths a test chooses). Messages are already decoded: drivers drop and count bad payloads.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from transport.wire import Message

# ---------------------------------------------------------------- events (driver -> core)


@dataclass(frozen=True)
class Received:
    """A message published on `key`, which matches a key this process subscribed to."""

    key: str
    msg: Message


@dataclass(frozen=True)
class Asked:
    """A query on a key this process serves; answer it with `Answer(query, ...)`."""

    key: str
    msg: Message
    query: Any


@dataclass(frozen=True)
class Answered:
    """The first valid reply to this process's `Ask` on `key`; `msg` None when none came."""

    key: str
    msg: Message | None


@dataclass(frozen=True)
class Fired:
    """A timer this process armed has expired."""

    timer: str


@dataclass(frozen=True)
class Presence:
    """A liveliness token matching a watched key appeared (alive) or went away."""

    key: str
    alive: bool


@dataclass(frozen=True)
class Link:
    """This process's own link to its router went (up False) or came back (True), for a core
    that asked (WatchLink). zenoh reports every remote token gone just before a lost link,
    and back just after it returns: a core that counts tokens tells the two apart by this."""

    up: bool


Event = Received | Asked | Answered | Fired | Presence | Link

# ---------------------------------------------------------------- effects (core -> driver)


@dataclass(frozen=True)
class Subscribe:
    key: str
    model: type[Message]


@dataclass(frozen=True)
class Unsubscribe:
    key: str


@dataclass(frozen=True)
class Serve:
    """Answer queries on `key` (they arrive as `Asked`)."""

    key: str
    model: type[Message]


@dataclass(frozen=True)
class Watch:
    """Liveliness of tokens matching `key`, those already there included (`Presence`)."""

    key: str


@dataclass(frozen=True)
class WatchLink:
    """Tell the core (Link) when this process's link to its router goes and comes back."""


@dataclass(frozen=True)
class Token:
    """Declare this process's liveliness token (it goes when the process does)."""

    key: str


@dataclass(frozen=True)
class Put:
    key: str
    msg: Message


@dataclass(frozen=True)
class Answer:
    query: Any
    key: str
    msg: Message


@dataclass(frozen=True)
class Ask:
    """Query `key`; the result comes back as one `Answered`."""

    key: str
    msg: Message
    model: type[Message]


@dataclass(frozen=True)
class Arm:
    """Fire `timer` after `seconds` (re-arming replaces the old deadline)."""

    timer: str
    seconds: float


@dataclass(frozen=True)
class Disarm:
    timer: str


@dataclass(frozen=True)
class Drop:
    """A well-formed message the core refused: counted under key class `cls` and, when it
    came from a known sender (an agent id, a process), by sender and reason; logged."""

    cls: str
    why: str
    sender: int | str | None = None


@dataclass(frozen=True)
class Save:
    """Keep `data` under `name` where this process, restarted, finds it again (the driver's
    state directory; the core is handed it back at construction)."""

    name: str
    data: bytes


@dataclass(frozen=True)
class Exit:
    """The process ends (after the effects before this one)."""


Effect = (
    Subscribe | Unsubscribe | Serve | Watch | WatchLink | Token | Put | Answer | Ask | Arm | Disarm | Drop | Save | Exit
)

RETRY_S = 0.2  # a query that found nobody to answer returns at once: ask again after this pause


def ask_later(key: str) -> Arm:
    """A timer named after `key`: when it fires, the core asks `key` again."""
    return Arm(key, RETRY_S)
