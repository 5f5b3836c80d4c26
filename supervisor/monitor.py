"""Monitoring a running emulation: telemetry decoding and per-link message statistics.

The world publishes one telemetry message per tick (poses, commands, and per-link counts as
(N, N) byte grids: sender row, receiver column).  :func:`decode_telemetry` validates it;
:class:`LinkStats` accumulates, per directed link i -> j:

- ``sent``: broadcasts of i that reached the relay while j was within ``rho_com``;
- ``dropped``: of those, dropped by the channel model (injected loss);
- ``delivered``: received by j, confirmed by j's command echoing (sender, seq);
- ``late``: received, but the receiver's confirming command came after its tick's deadline;
- ``incidental``: sent, not dropped, never received (and not still in flight): loss nobody injected.

Broadcasts that never reached the relay at all show as gaps in the sender's sequence numbers
(``uplink_lost`` per agent) and count as incidental loss too.
"""

from __future__ import annotations

import csv
import functools
import math
import struct
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from licm_swarm import wire
from licm_swarm.supervisor.spill import Spill

# telemetry fields as (n, 2), (n,) or (n, n) grids: key, dtype, shape flag, from the wire's field table
# (the order of the checks)
_RECORD_FIELDS: tuple[tuple[str, str, bool], ...] = tuple(  # key, dtype, (n, 2) rather than (n,)
    (g.name, g.dtype, g.shape == "N,2") for g in wire.TELEMETRY_RECORD)
_LINK_FIELDS: tuple[tuple[str, str, bool], ...] = tuple(  # key, dtype, (n, n) rather than (n,)
    (g.name, g.dtype, g.shape == "N,N") for g in wire.TELEMETRY_LINKS)


@functools.lru_cache(maxsize=8)
def _layout(n: int) -> tuple[tuple[str, int], ...]:
    """(key, expected byte length) of every grid, in the order :func:`decode_telemetry` checks them."""
    return tuple((g.name, g.size(n)) for g in wire.TELEMETRY_GRIDS)


@functools.lru_cache(maxsize=8)
def _floats(n: int) -> struct.Struct:
    """q, u and heading joined: 5 n little-endian doubles."""
    return struct.Struct(f"<{5 * n}d")


