"""Every run tells the truth (issue 12), through the real CLI: one-line errors that name the flag
(exit 2), faults that cannot happen refused, ``--out``/``--force``, ``sim`` and ``supervise``
refusing what they cannot carry out, exit codes 0/1/2/3, the progress line, roles that say what
they wait for, and a restart under the lockstep clock."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest

from licm_swarm import auth
from licm_swarm.zsession import free_port
from tests.e2e.conftest import CLI, kill_process_group, trajectory

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(autouse=True)
def run_key(tmp_path, monkeypatch) -> Path:
    """Roles started by hand share one run key file (``licm-swarm key FILE``), here through the
    environment (``LICM_KEY_FILE``) that every command of a test inherits."""
    path = tmp_path / "run.key"
    auth.write_key_file(path)
    monkeypatch.setenv(auth.ENV_KEY_FILE, str(path))
    return path


def test_a_role_without_the_run_key_refuses_in_one_line(tmp_path, monkeypatch, run_key):
    monkeypatch.delenv(auth.ENV_KEY_FILE)
    cmds = [["world", "--shape", "triangle"], ["agent", "--id", "1", "--shape", "triangle"],
            ["supervise", "--shape", "triangle", "--connect", "tcp/127.0.0.1:9"],
            ["world", "--shape", "triangle", "--key-file", str(tmp_path / "missing.key")]]
    for code, _, stderr in run_all(cmds, tmp_path):
        assert code == 2 and stderr.count("\n") == 1 and ("no run key" in stderr or "cannot read" in stderr), stderr
        assert "Traceback" not in stderr
    run_key.chmod(0o644)  # a key others can read is refused, and never printed
    code, _, stderr = run_all([["world", "--shape", "triangle", "--key-file", str(run_key)]], tmp_path)[0]
    assert code == 2 and "chmod 600" in stderr and run_key.read_text().strip() not in stderr


def events(run_dir: Path, kind: str) -> list[dict]:
    rows = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines() if line.strip()]
    return [e for e in rows if e["kind"] == kind]


def run_all(commands: list[list[str]], cwd: Path, timeout: float = 60) -> list[tuple[int, str, str]]:
    """Run several ``licm-swarm`` commands at once (each in its own process group); their (code, stdout, stderr)."""
    procs = [subprocess.Popen([*CLI, *c], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
                              text=True, start_new_session=True) for c in commands]
    try:
        out = []
        for p in procs:
            stdout, stderr = p.communicate(timeout=timeout)
            out.append((p.returncode, stdout, stderr))
        return out
    finally:
        for p in procs:
            kill_process_group(p)


# ------------------------------------------------------------------------------------------
# bad input: one line naming the flag, exit 2, nothing started, nothing written


@pytest.fixture
def old_run(tmp_path: Path) -> Path:
    d = tmp_path / "old-run"
    d.mkdir()
    (d / "scenario.json").write_text("{}")
    (d / "paths.png").write_bytes(b"old figure")
    return d


def bad_inputs(tmp_path: Path, old_run: Path) -> list[tuple[list[str], list[str]]]:
    (tmp_path / "a-file").write_text("x")
    return [
        (["up", "--out", "/proc/nope"], ["--out /proc/nope", "cannot create"]),
        (["up", "--out", str(tmp_path / "a-file")], ["--out", "a-file", "not a directory"]),
        (["up", "--out", str(old_run)], ["--out", "not empty", "--force"]),
        (["sim", "--out", str(old_run)], ["--out", "not empty", "--force"]),
        (["sweep", "--out", str(old_run)], ["--out", "not empty", "--force"]),
        (["up", "--out", str(tmp_path)], ["--out", "not empty"]),  # not a run dir: refused even with --force below
        (["up", "--force", "--out", str(tmp_path)], ["--out", "not a run directory"]),
        (["world", "--mode", "bogus"], ["--mode bogus", "peer, client or router"]),
        (["world", "--connect", "bogus"], ["--connect bogus", "PROTOCOL/ADDRESS"]),
        (["agent", "--id", "1", "--connect", "tcp/10.0.0.1"], ["--connect tcp/10.0.0.1", "HOST:PORT"]),
        (["supervise", "--listen", "xyz/1.2.3.4:5"], ["--listen xyz/1.2.3.4:5", "unknown protocol"]),
        (["router", "--listen", "bogus"], ["--listen bogus"]),
        (["supervise", "--wait", "0"], ["--wait 0"]),
        (["up", "--delay", "-1"], ["--delay '-1'", ">= 0"]),
        (["up", "--rate", "0"], ["--rate 0", "> 0"]),
        (["up", "--jitter", "-3"], ["--jitter -3", ">= 0"]),
        (["up", "--loss", "-0.1"], ["--loss '-0.1'", ">= 0"]),
        (["up", "--clock", "sometimes"], ["--clock sometimes", "lockstep or realtime"]),
        (["up", "--set", "clock.rate_hz=0"], ["--set clock.rate_hz=0"]),
        (["up", "--set", "colour.hue=1"], ["--set colour.hue=1", "colour: unknown key"]),
        (["sim", "--set", "gains.hue=1"], ["--set gains.hue=1", "unknown key"]),
        (["up", "--restart-after", "0", "--kill", "2@5"], ["--restart-after 0", ">= 1"]),
        (["up", "--restart-after", "5"], ["--restart-after 5", "no --kill"]),
        (["sweep", "--parallel", "-2"], ["--parallel -2"]),
        # faults that cannot happen
        (["up", "--kill", "1@10000"], ["--kill '1@10000'", "stop.k_max = 800"]),
        (["up", "--freeze", "2@800:1s"], ["--freeze '2@800:1s'", "stop.k_max = 800"]),
        (["up", "--loss", "0.2@900:950"], ["--loss '0.2@900:950'", "stop.k_max = 800"]),
        (["up", "--set", "stop.k_max=100", "--partition", "1@100:120"], ["--partition '1@100:120'", "stop.k_max = 100"]),
        (["up", "--kill", "2@700", "--restart-after", "100"], ["--kill '2@700'", "restart", "stop.k_max = 800"]),
        (["up", "--kill", "9@10"], ["--kill '9@10'", "agent 9 not in 1..3"]),
        (["up", "--partition", "1,5@3:9"], ["--partition '1,5@3:9'", "agent 5 not in 1..3"]),
        (["up", "--shape", "square", "--freeze", "7@10:1s"], ["--freeze '7@10:1s'", "agent 7 not in 1..4"]),
    ]


def test_bad_input_is_one_line_naming_the_flag_exit_2(tmp_path, old_run):
    cases = bad_inputs(tmp_path, old_run)
    before = sorted(p.name for p in tmp_path.iterdir())
    results = run_all([args for args, _ in cases], tmp_path)
    for (args, needles), (code, stdout, stderr) in zip(cases, results):
        assert code == 2, (args, code, stdout, stderr)
        assert stdout == "" and stderr.count("\n") == 1 and stderr.startswith("licm-swarm: error: "), (args, stderr)
        for needle in needles:
            assert needle in stderr, (args, needle, stderr)
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no run directory, nothing else
    assert sorted(p.name for p in old_run.iterdir()) == ["paths.png", "scenario.json"]  # the old run untouched


def test_force_replaces_an_old_run_and_exit_codes_of_sim(tmp_path, old_run):
    (old_run / "logs").mkdir()
    (old_run / "logs" / "agent-1.log").write_text("old")
    (old_run / "notes.txt").write_text("mine")
    short = tmp_path / "short"
    (ok, out_ok, err_ok), (short_code, out_short, _) = run_all([
        ["sim", "--shape", "triangle", "--out", str(old_run), "--force", "--no-plots"],
        ["sim", "--shape", "triangle", "--set", "stop.k_max=50", "--out", str(short), "--no-plots"],
    ], tmp_path)
    assert ok == 0, err_ok  # arrived
    names = sorted(p.name for p in old_run.iterdir())
    assert "paths.png" not in names and "logs" not in names  # nothing of the old run beside the new data
    assert "notes.txt" in names and "metrics.json" in names  # what is not a run's file stays
    assert json.loads((old_run / "metrics.json").read_text())["arrived"] is True
    assert short_code == 1 and "not arrived: k_max" in out_short  # completed, did not arrive


# ------------------------------------------------------------------------------------------
# what a command cannot carry out is refused, not silently dropped


def scenario_with_faults(tmp_path: Path, faults: list[dict]) -> Path:
    res = subprocess.run([*CLI, "validate", str(REPO / "configs/triangle.toml")], capture_output=True, text=True, check=True)
    data = json.loads(res.stdout)
    data["faults"] = faults
    path = tmp_path / "run" / "scenario.json"
    path.parent.mkdir()
    path.write_text(json.dumps(data))
    return path


def test_sim_and_supervise_refuse_faults_they_cannot_carry_out(tmp_path):
    channel = scenario_with_faults(tmp_path, [{"kind": "loss", "p": 0.2, "start": 10}, {"kind": "crash", "target": "2", "start": 100}])
    process = channel.parent.parent / "process.json"
    freeze = {"kind": "freeze", "target": "1", "start": 5, "duration_s": 1.0}
    process.write_text(json.dumps({**json.loads(channel.read_text()), "faults": [freeze]}))
    late = channel.parent.parent / "late.json"
    late.write_text(json.dumps({**json.loads(channel.read_text()), "faults": [{"kind": "delay", "ticks": 2, "start": 800}]}))
    (sim, _, sim_err), (sup, _, sup_err), (late_code, _, late_err) = run_all([
        ["sim", "--config", str(channel), "--out", str(tmp_path / "sim")],
        ["supervise", "--config", str(process), "--connect", "tcp/127.0.0.1:9", "--out", str(tmp_path / "sup")],
        ["up", "--config", str(late), "--out", str(tmp_path / "late")],
    ], tmp_path)
    assert sim == 2 and sim_err.count("\n") == 1, sim_err
    assert "faults[0] (loss 0.2@10)" in sim_err and "faults[1] (crash 2@100)" in sim_err and "licm-swarm up --config" in sim_err
    assert sup == 2 and sup_err.count("\n") == 1 and "supervise" in sup_err and "faults[0] (freeze 1@5)" in sup_err, sup_err
    assert late_code == 2 and "faults[0]" in late_err and "stop.k_max = 800" in late_err, late_err
    assert not any((tmp_path / d).exists() for d in ("sim", "sup", "late"))


# ------------------------------------------------------------------------------------------
# roles started by hand: they say what they do; no network, exit 3 and no run directory


def test_roles_that_cannot_connect_exit_3_and_supervise_leaves_no_run_dir(tmp_path):
    dead = f"tcp/127.0.0.1:{free_port()}"
    cmds = [
        ["world", "--mode", "client", "--connect", dead, "--wait", "1"],
        ["agent", "--id", "2", "--mode", "client", "--connect", dead, "--wait", "1"],
        ["supervise", "--connect", dead, "--wait", "1", "--out", str(tmp_path / "never")],
        # connected (a lone peer), but no role ever comes up: the run never started either
        ["supervise", "--mode", "peer", "--wait", "1", "--out", str(tmp_path / "alone")],
    ]
    for (code, stdout, stderr), who in zip(run_all(cmds, tmp_path), ["world", "agent 2", "supervise", "supervise"]):
        assert code == 3, (who, code, stdout, stderr)
        assert f"licm-swarm {who}: starting" in stderr, stderr
        assert "Traceback" not in stderr and ".rs:" not in stderr, stderr
        assert stdout == "" or "arrived=" not in stdout  # no summary of a run that never was
    assert "cannot connect to " + dead in run_all(cmds[:1], tmp_path)[0][2]
    assert not (tmp_path / "never").exists() and not (tmp_path / "alone").exists()


def test_roles_by_hand_say_when_they_start_connect_and_what_they_wait_for(tmp_path):
    port = free_port()
    hub, run = f"tcp/127.0.0.1:{port}", "truth"
    common = ["--shape", "triangle", "--run-id", run]
    roles = [subprocess.Popen([*CLI, *args], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
                              text=True, start_new_session=True)
             for args in [["world", *common, "--mode", "router", "--listen", hub]]
             + [["agent", "--id", str(i), *common, "--mode", "client", "--connect", hub] for i in (1, 2, 3)]]
    try:
        code, stdout, stderr = run_all([["supervise", *common, "--connect", hub, "--out", str(tmp_path / "run"), "--no-plots"]],
                                       tmp_path, timeout=120)[0]
        assert code == 0, stderr  # arrived
        assert "licm-swarm supervise: connected to " + hub in stderr and "waiting for the world's and agents 1..3" in stderr
        assert "the world and 3 agents are up; starting the run" in stdout
        logs = [p.communicate(timeout=30)[1] for p in roles]
    finally:
        for p in roles:
            kill_process_group(p)
    world, *agents = logs
    assert "licm-swarm world: starting, Zenoh router, listening on " + hub in world
    assert "waiting for the supervisor's start and agents 1..3" in world
    for i, log in enumerate(agents, 1):
        assert f"licm-swarm agent {i}: starting, Zenoh client, connecting to {hub}" in log
        assert f"licm-swarm agent {i}: connected to {hub}; waiting for the world's ticks" in log
    assert [p.returncode for p in roles] == [0, 0, 0, 0]


# ------------------------------------------------------------------------------------------
# a restart under the lockstep clock; the progress line; exit code 1


PROGRESS = re.compile(r"^tick (\d+)  alive (\d+)/(\d+)  form\. err ")


def progress_lines(stdout: str) -> list[str]:
    return [line for line in stdout.splitlines() if PROGRESS.match(line)]


def test_restart_under_lockstep_rejoins_from_the_true_pose(tmp_path):
    out = tmp_path / "restart"
    code, stdout, stderr = run_all([["up", "--shape", "square", "--kill", "2@100", "--restart-after", "50", "--out", str(out),
                                     "--no-plots"]], tmp_path, timeout=180)[0]
    assert code == 0, stdout + stderr  # arrived
    m = json.loads((out / "metrics.json").read_text())
    assert m["clock"] == "lockstep" and m["arrived"] and 2 in m["alive"], m
    (restart,) = events(out, "restart")
    assert restart["agent"] == 2 and restart["tick"] >= 150
    down = [e["tick"] for e in events(out, "agent_down") if e["agent"] == 2 and e["by"] == "world"]
    up = [e["tick"] for e in events(out, "agent_up") if e["agent"] == 2 and e["by"] == "world"]
    assert down and up and up[0] >= down[0] + 50, (down, up)
    assert len([k for k in m["exit_codes"] if k.startswith("agent-2/")]) == 2  # two processes of agent 2
    q = trajectory(out)[:, 1]
    with np.load(out / "trajectory.npz") as z:
        alive = z["alive"][:, 1].astype(bool)
    back = int(np.flatnonzero(~alive)[-1]) + 1  # the first tick alive again
    assert not alive[down[0]:back].any() and alive[back:].all(), (down, up, back)
    assert np.all(q[down[0]:back + 1] == q[down[0]]), (down, back)  # the body stayed; the new process starts from it
    assert np.linalg.norm(q[back + 10] - q[back]) > 0.2, q[back:back + 11]  # and moves on
    assert np.linalg.norm(np.diff(q, axis=0), axis=1).max() <= 0.1 + 1e-9  # no jump anywhere
    # progress (stdout is not a terminal): one line every 100 ticks, under 80 columns
    lines = progress_lines(stdout)
    assert [int(PROGRESS.match(line).group(1)) for line in lines] == list(range(100, m["ticks"] + 1, 100)), lines
    assert all(len(line) < 80 for line in lines) and lines[-1].split("  ")[1] == "alive 4/4"


def test_progress_shows_no_provisional_incidental_loss_and_k_max_exits_1(tmp_path):
    out = tmp_path / "jitter"
    code, stdout, stderr = run_all([["up", "--shape", "triangle", "--jitter", "3", "--set", "stop.k_max=250", "--out", str(out),
                                     "--no-plots"]], tmp_path, timeout=180)[0]
    assert code == 1, stdout + stderr  # completed at k_max: did not arrive
    m = json.loads((out / "metrics.json").read_text())
    assert m["complete"] and m["reason"] == "k_max" and not m["arrived"]
    lines = progress_lines(stdout)
    assert [int(PROGRESS.match(line).group(1)) for line in lines] == [100, 200]
    assert not any("incidental" in line for line in lines) and all(len(line) < 80 for line in lines)
    shown = [int(line.split("injected loss ")[1].split()[0]) for line in lines]
    assert shown == sorted(shown) and shown[-1] <= m["injected_loss"]
    assert "not arrived: k_max" in stdout


def test_a_delay_beyond_stale_after_is_warned_about_and_the_run_is_not_arrived(run_cli, tmp_path):
    # every neighbour's pose arrives stale: the followers stop, the leader reaches the target
    # alone; before, this run said arrived=True with a formation error of 23.7
    out = tmp_path / "stale"
    code, stdout, stderr = run_cli(["up", "--shape", "triangle", "--delay", "6", "--set", "stop.k_max=150", "--out", str(out),
                                    "--quiet", "--no-plots"])
    assert code == 1, stderr
    assert "warning: faults[0] (delay from tick 0): a delay of 6 ticks is more than channel.stale_after = 5" in stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["complete"] and not m["arrived"] and m["reason"] == "k_max" and m["formation_error_max"] > 1.0
    assert "arrived=False" in stdout


def test_roles_running_another_scenario_are_refused_with_one_line_naming_both(tmp_path):
    # the world and the supervisor run the paper's triangle, agent 2 a triangle with another gain
    port = free_port()
    hub, run = f"tcp/127.0.0.1:{port}", "mismatch"
    common = ["--shape", "triangle", "--run-id", run]
    odd = ["--set", "gains.epsilon=0.3"]
    roles = [subprocess.Popen([*CLI, *args], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
                              text=True, start_new_session=True)
             for args in [["world", *common, "--mode", "router", "--listen", hub]]
             + [["agent", "--id", str(i), *common, *(odd if i == 2 else []), "--mode", "client", "--connect", hub] for i in (1, 2, 3)]]
    try:
        code, stdout, stderr = run_all([["supervise", *common, "--connect", hub, "--out", str(tmp_path / "run"), "--no-plots"]],
                                       tmp_path, timeout=120)[0]
        logs = [p.communicate(timeout=30)[1] for p in roles]
    finally:
        for p in roles:
            kill_process_group(p)
    world, *agents = logs
    # whoever sees the mismatch first refuses (the world as agent 2 comes up, agent 2 as it sees the
    # world, the supervisor when every token is up) and lingers so that the others can say so too;
    # a role stopped by a refusal ends without checking. Every refusal names both scenarios' seals.
    refusals = {name: [line for line in text.splitlines() if "refused" in line]
                for name, text in (("world", world), ("agent 2", agents[1]), ("supervisor", stderr))}
    # (under load the supervisor may see every token first, refuse, and stop the others unchecked)
    assert any(refusals.values()), refusals
    for lines in refusals.values():
        assert len(lines) <= 1, lines
        for line in lines:
            assert "runs scenario 'triangle' (seal " in line and "but this " in line and "(seal " in line.split("but this ")[1], line
    assert not refusals["world"] or roles[0].returncode == 2
    assert not refusals["agent 2"] or roles[2].returncode == 2
    assert code in (2, 3), stderr  # supervise: refused (2), or the roles were gone before it looked (3)
    assert (code == 2) == bool(refusals["supervisor"])
    assert not (tmp_path / "run").exists()  # the run never started


def test_gains_that_leave_the_unit_circle_are_warned_and_the_cycle_is_the_verdict(tmp_path):
    # a pentagon whose leader is linked to all: kappa 0.4 x degree 4 = 1.6, given explicitly
    edges = "agents.edges=[[1,2],[2,3],[3,4],[4,5],[5,1],[5,2],[5,3]]"
    config = tmp_path / "pentagon.toml"
    shape = [*CLI, "sim", "--shape", "polygon", "--agents", "5", "--set", edges, "--no-plots"]
    res = subprocess.run([*shape, "--set", "gains.kappa=0.4", "--set", "stop.k_max=700", "--out", str(tmp_path / "fixed")],
                         capture_output=True, text=True, start_new_session=True, timeout=240)
    assert res.returncode == 1
    assert "warning: gains.kappa: gain 0.4 x degree 4 x dt 1 = 1.6 at agent 5" in res.stderr
    assert "not arrived: oscillating (k_max): agent 5 reversed their step" in res.stdout
    m = json.loads((tmp_path / "fixed" / "metrics.json").read_text())
    assert m["oscillating"] == [5] and not m["graph"]["stable"] and m["graph"]["spectral_radius"] > 1
    assert m["warnings"] and m["warnings"][0].startswith("warning: gains.kappa")
    # the same graph with the law's own gains: capped by degree, stable, arrived, nothing to say
    res = subprocess.run([*shape, "--set", "stop.k_max=700", "--out", str(tmp_path / "capped")], capture_output=True, text=True,
                         start_new_session=True, timeout=240)
    assert res.returncode == 0 and "warning" not in res.stderr, res.stderr
    m = json.loads((tmp_path / "capped" / "metrics.json").read_text())
    assert m["arrived"] and m["oscillating"] == [] and m["graph"]["stable"] and m["warnings"] == []
    config.write_text((REPO / "configs/triangle.toml").read_text())
    res = subprocess.run([*CLI, "validate", str(config), "--set", "agents.adjacency=[[0,1,0],[1,0,0],[0,0,0]]"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "agents 1, 2 are linked to the leader by no chain" in res.stderr, res.stderr
