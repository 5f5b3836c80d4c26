"""The world without transport: the truth, the radio and the logic of every tick.

:class:`WorldCore` holds the state the world process owns - true poses, headings, held commands,
SRM flags, sequence numbers, the channel, membership, restarts - and turns the agents' answers
into the next messages.  It opens no session and starts no thread: the world process
(``world/node.py``) is a thin shell around it that publishes what it returns, collects the
commands from Zenoh and keeps the clock; tests and the benchmark drive it directly.

One round per tick ``k``:

- :meth:`WorldCore.open_tick` - membership applied by the caller, the leader, the radio (the
  tick-``k`` broadcasts through range, loss and delay);
- :meth:`WorldCore.send_rx` - ``rx(k)`` for every live agent (encoded, handed to ``send``);
- :meth:`WorldCore.take_telemetry` - the telemetry of tick ``k - 1``, built while the agents compute;
- :meth:`WorldCore.close_tick` - the commands ``cmd(k)`` in (zero-order hold for the missing ones),
  integration, the stop rule; returns why the run ends, if it does.

:meth:`WorldCore.step` chains them for callers without a clock: ``step(commands)`` closes the open
tick with ``commands`` and returns the rx messages of the next tick and the telemetry frame of the
closed one.
"""

from __future__ import annotations

import math
import time
from array import array
from collections import Counter
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from licm_swarm import geometry, wire
from licm_swarm.config import Scenario
from licm_swarm.formation import Formation
from licm_swarm.world import physics
from licm_swarm.world.channel import Broadcast, Channel, LinkConditions, TransmitResult

KEEP_TICKS = 256  # what each rx carried is kept this long (late receipts)


@dataclass
class TickDone:
    """A tick whose commands are in: what its telemetry needs, kept until it is built."""

    tick: int
    leader: int
    q: np.ndarray  # poses at the tick
    u: np.ndarray  # commands (as sent, or held)
    alive: np.ndarray
    srm_active: np.ndarray
    triggered: np.ndarray
    result: TransmitResult
    cmds: dict
    given: dict  # receiver -> (sender, sent tick) of each broadcast its rx carried
    missing: list[int]
    tick_s: float
    uplink_gaps: np.ndarray
    late_delivered: np.ndarray
    late_broadcasts: np.ndarray
    applied: np.ndarray | None = None  # the commands as the world applied them (saturated; u is as sent)


@dataclass
class OpenTick:
    """A tick whose rx messages are (about to be) out and whose commands are awaited."""

    tick: int
    leader: int
    alive: np.ndarray
    live: set[int]  # agent ids (1-based) asked this tick
    uplink_gaps: np.ndarray
    result: TransmitResult
    due: dict[int, list[Broadcast]]
    t0: float  # monotonic time the tick opened
    given: dict | None = None


def relayed(sender: int, tick: int, seq: int, q: tuple[float, float]) -> Broadcast:
    """A broadcast as the relay got it, with the row every rx that carries it lists
    ([sender id, tick, seq, x, y]) packed once (:func:`wire.encode_rx_rows` splices it in)."""
    return Broadcast(sender, tick, seq, q, wire.pack_row([sender + 1, tick, seq, q[0], q[1]]))


def receipt(given: tuple, refused: list[int], receiver: int, senders: list, receivers: list, ticks: list) -> None:
    """Append the deliveries an rx carried to ``receiver`` ((sender, sent tick) per row), less the
    rows it refused."""
    skip = set(refused) if refused else ()
    for row, (sender, sent_tick) in enumerate(given):
        if row not in skip:
            senders.append(sender)
            receivers.append(receiver)
            ticks.append(sent_tick)


