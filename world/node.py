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

The state and the logic of every tick live in :class:`licm_swarm.world.core.WorldCore` (no
transport); this module is its Zenoh shell: the session and its declarations, the callbacks that
collect commands and liveliness (:class:`Inbox`), the clock, the statuses.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import zenoh

from licm_swarm import auth, logs, seal, secure, wire
from licm_swarm.config import ConfigError, Scenario, load_json
from licm_swarm.proc import GcPauses, become_supervised_child, settle_heap
from licm_swarm.world.core import KEEP_TICKS, WorldCore
from licm_swarm.zsession import AccessRefused, Endpoints, closing, open_session

log = logging.getLogger("licm_swarm.world")


@dataclass
class _Round:
    """Messages of one kind expected for one tick."""

    kind: str = ""
    tick: int = -1
    expected: set[int] = field(default_factory=set)
    got: dict[int, object] = field(default_factory=dict)
    closed: bool = False  # the tick loop has taken the answers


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

    KEEP_ROUNDS = KEEP_TICKS  # as long as the world keeps what each rx carried (late receipts)

    def __init__(self, keys: wire.Keys, n: int | None = None, run_auth: auth.Auth | None = None) -> None:
        self.keys = keys
        self.n = n
        self.auth = run_auth  # None only where tests feed samples by hand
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
        self.uplinks: dict[str, tuple[int, str]] = {}  # valid uplink keys seen -> (agent, kind): parsed once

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
        key = str(sample.key_expr)
        parsed = self.uplinks.get(key)
        if parsed is None:
            parsed = self.keys.parse_agent_key(key, self.n)
            if parsed is None or parsed[1] not in ("cmd", "pose"):
                self.reject("bad_key")
                return
            if len(self.uplinks) < 2 * (self.n or 0):  # only the run's own keys: at most two per agent
                self.uplinks[key] = parsed
        agent, kind = parsed
        payload = sample.payload.to_bytes()
        if self.auth is not None and not self.auth.verify(key, payload, sample.attachment):
            self.reject("unauthenticated")  # not from a holder of the run key: it must not win the round
            return
        try:
            if kind == "cmd":  # every tick: the hand-written decoder, equal to the model
                msg = wire.decode_cmd(payload, agent_from_key=agent)
            else:
                msg = wire.decode(payload, wire.PoseMsg, agent_from_key=agent)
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


class TelemetryBatch:
    """The telemetry of several ticks in one message (``wire.telemetry_message``).

    A message costs the world's put, Zenoh's threads on both ends and the supervisor's wake-up -
    at 6 agents more CPU than the tick's telemetry itself, on the cores the agents need.  A tick's
    map waits for at most ``max_ticks`` ticks or ``max_wait_s`` since the last message, whichever
    comes first (the realtime clock waits at most half a period: at its usual rates every tick
    goes out alone); the ticks
    in ``urgent`` (around a process fault, which the supervisor carries out when it sees the
    tick) go out at once.  :meth:`flush` sends what waits (before any status, so the supervisor
    sees the ticks before what follows them).

    Measured (lockstep 6-agent polygon, 2 cores): one message per tick against none at all,
    720 against 850 ticks/s."""

    def __init__(self, put: Callable[[bytes], None], urgent: set[int] | None = None, max_ticks: int = 32,
                 max_wait_s: float = 0.02, max_bytes: int = 256 * 1024) -> None:
        self.put = put
        self.urgent = urgent or set()
        self.max_ticks = min(max_ticks, wire.TELEMETRY_BATCH_MAX)
        self.max_wait_s = max_wait_s
        self.max_bytes = max_bytes
        self.frames: list[bytes] = []
        self.size = 0
        self.last = -float("inf")  # monotonic time of the last message: the first tick goes out at once

    def add(self, tick: int, frame: bytes) -> None:
        self.frames.append(frame)
        self.size += len(frame)
        if (len(self.frames) >= self.max_ticks or self.size >= self.max_bytes or tick in self.urgent
                or time.monotonic() - self.last >= self.max_wait_s):
            self.flush()

    def flush(self) -> None:
        if self.frames:
            frames, self.frames, self.size = self.frames, [], 0
            self.put(wire.telemetry_message(frames))
            self.last = time.monotonic()


