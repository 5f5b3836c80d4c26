"""``licm-swarm up``: the paper's scenarios through 1 world + N agent OS processes over real Zenoh."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from tests.e2e.conftest import kill_process_group, pid_alive, read_json, trajectory, wait_for

PAPER = ["triangle", "square", "hexagon"]


@pytest.fixture(scope="module")
def sim_runs(tmp_path_factory):
    """The in-process engine's run of each paper shape, the reference for the emulator."""
    from licm_swarm.scenarios import resolve
    from licm_swarm.supervisor.sim import run_sim

    root = tmp_path_factory.mktemp("sim")
    for shape in PAPER:
        assert run_sim(resolve(shape), root / shape, plots=False, echo=lambda *_: None) == 0
    return root


@pytest.mark.parametrize("shape", PAPER)
def test_up_paper_shape_matches_sim_with_real_processes(shape, start, tmp_path, sim_runs):
    out = tmp_path / shape
    proc = start(["up", "--shape", shape, "--out", str(out), "--quiet", "--no-plots"])
    procs = wait_for(lambda: read_json(out / "processes.json"), timeout=30)
    assert procs, "processes.json never appeared"
    pids = [procs["world"], *procs["agents"].values()]
    n = {"triangle": 3, "square": 4, "hexagon": 6}[shape]
    assert len(pids) == n + 1 and len(set(pids)) == n + 1 and procs["supervisor"] not in pids
    # while the run goes, every one of them is a live OS process, forked by the launcher
    assert wait_for(lambda: (out / "trajectory.csv").stat().st_size > 200, timeout=30)
    assert all(pid_alive(p) for p in pids)
    assert procs["launcher"] not in (*pids, procs["supervisor"]) and procs["topology"] == "peer"
    parents = {int(open(f"/proc/{p}/stat").read().rsplit(")", 1)[1].split()[1]) for p in pids}
    assert parents == {procs["launcher"]}
    code, stdout, stderr = proc.wait()
    assert code == 0, stderr
    assert wait_for(lambda: not any(pid_alive(p) for p in pids), timeout=5), "children outlived the run"

    m = json.loads((out / "metrics.json").read_text())
    assert m["complete"] and m["arrived"] and m["ticks"] <= 800
    assert m["final_target_distance"] <= 0.2
    assert m["formation_error_max"] <= 0.1
    assert m["collisions"] == 0 and m["min_obstacle_clearance"] >= 0.1 and m["min_agent_separation"] >= 0.2
    # lockstep on loopback loses nothing by accident
    assert m["incidental_loss"] == 0 and m["injected_loss"] == 0 and m["sent"] > 0 and m["delivered"] == m["sent"]
    # lockstep with the ideal channel is the in-process engine, to 1e-9
    q_up, q_sim = trajectory(out), trajectory(sim_runs / shape)
    assert q_up.shape == q_sim.shape
    assert np.max(np.abs(q_up - q_sim)) <= 1e-9
    # the transit figures are the same for both, and they hold the formation on the way
    m_sim = json.loads((sim_runs / shape / "metrics.json").read_text())
    for key in ("transit_window", "apf_active_agent_ticks", "arrival_tick", "goal"):
        assert m[key] == m_sim[key], key
    for key in ("transit_formation_error_max", "transit_formation_error_rms"):
        assert abs(m[key] - m_sim[key]) <= 1e-9, key
    assert m["transit_formation_error_max"] <= 0.3 and m["transit_formation_error_rms"] <= 0.2
    with np.load(out / "trajectory.npz") as z_up, np.load(sim_runs / shape / "trajectory.npz") as z_sim:
        for key in ("formation_error", "leader_distance", "goal"):
            assert z_up[key].shape == z_sim[key].shape == (len(q_up),) + z_sim[key].shape[1:], key
            assert np.max(np.abs(z_up[key] - z_sim[key])) <= 1e-9, key
        np.testing.assert_array_equal(z_up["apf_active"], z_sim["apf_active"])
    links = (out / "links.csv").read_text().splitlines()
    assert links[0].startswith("sender,receiver") and len(links) == 1 + n * (n - 1)


