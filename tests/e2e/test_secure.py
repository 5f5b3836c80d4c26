"""Secure runs with real Zenoh sessions and real processes (loopback only, multicast scouting off).

- the router's access rules, tried with the roles' own credentials: agent 1 cannot put on agent 2's
  keys, read agent 2's, declare agent 2's token or send ``ctl``; its own keys go through;
- unauthenticated sessions (plain TCP, TLS without a certificate, a wrong password, another run's
  CA) cannot join;
- ``up --secure``: a forger with agent 1's credentials and unauthenticated clients attack the run
  from start to end; the trajectory is still the engine's to 1e-9, and no secret is left in the run
  directory or its logs;
- a role refused by the router says so in one line and exits 2.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from licm_swarm import secure, wire
from licm_swarm.zsession import Endpoints, free_port, make_config, open_session
from tests.e2e.conftest import read_json, trajectory, wait_for

CLI = [sys.executable, "-m", "licm_swarm.cli"]


def session(creds: Path | None, connect: str, timeout_s: float = 1.5, ca: Path | None = None) -> zenoh.Session:
    """A client session with a role's credentials (``creds``), or with none (then only ``ca`` to trust the router)."""
    ep = Endpoints(mode="client", connect=(connect,), connect_timeout_ms=int(timeout_s * 1000),
                   secure=None if creds is None else str(creds))
    conf = make_config(ep)
    if ca is not None:
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(ca)))
    return zenoh.open(conf)


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    """A router with the access rules of run 'acl' (3 agents), and sessions of the world, agent 1 and agent 2."""
    d = tmp_path_factory.mktemp("acl") / "creds"
    secure.init(d, "acl", 3)
    port = free_port()
    router = open_session(Endpoints(mode="router", listen=(f"tls/127.0.0.1:{port}",), secure=str(d / "router")))
    hub = f"tls/localhost:{port}"
    opened = {r: session(d / r, hub) for r in ("world", "agent-1", "agent-2", "supervisor")}
    try:
        yield d, hub, opened, port
    finally:
        for s in opened.values():
            s.close()
        router.close()


def collect(s: zenoh.Session, key: str) -> tuple[list[str], zenoh.Subscriber]:
    """What a subscriber gets, as ``key=payload`` strings."""
    got: list[str] = []
    return got, s.declare_subscriber(key, lambda sample: got.append(f"{sample.key_expr}={sample.payload.to_bytes().decode()}"))


def test_router_lets_each_role_use_only_its_own_keys(fleet):
    _, _, s, _ = fleet
    p = "licm/acl"
    world_got, sub_w = collect(s["world"], f"{p}/agent/*/*")
    a1_got, sub_a1 = collect(s["agent-1"], f"{p}/world/*/1")
    a1_spy, sub_spy = collect(s["agent-1"], f"{p}/world/*/2")  # agent 1 subscribing to agent 2's downlink: refused
    a2_ctl, sub_ctl = collect(s["agent-2"], f"{p}/ctl")
    tokens: list[str] = []
    live = s["world"].liveliness().declare_subscriber(f"{p}/alive/agent/*", lambda t: tokens.append(str(t.key_expr)), history=True)
    own = s["agent-1"].liveliness().declare_token(f"{p}/alive/agent/1")
    forged_token = s["agent-1"].liveliness().declare_token(f"{p}/alive/agent/2")

    def delivered() -> bool:  # the genuine traffic of every role got through (the rules are not simply "deny all")
        s["agent-1"].put(f"{p}/agent/1/cmd", b"mine")
        s["world"].put(f"{p}/world/rx/1", b"yours")
        s["world"].put(f"{p}/world/rx/2", b"agent 2's")
        s["supervisor"].put(f"{p}/ctl", b"stop")
        s["agent-1"].put(f"{p}/agent/2/cmd", b"forged")
        s["agent-1"].put(f"{p}/agent/2/pose", b"forged")
        s["agent-1"].put(f"{p}/ctl", b"forged stop")
        s["agent-1"].put(f"{p}/telemetry", b"forged")
        return bool(world_got and a1_got and a2_ctl and tokens)

    assert wait_for(delivered, timeout=10, interval=0.1), (world_got, a1_got, a2_ctl, tokens)
    for _ in range(20):
        delivered()
    time.sleep(0.3)
    assert set(world_got) == {f"{p}/agent/1/cmd=mine"}, world_got  # never agent 2's keys from agent 1
    assert set(a1_got) == {f"{p}/world/rx/1=yours"} and a1_spy == []
    assert len(a2_ctl) >= 20 and set(a2_ctl) == {f"{p}/ctl=stop"}  # the supervisor's only: agent 1's forged stop was dropped
    assert set(tokens) == {f"{p}/alive/agent/1"}  # agent 1 cannot make agent 2 look alive
    for x in (sub_w, sub_a1, sub_spy, sub_ctl, live, own, forged_token):
        x.undeclare()


