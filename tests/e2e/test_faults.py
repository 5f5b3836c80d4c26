"""Faults through real processes: loss, delay, crashed, frozen and restarted agents, leader failover, sweeps."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.stats import binom

from tests.e2e.conftest import pid_alive, read_json, trajectory, wait_for


def metrics(run_dir):
    return json.loads((run_dir / "metrics.json").read_text())


def events(run_dir, kind=None):
    rows = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines() if line.strip()]
    return [e for e in rows if kind is None or e["kind"] == kind]


def up(run_cli, out, *args):
    code, stdout, stderr = run_cli(["up", *args, "--out", str(out), "--quiet", "--no-plots"])
    return code, stdout + stderr


@pytest.mark.parametrize("p", [0.1, 0.3])
def test_measured_loss_per_link_matches_the_configured_probability(run_cli, tmp_path, p):
    out = tmp_path / f"loss{p}"
    code, text = up(run_cli, out, "--shape", "hexagon", "--loss", str(p), "--set", "stop.k_max=300")
    assert code == (0 if metrics(out)["arrived"] else 1), text  # exit 1: completed, not arrived
    m = metrics(out)
    assert m["injected_loss"] > 0 and m["incidental_loss"] == 0  # reported apart; nothing lost by accident
    assert len(m["links"]) == 30
    outside = []
    for link in m["links"]:
        n, dropped = link["sent"], link["injected_loss"]
        lo, hi = binom.interval(0.99, n, p)
        assert link["delivered"] + dropped == n
        if not lo <= dropped <= hi:
            outside.append((link["sender"], link["receiver"], dropped, n))
    # each link's drop count lies in its 99 % binomial interval (this run is seeded: reproducible)
    assert not outside, outside
    total = m["injected_loss"] / m["sent"]
    lo, hi = binom.interval(0.99, m["sent"], p)
    assert lo <= m["injected_loss"] <= hi, total


def test_agents_act_on_poses_exactly_d_ticks_old(run_cli, tmp_path):
    out = tmp_path / "delay3"
    code, text = up(run_cli, out, "--shape", "hexagon", "--delay", "3", "--set", "stop.k_max=120")
    assert code == 1, text  # completed at k_max, not arrived
    with np.load(out / "links.npz") as z:
        delivered, age = z["delivered"], z["age"]
    assert delivered[:3].sum() == 0  # nothing can arrive before the first broadcast is 3 ticks old
    ages = age[delivered.astype(bool)]
    assert len(ages) > 1000 and set(ages.tolist()) == {3}
    # ... and every in-range pair got its pose at every tick from 3 on
    assert (delivered[3:-1].sum(axis=(1, 2)) == 30).all()
    assert metrics(out)["incidental_loss"] == 0


def test_killed_follower_is_gone_detected_and_the_rest_arrive(start, tmp_path):
    out = tmp_path / "kill2"
    proc = start(["up", "--shape", "hexagon", "--kill", "2@150", "--out", str(out), "--quiet", "--no-plots"])
    procs = wait_for(lambda: read_json(out / "processes.json"), timeout=30)
    pid2, world = procs["agents"]["2"], procs["world"]
    crashed = wait_for(lambda: (out / "events.jsonl").exists() and events(out, "crash"), timeout=60)
    assert crashed and crashed[0]["agent"] == 2
    assert not pid_alive(pid2), "agent 2's process still exists after the crash"
    world_alive_after_crash = pid_alive(world)
    code, stdout, stderr = proc.wait()
    assert code == 0, stderr
    assert world_alive_after_crash
    m = metrics(out)
    assert m["arrived"] and m["complete"] and m["alive"] == [1, 3, 4, 5, 6]
    assert m["collisions"] == 0 and m["min_agent_separation"] >= 0.2  # the dead body counts
    assert m["formation_error_max"] <= 0.1
    lat = {d["by"]: d["latency_ms"] for d in m["detections"] if d["agent"] == 2}
    assert set(lat) == {"world", "supervisor", "os"} and max(lat.values()) <= 100.0, lat  # os: the exit the launcher reaped
    q = trajectory(out)
    noticed = [e["tick"] for e in events(out, "agent_down") if e["by"] == "world" and e["agent"] == 2]
    assert noticed and noticed[0] <= crashed[0]["tick"] + 3
    # from the tick the world noticed, the body stays where it stopped
    assert np.all(q[noticed[0]:, 1] == q[noticed[0], 1])


@pytest.mark.parametrize("tick", [100, 200, 250, 300])
@pytest.mark.parametrize("shape", ["triangle", "square", "hexagon"])
def test_leader_killed_failover_arrives(run_cli, tmp_path, shape, tick):
    out = tmp_path / f"{shape}-failover-{tick}"
    code, text = up(run_cli, out, "--shape", shape, "--kill", f"leader@{tick}")
    assert code == 0, text
    m = metrics(out)
    n = {"triangle": 3, "square": 4, "hexagon": 6}[shape]
    assert m["arrived"] and m["reason"] == "arrived" and m["ticks"] <= 800
    assert m["leader"] == n - 1 and n not in m["alive"]
    assert m["collisions"] == 0 and m["formation_error_max"] <= 0.05 and m["srm_triggers"] <= 2


def test_leader_killed_without_failover_says_why(run_cli, tmp_path):
    out = tmp_path / "no-failover"
    code, text = up(run_cli, out, "--shape", "square", "--kill", "leader@150", "--no-failover")
    assert code in (0, 1), text  # the run ended by its own rule, not cut short
    m = metrics(out)
    assert not m["arrived"] and m["reason"].startswith("leader lost") and m["ticks"] < 200
    assert "not arrived: leader lost" in text


def test_wreck_on_the_target_moves_the_goal_and_the_survivors_arrive(run_cli, tmp_path):
    # the hexagon's leader comes within 0.1 of the target at tick 563: killed at 548 its body lies
    # 0.6 from the target, within rho_m (killed later, the kill may come after the stop under load:
    # the supervisor kills when it sees the tick); the new leader (agent 5) heads for the nearest
    # point clear of it by rho_m, the formation is re-based on it and arrives there
    out = tmp_path / "wreck"
    code, text = up(run_cli, out, "--shape", "hexagon", "--kill", "leader@548")
    assert code == 0, text
    m = metrics(out)
    assert m["arrived"] and m["reason"] == "arrived" and m["ticks"] <= 800 and m["leader"] == 5, m
    assert m["srm_triggers"] <= 2 and m["collisions"] == 0 and m["formation_error_max"] <= 0.05
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    moved = [e for e in events if e["kind"] == "goal_moved"]
    assert len(moved) == 1, moved
    goal = np.array(moved[0]["goal"])
    body = trajectory(out)[-1, 5]  # agent 6's body
    assert np.linalg.norm(body - np.array([14.0, 14.0])) <= 1.0  # the wreck does lie on the target's field
    assert np.linalg.norm(goal - body) >= 1.0 - 1e-9 and np.linalg.norm(goal - np.array([14.0, 14.0])) <= 1.0
    assert np.linalg.norm(trajectory(out)[-1, 4] - goal) <= 0.1  # the new leader is there
    assert m["goal"] == moved[0]["goal"]


def test_frozen_follower_hits_the_deadline_then_catches_up(run_cli, tmp_path):
    out = tmp_path / "freeze"
    code, text = up(run_cli, out, "--shape", "hexagon", "--freeze", "3@50:2s", "--set", "clock.deadline_ms=200")
    assert code == 0, text
    m = metrics(out)
    late = [e["tick"] for e in events(out, "late") if e["agent"] == 3]
    resumed = events(out, "resume")
    assert events(out, "freeze") and resumed
    assert 5 <= len(late) <= 12 and min(late) >= 50  # ~2 s / 200 ms deadlines, and only during the freeze
    assert max(late) <= resumed[0]["tick"] + 2
    assert m["arrived"] and m["alive"] == [1, 2, 3, 4, 5, 6] and m["formation_error_max"] <= 0.1
    assert m["world"]["late_cmds"] == len(late)
    # what the frozen agent answered after SIGCONT is late, not lost
    assert m["late_delivered"] >= 5 * len(late) and m["late_broadcasts"] == len(late) and m["incidental_loss"] == 0


def test_killed_agent_restarts_and_rejoins(run_cli, tmp_path):
    out = tmp_path / "restart"
    # at a fixed 100 Hz the restarted process (about 0.5 s to start) is up long before the run
    # arrives, however fast lockstep ticks would go
    code, text = up(run_cli, out, "--shape", "hexagon", "--kill", "1@150", "--restart-after", "50", "--clock", "realtime", "--rate", "100")
    assert code == 0, text
    m = metrics(out)
    assert [e["tick"] for e in events(out, "restart")] == [200]
    ups = [e for e in events(out, "agent_up") if e["agent"] == 1 and e["by"] == "world"]
    assert ups and ups[0]["tick"] > 200
    assert m["arrived"] and m["alive"] == [1, 2, 3, 4, 5, 6] and m["formation_error_max"] <= 0.1
    assert len([k for k in m["exit_codes"] if k.startswith("agent-1/")]) == 2  # two processes of agent 1


def test_hexagon_with_loss_still_arrives_and_with_delay_under_the_paper_law(run_cli, tmp_path):
    # the default law copes with loss (a lost broadcast is extrapolated by the neighbour's
    # estimated velocity) ...
    out = tmp_path / "lossy"
    code, text = up(run_cli, out, "--shape", "hexagon", "--loss", "0.3")
    assert code == 0, text
    m = metrics(out)
    assert m["arrived"] and m["collisions"] == 0 and m["formation_error_max"] <= 0.05
    assert 0.2 < m["injected_loss"] / m["sent"] < 0.4
    # ... and the paper's law, whose leader never waits, arrives under loss and delay together too
    # (the default law there: test_loss_and_delay_together_settle_at_the_target)
    out = tmp_path / "lossy-delayed-paper"
    code, text = up(run_cli, out, "--shape", "hexagon", "--loss", "0.3", "--delay", "2", "--set", "control.law=paper")
    assert code == 0, text
    m = metrics(out)
    assert m["arrived"] and m["collisions"] == 0 and m["formation_error_max"] <= 0.05


def test_sweep_grid_completes_and_renders(run_cli, tmp_path):
    out = tmp_path / "sweep"
    code, stdout, stderr = run_cli(["sweep", "--shape", "triangle", "--loss", "0,0.2,0.5", "--delay", "0,2,5",
                                    "--set", "stop.k_max=400", "--out", str(out)], timeout=400)
    assert code == 0, stderr
    rows = (out / "sweep.csv").read_text().splitlines()
    assert rows[0].startswith("run,cell,repeat,seed,channel.loss,channel.delay,complete") and len(rows) == 10
    assert all(r.split(",")[6] == "True" for r in rows[1:])
    assert (out / "sweep.png").stat().st_size > 20_000
    cells = [p for p in out.iterdir() if p.is_dir()]
    assert len(cells) == 9 and all((c / "metrics.json").exists() for c in cells)


@pytest.mark.parametrize("repair", [True, False])
def test_an_agent_whose_neighbours_all_crash_adopts_the_live_agents_unless_told_not_to(run_cli, tmp_path, repair):
    # the hexagon's ring: agent 1's neighbours are 2 and 6 (the leader); both are killed
    out = tmp_path / f"repair-{repair}"
    code, text = up(run_cli, out, "--shape", "hexagon", "--kill", "2@150", "--kill", "leader@250",
                    "--set", f"agents.repair={str(repair).lower()}")
    m = metrics(out)
    repairs = events(out, "graph_repair")
    if repair:
        assert code == 0 and m["arrived"], text
        assert [(e["agent"], e["neighbours"], e["formation"]) for e in repairs] == [(1, [3, 4, 5], [2, 6])]
        assert 250 <= repairs[0]["tick"] < 270  # when the world saw the leader go
    else:
        assert code == 1 and not m["arrived"] and repairs == [], text
        assert m["formation_error_max"] > 5.0  # agent 1 left where its last neighbour died


def test_loss_and_delay_together_settle_at_the_target(run_cli, tmp_path):
    # a delayed neighbour is taken as heard (control.delayed_neighbours = "hold"): the consensus stays a
    # convex combination and the formation settles; extrapolated, it rang at v_max at the target
    out = tmp_path / "loss-delay"
    code, text = up(run_cli, out, "--shape", "hexagon", "--loss", "0.3", "--delay", "2")
    m = metrics(out)
    assert code == 0 and m["arrived"] and m["oscillating"] == [], text
    assert m["transit_formation_error_max"] < 5.026 / 2  # below half the paper law's on the same channel
