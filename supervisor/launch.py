"""``licm-swarm up`` and ``licm-swarm supervise``: run and record one emulation.

``up`` opens the hub session first (peer mode listening on a free loopback port, or a router
with ``--topology router``), then starts the world and one OS process per agent through the
pre-imported launcher (:mod:`licm_swarm.launcher`: forked from a process that holds no Zenoh
session and no thread, so no child pays the imports).  ``supervise`` launches nothing: it
joins an existing Zenoh network (roles started elsewhere, e.g. containers).  Both wait for
every liveliness token, start the run, record the world's telemetry into the same run directory
as ``sim``, carry out process faults, and stop every child they started at the end, on error and
on Ctrl-C.
"""

from __future__ import annotations

import json
import os
import queue
import secrets
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal

import numpy as np
import zenoh

from licm_swarm import auth, launcher, seal, secure, wire
from licm_swarm.agent.node import LAW_FAILED_EXIT, asked_tuning
from licm_swarm.config import Scenario
from licm_swarm.formation import Formation
from licm_swarm.geometry import formation_errors, norm2
from licm_swarm.launcher import Launcher, LauncherGone
from licm_swarm.outcome import exit_code, summary_line
from licm_swarm.proc import ChildProcess, process_age_s, settle_heap, stop_processes
from licm_swarm.supervisor.faults import ProcessFaults
from licm_swarm.supervisor.figures import verdict
from licm_swarm.supervisor.monitor import Intake, LinkStats, Telemetry, counts_by_reason
from licm_swarm.supervisor.results import RunWriter, default_run_dir
from licm_swarm.supervisor.spill import SPILL_DIR
from licm_swarm.zsession import AccessRefused, Endpoints, free_port, open_session

COMPLETE_REASONS = ("arrived", "k_max")
TOPOLOGIES = ("auto", "peer", "router")
# --topology auto: the peer mesh up to here, the router from this many agents on.  Measured
# (lockstep, polygon, 2 cores, two runs each, ticks/s peer vs router; up -> first tick): N = 24:
# 166-199 vs 173-182, 1.3 vs 0.9 s; N = 48: 86-91 vs 81-84, 3.7 vs 1.5-1.9 s; N = 64: 52-90 vs
# 62-115, 5.8 vs 1.2-1.6 s; N = 100: the mesh (N^2 / 2 connections) aborts in start-up
ROUTER_FROM = 48
# an exited agent's own token goes with its session's link; one still up after this long is someone else's
TOKEN_GRACE_S = 0.3


def choose_topology(topology: str, n: int) -> str:
    """The topology ``up`` runs: ``auto`` picks by the number of agents (:data:`ROUTER_FROM`)."""
    if topology == "auto":
        return "router" if n >= ROUTER_FROM else "peer"
    return topology


def is_complete(reason: str) -> bool:
    """The run ended by its own rules (arrival, k_max, a lost leader without failover)."""
    return reason in COMPLETE_REASONS or reason.startswith("leader lost")


class RunAborted(Exception):
    """The run cannot go on (a child died, startup timed out); the message says why."""


class LawFailed(RunAborted):
    """An agent process's law misbehaved (the agent exited with ``LAW_FAILED_EXIT``, its last log
    line saying how): the run's ``error`` event names the agent and the law."""

    def __init__(self, message: str, agent: int, law: str, tick: int | None) -> None:
        super().__init__(message)
        self.agent, self.law, self.tick = agent, law, tick


class Interrupted(Exception):
    """Ctrl-C or SIGTERM reached the supervisor."""


class NotConnected(Exception):
    """``supervise``: the network or the roles could not be reached; the run never started (exit 3)."""


class ScenarioMismatch(Exception):
    """``supervise``: a role runs another scenario; the run never started (exit 2)."""


@dataclass
class Child:
    name: str
    popen: ChildProcess
    log_path: Path
    agent_id: int | None = None
    expected_exit: bool = False  # killed on purpose by a fault

    @property
    def pid(self) -> int:
        return self.popen.pid


@dataclass
class UpOptions:
    topology: str = "auto"  # peer: gossip mesh; router: the supervisor routes, children are clients; auto: by size
    host: str = "127.0.0.1"
    startup_timeout: float = 60.0
    plots: bool = True
    progress: bool = True
    run_id: str | None = None
    attach: Endpoints | None = None  # supervise: join this network, launch nothing
    force_out: bool = False  # the run directory may hold an earlier run: its files go first
    listen: tuple[str, ...] = ()  # up: outside sessions attach here (besides the children's loopback hub)
    connect: tuple[str, ...] = ()  # up: the hub also connects here (e.g. an outside router)
    wait_for: int = 0  # up: hold the first tick until this many observer tokens (licm/<run>/observer/*) are up
    wait_for_timeout: float = 300.0
    secure: bool = False  # up --secure: TLS, mTLS, user/password; the hub is the router holding the access rules
    secure_dir: Path | None = None  # up --secure: these credentials (default: made fresh in the run directory)
    view: Any = None  # up --view: a licm_swarm.view.live.LiveView, handed every tick's telemetry (never waited for)
    key: bytes | None = field(default=None, repr=False)  # supervise: the run key from its key file (up makes one)


@dataclass
class Watch:
    """What the supervisor's callbacks collect; read by the main loop."""

    inbox: "queue.SimpleQueue[tuple[str, bytes]]" = field(default_factory=queue.SimpleQueue)
    tokens: set[str] = field(default_factory=set)


