"""A run directory read back as :class:`SwarmTicks` for the replay and the exports.

Works on a finished run and on a partial one (a supervisor killed mid-run leaves no
``trajectory.npz`` and no ``links.npz``): the trajectory is then read from the streamed
``trajectory.csv`` and the links are shown from positions only.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from licm_swarm.config import ConfigError, load_json
from licm_swarm.supervisor.results import Trajectory, load_trajectory, read_events
from licm_swarm.view.frames import FaultWindow, LinkTicks, RunStatic, SwarmTicks, ideal_links, scheduled_faults


class NotARun(Exception):
    """The directory cannot be replayed (one line for the user)."""


@dataclass
class RunData:
    dir: Path
    static: RunStatic
    ticks: SwarmTicks
    events: list[dict[str, Any]]
    metrics: dict[str, Any]
    partial: bool
    links_source: str  # "links.npz", "ideal channel" (sim) or "positions only"


def _trajectory(run_dir: Path) -> tuple[Trajectory, bool]:
    npz = run_dir / "trajectory.npz"
    csv = run_dir / "trajectory.csv"
    try:
        if npz.is_file():
            return load_trajectory(run_dir), False
        if not csv.is_file():
            raise NotARun(f"{run_dir}: no trajectory.csv or trajectory.npz")
        with open(csv, encoding="utf-8") as f:
            if sum(1 for _ in zip(range(2), f)) < 2:
                raise NotARun(f"{run_dir}: no tick recorded yet (trajectory.csv has no rows)")
        return load_trajectory(run_dir, streamed=True), True
    except NotARun:
        raise
    except (OSError, ValueError, KeyError, IndexError) as exc:
        raise NotARun(f"{run_dir}: cannot read the trajectory: {exc}") from None


def _frozen(events: list[dict[str, Any]], tick: np.ndarray, n: int) -> np.ndarray:
    """(K, N) from the freeze (SIGSTOP) and resume (SIGCONT) events."""
    out = np.zeros((len(tick), n), dtype=bool)
    since: dict[int, int] = {}
    for e in events:
        agent = e.get("agent")
        if not isinstance(agent, int) or not 1 <= agent <= n:
            continue
        if e.get("kind") == "freeze":
            since[agent] = int(e.get("tick", 0))
        elif e.get("kind") == "resume" and agent in since:
            end = int(e.get("tick", -1))
            out[(tick >= since.pop(agent)) & ((tick < end) if end >= 0 else True), agent - 1] = True
    for agent, start in since.items():
        out[tick >= start, agent - 1] = True
    return out


def _late(events: list[dict[str, Any]], tick: np.ndarray) -> np.ndarray:
    counts = np.zeros(len(tick), dtype=np.int64)
    late = [int(e["tick"]) for e in events if e.get("kind") == "late" and isinstance(e.get("tick"), int)]
    if late and len(tick):
        rows = np.searchsorted(tick, late)
        ok = (rows < len(tick)) & (tick[np.minimum(rows, len(tick) - 1)] == late)
        np.add.at(counts, rows[ok], 1)
    return counts


def _fault_windows(static_faults: list[FaultWindow], events: list[dict[str, Any]]) -> list[FaultWindow]:
    """The schedule, with a freeze's end taken from its resume event (it is set in seconds, not ticks)."""
    resumes = [int(e["tick"]) for e in events if e.get("kind") == "resume" and isinstance(e.get("tick"), int) and e["tick"] >= 0]
    out = []
    for w in static_faults:
        if " freeze " in f" {w.label} " and w.end is None:
            later = [t for t in resumes if t >= w.start]
            w = FaultWindow(w.label, w.start, min(later) if later else None)
        out.append(w)
    return out


def _links(run_dir: Path, traj: Trajectory, rho_com: float, mode: str) -> tuple[LinkTicks | None, str]:
    links: LinkTicks | None = None
    try:
        with np.load(run_dir / "links.npz") as z:
            if np.array_equal(z["tick"], traj.tick):
                links = LinkTicks(z["in_range"].astype(bool), z["delivered"], z["age"])
    except (OSError, ValueError, KeyError):
        links = None  # none (a partial run), or unreadable: as if none
    if links is not None:
        try:  # what each link did per tick (runs recorded before links_ticks.npz existed have only links.npz)
            with np.load(run_dir / "links_ticks.npz") as c:
                if np.array_equal(c["tick"], traj.tick):
                    links.sent, links.dropped, links.late = c["sent"], c["dropped"], c["late"]
                    return links, "links.npz, links_ticks.npz"
        except (OSError, ValueError, KeyError):
            pass
        return links, "links.npz"
    if mode == "sim":
        return ideal_links(traj.q, traj.alive, rho_com), "ideal channel"
    # no per-tick record of the radio: who was in range, from the positions (nothing confirmed)
    ideal = ideal_links(traj.q, traj.alive, rho_com)
    zero = np.zeros_like(ideal.delivered)
    return LinkTicks(ideal.in_range, zero, np.full(zero.shape, -1, dtype=np.int32)), "positions only"


def load_run(run_dir: Path) -> RunData:
    """Read a run directory (finished or partial); raise :class:`NotARun` with one line."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise NotARun(f"{run_dir}: not a directory")
    if not (run_dir / "scenario.json").is_file():
        raise NotARun(f"{run_dir}: not a run directory (no scenario.json)")
    try:
        scenario = load_json(run_dir / "scenario.json")
    except (ConfigError, OSError, ValueError) as exc:
        raise NotARun(f"{run_dir}: cannot read scenario.json: {exc}") from None
    try:
        metrics = json.loads((run_dir / "metrics.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        metrics = {"complete": False}
    traj, streamed = _trajectory(run_dir)
    if len(traj.tick) == 0:
        raise NotARun(f"{run_dir}: no tick recorded yet")
    n = traj.q.shape[1]
    static = RunStatic.of(scenario)
    if static.n != n:
        raise NotARun(f"{run_dir}: the trajectory has {n} agents, scenario.json {static.n}")
    events = read_events(run_dir)
    static.faults = _fault_windows(scheduled_faults(scenario), events)
    mode = str(metrics.get("mode", ""))
    links, source = _links(run_dir, traj, scenario.limits.rho_com, mode)
    ticks = SwarmTicks(traj.tick.astype(np.int64), traj.q, traj.alive, traj.srm_active, traj.leader.astype(np.int64),
                       _frozen(events, traj.tick, n), _late(events, traj.tick), links)
    partial = streamed or not metrics.get("complete", False)
    return RunData(run_dir, static, ticks, events, metrics, partial, source)
