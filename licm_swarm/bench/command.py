"""The quick start's command end to end: ``licm-swarm up --shape triangle``, as a user waits for it.

Each run is the command itself (``python -m licm_swarm up --shape triangle --out DIR``, figures
on), its output read line by line.  Per run: the wall time from the start to the exit, the
command's start to the first tick and the ticks themselves (from ``metrics.json``), the figures
(from ``metrics.json`` written to the last of the three PNGs), and the last output line to the
exit (the interpreter's teardown).  Then the three figures alone, redrawn from the last run in
this process, one after the other and with the scenes in a forked child (what the command does),
alternating.
"""

from __future__ import annotations

import statistics
import subprocess
import time
from pathlib import Path

from licm_swarm.bench.emulator import CLI, RunFailed, read_json, run_pids
from licm_swarm.bench.procs import group

FIGURES = ("paths.png", "scenes.png", "errors.png")


def one_command(out: Path, timeout: float = 120.0) -> dict:
    """One ``licm-swarm up --shape triangle`` into ``out``: its figures (see the module docstring)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    with group() as g:
        t0 = time.monotonic()
        proc = g.start([*CLI, "up", "--shape", "triangle", "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                       cwd=out.parent, text=True)
        assert proc.stdout is not None
        last = t0
        lines = []
        for line in proc.stdout:
            last = time.monotonic()
            lines.append(line.rstrip())
        proc.wait(timeout=timeout)
        end = time.monotonic()
        g.adopt(run_pids(read_json(out / "processes.json") or {}))
        pids = list(g.pids)
    metrics = read_json(out / "metrics.json") or {}
    if proc.returncode != 0 or not metrics.get("arrived") or not all((out / f).is_file() for f in FIGURES):
        raise RunFailed(f"up --shape triangle: exit {proc.returncode}, arrived={metrics.get('arrived')}: {' | '.join(lines[-3:])}")

    def mtime(name: str) -> float:
        return (out / name).stat().st_mtime

    return {"wall_s": round(end - t0, 3), "command_to_first_tick_s": metrics.get("command_to_first_tick_s"),
            "ticks": metrics.get("ticks"), "ticks_wall_s": (metrics.get("world") or {}).get("wall_s"),
            "figures_after_metrics_s": round(max(mtime(f) for f in FIGURES) - mtime("metrics.json"), 3),
            "last_line_to_exit_s": round(end - last, 3), "pids": pids}


def figures_alone(run_dir: Path, pairs: int) -> tuple[list[float], list[float]]:
    """Seconds to draw the three figures of ``run_dir`` here: one after the other, and with the
    scenes in a child; ``pairs`` alternating pairs after one untimed warm-up."""
    from licm_swarm.supervisor import plots

    plots.write_all(run_dir, parallel=False)
    serial: list[float] = []
    parallel: list[float] = []
    for _ in range(pairs):
        for mode, times in ((False, serial), (True, parallel)):
            t0 = time.perf_counter()
            plots.write_all(run_dir, parallel=mode)
            times.append(round(time.perf_counter() - t0, 3))
    return serial, parallel


def measure(workdir: Path, repeats: int = 3) -> dict:
    runs = [one_command(Path(workdir) / f"command-{i}") for i in range(repeats)]
    pids = [pid for r in runs for pid in r.pop("pids")]
    serial, parallel = figures_alone(Path(workdir) / f"command-{repeats - 1}", repeats)

    def median(key: str) -> float | None:
        values = [r[key] for r in runs if r.get(key) is not None]
        return statistics.median(values) if values else None

    return {"runs": runs, "wall_s_median": median("wall_s"), "command_to_first_tick_s_median": median("command_to_first_tick_s"),
            "ticks_wall_s_median": median("ticks_wall_s"), "figures_after_metrics_s_median": median("figures_after_metrics_s"),
            "last_line_to_exit_s_median": median("last_line_to_exit_s"), "figures_serial_s": serial, "figures_parallel_s": parallel,
            "figures_serial_s_median": statistics.median(serial), "figures_parallel_s_median": statistics.median(parallel),
            "_pids": pids}