def stop_children(children: list[Child], session: zenoh.Session | None, keys: wire.Keys, run_auth: auth.Auth,
                  grace: float = 1.0) -> None:
    """Ask politely (ctl stop), then SIGTERM, then SIGKILL; returns when every child is reaped."""
    for c in children:
        if c.popen.poll() is None:
            try:
                c.popen.send_signal(signal.SIGCONT)  # a frozen child cannot hear the rest
            except ProcessLookupError:
                pass
    if session is not None:
        try:
            auth.put(session, run_auth, keys.ctl, wire.encode(wire.CtlMsg(cmd="stop", reason="supervisor stopping")))
        except zenoh.ZError:
            pass
    stop_processes([c.popen for c in children], [(None, grace), (signal.SIGTERM, grace), (signal.SIGKILL, 5.0)])


class Supervisor:
    """One run. :meth:`run` returns the process exit code."""

    def __init__(self, scenario: Scenario, out: Path | None, options: UpOptions, echo: Callable[[str], None] = print) -> None:
        self.scenario = scenario
        self.options = options
        self.echo = echo
        self.run_id = options.run_id or secrets.token_hex(6)
        self.keys = wire.Keys(self.run_id)
        # the run key: made here for the roles up starts (handed over through the launcher's pipe), or supervise's key file
        self.auth = auth.Auth(options.key if options.key is not None else auth.new_key())
        self.run_dir = Path(out) if out is not None else default_run_dir(scenario.name)
        self.form = Formation.from_scenario(scenario)
        self.children: list[Child] = []
        self.agents: dict[int, Child] = {}
        self.watch = Watch()
        self.intake = Intake(self.keys, self.form.n, scenario.stop.k_max, scenario.faults)  # checks and counts what comes in
        self.last_telemetry: Telemetry | None = None
        self._tel_times: tuple[float, float, int, int] | None = None  # (first, last) arrival, (first, last) tick
        self._session: zenoh.Session | None = None
        self._ctl_seq = 0  # ctl down / up sent so far (a receiver takes only newer ones)
        self._exited: dict[int, float] = {}  # agent -> when the OS said its process ended (until a restart)
        self._forged: set[int] = set()  # agents whose exited process still had a token: reported once
        self._bad_tokens: set[str] = set()  # tokens of no role of the run that are up (counted when they appeared)
        self.first_tick_s: float | None = None
        self.command_first_tick_s: float | None = None  # the same, from the start of this process
        self.hub = ""
        self.child_args: list[str] = []
        self.writer: RunWriter | None = None
        self.detections: list[dict[str, Any]] = []
        self.dead: set[int] = set()  # 0-based ids the world reported down (the repair rule's input)
        self.neighbours_now: dict[int, tuple[int, ...]] = {}  # consensus neighbours the repair rule changed
        self.observers: set[str] = set()  # outside sessions' liveliness tokens (--wait-for)
        self.faults = ProcessFaults(scenario.faults, self._signal_agent, self._restart_agent, self._log)
        self.fresh_secure: Path | None = None  # credentials made for this run only (up --secure)
        self.launcher: Launcher | None = None
        # a secure run goes through the hub's router, which holds the access rules
        self.topology = "router" if options.secure else choose_topology(options.topology, self.form.n)

    def _spawn(self, name: str, module: str, args: list[str], log_dir: Path, agent_id: int | None = None) -> Child:
        assert self.launcher is not None  # started by run() for every run that launches its roles
        log_path = log_dir / f"{name}.log"
        try:
            assert self.auth.key is not None
            return Child(name, self.launcher.spawn(name, module, args, log_path, env={auth.ENV_KEY: self.auth.key.hex()}), log_path,
                         agent_id)
        except LauncherGone as exc:
            raise RunAborted(str(exc)) from None

    # -- callbacks (tiny: they only queue) ---------------------------------------------------------
    def _on_sample(self, kind: str) -> Callable[[zenoh.Sample], None]:
        def callback(sample: zenoh.Sample) -> None:
            payload = sample.payload.to_bytes()
            if self.auth.verify(str(sample.key_expr), payload, sample.attachment):
                self.watch.inbox.put((kind, payload))
            else:  # not from a role of the run: counted by the main loop, never recorded
                self.watch.inbox.put(("unauthenticated", b""))

        return callback

    def _on_token(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        up = sample.kind == zenoh.SampleKind.PUT
        now = time.time()
        (self.watch.tokens.add if up else self.watch.tokens.discard)(key)
        self.watch.inbox.put(("token", json.dumps({"key": key, "up": up, "wall": now}).encode()))

    # -- process faults ----------------------------------------------------------------------------
    def _log(self, kind: str, tick: int, **fields: Any) -> None:
        if self.writer is not None:
            self.writer.event(kind, tick, **fields)
        if self.options.view is not None:  # --view: freeze / resume mark agents frozen
            self.options.view.event(kind, tick, fields)

    def _signal_agent(self, agent: int, sig: int) -> bool:
        child = self.agents.get(agent)
        if child is None or child.popen.poll() is not None:
            return False
        if sig == signal.SIGKILL:
            child.expected_exit = True
        child.popen.send_signal(sig)
        if sig == signal.SIGKILL:
            child.popen.wait(timeout=5)
        return True

    def _restart_agent(self, agent: int) -> None:
        old = self.agents[agent]
        args = [*self.child_args, "--id", str(agent), "--rejoin"]
        child = self._spawn(old.name, "licm_swarm.agent.node", args, old.log_path.parent, agent)
        self.children.append(child)
        self.agents[agent] = child
        self._write_processes()
        self._exited.pop(agent, None)
        self._ctl("up", agent)  # membership follows its token again

    def _ctl(self, cmd: Literal["down", "up"], agent: int) -> None:
        if self._session is not None:
            self._ctl_seq += 1
            try:
                auth.put(self._session, self.auth, self.keys.ctl, wire.encode_ctl(cmd, agent=agent, seq=self._ctl_seq))
            except zenoh.ZError:
                pass

    def _os_exits(self) -> None:
        """Agents whose process ended, as the OS says (the launcher reaps them): an ``agent_down``
        by ``os`` and a ``ctl down`` to the world and the agents, whatever liveliness tokens say;
        a token that stays up (or comes up) under the key of an exited agent is a forged one."""
        now = time.monotonic()
        for a, child in self.agents.items():
            if a not in self._exited and child.popen.poll() is not None:
                self._exited[a] = now
                self._detected("agent_down", "os", {"agent": a, "wall": time.time()})
                self._ctl("down", a)
        for a, since in self._exited.items():
            if a not in self._forged and now - since > TOKEN_GRACE_S and self.keys.alive_agent(a) in self.watch.tokens:
                self._forged_token(a)

    def _last_token_check(self) -> None:
        """At the end of the run: a token still up under the key of an agent that exited, once the
        grace its own token needed to go has passed, is a forged one (a short run ends sooner)."""
        end = time.monotonic() + TOKEN_GRACE_S
        while time.monotonic() < end and any(self.keys.alive_agent(a) in self.watch.tokens for a in self._exited if a not in self._forged):
            time.sleep(0.02)
        self._os_exits()
        for a in self._exited:
            if a not in self._forged and self.keys.alive_agent(a) in self.watch.tokens:
                self._forged_token(a)

    def _count_token(self, key: str, up: bool) -> None:
        """A token of no role of the run is ``bad_key``, counted once each time it appears (a
        sample delivered twice, from the history and live, counts once), before or during the run."""
        if not up:
            self._bad_tokens.discard(key)
        elif key not in self._bad_tokens and self.intake.token(key, False) is None and key != self.keys.alive_world:
            self._bad_tokens.add(key)
            self.intake.rejects["bad_key"] += 1

    def _forged_token(self, agent: int) -> None:
        self._forged.add(agent)
        self.intake.rejects["forged_token"] += 1
        self._log("forged_token", self.writer.last_tick or 0 if self.writer is not None else 0, agent=agent, by="supervisor",
                  key=self.keys.alive_agent(agent))

    # -- the run -----------------------------------------------------------------------------------
    def _open_network(self) -> tuple[zenoh.Session, Endpoints]:
        """The supervisor's session, and the endpoints its children use."""
        if self.options.attach is not None:
            self.hub = ",".join(self.options.attach.connect)
            return open_session(self.options.attach), self.options.attach
        host = self.options.host
        if self.options.secure:
            return self._open_secure_network(host)
        self.hub = f"tcp/{host}:{free_port(host)}"
        router = self.topology == "router"
        outside = tuple(_bind_free_port(e) for e in self.options.listen)
        hub_ep = Endpoints(mode="router" if router else "peer", listen=(self.hub, *outside), connect=self.options.connect)
        if outside or self.options.connect or self.options.wait_for:
            where = f"outside sessions attach at {', '.join(outside or (self.hub,))} (Zenoh client mode)"
            if self.options.connect:
                where += f"; the hub connects to {', '.join(self.options.connect)}"
            barrier = (f"; the first tick waits for {self.options.wait_for} liveliness token(s) under {self.keys.prefix}/observer/* "
                       f"(up to {self.options.wait_for_timeout:g} s)" if self.options.wait_for else "")
            _err(f"licm-swarm up: {where}; run id {self.run_id}, keys {self.keys.prefix}/**{barrier}")
        child_ep = Endpoints(mode="client" if router else "peer", connect=(self.hub,), listen=() if router else (f"tcp/{host}:0",))
        return open_session(hub_ep), child_ep

    def _open_secure_network(self, host: str) -> tuple[zenoh.Session, Endpoints]:
        """``up --secure``: the hub is a TLS router with the run's access rules; every child is a
        client with its own certificate and password (licm_swarm/secure.py)."""
        creds = self.options.secure_dir
        if creds is None:  # fresh for this run; its secrets are deleted when the run ends (run: secure.drop_secrets)
            creds = self.run_dir / "secure"
            secure.init(creds, self.run_id, self.form.n, hosts=("localhost", host))
            self.fresh_secure = creds
        router = secure.resolve(creds, secure.ROUTER)
        secure.check_run(router, self.run_id, self.form.n)
        self.hub = f"tls/{host}:{free_port(host)}"  # the router's certificate names the host (and localhost)
        outside = tuple(_bind_free_port(e) for e in self.options.listen)
        if outside:
            barrier = (f"; the first tick waits for {self.options.wait_for} liveliness token(s) under {self.keys.prefix}/observer/*"
                       if self.options.wait_for else "")
            _err(f"licm-swarm up: outside sessions attach at {', '.join(outside)} with the read-only credentials "
                 f"{creds / secure.OBSERVER} (Zenoh client mode, TLS); run id {self.run_id}, keys {self.keys.prefix}/**{barrier}")
        hub_ep = Endpoints(mode="router", listen=(self.hub, *outside), connect=self.options.connect, secure=str(router.directory))
        return open_session(hub_ep), Endpoints(mode="client", connect=(self.hub,), secure=str(creds))

    def _launch(self, child_ep: Endpoints) -> None:
        log_dir = self.run_dir / "logs"
        log_dir.mkdir(exist_ok=True)
        self.child_args = ["--scenario", str(self.run_dir / "scenario.json"), "--run-id", self.run_id, *child_ep.to_args()]
        # the world waits for the start only so long: a --wait-for barrier needs it to wait longer
        hold = ["--startup-timeout", f"{self.options.startup_timeout + self.options.wait_for_timeout:g}"] if self.options.wait_for else []
        self.children.append(self._spawn("world", "licm_swarm.world.node", [*self.child_args, *hold], log_dir))
        for a in range(1, self.form.n + 1):
            child = self._spawn(f"agent-{a}", "licm_swarm.agent.node", [*self.child_args, "--id", str(a)], log_dir, a)
            self.children.append(child)
            self.agents[a] = child
        self._write_processes()

    def _open_writer(self) -> RunWriter:
        """The run directory, created now (for ``supervise`` only once every role is up)."""
        if self.options.force_out:
            from licm_swarm.supervisor.rundir import clear_run_dir

            clear_run_dir(self.run_dir)
        self.writer = RunWriter(self.run_dir, self.scenario, mode=f"up/{self.scenario.clock.mode}")
        return self.writer

    def run(self) -> int:
        n = self.form.n
        attach = self.options.attach is not None
        writer = None if attach else self._open_writer()
        if self.options.view is not None and writer is not None:  # --view: the viewer, started with the run directory
            self.options.view.start(self.run_dir)
        links = LinkStats(n, self.run_dir / SPILL_DIR / "links")
        session = None
        reason = "interrupted"
        status: dict[str, Any] = {}
        # Ctrl-C, kill, and a closed terminal all end the run the same way: children stopped, results written
        stopping_signals = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
        previous = {s: signal.getsignal(s) for s in stopping_signals}

        def interrupt(signum: int, frame: Any) -> None:
            raise Interrupted(signal.Signals(signum).name)

        for s in stopping_signals:
            signal.signal(s, interrupt)
        t_up = time.monotonic()
        try:
            if writer is not None:
                self.launcher = launcher.take()  # prestarted by the command, or now: its imports run while the network opens
            try:
                session, child_ep = self._open_network()
            except secure.SecureError as exc:  # up --secure: credentials that cannot be made or used here
                raise RunAborted(str(exc)) from None
            except AccessRefused as exc:  # a secure run's router refused this supervisor (or is not the run's)
                raise (ScenarioMismatch(str(exc)) if attach else RunAborted(str(exc))) from None
            except zenoh.ZError as exc:
                raise (NotConnected(str(exc)) if attach else RunAborted(f"zenoh: {exc}")) from None
            self._subscriptions = [  # kept referenced for the whole run
                session.declare_subscriber(self.keys.telemetry, self._on_sample("telemetry")),
                session.declare_subscriber(self.keys.status, self._on_sample("status")),
                session.liveliness().declare_subscriber(self.keys.alive_all, self._on_token, history=True),
                session.liveliness().declare_subscriber(f"{self.keys.prefix}/observer/**", self._on_observer, history=True),
            ]
            if writer is not None:
                self._launch(child_ep)
                writer.event("launch", 0, world_pid=self.children[0].pid, agent_pids=[c.pid for c in self.children[1:]], hub=self.hub)
            self._wait_for_tokens()
            if attach:  # roles started elsewhere loaded their own scenario: the same as this one?
                mine = seal.ScenarioSeal.of(self.scenario, "supervisor")
                attacks: list[str] = []
                problems = seal.check(session, self.keys.prefix, mine, ["world", *(f"agent-{i}" for i in range(1, n + 1))], self.auth,
                                      attacks=attacks)
                for line in attacks:  # someone answered for a role: said and counted, never blamed on the role
                    self.intake.rejects["unauthenticated"] += 1
                    _err(f"licm-swarm supervise: seal query: {line}")
                if problems:
                    raise ScenarioMismatch(problems[0] + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""))
            self._wait_for_observers(writer)
            if writer is None:
                writer = self._open_writer()
                self._write_processes()
                self.echo(f"licm-swarm supervise: the world and {n} agents are up; starting the run, recording to {self.run_dir}")
            writer.event("all_up", 0, seconds=round(time.monotonic() - t_up, 3))
            reason, status = self._record(session, writer, links, t_up)
            if self.agents:
                self._last_token_check()
        except Interrupted as exc:
            reason = f"interrupted ({exc})"
            _err(f"licm-swarm: {reason}; stopping {len(self.children)} processes")
        except NotConnected as exc:
            reason = "not connected"
            _err(f"licm-swarm: error: {exc}")
        except ScenarioMismatch as exc:
            reason = "refused"
            _err(f"licm-swarm supervise: refused: {exc}")
        except LawFailed as exc:
            reason = f"aborted: {exc}"
            _err(f"licm-swarm: error: {exc}")
            if writer is not None:
                writer.event("error", exc.tick if exc.tick is not None else writer.last_tick or 0, agent=exc.agent, law=exc.law,
                             reason=str(exc))
        except RunAborted as exc:
            reason = f"aborted: {exc}"
            _err(f"licm-swarm: error: {exc}")
        except zenoh.ZError as exc:
            reason = f"aborted: zenoh: {exc}"
            _err(f"licm-swarm: error: zenoh: {exc}")
        finally:
            # no orphans: whatever happened, every child is stopped before we write the results
            for s in stopping_signals:
                signal.signal(s, signal.SIG_IGN)  # a second signal must not lose the results
            self.faults.resume_all()
            stop_children(self.children, session, self.keys, self.auth)
            if self.launcher is not None:
                self.launcher.close()
            if session is not None:
                session.close()
            if self.fresh_secure is not None:  # no one needs them any more: no private key stays in the run directory
                secure.drop_secrets(self.fresh_secure)
            if self.options.view is not None:  # --view: the rest of the queue logged and run.rrd saved (the CLI stops the viewer)
                self.options.view.drain()
        try:
            if writer is None:  # supervise: the run never started, so there is no run to record
                return 130 if reason.startswith("interrupted") else 2 if reason == "refused" else 3
            return self._finish(writer, links, reason, status)
        finally:
            links.close()  # written by _finish (or never): nothing of it outlives the run
            for s, h in previous.items():
                signal.signal(s, h)

    def _record(self, session: zenoh.Session, writer: RunWriter, links: LinkStats, t_up: float) -> tuple[str, dict]:
        """Start the run and record telemetry until the world says it is done."""
        n = self.form.n
        settle_heap()
        start = wire.encode(wire.CtlMsg(cmd="start"))
        auth.put(session, self.auth, self.keys.ctl, start)
        last_start = time.monotonic()
        clock = self.scenario.clock
        progress = Progress(self.echo, n, self.options.progress,
                            every_ticks=max(1, round(2.0 * clock.rate_hz)) if clock.mode == "realtime" else 100)
        final_tick, reason, status = None, "unknown", {}
        world_gone_at = None
        self._session = session
        up_now = set(self.watch.tokens)  # the tokens up as the run starts (the callbacks keep watch.tokens)
        last_check = time.monotonic()
        try:
            while True:
                if world_gone_at is not None and time.monotonic() - world_gone_at > 2.0:
                    raise RunAborted("the world's liveliness token went away")
                self.faults.poll(writer.last_tick)
                if self.agents:
                    self._os_exits()
                try:
                    kind, payload = self.watch.inbox.get(timeout=0.1)
                except queue.Empty:
                    writer.flush()  # no tick for 0.1 s (a frozen agent, the end): the pending batch goes to disk now
                    self._check_children()
                    if self.last_telemetry is None and time.monotonic() - last_start > 0.5:
                        auth.put(session, self.auth, self.keys.ctl, start)  # a start lost before the world listened
                        last_start = time.monotonic()
                    continue
                if time.monotonic() - last_check > 0.1:  # the queue may never idle while the world goes on without an agent
                    last_check = time.monotonic()
                    self._check_children()
                if kind == "unauthenticated":
                    self.intake.rejects["unauthenticated"] += 1
                elif kind == "telemetry":
                    ticks = self.intake.telemetry_message(payload)  # one or more ticks, in order
                    if ticks and self.first_tick_s is None:
                        self.first_tick_s = time.monotonic() - t_up
                        self.command_first_tick_s = process_age_s()
                    if ticks:
                        now = time.monotonic()
                        first = self._tel_times or (now, now, ticks[0].record.tick, 0)
                        self._tel_times = (first[0], now, first[2], ticks[-1].record.tick)
                    for tel in ticks:
                        writer.record(tel.record)
                        links.add(tel)
                        if self.options.view is not None:  # --view: the telemetry's bytes, logged by the viewer's thread
                            self.options.view.submit_telemetry(tel)
                        self.last_telemetry = tel
                        for a in tel.late:
                            writer.event("late", tel.record.tick, agent=a)
                        progress.update(tel, self.form, links)
                        if self.faults.pending:  # (nothing to do without process faults)
                            # the leader's index from authenticated telemetry: only the world's own frames get here
                            self.faults.on_tick(tel.record.tick, tel.record.leader + 1)
                            self._os_exits()
                    if final_tick is not None and ticks and ticks[-1].record.tick >= final_tick:
                        break
                elif kind == "status":
                    msg = self.intake.status(payload)
                    if msg is None:
                        continue
                    extra = msg.model_extra or {}
                    if msg.kind == "done":
                        status = {**extra, "reason": msg.reason, "ticks": msg.ticks}
                        final_tick, reason = msg.ticks, msg.reason or "unknown"
                        if writer.last_tick is not None and writer.last_tick >= final_tick:
                            break
                    elif msg.kind == "error":
                        raise RunAborted(f"world: {msg.reason}")
                    elif msg.kind in ("agent_down", "agent_up"):
                        self._detected(msg.kind, "world", extra)
                    elif msg.kind in ("fault_start", "fault_end"):
                        writer.event(msg.kind, extra["tick"], **self.intake.fault_fields(msg))
                    elif msg.kind == "waiting" and isinstance(extra.get("rejoin"), int):
                        # lockstep: the world holds the clock at the restart tick until the agent is back
                        held = extra.get("tick")
                        self.faults.restart_now(extra["rejoin"], held if isinstance(held, int) else writer.last_tick or 0)
                elif kind == "token":
                    event = json.loads(payload)
                    self._count_token(event["key"], event["up"])
                    # membership changes only: a token's arrival still queued from the start-up, or a
                    # liveliness sample delivered twice (history and live), is not an agent coming up
                    if (event["key"] in up_now) == event["up"]:
                        continue
                    (up_now.add if event["up"] else up_now.discard)(event["key"])
                    agent = self.keys.parse_alive_agent(event["key"], n)
                    if agent is not None and event["up"] and agent in self._exited and agent not in self._forged:
                        self._forged_token(agent)  # its process is gone (the OS says so): this token is someone else's
                    if agent is not None:
                        self._detected("agent_up" if event["up"] else "agent_down", "supervisor", {"agent": agent, "wall": event["wall"]})
                    elif event["key"] == self.keys.alive_world and not event["up"] and world_gone_at is None:
                        world_gone_at = time.monotonic()  # its last messages may still be queued
                    self._check_children()
            self._check_children()  # an agent whose law failed in the last ticks still ends the run aborted
        except LawFailed as exc:
            self._drain_telemetry(writer, links, exc.tick)
            raise
        finally:
            progress.close()
        return reason, status

    def _drain_telemetry(self, writer: RunWriter, links: LinkStats, until: int | None) -> None:
        """After an agent's law failed: the ticks the world sent before it (still queued, or on
        their way) are recorded too, so the run keeps every tick up to the failure."""
        end = time.monotonic() + 1.0
        while time.monotonic() < end and (until is None or writer.last_tick is None or writer.last_tick < until - 1):
            try:
                kind, payload = self.watch.inbox.get(timeout=0.05)
            except queue.Empty:
                continue
            if kind == "telemetry":
                for tel in self.intake.telemetry_message(payload):
                    writer.record(tel.record)
                    links.add(tel)

    def _detected(self, kind: str, by: str, info: dict) -> None:
        """Log a membership change; for a crash we caused, with the detection latency."""
        agent = info.get("agent")
        if not isinstance(agent, int):
            return
        fields: dict[str, Any] = {"agent": agent, "by": by}
        killed = self.faults.kill_times.get(agent)
        wall = info.get("wall")
        if kind == "agent_down" and killed is not None and isinstance(wall, (int, float)):
            fields["latency_ms"] = round((wall - killed) * 1000.0, 3)
            self.detections.append(fields)
        tick = info.get("tick")
        if not isinstance(tick, int):
            assert self.writer is not None  # detections come in while the run is recorded
            tick = self.writer.last_tick or 0
        self._log(kind, tick, **fields)
        if by == "world":  # the world's word decides membership once (the supervisor's token count says it too)
            self._repairs(agent, kind == "agent_down", tick)

    def _repairs(self, agent: int, down: bool, tick: int) -> None:
        """The agents whose consensus neighbours change with this membership change (the repair rule of
        :meth:`Formation.neighbours_in_effect`, which every agent applies to the same liveliness events)."""
        (self.dead.add if down else self.dead.discard)(agent - 1)
        for i in range(self.form.n):
            if i in self.dead:
                continue
            now = self.form.neighbours_in_effect(i, self.dead, self.scenario.agents.repair)
            if now != self.neighbours_now.get(i, self.form.neighbours[i]):
                self.neighbours_now[i] = now
                self._log("graph_repair", tick, agent=i + 1, neighbours=[j + 1 for j in now],
                          formation=[j + 1 for j in self.form.neighbours[i]])

    def _verdict(self, reason: str, status: dict) -> Callable[[dict[str, Any]], tuple[bool, str, list[dict[str, Any]]]]:
        """The report's verdict, derived from the record and cross-checked with the world's
        authenticated end of run (``status``): a claim the record does not bear out is a
        ``disagreement`` event, and the record's reading is written."""

        def check(derived: dict[str, Any]) -> tuple[bool, str, list[dict[str, Any]]]:
            notes: list[dict[str, Any]] = []
            verdict = reason
            last, k_max = derived.get("ticks", 0), self.scenario.stop.k_max
            if reason == "arrived" and not derived.get("arrived"):
                notes.append({"field": "reason", "world": reason, "record": "not arrived at its last tick", "tick": last})
                verdict = "k_max" if last >= k_max else "unconfirmed: the world said arrived"
            elif reason == "k_max" and last < k_max:
                notes.append({"field": "reason", "world": reason, "record": f"last tick {last} < k_max {k_max}"})
                verdict = "unconfirmed: the world said k_max"
            said = status.get("ticks")
            if isinstance(said, int) and said != last:
                notes.append({"field": "ticks", "world": said, "record": last})
            tel = self.last_telemetry
            if tel is not None:
                for field_, total, seen in (("world_rejects", _count(status.get("world_rejects")), tel.world_rejects),
                                            ("agent_rejects", sum(_count(v) for v in (status.get("agent_rejects") or {}).values())
                                             if isinstance(status.get("agent_rejects"), dict) else 0, tel.agent_rejects)):
                    if status and total < seen:  # counters only grow: the end of run cannot hold fewer than a tick before it
                        notes.append({"field": field_, "world": total, "record": f"{seen} in the telemetry of tick {tel.record.tick}"})
            for note in notes:
                _err(f"licm-swarm: disagreement: {note['field']}: the world said {note['world']!r}, the record {note['record']!r}")
            return is_complete(verdict), verdict, notes

        return check

    def _finish(self, writer: RunWriter, links: LinkStats, reason: str, status: dict) -> int:
        n = self.form.n
        complete = is_complete(reason)
        in_flight = None
        if isinstance(status.get("in_flight"), bytes) and len(status["in_flight"]) == n * n * 8:
            in_flight = np.frombuffer(status["in_flight"], dtype="<i8").reshape(n, n)
        links.write(self.run_dir, in_flight)
        latencies = [d["latency_ms"] for d in self.detections]
        extra = {
            "run_id": self.run_id,
            "clock": self.scenario.clock.mode,
            "topology": "attached" if self.options.attach is not None else self.topology,
            "topology_asked": None if self.options.attach is not None else self.options.topology,
            "processes": {c.name: c.pid for c in self.children},
            "exit_codes": {f"{c.name}/{c.pid}": c.popen.returncode for c in self.children},
            **links.totals(in_flight),
            "links": links.per_link(in_flight),
            "rejected": {
                "supervisor": dict(self.intake.rejects),
                "world": counts_by_reason(status.get("world_rejects")),
                "agents": {str(a): counts_by_reason((status.get("agent_rejects") or {}).get(str(a)))
                           for a in range(1, n + 1)} if isinstance(status.get("agent_rejects"), dict) else {},
            },
            "world": {k: v for k, v in status.items()
                      if k in ("ticks_per_s", "real_time_factor", "overruns", "late_cmds", "wall_s", "late_answers", "phase_ms", "gc",
                               "clipped")},
            # from the supervisor's start of the run's network (its own imports done) to the world's first tick ...
            "up_to_first_tick_s": round(self.first_tick_s, 4) if self.first_tick_s is not None else None,
            # ... and from the start of the command's process (everything a user waits for; 10 ms resolution)
            "command_to_first_tick_s": round(self.command_first_tick_s, 3) if self.command_first_tick_s is not None else None,
            "detections": self.detections,
            "detection_latency_ms_max": max(latencies) if latencies else None,
        }
        if self.options.secure or (self.options.attach is not None and self.options.attach.secure):
            extra["secure"] = True  # (only then: the metrics of a plain run are as they were)
        rate, seen_rate = status.get("ticks_per_s"), self._seen_rate()
        if seen_rate is not None:
            extra["supervisor_ticks_per_s"] = seen_rate  # what the record's arrival times say, beside the world's own figure
            if isinstance(rate, (int, float)) and rate > 3 * seen_rate + 50:
                writer.event("disagreement", writer.last_tick or 0, field="ticks_per_s", world=rate, record=seen_rate)
                world_block: dict[str, Any] = extra["world"]  # type: ignore[assignment]  # the dict built above
                world_block["ticks_per_s"] = seen_rate
        metrics = writer.close(complete, reason, extra, check=self._verdict(reason, status))
        if complete and self.options.plots:
            from licm_swarm.supervisor import plots

            plots.write_all(self.run_dir)
        self.echo(summary_line(metrics) + f"  injected_loss={metrics['injected_loss']}  incidental_loss={metrics['incidental_loss']}")
        if not metrics["arrived"]:
            self.echo(f"not arrived: {verdict(metrics)}")
        self.echo(f"run directory: {self.run_dir}")
        return exit_code(metrics)

    def _seen_rate(self) -> float | None:
        """Ticks per second as the supervisor received them (first to last telemetry), or None for a run too short to say."""
        span = self._tel_times
        if span is None or span[1] - span[0] < 0.05 or span[3] <= span[2]:
            return None
        return round((span[3] - span[2]) / (span[1] - span[0]), 1)

    def _write_processes(self) -> None:
        data = {"supervisor": os.getpid(), "run_id": self.run_id, "hub": self.hub, "topology": self.topology,
                "launcher": self.launcher.popen.pid if self.launcher is not None else None,
                "world": self.children[0].pid if self.children else None,
                "agents": {str(a): c.pid for a, c in self.agents.items()},
                # what the agents it starts set up in their process (agent/node.py tune_process), from its environment
                "agent_process": asked_tuning() if self.children else None}
        (self.run_dir / "processes.json").write_text(json.dumps(data, indent=2) + "\n")

    def _expected_tokens(self) -> set[str]:
        return {self.keys.alive_world} | {self.keys.alive_agent(a) for a in range(1, self.form.n + 1)}

    def _check_children(self) -> None:
        for c in self.children:
            code = c.popen.poll()
            watched = c.name == "world" or (c.agent_id is not None and self.agents.get(c.agent_id) is c)
            if code is not None and not c.expected_exit and watched:
                if c.agent_id is not None and code in (0, 143):
                    continue  # an agent stopped because the run is ending
                tail = c.log_path.read_text(errors="replace").strip().splitlines()[-1:] if c.log_path.exists() else []
                if c.agent_id is not None and code == LAW_FAILED_EXIT:
                    # the agent's last line: "licm-swarm agent I: ERROR: agent I: law 'X' failed at tick K: ..."
                    said = tail[0].split(": ERROR: ", 1)[-1] if tail else f"agent {c.agent_id}: law {self.scenario.control.law!r} failed"
                    tick = said.split(" failed at tick ", 1)[-1].split(":", 1)[0]
                    raise LawFailed(said, c.agent_id, self.scenario.control.law, int(tick) if tick.isdigit() else None)
                raise RunAborted(f"{c.name} (pid {c.pid}) exited with code {code}" + (f": {tail[0]}" if tail else ""))

    def _on_observer(self, sample: zenoh.Sample) -> None:
        (self.observers.add if sample.kind == zenoh.SampleKind.PUT else self.observers.discard)(str(sample.key_expr))

    def _wait_for_observers(self, writer: RunWriter | None) -> None:
        """``--wait-for N``: the start barrier for outside sessions (their liveliness tokens under
        ``licm/<run>/observer/``, declared after their subscribers)."""
        need = self.options.wait_for
        if need <= 0:
            return
        end = time.monotonic() + self.options.wait_for_timeout
        while len(self.observers) < need:
            self._check_children()
            if time.monotonic() > end:
                raise RunAborted(f"--wait-for {need}: {len(self.observers)} outside session(s) attached within "
                                 f"{self.options.wait_for_timeout:g} s (tokens under {self.keys.prefix}/observer/)")
            time.sleep(0.02)
        _err(f"licm-swarm up: {len(self.observers)} outside session(s) attached: {', '.join(sorted(self.observers))}; starting")
        if writer is not None:
            writer.event("observers", 0, keys=sorted(self.observers))

    def _wait_for_tokens(self) -> None:
        expected = self._expected_tokens()
        end = time.monotonic() + self.options.startup_timeout
        while not expected <= self.watch.tokens:
            self._check_children()
            if time.monotonic() > end:
                missing = sorted(expected - self.watch.tokens)
                if self.options.attach is not None:
                    agents = sorted(a for a in map(self.keys.parse_alive_agent, missing) if a is not None)
                    names = (["world"] if self.keys.alive_world in missing else []) + [f"agent {a}" for a in agents]
                    raise NotConnected(f"the roles never came up within {self.options.startup_timeout:g} s: no {', '.join(names)} "
                                       f"on run id {self.run_id!r} (same --run-id and scenario on every role?)")
                raise RunAborted(f"startup timed out after {self.options.startup_timeout:g} s; missing {missing}")
            try:
                kind, payload = self.watch.inbox.get(timeout=0.05)
            except queue.Empty:
                continue
            if kind == "unauthenticated":  # (the rest, before the start, is no tick of the run)
                self.intake.rejects["unauthenticated"] += 1
            elif kind == "token":  # a token of no agent of the run is counted before the start too
                event = json.loads(payload)
                self._count_token(event["key"], event["up"])