def test_range_limited_delivery_is_real(start, tmp_path):
    """With rho_com shorter than some pairwise distances, only pairs within range get each other's poses."""
    out = tmp_path / "range"
    code, _, err = start(["up", "--shape", "hexagon", "--set", "limits.rho_com=2.5", "--set", "stop.k_max=150",
                          "--out", str(out), "--quiet", "--no-plots"]).wait()
    assert code == (0 if json.loads((out / "metrics.json").read_text())["arrived"] else 1), err  # 1: completed, not arrived
    with np.load(out / "links.npz") as z:
        ticks, delivered, in_range = z["tick"], z["delivered"], z["in_range"]
    q = trajectory(out)
    assert len(ticks) == len(q)
    dist = np.linalg.norm(q[:, :, None, :] - q[:, None, :, :], axis=3)  # (K, N, N) at the broadcast's tick
    far = dist > 2.5
    near = (dist <= 2.5) & ~np.eye(q.shape[1], dtype=bool)[None]
    assert far[:-1].any() and near[:-1].any(), "the scenario must have pairs both in and out of range"
    # delay 0: a delivery at tick k carries the tick-k broadcast
    assert not (delivered[:-1].astype(bool) & far[:-1]).any(), "a pose crossed more than rho_com"
    assert (delivered[:-1].astype(bool) == near[:-1]).all(), "a pair within range missed a pose"
    assert (in_range[:-1] == near[:-1]).all()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGHUP], ids=["ctrl-c", "hangup"])
def test_ctrl_c_stops_everything_and_leaves_a_partial_run(start, tmp_path, sig):
    out = tmp_path / "interrupted"
    proc = start(["up", "--shape", "hexagon", "--clock", "realtime", "--rate", "20", "--out", str(out), "--quiet", "--no-plots"])
    procs = wait_for(lambda: read_json(out / "processes.json"), timeout=30)
    assert procs
    pids = [procs["world"], *procs["agents"].values()]
    assert wait_for(lambda: sum(1 for _ in open(out / "trajectory.csv")) > 6 * 10, timeout=30), "the run never started"
    proc.popen.send_signal(sig)
    t0 = time.monotonic()
    gone = wait_for(lambda: not any(pid_alive(p) for p in pids), timeout=3.0)
    elapsed = time.monotonic() - t0
    assert gone, f"children still alive {elapsed:.1f} s after {sig.name}"
    code, _, _ = proc.wait(timeout=30)
    assert code != 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["complete"] is False and m["reason"] == f"interrupted ({sig.name})"
    assert 10 <= m["ticks"] < 486
    q = trajectory(out)
    assert q.shape[1] == 6 and len(q) >= 10
    rows = (out / "trajectory.csv").read_text().splitlines()
    assert rows[0].startswith("tick,agent,x,y") and len(rows) > 60


def test_polygon_24_completes(run_cli, tmp_path):
    out = tmp_path / "p24"
    code, _, err = run_cli(["up", "--shape", "polygon", "--agents", "24", "--set", "stop.k_max=300", "--out", str(out), "--quiet",
                            "--no-plots"])
    assert code == (0 if json.loads((out / "metrics.json").read_text())["arrived"] else 1), err  # 1: completed, not arrived
    m = json.loads((out / "metrics.json").read_text())
    assert m["complete"] and m["ticks"] > 0 and len(m["processes"]) == 25
    assert m["incidental_loss"] == 0
    assert m["topology"] == "peer" and m["topology_asked"] == "auto"


def test_a_large_run_takes_the_router_by_default(run_cli, tmp_path):
    out = tmp_path / "p50"
    code, _, err = run_cli(["up", "--shape", "polygon", "--agents", "50", "--set", "stop.k_max=20", "--out", str(out), "--quiet",
                            "--no-plots"])
    assert code == 1, err  # completed at k_max: a generated polygon starts 23 from the target
    m = json.loads((out / "metrics.json").read_text())
    assert m["topology"] == "router" and m["topology_asked"] == "auto"
    assert m["complete"] and m["ticks"] == 20 and m["reason"] == "k_max" and m["incidental_loss"] == 0


def test_up_with_its_figures_leaves_nothing_in_the_temp_dir(tmp_path):
    """The supervisor's spills live in the run directory and go with the run: the temp dir is as it was.
    Through the ``licm-swarm`` command's own entry point, whose exit skips the final collection."""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    (tmp / "someone-elses").write_text("x")
    before = sorted(p.name for p in tmp.iterdir())
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "licm_swarm", "up", "--shape", "triangle", "--out", str(out), "--quiet"],
                            cwd=tmp_path, env={**os.environ, "TMPDIR": str(tmp)}, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            stdin=subprocess.DEVNULL, text=True, start_new_session=True)
    try:
        _, stderr = proc.communicate(timeout=120)
    finally:
        kill_process_group(proc)
    assert proc.returncode == 0, stderr
    assert (out / "paths.png").exists() and (out / "links.npz").exists()
    assert sorted(p.name for p in tmp.iterdir()) == before
    assert not (out / ".spill").exists()
