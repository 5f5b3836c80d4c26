"""The emulated radio: range-limited delivery with per-link loss and delay. Pure and seeded.

A pose broadcast made at tick ``k`` by agent ``s`` reaches agent ``r`` only if the two are within
``rho_com`` at tick ``k`` (true positions), and then only if the channel does not drop it; it is
delivered with the rx message of tick ``k + delay`` (``delay = 0``: the same tick, the paper's
synchronous model).  Random draws come from one generator seeded by the scenario, taken in a fixed
order (sender, then receiver), so the same run draws the same losses.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass

import numpy as np

from licm_swarm.agent.control import norm2


@dataclass(frozen=True)
class Broadcast:
    """A pose broadcast as the relay received it (0-based sender index)."""

    sender: int
    tick: int
    seq: int
    q: tuple[float, float]


@dataclass(frozen=True)
class TransmitResult:
    """Per directed link (sender row, receiver column) at one tick."""

    in_range: np.ndarray  # (N, N) bool: receiver within rho_com of a live sender
    sent: np.ndarray  # (N, N) bool: the relay got the sender's broadcast and the receiver was in range
    dropped: np.ndarray  # (N, N) bool: the channel dropped the broadcast (injected loss)
    passed: np.ndarray  # (N, N) bool: scheduled for delivery


def in_range_matrix(q: np.ndarray, alive: np.ndarray, rho_com: float) -> np.ndarray:
    """(N, N) bool: ``|q_s - q_r| <= rho_com`` for live s != r (the control law's distance)."""
    diff = q[:, None, :] - q[None, :, :]
    close = norm2(diff) <= rho_com
    np.fill_diagonal(close, False)
    return close & alive[:, None] & alive[None, :]


class Channel:
    """Holds broadcasts in flight; :meth:`transmit` schedules, :meth:`due` delivers."""

    def __init__(self, n: int, seed: int) -> None:
        self.n = n
        self.rng = np.random.default_rng([seed, 0x5A1D])
        self._pending: dict[int, list[tuple[int, Broadcast]]] = defaultdict(list)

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
        in_range = in_range_matrix(q_true, alive, rho_com)
        sent = np.zeros((self.n, self.n), dtype=bool)
        for b in broadcasts:
            sent[b.sender] = in_range[b.sender]
        draws = np.ones((self.n, self.n))
        draws[sent] = self.rng.random(int(sent.sum()))  # row-major: sender, then receiver
        dropped = sent & (draws < loss)
        passed = sent & ~dropped
        by_sender = {b.sender: b for b in broadcasts}
        for s, r in zip(*np.nonzero(passed)):
            self._pending[tick + int(delay[s, r])].append((int(r), by_sender[int(s)]))
        return TransmitResult(in_range, sent, dropped, passed)

    def due(self, tick: int) -> dict[int, list[Broadcast]]:
        """Broadcasts to deliver with the rx messages of ``tick``: receiver -> list sorted by sender."""
        out: dict[int, list[Broadcast]] = defaultdict(list)
        for receiver, b in self._pending.pop(tick, []):
            out[receiver].append(b)
        for items in out.values():
            items.sort(key=lambda b: (b.sender, b.tick))
        return out

    def in_flight(self) -> np.ndarray:
        """(N, N) count of broadcasts scheduled but not yet delivered, per directed link."""
        counts = np.zeros((self.n, self.n), dtype=np.int64)
        for items in self._pending.values():
            for receiver, b in items:
                counts[b.sender, receiver] += 1
        return counts

    def discard_to(self, receiver: int) -> None:
        """Forget everything in flight to a receiver that died."""
        for key in list(self._pending):
            self._pending[key] = [(r, b) for r, b in self._pending[key] if r != receiver]
