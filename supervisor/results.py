"""Run directories: the resolved scenario, the trajectory, events and metrics, written as the run goes.

Layout of a run directory (documented in README.md, "Results"):

- ``scenario.json``   the resolved scenario (loadable with ``--config``-equivalent ``load_json``)
- ``trajectory.csv``  one row per agent per tick, streamed: ``tick, agent, x, y, ux, uy, heading,
  alive, srm_active, leader`` (agent ids 1-based; ``u`` is the command applied from tick k to k+1)
- ``events.jsonl``    one JSON object per line, streamed: ``{"tick", "wall", "kind", ...}``
- ``trajectory.npz``  the same trajectory as arrays, written when the run ends (also on Ctrl-C)
- ``metrics.json``    written at the start with ``complete: false`` and rewritten at the end

A crash leaves ``trajectory.csv`` and ``events.jsonl`` readable up to the last flushed tick;
:func:`load_trajectory` reads either form.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from licm_swarm.config import Scenario, scenario_to_dict
from licm_swarm.engine import TickRecord
from licm_swarm.formation import Formation
from licm_swarm.world import physics

CSV_COLUMNS = ["tick", "agent", "x", "y", "ux", "uy", "heading", "alive", "srm_active", "leader"]


def default_run_dir(name: str, root: Path = Path("runs")) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = root / f"{stamp}-{name}"
    path, i = base, 1
    while path.exists():
        path, i = Path(f"{base}-{i}"), i + 1
    return path


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=_json_default) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj)}")


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


class RunWriter:
    """Streams one run to its directory; :meth:`close` computes and writes the metrics."""

    FLUSH_SECONDS = 0.25

    def __init__(self, out_dir: Path, scenario: Scenario, mode: str) -> None:
        self.dir = Path(out_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.scenario = scenario
        self.mode = mode
        self.form = Formation.from_scenario(scenario)
        self._obstacle_tree = cKDTree(self.form.obstacles) if len(self.form.obstacles) else None
        self._t0 = time.time()
        _write_json(self.dir / "scenario.json", scenario_to_dict(scenario))
        _write_json(self.dir / "metrics.json", {"complete": False, "mode": mode, "ticks": 0})
        self._csv_file = open(self.dir / "trajectory.csv", "w", newline="", encoding="utf-8")
        self._csv_file.write(",".join(CSV_COLUMNS) + "\n")
        self._events = open(self.dir / "events.jsonl", "w", encoding="utf-8")
        self._last_flush = time.monotonic()
        self._rows: list[TickRecord] = []
        self._contacts: set[tuple[str, int, int]] = set()
        self.collisions = 0
        self.srm_triggers = np.zeros(self.form.n, dtype=np.int64)
        self.min_obstacle = math.inf
        self.min_agent = math.inf
        self.arrival_tick: int | None = None
        self.closed = False

    @property
    def last_tick(self) -> int | None:
        """Tick of the latest recorded row (None before the first)."""
        return self._rows[-1].tick if self._rows else None

    # -- streaming -------------------------------------------------------------------------------
    def event(self, kind: str, tick: int, **fields: Any) -> None:
        record = {"tick": int(tick), "wall": round(time.time() - self._t0, 6), "kind": kind, **fields}
        self._events.write(json.dumps(record, default=_json_default) + "\n")

    def record(self, rec: TickRecord) -> None:
        """Append one tick: trajectory rows, SRM triggers, contacts and arrival."""
        self._rows.append(rec)
        q, u = rec.q.tolist(), rec.u.tolist()
        heading, alive, srm = rec.heading.tolist(), rec.alive.tolist(), rec.srm_active.tolist()
        self._csv_file.write("".join(
            f"{rec.tick},{i + 1},{q[i][0]!r},{q[i][1]!r},{u[i][0]!r},{u[i][1]!r},{round(heading[i], 6)},"
            f"{int(alive[i])},{int(srm[i])},{int(i == rec.leader)}\n"
            for i in range(self.form.n)
        ))
        for i in np.flatnonzero(rec.triggered):
            self.srm_triggers[i] += 1
            self.event("srm_trigger", rec.tick, agent=int(i) + 1)
        self._account_contacts(rec)
        if self.arrival_tick is None and physics.arrived(rec.q[rec.leader], self.form.target, self.scenario.stop.arrival_tolerance):
            self.arrival_tick = rec.tick
            self.event("arrival", rec.tick, agent=rec.leader + 1)
        now = time.monotonic()
        if now - self._last_flush > self.FLUSH_SECONDS:
            self.flush()
            self._last_flush = now

    def _account_contacts(self, rec: TickRecord) -> None:
        lim = self.scenario.limits
        # dead bodies stay in the world as obstacles: they count in contacts too
        prox = physics.proximity(rec.q, self.form.obstacles, lim.agent_radius, lim.obstacle_radius, self._obstacle_tree)
        self.min_obstacle = min(self.min_obstacle, prox.min_obstacle_distance)
        self.min_agent = min(self.min_agent, prox.min_agent_distance)
        now = {("obstacle", i, j) for i, j, _ in prox.obstacle_hits} | {("agent", i, j) for i, j, _ in prox.agent_hits}
        distance = {("obstacle", i, j): d for i, j, d in prox.obstacle_hits} | {("agent", i, j): d for i, j, d in prox.agent_hits}
        for key in sorted(now - self._contacts):
            kind, i, j = key
            self.collisions += 1
            other = {"obstacle": j + 1} if kind == "obstacle" else {"other": j + 1}
            self.event("collision", rec.tick, agent=i + 1, with_=kind, distance=distance[key], **other)
        self._contacts = now

    def flush(self) -> None:
        self._csv_file.flush()
        self._events.flush()

    # -- end of run ------------------------------------------------------------------------------
    def arrays(self) -> dict[str, np.ndarray]:
        rows = self._rows
        return {
            "tick": np.array([r.tick for r in rows], dtype=np.int64),
            "q": np.array([r.q for r in rows], dtype=float).reshape(len(rows), self.form.n, 2),
            "u": np.array([r.u for r in rows], dtype=float).reshape(len(rows), self.form.n, 2),
            "heading": np.array([r.heading for r in rows], dtype=float).reshape(len(rows), self.form.n),
            "alive": np.array([r.alive for r in rows], dtype=bool).reshape(len(rows), self.form.n),
            "srm_active": np.array([r.srm_active for r in rows], dtype=bool).reshape(len(rows), self.form.n),
            "leader": np.array([r.leader for r in rows], dtype=np.int64),
            "obstacles": self.form.obstacles,
            "target": self.form.target,
            "offsets": self.form.offsets,
        }

    def metrics(self, complete: bool, reason: str) -> dict[str, Any]:
        lim = self.scenario.limits
        if self._rows:
            last = self._rows[-1]
            q, leader, alive = last.q, last.leader, last.alive
            err = physics.formation_errors(q, self.form.offsets, leader, alive)
            live_err = err[np.isfinite(err)]
            qs = np.array([r.q for r in self._rows])
            steps = np.linalg.norm(np.diff(qs, axis=0), axis=2) if len(qs) > 1 else np.zeros((0, self.form.n))
            distance = float(physics.norm2(q[leader] - self.form.target))
            final = {
                "ticks": int(last.tick),
                "final_target_distance": distance,
                "formation_error_max": float(np.max(live_err)) if len(live_err) else None,
                "formation_error_rms": float(np.sqrt(np.mean(live_err**2))) if len(live_err) else None,
                "path_length": {str(i + 1): float(v) for i, v in enumerate(steps.sum(axis=0))},
                "leader": leader + 1,
                "alive": [int(i) + 1 for i in np.flatnonzero(alive)],
            }
        else:
            final = {"ticks": 0, "final_target_distance": None, "formation_error_max": None, "formation_error_rms": None, "path_length": {}}
        return {
            "complete": complete,
            "reason": reason,
            "mode": self.mode,
            "arrived": bool(final["final_target_distance"] is not None and final["final_target_distance"] <= self.scenario.stop.arrival_tolerance),
            "arrival_tick": self.arrival_tick,
            **final,
            "min_obstacle_clearance": _finite(self.min_obstacle),
            "min_agent_separation": _finite(self.min_agent),
            "collision_limits": {"agent_obstacle": lim.agent_radius + lim.obstacle_radius, "agent_agent": 2 * lim.agent_radius},
            "collisions": self.collisions,
            "srm_triggers": int(self.srm_triggers.sum()),
            "srm_triggers_per_agent": {str(i + 1): int(v) for i, v in enumerate(self.srm_triggers)},
            "wall_time_s": round(time.time() - self._t0, 3),
        }

    def close(self, complete: bool, reason: str, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        """Write trajectory.npz and the final metrics.json; safe to call once, also after errors."""
        if self.closed:
            raise RuntimeError("run writer already closed")
        self.closed = True
        self.event("end", self._rows[-1].tick if self._rows else 0, reason=reason, complete=complete)
        self.flush()
        self._csv_file.close()
        self._events.close()
        np.savez_compressed(self.dir / "trajectory.npz", **self.arrays())
        metrics = {**self.metrics(complete, reason), **(extra or {})}
        _write_json(self.dir / "metrics.json", metrics)
        return metrics


@dataclass
class Trajectory:
    """A run's trajectory as arrays: ``q`` (K+1, N, 2) and friends; see :meth:`RunWriter.arrays`."""

    tick: np.ndarray
    q: np.ndarray
    u: np.ndarray
    heading: np.ndarray
    alive: np.ndarray
    srm_active: np.ndarray
    leader: np.ndarray


