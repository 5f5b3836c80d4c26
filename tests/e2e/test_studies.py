"""Studies through the real CLI (issue 17): sweeps on both engines with repeats and confidence
intervals, resuming an interrupted sweep, compare, plot, and an outside Zenoh client attached to a
real ``up`` run through ``--listen`` and the ``--wait-for`` start barrier."""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

from licm_swarm.zsession import free_port
from tests.e2e.conftest import CLI, kill_process_group, wait_for

REPO = Path(__file__).resolve().parents[2]


def rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def complete(run_dir: Path) -> bool:
    try:
        return json.loads((run_dir / "metrics.json").read_text()).get("complete") is True
    except (OSError, ValueError):
        return False


def test_sim_sweep_2x2x3_with_cis_then_plot_and_compare(run_cli, tmp_path):
    out = tmp_path / "sweep"
    code, stdout, stderr = run_cli(["sweep", "--engine", "sim", "--shape", "triangle", "--grid", "gains.epsilon=0.2,0.4",
                                    "--grid", "control.law=licm,paper", "--repeats", "3", "--out", str(out)], timeout=120)
    assert code == 0, stderr
    assert "run 12/12" in stdout and "12 of 12 runs complete" in stdout
    table = rows(out / "sweep.csv")
    assert len(table) == 12
    for col in ("gains.epsilon", "control.law", "seed", "transit_formation_error_max", "transit_formation_error_rms", "arrived",
                "arrival_tick", "ticks", "collisions", "min_obstacle_clearance", "srm_triggers"):
        assert col in table[0], col
    assert [r["seed"] for r in table[:3]] == ["0", "1", "2"] and len({r["run_dir"] for r in table}) == 12
    cells = rows(out / "sweep_cells.csv")
    assert len(cells) == 4 and {c["control.law"] for c in cells} == {"licm", "paper"}
    for c in cells:
        assert c["runs"] == "3" and c["arrived_fraction"] == "1.0"
        m, lo, hi = (float(c[f"transit_formation_error_max_{s}"]) for s in ("mean", "ci95_low", "ci95_high"))
        assert lo <= m <= hi  # the engine is deterministic on an ideal channel: the repeats agree, the interval is a point
    paper = next(c for c in cells if c["control.law"] == "paper" and c["gains.epsilon"] == "0.2")
    licm = next(c for c in cells if c["control.law"] == "licm" and c["gains.epsilon"] == "0.4")
    # the README's table: the paper's law is far out of shape in transit (0.645), the default holds it (0.010)
    assert abs(float(paper["transit_formation_error_max_mean"]) - 0.645) < 0.01
    assert abs(float(licm["transit_formation_error_max_mean"]) - 0.0105) < 0.002
    assert (out / "sweep.png").stat().st_size > 20_000 and (out / "sweep-lines.png").stat().st_size > 20_000
    (out / "sweep.png").unlink()
    code, stdout, stderr = run_cli(["plot", str(out)], timeout=60)
    assert code == 0 and "sweep.png" in stdout and (out / "sweep.png").exists(), stderr
    cmp = tmp_path / "cmp"
    code, stdout, stderr = run_cli(["compare", str(out), str(out / "epsilon0.4-lawlicm-r0"), "--out", str(cmp)], timeout=60)
    assert code == 0, stderr
    assert "entry" in stdout.splitlines()[0] and "3/3" in stdout
    assert len(rows(cmp / "compare.csv")) == 5
    assert (cmp / "compare-errors.png").stat().st_size > 20_000 and (cmp / "compare-metrics.png").stat().st_size > 20_000


def test_up_sweep_seeds_differ_per_repeat(run_cli, tmp_path):
    out = tmp_path / "sweep"
    code, stdout, stderr = run_cli(["sweep", "--engine", "up", "--shape", "triangle", "--grid", "channel.loss=0,0.3", "--repeats", "2",
                                    "--set", "stop.k_max=120", "--out", str(out), "--jobs", "2"], timeout=180)
    assert code == 0, (stdout, stderr)  # every run completed (none arrived by tick 120: that is a result, not a failure)
    table = rows(out / "sweep.csv")
    assert len(table) == 4 and all(r["complete"] == "True" and r["mode"].startswith("up/") for r in table)
    lossy = [r for r in table if r["channel.loss"] == "0.3"]
    assert [r["seed"] for r in lossy] == ["0", "1"]
    assert int(lossy[0]["injected_loss"]) > 0 and lossy[0]["injected_loss"] != lossy[1]["injected_loss"]  # another seed, other draws
    assert all(r["injected_loss"] == "0" for r in table if r["channel.loss"] == "0")
    cells = rows(out / "sweep_cells.csv")
    c = next(c for c in cells if c["channel.loss"] == "0.3")
    assert float(c["injected_loss_ci95_low"]) < float(c["injected_loss_mean"]) < float(c["injected_loss_ci95_high"])
    assert c["arrived_fraction"] == "0.0"
    assert (out / "sweep.png").stat().st_size > 20_000  # one key: line plots, the not-arrived cells marked