def link_grids(n: int, tick: int, receipts: list[tuple[int, tuple, list[int]]]) -> tuple[np.ndarray, np.ndarray]:
    """(N, N) delivered counts (saturating at 255) and the age (``tick`` - sent tick) of the newest
    delivery, -1 where none, from ``receipts``: (receiver, the (sender, sent tick) rows its rx
    carried, the rows it refused).  Plain Python into flat buffers, in one pass over the rows: a few
    hundred to a few thousand per tick, where numpy's ``ufunc.at`` costs more to set up than the loop."""
    count = bytearray(n * n)
    age = array("i", [-1]) * (n * n)
    for receiver, given, refused in receipts:
        skip = set(refused) if refused else ()
        for row, (sender, sent_tick) in enumerate(given):
            if skip and row in skip:
                continue
            link = sender * n + receiver
            if count[link] < 255:
                count[link] += 1
            a = tick - sent_tick
            if age[link] < 0 or a < age[link]:
                age[link] = a
    return np.frombuffer(count, dtype=np.uint8).reshape(n, n), np.frombuffer(age, dtype=np.intc).reshape(n, n).astype(np.int32, copy=False)


def le_bytes(a: np.ndarray, dtype: str) -> bytes:
    """The bytes of ``a`` as little-endian ``dtype``, without a copy when it already is (bools are
    one byte, 0 or 1: the same bytes as uint8)."""
    want = np.dtype(dtype)
    if a.dtype == want or (a.dtype == np.bool_ and want == np.uint8):
        return a.tobytes()
    return a.astype(want).tobytes()


