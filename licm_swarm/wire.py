"""Key space and wire format of a run: every key and message in one module (see docs/protocol.md).

All keys live under ``licm/<run_id>/``; payloads are msgpack maps with a schema version ``v``.
Every payload received is checked by :func:`decode` before use: size, msgpack, schema (pydantic,
strict integers, finite floats, bounded lists) and, where the key names an agent, that the
message claims the same agent.  Anything else raises :class:`Reject`, which nodes count and drop.

The two messages of every tick, ``rx`` and ``cmd``, have hand-written decoders as well
(:func:`decode_rx`, :func:`decode_cmd`): the pydantic models stay the schema of record, and the
fast decoders accept exactly what they accept, with the same values (a property test holds them
to it), at a third of the cost - they run once per agent per tick.
"""

from __future__ import annotations

import re
import threading
from typing import Annotated, Any, Literal, NamedTuple

import msgpack
from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictInt, StrictStr, ValidationError

SCHEMA_VERSION: Literal[1] = 1
MAX_PAYLOAD = 1 << 20  # 1 MiB: no legitimate message comes near it
MAX_AGENTS = 100_000
RUN_ID_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,64}")
AGENT_ID_PATTERN = re.compile(r"[1-9][0-9]{0,5}")  # ASCII only, no leading zero, at most MAX_AGENTS

# ------------------------------------------------------------------------------------------------
# key space


def check_run_id(run_id: str) -> str:
    if not RUN_ID_PATTERN.fullmatch(run_id):
        raise ValueError(f"run id {run_id!r}: use 1-64 letters, digits, '-' or '_'")
    return run_id


class Keys:
    """Key expressions of one run; ids are 1-based agent ids."""

    def __init__(self, run_id: str, root: str = "licm") -> None:
        self.run_id = check_run_id(run_id)
        self.prefix = f"{root}/{run_id}"

    # world -> agent i
    def state(self, agent: int) -> str:
        return f"{self.prefix}/world/state/{agent}"

    def rx(self, agent: int) -> str:
        return f"{self.prefix}/world/rx/{agent}"

    def to_agent(self, agent: int) -> str:
        """Everything the world sends agent ``agent`` (state and rx)."""
        return f"{self.prefix}/world/*/{agent}"

    # agent i -> world
    def pose(self, agent: int) -> str:
        return f"{self.prefix}/agent/{agent}/pose"

    def cmd(self, agent: int) -> str:
        return f"{self.prefix}/agent/{agent}/cmd"

    @property
    def all_agent_uplinks(self) -> str:
        return f"{self.prefix}/agent/*/*"

    # world -> supervisor, supervisor -> everyone
    @property
    def telemetry(self) -> str:
        return f"{self.prefix}/telemetry"

    @property
    def status(self) -> str:
        return f"{self.prefix}/status"

    @property
    def ctl(self) -> str:
        return f"{self.prefix}/ctl"

    # liveliness tokens
    def alive_agent(self, agent: int) -> str:
        return f"{self.prefix}/alive/agent/{agent}"

    @property
    def alive_agents(self) -> str:
        return f"{self.prefix}/alive/agent/*"

    @property
    def alive_world(self) -> str:
        return f"{self.prefix}/alive/world"

    @property
    def alive_all(self) -> str:
        return f"{self.prefix}/alive/**"

    def parse_agent_key(self, key: str, n: int | None = None) -> tuple[int, str] | None:
        """``licm/<run>/agent/<id>/<kind>`` -> (id, kind); ``None`` for anything else, and with
        ``n`` (the run's agent count) for an id that is not in 1..n: no key of this run."""
        head = f"{self.prefix}/agent/"
        if not key.startswith(head):
            return None
        rest = key[len(head) :].split("/")
        if len(rest) != 2:
            return None
        agent = parse_agent_id(rest[0], n)
        return None if agent is None else (agent, rest[1])

    def parse_alive_agent(self, key: str, n: int | None = None) -> int | None:
        """``licm/<run>/alive/agent/<id>`` -> id; ``None`` for anything else (with ``n``: an id not in 1..n)."""
        head = f"{self.prefix}/alive/agent/"
        return parse_agent_id(key[len(head) :], n) if key.startswith(head) else None


