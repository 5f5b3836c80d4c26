"""Plugin laws in ``licm-swarm up``: real agent processes import the law the scenario names, and a
law that misbehaves ends the run aborted, naming the agent and the law, with nothing lost."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from tests.e2e.conftest import pid_alive, read_json, trajectory, wait_for

MISBEHAVING = Path(__file__).resolve().parents[1] / "laws_misbehaving.py"


def test_up_runs_an_example_law_as_sim_does(run_cli, tmp_path):
    """examples/ is installed with the package: agent processes started in any directory import it,
    and lockstep up equals sim for a per-agent law too."""
    law = "examples.plain_consensus:Law"
    args = ["--shape", "triangle", "--set", f"control.law={law}", "--set", "stop.k_max=120", "--no-plots"]
    code, _, stderr = run_cli(["up", *args, "--quiet", "--out", str(tmp_path / "up")])
    assert code == 1, stderr  # k_max: not arrived
    code, _, stderr = run_cli(["sim", *args, "--out", str(tmp_path / "sim")])
    assert code == 1, stderr
    assert json.loads((tmp_path / "up" / "scenario.json").read_text())["control"] == {
        **json.loads((tmp_path / "sim" / "scenario.json").read_text())["control"], "law": law, "params": {"leader_waits": True}}
    q_up, q_sim = trajectory(tmp_path / "up"), trajectory(tmp_path / "sim")
    assert q_up.shape == q_sim.shape == (121, 3, 2)
    assert np.array_equal(q_up, q_sim)


def test_up_aborts_when_the_law_cannot_even_start(run_cli, tmp_path):
    """A constructor that raises, in every agent process: the run ends aborted at tick 0, naming an
    agent and the law, with one line and no traceback."""
    shutil.copy(MISBEHAVING, tmp_path / "laws_misbehaving.py")
    out = tmp_path / "run"
    code, stdout, stderr = run_cli(["up", "--shape", "triangle", "--set", "control.law=laws_misbehaving:Law", "--set",
                                    'control.params.how="init"', "--out", str(out), "--quiet", "--no-plots"], timeout=60)
    assert code == 1 and "Traceback" not in stderr + stdout, stderr
    said = [line for line in stderr.splitlines() if line.startswith("licm-swarm: error: ")]
    assert len(said) == 1 and "law 'laws_misbehaving:Law' failed at tick 0: could not be built: RuntimeError" in said[0]
    m = json.loads((out / "metrics.json").read_text())
    error = next(json.loads(line) for line in (out / "events.jsonl").read_text().splitlines() if '"error"' in line)
    assert m["complete"] is False and m["reason"].startswith("aborted: agent ") and error["agent"] in (1, 2, 3)
    assert error["law"] == "laws_misbehaving:Law" and error["tick"] == 0


@pytest.mark.parametrize("how", ["raise", "nan"])
def test_up_aborts_when_an_agents_law_misbehaves(start, tmp_path, how):
    shutil.copy(MISBEHAVING, tmp_path / "laws_misbehaving.py")  # next to the run: every process imports it from there
    out = tmp_path / "run"
    law = "laws_misbehaving:Law"
    proc = start(["up", "--shape", "triangle", "--set", f"control.law={law}", "--set", f'control.params.how="{how}"',
                  "--set", "control.params.at_tick=20", "--set", "stop.k_max=400", "--out", str(out), "--quiet", "--no-plots"])
    procs = wait_for(lambda: read_json(out / "processes.json"), timeout=30)
    assert procs, "processes.json never appeared"
    code, stdout, stderr = proc.wait(timeout=60)
    assert code == 1, stderr
    assert "Traceback" not in stderr + stdout
    said = [line for line in stderr.splitlines() if line.startswith("licm-swarm: error: ")]
    assert len(said) == 1 and f"agent 2: law '{law}' failed at tick 20: " in said[0]
    pids = [procs["world"], *procs["agents"].values()]
    assert wait_for(lambda: not any(pid_alive(p) for p in pids), timeout=5), "children outlived the run"
    m = json.loads((out / "metrics.json").read_text())
    assert m["complete"] is False and m["reason"].startswith(f"aborted: agent 2: law '{law}' failed at tick 20: ")
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    error = next(e for e in events if e["kind"] == "error")
    assert error["agent"] == 2 and error["law"] == law and error["tick"] == 20
    ticks = np.load(out / "trajectory.npz")["tick"]
    assert ticks[0] == 0 and ticks[-1] >= 19 and np.array_equal(ticks, np.arange(len(ticks)))  # the ticks before it, all kept
    assert "Traceback" not in (out / "logs" / "agent-2.log").read_text()


def test_up_a_law_slower_than_the_deadline_makes_a_late_agent_not_a_failure(start, tmp_path):
    """A law slower than the lockstep deadline: the world waits clock.deadline_ms per tick, holds the
    late agent's command and goes on; the late events name the agent, the run ends by its own rule."""
    shutil.copy(MISBEHAVING, tmp_path / "laws_misbehaving.py")
    out = tmp_path / "run"
    proc = start(["up", "--shape", "triangle", "--set", "control.law=laws_misbehaving:Law", "--set", 'control.params.how="slow"',
                  "--set", "control.params.at_tick=20", "--set", "control.params.slow_s=0.4", "--set", "clock.deadline_ms=150",
                  "--set", "stop.k_max=26", "--out", str(out), "--quiet", "--no-plots"])
    code, stdout, stderr = proc.wait(timeout=60)
    assert code == 1 and "Traceback" not in stderr, stderr  # k_max: not arrived, but complete
    m = json.loads((out / "metrics.json").read_text())
    assert m["complete"] and m["reason"] == "k_max" and m["world"]["late_cmds"] >= 6
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    late = [e for e in events if e["kind"] == "late"]
    assert late and {e["agent"] for e in late} == {2} and min(e["tick"] for e in late) == 20
    assert not [e for e in events if e["kind"] == "error"]


def test_sweep_and_compare_put_laws_side_by_side(run_cli, tmp_path):
    """The issue's study, short: a grid over control.law (a plugin among the built-in laws), three
    repeats each, then compare; the plugin's collisions show in both tables."""
    import csv

    out = tmp_path / "sweep"
    code, stdout, stderr = run_cli(["sweep", "--engine", "sim", "--shape", "triangle", "--grid",
                                    "control.law=licm,paper,examples.plain_consensus:Law", "--repeats", "3",
                                    "--set", "stop.k_max=120", "--no-plots", "--out", str(out)], timeout=180)
    assert code == 0, stderr  # every run completed (k_max)
    assert "9 of 9 runs complete" in stdout
    cells = list(csv.DictReader((out / "sweep_cells.csv").open()))
    laws = {c["control.law"]: c for c in cells}
    assert set(laws) == {"licm", "paper", "examples.plain_consensus:Law"} and all(c["runs"] == "3" for c in cells)
    # by tick 120 the plain law's triangle has run into the obstacle at (0, 1.5); the APF laws keep clear
    assert float(laws["examples.plain_consensus:Law"]["collisions_mean"]) > 0
    assert float(laws["licm"]["collisions_mean"]) == 0 == float(laws["paper"]["collisions_mean"])
    code, stdout, stderr = run_cli(["compare", str(out), "--out", str(tmp_path / "cmp")], timeout=60)
    assert code == 0, stderr
    rows = list(csv.DictReader((tmp_path / "cmp" / "compare.csv").open()))
    assert len(rows) == 3 and any("examples.plain_consensus:Law" in line for line in stdout.splitlines())
