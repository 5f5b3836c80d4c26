"""A supervisor killed by SIGKILL leaves a partial run whose metrics ``repair`` (and ``plot``)
recompute from the streamed files."""

from __future__ import annotations

import json
import os
import signal

from tests.e2e.conftest import pid_alive, read_json, wait_for


def csv_ticks(run_dir) -> int:
    lines = (run_dir / "trajectory.csv").read_text().splitlines()[1:]
    return max((int(line.split(",")[0]) for line in lines if line.count(",") == 9), default=-1)


def test_a_killed_supervisor_leaves_a_run_that_repair_describes(start, run_cli, tmp_path):
    out = tmp_path / "killed"
    proc = start(["up", "--shape", "square", "--clock", "realtime", "--rate", "50", "--out", str(out), "--quiet", "--no-plots"])
    procs = wait_for(lambda: read_json(out / "processes.json"), timeout=30)
    assert procs
    assert wait_for(lambda: (out / "trajectory.csv").exists() and csv_ticks(out) >= 80, timeout=30)
    os.kill(proc.popen.pid, signal.SIGKILL)  # the supervisor only: no chance to write its end
    proc.popen.wait(timeout=10)
    children = [procs["world"], *procs["agents"].values()]
    assert wait_for(lambda: not any(pid_alive(p) for p in children), timeout=10), "children outlived the supervisor"
    before = json.loads((out / "metrics.json").read_text())
    assert before["ticks"] == 0 and not before["complete"]
    last = csv_ticks(out)
    assert (out / ".spill" / "ticks" / "layout.json").is_file()  # what it spilled stays in the run directory, for repair

    code, stdout, stderr = run_cli(["repair", str(out)])
    assert code == 0, stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["repaired"] and not m["complete"] and m["ticks"] == last and m["mode"] == before["mode"] == "up/realtime"
    assert m["reason"].startswith("supervisor lost")
    assert m["transit_formation_error_max"] is not None and m["formation_error_max"] is not None
    assert m["collisions"] == 0 and m["final_target_distance"] > 0.5  # it was stopped on its way
    assert (out / "trajectory.npz").exists() and not (out / ".spill").exists()  # used, then removed

    # plot redraws it (and would have repaired it first); a finished directory is left alone
    code, stdout, stderr = run_cli(["plot", str(out)])
    assert code == 0, stderr
    assert "recomputed" not in stdout and all((out / f).exists() for f in ("paths.png", "scenes.png", "errors.png"))
    code, _, stderr = run_cli(["repair", str(tmp_path / "nothing-here")])
    assert code == 2 and len(stderr.strip().splitlines()) == 1