def parse_agent_id(text: str, n: int | None = None) -> int | None:
    """A key's agent id chunk -> the id, or ``None``: ASCII digits without a leading zero, in
    1..MAX_AGENTS, and with ``n`` in 1..n.  Every handler that indexes an array by an id from the
    network goes through this bound (an id valid for the schema is not yet an agent of the run)."""
    if not AGENT_ID_PATTERN.fullmatch(text):
        return None
    agent = int(text)
    return agent if agent <= (MAX_AGENTS if n is None else min(n, MAX_AGENTS)) else None


# ------------------------------------------------------------------------------------------------
# messages

Finite = Annotated[float, Field(allow_inf_nan=False, strict=True)]  # ints accepted; no strings, no bools
AgentId = Annotated[StrictInt, Field(ge=1, le=MAX_AGENTS)]
Tick = Annotated[StrictInt, Field(ge=0, le=1 << 62)]
Count = Annotated[StrictInt, Field(ge=0, le=1 << 62)]
Vec2 = tuple[Finite, Finite]
MAX_REASONS = 16
RejectReason = Annotated[StrictStr, Field(max_length=32)]

# why a process drops a payload (the counters of metrics.json -> rejected; docs/protocol.md)
REJECT_REASONS = {
    "oversized": "larger than MAX_PAYLOAD",
    "undecodable": "not msgpack",
    "schema": "not the message its key carries (fields, types, bounds, finiteness)",
    "non_finite": "telemetry: NaN or inf in a pose, command or heading",
    "id_mismatch": "the id in the message is not the id in its key",
    "bad_key": "a key (or liveliness token) that is not one of the run's: unknown role, an id not in 1..N",
    "bad_id": "an agent id in a message's fields that is not in 1..N",
    "wrong_tick": "a tick nothing was expected for (future, past the run, or long gone)",
    "duplicate": "a second message for a tick (or event) already answered",
    "not_expected": "world: an answer from an agent that was not asked (dead, or not yet up at that tick)",
    "bad_seq": "world: a broadcast sequence number that went backwards or jumped more than the ticks allow",
    "old_tick": "a message for a tick already answered (agent) or recorded (supervisor)",
    "bad_delivery": "agent: a delivered row from itself, from an unknown sender or from the future",
    "unauthenticated": "no valid tag of the run key (licm_swarm/auth.py): not sent by a role of the run",
    "forged_token": "supervisor: a liveliness token under the key of an agent whose process it knows has exited",
}


