"""Issue 11: no message from the network breaks a run, and the record says exactly what happened.

During a real ``licm-swarm up`` run (square, 4 agents, far target so it lasts to ``k_max``; agent
1 killed at tick 30 so there is a dead agent to impersonate; a loss window so there are channel
faults to forge events of) a plain Zenoh session joins the mesh and publishes generated messages
on every key of the run's key space, and declares liveliness tokens with odd ids.  The messages
come from hypothesis strategies built from the wire models (``licm_swarm.wire``): valid messages
that are wrong for the run (ids that are no agent, the dead agent's id, future ticks, ticks past
the run, ticks long gone, duplicates of answered ticks, a restarted agent's old sequence
numbers, ``ctl`` messages, statuses of things that did not happen) and near-valid ones (a field
replaced by an odd value, dropped, added; garbage; oversized; another kind's message).

Every message's fate is predicted when it is sent, per receiving process: the client holds no
run key (licm_swarm/auth.py), so every message on one of the run's keys is dropped as
``unauthenticated`` by every process that receives it, before it is decoded - the forgeries of
plausible messages for the tick in progress (on agent 2, the *targeted* agent: commands on its
key, rx messages for it) and ``ctl stop`` included; a message on a key that is no key of
the run is ``bad_key``.  The test then checks that no process died, the run completed, agents 3
and 4 applied exactly the commands they sent, and every process's ``rejected`` counters equal
the predictions by reason, exactly.

``LICM_FUZZ_SOAK=1`` (or ``LICM_FUZZ_MESSAGES=N``) runs a longer variant by hand.
"""

from __future__ import annotations

import functools
import json
import os
import threading
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from licm_swarm import wire
from licm_swarm.supervisor.monitor import _layout
from licm_swarm.world import physics
from licm_swarm.zsession import Endpoints, open_session
from tests.e2e.conftest import read_json, wait_for
from tests.unit.test_wire_fast import ODD, ODD_SCALARS

SOAK = bool(os.environ.get("LICM_FUZZ_SOAK"))
MESSAGES = int(os.environ.get("LICM_FUZZ_MESSAGES") or (200_000 if SOAK else 10_000))
N = 4
DEAD, TARGETED, CLEAN = 1, 2, (3, 4)
KILL_AT = 30
LOSS = (100, 300)  # the run's loss window: fault 0 of the schedule (fault 1 is the crash)
ODD_CHUNKS = ["0", "5", "6", "-1", "007", "x", "1e3", "99999999999", "1.0", "२", "4x", "cmd"]
TICK_FIELDS = {"cmd": "k", "pose": "k", "rx": "k", "state": "k", "telemetry": "k", "done": "ticks",
               "agent_up": "tick", "agent_down": "tick", "fault_start": "tick", "fault_end": "tick"}

# -- strategies from the wire models ------------------------------------------------------------

finite = st.one_of(st.floats(-100.0, 100.0), st.sampled_from([0.0, -0.0, 1e300, -1e300, 5e-324]))
vec2 = st.tuples(finite, finite)
ticks = st.integers(0, 1 << 62)
reasons = st.dictionaries(st.sampled_from(sorted(wire.REJECT_REASONS)), st.integers(0, 1000), max_size=3)


def cmd_models(agent: int):
    return st.builds(wire.CmdMsg, id=st.just(agent), k=ticks, u=vec2, srm=st.booleans(), trig=st.booleans(),
                     refused=st.lists(st.integers(0, 40), max_size=3), rej=reasons,
                     # a restarted agent's old sequence numbers, or none
                     next=st.none() | st.tuples(st.integers(0, 5), finite, finite, finite))


def pose_models(agent: int):
    return st.builds(wire.PoseMsg, id=st.just(agent), k=ticks, seq=st.integers(0, 5), q=vec2, t=finite)


def rx_models(agent: int):
    row = st.tuples(st.integers(1, 6), ticks, st.integers(0, 1 << 40), finite, finite)
    return st.builds(wire.RxMsg, id=st.just(agent), k=ticks, q=vec2, obs=st.lists(vec2, max_size=4), poses=st.lists(row, max_size=4))