def test_interrupted_sweep_resumes_without_rerunning_finished_runs(start, tmp_path):
    out = tmp_path / "sweep"
    args = ["sweep", "--engine", "sim", "--shape", "triangle", "--grid", "gains.epsilon=0.1,0.2,0.3,0.4,0.5,0.6", "--jobs", "1",
            "--no-plots", "--out", str(out)]
    first = start(args)
    run_dirs = [out / f"epsilon{e}-r0" for e in ("0.1", "0.2", "0.3", "0.4", "0.5", "0.6")]
    assert wait_for(lambda: sum(complete(d) for d in run_dirs) >= 2, timeout=60)
    os.killpg(first.popen.pid, signal.SIGINT)  # Ctrl-C reaches the whole foreground group
    code, stdout, stderr = first.wait(60)
    assert code == 130, (stdout, stderr)
    assert "resume" in stdout
    finished = [d for d in run_dirs if complete(d)]
    assert 2 <= len(finished) < 6
    stamps = {d: (d / "metrics.json").stat().st_mtime_ns for d in finished}
    second = start(args)
    code, stdout, stderr = second.wait(120)
    assert code == 0, (stdout, stderr)
    assert f"{len(finished)} of 6 runs already finished, {6 - len(finished)} to run" in stdout
    assert all((d / "metrics.json").stat().st_mtime_ns == t for d, t in stamps.items())  # not run again
    assert all(complete(d) for d in run_dirs) and len(rows(out / "sweep.csv")) == 6
    # the same --out with another sweep is refused, not mixed in
    code, _, stderr = start(["sweep", "--engine", "sim", "--shape", "square", "--grid", "gains.epsilon=0.1", "--out", str(out)]).wait(60)
    assert code == 2 and "another sweep" in stderr and stderr.count("\n") == 1


def test_bad_study_input_is_one_line_exit_2(tmp_path):
    import socket

    (tmp_path / "junk").mkdir()
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    taken = f"tcp/127.0.0.1:{busy.getsockname()[1]}"
    cases = [
        (["sweep", "--grid", "gains.bogus=1,2"], "--grid gains.bogus=1,2"),
        (["sweep", "--grid", "gains.epsilon=0.1,-2"], "--grid gains.epsilon=0.1,-2"),
        (["sweep", "--grid", "gains.epsilon"], "--grid gains.epsilon"),
        (["sweep", "--engine", "sim", "--grid", "channel.delay=0,2"], "--engine up"),
        (["sweep", "--engine", "sim", "--loss", "0,0.1"], "--loss 0,0.1"),
        (["sweep", "--engine", "warp"], "--engine warp"),
        (["sweep", "--repeats", "0"], "--repeats 0"),
        (["sweep", "--jobs", "0"], "--jobs 0"),
        (["compare", str(tmp_path / "junk"), "--out", str(tmp_path / "c")], "not a run directory"),
        (["up", "--listen", "bogus"], "--listen bogus"),
        (["up", "--wait-for", "-1"], "--wait-for -1"),
        (["up", "--listen", taken], f"--listen {taken}: cannot listen there"),
        (["up", "--set", 'zenoh.listen=["tcp/1.2.3.4"]'], "zenoh.listen: tcp/1.2.3.4"),
    ]
    procs = [subprocess.Popen([*CLI, *a], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              stdin=subprocess.DEVNULL, start_new_session=True) for a, _ in cases]
    try:
        for (args, needle), p in zip(cases, procs):
            stdout, stderr = p.communicate(timeout=60)
            assert p.returncode == 2 and stderr.count("\n") == 1 and needle in stderr, (args, stderr)
    finally:
        busy.close()
        for p in procs:
            kill_process_group(p)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["junk"]


def example_client() -> str:
    """The example client of docs/protocol.md, exactly as printed there."""
    text = (REPO / "docs" / "protocol.md").read_text()
    block = re.search(r"<!-- example-client -->\s*```python\n(.*?)```", text, re.S)
    assert block, "docs/protocol.md has no example client block"
    return block.group(1)


def test_outside_client_attached_via_listen_sees_every_tick(start, tmp_path):
    script = tmp_path / "observer.py"
    script.write_text(example_client())
    port, run_id = free_port(), f"obs{os.getpid()}"
    endpoint = f"tcp/127.0.0.1:{port}"
    run = tmp_path / "run"
    up = start(["up", "--shape", "triangle", "--listen", endpoint, "--wait-for", "1", "--run-id", run_id, "--out", str(run),
                "--quiet", "--no-plots"])
    client = subprocess.Popen([sys.executable, str(script), endpoint, run_id], cwd=tmp_path, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL, start_new_session=True)
    try:
        code, stdout, stderr = up.wait(120)
        c_out, c_err = client.communicate(timeout=60)
    finally:
        kill_process_group(client)
    assert code == 0, (stdout, stderr)
    assert f"outside sessions attach at {endpoint}" in stderr and "1 outside session(s) attached" in stderr
    metrics = json.loads((run / "metrics.json").read_text())
    seen = [int(m) for m in re.findall(r"^tick (\d+) ", c_out, re.M)]
    assert client.returncode == 0, c_err
    assert seen == list(range(metrics["ticks"] + 1)), (seen[:5], seen[-5:], metrics["ticks"])  # every tick, once, in order
    assert f"done: arrived at tick {metrics['ticks']}" in c_out
    events = [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines() if line.strip()]
    assert any(e["kind"] == "observers" and e["keys"] == [f"licm/{run_id}/observer/example"] for e in events)