class WorldCore:
    """The world's state and the logic of its ticks (no transport, no threads, no clock).

    ``reject(reason)`` counts a payload the world drops (default: :attr:`rejects`), ``rejected()``
    is the total so far (for the telemetry), ``status(kind, **fields)`` reports a lifecycle event
    (default: appended to :attr:`statuses`).  :attr:`alive` and :attr:`ever_alive` are the
    membership the caller maintains (from liveliness tokens)."""

    SEQ_SLACK = 64  # a sender's seq may run this far ahead of the ticks since its last broadcast

    def __init__(self, scenario: Scenario, reject: Callable[[str], None] | None = None,
                 rejected: Callable[[], int] | None = None, status: Callable[..., None] | None = None) -> None:
        self.scenario = scenario
        self.form = Formation.from_scenario(scenario)
        n = self.form.n
        self.q = self.form.initial.copy()
        self.heading = self.form.initial_heading.copy()
        self.u_hold = np.zeros((n, 2))
        self.alive = np.zeros(n, dtype=bool)  # from liveliness tokens
        self.ever_alive = np.zeros(n, dtype=bool)
        self.missed = np.zeros(n, dtype=np.int64)  # consecutive ticks without a command
        self.srm_active = np.zeros(n, dtype=bool)
        # per sender: the seq and the tick of its last relayed broadcast - plain lists of ints, read and
        # written one element per broadcast (a numpy scalar access costs several times a list's)
        self.seq_seen: list[int] = [0] * n
        self.seq_tick: list[int] = [-1] * n
        self.channel = Channel(n, scenario.seed)
        self.agent_rejects: list[dict[str, int]] = [{} for _ in range(n)]  # by reason, as each agent's last command said
        self.clipped = 0  # applied commands that differ from the command sent (saturated to v_max, NaN -> 0)
        self.rejects: Counter[str] = Counter()
        self._reject = reject if reject is not None else self._count_reject
        self._rejected = rejected if rejected is not None else (lambda: int(sum(self.rejects.values())))
        self.statuses: list[tuple[str, dict[str, Any]]] = []
        self._status = status if status is not None else (lambda kind, **fields: self.statuses.append((kind, fields)))
        self.running = False
        # lockstep restarts: crash faults with restart_after not yet seen, and agent id -> the tick it is waited for
        self.restarts = [f for f in scenario.faults if f.kind == "crash" and f.restart_after]
        self.rejoin_at: dict[int, int] = {}
        clock = scenario.clock
        self.realtime = clock.mode == "realtime"
        self.conditions = LinkConditions(n, scenario.channel.loss, scenario.channel.delay, scenario.channel.jitter,
                                         scenario.faults, scenario.seed, clock.rate_hz if self.realtime else None)
        # the run
        self.tick = 0
        self.broadcasts: list[Broadcast] = []  # to relay at the open tick
        self.history: dict[int, dict] = {}  # tick -> what each receiver was given (for late confirmations)
        self.pending: TickDone | None = None  # the last closed tick, whose telemetry is not built yet
        self.missing: list[int] = []  # who was missing at the last closed tick
        self.late_cmds = 0
        self.open: OpenTick | None = None
        self.end_reason = ""  # why the last open_tick found no leader

    def _count_reject(self, reason: str) -> None:
        self.rejects[reason] += 1

    # -- membership ------------------------------------------------------------------------------
    def leader(self, alive: np.ndarray) -> int | None:
        """The leader's index: the configured one, or with failover the live agent with the highest id."""
        if alive[self.form.leader] or not self.scenario.agents.failover:
            return self.form.leader if alive[self.form.leader] else None
        live = np.flatnonzero(alive)
        return int(live[-1]) if len(live) else None

    def set_alive(self, agent: int, up: bool, wall: float | None = None) -> tuple[float, int, bool, bool]:
        """A liveliness change of ``agent`` (1-based); returns the change for :meth:`apply_membership`."""
        i = agent - 1
        was = self.alive[i]
        self.alive[i] = up
        if up:
            self.ever_alive[i] = True
        return (time.time() if wall is None else wall, agent, up, bool(was))

    def apply_membership(self, changes: list[tuple[float, int, bool, bool]], tick: int) -> None:
        """Turn liveliness changes ``(wall, id, up, was up)`` seen since the last tick into world
        state and status events."""
        for wall, agent, up, was in changes:
            i = agent - 1
            if up and not was:
                self.seq_seen[i] = 0  # a restarted process counts its broadcasts from 1 again
                self.seq_tick[i] = tick - 1
                self.u_hold[i] = 0.0
            elif not up and was:
                self.channel.discard_to(i)
                self.u_hold[i] = 0.0
                self.srm_active[i] = False
                if self.running:
                    self._expect_restart(agent, tick)
            if up:
                self.rejoin_at.pop(agent, None)
            if up != was and self.running:
                self._status("agent_up" if up else "agent_down", agent=agent, tick=tick, wall=wall)

    def _expect_restart(self, agent: int, tick: int) -> None:
        """An agent went down: if a crash fault with ``restart_after`` explains it, the lockstep
        clock will wait for it ``restart_after`` ticks later (see :meth:`due_rejoins`)."""
        was_leader = self.alive.copy()
        was_leader[agent - 1] = True
        for f in self.restarts:
            if f.start <= tick and (f.target == str(agent) or (f.target == "leader" and self.leader(was_leader) == agent - 1)):
                self.restarts.remove(f)
                self.rejoin_at[agent] = tick + (f.restart_after or 0)  # restarts hold only faults with one
                return

    def due_rejoins(self, tick: int) -> list[int]:
        """Agents a lockstep clock must wait for at ``tick`` (their restart is due)."""
        return [a for a, t in self.rejoin_at.items() if t <= tick]

    # -- sensing and the radio -------------------------------------------------------------------
    def sensed_obstacles(self, alive: np.ndarray, bodies: np.ndarray) -> dict[int, list[list[float]]]:
        """Per live agent: the obstacles within ``sensing_range``, in obstacle-index order, then
        the bodies of dead agents (they stay where they stopped and are obstacles for the
        others), by id.  One vectorised distance test per tick (k-d tree candidates when the
        obstacle field is large)."""
        r = self.scenario.limits.sensing_range
        live = np.flatnonzero(alive)
        sources = np.concatenate([self.form.obstacles, self.q[bodies]]) if len(bodies) else self.form.obstacles
        out: dict[int, list[list[float]]] = {int(i): [] for i in live}
        if len(sources) == 0 or len(live) == 0:
            return out
        if len(live) * len(sources) <= 256:  # a few agents and obstacles: plain floats, the same operations
            points = sources.tolist()
            sqrt = math.sqrt
            for a, (x, y) in zip(live.tolist(), self.q[live].tolist()):
                # geometry.norm_one written out: a call per pair costs more than the test
                out[a] = [p for p in points if sqrt((x - p[0]) * (x - p[0]) + (y - p[1]) * (y - p[1])) <= r]
            return out
        if len(live) * len(sources) <= 200_000:
            close = geometry.within_range(self.q[live][:, None, :], sources[None, :, :], r)
            rows, cols = np.nonzero(close)
        else:
            # imported here: scipy is a third of the role modules' import time, which every run's
            # start-up waits for, and only fields this large need it
            from scipy.spatial import cKDTree

            tree = cKDTree(sources)
            pairs = cKDTree(self.q[live]).sparse_distance_matrix(tree, r * (1 + 1e-9), output_type="ndarray")
            keep = geometry.within_range(self.q[live][pairs["i"]], sources[pairs["j"]], r)
            order = np.lexsort((pairs["j"][keep], pairs["i"][keep]))
            rows, cols = pairs["i"][keep][order], pairs["j"][keep][order]
        points = sources.tolist()
        for a, j in zip(live[rows].tolist(), cols.tolist()):
            out[a].append(points[j])
        return out

    def state_messages(self) -> list[tuple[int, bytes]]:
        """Tick 0: ``state(0)`` for every live agent, as (index, payload)."""
        return [(int(i), wire.encode_state(int(i) + 1, 0, [float(self.q[i, 0]), float(self.q[i, 1])], []))
                for i in np.flatnonzero(self.alive)]

    def first_poses(self, poses: dict[int, Any]) -> list[Broadcast]:
        """Tick 0: the agents' ``pose(0)`` answers (id -> message) are the first broadcasts."""
        self.broadcasts = [relayed(a - 1, m.k, m.seq, (m.q[0], m.q[1])) for a, m in sorted(poses.items())]
        return self.broadcasts

    def sequence_gaps(self, broadcasts: list[Broadcast]) -> tuple[np.ndarray, list[Broadcast]]:
        """Broadcasts that never reached the relay show as gaps in the sender's sequence numbers.
        An agent makes at most one broadcast per tick, so a seq that does not move forward (an old
        or replayed one) or jumps further than the ticks since the sender's last broadcast allow
        (plus ``SEQ_SLACK``) is not relayed (``bad_seq``): one message must not hide a sender's
        real gaps, nor make up billions.  Returns the gaps and the broadcasts to relay."""
        gaps = [0] * self.form.n
        seq_seen, seq_tick = self.seq_seen, self.seq_tick
        kept = []
        for b in broadcasts:
            s = b.sender
            jump = b.seq - seq_seen[s]
            if not 1 <= jump <= b.tick - seq_tick[s] + self.SEQ_SLACK:
                self._reject("bad_seq")
                continue
            gaps[s] = jump - 1
            seq_seen[s], seq_tick[s] = b.seq, b.tick
            kept.append(b)
        return np.array(gaps, dtype=np.int64), kept

    def relay(self, tick: int, broadcasts: list[Broadcast], alive: np.ndarray
              ) -> tuple[np.ndarray, TransmitResult, dict[int, list[Broadcast]]]:
        """The radio: the tick-k broadcasts of live senders reach whoever is in range now, through
        loss and delay.  Returns the senders' sequence gaps, the per-link result and what is due."""
        live = alive.tolist()  # indexed per broadcast: list indexing, not numpy scalars
        uplink_gaps, broadcasts = self.sequence_gaps([b for b in broadcasts if live[b.sender]])
        loss, delay = self.conditions.at(tick)
        for event, index in self.conditions.changes(tick):
            self._status(event, index=index, tick=tick, wall=time.time())
        result = self.channel.transmit(tick, broadcasts, self.q, alive, self.scenario.limits.rho_com, loss, delay)
        return uplink_gaps, result, self.channel.due(tick)

    def rx_messages(self, tick: int, alive: np.ndarray, bodies: np.ndarray, due: dict[int, list[Broadcast]],
                    send: Callable[[int, bytes], None]) -> dict[int, tuple]:
        """One ``rx`` per live agent: its pose, what it senses, what the radio delivered, handed to
        ``send(index, payload)`` as soon as it is built.  Returns, per receiver, the (sender, tick)
        of each broadcast it was given, in rx order - plain tuples of ints, which the garbage
        collector stops tracking: 256 ticks of them are kept for late receipts, and tracked
        objects would make every full collection longer."""
        sensed = self.sensed_obstacles(alive, bodies)
        given: dict[int, tuple] = {}
        q = self.q.tolist()
        encode_rx = wire.encode_rx_rows
        for i in np.flatnonzero(alive).tolist():
            items = due.get(i, ())
            given[i] = tuple([b.link for b in items])
            send(i, encode_rx(i + 1, tick, q[i], sensed[i], [b.packed_row for b in items]))
        return given

    # -- commands --------------------------------------------------------------------------------
    def take_commands(self, cmds: dict, alive: np.ndarray) -> np.ndarray:
        """Take the commands in (zero-order hold for the missing ones, see :meth:`hold_missing`);
        returns who triggered SRM.  Only what the next tick needs: the rest waits for the telemetry."""
        triggered = np.zeros(self.form.n, dtype=bool)
        live = alive.tolist()
        rows = [a - 1 for a in cmds if live[a - 1]]
        if rows:  # one numpy assignment per field for all the commands (per-row assignments cost ~1 us each)
            taken = [cmds[i + 1] for i in rows]
            self.u_hold[rows] = [m.u for m in taken]
            self.srm_active[rows] = [m.srm for m in taken]
            triggered[rows] = [m.trig for m in taken]
            for i, m in zip(rows, taken):
                self.agent_rejects[i] = m.rej
        return triggered

    def confirmations(self, tick: int, cmds: dict, alive: np.ndarray, given: dict) -> tuple[np.ndarray, np.ndarray]:
        """The deliveries the commands confirmed: a command of tick k is the receipt of rx(k), so
        every broadcast that rx carried was delivered, except the rows the agent refused.
        Returns (delivered count, age of the newest) per directed link."""
        live = alive.tolist()
        return link_grids(self.form.n, tick, [(a - 1, given.get(a - 1, ()), m.refused) for a, m in cmds.items() if live[a - 1]])

    def hold_missing(self, cmds: dict, live: set[int]) -> list[int]:
        """Live agents without a command this tick keep their last one (zero-order hold) for up to
        ``clock.hold_limit`` ticks, then stop - a watchdog: a silent agent must not drift.
        Returns the ids that were missing."""
        missing = sorted(live - set(cmds))
        self.missed[[a - 1 for a in cmds]] = 0
        for a in missing:
            self.missed[a - 1] += 1
            if self.missed[a - 1] > self.scenario.clock.hold_limit:
                self.u_hold[a - 1] = 0.0
        return missing

    def take_late_commands(self, late: Sequence[Any]) -> tuple[np.ndarray, np.ndarray]:
        """Commands that arrived after their tick are not applied, but what they confirm was
        delivered (late, not lost) and the broadcast they carried reached the relay (late)."""
        n = self.form.n
        late_delivered = np.zeros((n, n), dtype=np.uint8)
        late_broadcasts = np.zeros(n, dtype=np.int64)
        senders: list[int] = []
        receivers: list[int] = []
        ticks: list[int] = []
        for m in late:
            i = m.id - 1
            receipt(self.history.get(m.k, {}).get(i, ()), m.refused, i, senders, receivers, ticks)
            if m.next is not None:
                late_broadcasts[i] += 1
        if senders:
            np.add.at(late_delivered, (np.array(senders, dtype=np.int64), np.array(receivers, dtype=np.int64)), 1)
        return late_delivered, late_broadcasts

    # -- one tick --------------------------------------------------------------------------------
    def open_tick(self, t0: float | None = None) -> OpenTick | None:
        """Start tick :attr:`tick` with the membership as it is: the leader and the radio.  None
        when there is no leader (:attr:`end_reason` says why): the run ends."""
        alive = self.alive.copy()
        leader = self.leader(alive)
        if leader is None:
            self.end_reason = "leader lost: no live leader and failover is off" if self.ever_alive.any() else "no live agents"
            return None
        live = {i + 1 for i in np.flatnonzero(alive).tolist()}
        uplink_gaps, result, due = self.relay(self.tick, self.broadcasts, alive)
        self.open = OpenTick(self.tick, leader, alive, live, uplink_gaps, result, due, time.monotonic() if t0 is None else t0)
        return self.open

    def send_rx(self, opened: OpenTick, send: Callable[[int, bytes], None]) -> dict[int, tuple]:
        """``rx(k)`` of the open tick to every live agent (``send(index, payload)``)."""
        given = self.rx_messages(opened.tick, opened.alive, np.flatnonzero(self.ever_alive & ~opened.alive), opened.due, send)
        opened.given = given
        self.history[opened.tick] = given
        self.history.pop(opened.tick - KEEP_TICKS, None)
        return given

    def take_telemetry(self) -> bytes | None:
        """The telemetry of the last closed tick, once (None if it was taken)."""
        if self.pending is None:
            return None
        done, self.pending = self.pending, None
        return self.telemetry_of(done)

    def close_tick(self, cmds: dict, late: Sequence[Any] = ()) -> str:
        """The open tick's commands (id -> cmd) and the late commands of earlier ticks are in:
        hold the missing, integrate, relay the next broadcasts.  Returns ``"arrived"``,
        ``"k_max"`` or ``""`` (the run goes on)."""
        opened = self.open
        assert opened is not None and opened.given is not None, "close_tick without an open tick whose rx went out"
        self.open = None
        sc = self.scenario
        lim = sc.limits
        alive, tick, leader = opened.alive, opened.tick, opened.leader
        # from here to the next tick's rx messages the agents wait: only what that needs
        triggered = self.take_commands(cmds, alive)
        late_delivered, late_broadcasts = self.take_late_commands(list(late))
        self.missing = missing = self.hold_missing(cmds, opened.live)
        self.late_cmds += len(missing)
        u = np.where(alive[:, None], self.u_hold, 0.0)
        # the command as physics.step applies it (the same saturate call: the same numbers)
        applied = np.where(alive[:, None], physics.saturate(u, lim.v_max), 0.0)
        self.clipped += int((applied != u).any(axis=1).sum())
        self.pending = TickDone(tick, leader, self.q, u, alive, self.srm_active.copy(), triggered, opened.result, cmds,
                                opened.given, missing, time.monotonic() - opened.t0, opened.uplink_gaps, late_delivered,
                                late_broadcasts, applied)
        # physics.step(q, u, dt, v_max, alive) is q + dt * (saturated u where alive, else 0): exactly
        # `applied`, so the saturation is not computed twice (the same operations, the same numbers)
        self.q = self.q + lim.dt * applied
        # each command carried its agent's broadcast for the next tick
        self.broadcasts = [relayed(a - 1, tick + 1, m.next[0], (m.next[1], m.next[2])) for a, m in sorted(cmds.items())
                           if m.next is not None]
        self.tick = tick + 1
        if geometry.stop_rule(sc, self.form, self.q, alive, leader):
            return "arrived"
        if self.tick >= sc.stop.k_max:
            return "k_max"
        return ""

    def step(self, commands: dict, late: Sequence[Any] = ()) -> tuple[list[tuple[int, bytes]], bytes | None]:
        """Close the open tick with ``commands`` (id -> decoded cmd) - or, before the first tick,
        only open it - and open the next: returns the rx messages of the next tick as (index,
        payload) (none when the run ended: :attr:`end_reason`) and the telemetry frame of the
        closed tick (None before the first).  Membership changes are applied by the caller
        (:meth:`apply_membership`) before the call."""
        if self.open is not None:
            self.end_reason = self.close_tick(commands, late)
        rx: list[tuple[int, bytes]] = []
        if not self.end_reason:
            opened = self.open_tick()
            if opened is not None:
                self.send_rx(opened, lambda i, payload: rx.append((i, payload)))
        return rx, self.take_telemetry()

    # -- telemetry -------------------------------------------------------------------------------
    def telemetry_of(self, done: TickDone) -> bytes:
        """The telemetry of a finished tick: the deliveries its commands confirmed, the heading, the
        payload.  Built while the agents compute the next tick (called once per tick, in order)."""
        delivered, age = self.confirmations(done.tick, done.cmds, done.alive, done.given)
        self.heading = geometry.update_heading(self.heading, done.u)
        return self.telemetry(done.tick, done.leader, done.q, done.u if done.applied is None else done.applied, self.heading,
                              done.alive, done.srm_active, done.triggered, done.result, delivered, age, done.missing, done.tick_s,
                              done.uplink_gaps, done.late_delivered, done.late_broadcasts)

    def final_telemetry(self, late: Sequence[Any]) -> bytes:
        """The last telemetry message: the final poses with zero commands, and what the late
        commands of the last ticks confirmed."""
        n = self.form.n
        late_delivered, late_broadcasts = self.take_late_commands(late)
        final_leader = self.leader(self.alive.copy())
        return self.telemetry(self.tick, final_leader if final_leader is not None else self.form.leader, self.q, np.zeros((n, 2)),
                              self.heading, self.alive.copy(), self.srm_active.copy(), np.zeros(n, dtype=bool), None,
                              np.zeros((n, n), np.uint8), np.full((n, n), -1, np.int32), [], 0.0, np.zeros(n, np.int64),
                              late_delivered, late_broadcasts)

    def telemetry(self, tick: int, leader: int, q: np.ndarray, u: np.ndarray, heading: np.ndarray, alive: np.ndarray,
                  srm_active: np.ndarray, triggered: np.ndarray, result: TransmitResult | None,
                  delivered: np.ndarray, age: np.ndarray, late: list[int], tick_s: float, uplink_gaps: np.ndarray,
                  late_delivered: np.ndarray | None = None, late_broadcasts: np.ndarray | None = None) -> bytes:
        """One tick for the supervisor: poses at tick k, applied commands, and per-link counts as (N, N) byte grids."""
        n = self.form.n
        empty = bytes(n * n)

        def grid(a: np.ndarray | None) -> bytes:
            return empty if a is None else le_bytes(a, "u1")

        grids = {
            "q": le_bytes(q, "<f8"), "u": le_bytes(np.asarray(u), "<f8"),
            "heading": le_bytes(heading, "<f8"), "alive": le_bytes(alive, "u1"),
            "srm": le_bytes(srm_active, "u1"), "trig": le_bytes(triggered, "u1"),
            "in_range": grid(result.in_range if result else None), "sent": grid(result.sent if result else None),
            "dropped": grid(result.dropped if result else None), "delivered": le_bytes(delivered, "u1"),
            "age": le_bytes(age, "<i4"), "uplink_gaps": le_bytes(uplink_gaps, "<i8"),
            "late_delivered": grid(late_delivered),
            "late_broadcasts": bytes(8 * n) if late_broadcasts is None else le_bytes(late_broadcasts, "<i8"),
        }
        return wire.encode_telemetry(tick, n, leader, grids, [int(a) for a in late], tick_s, self._rejected(),
                                     min(sum(sum(r.values()) for r in self.agent_rejects), wire.COUNT_MAX))