def test_seal_queries_reach_only_the_roles_own_queryables(fleet):
    _, _, s, _ = fleet
    p = "licm/acl"
    q_world = s["world"].declare_queryable(f"{p}/scenario/world", lambda q: q.reply(f"{p}/scenario/world", b"w"))
    q_a1 = s["agent-1"].declare_queryable(f"{p}/scenario/agent-1", lambda q: q.reply(f"{p}/scenario/agent-1", b"a1"))
    q_fake = s["agent-1"].declare_queryable(f"{p}/scenario/agent-2", lambda q: q.reply(f"{p}/scenario/agent-2", b"forged"))

    def answers() -> set[str]:
        return {str(r.ok.key_expr) for r in s["supervisor"].get(f"{p}/scenario/*", timeout=1.0) if r.ok is not None}

    assert wait_for(lambda: answers() == {f"{p}/scenario/world", f"{p}/scenario/agent-1"}, timeout=10, interval=0.2), answers()
    assert {str(r.ok.key_expr) for r in s["agent-2"].get(f"{p}/scenario/world", timeout=1.0) if r.ok} == {f"{p}/scenario/world"}
    for q in (q_world, q_a1, q_fake):
        q.undeclare()


def test_an_observer_reads_telemetry_and_statuses_and_writes_nothing(fleet):
    """The credentials for outside followers (``observer``): telemetry, statuses and tokens in, its
    own token under observer/ out (up --wait-for), nothing else - no put, no other subscription -
    and no run key."""
    d, hub, s, _ = fleet
    p = "licm/acl"
    assert not (d / "observer" / "run.key").exists() and (d / "world" / "run.key").exists()
    obs = session(d / "observer", hub)
    try:
        tel, sub_t = collect(obs, f"{p}/telemetry")
        status, sub_st = collect(obs, f"{p}/status")
        spy, sub_spy = collect(obs, f"{p}/agent/*/*")  # not a follower's business: refused
        ctl, sub_ctl = collect(s["agent-2"], f"{p}/ctl")
        sup_status, sub_sup = collect(s["supervisor"], f"{p}/status")
        seen: list[str] = []
        live = s["supervisor"].liveliness().declare_subscriber(f"{p}/observer/**", lambda t: seen.append(str(t.key_expr)), history=True)
        token = obs.liveliness().declare_token(f"{p}/observer/follower")

        def delivered() -> bool:
            s["world"].put(f"{p}/telemetry", b"tick")
            s["world"].put(f"{p}/status", b"running")
            s["agent-1"].put(f"{p}/agent/1/cmd", b"cmd")
            obs.put(f"{p}/ctl", b"forged stop")
            obs.put(f"{p}/status", b"forged done")
            return bool(tel and status and seen)

        assert wait_for(delivered, timeout=10, interval=0.1), (tel, status, seen)
        for _ in range(20):
            delivered()
        time.sleep(0.3)
        # (its own put reaches its own subscriber inside its session; the router never passed it on: see sup_status)
        assert set(tel) == {f"{p}/telemetry=tick"} and set(status) - {f"{p}/status=forged done"} == {f"{p}/status=running"}
        assert spy == [] and ctl == [] and set(sup_status) == {f"{p}/status=running"}, (spy, ctl, sup_status)
        assert seen == [f"{p}/observer/follower"]
        for x in (sub_t, sub_st, sub_spy, sub_ctl, sub_sup, live, token):
            x.undeclare()
    finally:
        obs.close()