class _Msg(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    v: Literal[1] = SCHEMA_VERSION


class StateMsg(_Msg):
    """world -> agent, tick 0 only: localisation and sensing before the first broadcast."""

    kind: Literal["state"] = "state"
    id: AgentId
    k: Tick
    q: Vec2
    obs: list[Vec2] = Field(default_factory=list, max_length=10_000)


class RxMsg(_Msg):
    """world -> agent, once per tick: the agent's pose and sensed obstacles at tick ``k`` and the
    pose broadcasts delivered to it for its tick-``k`` decision, as [sender, tick, seq, x, y]."""

    kind: Literal["rx"] = "rx"
    id: AgentId
    k: Tick
    q: Vec2
    obs: list[Vec2] = Field(default_factory=list, max_length=10_000)
    poses: list[tuple[AgentId, Tick, Count, Finite, Finite]] = Field(default_factory=list, max_length=MAX_AGENTS)


class PoseMsg(_Msg):
    """agent -> world, tick 0 only: the first pose broadcast of agent ``id`` (later ones ride on ``cmd``)."""

    kind: Literal["pose"] = "pose"
    id: AgentId
    k: Tick
    seq: Count
    q: Vec2
    t: Finite  # send time, seconds (sender's clock)


class CmdMsg(_Msg):
    """agent -> world: the command of agent ``id`` for tick ``k`` and what it received."""

    kind: Literal["cmd"] = "cmd"
    id: AgentId
    k: Tick
    u: Vec2
    srm: StrictBool = False  # SRM active
    trig: StrictBool = False  # SRM triggered at this tick
    # rows of rx(k)'s poses this agent refused; the others it received (the command of tick k is the
    # receipt of rx(k): the receiver's side of the loss accounting)
    refused: list[Count] = Field(default_factory=list, max_length=MAX_AGENTS)
    # payloads this agent rejected so far, by reason (see REJECT_REASONS)
    rej: dict[RejectReason, Count] = Field(default_factory=dict, max_length=MAX_REASONS)
    # the pose broadcast for tick k + 1 as [seq, x, y, send time]: the agent's own pose after this
    # command, q[k] + dt sat(u[k]) - the world's integration, computed by the same function
    next: tuple[Count, Finite, Finite, Finite] | None = None


class CtlMsg(_Msg):
    """supervisor -> all: start or stop the run; ``down`` / ``up``: the process of agent ``agent``
    exited (the supervisor knows it from the OS, whatever liveliness tokens say) / was restarted."""

    kind: Literal["ctl"] = "ctl"
    cmd: Literal["start", "stop", "down", "up"]
    reason: str = Field("", max_length=200)
    agent: AgentId | None = None
    # down / up: counts the supervisor's process messages from 1, so that a replayed one is old
    seq: Count = 0


class StatusMsg(BaseModel):
    """world -> supervisor: lifecycle of the run; ``done`` carries the run's totals."""

    model_config = ConfigDict(frozen=True, extra="allow")
    v: Literal[1]
    kind: Literal["waiting", "running", "done", "error", "agent_down", "agent_up", "fault_start", "fault_end"]
    reason: str = Field("", max_length=500)
    ticks: Count = 0


MESSAGE_TYPES: dict[str, type[BaseModel]] = {
    "state": StateMsg,
    "rx": RxMsg,
    "pose": PoseMsg,
    "cmd": CmdMsg,
    "ctl": CtlMsg,
    "status": StatusMsg,
}


class Reject(Exception):
    """A received payload that must be dropped; ``reason`` is a short category for counters."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def encode(msg: _Msg) -> bytes:
    return msgpack.packb(msg.model_dump(mode="python"), use_bin_type=True)


_packers = threading.local()  # a Packer per thread (a Packer is not thread-safe; several Zenoh threads encode)


def _packer() -> msgpack.Packer:
    """This thread's own Packer: ``msgpack.packb`` builds a Packer per call, a quarter of the cost
    of packing a small message."""
    try:
        return _packers.packer
    except AttributeError:
        packer = _packers.packer = msgpack.Packer(use_bin_type=True)
        return packer


def encode_raw(data: dict[str, Any]) -> bytes:
    """Pack a plain mapping (telemetry and status, which are not validated by the receivers' hot path)."""
    return _packer().pack(data)


# typed encoders: the one place a message is built (the pydantic models above are their schema;
# these skip validation on the hot path and produce the same maps, fields in the models' order)


def encode_state(agent: int, k: int, q: tuple[float, float] | list[float], obs: list[Any]) -> bytes:
    """:class:`StateMsg`: world -> agent, tick 0."""
    return encode_raw({"v": SCHEMA_VERSION, "kind": "state", "id": agent, "k": k, "q": list(q), "obs": obs})


def encode_rx(agent: int, k: int, q: list[float], obs: list[Any], poses: list[Any]) -> bytes:
    """:class:`RxMsg`: world -> agent, once per tick; ``poses`` rows are [sender, tick, seq, x, y]."""
    return encode_raw({"v": SCHEMA_VERSION, "kind": "rx", "id": agent, "k": k, "q": q, "obs": obs, "poses": poses})


def pack_row(row: list[Any]) -> bytes:
    """One value packed on its own: a pose row [sender, tick, seq, x, y] is packed once per tick and
    spliced into every rx that carries it (up to N - 1) by :func:`encode_rx_rows`."""
    return _packer().pack(row)


def encode_rx_rows(agent: int, k: int, q: list[float], obs: list[Any], rows: list[bytes]) -> bytes:
    """:func:`encode_rx` with the pose rows already packed (:func:`pack_row`): the same bytes.  A
    msgpack array is its header followed by its packed items, and ``poses`` is the map's last
    field, so the map packed with an empty list (whose last byte is that empty array) is cut there
    and the header of ``len(rows)`` and the rows follow."""
    packer = _packer()
    head = packer.pack({"v": SCHEMA_VERSION, "kind": "rx", "id": agent, "k": k, "q": q, "obs": obs, "poses": []})
    return b"".join((head[:-1], packer.pack_array_header(len(rows)), *rows))


def pose_map(agent: int, k: int, seq: int, q: tuple[float, float] | list[float], t: float) -> dict[str, Any]:
    """:class:`PoseMsg` as the map that goes on the wire: agent -> world, the first broadcast (tick 0)."""
    return {"v": SCHEMA_VERSION, "kind": "pose", "id": agent, "k": k, "seq": seq, "q": list(q), "t": t}


def encode_pose(agent: int, k: int, seq: int, q: tuple[float, float] | list[float], t: float) -> bytes:
    return encode_raw(pose_map(agent, k, seq, q, t))


def cmd_map(agent: int, k: int, u: tuple[float, float], srm: bool, trig: bool, refused: list[int], rej: dict[str, int],
            next_broadcast: tuple[int, float, float, float] | None) -> dict[str, Any]:
    """:class:`CmdMsg` as the map that goes on the wire: agent -> world, the command of tick ``k``
    and the pose broadcast for ``k + 1`` as [seq, x, y, send time]."""
    return {"v": SCHEMA_VERSION, "kind": "cmd", "id": agent, "k": k, "u": list(u), "srm": srm, "trig": trig,
            "refused": refused, "rej": rej, "next": None if next_broadcast is None else list(next_broadcast)}


def encode_cmd(agent: int, k: int, u: tuple[float, float], srm: bool, trig: bool, refused: list[int], rej: dict[str, int],
               next_broadcast: tuple[int, float, float, float] | None) -> bytes:
    return encode_raw(cmd_map(agent, k, u, srm, trig, refused, rej, next_broadcast))


def encode_ctl(cmd: Literal["start", "stop", "down", "up"], reason: str = "", agent: int | None = None, seq: int = 0) -> bytes:
    """:class:`CtlMsg`: supervisor -> all."""
    return encode(CtlMsg(cmd=cmd, reason=reason, agent=agent, seq=seq))


def encode_status(kind: str, **fields: Any) -> bytes:
    """:class:`StatusMsg`: world -> supervisor (``done`` carries the run's totals as extra fields)."""
    return encode_raw({"v": SCHEMA_VERSION, "kind": kind, **fields})


# ------------------------------------------------------------------------------------------------
# telemetry: world -> supervisor, one msgpack map per tick (the field table below is its schema;
# docs/protocol.md lists the same fields and encodings, and a test holds the two equal).  A
# message is a msgpack array of the maps of one or more consecutive ticks: the world batches them
# (world/node.py TelemetryBatch), since a Zenoh message costs both ends more than decoding its
# content does.

TELEMETRY_BATCH_MAX = 64  # ticks in one telemetry message at most; a message with more is refused


def telemetry_message(frames: list[bytes]) -> bytes:
    """One telemetry message of the encoded per-tick maps ``frames`` (:func:`encode_telemetry`):
    a msgpack array header and the maps as they are, not packed again."""
    count = len(frames)
    if not 1 <= count <= TELEMETRY_BATCH_MAX:
        raise ValueError(f"a telemetry message holds 1 to {TELEMETRY_BATCH_MAX} ticks, not {count}")
    header = bytes([0x90 | count]) if count < 16 else b"\xdc" + count.to_bytes(2, "big")
    return header + b"".join(frames)


def unpack_telemetry(payload: bytes) -> list[Any]:
    """The per-tick maps of one telemetry message (each still to be validated); raises
    :class:`Reject` for the whole message (``oversized``, ``undecodable``, ``schema``)."""
    frames = unpack(payload)
    if type(frames) is not list or not frames:
        raise Reject("schema", "telemetry: not an array of ticks")
    if len(frames) > TELEMETRY_BATCH_MAX:
        raise Reject("oversized", f"{len(frames)} ticks in one telemetry message")
    return frames


class TelemetryGrid(NamedTuple):
    """A per-agent or per-link array of the telemetry, as little-endian bytes."""

    name: str
    dtype: str  # numpy dtype string, little-endian
    shape: str  # "N,2" | "N" | "N,N" (sender row, receiver column)
    record: bool  # part of the tick's record (poses, commands, flags) rather than the link counts
    doc: str

    def dims(self, n: int) -> tuple[int, ...]:
        return {"N,2": (n, 2), "N": (n,), "N,N": (n, n)}[self.shape]

    def size(self, n: int) -> int:
        """Its byte length for ``n`` agents."""
        count = 1
        for d in self.dims(n):
            count *= d
        return count * int(self.dtype[-1])

    @property
    def encoding(self) -> str:
        return f"{self.dtype} ({self.shape})"


# in the order the supervisor checks them; the record's fields come first
TELEMETRY_GRIDS: tuple[TelemetryGrid, ...] = (
    TelemetryGrid("q", "<f8", "N,2", True, "true poses at tick k"),
    TelemetryGrid("u", "<f8", "N,2", True, "commands as applied from k to k + 1 (saturated; NaN as 0)"),
    TelemetryGrid("heading", "<f8", "N", True, "headings after the tick's commands"),
    TelemetryGrid("alive", "u1", "N", True, "1 where the agent is alive"),
    TelemetryGrid("srm", "u1", "N", True, "1 where SRM is active"),
    TelemetryGrid("trig", "u1", "N", True, "1 where SRM triggered at this tick"),
    TelemetryGrid("in_range", "u1", "N,N", False, "1 where sender and receiver were within rho_com"),
    TelemetryGrid("sent", "u1", "N,N", False, "broadcasts of the sender that reached the relay while in range"),
    TelemetryGrid("dropped", "u1", "N,N", False, "broadcasts the channel dropped (injected loss)"),
    TelemetryGrid("delivered", "u1", "N,N", False, "deliveries the receiver's command confirmed"),
    TelemetryGrid("age", "<i4", "N,N", False, "k minus the tick of the delivered broadcast, -1 where none"),
    TelemetryGrid("uplink_gaps", "<i8", "N", False, "broadcasts that never reached the relay (sequence gaps)"),
    TelemetryGrid("late_delivered", "u1", "N,N", False, "deliveries confirmed by a late command"),
    TelemetryGrid("late_broadcasts", "<i8", "N", False, "broadcasts lost because their command came late"),
)

# the other fields of a tick's telemetry map: name -> (encoding, meaning)
TELEMETRY_SCALARS: dict[str, tuple[str, str]] = {
    "v": ("int", "schema version, 1"),
    "kind": ("str", '"telemetry"'),
    "k": ("int", "the tick"),
    "n": ("int", "the number of agents N"),
    "leader": ("int", "the leader's index (0-based)"),
    "late": ("list[int]", "ids whose command was missing at this tick"),
    "tick_s": ("float", "seconds since the world started ticking (its monotonic clock)"),
    "world_rejects": ("int", "payloads the world has rejected so far"),
    "agent_rejects": ("int", "payloads the agents have rejected so far, as their last commands reported"),
}


def telemetry_fields() -> dict[str, str]:
    """Every field of a tick's telemetry map -> its encoding (what docs/protocol.md must list)."""
    out = {name: enc for name, (enc, _) in TELEMETRY_SCALARS.items()}
    out.update({g.name: g.encoding for g in TELEMETRY_GRIDS})
    return out


TELEMETRY_RECORD = tuple(g for g in TELEMETRY_GRIDS if g.record)
TELEMETRY_LINKS = tuple(g for g in TELEMETRY_GRIDS if not g.record)


def encode_telemetry(k: int, n: int, leader: int, grids: dict[str, bytes], late: list[int], tick_s: float,
                     world_rejects: int, agent_rejects: int) -> bytes:
    """One tick's telemetry map (:func:`telemetry_message` puts one or more in a message); ``grids``
    holds the bytes of every :data:`TELEMETRY_GRIDS` field."""
    data: dict[str, Any] = {"v": SCHEMA_VERSION, "kind": "telemetry", "k": k, "n": n, "leader": leader}
    for g in TELEMETRY_GRIDS:
        data[g.name] = grids[g.name]
    data.update(late=late, tick_s=tick_s, world_rejects=world_rejects, agent_rejects=agent_rejects)
    return encode_raw(data)


def unpack(payload: bytes) -> Any:
    if len(payload) > MAX_PAYLOAD:
        raise Reject("oversized", f"{len(payload)} bytes")
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise Reject("undecodable", type(exc).__name__) from None


def decode(payload: bytes, expected: type[BaseModel], agent_from_key: int | None = None) -> Any:
    """Decode and validate one payload as ``expected``; raise :class:`Reject` on anything wrong."""
    data = unpack(payload)
    if not isinstance(data, dict):
        raise Reject("schema", "not a map")
    try:
        msg = expected.model_validate(data)
    except ValidationError as exc:
        raise Reject("schema", exc.errors()[0]["type"]) from None
    if agent_from_key is not None and getattr(msg, "id", None) != agent_from_key:
        raise Reject("id_mismatch", f"key says {agent_from_key}, message says {getattr(msg, 'id', None)}")
    return msg


# ------------------------------------------------------------------------------------------------
# hand-written decoders of the per-tick messages (equal to the pydantic models above)


class RxView(NamedTuple):
    """A decoded :class:`RxMsg` (same fields, same values)."""

    v: int
    kind: str
    id: int
    k: int
    q: tuple[float, float]
    obs: list[tuple[float, float]]
    poses: list[tuple[int, int, int, float, float]]


class CmdView(NamedTuple):
    """A decoded :class:`CmdMsg` (same fields, same values)."""

    v: int
    kind: str
    id: int
    k: int
    u: tuple[float, float]
    srm: bool
    trig: bool
    refused: list[int]
    rej: dict[str, int]
    next: tuple[int, float, float, float] | None


class _Bad(Exception):
    pass


def _bound(annotation: Any, name: str) -> int:
    """A bound (``le``, ``max_length``) of an ``Annotated`` type alias, from its pydantic metadata."""
    for meta in getattr(annotation, "__metadata__", ()):
        for item in getattr(meta, "metadata", [meta]):
            value = getattr(item, name, None)
            if value is not None:
                return int(value)
    raise LookupError(f"{annotation!r} has no {name}")


def _field_bound(model: type[BaseModel], field: str, name: str) -> int:
    """A bound of one field of a model (``max_length`` of a list, ...), from the model itself."""
    for item in model.model_fields[field].metadata:
        value = getattr(item, name, None)
        if value is not None:
            return int(value)
    raise LookupError(f"{model.__name__}.{field} has no {name}")


# the hand decoders' limits, read from the models (the schema of record), never copied
TICK_MAX = _TICK_MAX = _bound(Tick, "le")
COUNT_MAX = _COUNT_MAX = _bound(Count, "le")
_AGENT_MAX = _bound(AgentId, "le")
REASON_MAX_LENGTH = _REASON_MAX_LENGTH = _bound(RejectReason, "max_length")
_RX_FIELDS = frozenset(RxMsg.model_fields)
_CMD_FIELDS = frozenset(CmdMsg.model_fields)
_MAX_OBS = _field_bound(RxMsg, "obs", "max_length")
_MAX_POSES = _field_bound(RxMsg, "poses", "max_length")
_MAX_REFUSED = _field_bound(CmdMsg, "refused", "max_length")
_MAX_REJ = _field_bound(CmdMsg, "rej", "max_length")


def _finite(x: Any) -> float:
    """A strict finite float: a float or an int (not a bool), as a float."""
    t = type(x)
    if t is float:
        if x - x == 0.0:  # inf - inf and nan - nan are nan
            return x
        raise _Bad
    if t is int:
        return float(x)
    raise _Bad


def _int(x: Any, lo: int, hi: int) -> int:
    if type(x) is int and lo <= x <= hi:
        return x
    raise _Bad


def _vec2(x: Any) -> tuple[float, float]:
    if type(x) is list and len(x) == 2:
        return _finite(x[0]), _finite(x[1])
    raise _Bad


def _list(x: Any, max_length: int) -> list:
    if type(x) is list and len(x) <= max_length:
        return x
    raise _Bad


def _head(data: Any, fields: frozenset[str], kind: str) -> tuple[int, int]:
    """The checks both messages share: a map of known fields, schema version 1, its kind, an
    agent id and a tick; returns (id, k)."""
    if type(data) is not dict:
        raise Reject("schema", "not a map")
    if not fields.issuperset(data):  # a key that is no field (one set operation in C, not a loop)
        raise _Bad
    v = data.get("v", SCHEMA_VERSION)
    if not (type(v) in (int, float, bool) and v == SCHEMA_VERSION):  # pydantic's Literal[1] is lax here
        raise _Bad
    if data.get("kind", kind) != kind:
        raise _Bad
    return _int(data["id"], 1, _AGENT_MAX), _int(data["k"], 0, _TICK_MAX)


def _own(msg_id: int, agent_from_key: int | None) -> None:
    if agent_from_key is not None and msg_id != agent_from_key:
        raise Reject("id_mismatch", f"key says {agent_from_key}, message says {msg_id}")


def decode_rx(payload: bytes, agent_from_key: int | None = None) -> RxView:
    """``decode(payload, RxMsg, agent_from_key)``, by hand: the same accepts, rejects and values."""
    data = unpack(payload)
    try:
        msg_id, k = _head(data, _RX_FIELDS, "rx")
        q = _vec2(data["q"])
        obs = [_vec2(o) for o in _list(data.get("obs", []), _MAX_OBS)]
        poses: list[tuple[int, int, int, float, float]] = []
        append = poses.append
        # the checks of _int and _finite written out per row: a row per delivery, up to N - 1 per rx,
        # and five function calls a row cost more than the rest of the decoding
        for row in _list(data.get("poses", []), _MAX_POSES):
            if type(row) is not list or len(row) != 5:
                raise _Bad
            sender, tick, seq, x, y = row
            if not (type(sender) is int and 1 <= sender <= _AGENT_MAX and type(tick) is int and 0 <= tick <= _TICK_MAX
                    and type(seq) is int and 0 <= seq <= _COUNT_MAX):
                raise _Bad
            if not (type(x) is float and x - x == 0.0):  # inf - inf and nan - nan are nan
                x = _finite(x)
            if not (type(y) is float and y - y == 0.0):
                y = _finite(y)
            append((sender, tick, seq, x, y))
    except (_Bad, KeyError):
        raise Reject("schema", "rx") from None
    _own(msg_id, agent_from_key)
    return RxView(SCHEMA_VERSION, "rx", msg_id, k, q, obs, poses)


def decode_cmd(payload: bytes, agent_from_key: int | None = None) -> CmdView:
    """``decode(payload, CmdMsg, agent_from_key)``, by hand: the same accepts, rejects and values."""
    data = unpack(payload)
    try:
        msg_id, k = _head(data, _CMD_FIELDS, "cmd")
        u = _vec2(data["u"])
        srm, trig = data.get("srm", False), data.get("trig", False)
        if type(srm) is not bool or type(trig) is not bool:
            raise _Bad
        refused = _list(data.get("refused", []), _MAX_REFUSED)
        refused = [_int(row, 0, _COUNT_MAX) for row in refused] if refused else []  # nearly always none
        rej = data.get("rej", {})
        if type(rej) is not dict or len(rej) > _MAX_REJ:
            raise _Bad
        for reason, count in rej.items():
            if type(reason) is not str or len(reason) > _REASON_MAX_LENGTH:
                raise _Bad
            _int(count, 0, _COUNT_MAX)
        nxt = data.get("next")
        if nxt is not None:
            if type(nxt) is not list or len(nxt) != 4:
                raise _Bad
            seq, x, y, t = nxt
            if not (type(seq) is int and 0 <= seq <= _COUNT_MAX):
                raise _Bad
            # _finite written out for the usual floats (the call costs more than the test)
            nxt = (seq, x if type(x) is float and x - x == 0.0 else _finite(x), y if type(y) is float and y - y == 0.0 else _finite(y),
                   t if type(t) is float and t - t == 0.0 else _finite(t))
    except (_Bad, KeyError):
        raise Reject("schema", "cmd") from None
    _own(msg_id, agent_from_key)
    return CmdView(SCHEMA_VERSION, "cmd", msg_id, k, u, srm, trig, refused, rej, nxt)
