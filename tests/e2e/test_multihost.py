"""Across machines: the roles on three "hosts" made of Linux network namespaces.

The test builds its own little LAN: a hub namespace holding a bridge, and one namespace per host
joined to it by a veth pair, each with its own address in a random 10.x.y.0/24 and its own
loopback.  Nothing is added to the root namespace and no packet leaves these namespaces.  The
world (Zenoh router) and the supervisor run on host 1; the agents are spread over hosts 2 and 3
and reach the world only by its address (their 127.0.0.1 is not the world's).  Every process is
``ip netns exec NS <venv>/bin/licm-swarm ...`` in its own process group, killed in a ``finally``;
the namespaces are deleted in a ``finally``.
"""

from __future__ import annotations

import json
import os
import random
import secrets
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.e2e.conftest import kill_process_group, pid_alive, trajectory, wait_for

BIN = Path(sys.executable).parent
LICM = BIN / "licm-swarm"
PORT = 7447


def _why_not() -> str | None:
    if not sys.platform.startswith("linux"):
        return "network namespaces are Linux-only"
    if os.geteuid() != 0:
        return "creating network namespaces (ip netns add) needs root"
    if shutil.which("ip") is None:
        return "needs iproute2's `ip` (apt-get install -y iproute2)"
    if not LICM.exists():
        return f"{LICM} not found: install the package into the interpreter's venv"
    return None


def ip(*args: str) -> None:
    res = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)
    if res.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {res.stderr.strip()}")


class Role:
    """One ``licm-swarm`` process inside a namespace, in its own process group."""

    def __init__(self, ns: str, name: str, args: list[str], log_dir: Path) -> None:
        self.name = name
        self.log_path = log_dir / f"{name}.log"
        env = {k: v for k, v in os.environ.items() if not k.startswith("LICM_")}
        env["PYTHONUNBUFFERED"] = "1"
        with open(self.log_path, "wb") as log:
            self.popen = subprocess.Popen(
                ["ip", "netns", "exec", ns, str(LICM), *args], stdout=log, stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL, start_new_session=True, env=env,
            )

    @property
    def pid(self) -> int:
        return self.popen.pid  # `ip netns exec` execs: this is licm-swarm itself

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def kill_group(self) -> None:
        kill_process_group(self.popen)


class Lan:
    """``hosts`` namespaces on one bridge (in a hub namespace), 10.a.b.i/24 on host i."""

    def __init__(self, hosts: int, log_dir: Path) -> None:
        tag = secrets.token_hex(3)
        self.prefix = f"10.{random.randint(16, 250)}.{random.randint(1, 254)}"
        self.hub = f"licm-{tag}-hub"
        self.hosts = [f"licm-{tag}-h{i}" for i in range(1, hosts + 1)]
        self.addr = {ns: f"{self.prefix}.{i}" for i, ns in enumerate(self.hosts, start=1)}
        self.log_dir = log_dir
        self.made: list[str] = []
        self.roles: list[Role] = []

    def up(self) -> None:
        try:
            ip("netns", "add", self.hub)
        except RuntimeError as exc:
            pytest.skip(f"cannot create a network namespace here: {exc}")
        self.made.append(self.hub)
        ip("-n", self.hub, "link", "add", "br0", "type", "bridge")
        ip("-n", self.hub, "link", "set", "br0", "up")
        for i, ns in enumerate(self.hosts, start=1):
            ip("netns", "add", ns)
            self.made.append(ns)
            ip("-n", ns, "link", "set", "lo", "up")
            # both ends are born inside our namespaces: nothing appears in the root namespace
            ip("-n", ns, "link", "add", "eth0", "type", "veth", "peer", "name", f"port{i}", "netns", self.hub)
            ip("-n", self.hub, "link", "set", f"port{i}", "master", "br0")
            ip("-n", self.hub, "link", "set", f"port{i}", "up")
            ip("-n", ns, "addr", "add", f"{self.addr[ns]}/24", "dev", "eth0")
            ip("-n", ns, "link", "set", "eth0", "up")

    def start(self, ns: str, name: str, args: list[str]) -> Role:
        role = Role(ns, name, args, self.log_dir)
        self.roles.append(role)
        return role

    def python(self, ns: str, code: str) -> subprocess.CompletedProcess:
        return subprocess.run(["ip", "netns", "exec", ns, sys.executable, "-c", code], capture_output=True, text=True, timeout=20)

    def down(self) -> None:
        for role in self.roles:
            role.kill_group()
        for ns in reversed(self.made):  # deleting a namespace deletes its end of each veth pair
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=20)