def test_unauthenticated_sessions_cannot_join(fleet, tmp_path):
    d, hub, _, port = fleet
    with pytest.raises(zenoh.ZError):  # plain TCP on the TLS port
        zenoh.open(make_config(Endpoints(mode="client", connect=(f"tcp/127.0.0.1:{port}",), connect_timeout_ms=1000)))
    with pytest.raises(zenoh.ZError):  # TLS, trusting the router, but no certificate and no password
        session(None, hub, 1.0, ca=d / "world" / "ca.pem")
    wrong = tmp_path / "wrong"
    shutil.copytree(d / "agent-2", wrong)
    (wrong / "password").write_text("not-the-password")
    with pytest.raises(zenoh.ZError):
        session(wrong, hub, 1.0)
    foreign = tmp_path / "foreign"
    secure.init(foreign, "acl", 3)
    with pytest.raises(zenoh.ZError):  # another run's CA: neither side trusts the other
        session(foreign / "agent-2", hub, 1.0)


def test_refused_role_says_so_in_one_line_and_exits_2(fleet, run_cli, tmp_path):
    d, _, _, port = fleet
    wrong = tmp_path / "wrong"
    shutil.copytree(d / "agent-2", wrong)
    (wrong / "password").write_text("not-the-password")
    foreign = tmp_path / "foreign"
    secure.init(foreign, "acl", 3)
    common = ["--shape", "triangle", "--run-id", "acl", "--wait", "2"]
    cases = [
        (["agent", "--id", "2", *common, "--mode", "client", "--connect", f"tls/127.0.0.1:{port}", "--secure", str(wrong)],
         "refused the session (wrong password for agent-2?)"),
        (["agent", "--id", "2", *common, "--mode", "client", "--connect", f"tls/127.0.0.1:{port}", "--secure", str(foreign)],
         "is not trusted"),
        (["supervise", *common, "--connect", f"tls/127.0.0.1:{port}", "--secure", str(foreign), "--out", str(tmp_path / "o")],
         "is not trusted"),
        (["world", *common, "--mode", "client", "--connect", f"tls/127.0.0.1:{port}", "--secure", str(tmp_path / "none")],
         "no such directory"),
        (["agent", "--id", "1", *common, "--mode", "client", "--connect", f"tcp/127.0.0.1:{port}", "--secure", str(d)], "is not TLS"),
    ]
    for args, expected in cases:
        code, out, err = run_cli(args, timeout=60)
        lines = [line for line in err.splitlines() if " starting, " not in line]  # the role's own start line
        assert code == 2, (args, err)
        assert len(lines) == 1 and expected in lines[0], err
        assert "Traceback" not in err and "PRIVATE" not in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(("flags", "expected"), [
    (["--topology", "peer"], "--secure --topology peer: a secure run goes through one router"),
    (["--listen", "tcp/127.0.0.1:0"], "--secure --listen tcp/127.0.0.1:0: not TLS"),
])
def test_up_secure_refuses_contradictory_flags(run_cli, tmp_path, flags, expected):
    code, out, err = run_cli(["up", "--secure", "--shape", "triangle", "--out", str(tmp_path / "run"), *flags], timeout=60)
    assert code == 2 and err.count("\n") == 1 and expected in err, err
    assert not (tmp_path / "run").exists()  # refused before anything started


def forged_cmd(agent: int, k: int) -> bytes:
    """A well-formed command for ``agent`` at tick ``k`` that would drive it away at full speed."""
    return wire.encode_cmd(agent, k, (5.0, -5.0), False, False, [], {}, None)