def state_models(agent: int):
    return st.builds(wire.StateMsg, id=st.just(agent), k=ticks, q=vec2, obs=st.lists(vec2, max_size=4))


ctl_models = st.builds(wire.CtlMsg, cmd=st.just("start"), reason=st.text(max_size=20))
status_models = st.one_of(
    st.builds(wire.StatusMsg, v=st.just(1), kind=st.sampled_from(["done", "error", "waiting", "running"]), reason=st.text(max_size=10),
              ticks=ticks),
    st.fixed_dictionaries({"v": st.just(1), "kind": st.sampled_from(["agent_up", "agent_down"]),
                           "agent": st.one_of(st.integers(-2, 8), st.text(max_size=2)), "tick": ticks}),
    st.fixed_dictionaries({"v": st.just(1), "kind": st.sampled_from(["fault_start", "fault_end"]),
                           "index": st.one_of(st.integers(-1, 3), st.just("0")), "tick": ticks}),
)


def telemetry_template() -> dict:
    raw = {key: bytes(size) for key, size in _layout(N)}
    return {"v": 1, "kind": "telemetry", "k": 0, "n": N, "leader": N - 1, **raw, "late": [], "tick_s": 0.0,
            "world_rejects": 0, "agent_rejects": 0}


def pack(shot: Shot, data: dict) -> bytes:
    """The payload of a shot: a message map, or for telemetry a message of that one tick (an array)."""
    return msgpack.packb([data] if shot.route == "telemetry" else data, use_bin_type=True)


def as_dict(msg: Any) -> dict:
    return msg.model_dump(mode="python") if hasattr(msg, "model_dump") else dict(msg)


@dataclass
class Shot:
    """One message to publish: where, what (a dict to pack at send time, or raw bytes), and how
    its tick is chosen at send time (relative to the run's tick then)."""

    route: str  # up, up_badkey, down, down_badkey, nobody, ctl, telemetry, status
    key_tail: str
    agent: int | None
    kind: str  # message kind the key carries (cmd, pose, rx, state, ...)
    data: dict | None
    raw: bytes | None
    tick_cat: str  # far_future, far_past, recent_past, zero, now
    tick_off: int
    touched: frozenset[str]  # fields the mutation changed


BOOLEANS, ONE_IN_5, SHORT_TEXT = st.booleans(), st.integers(0, 4), st.text(max_size=3)


@functools.cache
def field_names(names: tuple[str, ...]) -> st.SearchStrategy:
    """One to three of a message's fields."""
    return st.lists(st.sampled_from(names), min_size=1, max_size=3, unique=True)


@st.composite
def mutated(draw, data: dict) -> tuple[dict, frozenset[str]]:
    """A near-valid variant: up to three fields replaced by an odd value or dropped, maybe one added."""
    data = dict(data)
    names = draw(field_names(tuple(sorted(data))))
    for name in names:
        if draw(BOOLEANS):
            data.pop(name)
        else:
            data[name] = draw(ODD)
    if draw(ONE_IN_5) == 0:
        extra = draw(SHORT_TEXT)
        data[extra] = draw(ODD_SCALARS)
        names.append(extra)
    return data, frozenset(names)


# built once: a strategy made inside a draw is validated again at every draw (a third of the
# corpus's generation time)
ROUTES = st.sampled_from(["up"] * 5 + ["down"] * 4 + ["ctl", "telemetry", "status", "up_badkey", "down_badkey", "nobody"])
TICK_CATS = st.sampled_from(["far_future", "far_future", "far_past", "recent_past", "zero"])
AGENT_IDS = st.integers(1, N)
UP_KINDS = st.sampled_from(["cmd", "cmd", "cmd", "pose"])
ODD_CHUNK = st.sampled_from(ODD_CHUNKS)
ODD_UP_KINDS = st.sampled_from(["state", "rx", "Cmd", "cmd2", "x"])
DOWN_AGENTS = st.sampled_from([2, 3, 4])
DOWN_KINDS = st.sampled_from(["rx", "rx", "state"])
ODD_DOWN_KINDS = st.sampled_from(ODD_CHUNKS + ["pose", "cmd"])
NOBODY_KEYS = st.sampled_from(["OTHER/agent/3/cmd", "OTHER/world/rx/3", "OTHER/ctl", "OTHER/telemetry", "world/rx/1",
                               "world/rx/5", "world/state/0", "agent/3/cmd/x", "foo", "alive/agent/3", "world"])
