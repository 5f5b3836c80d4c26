"""The agent process: one agent of the formation, deciding from received information only.

It answers the world's message of every tick, ``rx(k)`` (its own pose from localisation, the
obstacles it senses and the pose broadcasts the radio delivered): it updates its neighbour table,
computes its command with the scenario's law in its per-agent form (:mod:`licm_swarm.agent.laws`;
the built-in laws: :func:`licm_swarm.agent.control.one_agent_command`, in plain floats and
bit-identical to the batch path the engine uses) and publishes
``cmd(k)``: the receipt of ``rx(k)`` (the rows it refused, normally none), and its pose broadcast
for tick ``k + 1`` - the pose the command leads to, by the world's own integration function.
Tick 0 starts with ``state(0)``, answered by the first broadcast ``pose(0)``.

A neighbour whose latest pose is older than ``channel.stale_after`` ticks is dropped.  Every
payload is validated; a bad one is counted and ignored.  The work is small (30-50 us of thread
CPU per tick in a running process), so it runs in the subscriber's callback, with no further
hand-off to another Python thread; no numpy on that path (its per-call cost exceeds the arithmetic).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Callable, Mapping

import zenoh

from licm_swarm import auth, logs, seal, secure, wire
from licm_swarm.agent import laws
from licm_swarm.agent.control import LawParams, velocity_estimate
from licm_swarm.config import ConfigError, Scenario, load_json
from licm_swarm.formation import Formation
from licm_swarm.proc import become_supervised_child, settle_heap
from licm_swarm.world import physics
from licm_swarm.zsession import AccessRefused, Endpoints, closing, open_session

log = logging.getLogger("licm_swarm.agent")


AgentInputs = laws.AgentView  # what the law is given (the earlier name of the same thing)

# the exit code of an agent process whose law misbehaved: the supervisor ends the run aborted
LAW_FAILED_EXIT = 4


def _exit_on_law_failure(failure: laws.LawFailure) -> None:
    """The agent process's answer to a law that misbehaved: one line in its log, and out with
    :data:`LAW_FAILED_EXIT` at once (no command is sent for a tick the law could not answer; the
    supervisor sees the exit and ends the run aborted, naming the agent and the law)."""
    log.error("%s", failure)
    for handler in logging.getLogger("licm_swarm").handlers:
        handler.flush()
    os._exit(LAW_FAILED_EXIT)


class AgentBrain:
    """Transport-free agent logic: feed it decoded messages, it returns the messages to send."""

    def __init__(self, scenario: Scenario, agent_id: int) -> None:
        form = Formation.from_scenario(scenario)
        if not 1 <= agent_id <= form.n:
            raise ValueError(f"agent id {agent_id} is not in 1..{form.n}")
        self.id = agent_id
        self.i = agent_id - 1
        self.form = form
        self.params = LawParams.from_scenario(scenario)
        self.stale_after = scenario.channel.stale_after
        self.repair = scenario.agents.repair
        self.neighbours: list[int] = []
        # d_j - d_i per consensus neighbour, as the batch path computes it
        self.offset_diff: dict[int, tuple[float, float]] = {}
        self._set_neighbours(form.neighbours[self.i])
        self.target = tuple(form.target.tolist())
        self.failover = scenario.agents.failover
        self.dead: set[int] = set()  # 0-based ids whose liveliness token went away
        self.table: dict[int, tuple[int, int, tuple[float, float]]] = {}  # sender -> (tick, seq, q)
        # sender -> how many ticks old its newest pose was when it arrived (0 unless the channel delays)
        self.lag: dict[int, int] = {}
        self.hold_delayed = scenario.control.delayed_neighbours == "hold"
        # consensus neighbour -> its received broadcasts (tick, x, y), ascending, within the velocity window
        self.history: dict[int, list[tuple[int, float, float]]] = {}
        self.window = self.params.velocity_window if self.params.feedforward else 0
        control = scenario.control
        self.law_name = control.law
        self.law = laws.build(control.law, control.params, self.params, agent_id)
        self.state = laws.first_state(self.law, self.law_name, [agent_id], False)[0]
        self.on_law_failure: Callable[[laws.LawFailure], None] = _exit_on_law_failure
        self.offset = (float(form.offsets[self.i][0]), float(form.offsets[self.i][1]))
        self.tick = -1
        self.answered = -1  # last tick this agent sent a command for
        self.dt = scenario.limits.dt
        self.k_max = scenario.stop.k_max  # the world never sends a tick at or past it
        self.q: tuple[float, float] = (0.0, 0.0)
        self.obs: list[tuple[float, float]] = []
        self.seq = 0
        self.rejects: Counter[str] = Counter()

    def leader(self) -> int:
        """Who leads, from what this agent learnt over the network: the configured leader while it
        lives; with failover, else the live agent with the highest id (every agent applies the
        same rule to the same liveliness events, so they agree)."""
        if not self.failover or self.form.leader not in self.dead:
            return self.form.leader
        return max(j for j in range(self.form.n) if j not in self.dead or j == self.i)

    def _set_neighbours(self, neighbours: tuple[int, ...]) -> None:
        self.neighbours = [int(j) for j in neighbours]
        self.adjacency = tuple(j + 1 for j in self.neighbours)
        self.offset_diff = {}
        for j in self.neighbours:
            dx, dy = (self.form.offsets[j] - self.form.offsets[self.i]).tolist()
            self.offset_diff[j] = (dx, dy)

    def on_membership(self, agent_id: int, up: bool) -> None:
        j = agent_id - 1
        if 0 <= j < self.form.n and j != self.i:
            (self.dead.discard if up else self.dead.add)(j)
            if not up:
                self.table.pop(j, None)  # its messages stopped: drop it now, not after stale_after
                self.history.pop(j, None)
                self.lag.pop(j, None)
            now = self.form.neighbours_in_effect(self.i, self.dead, self.repair)
            if list(now) != self.neighbours:
                self._set_neighbours(now)

    def on_state(self, msg: wire.StateMsg) -> dict | None:
        """Tick 0 only: remember the first pose and return the first pose broadcast."""
        if msg.k != 0:
            self.rejects["wrong_tick"] += 1  # the world sends state for tick 0 only
            return None
        if msg.k <= self.tick or self.answered >= 0:
            self.rejects["old_tick"] += 1
            return None
        self.tick = msg.k
        self.q = msg.q
        self.seq += 1
        return wire.pose_map(self.id, msg.k, self.seq, msg.q, time.time())

    def on_rx(self, msg: wire.RxMsg | wire.RxView) -> dict | None:
        """One tick: own pose, sensed obstacles and deliveries in; the command out, carrying the
        pose broadcast for the next tick (the pose this command leads to)."""
        if msg.k >= self.k_max:
            self.rejects["wrong_tick"] += 1  # past the run's end: one such message must not silence the agent
            return None
        if msg.k <= self.answered:
            self.rejects["old_tick"] += 1
            return None
        self.tick = self.answered = msg.k
        self.q, self.obs = msg.q, msg.obs
        table = self.table
        refused = []
        me, n, tick = self.i, self.form.n, self.tick  # locals: read once per delivered row
        remember = self.offset_diff if self.window else {}  # consensus neighbours whose history is kept
        lag = self.lag
        for row, (sender, k, seq, x, y) in enumerate(msg.poses):
            j = sender - 1
            if j == me or j >= n or k > tick:
                self.rejects["bad_delivery"] += 1
                refused.append(row)
                continue
            held = table.get(j)
            if held is None or held[0] <= k:
                table[j] = (k, seq, (x, y))
                lag[j] = tick - k
            if j in remember:
                self._remember(j, k, x, y)
        try:
            out = laws.call(self.law, self.law_name, self.inputs(), self.state)
        except laws.LawFailure as failure:
            self.on_law_failure(failure)
            return None
        self.state = out.state
        ux, uy = out.u
        after = physics.step_one(msg.q[0], msg.q[1], ux, uy, self.dt, self.params.v_max)
        self.seq += 1
        return wire.cmd_map(self.id, self.tick, (ux, uy), out.srm_active, out.triggered, refused, dict(self.rejects),
                            (self.seq, after[0], after[1], time.time()))

    def _remember(self, j: int, k: int, x: float, y: float) -> None:
        """Keep neighbour j's broadcast of tick k in its history (ascending, one per tick, only
        what the velocity window can still use)."""
        h = self.history.setdefault(j, [])
        at = len(h)
        while at and h[at - 1][0] > k:
            at -= 1
        if at and h[at - 1][0] == k:
            h[at - 1] = (k, x, y)
        else:
            h.insert(at, (k, x, y))
        newest = h[-1][0]
        while h[0][0] < newest - self.window:
            del h[0]

    def inputs(self) -> laws.AgentView:
        """What this agent knows now, as its law is given it; rows ordered by sender id, as the
        batch path orders them."""
        oldest = self.tick - self.stale_after
        fresh = {j: v for j, v in self.table.items() if v[0] >= oldest}  # sender -> (tick, seq, q)
        heard = sorted(fresh)
        others = [fresh[j][2] for j in heard]
        leads = self.leader() == self.i
        # licm: the leader waits only for the neighbours it hears now (an old pose looks like lag)
        current = leads and self.params.law == "licm"
        nbr, velocities, nbr_ids, nbr_ticks = [], [], [], []
        for j in self.neighbours:
            if j not in fresh:
                continue
            k, _, (x, y) = fresh[j]
            if current and k < self.tick:
                continue
            nbr_ids.append(j + 1)
            nbr_ticks.append(k)
            v = velocity_estimate(self.history[j], self.window, self.dt) if j in self.history else None
            if v is not None and self.hold_delayed and k < self.tick and self.lag.get(j, 0) > 0:
                # a neighbour heard through a delay is taken as heard: neither moved on by its velocity
                # nor copied, so the step stays a convex combination of poses (docs/graphs.md)
                v = None
            if v is not None:  # only with a velocity window (the licm law's feed-forward)
                velocities.append(v)
                if k < self.tick:  # a late or lost broadcast: where the neighbour is now, at its estimated velocity
                    age = self.tick - k
                    x, y = x + (age * self.dt) * v[0], y + (age * self.dt) * v[1]
            nbr.append((x, y) + self.offset_diff[j])
        return laws.AgentView(self.id, self.tick, self.q, leads, self.target, nbr, nbr_ids, nbr_ticks, self.obs, others,
                              [j + 1 for j in heard], velocities, len(self.neighbours), self.offset,
                              self.adjacency)


class AgentNode:
    """The process shell around :class:`AgentBrain`: Zenoh session, token, callbacks, shutdown."""

    def __init__(self, scenario: Scenario, agent_id: int, run_id: str, endpoints: Endpoints, rejoin: bool = False,
                 key: bytes | None = None) -> None:
        self.scenario = scenario
        # the run key (licm_swarm/auth.py); without one (tests, benchmarks) a key of its own, which no other role holds
        self.auth = auth.Auth(key if key is not None else auth.new_key())
        self.brain = AgentBrain(scenario, agent_id)
        self.rejoin = rejoin
        self.keys = wire.Keys(run_id)
        self.endpoints = endpoints
        self.stop = threading.Event()
        self.world_seen = False
        self.state_key = self.keys.state(agent_id)
        self.rx_key = self.keys.rx(agent_id)
        # Zenoh calls back from several threads: one brain at a time (its counters, its neighbour
        # table, the membership that prunes it)
        self.lock = threading.Lock()
        self.token_up: set[int] = set()  # agents whose liveliness token is up
        self.exited: set[int] = set()  # agents whose process the supervisor said has exited (ctl down)
        self.ctl_seq = 0  # the last ctl down / up taken

    def _on_sample(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self._sample(sample)

    def _sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        brain = self.brain
        try:
            if key != self.state_key and key != self.rx_key:
                brain.rejects["bad_key"] += 1
                return
            payload = sample.payload.to_bytes()
            if not self.auth.verify(key, payload, sample.attachment):
                brain.rejects["unauthenticated"] += 1  # not the world's: it must not win the tick's race
                return
            if key == self.state_key:
                reply = brain.on_state(wire.decode(payload, wire.StateMsg, brain.id))
                if reply is not None:
                    self.pub_pose.put(wire.encode_raw(reply))
            else:
                reply = brain.on_rx(wire.decode_rx(payload, brain.id))
                if reply is not None:
                    self.pub_cmd.put(wire.encode_raw(reply))
        except wire.Reject as rej:
            brain.rejects[rej.reason] += 1

    def _on_ctl(self, sample: zenoh.Sample) -> None:
        if not self.auth.sample_ok(sample):  # a stop from outside the run changes nothing
            with self.lock:
                self.brain.rejects["unauthenticated"] += 1
            return
        try:
            msg = wire.decode(sample.payload.to_bytes(), wire.CtlMsg)
        except wire.Reject as rej:
            with self.lock:
                self.brain.rejects[rej.reason] += 1
            return
        if msg.cmd == "stop":
            self.stop.set()
        elif msg.cmd in ("down", "up") and msg.agent is not None:
            # the supervisor's word on a process (it knows an exit from the OS): a token cannot mask it
            with self.lock:
                if msg.seq <= self.ctl_seq:
                    self.brain.rejects["old_tick"] += 1  # a replay of one already taken
                    return
                self.ctl_seq = msg.seq
                if msg.cmd == "down" and msg.agent not in self.exited:
                    self.exited.add(msg.agent)
                    self.brain.on_membership(msg.agent, False)
                elif msg.cmd == "up" and msg.agent in self.exited:
                    self.exited.discard(msg.agent)
                    # (tokens seen since the start only: one already up then is not in token_up, and its new one is yet to come)
                    if msg.agent in self.token_up:
                        self.brain.on_membership(msg.agent, True)

    def _on_agent_alive(self, sample: zenoh.Sample) -> None:
        agent = self.keys.parse_alive_agent(str(sample.key_expr), self.brain.form.n)
        up = sample.kind == zenoh.SampleKind.PUT
        with self.lock:
            if agent is not None:
                (self.token_up.add if up else self.token_up.discard)(agent)
                if agent not in self.exited:
                    self.brain.on_membership(agent, up)
            elif up:  # a token of no agent of this run (0, N + 1, "x", ...): counted when it appears
                self.brain.rejects["bad_key"] += 1

    def _on_world_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self.world_seen = True
        elif self.world_seen:
            self.stop.set()  # the world is gone: nothing left to do

    def run(self) -> int:
        if not logging.getLogger("licm_swarm").handlers:  # `licm-swarm agent` runs this without main()
            logs.configure(f"agent {self.brain.id}")
        try:
            session = open_session(self.endpoints)
        except zenoh.ZError as exc:
            log.error("cannot open Zenoh session: %s", exc)
            return 2 if isinstance(exc, AccessRefused) else 3  # refused by the router (secure run), or unreachable
        if self.rejoin:
            # a restarted agent learns who is still there: everyone is dead until their token is
            # seen (the subscriber's history below). Only ever taking agents off the dead list: a
            # token this new session has not heard of yet must not leave a live leader for dead.
            for a in range(1, self.brain.form.n + 1):
                self.brain.on_membership(a, False)
        with closing(session, log):
            self.pub_pose = auth.Publisher(session.declare_publisher(self.keys.pose(self.brain.id)), self.auth)
            self.pub_cmd = auth.Publisher(session.declare_publisher(self.keys.cmd(self.brain.id)), self.auth)
            subs: list[zenoh.Subscriber[None] | zenoh.Queryable[None] | auth.Publisher] = [self.pub_pose, self.pub_cmd,
                session.declare_subscriber(self.keys.to_agent(self.brain.id), self._on_sample),
                session.declare_subscriber(self.keys.ctl, self._on_ctl),
                session.liveliness().declare_subscriber(self.keys.alive_world, self._on_world_alive, history=True),
                session.liveliness().declare_subscriber(self.keys.alive_agents, self._on_agent_alive, history=self.rejoin),
            ]
            if self.rejoin:
                for reply in session.liveliness().get(self.keys.alive_agents, timeout=2.0):
                    seen = self.keys.parse_alive_agent(str(reply.ok.key_expr), self.brain.form.n) if reply.ok is not None else None
                    if seen is not None:
                        with self.lock:
                            self.token_up.add(seen)
                            self.brain.on_membership(seen, True)
            mine = seal.ScenarioSeal.of(self.scenario, f"agent-{self.brain.id}")
            subs.append(seal.declare(session, self.keys.prefix, mine, self.auth))
            # declared last: whoever sees the token also sees the subscribers above
            settle_heap()
            token = session.liveliness().declare_token(self.keys.alive_agent(self.brain.id))
            refused = False
            try:
                checked = False
                while not self.stop.wait(0.05 if not checked else 0.2):
                    if self.world_seen and not checked:  # the world runs this agent's scenario?
                        checked = True
                        attacks: list[str] = []
                        problems = seal.check(session, self.keys.prefix, mine, ["world"], self.auth, attacks=attacks)
                        for line in attacks:  # someone answered for the world: counted and said, never blamed on it
                            with self.lock:
                                self.brain.rejects["unauthenticated"] += 1
                            log.warning("seal query: %s", line)
                        if problems:
                            log.error("refused: %s", problems[0])
                            refused = True
                            self.stop.wait(seal.LINGER_S)  # the others see this agent before it goes: they can name it too
                            break
            finally:
                token.undeclare()
                for s in subs:
                    s.undeclare()
        return 2 if refused else 0


NICE_ENV = "LICM_AGENT_NICE"
RUNTIME_ENV = "LICM_AGENT_ZENOH_RUNTIME"
SCHED_ENV = "LICM_AGENT_SCHED"
# Zenoh's runtimes (app, acc, tx, rx, net: 6 worker threads by default) handed over to a single
# worker: an agent has one busy link (to the world, or to the router) and one message each way per
# tick, so more threads only add the hand-offs between them, and their wake-ups on a machine with
# fewer cores than processes
SINGLE_WORKER_RUNTIME = "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), acc: (handover: app), net: (handover: app))"


def asked_tuning(env: Mapping[str, str] | None = None) -> dict[str, str]:
    """What :func:`tune_process` will set up in an agent started with ``env`` (pure: ``up``
    records it in ``processes.json``): ``zenoh_runtime`` (``single worker``, ``zenoh`` for Zenoh's
    defaults, ``ZENOH_RUNTIME`` for the environment's own, or the configuration text) and
    ``sched`` (``batch`` or ``normal``)."""
    env = os.environ if env is None else env
    runtime = env.get(RUNTIME_ENV, "").strip()
    if "ZENOH_RUNTIME" in env:
        zenoh_runtime = "ZENOH_RUNTIME"
    else:
        zenoh_runtime = runtime or "single worker"
    sched = env.get(SCHED_ENV, "").strip() or "batch"
    return {"zenoh_runtime": zenoh_runtime, "sched": sched if sched in ("batch", "normal") else "normal"}


def tune_process(env: Mapping[str, str] | None = None) -> dict[str, object]:
    """Set up the agent process for a machine that runs many of them, before its session starts
    any thread (every thread inherits it); returns what was applied.

    - Zenoh's runtime: one worker thread (:data:`SINGLE_WORKER_RUNTIME`) unless ``ZENOH_RUNTIME``
      is already set (the user's own wins) or ``LICM_AGENT_ZENOH_RUNTIME`` says otherwise
      (``zenoh``: Zenoh's defaults; any other text: that runtime configuration).
    - The scheduling policy ``SCHED_BATCH`` (``LICM_AGENT_SCHED=normal`` keeps ``SCHED_OTHER``):
      a woken batch thread does not preempt the running one, so the N agents woken by the world's
      rx messages do not interrupt the world while it still sends them; they run when a core
      frees up, with the same share of the CPU.  Choosing it needs no privilege.
    - ``LICM_AGENT_NICE=K`` (opt-in, :func:`lower_priority`) adds K to the nice value.

    Measured (lockstep polygon on the 2-core development machine, ``up`` with and without it
    alternating, four pairs, medians): 40 -> 48.5 ticks/s at 100 agents (router), 270 -> 318 at 24,
    750 -> 798 at 6; CPU per agent per tick 0.36 -> 0.24-0.30 ms at 100."""
    env = os.environ if env is None else env
    asked = asked_tuning(env)
    applied: dict[str, object] = dict(asked)
    if asked["zenoh_runtime"] == "single worker":
        os.environ["ZENOH_RUNTIME"] = SINGLE_WORKER_RUNTIME  # read by Zenoh when its first runtime starts
    elif asked["zenoh_runtime"] not in ("zenoh", "ZENOH_RUNTIME"):
        os.environ["ZENOH_RUNTIME"] = asked["zenoh_runtime"]
    requested = env.get(SCHED_ENV, "").strip()
    if requested not in ("", "batch", "normal"):
        log.warning("%s=%r ignored: use batch or normal", SCHED_ENV, requested)
    if asked["sched"] == "batch":
        try:
            os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
        except (AttributeError, OSError) as exc:  # not Linux, or a sandbox that refuses it: a little slower
            log.warning("SCHED_BATCH not available: %s", exc)
            applied["sched"] = "normal"
    applied["nice"] = lower_priority(env)
    return applied


def lower_priority(env: Mapping[str, str] | None = None) -> int:
    """Opt-in: with ``LICM_AGENT_NICE=K`` in the environment the agent process adds K to its nice
    value (before its session starts threads, which inherit it); returns the increment applied.

    Measured on the 2-core development machine before :func:`tune_process` chose ``SCHED_BATCH``
    (which settles the same contention without giving up the agents' share): lockstep at N = 24
    with K = 5 against K = 0, back to back, median 222 -> 234 ticks/s (+5 %), within that shared
    machine's noise; agents at a lower priority also yield to any other work on the machine, so it
    is not the default.  Raising one's own nice value needs no privilege."""
    text = (os.environ if env is None else env).get(NICE_ENV, "").strip()
    if not text:
        return 0
    try:
        step = int(text)
        os.nice(step)
    except (ValueError, OSError) as exc:  # not a number, or a negative step without the privilege
        log.warning("%s=%r ignored: %s", NICE_ENV, text, exc)
        return 0
    return step


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="licm-swarm agent", description="One agent process of a run.")
    parser.add_argument("--scenario", required=True, type=Path, help="resolved scenario JSON")
    parser.add_argument("--run-id", required=True)
    parser.add_argument("--id", required=True, type=int, help="1-based agent id")
    parser.add_argument("--mode", default="peer")
    parser.add_argument("--connect", action="append", default=[])
    parser.add_argument("--listen", action="append", default=[])
    parser.add_argument("--secure", type=Path, help="credentials directory of a secure run (licm_swarm/secure.py)")
    parser.add_argument("--rejoin", action="store_true", help="restarted after a crash: learn who is alive first")
    parser.add_argument("--key-file", type=Path, help="the run key (licm_swarm/auth.py); a child of up gets it from the launcher")
    args = parser.parse_args(argv)
    logs.configure(f"agent {args.id}")
    become_supervised_child()
    tuned = tune_process()
    log.debug("process: %s", tuned)
    try:
        scenario = load_json(args.scenario)
        ep = Endpoints(args.mode, tuple(args.connect), tuple(args.listen))
        if args.secure:  # a child of `up --secure`: the run's credentials directory, this role's part of it
            ep = secure.role_endpoints(ep, args.secure, f"agent-{args.id}", args.run_id, scenario.n)
        node = AgentNode(scenario, args.id, args.run_id, ep, args.rejoin, key=auth.load_key(args.key_file, ep.secure))
    except laws.LawFailure as failure:  # the law's constructor or first state raised: the supervisor names the law
        log.error("%s", failure)
        return LAW_FAILED_EXIT
    except (ConfigError, ValueError, secure.SecureError, auth.NoKey) as exc:
        log.error("%s", exc)
        return 2
    for sig in (signal.SIGTERM, signal.SIGINT):
        if signal.getsignal(sig) is not signal.SIG_IGN:
            signal.signal(sig, lambda *_: node.stop.set())
    return node.run()


if __name__ == "__main__":
    sys.exit(main())
