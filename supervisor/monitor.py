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
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from licm_swarm import wire
from licm_swarm.engine import TickRecord


@dataclass
class Telemetry:
    record: TickRecord
    in_range: np.ndarray
    sent: np.ndarray
    dropped: np.ndarray
    delivered: np.ndarray
    age: np.ndarray
    uplink_gaps: np.ndarray
    late_delivered: np.ndarray
    late_broadcasts: np.ndarray
    late: list[int]
    tick_s: float
    world_rejects: int
    agent_rejects: int


def _grid(data: dict, key: str, dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    raw = data.get(key)
    dt = np.dtype(dtype)
    if not isinstance(raw, bytes) or len(raw) != math.prod(shape) * dt.itemsize:
        raise wire.Reject("schema", f"telemetry field {key}")
    arr = np.frombuffer(raw, dtype=dt).reshape(shape)
    if dt.kind == "f" and not np.isfinite(arr).all():
        raise wire.Reject("non_finite", key)
    return arr


def decode_telemetry(payload: bytes, n: int) -> Telemetry:
    """Validate one telemetry payload for a run of ``n`` agents; raise :class:`wire.Reject`."""
    data = wire.unpack(payload)
    if not isinstance(data, dict) or data.get("v") != wire.SCHEMA_VERSION or data.get("kind") != "telemetry":
        raise wire.Reject("schema", "not telemetry")
    k, leader = data.get("k"), data.get("leader")
    if data.get("n") != n or type(k) is not int or k < 0 or type(leader) is not int or not 0 <= leader < n:
        raise wire.Reject("schema", "telemetry header")
    late = data.get("late", [])
    if not isinstance(late, list) or not all(type(a) is int for a in late):
        raise wire.Reject("schema", "telemetry late")
    record = TickRecord(
        tick=k,
        q=_grid(data, "q", "<f8", (n, 2)).copy(),
        u=_grid(data, "u", "<f8", (n, 2)).copy(),
        heading=_grid(data, "heading", "<f8", (n,)).copy(),
        alive=_grid(data, "alive", "u1", (n,)).astype(bool),
        srm_active=_grid(data, "srm", "u1", (n,)).astype(bool),
        triggered=_grid(data, "trig", "u1", (n,)).astype(bool),
        leader=leader,
    )
    tick_s = data.get("tick_s", 0.0)
    return Telemetry(
        record=record,
        in_range=_grid(data, "in_range", "u1", (n, n)).astype(bool),
        sent=_grid(data, "sent", "u1", (n, n)).astype(np.int64),
        dropped=_grid(data, "dropped", "u1", (n, n)).astype(np.int64),
        delivered=_grid(data, "delivered", "u1", (n, n)).astype(np.int64),
        age=_grid(data, "age", "<i4", (n, n)).copy(),
        uplink_gaps=_grid(data, "uplink_gaps", "<i8", (n,)).copy(),
        late_delivered=_grid(data, "late_delivered", "u1", (n, n)).astype(np.int64),
        late_broadcasts=_grid(data, "late_broadcasts", "<i8", (n,)).copy(),
        late=late,
        tick_s=float(tick_s) if isinstance(tick_s, (int, float)) else 0.0,
        world_rejects=int(data.get("world_rejects", 0)) if type(data.get("world_rejects", 0)) is int else 0,
        agent_rejects=int(data.get("agent_rejects", 0)) if type(data.get("agent_rejects", 0)) is int else 0,
    )


class LinkStats:
    """Per-link counters over a run, plus the per-tick delivery log (for range and delay checks)."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.sent = np.zeros((n, n), dtype=np.int64)
        self.dropped = np.zeros((n, n), dtype=np.int64)
        self.delivered = np.zeros((n, n), dtype=np.int64)
        self.late = np.zeros((n, n), dtype=np.int64)
        self.uplink_gaps = np.zeros(n, dtype=np.int64)
        self.uplink_late = np.zeros(n, dtype=np.int64)
        self.ticks: list[int] = []
        self.log_in_range: list[np.ndarray] = []
        self.log_delivered: list[np.ndarray] = []
        self.log_age: list[np.ndarray] = []

    def add(self, tel: Telemetry) -> None:
        self.sent += tel.sent
        self.dropped += tel.dropped
        self.delivered += tel.delivered
        self.late += tel.late_delivered
        self.uplink_gaps += tel.uplink_gaps
        self.uplink_late += tel.late_broadcasts
        self.ticks.append(tel.record.tick)
        self.log_in_range.append(tel.in_range)
        self.log_delivered.append(tel.delivered.astype(np.uint8))
        self.log_age.append(tel.age)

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
        rows = []
        for i in range(self.n):
            for j in range(self.n):
                if i != j and self.sent[i, j]:
                    rows.append({
                        "sender": i + 1, "receiver": j + 1, "sent": int(self.sent[i, j]), "delivered": int(self.delivered[i, j]),
                        "late": int(self.late[i, j]),
                        "injected_loss": int(self.dropped[i, j]), "incidental_loss": int(inc[i, j]),
                        "loss_rate": round(1 - (self.delivered[i, j] + self.late[i, j]) / self.sent[i, j], 6),
                    })
        return rows

    def write(self, run_dir: Path, in_flight: np.ndarray | None = None) -> None:
        """``links.csv`` (per link totals) and ``links.npz`` (per-tick in-range, delivered and age grids)."""
        rows = self.per_link(in_flight)
        with open(run_dir / "links.csv", "w", newline="", encoding="utf-8") as f:
            w = csv.DictWriter(f, fieldnames=["sender", "receiver", "sent", "delivered", "late", "injected_loss", "incidental_loss", "loss_rate"])
            w.writeheader()
            w.writerows(rows)
        k = len(self.ticks)
        np.savez_compressed(
            run_dir / "links.npz",
            tick=np.array(self.ticks, dtype=np.int64),
            in_range=np.array(self.log_in_range, dtype=bool).reshape(k, self.n, self.n),
            delivered=np.array(self.log_delivered, dtype=np.uint8).reshape(k, self.n, self.n),
            age=np.array(self.log_age, dtype=np.int32).reshape(k, self.n, self.n),
            sent=self.sent, dropped=self.dropped, delivered_total=self.delivered, late_total=self.late, uplink_lost=self.uplink_lost,
        )