@pytest.fixture
def lan(tmp_path):
    why = _why_not()
    if why:
        pytest.skip(why)
    net = Lan(3, tmp_path)
    try:
        net.up()
        yield net
    finally:
        net.down()
    left = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert not any(ns in left for ns in net.made), f"namespaces left behind: {left}"


@pytest.fixture(scope="module")
def sim_runs(tmp_path_factory):
    from licm_swarm.scenarios import resolve
    from licm_swarm.supervisor.sim import run_sim

    root = tmp_path_factory.mktemp("sim")
    for shape in ("triangle", "hexagon"):
        assert run_sim(resolve(shape), root / shape, plots=False, echo=lambda *_: None) == 0
    return root


def last_tick(csv_path: Path) -> int:
    try:
        with open(csv_path, "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - 400))
            rows = f.read().decode(errors="replace").splitlines()
    except OSError:
        return -1
    for row in reversed(rows[1:]):
        head = row.split(",", 1)[0]
        if head.isdigit():
            return int(head)
    return -1


def events(run_dir: Path, kind: str) -> list[dict]:
    rows = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines() if line.strip()]
    return [e for e in rows if e["kind"] == kind]


def run_across(lan: Lan, shape: str, out: Path, kill_agent: int | None = None, kill_after_tick: int = 100,
               secure_dir: Path | None = None) -> dict:
    """World + supervisor on host 1, agents alternating over hosts 2 and 3; returns facts for the asserts.

    ``secure_dir``: a secure run (TLS, mTLS, user/password, the world's router enforcing the access
    rules), with credentials made here for the world's address."""
    n = {"triangle": 3, "hexagon": 6}[shape]
    world_ns, *agent_hosts = lan.hosts
    proto = "tcp" if secure_dir is None else "tls"
    hub = f"{proto}/{lan.addr[world_ns]}:{PORT}"
    run_id = f"mh-{shape}-{secrets.token_hex(3)}"
    common = ["--shape", shape, "--run-id", run_id, "--wait", "30"]
    if secure_dir is not None:
        from licm_swarm import secure

        secure.init(secure_dir, run_id, n, hosts=[lan.addr[world_ns]])
        common += ["--secure", str(secure_dir)]  # each role's part holds the run key too (run.key)
    else:  # roles started by hand share one run key file (licm-swarm key FILE)
        from licm_swarm import auth

        key_file = out.parent / f"{out.name}.key"
        auth.write_key_file(key_file)
        common += ["--key-file", str(key_file)]
    t0 = time.monotonic()
    world = lan.start(world_ns, "world", ["world", *common, "--mode", "router", "--listen", f"{proto}/0.0.0.0:{PORT}"])
    where = {i: agent_hosts[(i - 1) % len(agent_hosts)] for i in range(1, n + 1)}
    agents = {i: lan.start(where[i], f"agent-{i}", ["agent", "--id", str(i), *common, "--mode", "client", "--connect", hub])
              for i in range(1, n + 1)}
    sup = lan.start(world_ns, "supervisor", ["supervise", *common, "--mode", "client", "--connect", hub,
                                             "--out", str(out), "--quiet", "--no-plots"])

    # the hosts really are apart: from an agent's host the router is reachable only by its address
    probe = "import socket, sys; socket.create_connection((sys.argv[1], %d), 2).close()" % PORT
    assert wait_for(lambda: lan.python(world_ns, probe.replace("sys.argv[1]", "'127.0.0.1'")).returncode == 0, timeout=30), world.log()
    other = agent_hosts[0]
    assert wait_for(lambda: lan.python(other, probe.replace("sys.argv[1]", f"'{lan.addr[world_ns]}'")).returncode == 0, timeout=10)
    refused = lan.python(other, probe.replace("sys.argv[1]", "'127.0.0.1'"))
    assert refused.returncode != 0 and "ConnectionRefused" in refused.stderr, "an agent host shares the world's loopback"
    intruder = None
    if secure_dir is not None:  # from an agent's host, a Zenoh client without credentials cannot open a session
        plain = ("import json, zenoh; c = zenoh.Config(); c.insert_json5('mode', '\"client\"'); "
                 "c.insert_json5('scouting/multicast/enabled', 'false'); c.insert_json5('connect/timeout_ms', '1000'); "
                 f"c.insert_json5('connect/endpoints', json.dumps(['tcp/{lan.addr[world_ns]}:{PORT}'])); "
                 "c.insert_json5('connect/exit_on_failure', 'true'); zenoh.open(c)")
        intruder = lan.python(other, plain).returncode

    killed_at = None
    if kill_agent is not None:
        assert wait_for(lambda: last_tick(out / "trajectory.csv") >= kill_after_tick or sup.popen.poll() is not None,
                        timeout=45, interval=0.01), sup.log()
        assert sup.popen.poll() is None, "the run ended before the kill"
        killed_at = last_tick(out / "trajectory.csv")
        os.kill(agents[kill_agent].pid, signal.SIGKILL)
        agents[kill_agent].popen.wait(timeout=5)

    try:
        code = sup.popen.wait(timeout=60)
    except subprocess.TimeoutExpired:
        pytest.fail("the supervisor did not finish in 60 s:\n" + sup.log())
    wall = time.monotonic() - t0
    roles = [world, *agents.values()]
    # after the supervisor's stop every role exits by itself
    assert wait_for(lambda: all(r.popen.poll() is not None for r in roles), timeout=15), \
        [r.name for r in roles if r.popen.poll() is None]
    assert not any(pid_alive(r.pid) for r in roles)
    codes = {r.name: r.popen.returncode for r in roles}
    return {"code": code, "log": sup.log(), "wall_s": wall, "killed_at": killed_at, "codes": codes, "where": where,
            "intruder": intruder}


