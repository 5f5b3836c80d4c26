"""Runs of the real emulator (``licm-swarm up``) and the figures read from their ``metrics.json``."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

from licm_swarm.bench.procs import Group, group

CLI = [sys.executable, "-m", "licm_swarm"]  # the licm-swarm command itself (licm_swarm/entry.py)
# the polygon arrives after a few hundred ticks; tolerances it does not reach before k_max (it
# converges geometrically: about 1,200 ticks to 1e-12 at N = 6) run every run to k_max, so each
# figure covers the same number of ticks
NO_EARLY_STOP = ("--set", "stop.formation_tolerance=1e-12", "--set", "stop.arrival_tolerance=1e-12")


class RunFailed(RuntimeError):
    pass


def run_pids(processes: dict) -> list[int]:
    """The pids a run's ``processes.json`` names besides the supervisor: the world, the agents and
    the launcher (checked gone after each measurement)."""
    return [int(p) for p in (processes.get("world"), *(processes.get("agents") or {}).values(), processes.get("launcher")) if p]


def read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def up(n: int, out: Path, *, k_max: int, clock: str = "lockstep", rate: float | None = None, topology: str = "auto",
       timeout: float = 600.0, watch: Callable[[Group, dict], None] | None = None, extra: list[str] | None = None,
       run_to_k_max: bool = True) -> dict:
    """One ``licm-swarm up --shape polygon --agents n`` run into ``out``; returns its metrics.

    ``watch(group, processes)`` is called once ``processes.json`` exists and must return when it is
    done (it runs while the run goes, e.g. to poll ``/proc``); the run is then waited for.
    Every process of the run (supervisor, world, agents) is gone when this returns or raises.
    """
    out = Path(out)
    args = [*CLI, "up", "--shape", "polygon", "--agents", str(n), "--set", f"stop.k_max={k_max}", "--quiet", "--no-plots",
            "--out", str(out), "--topology", topology]
    if clock != "lockstep":
        args += ["--clock", clock]
    if rate is not None:
        args += ["--rate", f"{rate:g}"]
    args += [*NO_EARLY_STOP, *(extra or [])] if run_to_k_max else list(extra or [])
    log = out.parent / f"{out.name}.log"
    out.parent.mkdir(parents=True, exist_ok=True)
    end = time.monotonic() + timeout
    with group() as g, open(log, "wb") as logf:
        sup = g.start(args, stdout=logf, stderr=subprocess.STDOUT, cwd=out.parent)
        processes = None
        while processes is None and sup.poll() is None and time.monotonic() < end:
            processes = read_json(out / "processes.json")
            if processes is None:
                time.sleep(0.02)
        if processes is not None:
            g.adopt(run_pids(processes))
            if watch is not None:
                watch(g, processes)
        try:
            sup.wait(timeout=max(1.0, end - time.monotonic()))
        except subprocess.TimeoutExpired as exc:
            raise RunFailed(f"up n={n} {clock}: no end within {timeout:.0f} s (log {log})") from exc
    metrics = read_json(out / "metrics.json") or {}
    # the benchmark's runs end at k_max by design: exit 1 (completed, not arrived) is a finished run
    if sup.returncode not in (0, 1) or not metrics.get("complete"):
        tail = log.read_text(errors="replace").strip().splitlines()[-3:]
        raise RunFailed(f"up n={n} {clock} {topology}: exit {sup.returncode}, complete={metrics.get('complete')}: {' | '.join(tail)}")
    metrics["_pids"] = list(g.pids)
    return metrics


def figures(metrics: dict) -> dict:
    """The figures the benchmark reports from one run's metrics."""
    world = metrics.get("world") or {}
    return {
        "ticks": metrics.get("ticks"),
        "ticks_per_s": world.get("ticks_per_s"),
        "real_time_factor": world.get("real_time_factor"),
        "late_cmds": world.get("late_cmds"),
        "overruns": world.get("overruns"),
        "wall_s": world.get("wall_s"),
        "up_to_first_tick_s": metrics.get("up_to_first_tick_s"),
        "command_to_first_tick_s": metrics.get("command_to_first_tick_s"),
        "incidental_loss": metrics.get("incidental_loss"),
        "injected_loss": metrics.get("injected_loss"),
        "complete": metrics.get("complete"),
        "reason": metrics.get("reason"),
    }