ONE_IN_10, ONE_IN_100, ONE_IN_300 = st.integers(0, 9), st.integers(0, 99), st.integers(0, 299)
VARIANTS = st.sampled_from(["valid"] * 10 + ["near"] * 7 + ["mismatch", "garbage", "other_kind"])
GARBAGE = st.one_of(st.binary(max_size=40), st.builds(lambda v: msgpack.packb(v), ODD))
MESSAGE_KINDS = st.sampled_from(["cmd", "pose", "rx", "state"])
TICK_OFFSETS = st.integers(0, 1 << 20)
MODELS = {"cmd": cmd_models, "pose": pose_models, "rx": rx_models, "state": state_models}


@functools.cache
def model_strategy(kind: str, agent: int) -> st.SearchStrategy:
    return MODELS[kind](agent)


@functools.cache
def other_ids(agent: int) -> st.SearchStrategy:
    """Ids a message of ``agent`` can be mislabelled with: another agent, one past the run, the largest."""
    return st.sampled_from([a for a in range(1, N + 1) if a != agent] + [N + 1, wire.MAX_AGENTS])


@st.composite
def shots(draw, clock: str) -> Shot:
    route = draw(ROUTES)
    tick_cat = draw(TICK_CATS)
    agent, kind, tail = None, route, route
    if route in ("up", "up_badkey"):
        agent = draw(AGENT_IDS)
        kind = draw(UP_KINDS)
        tail = f"agent/{agent}/{kind}"
        if route == "up_badkey":
            tail = draw(st.sampled_from([f"agent/{draw(ODD_CHUNK)}/{kind}", f"agent/{agent}/{draw(ODD_UP_KINDS)}"]))
    elif route in ("down", "down_badkey"):
        agent = draw(DOWN_AGENTS)
        kind = draw(DOWN_KINDS)
        tail = f"world/{kind}/{agent}" if route == "down" else f"world/{draw(ODD_DOWN_KINDS)}/{agent}"
    elif route == "nobody":  # another run, a dead agent's downlink, ids of no agent, keys nobody listens to
        tail = draw(NOBODY_KEYS)
        kind = "cmd"
    if route == "up" and agent == TARGETED and draw(ONE_IN_10) == 0:
        tick_cat = "now"  # a plausible forgery: its fate is the race with the real message
    if route == "down" and agent == TARGETED and draw(ONE_IN_100) == 0:
        # a plausible rx one or two ticks ahead: the agent answers it and takes the real ones up to
        # it as old - under lockstep each costs the world a deadline (clock.deadline_ms)
        tick_cat = "next"
    if route == "ctl":
        data = as_dict(draw(ctl_models))
    elif route == "telemetry":
        data = telemetry_template()
    elif route == "status":
        data = draw(status_models)
        data = as_dict(data) if not isinstance(data, dict) else data
        kind = data["kind"]
    else:
        data = as_dict(draw(model_strategy(kind, agent if agent else 1)))
    touched: frozenset[str] = frozenset()
    raw = None
    # (hypothesis favours the ends of a range: the oversized one is a value in the middle of it)
    variant = "oversized" if draw(ONE_IN_300) == 137 else draw(VARIANTS)
    if variant == "near":
        data, touched = draw(mutated(data))
    elif variant == "mismatch" and "id" in data:
        data["id"] = draw(other_ids(data["id"]))
        touched = frozenset({"id"})
    elif variant == "garbage":
        raw = draw(GARBAGE)
    elif variant == "other_kind":
        other = draw(MESSAGE_KINDS)
        data = as_dict(draw(model_strategy(other, agent or 1)))
        touched = frozenset({"kind"})
    elif variant == "oversized":
        raw = b"\x00" * (wire.MAX_PAYLOAD + 1)
    return Shot(route, tail, agent, kind, data, raw, tick_cat, draw(TICK_OFFSETS), touched)


