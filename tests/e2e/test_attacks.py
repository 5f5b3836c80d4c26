"""Issue 31: nobody on the bus can rewrite a run's record.

An attacker is a plain Zenoh client (zenoh + msgpack, no licm-swarm import: written from
docs/protocol.md) that attaches to ``up --listen ... --wait-for 1`` like the example observer,
reads everything, and forges what it reads: a ``done`` saying arrived, telemetry ahead of the real
stream with the leader's index 0 and poses 3 m off, statuses of agents going down and up,
``ctl stop`` and ``ctl down``, ``rx`` and ``cmd`` for the tick in progress, answers to every seal
query, and a second liveliness token under the leader's key while the leader is killed.  None of
it carries the run key's tag: every receiver drops it and counts it as ``unauthenticated``, the
trajectory is the engine's bit for bit, and the report is the run's.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from licm_swarm.zsession import free_port
from tests.e2e.conftest import trajectory, wait_for

K_MAX = 400


def events(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines() if line.strip()]


class Attacker:
    """A plain Zenoh client of the run ``run`` at ``endpoint`` (client mode, as docs/protocol.md says)."""

    def __init__(self, endpoint: str, run: str, leader_token: bool = False, seals: bool = True, bad_tokens: bool = False) -> None:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("connect/timeout_ms", "30000")
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.p = f"licm/{run}"
        self.session = zenoh.open(conf)
        self.frame: dict | None = None  # the latest real telemetry map
        self.tick = -1
        self.done = threading.Event()
        self.sent = 0
        self.stop = threading.Event()
        self.keep = [self.session.declare_subscriber(f"{self.p}/telemetry", self._on_tel),
                     self.session.declare_subscriber(f"{self.p}/status", self._on_status)]
        if seals:  # every seal query of the run is answered (the default query target asks this one first)
            self.keep.append(self.session.declare_queryable(f"{self.p}/scenario/**", self._on_query))
        if leader_token:  # a second token under the leader's key (agent 4 of the square), from the start
            self.keep.append(self.session.liveliness().declare_token(f"{self.p}/alive/agent/4"))
        if bad_tokens:  # tokens of no role of the run, before the first tick
            self.keep += [self.session.liveliness().declare_token(f"{self.p}/alive/{tail}") for tail in ("agent/0", "agent/9", "x")]
        self.keep.append(self.session.liveliness().declare_token(f"{self.p}/observer/attacker"))  # last: starts the run

    def _on_tel(self, sample: zenoh.Sample) -> None:
        try:
            frames = msgpack.unpackb(sample.payload.to_bytes())
        except Exception:
            return
        for f in frames if isinstance(frames, list) else []:
            if isinstance(f, dict) and isinstance(f.get("k"), int) and f["k"] > self.tick:
                self.tick, self.frame = f["k"], f

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            msg = msgpack.unpackb(sample.payload.to_bytes())
        except Exception:
            return
        if isinstance(msg, dict) and msg.get("kind") == "done" and msg.get("reason") != "arrived":
            self.done.set()  # (our own forged done says arrived)

    def _on_query(self, query: zenoh.Query) -> None:
        forged = {"role": "world", "name": "not-this-scenario", "digest": "0" * 16}
        for role in ("world", "supervisor", "agent-1", "agent-2", "agent-3", "agent-4"):
            try:
                query.reply(f"{self.p}/scenario/{role}", json.dumps({**forged, "role": role}).encode())
            except Exception:
                pass  # a reply key outside the query's (a query for one role)

    def put(self, key: str, data: object) -> None:
        self.session.put(f"{self.p}/{key}", msgpack.packb(data, use_bin_type=True))
        self.sent += 1

    def forge_round(self) -> None:
        """One round of forgeries aimed at the tick in progress."""
        t = max(self.tick, 0)
        self.put("status", {"v": 1, "kind": "done", "reason": "arrived", "ticks": t + 2, "world_rejects": {}, "ticks_per_s": 99999.0})
        self.put("status", {"v": 1, "kind": "agent_down", "agent": 2, "tick": t, "wall": time.time()})
        self.put("status", {"v": 1, "kind": "agent_up", "agent": 2, "tick": t, "wall": time.time()})
        self.put("ctl", {"v": 1, "kind": "ctl", "cmd": "stop", "reason": "forged"})
        self.put("ctl", {"v": 1, "kind": "ctl", "cmd": "down", "reason": "", "agent": 1})
        frame = self.frame
        if frame is not None and isinstance(frame.get("q"), bytes):
            q = np.frombuffer(frame["q"], "<f8").reshape(frame["n"], 2)
            ahead = [{**frame, "k": t + d, "leader": 0, "q": (q + 3.0).astype("<f8").tobytes()} for d in range(1, 16)]
            self.put("telemetry", ahead)
            for i in range(1, frame["n"] + 1):
                x, y = (q[i - 1] + 3.0).tolist()
                self.put(f"world/rx/{i}", {"v": 1, "kind": "rx", "id": i, "k": t + 1, "q": [x, y], "obs": [], "poses": []})
                self.put(f"agent/{i}/cmd", {"v": 1, "kind": "cmd", "id": i, "k": t + 1, "u": [1.0, 1.0], "srm": False, "trig": False,
                                            "refused": [], "rej": {}, "next": [t + 2, x, y, time.time()]})

    def flood(self) -> None:
        self.put("status", {"v": 1, "kind": "done", "reason": "arrived", "ticks": K_MAX, "world_rejects": {}, "ticks_per_s": 99999.0})
        while not self.stop.is_set() and not self.done.is_set():
            self.forge_round()
            time.sleep(0.003)

    def close(self) -> None:
        self.stop.set()
        for k in reversed(self.keep):
            k.undeclare()
        self.session.close()


def attacked_up(start, out: Path, run: str, *extra: str, leader_token: bool = False,
                bad_tokens: bool = False) -> tuple[int, str, str, Attacker]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = start(["up", "--shape", "square", "--set", f"stop.k_max={K_MAX}", "--run-id", run, "--out", str(out), "--quiet",
                  "--no-plots", "--listen", endpoint, "--wait-for", "1", "--wait-for-timeout", "60", *extra])
    attacker = Attacker(endpoint, run, leader_token, bad_tokens=bad_tokens)
    flood = threading.Thread(target=attacker.flood, daemon=True)
    flood.start()
    try:
        code, stdout, stderr = proc.wait(timeout=180)
    finally:
        attacker.stop.set()
        flood.join(10)
        attacker.close()
    return code, stdout, stderr, attacker


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_forged_control_plane_and_data_plane_change_nothing_and_are_counted(start, tmp_path, clock):
    from licm_swarm.scenarios import resolve
    from licm_swarm.supervisor.sim import run_sim

    assert run_sim(resolve("square", overrides=[f"stop.k_max={K_MAX}"]), tmp_path / "sim", plots=False, echo=lambda *_: None) == 1
    out = tmp_path / "attacked"
    pace = ["--clock", "realtime", "--rate", "100"] if clock == "realtime" else []
    code, stdout, stderr, attacker = attacked_up(start, out, f"attacked-{clock}", *pace, bad_tokens=True)
    assert attacker.sent > 500 and attacker.frame is not None  # telemetry, rx and cmd were forged too
    m = json.loads((out / "metrics.json").read_text())
    print(f"attacked: {attacker.sent} forgeries; rejected {m['rejected']}")
    # the verdict is the run's: not the forged done's (arrived, 99999 ticks/s, no rejects), not cut short by ctl stop
    assert code == 1, stderr
    assert m["complete"] and m["reason"] == "k_max" and not m["arrived"] and m["ticks"] == K_MAX
    assert m["world"]["ticks_per_s"] < 99999
    # every forgery reached a process and was counted there, none was taken
    rej = m["rejected"]
    assert rej["supervisor"].get("unauthenticated", 0) > 100, rej
    assert rej["supervisor"].get("bad_key") == 3, rej  # the odd tokens, declared before the first tick, counted once each
    assert rej["world"].get("unauthenticated", 0) > 100, rej
    assert all(r.get("unauthenticated", 0) > 10 for r in rej["agents"].values()), rej
    # the forged statuses are no events; the forged seals blamed no role (every role ran and stopped cleanly)
    kinds = {e["kind"] for e in events(out)}
    assert not kinds & {"agent_down", "agent_up", "disagreement"}, kinds
    assert all(c in (0, 143) for c in m["exit_codes"].values()), m["exit_codes"]
    # the data plane: forged rx (3 m off) and cmd for the tick in progress moved no agent (the
    # realtime clock may hold a late command of a loaded machine: then it is not sim's tick for tick)
    q_up, q_sim = trajectory(out), trajectory(tmp_path / "sim")
    if clock == "lockstep" or m["world"]["late_cmds"] == 0:
        assert q_up.shape == q_sim.shape and np.array_equal(q_up, q_sim)


def test_a_token_cannot_mask_a_crash_and_forged_telemetry_cannot_aim_the_kill(start, tmp_path):
    out = tmp_path / "masked"
    code, stdout, stderr, attacker = attacked_up(start, out, "masked-square", "--kill", "leader@150", leader_token=True)
    m = json.loads((out / "metrics.json").read_text())
    assert attacker.frame is not None
    ev = events(out)
    print(f"masked: {attacker.sent} forgeries; detections {m['detections']}; late_cmds {m['world']['late_cmds']}")
    crash = [e for e in ev if e["kind"] == "crash"]
    # forged telemetry said the leader is agent 1: the kill still hit the leader, agent 4
    assert len(crash) == 1 and crash[0]["agent"] == 4, crash
    downs = {(e["agent"], e["by"]) for e in ev if e["kind"] == "agent_down"}
    # known from the OS, told the world (authenticated ctl down): the second token under its key masked nothing
    assert (4, "os") in downs and (4, "world") in downs, downs
    forged = [e for e in ev if e["kind"] == "forged_token"]
    assert forged and forged[0]["agent"] == 4, forged
    assert m["rejected"]["supervisor"].get("forged_token") == 1, m["rejected"]
    assert m["alive"] == [1, 2, 3] and m["leader"] == 3, (m["alive"], m["leader"])  # failover
    assert m["world"]["late_cmds"] < 20, m["world"]
    assert m["complete"] and m["ticks"] == K_MAX and code in (0, 1), stderr


def test_the_run_key_is_nowhere_in_the_run_directory_or_the_output(tmp_path):
    """``up`` with a key known to the test (UpOptions.key, which up otherwise makes itself): not in
    the run directory (logs, metrics, events, arrays), the output, or any role's argv."""
    out = tmp_path / "run"
    script = (
        "import sys\n"
        "from licm_swarm.scenarios import resolve\n"
        "from licm_swarm.supervisor.launch import Supervisor, UpOptions\n"
        "key = bytes.fromhex(sys.argv[1])\n"
        "sc = resolve('triangle', overrides=['stop.k_max=60'])\n"
        "sys.exit(Supervisor(sc, sys.argv[2], UpOptions(key=key, plots=False, progress=True), echo=print).run())\n"
    )
    key = os.urandom(32)
    # the key reaches the script by its argv only here (the test's own process); the roles must not show it
    proc = subprocess.Popen([sys.executable, "-c", script, key.hex(), str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            stdin=subprocess.DEVNULL, start_new_session=True)
    argvs: list[bytes] = []

    def role_argvs() -> bool:
        procs = out / "processes.json"
        if not procs.exists():
            return False
        try:
            data = json.loads(procs.read_text())
        except ValueError:
            return False
        for pid in [data.get("world"), *data.get("agents", {}).values()]:
            try:
                argvs.append(Path(f"/proc/{pid}/cmdline").read_bytes() + Path(f"/proc/{pid}/environ").read_bytes())
            except OSError:
                pass
        return True

    try:
        wait_for(role_argvs, timeout=30, interval=0.01)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 9)
            proc.wait()
    assert proc.returncode == 1, stderr  # k_max: complete, not arrived
    assert argvs
    needles = [key, key.hex().encode(), key.hex().upper().encode()]
    for blob in [stdout, stderr, *argvs]:
        assert not any(n in blob for n in needles)
    files = [f for f in out.rglob("*") if f.is_file()]
    assert any(f.name.endswith(".log") for f in files) and (out / "metrics.json").exists()
    for f in files:
        data = f.read_bytes()
        assert not any(n in data for n in needles), f
    assert not re.search(rb"LICM_RUN_KEY=", stdout + stderr)


