"""The wire layer of the distributed backend: key expressions, message schemas, encoding,
and the per-process message counters. Every process talks through this module only.

Keys live under one namespace per swarm, `sirl/<swarm>/<class>/...`; the segment after the
swarm name is the message's *key class*, the unit of the load figures. Payloads are msgpack
maps validated by a pydantic model with a version field `v`; a payload that fails to decode
or validate is dropped, counted and logged (at most one line per class every few seconds)
and never raises.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import defaultdict
from functools import cached_property
from typing import Annotated, ClassVar, Literal, TypeVar

import msgpack
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from step import rng
from step.config import SirlConfig
from step.digits import natural
from step.sessions import Kind, Phase
from step.shapes import Shape

log = logging.getLogger("sirl.wire")
ROOT = "sirl"
LOG_EVERY_S = 5.0
SWARM_RULE = "must be non-empty, not . or .., without / * $ ? #"


def check_swarm(swarm: str) -> str:
    """`swarm` if it can name a swarm (one chunk of a key expression, and the name of its
    directory of credentials, ~/.sirl/<swarm>), else ValueError."""
    if swarm in ("", ".", "..") or any(c in swarm for c in "/*$?#"):
        raise ValueError(f"swarm name {swarm!r}: {SWARM_RULE}")
    return swarm


class Keys:
    """Every key expression of one swarm."""

    def __init__(self, swarm: str):
        self.base = f"{ROOT}/{check_swarm(swarm)}"

    # data plane, one step
    def tick(self) -> str:
        return f"{self.base}/tick"

    def agent_tick(self, agent: int | str) -> str:
        """Each agent's own view of a tick (AgentTick), from the world."""
        return f"{self.base}/tick/{agent}"

    def sense(self, agent: int | str) -> str:
        """An agent's pheromone window, pushed by the pheromone server after each tick."""
        return f"{self.base}/sense/{agent}"

    # what an agent says is under its own id (the access-control policy lets each speak only
    # for itself: docs/security.md); the receivers subscribe to the wildcard
    def coord(self, row: int | str, col: int | str, agent: int | str = "*") -> str:
        """The priority of the agent on cell (row, col)."""
        return f"{self.base}/coord/{row}/{col}/{agent}"

    def announce(self, agent: int | str = "*") -> str:
        """Agents to a restarted world: the cell each stood on at its last tick."""
        return f"{self.base}/announce/{agent}"

    def intent(self, agent: int | str = "*") -> str:
        return f"{self.base}/intent/{agent}"

    def grad(self, agent: int | str = "*") -> str:
        """Training: each agent's gradient of one step, to the virtual agent."""
        return f"{self.base}/grad/{agent}"

    def event(self, kind: str) -> str:
        """Membership events by kind (`joined`, `left`): agents listen to `left` only."""
        return f"{self.base}/event/{kind}"

    # swarm description and weights
    def info(self) -> str:
        return f"{self.base}/info"

    def weights(self) -> str:
        return f"{self.base}/weights"

    def weights_latest(self) -> str:
        return f"{self.base}/weights/latest"

    # liveliness tokens: agents carry their id and pid, services their name
    def alive_agent(self, agent: int, pid: int) -> str:
        return f"{self.base}/alive/agent/{agent}/{pid}"

    def alive_agents(self) -> str:
        return f"{self.base}/alive/agent/*/*"

    def alive_service(self, name: str) -> str:
        return f"{self.base}/alive/service/{name}"

    # control and measurement
    def add(self) -> str:
        return f"{self.base}/ctl/add"

    def shape(self) -> str:
        """swarmctl -> the launcher: a change of target (ShapeRequest -> Retargeted)."""
        return f"{self.base}/ctl/shape"

    def target(self) -> str:
        """The launcher -> the world: the new labeled map (Target -> Retargeted)."""
        return f"{self.base}/ctl/target"

    def kill(self, agent: int | str) -> str:
        return f"{self.base}/ctl/kill/{agent}"

    def stop(self) -> str:
        return f"{self.base}/ctl/stop"

    def load(self, process: str) -> str:
        return f"{self.base}/load/{process}"

    def load_all(self) -> str:
        return f"{self.base}/load/*"

    def proc(self, process: str) -> str:
        """Who a process is (Proc), answered by the process itself: `swarmctl ps`."""
        return f"{self.base}/proc/{process}"

    def proc_all(self) -> str:
        return f"{self.base}/proc/*"

    def coord_cell(self, key: str) -> tuple[int, int] | None:
        """The cell of a coord key, None if it is not one."""
        parts = str(key)[len(self.base) + 1 :].split("/")
        if len(parts) != 4 or parts[0] != "coord":
            return None
        row, col = natural(parts[1]), natural(parts[2])
        return None if row is None or col is None else (row, col)

    def speaker(self, key: str) -> int | None:
        """The agent id a per-agent key (coord, announce, intent, grad) is under, None if none."""
        return agent_id(str(key).rsplit("/", 1)[-1])

    def agent_of_token(self, key: str) -> tuple[int, int] | None:
        """(id, pid) of an agent liveliness key, None if it is not one."""
        parts = str(key).split("/")
        if len(parts) != 6 or "/".join(parts[:4]) != f"{self.base}/alive/agent":
            return None
        agent, pid = agent_id(parts[4]), natural(parts[5])
        return None if agent is None or pid is None else (agent, pid)