def generate(clock: str, count: int) -> list[Shot]:
    out: list[Shot] = []
    batch = 50

    @settings(max_examples=max(1, count // batch), database=None, deadline=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck), derandomize=not SOAK)
    @given(st.lists(shots(clock), min_size=batch, max_size=batch))
    def collect(drawn: list[Shot]) -> None:
        out.extend(drawn)

    collect()
    return out[:count] if len(out) >= count else out


# -- fates -----------------------------------------------------------------------------------------

@dataclass
class RunView:
    """What the test knows of the run while it floods (updated from the telemetry)."""

    k_max: int
    clock: str
    tick: int = -1
    dead_since: int | None = None  # first tick whose telemetry shows agent 1 dead
    done: bool = False


def fate(shot: Shot, payload: bytes, view: RunView) -> dict[str, str | None]:
    """Per receiving process: the reason it rejects the payload, or None.  A message of this
    client carries no tag of the run key (licm_swarm/auth.py): every receiver drops it as
    ``unauthenticated`` before decoding it, whatever it holds - a forgery for the tick in
    progress has no race left to win, so every fate is exact."""
    live = [f"agent{a}" for a in (2, 3, 4)]
    if shot.route == "nobody":
        return {}
    if shot.route == "up_badkey":
        return {"world": "bad_key"}
    if shot.route == "down_badkey":
        return {f"agent{shot.agent}": "bad_key"}
    if shot.route == "ctl":
        return {p: "unauthenticated" for p in ["world", *live]}
    if shot.route == "up":
        return {"world": "unauthenticated"}
    if shot.route == "down":
        return {f"agent{shot.agent}": "unauthenticated"}
    if shot.route in ("telemetry", "status"):
        return {"supervisor": "unauthenticated"}
    raise AssertionError(shot.route)


def aim(shot: Shot, view: RunView) -> dict | None:
    """The message dict with its tick chosen for the run's tick now (None: raw bytes)."""
    if shot.raw is not None:
        return None
    data = dict(shot.data)
    field_name = TICK_FIELDS.get(data.get("kind")) if isinstance(data.get("kind"), str) else None
    if field_name and field_name not in shot.touched and field_name in data:
        t, K = view.tick, view.k_max
        data[field_name] = {
            "far_future": K + 1 + shot.tick_off,
            "far_past": max(0, t - 300 - shot.tick_off % 1000) if t > 400 else K + 1 + shot.tick_off,
            "recent_past": t - 10 - shot.tick_off % 90,
            "zero": 0,
            "now": t - 2 + shot.tick_off % 30,
            "next": t + 1 + shot.tick_off % 2,
        }[shot.tick_cat]
    return data


# -- the run -----------------------------------------------------------------------------------------

def fuzz_run(start, tmp_path, clock: str, shots_: list[Shot]) -> None:
    run_id = f"fuzz-{clock}"
    out = tmp_path / clock
    k_max = {"lockstep": 3000, "realtime": 650}[clock]
    flood_ticks = {"lockstep": (60, 2000), "realtime": (60, 450)}[clock]
    if SOAK:
        k_max, flood_ticks = k_max * 10, (flood_ticks[0], flood_ticks[1] * 10)
    args = ["up", "--shape", "square", "--clock", clock, "--run-id", run_id, "--out", str(out), "--quiet", "--no-plots",
            "--set", f"stop.k_max={k_max}", "--set", "environment.target=[400.0, 400.0]",
            "--kill", f"{DEAD}@{KILL_AT}", "--loss", f"0.05@{LOSS[0]}:{LOSS[1]}", "--set", "clock.deadline_ms=200"]
    if clock == "realtime":
        args += ["--rate", "100"]
    proc = start(args)
    procs = wait_for(lambda: read_json(out / "processes.json"), timeout=30)
    assert procs, "processes.json never appeared"
    view = RunView(k_max, clock)
    sent_cmds: dict[int, dict[int, tuple[float, float]]] = {a: {} for a in range(1, N + 1)}
    forged: set[int] = set()
    lock = threading.Lock()
    prefix = f"licm/{run_id}"

    def on_tel(sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        with lock:
            if hash(payload) in forged:  # our own messages come back to our subscribers
                return
        try:
            frames = wire.unpack(payload)
        except wire.Reject:
            return
        for data in frames if isinstance(frames, list) else []:  # the ticks of one telemetry message
            if isinstance(data, dict) and data.get("n") == N and type(data.get("k")) is int and isinstance(data.get("alive"), bytes):
                if data["k"] <= k_max and len(data["alive"]) == N and data["k"] > view.tick:
                    view.tick = data["k"]
                    if view.dead_since is None and data["alive"][DEAD - 1] == 0:
                        view.dead_since = data["k"]

    def on_status(sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        with lock:
            if hash(payload) in forged:
                return
        try:
            data = wire.unpack(payload)
        except wire.Reject:
            return
        if isinstance(data, dict) and data.get("kind") == "done":
            view.done = True

    def on_cmd(sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        with lock:
            if hash(payload) in forged:
                return
        parsed = wire.Keys(run_id).parse_agent_key(str(sample.key_expr), N)
        if parsed is None or parsed[1] != "cmd":
            return
        try:
            msg = wire.decode_cmd(payload, parsed[0])
        except wire.Reject:
            return
        sent_cmds[parsed[0]].setdefault(msg.k, msg.u)

    expected: dict[str, Counter] = {p: Counter() for p in ["world", "supervisor", *[f"agent{a}" for a in range(1, N + 1)]]}
    sent = 0
    tokens = []
    token_keys = [f"{prefix}/alive/agent/{c}" for c in ODD_CHUNKS if c not in ("cmd",)] + [
        f"{prefix}/alive/agent/3/x", f"{prefix}/alive/other", f"{prefix}/alive/worldx", f"{prefix}/alive/world", f"{prefix}/alive/agent/3"]
    with open_session(Endpoints(mode="peer", connect=(procs["hub"],), listen=("tcp/127.0.0.1:0",))) as foreign:
        subs = [foreign.declare_subscriber(f"{prefix}/telemetry", on_tel), foreign.declare_subscriber(f"{prefix}/status", on_status),
                foreign.declare_subscriber(f"{prefix}/agent/*/cmd", on_cmd)]
        assert wait_for(lambda: view.tick >= flood_ticks[0] and view.dead_since is not None, timeout=60), \
            f"the run never reached tick {flood_ticks[0]} with agent {DEAD} dead (tick {view.tick})"
        t0, t1 = view.tick, flood_ticks[1]
        every_token = max(1, len(shots_) // len(token_keys))
        flood_deadline = time.monotonic() + (1200 if SOAK else 120)
        while sent < len(shots_):
            assert not view.done and view.tick < k_max - 150, f"the run outran the flood: {sent} of {len(shots_)} sent by tick {view.tick}"
            assert time.monotonic() < flood_deadline, f"the run stalled at tick {view.tick} ({sent} of {len(shots_)} sent)"
            due = len(shots_) * min(1.0, (view.tick - t0 + 1) / max(1, t1 - t0))
            while sent < min(due, len(shots_)):
                shot = shots_[sent]
                sent += 1
                data = aim(shot, view)
                # a valid ctl stop included: without the run key it ends nothing
                payload = shot.raw if data is None else pack(shot, data)
                fates = fate(shot, payload, view)
                for process, reason in fates.items():
                    for r in reason if isinstance(reason, list) else [reason]:
                        if r is not None:
                            expected[process][r] += 1
                other = shot.key_tail.startswith("OTHER")
                key = shot.key_tail.replace("OTHER", "licm/not-this-run", 1) if other else f"{prefix}/{shot.key_tail}"
                with lock:
                    forged.add(hash(payload))
                foreign.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
                if sent % every_token == 0 and len(tokens) < len(token_keys):
                    tk = token_keys[len(tokens)]
                    tokens.append(foreign.liveliness().declare_token(tk))
                    if "/alive/agent/" in tk and tk.rsplit("/", 1)[-1] in ODD_CHUNKS and tk.count("/") == 4:
                        for p in ("world", "agent2", "agent3", "agent4", "supervisor"):
                            expected[p]["bad_key"] += 1
                    elif tk not in (f"{prefix}/alive/world", f"{prefix}/alive/agent/3"):
                        expected["supervisor"]["bad_key"] += 1
            time.sleep(0.002)
        flood_end = view.tick
        print(f"{clock}: {sent} messages and {len(tokens)} tokens from tick {t0} to {flood_end}")
        time.sleep(0.3)
        for tok in tokens:
            tok.undeclare()
        code, stdout, stderr = proc.wait(timeout=240)
        for s in subs:
            s.undeclare()
    assert sent >= min(MESSAGES, 10_000) and len(tokens) == len(token_keys)

    # no process died (but the one we killed), the run completed by its own rule
    m = json.loads((out / "metrics.json").read_text())
    assert code in (0, 1) and m["complete"], stderr  # 1: complete but not arrived (the target is out of reach)
    assert m["complete"] and m["reason"] == "k_max" and m["ticks"] == k_max, m["reason"]
    assert flood_end < k_max - 50
    codes = {name.split("/")[0]: c for name, c in m["exit_codes"].items()}
    assert codes["world"] == 0 and all(codes[f"agent-{a}"] in (0, 143) for a in (2, 3, 4)), m["exit_codes"]

    # the record: rejects by reason, as predicted
    rej = m["rejected"]
    observed = {"world": Counter(rej["world"]), "supervisor": Counter(rej["supervisor"]),
                **{f"agent{a}": Counter(rej["agents"][str(a)]) for a in range(1, N + 1)}}
    # exactly, for every process: the targeted agent too (no forgery of this client races a real message)
    for p in expected:
        assert observed[p] == expected[p], (p, observed[p], expected[p])
    assert sum(sum(c.values()) for c in expected.values()) > 0.5 * sent

    # the untargeted agents applied exactly their own commands (saturated), tick by tick
    with np.load(out / "trajectory.npz") as z:
        u_applied, ticks_, alive = z["u"], z["tick"], z["alive"]
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    late = {(e["tick"], e["agent"]) for e in events if e["kind"] == "late"}
    v_max = json.loads((out / "scenario.json").read_text())["limits"]["v_max"]
    checked = 0
    for a in CLEAN:
        held, missed = (0.0, 0.0), 0
        for row, k in enumerate(ticks_[:-1].tolist()):
            if (k, a) in late:
                missed += 1
                raw = held if missed <= 10 else (0.0, 0.0)
            elif k in sent_cmds[a]:
                raw, held, missed = sent_cmds[a][k], sent_cmds[a][k], 0
            else:
                continue  # our subscriber missed that one: nothing to compare with
            want = physics.saturate(np.array([raw]), v_max)[0]
            assert u_applied[row, a - 1].tobytes() == want.tobytes(), (a, k, u_applied[row, a - 1], raw)
            checked += 1
    assert checked >= 0.95 * len(CLEAN) * (len(ticks_) - 1), checked
    assert not alive[-1, DEAD - 1] and alive[-1, 1:].all()

    # the channel fault's events, once each, whatever was forged
    faults = [(e["kind"], e["tick"], e["fault"]) for e in events if e["kind"].startswith("fault_")]
    assert faults == [("fault_start", LOSS[0], "loss"), ("fault_end", LOSS[1], "loss")], faults


@pytest.fixture(scope="module")
def corpus() -> list[Shot]:
    """One generated corpus for both clocks (generation is the slow part); each run aims every
    message's tick at its own run's tick as it sends it."""
    shots_ = generate("any", MESSAGES)
    assert len(shots_) >= min(MESSAGES, 10_000)
    return shots_


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_fuzzed_messages_on_every_key_break_nothing_and_are_counted(start, tmp_path, clock, corpus):
    fuzz_run(start, tmp_path, clock, corpus)
