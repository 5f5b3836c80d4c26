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
from typing import Annotated, Any, Literal, NamedTuple

import msgpack
from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictInt, StrictStr, ValidationError

SCHEMA_VERSION = 1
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
    """supervisor -> all: start or stop the run."""

    kind: Literal["ctl"] = "ctl"
    cmd: Literal["start", "stop"]
    reason: str = Field("", max_length=200)


class StatusMsg(BaseModel):
    """world -> supervisor: lifecycle of the run; ``done`` carries the run's totals."""

    model_config = ConfigDict(frozen=True, extra="allow")
    v: Literal[1]
    kind: Literal["waiting", "running", "done", "error", "agent_down", "agent_up", "fault_start", "fault_end"]
    reason: str = Field("", max_length=500)
    ticks: Count = 0


MESSAGE_TYPES: dict[str, type[_Msg]] = {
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


def encode_raw(data: dict[str, Any]) -> bytes:
    """Pack a plain mapping (telemetry and status, which are not validated by the receivers' hot path)."""
    return msgpack.packb(data, use_bin_type=True)


def unpack(payload: bytes) -> Any:
    if len(payload) > MAX_PAYLOAD:
        raise Reject("oversized", f"{len(payload)} bytes")
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise Reject("undecodable", type(exc).__name__) from None


def decode(payload: bytes, expected: type[_Msg], agent_from_key: int | None = None) -> Any:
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


_TICK_MAX = 1 << 62
_RX_FIELDS = frozenset(RxMsg.model_fields)
_CMD_FIELDS = frozenset(CmdMsg.model_fields)
_MAX_OBS = 10_000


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
    for key in data:
        if key not in fields:
            raise _Bad
    v = data.get("v", SCHEMA_VERSION)
    if not (type(v) in (int, float, bool) and v == SCHEMA_VERSION):  # pydantic's Literal[1] is lax here
        raise _Bad
    if data.get("kind", kind) != kind:
        raise _Bad
    return _int(data["id"], 1, MAX_AGENTS), _int(data["k"], 0, _TICK_MAX)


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
        poses = []
        for row in _list(data.get("poses", []), MAX_AGENTS):
            if type(row) is not list or len(row) != 5:
                raise _Bad
            poses.append((_int(row[0], 1, MAX_AGENTS), _int(row[1], 0, _TICK_MAX), _int(row[2], 0, _TICK_MAX),
                          _finite(row[3]), _finite(row[4])))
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
        refused = [_int(row, 0, _TICK_MAX) for row in _list(data.get("refused", []), MAX_AGENTS)]
        rej = data.get("rej", {})
        if type(rej) is not dict or len(rej) > MAX_REASONS:
            raise _Bad
        for reason, count in rej.items():
            if type(reason) is not str or len(reason) > 32:
                raise _Bad
            _int(count, 0, _TICK_MAX)
        nxt = data.get("next")
        if nxt is not None:
            if type(nxt) is not list or len(nxt) != 4:
                raise _Bad
            nxt = (_int(nxt[0], 0, _TICK_MAX), _finite(nxt[1]), _finite(nxt[2]), _finite(nxt[3]))
    except (_Bad, KeyError):
        raise Reject("schema", "cmd") from None
    _own(msg_id, agent_from_key)
    return CmdView(SCHEMA_VERSION, "cmd", msg_id, k, u, srm, trig, refused, rej, nxt)
