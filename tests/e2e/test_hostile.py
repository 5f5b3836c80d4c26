"""Hostile and neighbouring traffic: garbage on every key of a run, and two runs side by side."""

from __future__ import annotations

import itertools
import json
import math
import os
import threading

import msgpack
import numpy as np

from licm_swarm.zsession import Endpoints, open_session
from tests.e2e.conftest import read_json, trajectory, wait_for


def garbage_payloads(run_id: str, n: int) -> list[tuple[str, bytes]]:
    """(key, payload) pairs: random bytes, wrong shapes, NaN/inf, id mismatches, oversize, on every key."""
    p = f"licm/{run_id}"
    keys = [f"{p}/world/state/{i}" for i in range(1, n + 1)] + [f"{p}/world/rx/{i}" for i in range(1, n + 1)]
    keys += [f"{p}/agent/{i}/pose" for i in range(1, n + 1)] + [f"{p}/agent/{i}/cmd" for i in range(1, n + 1)]
    keys += [f"{p}/telemetry", f"{p}/status", f"{p}/ctl", f"{p}/agent/x/cmd", f"{p}/agent/1/other"]
    shapes = [
        os.urandom(64),
        msgpack.packb([1, 2, 3]),
        msgpack.packb({"v": 1, "kind": "state"}),
        msgpack.packb({"v": 2, "kind": "cmd", "id": 1, "k": 0, "u": [1.0, 0.0]}),
        msgpack.packb("a string"),
        b"\xc1" * 10,
        b"x" * (2 << 20),
    ]
    out = [(k, s) for k in keys for s in shapes]
    for i in range(1, n + 1):
        for k in range(0, 400, 7):
            nan = {"v": 1, "kind": "state", "id": i, "k": k, "q": [math.nan, 0.0], "obs": []}
            inf = {"v": 1, "kind": "cmd", "id": i, "k": k, "u": [math.inf, 1.0], "srm": False, "trig": False, "refused": [], "rej": 0}
            spoof = {"v": 1, "kind": "cmd", "id": i % n + 1, "k": k, "u": [0.1, 0.1], "srm": False, "trig": False, "refused": [], "rej": 0}
            pose = {"v": 1, "kind": "pose", "id": i, "k": k, "seq": 1, "q": [math.inf, 0.0], "t": 0.0}
            rx = {"v": 1, "kind": "rx", "id": i, "k": k, "poses": [[i % n + 1, k, 1, math.nan, 0.0]]}
            out += [(f"{p}/world/state/{i}", msgpack.packb(nan)), (f"{p}/agent/{i}/cmd", msgpack.packb(inf)),
                    (f"{p}/agent/{i}/cmd", msgpack.packb(spoof)), (f"{p}/agent/{i}/pose", msgpack.packb(pose)),
                    (f"{p}/world/rx/{i}", msgpack.packb(rx))]
    bad_tick = {"v": 1, "kind": "telemetry", "k": 5, "n": n, "leader": 0, "q": b"\x00" * 3}
    out += [(f"{p}/telemetry", msgpack.packb(bad_tick)), (f"{p}/telemetry", msgpack.packb([bad_tick, bad_tick]))]  # a map, a message of two
    # round robin over the keys: every receiver gets garbage within the first few dozen puts,
    # however short the run (a lockstep hexagon lasts about a second)
    by_key: dict[str, list[bytes]] = {}
    for key, payload in out:
        by_key.setdefault(key, []).append(payload)
    rounds = itertools.zip_longest(*by_key.values())
    keys_in_order = list(by_key)
    return [(keys_in_order[j], payload) for row in rounds for j, payload in enumerate(row) if payload is not None]


def test_garbage_on_every_key_changes_nothing_and_is_counted(start, tmp_path):
    from licm_swarm.scenarios import resolve
    from licm_swarm.supervisor.sim import run_sim

    assert run_sim(resolve("hexagon"), tmp_path / "sim", plots=False, echo=lambda *_: None) == 0
    out, run_id = tmp_path / "attacked", "attacked-run"
    proc = start(["up", "--shape", "hexagon", "--run-id", run_id, "--out", str(out), "--quiet", "--no-plots"])
    procs = wait_for(lambda: read_json(out / "processes.json"), timeout=30)
    assert procs
    payloads = garbage_payloads(run_id, 6)
    stop = threading.Event()
    sent = [0]
    # a foreign peer joins the run's mesh through its hub
    with open_session(Endpoints(mode="peer", connect=(procs["hub"],), listen=("tcp/127.0.0.1:0",))) as foreign:
        def flood() -> None:
            while not stop.is_set():
                for key, payload in payloads:
                    if stop.is_set():
                        break
                    foreign.put(key, payload)
                    sent[0] += 1
                    if sent[0] % 50 == 0:
                        stop.wait(0.002)

        t = threading.Thread(target=flood, daemon=True)
        t.start()
        try:
            code, _, err = proc.wait(timeout=240)
        finally:
            stop.set()
            t.join(timeout=10)
    assert code == 0, err
    assert sent[0] > 1000
    m = json.loads((out / "metrics.json").read_text())
    assert m["complete"] and m["arrived"]
    rej = m["rejected"]
    assert rej["world"] and sum(rej["world"].values()) > 0, rej
    assert sum(sum(r.values()) for r in rej["agents"].values()) > 0 and sum(rej["supervisor"].values()) > 0, rej
    assert m["incidental_loss"] == 0
    q_up, q_sim = trajectory(out), trajectory(tmp_path / "sim")
    assert q_up.shape == q_sim.shape and np.max(np.abs(q_up - q_sim)) <= 1e-9


def test_two_runs_at_once_do_not_cross_talk(start, tmp_path):
    from licm_swarm.scenarios import resolve
    from licm_swarm.supervisor.sim import run_sim

    assert run_sim(resolve("triangle"), tmp_path / "sim", plots=False, echo=lambda *_: None) == 0
    runs = {"a": tmp_path / "a", "b": tmp_path / "b"}
    procs = {name: start(["up", "--shape", "triangle", "--run-id", f"twin-{name}", "--out", str(path), "--quiet", "--no-plots"])
             for name, path in runs.items()}
    seen: dict[str, set[str]] = {"a": set(), "b": set()}
    infos = {name: wait_for(lambda p=path: read_json(p / "processes.json"), timeout=30) for name, path in runs.items()}
    sessions = []
    try:
        for name, info in infos.items():
            s = open_session(Endpoints(mode="peer", connect=(info["hub"],), listen=("tcp/127.0.0.1:0",)))
            sessions.append(s)
            s.declare_subscriber("licm/**", lambda sample, name=name: seen[name].add(str(sample.key_expr).split("/")[1]))
        results = {name: p.wait(timeout=240) for name, p in procs.items()}
    finally:
        for s in sessions:
            s.close()
    for name, (code, _, err) in results.items():
        assert code == 0, err
        m = json.loads((runs[name] / "metrics.json").read_text())
        assert m["complete"] and m["arrived"] and m["incidental_loss"] == 0
        assert sum(m["rejected"]["world"].values() if m["rejected"]["world"] else [0]) == 0
        assert np.max(np.abs(trajectory(runs[name]) - trajectory(tmp_path / "sim"))) <= 1e-9
    # each run's network carried only its own key prefix
    assert seen["a"] == {"twin-a"} and seen["b"] == {"twin-b"}
