"""The world process: owns the truth, integrates motion, relays pose broadcasts through the radio.

One message round per tick ``k`` (both clocks):

1. the radio: the pose broadcasts made for tick ``k`` reach every agent within ``rho_com`` of the
   sender at tick ``k`` (true positions), then through loss and delay (``world/channel.py``);
2. publish ``rx(k)`` to every live agent: its true pose, the obstacles it senses and the
   broadcasts due at tick ``k``;
3. collect the agents' ``cmd(k)``; a missing command is held from the previous tick (zero-order
   hold, up to ``clock.hold_limit`` ticks); each command is the receipt of ``rx(k)`` and carries
   the agent's broadcast for tick ``k + 1`` - the pose the command leads to, computed with the
   world's own integration function;
4. integrate ``q[k+1] = q[k] + dt sat(u[k])``; the telemetry of tick ``k`` (poses, commands, the
   receipts per link) is built and published during tick ``k + 1``, while the agents compute.

Tick 0 starts with ``state(0)`` -> ``pose(0)`` for the first broadcasts.  With the ideal channel
this is exactly the paper's synchronous model (and ``licm-swarm sim``): the broadcast made for
tick ``k`` is the agent's pose at tick ``k``, and it is what its neighbours use at tick ``k``.

``lockstep`` waits in step 3 until every live agent has answered or the deadline passed (a frozen
agent costs one deadline per tick: time only advances by answers or deadlines); ``realtime`` runs
at a fixed rate and waits at most to 95 % of the period.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from array import array
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh
from scipy.spatial import cKDTree

from licm_swarm import geometry, wire
from licm_swarm.config import ConfigError, Scenario, load_json
from licm_swarm.formation import Formation
from licm_swarm.proc import GcPauses, become_supervised_child, settle_heap
from licm_swarm.world import physics
from licm_swarm.world.channel import Broadcast, Channel, LinkConditions, TransmitResult
from licm_swarm.zsession import Endpoints, open_session


@dataclass
class _Round:
    """Messages of one kind expected for one tick."""

    kind: str = ""
    tick: int = -1
    expected: set[int] = field(default_factory=set)
    got: dict[int, object] = field(default_factory=dict)
    closed: bool = False  # the tick loop has taken the answers


@dataclass
class _TickDone:
    """A tick whose commands are in: what its telemetry needs, kept until it is built."""

    tick: int
    leader: int
    q: np.ndarray  # poses at the tick
    u: np.ndarray  # applied commands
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


def _receipt(given: tuple, refused: list[int], receiver: int, senders: list, receivers: list, ticks: list) -> None:
    """Append the deliveries an rx carried to ``receiver`` ((sender, sent tick) per row), less the
    rows it refused."""
    skip = set(refused) if refused else ()
    for row, (sender, sent_tick) in enumerate(given):
        if row not in skip:
            senders.append(sender)
            receivers.append(receiver)
            ticks.append(sent_tick)


def _link_grids(n: int, tick: int, senders: list, receivers: list, ticks: list) -> tuple[np.ndarray, np.ndarray]:
    """(N, N) delivered counts (saturating at 255) and the age (``tick`` - sent tick) of the newest
    delivery, -1 where none.  Plain Python into flat buffers: a few hundred entries per tick, where
    numpy's ``ufunc.at`` costs more to set up than the loop."""
    count = bytearray(n * n)
    age = array("i", [-1]) * (n * n)
    for s, r, t in zip(senders, receivers, ticks):
        link = s * n + r
        if count[link] < 255:
            count[link] += 1
        a = tick - t
        if age[link] < 0 or a < age[link]:
            age[link] = a
    return np.frombuffer(count, dtype=np.uint8).reshape(n, n), np.frombuffer(age, dtype=np.intc).reshape(n, n).astype(np.int32, copy=False)


def _le(a: np.ndarray, dtype: str) -> bytes:
    """The bytes of ``a`` as little-endian ``dtype``, without a copy when it already is (bools are
    one byte, 0 or 1: the same bytes as uint8)."""
    want = np.dtype(dtype)
    if a.dtype == want or (a.dtype == np.bool_ and want == np.uint8):
        return a.tobytes()
    return a.astype(want).tobytes()