def summary(shape: str, m: dict, facts: dict) -> str:
    keys = ["arrived", "ticks", "final_target_distance", "formation_error_max", "collisions", "incidental_loss",
            "injected_loss", "sent", "delivered", "up_to_first_tick_s"]
    parts = [f"{k}={m.get(k)}" for k in keys] + [f"ticks_per_s={m['world'].get('ticks_per_s')}", f"wall_s={facts['wall_s']:.2f}"]
    return f"multihost {shape}: " + " ".join(parts)


@pytest.mark.parametrize("shape", ["triangle", "hexagon"])
def test_paper_shape_across_namespaces_arrives_as_on_one_machine(lan, tmp_path, shape, sim_runs):
    out = tmp_path / shape
    facts = run_across(lan, shape, out)
    assert facts["code"] == 0, facts["log"]
    assert set(facts["where"].values()) == set(lan.hosts[1:]), "agents must be spread over two hosts"
    assert all(c == 0 for c in facts["codes"].values()), facts["codes"]
    m = json.loads((out / "metrics.json").read_text())
    print(summary(shape, m, facts))
    assert m["complete"] and m["arrived"] and m["ticks"] <= 800
    assert m["final_target_distance"] <= 0.2
    assert m["formation_error_max"] <= 0.1
    assert m["collisions"] == 0
    assert m["incidental_loss"] == 0 and m["injected_loss"] == 0 and m["sent"] > 0 and m["delivered"] == m["sent"]
    assert m["topology"] == "attached"
    # lockstep over a real network is still the in-process engine, to 1e-9
    q, q_sim = trajectory(out), trajectory(sim_runs / shape)
    assert q.shape == q_sim.shape and np.max(np.abs(q - q_sim)) <= 1e-9