class Progress:
    """Live view: tick, agents alive, formation error, leader distance, injected loss, tick rate.

    Every figure is one the final summary agrees with: the tick's own state, and the loss the
    channel model injected so far (a count that only grows; the final ``injected_loss`` is its last
    value).  Incidental loss is not shown: until the end, broadcasts still in flight (delay,
    jitter) look lost, so a running count would tell more than the run will.  On a terminal the
    line is redrawn every 0.2 s; otherwise one line is printed every ``every_ticks`` ticks (100
    under lockstep, about 2 s of the realtime clock), at ticks that are multiples of it.
    """

    WIDTH = 80

    def __init__(self, echo: Callable[[str], None], n: int, enabled: bool, tty: bool | None = None, every_ticks: int = 100) -> None:
        self.echo = echo
        self.enabled = enabled
        self.every = max(1, every_ticks)
        self.tty = enabled and (sys.stdout.isatty() if tty is None else tty)
        self.t0 = self.last = time.monotonic()
        self.last_tick = 0
        self.unshown: tuple[Telemetry, Formation, LinkStats] | None = None
        self.live = None
        if self.tty:
            from rich.live import Live

            self.live = Live(auto_refresh=False, transient=False)
            self.live.start()

    def due(self, tick: int, now: float) -> bool:
        if self.tty:
            return now - self.last >= 0.2
        if tick <= 0:
            return False
        # ticks 100, 200, ... (or the first tick past one, should one be skipped)
        return tick // self.every > self.last_tick // self.every

    @classmethod
    def line(cls, tick: int, alive: int, n: int, err: float, dist: float, injected: int, rate: float) -> str:
        """At most 79 characters, the tick and the tick rate always in it: when the figures do not fit,
        their names are shortened first, then the injected loss, the distance and the error go."""
        rate_part = f"{rate:.0f}/s"
        long = [f"tick {tick}", f"alive {alive}/{n}", f"form. err {err:.3f}", f"to target {dist:.3f}", f"injected loss {injected}"]
        medium = [f"tick {tick}", f"alive {alive}/{n}", f"err {err:.3f}", f"to target {dist:.3f}", f"loss {injected}"]
        short = [f"k {tick}", f"alive {alive}/{n}", f"err {err:.3f}", f"dist {dist:.3f}", f"lost {injected}"]
        for parts in (long, medium, short):
            if len("  ".join([*parts, rate_part])) < cls.WIDTH:
                return "  ".join([*parts, rate_part])
        parts = list(short)
        while len(parts) > 1 and len("  ".join([*parts, rate_part])) >= cls.WIDTH:
            parts.pop()
        return "  ".join([*parts, rate_part])[: cls.WIDTH - 1]

    def update(self, tel: Telemetry, form: Formation, links: LinkStats) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        rec = tel.record
        if not self.due(rec.tick, now):
            self.unshown = (tel, form, links)  # a terminal's line ends on the last tick (see close)
            return
        self.unshown = None
        err = formation_errors(rec.q, form.offsets, rec.leader, rec.alive)
        dist = float(norm2(rec.q[rec.leader] - form.target))
        injected = int(links.dropped.sum())
        rate = rec.tick / (now - self.t0) if now > self.t0 else 0.0
        alive = rec.alive
        finite = err[np.isfinite(err)] if np.size(err) else err
        line = self.line(rec.tick, int(alive.sum()), len(alive), float(finite.max()) if np.size(finite) else float("nan"),
                         dist, injected, rate)
        self.last, self.last_tick = now, rec.tick
        if self.live is not None:
            from rich.text import Text

            self.live.update(Text(line, no_wrap=True, overflow="ellipsis"), refresh=True)
        else:
            self.echo(line)

    def close(self) -> None:
        if self.live is not None:
            if self.unshown is not None:
                self.last = 0.0
                self.update(*self.unshown)
            self.live.stop()


def _bind_free_port(endpoint: str) -> str:
    """``tcp/HOST:0`` -> ``tcp/HOST:<a free port>``, so that the endpoint printed is the one to connect to."""
    proto, _, address = endpoint.partition("/")
    host, _, rest = address.rpartition(":")
    port, sep, tail = rest.partition("?")
    if proto in ("tcp", "udp", "tls") and port == "0" and host:
        return f"{proto}/{host}:{free_port(host.strip('[]'))}" + (sep + tail if sep else "")
    return endpoint


def _count(value: Any) -> int:
    """The total of a reject-count map from the network (0 for anything malformed)."""
    return sum(counts_by_reason(value).values())


def _err(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def run_up(scenario: Scenario, out: Path | None, options: UpOptions) -> int:
    return Supervisor(scenario, out, options).run()