def load_trajectory(run_dir: Path) -> Trajectory:
    """Read ``trajectory.npz``, or rebuild it from the streamed CSV of a partial run."""
    run_dir = Path(run_dir)
    npz = run_dir / "trajectory.npz"
    if npz.exists():
        with np.load(npz) as z:
            return Trajectory(z["tick"], z["q"], z["u"], z["heading"], z["alive"], z["srm_active"], z["leader"])
    table = np.genfromtxt(run_dir / "trajectory.csv", delimiter=",", names=True, invalid_raise=False)
    table = np.atleast_1d(table)
    n = int(table["agent"].max())
    complete_rows = (len(table) // n) * n
    t = table[:complete_rows]
    k = complete_rows // n

    def grid(col: str) -> np.ndarray:
        return t[col].reshape(k, n)

    leader = np.argmax(grid("leader"), axis=1)
    return Trajectory(
        grid("tick")[:, 0].astype(np.int64),
        np.stack([grid("x"), grid("y")], axis=2),
        np.stack([grid("ux"), grid("uy")], axis=2),
        grid("heading"),
        grid("alive").astype(bool),
        grid("srm_active").astype(bool),
        leader.astype(np.int64),
    )


def read_events(run_dir: Path) -> list[dict[str, Any]]:
    """Every complete line of ``events.jsonl`` (a torn last line of a crashed run is skipped)."""
    events = []
    path = Path(run_dir) / "events.jsonl"
    if not path.exists():
        return events
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            events.append(json.loads(line))
        except ValueError:
            continue
    return events
