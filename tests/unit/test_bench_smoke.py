"""Smoke test of ``python -m licm_swarm.bench``: the floor and engine sections run and clean up.

Benchmarks print figures; this test never asserts speed, only that the figures are positive
finite numbers and that every process the benchmark started is gone afterwards.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from licm_swarm.bench import engine_bench, floor, report, runner
from licm_swarm.bench.procs import pid_alive


def positive_finite(x: object) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0


@pytest.mark.timeout(120)
@pytest.mark.parametrize(("topology", "callbacks"), [("peer", "indirect"), ("router", "indirect"), ("peer", "direct")])
def test_floor_two_answerers(topology: str, callbacks: str) -> None:
    result = floor.measure(2, topology, ticks=300, warmup=20, callbacks=callbacks)
    pids = result.pop("pids")
    assert len(pids) == 3  # the publisher and two answerers, each its own OS process
    assert result["ticks"] == 300
    for key in ("ticks_per_s", "seconds", "p50_ms", "p99_ms", "max_ms"):
        assert positive_finite(result[key]), (key, result[key])
    assert result["timeouts"] == 0 and result["answerers_died"] == 0
    assert not [pid for pid in pids if pid_alive(pid)]


def test_engine_six_agents_meet_obstacles() -> None:
    result = engine_bench.measure(6, 40)
    assert positive_finite(result["steps_per_s"]) and positive_finite(result["agent_steps_per_s"])
    assert result["obstacles"] > 0
    assert result["agents_near_obstacle"] > 0  # the obstacles are on the agents' tracks


def test_obstacle_scenario_is_seeded() -> None:
    a = engine_bench.obstacle_scenario(6, 40, seed=3)
    b = engine_bench.obstacle_scenario(6, 40, seed=3)
    assert a.environment.obstacles == b.environment.obstacles
    assert a.agents.initial == b.agents.initial


@pytest.mark.timeout(120)
def test_runner_writes_json_and_table(tmp_path: Path) -> None:
    plan = runner.Plan(floor_sizes=(2,), floor_topologies=("peer",), floor_direct_topologies=(), floor_seconds=0.3,
                       engine_steps={6: 20})
    r = runner.Runner(plan, ("floor", "engine"), workdir=tmp_path / "work", echo=lambda s: None)
    results = r.run()
    assert results["leftover_processes"] == [] and results["processes_started"] == 3
    assert results["machine"]["nproc"] >= 1 and results["machine"]["zenoh"]
    (row,) = results["sections"]["floor"]
    assert "error" not in row and positive_finite(row["ticks_per_s"])
    (row,) = results["sections"]["engine"]
    assert "error" not in row and positive_finite(row["steps_per_s"])
    out = tmp_path / "bench.json"
    runner.write_json(out, results)
    assert json.loads(out.read_text())["sections"]["engine"][0]["n"] == 6
    for name, rows in results["sections"].items():
        assert report.table(name, rows).row_count == len(rows)


def test_command_section_times_the_quick_start_and_leaves_nothing(tmp_path: Path) -> None:
    r = runner.Runner(runner.Plan(command_repeats=1), ("command",), workdir=tmp_path / "work", echo=lambda s: None, keep=True)
    results = r.run()
    (row,) = results["sections"]["command"]
    assert "error" not in row, row.get("error")
    assert results["leftover_processes"] == [] and results["processes_started"] >= 5  # the command, world, 3 agents
    (run,) = row["runs"]
    assert run["ticks"] == 472  # the paper's triangle, arrived
    for key in ("wall_s", "command_to_first_tick_s", "ticks_wall_s", "figures_after_metrics_s", "last_line_to_exit_s"):
        assert positive_finite(run[key]), key
    assert run["wall_s"] > run["command_to_first_tick_s"] + run["ticks_wall_s"]
    assert len(row["figures_serial_s"]) == len(row["figures_parallel_s"]) == 1
    assert all(positive_finite(x) for x in row["figures_serial_s"] + row["figures_parallel_s"])
    assert report.table("command", [row]).row_count == 1