def _view(raw: bytes, dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.frombuffer(raw, dtype=dtype).reshape(shape)
    return arr.astype(bool) if dtype == "u1" else arr.copy()


class TelemetryRecord:
    """One tick's :class:`licm_swarm.engine.TickRecord` as it came in: the fields stay the bytes
    they arrived in (``raw``), which :class:`RunWriter` and :class:`LinkStats` join per batch; the
    arrays are made on access (copies: nothing downstream shares or mutates the buffers)."""

    __slots__ = ("leader", "n", "raw", "tick")

    def __init__(self, tick: int, leader: int, n: int, raw: dict[str, bytes]) -> None:
        self.tick, self.leader, self.n, self.raw = tick, leader, n, raw

    @property
    def q(self) -> np.ndarray:
        return _view(self.raw["q"], "<f8", (self.n, 2))

    @property
    def u(self) -> np.ndarray:
        return _view(self.raw["u"], "<f8", (self.n, 2))

    @property
    def heading(self) -> np.ndarray:
        return _view(self.raw["heading"], "<f8", (self.n,))

    @property
    def alive(self) -> np.ndarray:
        return _view(self.raw["alive"], "u1", (self.n,))

    @property
    def srm_active(self) -> np.ndarray:
        return _view(self.raw["srm"], "u1", (self.n,))

    @property
    def triggered(self) -> np.ndarray:
        return _view(self.raw["trig"], "u1", (self.n,))


class Telemetry:
    """One decoded telemetry message; the per-link grids, like the record's, are made on access."""

    __slots__ = ("agent_rejects", "late", "n", "raw", "record", "tick_s", "world_rejects")

    def __init__(self, record: TelemetryRecord, late: list[int], tick_s: float, world_rejects: int, agent_rejects: int) -> None:
        self.record, self.late, self.tick_s = record, late, tick_s
        self.world_rejects, self.agent_rejects = world_rejects, agent_rejects
        self.n, self.raw = record.n, record.raw

    def _grid(self, key: str, dtype: str, square: bool) -> np.ndarray:
        return _view(self.raw[key], dtype, (self.n, self.n) if square else (self.n,))

    def _count(self, key: str) -> np.ndarray:
        return np.frombuffer(self.raw[key], dtype=np.uint8).reshape(self.n, self.n).astype(np.int64)

    @property
    def in_range(self) -> np.ndarray:
        return self._grid("in_range", "u1", True)

    @property
    def sent(self) -> np.ndarray:
        return self._count("sent")

    @property
    def dropped(self) -> np.ndarray:
        return self._count("dropped")

    @property
    def delivered(self) -> np.ndarray:
        return self._count("delivered")

    @property
    def age(self) -> np.ndarray:
        return self._grid("age", "<i4", True)

    @property
    def uplink_gaps(self) -> np.ndarray:
        return self._grid("uplink_gaps", "<i8", False)

    @property
    def late_delivered(self) -> np.ndarray:
        return self._count("late_delivered")

    @property
    def late_broadcasts(self) -> np.ndarray:
        return self._grid("late_broadcasts", "<i8", False)


def _grid(data: dict, key: str, dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    raw = data.get(key)
    dt = np.dtype(dtype)
    if not isinstance(raw, bytes) or len(raw) != math.prod(shape) * dt.itemsize:
        raise wire.Reject("schema", f"telemetry field {key}")
    arr = np.frombuffer(raw, dtype=dt).reshape(shape)
    if dt.kind == "f" and not np.isfinite(arr).all():
        raise wire.Reject("non_finite", key)
    return arr


def _reject(data: dict, n: int) -> wire.Reject:
    """Why grids failed the quick checks: each grid checked in turn, so the first bad one is named."""
    try:
        for key, dtype, pair in _RECORD_FIELDS:
            _grid(data, key, dtype, (n, 2) if pair else (n,))
        for key, dtype, square in _LINK_FIELDS:
            _grid(data, key, dtype, (n, n) if square else (n,))
    except wire.Reject as exc:
        return exc
    return wire.Reject("schema", "telemetry grids")  # not reached: the quick checks are the same tests


def decode_telemetry(payload: bytes, n: int) -> Telemetry:
    """Validate one tick's telemetry map (encoded) for a run of ``n`` agents; raise :class:`wire.Reject`."""
    return telemetry_from_map(wire.unpack(payload), n)


def decode_telemetry_message(payload: bytes, n: int) -> list[Telemetry | wire.Reject]:
    """A telemetry message (``wire.telemetry_message``: the maps of one or more ticks): per tick its
    telemetry, or why it is refused; raises :class:`wire.Reject` when the message as a whole is."""
    out: list[Telemetry | wire.Reject] = []
    for data in wire.unpack_telemetry(payload):
        try:
            out.append(telemetry_from_map(data, n))
        except wire.Reject as rej:
            out.append(rej)
    return out


def telemetry_from_map(data: Any, n: int) -> Telemetry:
    """Validate one tick's telemetry (a decoded map) for a run of ``n`` agents; raise :class:`wire.Reject`.

    Per tick this only checks (types, byte lengths, finite poses and commands); no array is
    made until something reads one, and the writer and the link statistics read the bytes.
    """
    if not isinstance(data, dict) or data.get("v") != wire.SCHEMA_VERSION or data.get("kind") != "telemetry":
        raise wire.Reject("schema", "not telemetry")
    k, leader = data.get("k"), data.get("leader")
    if data.get("n") != n or type(k) is not int or not 0 <= k <= wire.TICK_MAX or type(leader) is not int or not 0 <= leader < n:
        raise wire.Reject("schema", "telemetry header")
    late = data.get("late", [])
    if not isinstance(late, list) or len(late) > n or not all(type(a) is int and 1 <= a <= n for a in late):
        raise wire.Reject("schema", "telemetry late")
    raw = {}
    for key, size in _layout(n):
        value = data.get(key)
        if not isinstance(value, bytes) or len(value) != size:
            raise _reject(data, n)
        raw[key] = value
    # one finiteness test over the three float fields (no numpy per tick: its call overhead, with the
    # caches cold between two ticks, is several times this); on failure the field-by-field checks say which
    if not all(map(math.isfinite, _floats(n).unpack(raw["q"] + raw["u"] + raw["heading"]))):
        raise _reject(data, n)
    tick_s = data.get("tick_s", 0.0)
    return Telemetry(
        TelemetryRecord(k, leader, n, raw),
        late=late,
        tick_s=float(tick_s) if isinstance(tick_s, (int, float)) else 0.0,
        world_rejects=int(data.get("world_rejects", 0)) if type(data.get("world_rejects", 0)) is int else 0,
        agent_rejects=int(data.get("agent_rejects", 0)) if type(data.get("agent_rejects", 0)) is int else 0,
    )


class LinkStats:
    """Per-link counters over a run, plus the per-tick delivery log (for range and delay checks).

    :meth:`add` only keeps the tick's bytes; every :attr:`FOLD_TICKS` ticks (and before anything
    reads the counters) they are summed and logged with one numpy operation per grid.
    """

    FOLD_TICKS = 256

    def __init__(self, n: int, spill_dir: Path) -> None:
        self.n = n
        self._sent = np.zeros((n, n), dtype=np.int64)
        self._dropped = np.zeros((n, n), dtype=np.int64)
        self._delivered = np.zeros((n, n), dtype=np.int64)
        self._late = np.zeros((n, n), dtype=np.int64)
        self._uplink_gaps = np.zeros(n, dtype=np.int64)
        self._uplink_late = np.zeros(n, dtype=np.int64)
        self._pending: list[tuple[int, dict[str, bytes]]] = []
        self._ticks: list[int] = []
        # the per-tick (N, N) grids, on disk (the run directory's spill_dir; close removes it): in memory they
        # grow with N^2 every tick
        self._log = Spill(spill_dir)

    def add(self, tel: Telemetry) -> None:
        self._pending.append((tel.record.tick, tel.raw))
        if len(self._pending) >= self.FOLD_TICKS:
            self._fold()

    def _fold(self) -> None:
        pending, n = self._pending, self.n
        if not pending:
            return
        b = len(pending)

        def grids(key: str, dtype: str, square: bool) -> np.ndarray:
            return np.frombuffer(b"".join([p[1][key] for p in pending]), dtype=dtype).reshape((b, n, n) if square else (b, n))

        delivered = grids("delivered", "u1", True)
        in_range = grids("in_range", "u1", True) != 0
        age = grids("age", "<i4", True)
        sent, dropped, late = grids("sent", "u1", True), grids("dropped", "u1", True), grids("late_delivered", "u1", True)
        sums = [sent, dropped, delivered, late, grids("uplink_gaps", "<i8", False), grids("late_broadcasts", "<i8", False)]
        sums = [s.sum(axis=0, dtype=np.int64) for s in sums]
        # commit (as in RunWriter._write_batch: an interrupt finds the ticks either pending or folded)
        self._pending = []
        for total, add in zip((self._sent, self._dropped, self._delivered, self._late, self._uplink_gaps, self._uplink_late), sums):
            total += add
        self._ticks += [p[0] for p in pending]
        # the per-tick sent / dropped / late grids are for the replay (links_ticks.npz, licm_swarm.view)
        self._log.append({"tick": np.array([p[0] for p in pending], dtype=np.int64),  # for repair (LinkStats.from_spill)
                          "in_range": in_range, "delivered": delivered, "age": age, "sent": sent, "dropped": dropped, "late": late})

    @property
    def sent(self) -> np.ndarray:
        """(N, N) broadcasts of i that reached the relay while j was in range."""
        self._fold()
        return self._sent

    @property
    def dropped(self) -> np.ndarray:
        """(N, N) of those, dropped by the channel model."""
        self._fold()
        return self._dropped

    @property
    def delivered(self) -> np.ndarray:
        """(N, N) received by j in time."""
        self._fold()
        return self._delivered

    @property
    def late(self) -> np.ndarray:
        """(N, N) received by j after its tick's deadline."""
        self._fold()
        return self._late

    @property
    def uplink_gaps(self) -> np.ndarray:
        """(N,) gaps in each sender's sequence numbers."""
        self._fold()
        return self._uplink_gaps

    @property
    def uplink_late(self) -> np.ndarray:
        """(N,) broadcasts that reached the relay late."""
        self._fold()
        return self._uplink_late

    @property
    def ticks(self) -> list[int]:
        """The ticks added, in order."""
        self._fold()
        return self._ticks

    def log(self) -> dict[str, np.ndarray]:
        """The per-tick grids: ``in_range`` (K, N, N) bool, ``delivered`` uint8 and ``age`` int32."""
        self._fold()
        n = self.n

        def column(name: str, dtype: type) -> np.ndarray:
            grid = self._log.column(name)
            return grid.astype(dtype, copy=False) if grid is not None else np.zeros((0, n, n), dtype=dtype)

        return {"in_range": column("in_range", bool), "delivered": column("delivered", np.uint8), "age": column("age", np.int32)}

    def tick_counts(self) -> dict[str, np.ndarray]:
        """The per-tick counts ``sent``, ``dropped`` and ``late`` (K, N, N) uint8 (``links_ticks.npz``)."""
        self._fold()
        n = self.n
        out = {}
        for name in ("sent", "dropped", "late"):
            grid = self._log.column(name)
            out[name] = grid.astype(np.uint8, copy=False) if grid is not None else np.zeros((0, n, n), dtype=np.uint8)
        return out

    @property
    def uplink_lost(self) -> np.ndarray:
        """Broadcasts that never reached the relay: sequence gaps, less those that came late."""
        return np.maximum(self.uplink_gaps - self.uplink_late, 0)

    def incidental(self, in_flight: np.ndarray | None = None) -> np.ndarray:
        pending = in_flight if in_flight is not None else 0
        return np.maximum(self.sent - self.dropped - self.delivered - self.late - pending, 0)

    def totals(self, in_flight: np.ndarray | None = None) -> dict[str, int]:
        return {
            "sent": int(self.sent.sum()),
            "delivered": int(self.delivered.sum()),
            "injected_loss": int(self.dropped.sum()),
            "incidental_loss": int(self.incidental(in_flight).sum() + self.uplink_lost.sum()),
            "uplink_lost": int(self.uplink_lost.sum()),
            "late_delivered": int(self.late.sum()),
            "late_broadcasts": int(self.uplink_late.sum()),
            "in_flight": int(in_flight.sum()) if in_flight is not None else 0,
        }

    def per_link(self, in_flight: np.ndarray | None = None) -> list[dict[str, Any]]:
        inc = self.incidental(in_flight)
        sent, delivered, late, dropped = self._sent, self._delivered, self._late, self._dropped  # folded by incidental()
        rows = []
        for i in range(self.n):
            for j in range(self.n):
                if i != j and sent[i, j]:
                    rows.append({
                        "sender": i + 1, "receiver": j + 1, "sent": int(sent[i, j]), "delivered": int(delivered[i, j]),
                        "late": int(late[i, j]),
                        "injected_loss": int(dropped[i, j]), "incidental_loss": int(inc[i, j]),
                        "loss_rate": round(1 - (delivered[i, j] + late[i, j]) / sent[i, j], 6),
                    })
        return rows

    def close(self) -> None:
        """Delete the per-tick grids' files (once :meth:`write` has written them, or the run is abandoned)."""
        self._log.close()

    @classmethod
    def from_spill(cls, n: int, spill_dir: Path) -> LinkStats | None:
        """The links of a supervisor killed mid-run, from the per-tick grids it had spilled (None without
        them): every tick up to its last fold; the per-link totals are the sums of those grids, and the
        uplink counters (kept only in the supervisor's memory) are zero."""
        spill = Spill.reopen(spill_dir)
        if spill is None or not spill.rows:
            return None
        ticks = spill.column("tick")
        grids = {name: spill.column(name) for name in ("sent", "dropped", "delivered", "late")}
        if ticks is None or any(g is None or g.shape[1:] != (n, n) for g in grids.values()):
            return None
        links = cls(n, spill_dir)
        links._log = spill
        links._ticks = [int(t) for t in ticks]
        for total, name in ((links._sent, "sent"), (links._dropped, "dropped"), (links._delivered, "delivered"), (links._late, "late")):
            grid = grids[name]
            assert grid is not None  # checked above
            total += grid.sum(axis=0, dtype=np.int64)
        return links

    def write(self, run_dir: Path, in_flight: np.ndarray | None = None) -> None:
        """``links.csv`` (per link totals), ``links.npz`` (per-tick in-range, delivered and age grids) and
        ``links_ticks.npz`` (per-tick sent, dropped and late grids)."""
        rows = self.per_link(in_flight)
        with open(run_dir / "links.csv", "w", newline="", encoding="utf-8") as f:
            w = csv.DictWriter(f, fieldnames=["sender", "receiver", "sent", "delivered", "late", "injected_loss", "incidental_loss",
                                              "loss_rate"])
            w.writeheader()
            w.writerows(rows)
        arrays: dict[str, Any] = {
            "tick": np.array(self.ticks, dtype=np.int64),
            **self.log(),
            "sent": self.sent, "dropped": self.dropped, "delivered_total": self.delivered, "late_total": self.late,
            "uplink_lost": self.uplink_lost,
        }
        np.savez_compressed(run_dir / "links.npz", **arrays)
        # the replay's (licm_swarm.view): what each link did at each tick, beside links.npz's in-range, delivered and age
        counts: dict[str, Any] = {"tick": arrays["tick"], **self.tick_counts()}
        np.savez_compressed(run_dir / "links_ticks.npz", **counts)


def counts_by_reason(value: Any) -> dict[str, int]:
    """A reject-count map from the network (``{reason: count}``), keeping only well-formed entries."""
    if not isinstance(value, dict):
        return {}
    return {k: v for k, v in value.items()
            if type(k) is str and len(k) <= wire.REASON_MAX_LENGTH and type(v) is int and 0 <= v <= wire.COUNT_MAX}


class Intake:
    """What the supervisor takes from the network, checked against the run (not only the schema),
    with every refusal counted by reason in :attr:`rejects` (``metrics.json`` -> ``rejected`` ->
    ``supervisor``):

    - telemetry: valid (:func:`decode_telemetry`) and for a tick after the last one recorded
      (``old_tick`` otherwise), at most ``TELEMETRY_GAP`` ticks ahead and not past ``k_max``
      (``wrong_tick``): the world sends every tick in order, so a forged tick far ahead cannot
      make the real ones look old (should the real stream itself jump further - its messages
      lost - ``RESYNC`` consecutive ticks beyond the window are taken as the stream);
    - status: a ``done`` for a tick before the last recorded one is ``old_tick``, past ``k_max``
      ``wrong_tick``; an ``error`` once the run has ticks is ``wrong_tick`` (the world only reports
      one before its first tick); ``agent_up`` / ``agent_down`` must name an agent of the run
      (``bad_id``); ``fault_start`` / ``fault_end`` must name a channel fault of the schedule
      (``bad_id``) at its own start / end tick (``wrong_tick``), once (``duplicate``);
    - liveliness tokens: ``alive/world`` and ``alive/agent/<1..N>``; any other token is ``bad_key``
      (counted when it appears).
    """

    TELEMETRY_GAP = 16
    RESYNC = 4

    def __init__(self, keys: wire.Keys, n: int, k_max: int, faults: list | None = None) -> None:
        from licm_swarm.world.channel import LinkConditions

        self.keys, self.n, self.k_max = keys, n, k_max
        self.rejects: Counter[str] = Counter()
        self.last_tick: int | None = None
        self.conditions = LinkConditions(n, 0.0, 0, 0, list(faults or []), 0)
        self.fault_events: set[tuple[str, int]] = set()
        self._ahead: tuple[int, int] = (-2, 0)  # (last tick refused beyond the window, how many in a row)

    def telemetry_message(self, payload: bytes) -> list[Telemetry]:
        """The ticks of one telemetry message that are taken (each checked as :meth:`telemetry` does)."""
        try:
            frames = decode_telemetry_message(payload, self.n)
        except wire.Reject as rej:
            self.rejects[rej.reason] += 1
            return []
        return [tel for tel in map(self._take, frames) if tel is not None]

    def telemetry(self, frame: bytes) -> Telemetry | None:
        """One tick's telemetry map (encoded), if it is taken."""
        tel: Telemetry | wire.Reject
        try:
            tel = decode_telemetry(frame, self.n)
        except wire.Reject as rej:
            tel = rej
        return self._take(tel)

    def _take(self, tel: Telemetry | wire.Reject) -> Telemetry | None:
        if isinstance(tel, wire.Reject):
            self.rejects[tel.reason] += 1
            return None
        k, last = tel.record.tick, self.last_tick
        if last is not None and k <= last:
            self.rejects["old_tick"] += 1  # a duplicate, or forged
            return None
        if k > self.k_max:
            self.rejects["wrong_tick"] += 1
            return None
        if k > (-1 if last is None else last) + self.TELEMETRY_GAP:
            run = self._ahead[1] + 1 if k == self._ahead[0] + 1 else 1
            self._ahead = (k, run)
            if run < self.RESYNC:
                self.rejects["wrong_tick"] += 1
                return None
        self.last_tick = k
        return tel

    def status(self, payload: bytes) -> wire.StatusMsg | None:
        try:
            msg = wire.decode(payload, wire.StatusMsg)
        except wire.Reject as rej:
            self.rejects[rej.reason] += 1
            return None
        extra = msg.model_extra or {}
        reason = None
        if msg.kind == "done":
            if msg.ticks > self.k_max:
                reason = "wrong_tick"
            elif self.last_tick is not None and msg.ticks < self.last_tick:
                reason = "old_tick"
        elif msg.kind == "error":
            if self.last_tick is not None:
                reason = "wrong_tick"
        elif msg.kind in ("agent_up", "agent_down"):
            agent, tick = extra.get("agent"), extra.get("tick")
            if type(agent) is not int or not 1 <= agent <= self.n:
                reason = "bad_id"
            elif type(tick) is not int or not -1 <= tick <= self.k_max:
                reason = "wrong_tick"
        elif msg.kind in ("fault_start", "fault_end"):
            index, tick = extra.get("index"), extra.get("tick")
            fault = self.conditions.describe(index) if type(index) is int else None
            if fault is None:
                reason = "bad_id"
            elif type(tick) is not int or tick != (fault["start"] if msg.kind == "fault_start" else fault["end"]):
                reason = "wrong_tick"
            elif (msg.kind, index) in self.fault_events:
                reason = "duplicate"
            else:
                self.fault_events.add((msg.kind, index))  # type: ignore[arg-type]  # an int: describe() found it
        if reason is not None:
            self.rejects[reason] += 1
            return None
        return msg

    def fault_fields(self, msg: wire.StatusMsg) -> dict[str, Any]:
        """The event of an accepted ``fault_start`` / ``fault_end`` status, from the schedule."""
        extra = msg.model_extra or {}
        return {"index": extra["index"], **(self.conditions.describe(extra["index"]) or {})}

    def token(self, key: str, up: bool) -> int | None:
        """The agent id of an agent's token, ``None`` for the world's and for tokens of no agent of
        the run (those are counted as ``bad_key`` when they appear)."""
        agent = self.keys.parse_alive_agent(key, self.n)
        if agent is None and key != self.keys.alive_world and up:
            self.rejects["bad_key"] += 1
        return agent