def test_killed_agent_on_another_host_is_detected_and_the_rest_arrive(lan, tmp_path):
    out = tmp_path / "kill2"
    facts = run_across(lan, "hexagon", out, kill_agent=2, kill_after_tick=100)
    assert facts["code"] == 0, facts["log"]
    assert facts["codes"]["agent-2"] == -signal.SIGKILL
    assert all(c == 0 for name, c in facts["codes"].items() if name != "agent-2"), facts["codes"]
    m = json.loads((out / "metrics.json").read_text())
    print(summary("hexagon, agent 2 killed", m, facts))
    assert m["complete"] and m["arrived"] and m["ticks"] <= 800
    assert m["alive"] == [1, 3, 4, 5, 6]
    assert m["collisions"] == 0 and m["formation_error_max"] <= 0.1
    assert m["injected_loss"] == 0
    # as on one machine, nothing is lost by accident but the broadcasts to agent 2 of the tick it died in
    lost = [(link["sender"], link["receiver"], link["incidental_loss"]) for link in m["links"] if link["incidental_loss"]]
    assert all(receiver == 2 and count <= 1 for _, receiver, count in lost), lost
    downs = [e for e in events(out, "agent_down") if e["agent"] == 2]
    by = {e["by"] for e in downs}
    assert by and by <= {"world", "supervisor"} and "world" in by, downs
    noticed = min(e["tick"] for e in downs if e["by"] == "world")
    # the tick the kill landed in, as the world saw it: the first from which agent 2's commands (the
    # receipts of its rx) confirm nothing its neighbours sent. The test's own view of the run, the
    # trajectory file, lags the world by the telemetry's and the file's batches (tens of ticks)
    with np.load(out / "links.npz") as links:
        ticks, delivered, in_range = links["tick"], links["delivered"], links["in_range"]
    silent = [int(t) for t, d, r in zip(ticks, delivered, in_range) if t >= facts["killed_at"] and r[:, 1].any() and not d[:, 1].any()]
    assert silent, "agent 2 never stopped answering"
    died = silent[0]
    print(f"multihost kill: killed after tick {facts['killed_at']} (the trajectory file), its last command for tick {died - 1}, "
          f"world noticed at tick {noticed}, detected by {sorted(by)}")
    assert facts["killed_at"] <= died <= noticed <= died + 20
    # from the tick the world noticed, agent 2's body stays where it stopped
    q = trajectory(out)
    assert np.all(q[noticed:, 1] == q[noticed, 1])


def test_secure_run_across_namespaces_equals_sim(lan, tmp_path, sim_runs):
    """The same over TLS with every role authenticated and the access rules on: still the engine to 1e-9."""
    out = tmp_path / "secure-hexagon"
    facts = run_across(lan, "hexagon", out, secure_dir=tmp_path / "creds")
    assert facts["code"] == 0, facts["log"]
    assert all(c == 0 for c in facts["codes"].values()), facts["codes"]
    m = json.loads((out / "metrics.json").read_text())
    print(summary("hexagon, secure", m, facts))
    assert m["secure"] is True and m["topology"] == "attached"
    assert m["complete"] and m["arrived"] and m["incidental_loss"] == 0 and m["delivered"] == m["sent"] > 0
    q, q_sim = trajectory(out), trajectory(sim_runs / "hexagon")
    assert q.shape == q_sim.shape and np.max(np.abs(q - q_sim)) <= 1e-9
    assert facts["intruder"] is not None and facts["intruder"] != 0, "a client without credentials joined the secure run"
