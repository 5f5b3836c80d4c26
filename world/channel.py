"""The emulated radio: range-limited delivery with per-link loss and delay. Pure and seeded.

A pose broadcast made at tick ``k`` by agent ``s`` reaches agent ``r`` only if the two are within
``rho_com`` at tick ``k`` (true positions), and then only if the channel does not drop it; it is
delivered with the rx message of tick ``k + delay`` (``delay = 0``: the same tick, the paper's
synchronous model).  Random draws come from one generator seeded by the scenario, taken in a fixed
order (sender, then receiver), so the same run draws the same losses.
"""

from __future__ import annotations

import math
import operator
from collections import defaultdict
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from licm_swarm.geometry import norm2

if TYPE_CHECKING:
    from licm_swarm.config import FaultConfig


class Broadcast:
    """A pose broadcast as the relay received it (0-based sender index); not to be changed once made.

    A plain slotted class, not a frozen dataclass: the world makes one per agent per tick on the
    critical part of its tick, and a frozen dataclass's ``__init__`` costs four times as much
    (0.87 against 0.22 us).  Equality and hashing are over (sender, tick, seq, q), as a frozen
    dataclass's would be."""

    __slots__ = ("sender", "tick", "seq", "q", "packed_row", "link")

    def __init__(self, sender: int, tick: int, seq: int, q: tuple[float, float], packed_row: bytes = b"") -> None:
        self.sender = sender
        self.tick = tick
        self.seq = seq
        self.q = q
        self.link = (sender, tick)  # what a receipt confirms
        # the world's encoding of the row an rx lists for it, made once for every rx that carries it
        # (up to N - 1 per tick); opaque here
        self.packed_row = packed_row

    def _key(self) -> tuple[int, int, int, tuple[float, float]]:
        return (self.sender, self.tick, self.seq, self.q)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Broadcast) and self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    def __repr__(self) -> str:
        return f"Broadcast(sender={self.sender}, tick={self.tick}, seq={self.seq}, q={self.q})"


@dataclass(frozen=True)
class TransmitResult:
    """Per directed link (sender row, receiver column) at one tick."""

    in_range: np.ndarray  # (N, N) bool: receiver within rho_com of a live sender
    sent: np.ndarray  # (N, N) bool: the relay got the sender's broadcast and the receiver was in range
    dropped: np.ndarray  # (N, N) bool: the channel dropped the broadcast (injected loss)
    passed: np.ndarray  # (N, N) bool: scheduled for delivery


SMALL_CHANNEL = 12  # up to this many agents an ideal tick is scheduled in plain Python (numpy's per-call cost dominates; even at 16)


def in_range_matrix(q: np.ndarray, alive: np.ndarray, rho_com: float) -> np.ndarray:
    """(N, N) bool: ``|q_s - q_r| <= rho_com`` for live s != r (the control law's distance)."""
    diff = q[:, None, :] - q[None, :, :]
    close = norm2(diff) <= rho_com
    np.fill_diagonal(close, False)
    return close & alive[:, None] & alive[None, :]


_BY_SENDER_TICK = operator.attrgetter("sender", "tick")