def test_up_secure_equals_sim_under_attack_and_leaves_no_secret(start, tmp_path):
    from licm_swarm.scenarios import resolve
    from licm_swarm.supervisor.sim import run_sim

    out = tmp_path / "run"
    up = start(["up", "--secure", "--shape", "square", "--out", str(out), "--quiet", "--no-plots", "--run-id", "sq"])
    stolen = tmp_path / "stolen"
    assert wait_for(lambda: (read_json(out / "processes.json") or {}).get("hub") and (out / "secure/agent-1/password").exists(),
                    timeout=30), up.popen.poll()
    shutil.copytree(out / "secure" / "agent-1", stolen)  # the attacker has agent 1's credentials
    hub = read_json(out / "processes.json")["hub"]
    assert hub.startswith("tls/127.0.0.1:")
    secrets_seen = [p.read_text() for p in (out / "secure").glob("*/password")]
    secrets_seen += [p.read_text().strip().splitlines()[1] for p in (out / "secure").glob("*/key.pem")]
    forged, intruders, refused = [0], [0], []
    done = threading.Event()

    def forge() -> None:
        with session(stolen, hub, 10.0) as s:
            while not done.is_set():
                for k in range(0, 800, 1):
                    s.put("licm/sq/agent/2/cmd", forged_cmd(2, k))
                    s.put("licm/sq/ctl", wire.encode_ctl("stop", "forged"))
                    forged[0] += 2
                    if done.is_set():
                        break

    def intrude() -> None:  # plain TCP, and TLS without credentials, for as long as the run goes
        port = hub.rpartition(":")[2]
        while not done.is_set():
            plain = make_config(Endpoints(mode="client", connect=(f"tcp/127.0.0.1:{port}",), connect_timeout_ms=300))
            no_cert = make_config(Endpoints(mode="client", connect=(hub,), connect_timeout_ms=300))
            no_cert.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(stolen / "ca.pem")))
            for conf in (plain, no_cert):
                try:
                    zenoh.open(conf).close()
                    intruders[0] += 1
                except zenoh.ZError:
                    refused.append(1)

    threads = [threading.Thread(target=forge, daemon=True), threading.Thread(target=intrude, daemon=True)]
    for t in threads:
        t.start()
    try:
        code, stdout, stderr = up.wait(timeout=120)
    finally:
        done.set()
        for t in threads:
            t.join(timeout=15)
    assert code == 0, stdout + stderr
    assert forged[0] > 1000 and refused and intruders[0] == 0  # the attack ran, and no unauthenticated session got in
    m = json.loads((out / "metrics.json").read_text())
    assert m["secure"] is True and m["topology"] == "router" and m["arrived"]
    assert m["rejected"]["world"] == {}  # the forgeries never reached the world: the router dropped them
    assert run_sim(resolve("square"), tmp_path / "sim", plots=False, echo=lambda *_: None) == 0
    q, q_sim = trajectory(out), trajectory(tmp_path / "sim")
    assert q.shape == q_sim.shape and np.max(np.abs(q - q_sim)) <= 1e-9  # agent 2 applied only its own commands
    # no private key or password stays in the run directory, nor in any log or output
    assert not [p for p in out.rglob("*") if p.name in secure.SECRET_FILES]
    assert (out / "secure" / "router" / "acl.json").is_file() and (out / "secure" / "agent-2" / "cert.pem").is_file()
    texts = [stdout, stderr] + [p.read_text(errors="replace") for p in out.rglob("*")
                                if p.is_file() and p.suffix in ("", ".log", ".json", ".jsonl", ".csv", ".pem")]
    for text in texts:
        assert "PRIVATE KEY" not in text
        assert not any(s and s in text for s in secrets_seen)


# -- compose ---------------------------------------------------------------------------------------