def urgent_ticks(faults: list) -> set[int]:
    """Ticks whose telemetry the world sends at once: the supervisor carries out a process fault
    (crash, freeze, a restart, a freeze's end) when it sees its tick, so those ticks must not wait
    in a batch (a few ticks either side: the leader's id, the restart counted from the tick seen)."""
    ticks: set[int] = set()
    for f in faults:
        if f.kind not in ("crash", "freeze"):
            continue
        marks = [f.start] + ([f.end] if f.end is not None else []) + ([f.start + f.restart_after] if f.restart_after else [])
        for t in marks:
            ticks.update(range(max(0, t - 2), t + 4))
    return ticks


class World:
    """One run's world process: :class:`WorldCore` behind Zenoh; :meth:`run` blocks until the run
    ends and returns an exit code."""

    def __init__(self, scenario: Scenario, run_id: str, endpoints: Endpoints, startup_timeout: float = 60.0,
                 key: bytes | None = None) -> None:
        self.scenario = scenario
        self.keys = wire.Keys(run_id)
        # the run key (licm_swarm/auth.py); without one (tests, benchmarks) a key of its own, which no other role holds
        self.auth = auth.Auth(key if key is not None else auth.new_key())
        self.endpoints = endpoints
        self.startup_timeout = startup_timeout
        self.refused = False  # a peer runs another scenario: exit 2
        n = scenario.n
        self.inbox = Inbox(self.keys, n, self.auth)
        self.core = WorldCore(scenario, reject=self.inbox.reject, rejected=lambda: int(sum(self.inbox.rejects.values())),
                              status=self._status)
        self.form = self.core.form
        self.started = threading.Event()
        self.stop_requested = threading.Event()
        self.stop_reason = ""
        self._alive_lock = threading.Lock()
        self.token_up: set[int] = set()  # agents whose liveliness token is up
        self.exited: set[int] = set()  # agents whose process the supervisor said has exited (ctl down)
        self.ctl_seq = 0  # the last ctl down / up taken
        self.membership: list[tuple[float, int, bool, bool]] = []  # (wall time, id, up, was up)
        # the publishers, declared by run() (tests and the benchmark put their own in)
        self.pub_state: list[Any] = []
        self.pub_rx: list[Any] = []
        self.pub_tel: Any = None
        self.pub_status: Any = None
        # realtime: a tick waits at most half a period (at 20-50 Hz every tick goes alone: the live view keeps up)
        clock = scenario.clock
        wait_s = 0.02 if clock.mode == "lockstep" else min(0.02, 0.5 / clock.rate_hz)
        self.telemetry = TelemetryBatch(lambda payload: self.pub_tel.put(payload), urgent_ticks(scenario.faults), max_wait_s=wait_s)

    @property
    def alive(self) -> np.ndarray:
        """Membership from the liveliness tokens (the core's array)."""
        return self.core.alive

    @property
    def ever_alive(self) -> np.ndarray:
        return self.core.ever_alive

    # -- callbacks (tiny) ------------------------------------------------------------------------
    def _on_ctl(self, sample: zenoh.Sample) -> None:
        if not self.auth.sample_ok(sample):  # a stop or start from outside the run changes nothing
            self.inbox.reject("unauthenticated")
            return
        try:
            msg = wire.decode(sample.payload.to_bytes(), wire.CtlMsg)
        except wire.Reject as rej:
            self.inbox.reject(rej.reason)
            return
        if msg.cmd in ("down", "up"):
            if msg.agent is None or msg.agent > self.form.n:
                self.inbox.reject("bad_id")
            elif msg.seq <= self.ctl_seq:
                self.inbox.reject("old_tick")  # a replay of one already taken
            else:
                self.ctl_seq = msg.seq
                self._process(msg.agent, msg.cmd == "up")
        elif msg.cmd == "start":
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
            (self.token_up.add if up else self.token_up.discard)(agent)
            if agent in self.exited:  # the supervisor knows the process is gone: a token cannot bring it back
                return
            self.membership.append(self.core.set_alive(agent, up))
        with self.inbox.cond:
            (self.inbox.dead.discard if up else self.inbox.dead.add)(agent)
            self.inbox.cond.notify_all()

    def _process(self, agent: int, up: bool) -> None:
        """The supervisor's authenticated word on agent ``agent``'s process (``ctl down`` / ``up``):
        an exited process is dead whatever tokens stay under its key; membership then follows its
        token again once it is restarted."""
        with self._alive_lock:
            if up == (agent not in self.exited):
                return
            (self.exited.discard if up else self.exited.add)(agent)
            if (agent not in self.token_up) if up else not self.core.alive[agent - 1]:
                return  # down: it already is; up: its token is not back yet (it comes up with it)
            self.membership.append(self.core.set_alive(agent, up))
        with self.inbox.cond:
            (self.inbox.dead.discard if up else self.inbox.dead.add)(agent)
            self.inbox.cond.notify_all()

    def _apply_membership(self, tick: int) -> None:
        """Turn liveliness changes seen since the last tick into world state and status events."""
        with self._alive_lock:
            changes, self.membership = self.membership, []
        self.core.apply_membership(changes, tick)

    def _hold_for_rejoin(self, tick: int) -> None:
        """Lockstep: at a restart's tick, time stops until the restarted agent's token is back
        (bounded by the start-up timeout); ``waiting`` statuses with ``rejoin`` ask the supervisor
        for the process.  Without this a restart takes longer than the rest of the run."""
        due = self.core.due_rejoins(tick)
        end = time.monotonic() + self.startup_timeout
        while due and not self.stop_requested.is_set() and time.monotonic() < end:
            with self._alive_lock:
                due = [a for a in due if not self.core.alive[a - 1]]
            for a in due:
                self._status("waiting", rejoin=a, tick=tick)
            time.sleep(0.02)
        for a in due:  # not back in time (or the run is stopping): the run goes on without it
            if not self.stop_requested.is_set():
                log.warning("agent %d did not come back within %g s", a, self.startup_timeout)
            self.core.rejoin_at.pop(a, None)

    # -- the run ---------------------------------------------------------------------------------
    def run(self) -> int:
        if not logging.getLogger("licm_swarm").handlers:  # `licm-swarm world` runs this without main()
            logs.configure("world")
        try:
            session = open_session(self.endpoints)
        except zenoh.ZError as exc:
            log.error("cannot open Zenoh session: %s", exc)
            return 2 if isinstance(exc, AccessRefused) else 3  # refused by the router (secure run), or unreachable
        with closing(session, log), contextlib.ExitStack() as declared:  # undeclared in reverse order: the token first
            declare = declared.enter_context
            declare(session.declare_subscriber(self.keys.all_agent_uplinks, self.inbox.offer))
            declare(session.declare_subscriber(self.keys.ctl, self._on_ctl))
            declare(session.liveliness().declare_subscriber(self.keys.alive_agents, self._on_alive, history=True))
            tagged = self._publisher
            self.pub_state = [declare(tagged(session, self.keys.state(i + 1))) for i in range(self.form.n)]
            self.pub_rx = [declare(tagged(session, self.keys.rx(i + 1))) for i in range(self.form.n)]
            self.pub_tel = declare(tagged(session, self.keys.telemetry))
            self.pub_status = declare(tagged(session, self.keys.status))
            self.session = session
            self.seal = seal.ScenarioSeal.of(self.scenario, "world")
            declare(seal.declare(session, self.keys.prefix, self.seal, self.auth))
            # declared last: whoever sees the token also sees the subscribers above
            declare(session.liveliness().declare_token(self.keys.alive_world))
            code = self._run_ticks()
            return 2 if self.refused else code

    def _publisher(self, session: zenoh.Session, key_expr: str) -> auth.Publisher:
        """A publisher whose every message carries the run key's tag."""
        return auth.Publisher(session.declare_publisher(key_expr), self.auth)

    def _status(self, kind: str, **fields: object) -> None:
        self.telemetry.flush()  # the ticks before the event first
        self.pub_status.put(wire.encode_status(kind, **fields))

    def _wait_for_start(self) -> bool:
        """Until the supervisor said start and every agent's token is up (bounded)."""
        deadline = time.monotonic() + self.startup_timeout
        checked: set[int] = set()
        while not (self.started.is_set() and self.core.alive.all() and len(checked) == self.form.n):
            new = [int(i) + 1 for i in np.flatnonzero(self.core.alive) if int(i) + 1 not in checked]
            if new:
                # every agent runs this world's scenario (roles started by hand load their own), checked as it comes up
                checked.update(new)
                attacks: list[str] = []
                problems = seal.check(self.session, self.keys.prefix, self.seal, [f"agent-{i}" for i in new], self.auth,
                                      attacks=attacks)
                for line in attacks:  # someone answered for a role: counted and said, never blamed on the role
                    self.inbox.reject("unauthenticated")
                    log.warning("seal query: %s", line)
                # an agent that went away meanwhile (stopped by another role's refusal) cannot be blamed
                # for not answering: it is waited for again if it comes back
                gone = {f"agent-{i}" for i in new if not self.core.alive[i - 1]}
                checked.difference_update(i for i in new if f"agent-{i}" in gone)
                problems = [p for p in problems if not (p.split(" ", 1)[0] in gone and " did not say " in p)]
                if problems and not self.stop_requested.is_set():
                    more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
                    self._status("error", reason=f"scenario mismatch: {problems[0]}{more}")
                    log.error("refused: %s%s", problems[0], more)
                    self.refused = True
                    time.sleep(seal.LINGER_S)  # the others see this world before it goes: they can name it too
                    return False
                continue
            if self.stop_requested.is_set():
                self._status("done", reason="interrupted", ticks=0)
                return False
            if time.monotonic() > deadline:
                missing = [i + 1 for i in np.flatnonzero(~self.core.alive)]
                self._status("error", reason=f"agents never came up: {missing}")
                log.error("agents %s never came up", missing)
                return False
            self._status("waiting", agents_up=int(self.core.alive.sum()), started=self.started.is_set())
            time.sleep(0.02)
        return True

    def _first_broadcasts(self, until: float) -> None:
        """Tick 0: send every agent its pose, collect the first pose broadcasts."""
        self.inbox.open("pose", 0, {int(i) + 1 for i in np.flatnonzero(self.core.alive)})
        for i, payload in self.core.state_messages():
            self.pub_state[i].put(payload)
        self.core.first_poses(self.inbox.wait(until))

    def _late_commands(self) -> list:
        with self.inbox.cond:
            late, self.inbox.late_cmds = self.inbox.late_cmds, []
        return late

    def _run_ticks(self) -> int:
        if not self._wait_for_start():
            return 1
        settle_heap()  # start-up objects out of the collector's way, before the first tick
        with GcPauses() as pauses:
            return self._tick_loop(pauses)

    def _tick_loop(self, gc_pauses: GcPauses) -> int:
        """The clock around the core's ticks, until the run ends; the garbage collector's pauses go
        into the final status."""
        self._status("running")
        core = self.core
        sc = self.scenario
        lim, clock = sc.limits, sc.clock
        realtime = clock.mode == "realtime"
        period = 1.0 / clock.rate_hz
        deadline_s = clock.deadline_ms / 1000.0
        self._apply_membership(-1)  # the start-up tokens are not membership changes
        core.running = True
        t_start = next_tick = time.monotonic()
        reason, overruns = "", 0
        # where a tick's time goes: relay, send the rx, telemetry, wait for the commands, the rest
        phase_s = [0.0] * 5
        pub_rx = self.pub_rx

        def send(i: int, payload: bytes) -> None:
            pub_rx[i].put(payload)

        self._first_broadcasts(t_start + (0.9 * period if realtime else deadline_s))
        while True:
            if core.rejoin_at and not realtime:
                self._hold_for_rejoin(core.tick)
            t0 = time.monotonic()
            self._apply_membership(core.tick)
            opened = core.open_tick(t0)
            if opened is None:
                reason = core.end_reason
                break
            t1 = time.monotonic()
            self.inbox.open("cmd", opened.tick, opened.live)
            core.send_rx(opened, send)
            t_sent = time.monotonic()
            # the previous tick's telemetry goes out while the agents compute this tick's commands
            telemetry = core.take_telemetry()
            if telemetry is not None:
                self.telemetry.add(opened.tick - 1, telemetry)
            t2 = time.monotonic()
            cmds = self.inbox.wait(t0 + 0.95 * period if realtime else time.monotonic() + deadline_s)
            t3 = time.monotonic()
            arrived_or_k_max = core.close_tick(cmds, self._late_commands())
            reason = "interrupted" if self.stop_requested.is_set() else arrived_or_k_max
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
        telemetry = core.take_telemetry()
        if telemetry is not None:
            self.telemetry.add(core.tick - 1, telemetry)
        self.telemetry.flush()
        # final pose row; commands of the last tick that are still on their way are accounted there
        if core.missing and reason != "interrupted":
            time.sleep(min(0.2, deadline_s))
        self.telemetry.add(core.tick, core.final_telemetry(self._late_commands()))
        self.telemetry.flush()
        tick = core.tick
        wall = time.monotonic() - t_start
        self._status(
            "done", reason=reason, ticks=tick, wall_s=wall, ticks_per_s=tick / wall if wall > 0 else None,
            real_time_factor=(tick * period / wall) if (realtime and wall > 0) else None, overruns=overruns,
            late_cmds=core.late_cmds, world_rejects=dict(self.inbox.rejects),
            late_answers={str(k): v for k, v in self.inbox.late.items()},
            in_flight=core.channel.in_flight().astype("<i8").tobytes(), sim_time=tick * lim.dt,
            phase_ms={name: round(x / max(tick, 1) * 1e3, 4)
                      for name, x in zip(("relay", "send", "telemetry", "wait_cmd", "finish"), phase_s)},
            gc=gc_pauses.summary(), clipped=core.clipped,
            agent_rejects={str(i + 1): dict(r) for i, r in enumerate(core.agent_rejects)},
        )
        # stay until the supervisor has everything and says stop (bounded): our token going away
        # must not race the last telemetry on its way to the supervisor
        if reason != "interrupted":
            self.stop_requested.wait(10.0)
        return 0 if reason in ("arrived", "k_max") or reason.startswith("leader lost") else 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="licm-swarm world", description="The world process of one run.")
    parser.add_argument("--scenario", required=True, type=Path, help="resolved scenario JSON")
    parser.add_argument("--run-id", required=True)
    parser.add_argument("--mode", default="peer")
    parser.add_argument("--connect", action="append", default=[])
    parser.add_argument("--listen", action="append", default=[])
    parser.add_argument("--secure", type=Path, help="credentials directory of a secure run (licm_swarm/secure.py)")
    parser.add_argument("--startup-timeout", type=float, default=60.0)
    parser.add_argument("--key-file", type=Path, help="the run key (licm_swarm/auth.py); a child of up gets it from the launcher")
    args = parser.parse_args(argv)
    logs.configure("world")
    become_supervised_child()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    try:
        scenario = load_json(args.scenario)
        ep = Endpoints(args.mode, tuple(args.connect), tuple(args.listen))
        if args.secure:  # a child of `up --secure`: the run's credentials directory, this role's part of it
            ep = secure.role_endpoints(ep, args.secure, "world", args.run_id, scenario.n)
        world = World(scenario, args.run_id, ep, args.startup_timeout, key=auth.load_key(args.key_file, ep.secure))
    except (ConfigError, ValueError, secure.SecureError, auth.NoKey) as exc:
        log.error("%s", exc)
        return 2
    return world.run()


if __name__ == "__main__":
    sys.exit(main())