class Channel:
    """Holds broadcasts in flight; :meth:`transmit` schedules, :meth:`due` delivers.

    What is in flight is kept per due tick as batches, one per (transmit call, delay): the number of
    deliveries per receiver (N ints) and the broadcasts, receiver by receiver, by sender within a
    receiver - built with numpy and list slices, not one Python tuple per delivery (thousands per
    tick with a hundred agents)."""

    def __init__(self, n: int, seed: int) -> None:
        self.n = n
        self.rng = np.random.default_rng([seed, 0x5A1D])
        self._pending: dict[int, list[tuple[list[int], list[Broadcast]]]] = defaultdict(list)
        self._checked: tuple[object, object, int | None] = (None, None, None)  # (loss, delay, their one delay if ideal)

    def transmit(
        self,
        tick: int,
        broadcasts: list[Broadcast],
        q_true: np.ndarray,
        alive: np.ndarray,
        rho_com: float,
        loss: np.ndarray,
        delay: np.ndarray,
    ) -> TransmitResult:
        """Schedule the broadcasts of ``tick``.

        ``loss`` (N, N) drop probabilities and ``delay`` (N, N) non-negative integer delays in
        ticks, per directed link, as the fault schedule sets them for this tick.
        """
        uniform = self._uniform_delay(loss, delay)
        if uniform is not None and self.n <= SMALL_CHANNEL:
            return self._transmit_small(tick, broadcasts, q_true, alive, rho_com, uniform)
        in_range = in_range_matrix(q_true, alive, rho_com)
        sent = np.zeros((self.n, self.n), dtype=bool)
        if broadcasts:  # the rows of the senders heard, in one assignment
            heard = [b.sender for b in broadcasts]
            sent[heard] = in_range[heard]
        if loss.any():
            draws = np.ones((self.n, self.n))
            draws[sent] = self.rng.random(int(sent.sum()))  # row-major: sender, then receiver
            dropped = sent & (draws < loss)
        else:  # the ideal channel draws nothing (the stream of a lossy run is unchanged by this)
            dropped = np.zeros_like(sent)
        passed = sent & ~dropped
        by_sender = {b.sender: b for b in broadcasts}
        receivers, senders = np.nonzero(passed.T)  # receiver by receiver, senders ascending within each
        if len(senders):
            items = [by_sender[s] for s in senders.tolist()]
            after = delay[senders, receivers]
            if after.min() == after.max():  # one due tick for all (no jitter, a uniform delay): the usual case
                self._pending[tick + int(after[0])].append((np.bincount(receivers, minlength=self.n).tolist(), items))
            else:
                for d in np.unique(after).tolist():
                    rows = np.flatnonzero(after == d)
                    self._pending[tick + d].append((np.bincount(receivers[rows], minlength=self.n).tolist(),
                                                    [items[j] for j in rows.tolist()]))
        return TransmitResult(in_range, sent, dropped, passed)

    def _uniform_delay(self, loss: np.ndarray, delay: np.ndarray) -> int | None:
        """The one delay of every link when nothing is lost, else None (checked once per pair of
        arrays: the link conditions hand out the same two arrays every tick when they are constant)."""
        if loss is not self._checked[0] or delay is not self._checked[1]:
            ideal = not loss.any() and delay.size > 0 and delay.min() == delay.max()
            self._checked = (loss, delay, int(delay.flat[0]) if ideal else None)
        return self._checked[2]

    def _transmit_small(self, tick: int, broadcasts: list[Broadcast], q_true: np.ndarray, alive: np.ndarray, rho_com: float,
                        after: int) -> TransmitResult:
        """:meth:`transmit` without loss and with one delay for all, in plain Python: the same range
        test (``sqrt(dx * dx + dy * dy)``, :func:`norm2` operation for operation), the same schedule (receiver
        by receiver, senders ascending) and the same grids (a test holds the two paths equal)."""
        n = self.n
        q = q_true.tolist()
        live = alive.tolist()
        in_range = bytearray(n * n)
        sqrt = math.sqrt
        for s in range(n):
            if not live[s]:
                continue
            sx, sy = q[s]
            for r in range(s + 1, n):
                if live[r]:
                    rx, ry = q[r]
                    dx, dy = sx - rx, sy - ry
                    # norm_one written out (the distance is symmetric to the bit: -d squares to d*d)
                    if sqrt(dx * dx + dy * dy) <= rho_com:
                        in_range[s * n + r] = in_range[r * n + s] = 1
        sent = bytearray(n * n)
        by_sender: dict[int, Broadcast] = {}
        for b in broadcasts:
            by_sender[b.sender] = b
            row = b.sender * n
            sent[row:row + n] = in_range[row:row + n]
        counts = [0] * n
        items = []
        for r in range(n):
            for s in range(n):
                if sent[s * n + r]:
                    items.append(by_sender[s])
                    counts[r] += 1
        if items:
            self._pending[tick + after].append((counts, items))
        grid = np.frombuffer(bytes(sent), dtype=np.bool_).reshape(n, n)
        return TransmitResult(np.frombuffer(bytes(in_range), dtype=np.bool_).reshape(n, n), grid,
                              np.zeros((n, n), dtype=bool), grid)

    def due(self, tick: int) -> dict[int, list[Broadcast]]:
        """Broadcasts to deliver with the rx messages of ``tick``: receiver -> list sorted by sender."""
        batches = self._pending.pop(tick, [])
        out: dict[int, list[Broadcast]] = {}
        for counts, items in batches:
            start = 0
            for receiver, count in enumerate(counts):
                if count:
                    end = start + count
                    if receiver in out:
                        out[receiver] += items[start:end]
                    else:
                        out[receiver] = items[start:end]
                    start = end
        if len(batches) > 1:  # broadcasts of several ticks (delays): in sender, then tick order
            for got in out.values():
                got.sort(key=_BY_SENDER_TICK)
        return out

    def in_flight(self) -> np.ndarray:
        """(N, N) count of broadcasts scheduled but not yet delivered, per directed link."""
        counts = np.zeros((self.n, self.n), dtype=np.int64)
        for batches in self._pending.values():
            for per_receiver, items in batches:
                start = 0
                for receiver, count in enumerate(per_receiver):
                    for b in items[start:start + count]:
                        counts[b.sender, receiver] += 1
                    start += count
        return counts

    def discard_to(self, receiver: int) -> None:
        """Forget everything in flight to a receiver that died."""
        for batches in self._pending.values():
            for index, (per_receiver, items) in enumerate(batches):
                if per_receiver[receiver]:
                    start = sum(per_receiver[:receiver])
                    kept = per_receiver.copy()
                    kept[receiver] = 0
                    batches[index] = (kept, items[:start] + items[start + per_receiver[receiver]:])