def agent_id(text: str) -> int | None:
    """The agent id `text` spells, None unless one a tick can carry (0..MAX_ID)."""
    agent = natural(text)
    return agent if agent is not None and agent <= MAX_ID else None


def key_class(key: str) -> str:
    """The class of a key: the segment after `sirl/<swarm>/`."""
    parts = str(key).split("/", 3)
    return parts[2] if len(parts) > 2 else "?"


# ---------------------------------------------------------------- schemas

SMALL_BYTES = 1 << 16  # priorities, intents, events, requests: tens of bytes
SENSED_BYTES = 1 << 20  # an agent's tick and window: its sensing window's cells
LARGE_BYTES = 1 << 26  # the swarm's info and ticks, weights and gradients, counters
UNPACK_LIMITS = {  # msgpack's own defaults follow the payload's size: a 4 MB map holds 500,000 keys
    "max_str_len": 1 << 16,
    "max_array_len": 1 << 16,
    "max_map_len": 1 << 16,
    "max_bin_len": LARGE_BYTES,
}


class Message(BaseModel):
    """A versioned schema of the wire. `max_bytes`: the largest payload `decode` reads as one,
    refused unread beyond it, so that a member's garbage costs a receiver no more than that."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    max_bytes: ClassVar[int] = SMALL_BYTES


def array_bytes(a: np.ndarray, dtype) -> bytes:
    return np.ascontiguousarray(a, dtype=dtype).tobytes()


def _sized(data: bytes, dtype, count: int, what: str) -> None:
    if len(data) != count * np.dtype(dtype).itemsize:
        raise ValueError(f"{what}: {len(data)} bytes, expected {count} x {np.dtype(dtype).name}")


class Info(Message):
    """The swarm's description, served by the world to every late joiner (agents and the
    pheromone server read the shape, seed and config from it). v2: `changed`, the step of the
    change of target its shape is from (None: the run's first shape), which agents ask for
    when their tick names a newer one."""

    max_bytes: ClassVar[int] = LARGE_BYTES
    v: Literal[2] = 2
    shape: str
    rows: int = Field(gt=0, le=4096)
    cols: int = Field(gt=0, le=4096)
    labeled: bytes  # np.packbits of the (rows, cols) bool map
    seed: int = Field(ge=0, le=rng.SEED_MAX)
    agents: int = Field(ge=0)  # initial swarm size: ids 0..agents-1 start at random_start
    steps: int = Field(ge=1)
    config: dict  # step.config.SirlConfig.model_dump()
    changed: int | None = Field(None, ge=0)

    @model_validator(mode="after")
    def _check(self):
        _sized(self.labeled, np.uint8, (self.rows * self.cols + 7) // 8, "labeled")
        return self

    @classmethod
    def of(cls, shape: Shape, seed: int, agents: int, steps: int, cfg: SirlConfig) -> Info:
        return cls(
            shape=shape.name,
            rows=shape.grid[0],
            cols=shape.grid[1],
            labeled=np.packbits(shape.labeled).tobytes(),
            seed=seed,
            agents=agents,
            steps=steps,
            config=cfg.model_dump(),
        )

    def sirl_config(self) -> SirlConfig:
        return SirlConfig.model_validate(self.config)

    def labeled_map(self) -> np.ndarray:
        return unpack_map(self.labeled, (self.rows, self.cols))


POS = np.int16
IDS = np.int32
MAX_ID = int(np.iinfo(IDS).max)  # the largest agent id a tick's int32 ids and blocks carry
AgentId = Annotated[int, Field(ge=0, le=MAX_ID)]


class Session(Message):
    """Training (Algorithm 1): which session a tick belongs to, and its phase
    (learning.training.Phase):
      place: the session's configuration; agents subscribe where they now stand and answer
             STOP (so that every coordination subscription is in place before anyone acts);
      act:   step t of the session; draws use (seed, id, t) as the in-process trainer does;
      learn: the session ended with the previous step; agents learn from it, nobody acts."""

    kind: Kind
    phase: Phase
    round: int = Field(ge=0)
    seed: int = Field(ge=0)
    t: int = Field(0, ge=0)


def packed_size(rows: int, cols: int) -> int:
    """Bytes of np.packbits of a (rows, cols) bool map."""
    return (rows * cols + 7) // 8


def unpack_map(data: bytes, grid: tuple[int, int]) -> np.ndarray:
    """The (rows, cols) bool map of np.packbits bytes (sized: ValueError if they do not fit)."""
    _sized(data, np.uint8, packed_size(*grid), "labeled")
    return np.unpackbits(np.frombuffer(data, np.uint8))[: grid[0] * grid[1]].reshape(grid).astype(bool)


class Tick(Message):
    """Start of step `step` and result of step - 1: the ids and cells of all agents placed.
    v2: `session` and `pheromone` (the medium a training session starts from).
    v3: `labeled` and `target`, on every tick from the first change of target on (the
    labeled map the step is decided on, and its shape's name; docs/retarget.md): a receiver
    whose map differs takes it, so one lost tick delays nobody's change for more than a step."""

    max_bytes: ClassVar[int] = LARGE_BYTES
    v: Literal[3] = 3
    step: int = Field(ge=0)
    ids: bytes  # int32, ascending
    pos: bytes  # int16 (n, 2) row, col in the order of ids
    si: float | None = None  # SI after step - 1 (at a session's start: of its configuration)
    moves: int = Field(0, ge=0)  # successful moves of step - 1
    done: bool = False  # the run is over: nobody acts on this tick
    session: Session | None = None
    pheromone: bytes | None = None  # float64 (rows, cols): the medium restarts from this map
    labeled: bytes | None = None  # np.packbits of the (rows, cols) target, after a change of target
    target: str | None = Field(None, max_length=4096)  # the name of that target's shape

    @model_validator(mode="after")
    def _check(self):
        n = len(self.ids) // np.dtype(IDS).itemsize
        _sized(self.ids, IDS, n, "ids")
        _sized(self.pos, POS, 2 * n, "pos")
        return self

    def labeled_map(self, grid: tuple[int, int]) -> np.ndarray | None:
        """The target of this step when it changed during the run, else None (the info's)."""
        return None if self.labeled is None else unpack_map(self.labeled, grid)

    def pheromone_map(self, grid: tuple[int, int]) -> np.ndarray | None:
        if self.pheromone is None:
            return None
        _sized(self.pheromone, np.float64, grid[0] * grid[1], "pheromone")
        return np.frombuffer(self.pheromone, np.float64).reshape(1, *grid).copy()

    @property
    def agents(self) -> int:
        return len(self.ids) // np.dtype(IDS).itemsize

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        ids = np.frombuffer(self.ids, IDS).astype(np.int64)
        return ids, np.frombuffer(self.pos, POS).reshape(-1, 2).astype(np.int64)


class Window(Message):
    """An agent's candidate pheromone window (medium.candidates) of one step, row-major.
    v2: pushed to `sense/<id>` (v1 answered a query). v3: compact, as the cells that hold a
    candidate (`mask`, np.packbits of side x side) and their float32 values in order: most of
    a window is zeros (docs/scaling.md), and the values stay exact."""

    max_bytes: ClassVar[int] = SENSED_BYTES
    v: Literal[3] = 3
    step: int = Field(ge=0)
    id: AgentId
    side: int = Field(ge=1, le=25)
    mask: bytes
    values: bytes

    @model_validator(mode="after")
    def _check(self):
        _sized(self.mask, np.uint8, packed_size(self.side, self.side), "window mask")
        _sized(self.values, np.float32, int(self.held.sum()), "window values")
        return self

    @classmethod
    def of(cls, step: int, agent: int, window: np.ndarray) -> Window:
        held = window != 0
        return cls(
            step=step,
            id=agent,
            side=window.shape[-1],
            mask=np.packbits(held).tobytes(),
            values=array_bytes(window[held], np.float32),
        )

    @cached_property
    def held(self) -> np.ndarray:
        return unpack_map(self.mask, (self.side, self.side))

    @cached_property
    def dense(self) -> np.ndarray:
        """The side x side window, read-only: computed once for the checks and the agent."""
        out = np.zeros((self.side, self.side), np.float32)
        out[self.held] = np.frombuffer(self.values, np.float32)
        out.flags.writeable = False
        return out


MAX_WAIT_S = 3600.0  # the longest wait a tick may name


class AgentTick(Message):
    """Step `step` as one agent needs it, on `tick/<id>`: what its own sensing gives it in the
    world's `tick`, not the swarm's every cell (docs/scaling.md). Placed: its cell, the ids of
    its 3x3 block (rules.around, EMPTY -1) and which cells of its sensing window hold an agent
    (`taken`, np.packbits of side x side, its own cell included, cells off the grid not). Not
    placed (an agent waiting for a cell, or evicted): no cell. `changed`: the step of the
    change of target in force (docs/retarget.md), None before any; an agent whose map is
    older asks the world's `info` for the new one. v2: `wait`, how long the agent waits this
    step for its window and for a silent neighbour (a third of the world's step deadline,
    which grows with the swarm)."""

    max_bytes: ClassVar[int] = SENSED_BYTES
    v: Literal[2] = 2
    step: int = Field(ge=0)
    id: AgentId
    wait: float = Field(gt=0, le=MAX_WAIT_S)
    cell: tuple[int, int] | None = None
    block: bytes = b""  # int32 (9,), row-major around the cell
    side: int = Field(1, ge=1, le=25)
    taken: bytes = b""
    si: float | None = None
    moves: int = Field(0, ge=0)
    done: bool = False
    session: Session | None = None
    changed: int | None = Field(None, ge=0)

    @model_validator(mode="after")
    def _check(self):
        if self.cell is not None:
            _sized(self.block, IDS, 9, "block")
            _sized(self.taken, np.uint8, packed_size(self.side, self.side), "taken")
        return self

    def block_ids(self) -> np.ndarray:
        return np.frombuffer(self.block, IDS).astype(np.int64)

    def taken_map(self) -> np.ndarray:
        return unpack_map(self.taken, (self.side, self.side))


class Coord(Message):
    """An agent's action priority of one step, published on the key of its cell."""

    v: Literal[1] = 1
    step: int = Field(ge=0)
    id: AgentId
    priority: float


class Announce(Message):
    """An agent's cell at the last tick it saw (`step`), sent when the world's token comes back:
    a restarted world rebuilds occupancy and its clock from these."""

    v: Literal[1] = 1
    id: AgentId
    step: int = Field(ge=0)
    row: int = Field(ge=0)
    col: int = Field(ge=0)


class Intent(Message):
    """What an agent does this step: STOP unless it won conflict avoidance."""

    v: Literal[1] = 1
    step: int = Field(ge=0)
    id: AgentId
    action: int = Field(ge=0, le=4)
    priority: float


class Event(Message):
    """A change of membership: `joined` (placed at a cell from `step`), `left` (cell freed: its
    token went, or it was evicted), or `missed` (no intent by the step's deadline: it stayed put).
    v2: `missed`."""

    v: Literal[2] = 2
    kind: Literal["joined", "left", "missed"]
    id: AgentId
    step: int = Field(ge=0)
    row: int = Field(ge=0)
    col: int = Field(ge=0)


class MediumSnapshot(Message):
    """The pheromone map after the tick of `step`, float64 row-major: what a restarted
    pheromone server starts from (kept in its state directory, never sent on the bus)."""

    max_bytes: ClassVar[int] = LARGE_BYTES
    v: Literal[1] = 1
    step: int = Field(ge=0)
    rows: int = Field(gt=0, le=4096)
    cols: int = Field(gt=0, le=4096)
    data: bytes

    @model_validator(mode="after")
    def _check(self):
        _sized(self.data, np.float64, self.rows * self.cols, "medium")
        return self

    def array(self) -> np.ndarray:
        return np.frombuffer(self.data, np.float64).reshape(1, self.rows, self.cols).copy()


class Tensor(Message):
    shape: list[Annotated[int, Field(ge=0)]] = Field(max_length=8)
    data: bytes  # float32, C order

    @model_validator(mode="after")
    def _check(self):
        _sized(self.data, np.float32, int(np.prod(self.shape, dtype=np.int64)), "tensor")
        return self


class Weights(Message):
    """The virtual agent's parameters, versioned: broadcast on change, served to joiners. v2:
    `step`, the act step of training whose federal update they are (None: weights of no
    update, a checkpoint's or fresh nets), which an agent that sent its gradient for that step
    waits for: a version number cannot say which step an update was for once one went on
    without the gradients (docs/faults.md)."""

    max_bytes: ClassVar[int] = LARGE_BYTES
    v: Literal[2] = 2
    version: int = Field(ge=0)
    step: int | None = Field(None, ge=0)
    params: dict[str, Tensor]

    @classmethod
    def of(cls, params: dict, version: int, step: int | None = None) -> Weights:
        return cls(
            version=version,
            step=step,
            params={
                k: Tensor(shape=list(t.shape), data=array_bytes(t.detach().cpu().numpy(), np.float32))
                for k, t in params.items()
            },
        )

    def arrays(self) -> dict[str, np.ndarray]:
        """The parameters as numpy arrays (what an agent process's nets take)."""
        return {k: np.frombuffer(t.data, np.float32).reshape(t.shape).copy() for k, t in self.params.items()}

    def tensors(self) -> dict:
        import torch

        return {k: torch.from_numpy(a) for k, a in self.arrays().items()}


class Grad(Message):
    """An agent's gradient of its own loss for step `step`, taken at weights `version`; an
    agent that did not act sends `acted` False and no tensors (the virtual agent averages over
    the agents that acted and steps every training step, as in process)."""

    max_bytes: ClassVar[int] = LARGE_BYTES
    v: Literal[1] = 1
    step: int = Field(ge=0)
    id: AgentId
    version: int = Field(ge=0)
    acted: bool
    params: dict[str, Tensor] = {}

    @classmethod
    def of(cls, step: int, agent: int, version: int, grads: dict | None) -> Grad:
        return cls(
            step=step,
            id=agent,
            version=version,
            acted=grads is not None,
            params=Weights.of(grads or {}, version).params,
        )

    def tensors(self) -> dict:
        return Weights(version=self.version, params=self.params).tensors()


class Empty(Message):
    v: Literal[1] = 1


class AddRequest(Message):
    v: Literal[1] = 1
    count: int = Field(ge=1, le=1000)


class Added(Message):
    v: Literal[1] = 1
    ids: list[int] = Field(max_length=1000)  # AddRequest's bound


class ShapeRequest(Message):
    """swarmctl -> the launcher: change the target to this `--shape` spec (read on the
    launcher's host: its files and --mnist-dir)."""

    v: Literal[1] = 1
    spec: str = Field(min_length=1, max_length=4096)


class Target(Message):
    """The launcher -> the world: the labeled map the swarm forms from the next step on."""

    v: Literal[1] = 1
    shape: str = Field(max_length=4096)
    rows: int = Field(gt=0, le=4096)
    cols: int = Field(gt=0, le=4096)
    labeled: bytes  # np.packbits of the (rows, cols) bool map
    step: int | None = Field(None, ge=0)  # the step it applies from: set in what the world saves

    @model_validator(mode="after")
    def _check(self):
        _sized(self.labeled, np.uint8, packed_size(self.rows, self.cols), "labeled")
        return self

    @classmethod
    def of(cls, shape: Shape) -> Target:
        rows, cols = shape.grid
        return cls(shape=shape.name, rows=rows, cols=cols, labeled=np.packbits(shape.labeled).tobytes())

    def labeled_map(self) -> np.ndarray:
        return unpack_map(self.labeled, (self.rows, self.cols))


class Retargeted(Message):
    """The answer to a change of target: the step it applies from and the new shape's cells,
    or why it was refused (`error`, one line)."""

    v: Literal[1] = 1
    step: int | None = Field(None, ge=0)
    shape: str = Field("", max_length=4096)
    cells: int = Field(0, ge=0)
    error: str | None = Field(None, max_length=4096)


class Killed(Message):
    v: Literal[1] = 1
    id: AgentId
    pid: int


ROLES = ("world", "pheromone_server", "virtual_agent", "agent", "launcher", "router", "tap")


def role_of(process: str) -> tuple[str, int | None]:
    """(role, agent id) of a process by its node name: `agent-17` is ("agent", 17),
    `tap-launcher` the launcher, other `tap-*` observers (swarmctl, the load tap) are taps."""
    kind, _, rest = process.partition("-")
    if kind == "agent" and (agent := agent_id(rest)) is not None:
        return "agent", agent
    if process == "tap-launcher":
        return "launcher", None
    return ("tap" if kind == "tap" else process), None


class Proc(Message):
    """Who a process is, from itself: its role (ROLES), agent id, pid, host, state, when it
    started and when it answered (unix seconds)."""

    v: Literal[1] = 1
    process: str
    role: str
    id: int | None = None
    pid: int = Field(ge=0)
    host: str
    state: Literal["running"] = "running"
    started: float
    seen: float


class Load(Message):
    """One process's counters: class -> [sent msgs, sent bytes, received msgs, received bytes,
    dropped]. v2: `refused`, the well-formed messages it refused, "class|sender|reason" -> count."""

    max_bytes: ClassVar[int] = LARGE_BYTES
    v: Literal[2] = 2
    process: str
    counters: dict[str, list[int]]
    refused: dict[str, int] = {}

    @model_validator(mode="after")
    def _check(self):
        if any(len(row) != 5 or min(row) < 0 for row in self.counters.values()):
            raise ValueError("a counter row is not 5 counts")
        if any(entry.count("|") < 2 or n < 0 for entry, n in self.refused.items()):
            raise ValueError("a refusal is not class|sender|reason -> count")
        return self


M = TypeVar("M", bound=Message)


def encode(msg: Message) -> bytes:
    return msgpack.packb(msg.model_dump(), use_bin_type=True)


# ---------------------------------------------------------------- counters

SENT_MSGS, SENT_BYTES, RECV_MSGS, RECV_BYTES, DROPPED = range(5)


class Counters:
    """Messages and payload bytes per key class, sent and received, and dropped messages.

    Written by the process's main thread; read (copied) by the load queryable's thread.
    """

    def __init__(self, process: str):
        self.process = process
        self.table: dict[str, list[int]] = defaultdict(lambda: [0, 0, 0, 0, 0])
        self.refused: dict[str, int] = defaultdict(int)  # "class|sender|reason" -> count
        self._last_log: dict[str, float] = {}
        self._lock = threading.Lock()

    def sent(self, cls: str, nbytes: int) -> None:
        row = self.table[cls]
        row[SENT_MSGS] += 1
        row[SENT_BYTES] += nbytes

    def received(self, cls: str, nbytes: int) -> None:
        row = self.table[cls]
        row[RECV_MSGS] += 1
        row[RECV_BYTES] += nbytes

    def dropped(self, cls: str, why: str, sender: int | str | None = None) -> None:
        """A message dropped: garbage (no sender known) or refused by a check (its sender and
        reason counted). Logged at most once per LOG_EVERY_S per class and sender."""
        with self._lock:
            self.table[cls][DROPPED] += 1
            if sender is not None:
                self.refused[f"{cls}|{sender}|{why}"] += 1
            now, topic = time.monotonic(), f"{cls}|{sender}"
            if now - self._last_log.get(topic, -LOG_EVERY_S) >= LOG_EVERY_S:
                self._last_log[topic] = now
                log.warning(
                    "%s: dropped a bad %r message%s (%d so far): %s",
                    self.process,
                    cls,
                    "" if sender is None else f" from {sender}",
                    self.table[cls][DROPPED],
                    why[:200],
                )

    def snapshot(self) -> Load:
        with self._lock:
            refused = dict(self.refused)
        return Load(process=self.process, counters={k: list(v) for k, v in list(self.table.items())}, refused=refused)


REASON_CHARS = 300  # of a dropped message's reason, as counted and logged


def decode(model: type[M], raw: bytes | None, cls: str, counters: Counters) -> M | None:
    """The message in `raw`, or None (dropped, counted, logged) if it is not a valid `model`."""
    raw = raw or b""
    counters.received(cls, len(raw))
    try:
        if len(raw) > model.max_bytes:
            raise ValueError(f"{len(raw)} bytes, more than a {model.__name__} holds ({model.max_bytes})")
        data = msgpack.unpackb(raw, raw=False, **UNPACK_LIMITS)
        if not isinstance(data, dict):
            raise ValueError(f"payload is a {type(data).__name__}, not a map")
        return model.model_validate(data)
    except ValidationError as exc:  # its text names every wrong item: garbage can hold millions
        first = exc.errors()[0]
        where = ".".join(map(str, first["loc"])) or "(the whole message)"
        more = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
        counters.dropped(cls, f"ValidationError: {where}: {first['msg']}{more}"[:REASON_CHARS])
    except Exception as exc:  # noqa: BLE001 - garbage of any kind is dropped, never raised
        counters.dropped(cls, f"{type(exc).__name__}: {exc}"[:REASON_CHARS])
    return None
