"""``licm-swarm repair RUN``: the metrics of a run whose supervisor could not finish, from its files.

The supervisor streams ``trajectory.csv`` and ``events.jsonl`` as the run goes and writes
``metrics.json`` (with ``complete: false``) at the start and again at the end.  Killed by SIGKILL
(or by a machine that went down) it never writes the end, so ``metrics.json`` says ``ticks: 0``
while the files hold every tick up to the last batch.  Repair replays the streamed ticks through
the run writer's own code (the same figures as a finished run: final and transit errors,
clearances, collisions, SRM triggers from the ``srm_trigger`` events) and rewrites ``metrics.json``
and ``trajectory.npz``; the run stays ``complete: false``, marked ``repaired: true``.  The link
statistics come from the per-tick link grids the supervisor spilled into the run directory
(``.spill/links``, up to its last fold of them): ``links.csv``, ``links.npz`` and
``links_ticks.npz``, and their totals in the metrics (the uplink counters, kept only in the
supervisor's memory, are zero).  What else only the supervisor knew (process exit codes) stays as
it was or absent.  Repair removes the spill once it has used it.

A complete run has nothing to repair: it is refused, and its files are left as they are.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from licm_swarm.config import ConfigError, load_json
from licm_swarm.engine import TickRecord
from licm_swarm.supervisor.monitor import LinkStats
from licm_swarm.supervisor.results import RunWriter, _write_json, load_trajectory, read_events
from licm_swarm.supervisor.spill import SPILL_DIR


class RepairError(ValueError):
    """A directory that cannot be repaired, worded as one line."""


def needs_repair(run_dir: Path) -> bool:
    """Whether ``metrics.json`` describes less than the streamed files hold."""
    try:
        metrics = json.loads((run_dir / "metrics.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return (run_dir / "trajectory.csv").exists()
    if metrics.get("complete"):
        return False
    rows = _csv_ticks(run_dir)
    return rows is not None and rows > int(metrics.get("ticks") or 0)


def _csv_ticks(run_dir: Path) -> int | None:
    """The last complete tick in trajectory.csv (None without one), from the file's last line: a
    tick is complete once the row of the last agent is there."""
    try:
        n = load_json(run_dir / "scenario.json").n
        with open(run_dir / "trajectory.csv", "rb") as f:
            f.seek(0, 2)
            f.seek(max(f.tell() - 4096, 0))
            lines = f.read().decode("utf-8", errors="replace").splitlines()
    except (OSError, ConfigError):
        return None
    for line in reversed(lines):  # a torn last line (or the chunk's cut first one) has too few fields
        fields = line.split(",")
        if len(fields) == 10 and fields[0].isdigit() and fields[1].isdigit():
            tick, agent = int(fields[0]), int(fields[1])
            return tick if agent == n else (tick - 1 if tick > 0 else None)
    return None


def repair(run_dir: Path) -> dict[str, Any]:
    """Recompute ``metrics.json`` and ``trajectory.npz`` from the streamed files; returns the metrics."""
    run_dir = Path(run_dir)
    if not (run_dir / "scenario.json").exists() or not (run_dir / "trajectory.csv").exists():
        raise RepairError(f"{run_dir}: not a run directory (needs scenario.json and trajectory.csv)")
    try:
        old = json.loads((run_dir / "metrics.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        old = {}
    if old.get("complete") is True:
        raise RepairError(f"{run_dir}: complete (its supervisor finished it): nothing to repair, left as it is")
    scenario = load_json(run_dir / "scenario.json")
    try:
        traj = load_trajectory(run_dir, streamed=True)
    except (OSError, ValueError, KeyError) as exc:
        raise RepairError(f"{run_dir}: cannot read trajectory.csv: {exc}") from None
    if len(traj.tick) == 0:
        raise RepairError(f"{run_dir}: trajectory.csv holds no complete tick")
    n = scenario.n
    triggered = np.zeros((len(traj.tick), n), dtype=bool)
    row_of = {int(t): r for r, t in enumerate(traj.tick)}
    for e in read_events(run_dir):
        if e.get("kind") == "srm_trigger" and isinstance(e.get("agent"), int) and 1 <= e["agent"] <= n and e.get("tick") in row_of:
            triggered[row_of[e["tick"]], e["agent"] - 1] = True
    with tempfile.TemporaryDirectory(prefix="licm-repair-") as tmp:
        writer = RunWriter(Path(tmp) / "run", scenario, mode=str(old.get("mode", "up")))
        for r, tick in enumerate(traj.tick):
            writer.record(TickRecord(int(tick), traj.q[r], traj.u[r], traj.heading[r], traj.alive[r], traj.srm_active[r],
                                     triggered[r], int(traj.leader[r])))
        reason = str(old.get("reason") or "supervisor lost: metrics recomputed from the streamed files")
        metrics = writer.close(complete=False, reason=reason)
        shutil.copy(Path(tmp) / "run" / "trajectory.npz", run_dir / "trajectory.npz")
    metrics.pop("wall_time_s", None)
    links = LinkStats.from_spill(n, run_dir / SPILL_DIR / "links")
    if links is not None:
        links.write(run_dir)
        metrics.update({**links.totals(), "links": links.per_link(), "links_ticks": len(links.ticks)})
    merged = {**old, **metrics, "complete": False, "repaired": True}
    _write_json(run_dir / "metrics.json", merged)
    shutil.rmtree(run_dir / SPILL_DIR, ignore_errors=True)  # used: nothing else reads it
    return merged