def _link_mask(n: int, links: list[tuple[int, int]] | None) -> np.ndarray:
    """(N, N) bool of the directed links [sender, receiver] (1-based); all links when ``None``."""
    if links is None:
        mask = np.ones((n, n), dtype=bool)
    else:
        mask = np.zeros((n, n), dtype=bool)
        for s, r in links:
            mask[s - 1, r - 1] = True
    np.fill_diagonal(mask, False)
    return mask


class LinkConditions:
    """Loss probability and delay of every directed link at every tick: the base channel plus the
    channel faults of the schedule (delay, loss, burst, partition).  Seeded; call :meth:`at` once
    per tick, in order (the Gilbert-Elliott burst state and the jitter draws advance with it).

    ``rate_hz`` converts millisecond delays to ticks (rounded up) for the realtime clock.
    """

    CHANNEL_KINDS = ("delay", "loss", "burst", "partition")

    def __init__(self, n: int, loss: float, delay: int, jitter: int, faults: list, seed: int, rate_hz: float | None = None) -> None:
        self.n = n
        self.base_loss = loss
        self.base_delay = delay
        self.base_jitter = jitter
        # (index in the whole schedule, fault): the index names the fault in fault_start / fault_end events
        self.indexed = [(i, f) for i, f in enumerate(faults) if f.kind in self.CHANNEL_KINDS]
        self.faults = [f for _, f in self.indexed]
        self.masks = [self._mask(f) for f in self.faults]
        self.rate_hz = rate_hz
        self.rng = np.random.default_rng([seed, 0x11C])
        self.bad = [np.zeros((n, n), dtype=bool) for _ in self.faults]
        self._constant = None
        if not self.faults and not jitter:
            self._constant = (np.full((n, n), loss), np.full((n, n), delay, dtype=np.int64))

    def _mask(self, fault: FaultConfig) -> np.ndarray:
        if fault.kind == "partition":
            group = np.zeros(self.n, dtype=bool)
            group[[a - 1 for a in fault.agents]] = True
            return group[:, None] ^ group[None, :]  # links that cross the cut, both ways
        return _link_mask(self.n, fault.links)

    def _ms_to_ticks(self, ms: float) -> int:
        if ms <= 0 or not self.rate_hz:
            return 0
        return int(np.ceil(ms * self.rate_hz / 1000.0 - 1e-9))

    def changes(self, tick: int) -> list[tuple[str, int]]:
        """The channel faults that begin (``fault_start``) or end (``fault_end``) at ``tick``, as
        (event, index in the schedule): a fault acts for ``start <= tick < end``."""
        out = []
        for i, f in self.indexed:
            if f.end is not None and tick == f.end:
                out.append(("fault_end", i))
        for i, f in self.indexed:
            if tick == f.start and (f.end is None or f.end > f.start):
                out.append(("fault_start", i))
        return out

    PARAMETERS = {"delay": ("ticks", "jitter", "ms", "jitter_ms"), "loss": ("p",),
                  "burst": ("p_good_bad", "p_bad_good", "loss_good", "loss_bad"), "partition": ("agents",)}

    def describe(self, index: int) -> dict | None:
        """What a fault event says about the channel fault at ``index`` of the schedule: its kind,
        its parameters, its window and its directed links ([sender, receiver], 1-based; "all" for
        every link; a partition's are the links that cross the cut).  ``None`` if there is none."""
        for (i, f), mask in zip(self.indexed, self.masks):
            if i == index:
                every = f.kind != "partition" and f.links is None
                links = "all" if every else [[int(a) + 1, int(b) + 1] for a, b in zip(*np.nonzero(mask))]
                return {"fault": f.kind, **{k: getattr(f, k) for k in self.PARAMETERS[f.kind]},
                        "start": f.start, "end": f.end, "links": links}
        return None

    def at(self, tick: int) -> tuple[np.ndarray, np.ndarray]:
        """(loss (N, N) float, delay (N, N) int ticks) in force at ``tick``."""
        n = self.n
        if self._constant is not None:  # no faults, no jitter: nothing to draw
            return self._constant
        keep = np.ones((n, n))  # probability a message survives
        delay = np.full((n, n), self.base_delay, dtype=np.int64)
        keep *= 1.0 - self.base_loss
        # one draw per link per tick for the base jitter and one per fault, whatever is active, so
        # the random stream does not depend on the schedule and the jitters are independent
        base_draw = self.rng.random((n, n))
        if self.base_jitter:
            delay += np.floor(base_draw * (self.base_jitter + 1)).astype(np.int64)
        for f, mask, bad in zip(self.faults, self.masks, self.bad):
            jitter_draw = self.rng.random((n, n))
            if f.kind == "burst":  # the two-state chain runs for the whole run, acting inside the window
                flip = self.rng.random((n, n))
                bad[:] = np.where(bad, flip >= f.p_bad_good, flip < f.p_good_bad)
            active = f.start <= tick and (f.end is None or tick < f.end)
            if not active:
                continue
            if f.kind == "delay":
                extra = f.ticks + self._ms_to_ticks(f.ms)
                spread = f.jitter + self._ms_to_ticks(f.jitter_ms)
                d = extra + (np.floor(jitter_draw * (spread + 1)).astype(np.int64) if spread else 0)
                delay = np.where(mask, delay + d, delay)
            elif f.kind == "loss":
                keep = np.where(mask, keep * (1.0 - f.p), keep)
            elif f.kind == "burst":
                p = np.where(bad, f.loss_bad, f.loss_good)
                keep = np.where(mask, keep * (1.0 - p), keep)
            elif f.kind == "partition":
                keep = np.where(mask, 0.0, keep)
        return 1.0 - keep, delay