@pytest.mark.parametrize("clock", ["realtime", "lockstep"])
def test_a_flood_is_counted_message_by_message(start, tmp_path, clock):
    """A flood on agent 2's cmd key (to the world), then on agent 3's rx key (to agent 3), each as
    fast as this client can put (congestion control BLOCK: the sender waits rather than drops, so
    every message it sent reaches the run): every one is counted by its receiver, none is lost
    uncounted, and the run completes.  The tick rate before and during each flood is printed."""
    out, run = tmp_path / "flood", f"flood-{clock}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    k_max = 700 if clock == "realtime" else 2000
    pace = ["--rate", "100"] if clock == "realtime" else ["--set", "environment.target=[4000.0, 4000.0]"]  # to k_max
    flood_s = 1.5 if clock == "realtime" else 0.7
    proc = start(["up", "--shape", "square", "--clock", clock, *pace, "--set", f"stop.k_max={k_max}", "--run-id", run,
                  "--out", str(out), "--quiet", "--no-plots", "--listen", endpoint, "--wait-for", "1", "--wait-for-timeout", "60"])
    attacker = Attacker(endpoint, run, seals=False)  # the flood only: the counts are its messages'
    sent: dict[str, int] = {}
    rates: dict[str, float] = {}
    try:
        assert wait_for(lambda: attacker.tick >= 50, timeout=60), attacker.tick
        t0, k0 = time.monotonic(), attacker.tick
        time.sleep(0.5)
        rates["before"] = (attacker.tick - k0) / (time.monotonic() - t0)
        payload = msgpack.packb({"v": 1, "kind": "cmd", "id": 2, "k": 1, "u": [1.0, 1.0], "srm": False, "trig": False, "refused": [],
                                 "rej": {}, "next": None})
        for name, key in (("cmd", f"{attacker.p}/agent/2/cmd"), ("rx", f"{attacker.p}/world/rx/3")):
            pub = attacker.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            count, t0, k0 = 0, time.monotonic(), attacker.tick
            while time.monotonic() - t0 < flood_s:
                for _ in range(100):
                    pub.put(payload)
                count += 100
            wall = time.monotonic() - t0
            rates[name] = (attacker.tick - k0) / wall
            sent[name] = count
            print(f"flood on {key}: {count} messages in {wall:.2f} s ({count / wall:.0f}/s); ticks/s {rates[name]:.0f} "
                  f"(before {rates['before']:.0f})")
            pub.undeclare()
        assert attacker.tick < k_max - 50 and not attacker.done.is_set(), "the run ended during the flood"
        code, _, stderr = proc.wait(timeout=120)
    finally:
        attacker.close()
    m = json.loads((out / "metrics.json").read_text())
    assert m["complete"] and code in (0, 1), stderr
    rej = m["rejected"]
    assert rej["world"].get("unauthenticated") == sent["cmd"], (rej["world"], sent)
    assert rej["agents"]["3"].get("unauthenticated") == sent["rx"], (rej["agents"]["3"], sent)
    print(f"counted: world {rej['world']}, agent 3 {rej['agents']['3']}; sent {sent}")