def test_secure_compose_file_passes_docker_compose_config(tmp_path):
    from tests.e2e.test_compose import DOCKER_COMPOSE, clean_env, compose_config, generate

    if DOCKER_COMPOSE is None:
        pytest.skip("docker-compose not installed (CI: apt-get install -y --no-install-recommends docker-compose)")
    creds = tmp_path / "creds"
    secure.init(creds, "sq-1", 4)  # the default hosts name compose's `world` service
    path = tmp_path / "docker-compose.secure.yml"
    path.write_text(generate("--shape", "square", "--secure", str(creds)))
    cfg = compose_config(path, clean_env(LICM_RUN_ID="ignored", LICM_UID="1234", LICM_GID="1234"))
    services = cfg["services"]
    assert set(services) == {"world", "agent-1", "agent-2", "agent-3", "agent-4", "supervisor"}
    own = {"world": "router", "supervisor": "supervisor", **{f"agent-{i}": f"agent-{i}" for i in range(1, 5)}}
    for name, svc in services.items():
        cmd = svc["command"]
        assert cmd[-2:] == ["--secure", "/run/secrets/licm-swarm"], name
        endpoints = [cmd[i + 1] for i, a in enumerate(cmd) if a in ("--connect", "--listen")]
        assert endpoints and all(e.startswith("tls/") for e in endpoints), (name, endpoints)
        assert svc["environment"] == {"LICM_RUN_ID": "sq-1"}  # the credentials' run id, whatever the variable says
        assert svc["user"] == "1234:1234"  # the owner of the 0600 keys
        mounts = [v for v in svc["volumes"] if "/run/secrets/" in str(v)]
        # this service's own credentials, read-only, and no one else's
        assert mounts == [f"{creds}/{own[name]}:/run/secrets/licm-swarm:ro"], (name, svc["volumes"])
    assert services["supervisor"]["command"][-4:-2] == ["--out", "/runs/sq-1"]
    # a directory for another fleet, or one whose router certificate does not name `world`, is refused in one line
    res = subprocess.run([*CLI, "compose", "--shape", "hexagon", "--secure", str(creds)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and res.stderr.count("\n") == 1 and "made for run id 'sq-1' with 4 agents" in res.stderr
    other = tmp_path / "other"
    secure.init(other, "sq-1", 4, hosts=["10.0.0.1"])
    res = subprocess.run([*CLI, "compose", "--shape", "square", "--secure", str(other)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "does not name the host 'world'" in res.stderr


def test_roles_by_hand_all_under_the_rules_equal_sim(start, tmp_path):
    """A separate router holds the rules; the world, every agent and the supervisor are its clients
    (the one set-up where every role's rules are exercised, declared publishers included)."""
    from licm_swarm.scenarios import resolve
    from licm_swarm.supervisor.sim import run_sim

    creds = tmp_path / "creds"
    secure.init(creds, "byhand", 3)
    port = free_port()
    hub = f"tls/127.0.0.1:{port}"
    router = start(["router", "--listen", hub, "--secure", str(creds / "router")])
    common = ["--shape", "triangle", "--run-id", "byhand", "--wait", "30", "--mode", "client", "--connect", hub]
    roles = [start(["world", *common, "--secure", str(creds)])]
    roles += [start(["agent", "--id", str(i), *common, "--secure", str(creds / f"agent-{i}")]) for i in (1, 2, 3)]
    out = tmp_path / "run"
    code, stdout, stderr = start(["supervise", *common[:-4], "--connect", hub, "--secure", str(creds), "--out", str(out),
                                  "--quiet", "--no-plots"]).wait(timeout=120)
    assert code == 0, stderr
    assert [r.wait(timeout=30)[0] for r in roles] == [0, 0, 0, 0]  # every role exits by itself after the stop
    assert router.popen.poll() is None  # (the router routes until it is stopped)
    m = json.loads((out / "metrics.json").read_text())
    assert m["secure"] is True and m["arrived"] and m["incidental_loss"] == 0
    assert run_sim(resolve("triangle"), tmp_path / "sim", plots=False, echo=lambda *_: None) == 0
    q, q_sim = trajectory(out), trajectory(tmp_path / "sim")
    assert q.shape == q_sim.shape and np.max(np.abs(q - q_sim)) <= 1e-9