class Inbox:
    """Thread-safe collection of the agents' answers for the round in progress.

    Zenoh callbacks call :meth:`offer` (tiny: validate, store, maybe notify); the tick loop calls
    :meth:`open` then :meth:`wait`.  Late answers for an earlier tick are counted, not used.

    Every answer is checked against the run, not only the schema: the key's id must be an agent
    of the run (``bad_key``), the tick one the world asked that agent about - the open round
    (``not_expected`` if the agent was not asked), or a closed round of the last ``KEEP_ROUNDS``
    ticks where it was missing (then it is late, once; a second answer is a ``duplicate``);
    anything else is a ``wrong_tick``.  Counters are only touched under the lock (several Zenoh
    threads call in).
    """

    KEEP_ROUNDS = 256  # as long as the world keeps what each rx carried (late receipts)

    def __init__(self, keys: wire.Keys, n: int | None = None) -> None:
        self.keys = keys
        self.n = n
        self.cond = threading.Condition()
        self.round = _Round()
        # closed rounds: (kind, tick) -> (ids that answered in time, ids still missing); a late
        # answer moves its id from the second set to the first
        self.closed: dict[tuple[str, int], tuple[set[int], set[int]]] = {}
        self.rejects: Counter[str] = Counter()
        self.late: Counter[int] = Counter()
        self.dead: set[int] = set()  # ids whose liveliness token is gone: never waited for
        self.late_cmds: list = []  # commands that came after their tick: accounted, not applied
        self.stopping = False  # a stop request ends any wait at once

    def open(self, kind: str, tick: int, expected: set[int]) -> None:
        with self.cond:
            self._close()
            self.round = _Round(kind, tick, set(expected), {})

    def _close(self) -> None:
        """Keep what the round in progress expected and got, for answers that come later (under the lock)."""
        r = self.round
        if r.kind and (r.kind, r.tick) not in self.closed:
            self.closed[(r.kind, r.tick)] = (set(r.got), r.expected - r.got.keys())
            self.closed.pop((r.kind, r.tick - self.KEEP_ROUNDS), None)

    def reject(self, reason: str) -> None:
        with self.cond:
            self.rejects[reason] += 1

    def offer(self, sample: zenoh.Sample) -> None:
        parsed = self.keys.parse_agent_key(str(sample.key_expr), self.n)
        if parsed is None or parsed[1] not in ("cmd", "pose"):
            self.reject("bad_key")
            return
        agent, kind = parsed
        try:
            if kind == "cmd":  # every tick: the hand-written decoder, equal to the model
                msg = wire.decode_cmd(sample.payload.to_bytes(), agent_from_key=agent)
            else:
                msg = wire.decode(sample.payload.to_bytes(), wire.PoseMsg, agent_from_key=agent)
        except wire.Reject as rej:
            self.reject(rej.reason)
            return
        with self.cond:
            r = self.round
            if kind == r.kind and msg.k == r.tick and not r.closed:
                if agent not in r.expected:
                    self.rejects["not_expected"] += 1  # not sent this tick's message: dead, or not up yet
                elif agent in r.got:
                    self.rejects["duplicate"] += 1
                else:
                    r.got[agent] = msg
                    if (r.expected - self.dead) <= r.got.keys():
                        self.cond.notify_all()
                return
            past = self.closed.get((kind, msg.k))
            if past is None:
                self.rejects["wrong_tick"] += 1  # the future, or a tick no round is kept for
            elif agent in past[1]:  # it was missing: late, accounted, not applied
                past[1].discard(agent)
                past[0].add(agent)
                self.late[agent] += 1
                if kind == "cmd" and len(self.late_cmds) < 100_000:
                    self.late_cmds.append(msg)
            elif agent in past[0]:
                self.rejects["duplicate"] += 1
            else:
                self.rejects["not_expected"] += 1

    def wait(self, until: float) -> dict[int, object]:
        """Block until every expected agent answered or the monotonic time ``until``; then the
        round is closed: an answer for it that comes later is late (counted, kept for the
        accounting), never silently dropped."""
        with self.cond:
            while not self.stopping and not (self.round.expected - self.dead) <= self.round.got.keys():
                remaining = until - time.monotonic()
                if remaining <= 0:
                    break
                self.cond.wait(remaining)
            self.round.closed = True
            self._close()
            return dict(self.round.got)


class World:
    """One run's world; :meth:`run` blocks until the run ends and returns an exit code."""

    def __init__(self, scenario: Scenario, run_id: str, endpoints: Endpoints, startup_timeout: float = 60.0) -> None:
        self.scenario = scenario
        self.keys = wire.Keys(run_id)
        self.endpoints = endpoints
        self.startup_timeout = startup_timeout
        self.form = Formation.from_scenario(scenario)
        n = self.form.n
        self.q = self.form.initial.copy()
        self.heading = self.form.initial_heading.copy()
        self.u_hold = np.zeros((n, 2))
        self.alive = np.zeros(n, dtype=bool)  # from liveliness tokens
        self.ever_alive = np.zeros(n, dtype=bool)
        self.missed = np.zeros(n, dtype=np.int64)  # consecutive ticks without a command
        self.srm_active = np.zeros(n, dtype=bool)
        self.seq_seen = np.zeros(n, dtype=np.int64)  # last relayed broadcast seq per sender
        self.channel = Channel(n, scenario.seed)
        self.inbox = Inbox(self.keys, n)
        self.started = threading.Event()
        self.stop_requested = threading.Event()
        self.stop_reason = ""
        self.agent_rejects: list[dict[str, int]] = [{} for _ in range(n)]  # by reason, as each agent's last command said
        self.seq_tick = np.full(n, -1, dtype=np.int64)  # tick of the last relayed broadcast per sender
        self.clipped = 0  # applied commands that differ from the command sent (saturated to v_max, NaN -> 0)
        self._alive_lock = threading.Lock()
        self.membership: list[tuple[float, int, bool, bool]] = []  # (wall time, id, up, was up)
        self.running = False
        # lockstep restarts: crash faults with restart_after not yet seen, and agent id -> the tick it is waited for
        self.restarts = [f for f in scenario.faults if f.kind == "crash" and f.restart_after]
        self.rejoin_at: dict[int, int] = {}

    # -- callbacks (tiny) ------------------------------------------------------------------------
    def _on_ctl(self, sample: zenoh.Sample) -> None:
        try:
            msg = wire.decode(sample.payload.to_bytes(), wire.CtlMsg)
        except wire.Reject as rej:
            self.inbox.reject(rej.reason)
            return
        if msg.cmd == "start":
            self.started.set()
        elif msg.cmd == "stop":
            self.stop_reason = msg.reason or "stopped by supervisor"
            self.stop_requested.set()
            with self.inbox.cond:
                self.inbox.stopping = True
                self.inbox.cond.notify_all()

    def _on_alive(self, sample: zenoh.Sample) -> None:
        agent = self.keys.parse_alive_agent(str(sample.key_expr), self.form.n)
        up = sample.kind == zenoh.SampleKind.PUT
        if agent is None:  # a token of no agent of this run (0, N + 1, "x", ...): counted once, when it appears
            if up:
                self.inbox.reject("bad_key")
            return
        with self._alive_lock:
            i = agent - 1
            was = self.alive[i]
            self.alive[i] = up
            if up:
                self.ever_alive[i] = True
            self.membership.append((time.time(), agent, up, bool(was)))
        with self.inbox.cond:
            (self.inbox.dead.discard if up else self.inbox.dead.add)(agent)
            self.inbox.cond.notify_all()

    def leader(self, alive: np.ndarray) -> int | None:
        """The leader's index: the configured one, or with failover the live agent with the highest id."""
        if alive[self.form.leader] or not self.scenario.agents.failover:
            return self.form.leader if alive[self.form.leader] else None
        live = np.flatnonzero(alive)
        return int(live[-1]) if len(live) else None

    def _apply_membership(self, tick: int) -> None:
        """Turn liveliness changes seen since the last tick into world state and status events."""
        with self._alive_lock:
            changes, self.membership = self.membership, []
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
        clock will wait for it ``restart_after`` ticks later (see :meth:`_hold_for_rejoin`)."""
        was_leader = self.alive.copy()
        was_leader[agent - 1] = True
        for f in self.restarts:
            if f.start <= tick and (f.target == str(agent) or (f.target == "leader" and self.leader(was_leader) == agent - 1)):
                self.restarts.remove(f)
                self.rejoin_at[agent] = tick + f.restart_after
                return

    def _hold_for_rejoin(self, tick: int) -> None:
        """Lockstep: at a restart's tick, time stops until the restarted agent's token is back
        (bounded by the start-up timeout); ``waiting`` statuses with ``rejoin`` ask the supervisor
        for the process.  Without this a restart takes longer than the rest of the run."""
        due = [a for a, t in self.rejoin_at.items() if t <= tick]
        end = time.monotonic() + self.startup_timeout
        while due and not self.stop_requested.is_set() and time.monotonic() < end:
            with self._alive_lock:
                due = [a for a in due if not self.alive[a - 1]]
            for a in due:
                self._status("waiting", rejoin=a, tick=tick)
            time.sleep(0.02)
        for a in due:  # not back in time (or the run is stopping): the run goes on without it
            if not self.stop_requested.is_set():
                print(f"licm-swarm world: agent {a} did not come back within {self.startup_timeout:g} s", file=sys.stderr)
            self.rejoin_at.pop(a, None)

    # -- sensing -------------------------------------------------------------------------------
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
        if len(live) * len(sources) <= 200_000:
            close = geometry.within_range(self.q[live][:, None, :], sources[None, :, :], r)
            rows, cols = np.nonzero(close)
        else:
            tree = cKDTree(sources)
            pairs = cKDTree(self.q[live]).sparse_distance_matrix(tree, r * (1 + 1e-9), output_type="ndarray")
            keep = geometry.within_range(self.q[live][pairs["i"]], sources[pairs["j"]], r)
            order = np.lexsort((pairs["j"][keep], pairs["i"][keep]))
            rows, cols = pairs["i"][keep][order], pairs["j"][keep][order]
        points = sources.tolist()
        for a, j in zip(live[rows].tolist(), cols.tolist()):
            out[a].append(points[j])
        return out

    # -- the run ---------------------------------------------------------------------------------
    def run(self) -> int:
        try:
            session = open_session(self.endpoints)
        except zenoh.ZError as exc:
            print(f"licm-swarm world: cannot open Zenoh session: {exc}", file=sys.stderr)
            return 3
        with session:
            subs = [
                session.declare_subscriber(self.keys.all_agent_uplinks, self.inbox.offer),
                session.declare_subscriber(self.keys.ctl, self._on_ctl),
                session.liveliness().declare_subscriber(self.keys.alive_agents, self._on_alive, history=True),
            ]
            self.pub_state = [session.declare_publisher(self.keys.state(i + 1)) for i in range(self.form.n)]
            self.pub_rx = [session.declare_publisher(self.keys.rx(i + 1)) for i in range(self.form.n)]
            self.pub_tel = session.declare_publisher(self.keys.telemetry)
            self.pub_status = session.declare_publisher(self.keys.status)
            # declared last: whoever sees the token also sees the subscribers above
            token = session.liveliness().declare_token(self.keys.alive_world)
            try:
                code = self._run_ticks()
            finally:
                for s in subs:
                    s.undeclare()
                token.undeclare()
        return code

    def _status(self, kind: str, **fields: object) -> None:
        self.pub_status.put(wire.encode_status(kind, **fields))

    def _wait_for_start(self) -> bool:
        """Until the supervisor said start and every agent's token is up (bounded)."""
        deadline = time.monotonic() + self.startup_timeout
        while not (self.started.is_set() and self.alive.all()):
            if self.stop_requested.is_set():
                self._status("done", reason="interrupted", ticks=0)
                return False
            if time.monotonic() > deadline:
                missing = [i + 1 for i in np.flatnonzero(~self.alive)]
                self._status("error", reason=f"agents never came up: {missing}")
                print(f"licm-swarm world: agents {missing} never came up", file=sys.stderr)
                return False
            self._status("waiting", agents_up=int(self.alive.sum()), started=self.started.is_set())
            time.sleep(0.02)
        return True

    def _first_broadcasts(self, until: float) -> list[Broadcast]:
        """Tick 0: send every agent its pose, collect the first pose broadcasts."""
        alive = self.alive.copy()
        self.inbox.open("pose", 0, {int(i) + 1 for i in np.flatnonzero(alive)})
        for i in np.flatnonzero(alive):
            self.pub_state[i].put(wire.encode_state(int(i) + 1, 0, [float(self.q[i, 0]), float(self.q[i, 1])], []))
        poses = self.inbox.wait(until)
        return [Broadcast(a - 1, m.k, m.seq, m.q) for a, m in sorted(poses.items())]

    SEQ_SLACK = 64  # a sender's seq may run this far ahead of the ticks since its last broadcast

    def _sequence_gaps(self, broadcasts: list[Broadcast]) -> tuple[np.ndarray, list[Broadcast]]:
        """Broadcasts that never reached the relay show as gaps in the sender's sequence numbers.
        An agent makes at most one broadcast per tick, so a seq that does not move forward (an old
        or replayed one) or jumps further than the ticks since the sender's last broadcast allow
        (plus ``SEQ_SLACK``) is not relayed (``bad_seq``): one message must not hide a sender's
        real gaps, nor make up billions.  Returns the gaps and the broadcasts to relay."""
        gaps = np.zeros(self.form.n, dtype=np.int64)
        kept = []
        for b in broadcasts:
            s = b.sender
            jump = b.seq - int(self.seq_seen[s])
            if not 1 <= jump <= b.tick - int(self.seq_tick[s]) + self.SEQ_SLACK:
                self.inbox.reject("bad_seq")
                continue
            gaps[s] = jump - 1
            self.seq_seen[s], self.seq_tick[s] = b.seq, b.tick
            kept.append(b)
        return gaps, kept

    def _relay(self, tick: int, broadcasts: list[Broadcast], alive: np.ndarray, conditions: LinkConditions
               ) -> tuple[np.ndarray, TransmitResult, dict[int, list[Broadcast]]]:
        """The radio: the tick-k broadcasts of live senders reach whoever is in range now, through
        loss and delay.  Returns the senders' sequence gaps, the per-link result and what is due."""
        uplink_gaps, broadcasts = self._sequence_gaps([b for b in broadcasts if alive[b.sender]])
        loss, delay = conditions.at(tick)
        for event, index in conditions.changes(tick):
            self._status(event, index=index, tick=tick, wall=time.time())
        result = self.channel.transmit(tick, broadcasts, self.q, alive, self.scenario.limits.rho_com, loss, delay)
        return uplink_gaps, result, self.channel.due(tick)

    def _send_ticks(self, tick: int, alive: np.ndarray, bodies: np.ndarray, due: dict[int, list[Broadcast]]) -> dict[int, tuple]:
        """One message per live agent: its pose, what it senses, what the radio delivered.
        Returns, per receiver, the (sender, tick) of each broadcast it was given, in rx order -
        plain tuples of ints, which the garbage collector stops tracking: 256 ticks of them are
        kept for late receipts, and tracked objects would make every full collection longer."""
        sensed = self.sensed_obstacles(alive, bodies)
        given: dict[int, tuple] = {}
        rows: dict[int, list] = {}  # id(broadcast) -> its wire row, built once for all its receivers
        q = self.q.tolist()
        for i in np.flatnonzero(alive).tolist():
            items = due.get(i, ())
            poses = []
            for b in items:
                row = rows.get(id(b))
                if row is None:
                    row = rows[id(b)] = b.wire_row
                poses.append(row)
            given[i] = tuple([(b.sender, b.tick) for b in items])
            self.pub_rx[i].put(wire.encode_rx(i + 1, tick, q[i], sensed[i], poses))
        return given

    def _take_commands(self, cmds: dict, alive: np.ndarray) -> np.ndarray:
        """Take the commands in (zero-order hold for the missing ones, see :meth:`_hold_missing`);
        returns who triggered SRM.  Only what the next tick needs: the rest waits for the telemetry."""
        triggered = np.zeros(self.form.n, dtype=bool)
        for a, m in cmds.items():
            i = a - 1
            if not alive[i]:
                continue
            self.u_hold[i] = m.u
            self.srm_active[i] = m.srm
            triggered[i] = m.trig
            self.agent_rejects[i] = m.rej
        return triggered

    def _confirmations(self, tick: int, cmds: dict, alive: np.ndarray, given: dict) -> tuple[np.ndarray, np.ndarray]:
        """The deliveries the commands confirmed: a command of tick k is the receipt of rx(k), so
        every broadcast that rx carried was delivered, except the rows the agent refused.
        Returns (delivered count, age of the newest) per directed link."""
        senders, receivers, ticks = [], [], []
        for a, m in cmds.items():
            i = a - 1
            if alive[i]:
                _receipt(given.get(i, ()), m.refused, i, senders, receivers, ticks)
        return _link_grids(self.form.n, tick, senders, receivers, ticks)

    def _hold_missing(self, cmds: dict, live: set[int]) -> list[int]:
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

    def _take_late_commands(self, history: dict[int, dict]) -> tuple[np.ndarray, np.ndarray]:
        """Commands that arrived after their tick are not applied, but what they confirm was
        delivered (late, not lost) and the broadcast they carried reached the relay (late)."""
        n = self.form.n
        late_delivered = np.zeros((n, n), dtype=np.uint8)
        late_broadcasts = np.zeros(n, dtype=np.int64)
        with self.inbox.cond:
            late, self.inbox.late_cmds = self.inbox.late_cmds, []
        senders, receivers, ticks = [], [], []
        for m in late:
            i = m.id - 1
            _receipt(history.get(m.k, {}).get(i, ()), m.refused, i, senders, receivers, ticks)
            if m.next is not None:
                late_broadcasts[i] += 1
        if senders:
            np.add.at(late_delivered, (np.array(senders, dtype=np.int64), np.array(receivers, dtype=np.int64)), 1)
        return late_delivered, late_broadcasts

    def _run_ticks(self) -> int:
        if not self._wait_for_start():
            return 1
        settle_heap()  # start-up objects out of the collector's way, before the first tick
        with GcPauses() as pauses:
            return self._tick_loop(pauses)

    def _tick_loop(self, gc_pauses: GcPauses) -> int:
        """The ticks, until the run ends; the garbage collector's pauses go into the final status."""
        self._status("running")
        n = self.form.n
        sc = self.scenario
        lim, clock = sc.limits, sc.clock
        realtime = clock.mode == "realtime"
        period = 1.0 / clock.rate_hz
        deadline_s = clock.deadline_ms / 1000.0
        conditions = LinkConditions(n, sc.channel.loss, sc.channel.delay, sc.channel.jitter, sc.faults, sc.seed,
                                    clock.rate_hz if realtime else None)
        self._apply_membership(-1)  # the start-up tokens are not membership changes
        self.running = True
        t_start = next_tick = time.monotonic()
        tick, reason, overruns, late_cmds = 0, "", 0, 0
        missing: list[int] = []
        pending: _TickDone | None = None  # the last tick, whose telemetry is built and sent during the next tick
        # where a tick's time goes: relay, send the rx, telemetry, wait for the commands, the rest
        phase_s = [0.0] * 5
        history: dict[int, dict] = {}  # tick -> what each receiver was given (for late confirmations)
        broadcasts = self._first_broadcasts(t_start + (0.9 * period if realtime else deadline_s))
        while True:
            if self.rejoin_at and not realtime:
                self._hold_for_rejoin(tick)
            t0 = time.monotonic()
            self._apply_membership(tick)
            alive = self.alive.copy()
            leader = self.leader(alive)
            if leader is None:
                reason = "leader lost: no live leader and failover is off" if self.ever_alive.any() else "no live agents"
                break
            live = {i + 1 for i in np.flatnonzero(alive)}
            uplink_gaps, result, due = self._relay(tick, broadcasts, alive, conditions)
            t1 = time.monotonic()
            self.inbox.open("cmd", tick, live)
            given = self._send_ticks(tick, alive, np.flatnonzero(self.ever_alive & ~alive), due)
            history[tick] = given
            history.pop(tick - 256, None)
            t_sent = time.monotonic()
            # the previous tick's telemetry goes out while the agents compute this tick's commands
            if pending is not None:
                self.pub_tel.put(self._telemetry_of(pending))
                pending = None
            t2 = time.monotonic()
            cmds = self.inbox.wait(t0 + 0.95 * period if realtime else time.monotonic() + deadline_s)
            t3 = time.monotonic()
            # from here to the next tick's rx messages the agents wait: only what that needs
            triggered = self._take_commands(cmds, alive)
            late_delivered, late_broadcasts = self._take_late_commands(history)
            missing = self._hold_missing(cmds, live)
            late_cmds += len(missing)
            u = np.where(alive[:, None], self.u_hold, 0.0)
            # the command as physics.step applies it (the same saturate call: the same numbers)
            applied = np.where(alive[:, None], physics.saturate(u, lim.v_max), 0.0)
            self.clipped += int((applied != u).any(axis=1).sum())
            pending = _TickDone(tick, leader, self.q, u, alive, self.srm_active.copy(), triggered, result, cmds, given,
                                missing, time.monotonic() - t0, uplink_gaps, late_delivered, late_broadcasts, applied)
            self.q = physics.step(self.q, u, lim.dt, lim.v_max, alive)
            # each command carried its agent's broadcast for the next tick
            broadcasts = [Broadcast(a - 1, tick + 1, m.next[0], (m.next[1], m.next[2])) for a, m in sorted(cmds.items()) if m.next is not None]
            tick += 1
            if self.stop_requested.is_set():
                reason = "interrupted"
            elif geometry.stop_reached(self.q, self.form, leader, alive, sc.stop.arrival_tolerance, sc.stop.formation_tolerance,
                                     geometry.leader_goal(sc, self.form, self.q, alive, leader)):
                reason = "arrived"
            elif tick >= sc.stop.k_max:
                reason = "k_max"
            t4 = time.monotonic()
            for j, (a, b) in enumerate(((t0, t1), (t1, t_sent), (t_sent, t2), (t2, t3), (t3, t4))):
                phase_s[j] += b - a
            if reason:
                break
            if realtime:
                next_tick += period
                sleep = next_tick - time.monotonic()
                if sleep > 0:
                    time.sleep(sleep)
                else:
                    overruns += 1
        if pending is not None:
            self.pub_tel.put(self._telemetry_of(pending))
        # final pose row; commands of the last tick that are still on their way are accounted there
        if missing and reason != "interrupted":
            time.sleep(min(0.2, deadline_s))
        late_delivered, late_broadcasts = self._take_late_commands(history)
        final_leader = self.leader(self.alive.copy())
        self.pub_tel.put(self._telemetry(tick, final_leader if final_leader is not None else self.form.leader, self.q, np.zeros((n, 2)),
                                         self.heading, self.alive.copy(), self.srm_active.copy(), np.zeros(n, dtype=bool), None, np.zeros((n, n), np.uint8),
                                         np.full((n, n), -1, np.int32), [], 0.0, np.zeros(n, np.int64), late_delivered, late_broadcasts))
        wall = time.monotonic() - t_start
        self._status(
            "done", reason=reason, ticks=tick, wall_s=wall, ticks_per_s=tick / wall if wall > 0 else None,
            real_time_factor=(tick * period / wall) if (realtime and wall > 0) else None, overruns=overruns,
            late_cmds=late_cmds, world_rejects=dict(self.inbox.rejects), late_answers={str(k): v for k, v in self.inbox.late.items()},
            in_flight=self.channel.in_flight().astype("<i8").tobytes(), sim_time=tick * lim.dt,
            phase_ms={name: round(x / max(tick, 1) * 1e3, 4) for name, x in zip(("relay", "send", "telemetry", "wait_cmd", "finish"), phase_s)},
            gc=gc_pauses.summary(), clipped=self.clipped,
            agent_rejects={str(i + 1): dict(r) for i, r in enumerate(self.agent_rejects)},
        )
        # stay until the supervisor has everything and says stop (bounded): our token going away
        # must not race the last telemetry on its way to the supervisor
        if reason != "interrupted":
            self.stop_requested.wait(10.0)
        return 0 if reason in ("arrived", "k_max") or reason.startswith("leader lost") else 1

    def _telemetry_of(self, done: _TickDone) -> bytes:
        """The telemetry of a finished tick: the deliveries its commands confirmed, the heading, the
        payload.  Built while the agents compute the next tick (called once per tick, in order)."""
        delivered, age = self._confirmations(done.tick, done.cmds, done.alive, done.given)
        self.heading = geometry.update_heading(self.heading, done.u)
        return self._telemetry(done.tick, done.leader, done.q, done.u if done.applied is None else done.applied, self.heading, done.alive, done.srm_active, done.triggered,
                               done.result, delivered, age, done.missing, done.tick_s, done.uplink_gaps, done.late_delivered,
                               done.late_broadcasts)

    def _telemetry(self, tick: int, leader: int, q: np.ndarray, u: np.ndarray, heading: np.ndarray, alive: np.ndarray,
                   srm_active: np.ndarray, triggered: np.ndarray, result: TransmitResult | None,
                   delivered: np.ndarray, age: np.ndarray, late: list[int], tick_s: float, uplink_gaps: np.ndarray,
                   late_delivered: np.ndarray | None = None, late_broadcasts: np.ndarray | None = None) -> bytes:
        """One tick for the supervisor: poses at tick k, applied commands, and per-link counts as (N, N) byte grids."""
        n = self.form.n
        empty = bytes(n * n)

        def grid(a: np.ndarray | None) -> bytes:
            return empty if a is None else _le(a, "u1")

        grids = {
            "q": _le(q, "<f8"), "u": _le(np.asarray(u), "<f8"),
            "heading": _le(heading, "<f8"), "alive": _le(alive, "u1"),
            "srm": _le(srm_active, "u1"), "trig": _le(triggered, "u1"),
            "in_range": grid(result.in_range if result else None), "sent": grid(result.sent if result else None),
            "dropped": grid(result.dropped if result else None), "delivered": _le(delivered, "u1"),
            "age": _le(age, "<i4"), "uplink_gaps": _le(uplink_gaps, "<i8"),
            "late_delivered": grid(late_delivered),
            "late_broadcasts": bytes(8 * n) if late_broadcasts is None else _le(late_broadcasts, "<i8"),
        }
        return wire.encode_telemetry(tick, n, leader, grids, [int(a) for a in late], tick_s, int(sum(self.inbox.rejects.values())),
                                     min(sum(sum(r.values()) for r in self.agent_rejects), wire.COUNT_MAX))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="licm-swarm world", description="The world process of one run.")
    parser.add_argument("--scenario", required=True, type=Path, help="resolved scenario JSON")
    parser.add_argument("--run-id", required=True)
    parser.add_argument("--mode", default="peer")
    parser.add_argument("--connect", action="append", default=[])
    parser.add_argument("--listen", action="append", default=[])
    parser.add_argument("--startup-timeout", type=float, default=60.0)
    args = parser.parse_args(argv)
    become_supervised_child()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    try:
        scenario = load_json(args.scenario)
        world = World(scenario, args.run_id, Endpoints(args.mode, tuple(args.connect), tuple(args.listen)), args.startup_timeout)
    except (ConfigError, ValueError) as exc:
        print(f"licm-swarm world: error: {exc}", file=sys.stderr)
        return 2
    return world.run()


if __name__ == "__main__":
    sys.exit(main())
