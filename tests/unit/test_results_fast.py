"""The supervisor's batched recording writes what the per-tick recording wrote, byte for byte.

``RunWriter`` works out rows, contacts and events per batch of ticks, ``decode_telemetry`` keeps the
grids as bytes and ``LinkStats`` sums them per batch.  The per-tick versions they replaced are kept
here, as they were, as the reference: the same ticks (hand-built to have contacts that begin and end,
SRM triggers, deaths, leader changes, an arrival, and events logged between the ticks) go through
both, through the telemetry bytes and through engine records, with batches cut in different places,
and every output must be equal (the ``wall`` clock of events and ``wall_time_s`` aside).
"""

from __future__ import annotations

import csv
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from licm_swarm import engine, stability, wire
from licm_swarm.engine import TickRecord
from licm_swarm.formation import Formation
from licm_swarm.scenarios import resolve
from licm_swarm.supervisor import figures, results
from licm_swarm.supervisor.monitor import LinkStats, decode_telemetry
from licm_swarm.supervisor.results import (
    CSV_COLUMNS,
    RunWriter,
    load_trajectory,
    read_events,
)
from licm_swarm.world import physics

# -- the per-tick reference (the recording as it was before batching) ------------------------------


class ReferenceWriter:
    """The per-tick ``RunWriter`` (rows, contacts and events computed at every tick)."""

    def __init__(self, out_dir: Path, scenario, mode: str) -> None:
        from scipy.spatial import cKDTree

        self.dir = Path(out_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.scenario = scenario
        self.mode = mode
        self.form = Formation.from_scenario(scenario)
        self._obstacle_tree = cKDTree(self.form.obstacles) if len(self.form.obstacles) else None
        self._t0 = time.time()
        self._csv_file = open(self.dir / "trajectory.csv", "w", newline="", encoding="utf-8")  # closed by close()
        self._csv_file.write(",".join(CSV_COLUMNS) + "\n")
        self._events = open(self.dir / "events.jsonl", "w", encoding="utf-8")  # closed by close()
        self._rows: list[TickRecord] = []
        self._contacts: set[tuple[str, int, int]] = set()
        self.collisions = 0
        self.srm_triggers = np.zeros(self.form.n, dtype=np.int64)
        self.min_obstacle = math.inf
        self.min_agent = math.inf
        self.arrival_tick = None
        self._goal = self.form.target.copy()
        self._figures: list[tuple[float, float, int, np.ndarray, float, np.ndarray]] = []

    def event(self, kind: str, tick: int, **fields: Any) -> None:
        record = {"tick": int(tick), "wall": round(time.time() - self._t0, 6), "kind": kind, **fields}
        self._events.write(json.dumps(record, default=results._json_default) + "\n")

    def record(self, rec: TickRecord) -> None:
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
        lim = self.scenario.limits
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
        # the per-tick figures, with the single-tick functions
        err = physics.formation_errors(rec.q, self.form.offsets, rec.leader, rec.alive)
        live = err[np.isfinite(err)]
        goal = engine.leader_goal(self.scenario, self.form, rec.q, rec.alive, rec.leader)
        distance = float(physics.norm2(rec.q[rec.leader] - goal))
        sq = np.where(rec.alive, np.nan_to_num(err), 0.0) ** 2  # summed as the batch sums (zeros for the dead)
        self._figures.append((float(live.max()) if len(live) else math.nan, float(sq.sum()), len(live), goal, distance,
                              figures.apf_active(self.scenario, self.form, rec.q, rec.alive)))
        if not np.array_equal(goal, self._goal):
            reason = "target within rho_m of a sensed obstacle or body" if not np.array_equal(goal, self.form.target) else "clear again"
            self.event("goal_moved", rec.tick, goal=goal.tolist(), **{"from": self._goal.tolist()}, target=self.form.target.tolist(),
                       reason=reason)
            self._goal = goal
        if self.arrival_tick is None and distance <= self.scenario.stop.arrival_tolerance:
            self.arrival_tick = rec.tick
            self.event("arrival", rec.tick, agent=rec.leader + 1)

    def arrays(self) -> dict[str, np.ndarray]:
        rows, n = self._rows, self.form.n
        return {
            "tick": np.array([r.tick for r in rows], dtype=np.int64),
            "q": np.array([r.q for r in rows], dtype=float).reshape(len(rows), n, 2),
            "u": np.array([r.u for r in rows], dtype=float).reshape(len(rows), n, 2),
            "heading": np.array([r.heading for r in rows], dtype=float).reshape(len(rows), n),
            "alive": np.array([r.alive for r in rows], dtype=bool).reshape(len(rows), n),
            "srm_active": np.array([r.srm_active for r in rows], dtype=bool).reshape(len(rows), n),
            "leader": np.array([r.leader for r in rows], dtype=np.int64),
            "obstacles": self.form.obstacles, "target": self.form.target, "offsets": self.form.offsets,
            "formation_error": np.array([f[0] for f in self._figures], dtype=float),
            "leader_distance": np.array([f[4] for f in self._figures], dtype=float),
            "goal": np.array([f[3] for f in self._figures], dtype=float).reshape(len(rows), 2),
            "apf_active": np.array([f[5] for f in self._figures], dtype=bool).reshape(len(rows), n),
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
                "ticks": int(last.tick), "final_target_distance": distance,
                "formation_error_max": float(np.max(live_err)) if len(live_err) else None,
                "formation_error_rms": float(np.sqrt(np.mean(live_err**2))) if len(live_err) else None,
                "path_length": {str(i + 1): float(v) for i, v in enumerate(steps.sum(axis=0))},
                "leader": leader + 1, "alive": [int(i) + 1 for i in np.flatnonzero(alive)],
                "goal": self._figures[-1][3].tolist(), "final_goal_distance": self._figures[-1][4],
            }
            alives = np.array([r.alive for r in self._rows], dtype=bool).reshape(len(qs), self.form.n)
            final.update(figures.oscillation(qs, alives, lim.v_max, lim.dt))
            stop = self.scenario.stop
            arrived = bool(self._figures[-1][4] <= stop.arrival_tolerance
                           and (not len(live_err) or float(np.max(live_err)) <= stop.formation_tolerance))
        else:
            final = {"ticks": 0, "final_target_distance": None, "formation_error_max": None, "formation_error_rms": None, "path_length": {}}
            arrived = False
        window = [(r.tick, f) for r, f in zip(self._rows, self._figures) if r.tick >= self.scenario.stop.transit_from]
        if window:
            worst = [f[0] for _, f in window if math.isfinite(f[0])]
            count = sum(f[2] for _, f in window)
            transit = {"transit_window": [self.scenario.stop.transit_from, window[-1][0]],
                       "transit_formation_error_max": max(worst) if worst else None,
                       "transit_formation_error_rms": math.sqrt(float(np.sum([f[1] for _, f in window])) / count) if count else None}
        else:
            transit = {"transit_window": None, "transit_formation_error_max": None, "transit_formation_error_rms": None}
        return {
            "complete": complete, "reason": reason, "mode": self.mode,
            "arrived": arrived,
            "arrival_tick": self.arrival_tick, **final, **transit,
            "apf_active_agent_ticks": int(sum(f[5].sum() for f in self._figures)),
            "min_obstacle_clearance": results._finite(self.min_obstacle), "min_agent_separation": results._finite(self.min_agent),
            "collision_limits": {"agent_obstacle": lim.agent_radius + lim.obstacle_radius, "agent_agent": 2 * lim.agent_radius},
            "collisions": self.collisions, "srm_triggers": int(self.srm_triggers.sum()),
            "srm_triggers_per_agent": {str(i + 1): int(v) for i, v in enumerate(self.srm_triggers)},
            "graph": stability.report(self.scenario).as_dict(),
            "warnings": results.scenario_warnings(self.scenario),
        }

    def close(self, complete: bool, reason: str) -> dict[str, Any]:
        self.event("end", self._rows[-1].tick if self._rows else 0, reason=reason, complete=complete)
        self._csv_file.close()
        self._events.close()
        np.savez_compressed(self.dir / "trajectory.npz", **self.arrays())
        metrics = self.metrics(complete, reason)
        (self.dir / "metrics.json").write_text(json.dumps(metrics, indent=2, default=results._json_default) + "\n")
        return metrics


def reference_decode(payload: bytes, n: int) -> dict[str, Any]:
    """The per-tick ``decode_telemetry``: every grid an array, checked one by one."""
    data = wire.unpack(payload)
    if not isinstance(data, dict) or data.get("v") != wire.SCHEMA_VERSION or data.get("kind") != "telemetry":
        raise wire.Reject("schema", "not telemetry")
    k, leader = data.get("k"), data.get("leader")
    if data.get("n") != n or type(k) is not int or k < 0 or type(leader) is not int or not 0 <= leader < n:
        raise wire.Reject("schema", "telemetry header")
    late = data.get("late", [])
    if not isinstance(late, list) or not all(type(a) is int for a in late):
        raise wire.Reject("schema", "telemetry late")

    def grid(key: str, dtype: str, shape: tuple[int, ...]) -> np.ndarray:
        raw = data.get(key)
        dt = np.dtype(dtype)
        if not isinstance(raw, bytes) or len(raw) != math.prod(shape) * dt.itemsize:
            raise wire.Reject("schema", f"telemetry field {key}")
        arr = np.frombuffer(raw, dtype=dt).reshape(shape)
        if dt.kind == "f" and not np.isfinite(arr).all():
            raise wire.Reject("non_finite", key)
        return arr

    out = {
        "tick": k, "leader": leader,
        "q": grid("q", "<f8", (n, 2)).copy(), "u": grid("u", "<f8", (n, 2)).copy(), "heading": grid("heading", "<f8", (n,)).copy(),
        "alive": grid("alive", "u1", (n,)).astype(bool), "srm_active": grid("srm", "u1", (n,)).astype(bool),
        "triggered": grid("trig", "u1", (n,)).astype(bool),
    }
    out |= {
        "in_range": grid("in_range", "u1", (n, n)).astype(bool), "sent": grid("sent", "u1", (n, n)).astype(np.int64),
        "dropped": grid("dropped", "u1", (n, n)).astype(np.int64), "delivered": grid("delivered", "u1", (n, n)).astype(np.int64),
        "age": grid("age", "<i4", (n, n)).copy(), "uplink_gaps": grid("uplink_gaps", "<i8", (n,)).copy(),
        "late_delivered": grid("late_delivered", "u1", (n, n)).astype(np.int64),
        "late_broadcasts": grid("late_broadcasts", "<i8", (n,)).copy(), "late": late,
    }
    return out


class ReferenceLinks:
    """The per-tick ``LinkStats`` accumulation and its files."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.sent, self.dropped, self.delivered, self.late = (np.zeros((n, n), dtype=np.int64) for _ in range(4))
        self.uplink_gaps, self.uplink_late = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
        self.ticks, self.log_in_range, self.log_delivered, self.log_age = [], [], [], []

    def add(self, t: dict[str, Any]) -> None:
        self.sent += t["sent"]
        self.dropped += t["dropped"]
        self.delivered += t["delivered"]
        self.late += t["late_delivered"]
        self.uplink_gaps += t["uplink_gaps"]
        self.uplink_late += t["late_broadcasts"]
        self.ticks.append(t["tick"])
        self.log_in_range.append(t["in_range"])
        self.log_delivered.append(t["delivered"].astype(np.uint8))
        self.log_age.append(t["age"])

    def totals(self, in_flight: np.ndarray | None = None) -> dict[str, int]:
        uplink_lost = np.maximum(self.uplink_gaps - self.uplink_late, 0)
        incidental = np.maximum(self.sent - self.dropped - self.delivered - self.late - (in_flight if in_flight is not None else 0), 0)
        return {
            "sent": int(self.sent.sum()), "delivered": int(self.delivered.sum()), "injected_loss": int(self.dropped.sum()),
            "incidental_loss": int(incidental.sum() + uplink_lost.sum()), "uplink_lost": int(uplink_lost.sum()),
            "late_delivered": int(self.late.sum()), "late_broadcasts": int(self.uplink_late.sum()),
            "in_flight": int(in_flight.sum()) if in_flight is not None else 0,
        }

    def npz(self) -> dict[str, np.ndarray]:
        k, n = len(self.ticks), self.n
        return {
            "tick": np.array(self.ticks, dtype=np.int64),
            "in_range": np.array(self.log_in_range, dtype=bool).reshape(k, n, n),
            "delivered": np.array(self.log_delivered, dtype=np.uint8).reshape(k, n, n),
            "age": np.array(self.log_age, dtype=np.int32).reshape(k, n, n),
            "sent": self.sent, "dropped": self.dropped, "delivered_total": self.delivered, "late_total": self.late,
            "uplink_lost": np.maximum(self.uplink_gaps - self.uplink_late, 0),
        }


# -- hand-built runs -------------------------------------------------------------------------------


def make_ticks(scenario, ticks: int, seed: int) -> list[TickRecord]:
    """Agents jostling around the obstacles: contacts begin and end, agents die, the leader changes
    and arrives; commands with zeros, signed zeros, tiny and large values (every repr form)."""
    form = Formation.from_scenario(scenario)
    n, rng = form.n, np.random.default_rng(seed)
    lim = scenario.limits
    reach = max(2.0 * lim.agent_radius, lim.agent_radius + lim.obstacle_radius, 0.05)
    centre = form.obstacles[0] if len(form.obstacles) else np.zeros(2)
    q = centre + rng.normal(scale=1.5 * reach, size=(n, 2)) * np.sqrt(n)
    alive, leader, heading = np.ones(n, dtype=bool), 0, rng.uniform(-np.pi, np.pi, n)
    srm = np.zeros(n, dtype=bool)
    arrive_at = int(ticks * 0.7)
    out = []
    for k in range(ticks):
        u = rng.normal(scale=0.3 * reach, size=(n, 2))
        u[rng.random(n) < 0.1] = 0.0
        u[rng.random(n) < 0.05] = -0.0
        u[rng.random((n, 2)) < 0.03] *= 1e-9
        u[rng.random((n, 2)) < 0.02] *= 1e18
        u[~alive] = 0.0
        if rng.random() < 0.02 and alive.sum() > 1:
            alive[rng.choice(np.flatnonzero(alive))] = False
        if not alive[leader] or rng.random() < 0.01:
            leader = int(rng.choice(np.flatnonzero(alive)))
        heading = np.where(rng.random(n) < 0.5, rng.uniform(-np.pi, np.pi, n), heading)
        heading[rng.random(n) < 0.05] = 0.00001234  # rounds to a value repr writes with an exponent
        triggered = rng.random(n) < 0.03
        srm = (srm | triggered) & (rng.random(n) < 0.9)
        qk = q.copy()
        if k == arrive_at:
            qk[leader] = form.target + scenario.stop.arrival_tolerance / 2
        out.append(TickRecord(k, qk, u, heading.copy(), alive.copy(), srm.copy(), triggered, leader))
        step = np.clip(u, -reach, reach)
        q = np.where(alive[:, None], q + 0.5 * step + rng.normal(scale=0.2 * reach, size=(n, 2)), q)
        q = centre + (q - centre) * 0.98  # keep them together around the obstacles
    return out


def telemetry_payload(rec: TickRecord, rng: np.random.Generator, late: list[int]) -> bytes:
    """``rec`` as the world's telemetry (world/node.py ``_telemetry``), with random link grids."""
    n = len(rec.q)
    in_range = rng.random((n, n)) < 0.8
    sent = in_range.astype(np.uint8)
    dropped = (sent & (rng.random((n, n)) < 0.2)).astype(np.uint8)
    delivered = (sent - dropped) * (rng.random((n, n)) < 0.9)
    late_delivered = (sent - dropped - delivered) * (rng.random((n, n)) < 0.5)
    return wire.encode_raw({
        "v": 1, "kind": "telemetry", "k": rec.tick, "n": n, "leader": rec.leader,
        "q": rec.q.astype("<f8").tobytes(), "u": np.asarray(rec.u, "<f8").tobytes(),
        "heading": rec.heading.astype("<f8").tobytes(), "alive": rec.alive.astype(np.uint8).tobytes(),
        "srm": rec.srm_active.astype(np.uint8).tobytes(), "trig": rec.triggered.astype(np.uint8).tobytes(),
        "in_range": in_range.astype(np.uint8).tobytes(), "sent": sent.tobytes(), "dropped": dropped.tobytes(),
        "delivered": delivered.astype(np.uint8).tobytes(), "age": rng.integers(-1, 4, (n, n)).astype("<i4").tobytes(),
        "uplink_gaps": rng.integers(0, 3, n).astype("<i8").tobytes(), "late_delivered": late_delivered.astype(np.uint8).tobytes(),
        "late_broadcasts": rng.integers(0, 2, n).astype("<i8").tobytes(),
        "late": late, "tick_s": 0.001, "world_rejects": 0, "agent_rejects": 0,
    })


def drop_wall(events: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in e.items() if k != "wall"} for e in events]


def assert_same_run(ref: Path, new: Path) -> None:
    assert (new / "trajectory.csv").read_bytes() == (ref / "trajectory.csv").read_bytes()
    assert drop_wall(read_events(new)) == drop_wall(read_events(ref))
    with np.load(ref / "trajectory.npz") as a, np.load(new / "trajectory.npz") as b:
        assert sorted(a.files) == sorted(b.files)
        for key in a.files:
            assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
            assert np.array_equal(a[key], b[key]), key
    got = json.loads((new / "metrics.json").read_text())
    got.pop("wall_time_s")
    assert got == json.loads((ref / "metrics.json").read_text())


def play(writer, recs: list, seed: int, stop_before: int | None = None) -> None:
    """Record ``recs``, logging events before the first tick and between ticks as the supervisor does."""
    rng = np.random.default_rng(seed)
    writer.event("launch", 0, world_pid=1, agent_pids=[2, 3], hub="tcp/127.0.0.1:1")
    for rec in recs:
        if rec.tick == stop_before:
            return
        writer.record(rec)
        for a in np.flatnonzero(rng.random(writer.form.n) < 0.05):
            writer.event("late", rec.tick, agent=int(a) + 1)
        if rng.random() < 0.03:
            writer.event("crash", rec.tick, agent=1, signal="SIGKILL", was_alive=True, target="leader")


SCENES = {
    # brute-force contacts (physics.proximity's small branch)
    "polygon6": {"shape": "polygon", "agents": 6, "overrides": ["limits.agent_radius=0.3", "limits.obstacle_radius=0.4"]},
    "grid24": {"shape": "grid", "agents": 24, "overrides": ["limits.agent_radius=0.25", "limits.obstacle_radius=0.2"]},
    "no_obstacles": {"shape": "polygon", "agents": 4, "overrides": ["environment.obstacles=[]", "limits.agent_radius=0.4"]},
    "two_agents": {"shape": "line", "agents": 2, "overrides": ["limits.agent_radius=0.5", "limits.obstacle_radius=0.5"]},
    # k-d tree contacts: n * max(n, obstacles) > 4096
    "polygon70": {"shape": "polygon", "agents": 70, "overrides": ["limits.agent_radius=0.2", "limits.obstacle_radius=0.3"]},
}


@pytest.mark.parametrize("scene", sorted(SCENES))
@pytest.mark.parametrize("batch", [1, 7, 64])
def test_batched_writer_writes_what_the_per_tick_writer_wrote(tmp_path: Path, scene: str, batch: int,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    sc = resolve(**SCENES[scene])
    recs = make_ticks(sc, 60 if sc.n > 64 else 240, seed=len(scene) + batch)
    monkeypatch.setattr(RunWriter, "BATCH_TICKS", batch)
    monkeypatch.setattr(RunWriter, "FLUSH_SECONDS", 1e9)  # batches cut by count only: the cuts are the test's
    ref, new = ReferenceWriter(tmp_path / "ref", sc, "t"), RunWriter(tmp_path / "new", sc, "t")
    play(ref, recs, seed=5)
    play(new, recs, seed=5)
    ref_metrics, new_metrics = ref.close(True, "k_max"), new.close(True, "k_max")
    assert_same_run(tmp_path / "ref", tmp_path / "new")
    new_metrics.pop("wall_time_s")
    assert new_metrics == ref_metrics
    kinds = {e["kind"] for e in read_events(tmp_path / "new")}
    assert {"collision", "srm_trigger", "arrival", "late"} <= kinds  # the hand-built run has every kind


@pytest.mark.parametrize("scene", ["polygon6", "grid24"])
def test_telemetry_path_records_what_the_per_tick_path_recorded(tmp_path: Path, scene: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Payloads -> decode_telemetry -> RunWriter / LinkStats, against the reference decode and recording."""
    sc = resolve(**SCENES[scene])
    n = sc.n
    recs = make_ticks(sc, 300, seed=11)
    rng = np.random.default_rng(3)
    payloads = [telemetry_payload(r, rng, late=[1] if r.tick % 17 == 0 else []) for r in recs]
    monkeypatch.setattr(LinkStats, "FOLD_TICKS", 37)
    ref_w, new_w = ReferenceWriter(tmp_path / "ref", sc, "t"), RunWriter(tmp_path / "new", sc, "t")
    ref_l, new_l = ReferenceLinks(n), LinkStats(n, tmp_path / "links-spill")
    for i, p in enumerate(payloads):
        want = reference_decode(p, n)
        tel = decode_telemetry(p, n)
        for key in ("q", "u", "heading", "alive", "srm_active", "triggered"):
            got = getattr(tel.record, key)
            assert got.dtype == want[key].dtype and np.array_equal(got, want[key]), key
        for key in ("in_range", "sent", "dropped", "delivered", "age", "uplink_gaps", "late_delivered", "late_broadcasts"):
            got = getattr(tel, key)
            assert got.dtype == want[key].dtype and np.array_equal(got, want[key]), key
        assert (tel.record.tick, tel.record.leader, tel.late) == (want["tick"], want["leader"], want["late"])
        ref_w.record(TickRecord(want["tick"], want["q"], want["u"], want["heading"], want["alive"], want["srm_active"],
                                want["triggered"], want["leader"]))
        new_w.record(tel.record)
        ref_l.add(want)
        new_l.add(tel)
        for a in tel.late:
            ref_w.event("late", tel.record.tick, agent=a)
            new_w.event("late", tel.record.tick, agent=a)
        if i % 50 == 0:  # the live view reads the totals mid-run
            assert new_l.totals() == ref_l.totals()
    ref_w.close(True, "k_max")
    new_w.close(True, "k_max")
    assert_same_run(tmp_path / "ref", tmp_path / "new")
    in_flight = np.random.default_rng(1).integers(0, 2, (n, n))
    assert new_l.totals(in_flight) == ref_l.totals(in_flight)
    # what a supervisor killed now would leave in its run directory: repair reads the same grids back
    left = LinkStats.from_spill(n, tmp_path / "links-spill")
    assert left is not None and left.ticks == new_l.ticks
    for key in ("sent", "dropped", "delivered", "late"):
        assert np.array_equal(getattr(left, key), getattr(new_l, key)), key
    assert all(np.array_equal(a, b) for a, b in zip(left.log().values(), new_l.log().values()))
    assert all(np.array_equal(a, b) for a, b in zip(left.tick_counts().values(), new_l.tick_counts().values()))
    new_l.write(tmp_path / "new", in_flight)
    new_l.close()
    assert not (tmp_path / "links-spill").exists()
    with np.load(tmp_path / "new" / "links.npz") as got:
        want = ref_l.npz()
        assert sorted(got.files) == sorted(want)
        for key, value in want.items():
            assert got[key].dtype == value.dtype and np.array_equal(got[key], value), key
    with open(tmp_path / "new" / "links.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == int(((ref_l.sent > 0) & ~np.eye(n, dtype=bool)).sum())
    assert rows[0]["sender"] == "1" and int(rows[0]["sent"]) == ref_l.sent[0, int(rows[0]["receiver"]) - 1]


def _payload(agents: int, changes: dict[str, Any]) -> bytes:
    sc = resolve(shape="polygon", agents=agents)
    rec = make_ticks(sc, 1, seed=0)[0]
    data = wire.unpack(telemetry_payload(rec, np.random.default_rng(0), late=[]))
    for key, value in changes.items():
        if value is None:
            del data[key]
        else:
            data[key] = value
    return wire.encode_raw(data)


def _nan_at(key: str, n: int, width: int) -> bytes:
    arr = np.zeros(n * width)
    arr[-1] = np.nan if key != "u" else np.inf
    return arr.astype("<f8").tobytes()


@pytest.mark.parametrize("changes", [
    {"q": b"\x00" * 7}, {"u": None}, {"heading": "text"}, {"alive": b"\x01" * 5}, {"trig": None},
    {"in_range": b"\x00"}, {"age": b"\x00" * 36}, {"late_broadcasts": None}, {"late_delivered": b"\x00" * 35},
    {"q": "NaN"}, {"u": "NaN"}, {"heading": "NaN"},
    {"u": "NaN", "alive": b""}, {"alive": b"", "heading": "NaN"}, {"heading": "NaN", "q": b""},  # the first bad field is named
    {"kind": "status"}, {"n": 5}, {"k": -1}, {"leader": 6}, {"late": [1.5]},
])
def test_decode_rejects_what_the_per_tick_decode_rejected(changes: dict[str, Any]) -> None:
    n = 6
    changes = {k: (_nan_at(k, n, 1 if k == "heading" else 2) if v == "NaN" else v) for k, v in changes.items()}
    payload = _payload(n, changes)
    with pytest.raises(wire.Reject) as want:
        reference_decode(payload, n)
    with pytest.raises(wire.Reject) as got:
        decode_telemetry(payload, n)
    assert (got.value.reason, str(got.value)) == (want.value.reason, str(want.value))


def test_non_binary_flags_read_as_true(tmp_path: Path) -> None:
    """A flag byte other than 0/1 is True, in the record and in the written trajectory, as ``astype(bool)`` made it."""
    payload = _payload(6, {"alive": bytes([0, 1, 2, 255, 1, 1])})
    tel = decode_telemetry(payload, 6)
    assert tel.record.alive.tolist() == [False, True, True, True, True, True]
    w = RunWriter(tmp_path / "run", resolve(shape="polygon", agents=6), "t")
    w.record(tel.record)
    w.close(False, "aborted")
    assert load_trajectory(tmp_path / "run").alive.tolist() == [[False, True, True, True, True, True]]
    rows = (tmp_path / "run" / "trajectory.csv").read_text().splitlines()[1:]
    assert [row.split(",")[7] for row in rows] == ["0", "1", "1", "1", "1", "1"]


# -- written as the run goes -----------------------------------------------------------------------


def _csv_ticks(run_dir: Path) -> list[int]:
    lines = (run_dir / "trajectory.csv").read_text().splitlines()[1:]
    return sorted({int(line.split(",", 1)[0]) for line in lines})


def test_batches_reach_the_files_as_the_run_goes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    sc = resolve(**SCENES["polygon6"])
    recs = make_ticks(sc, 200, seed=2)
    monkeypatch.setattr(RunWriter, "FLUSH_SECONDS", 1e9)
    w = RunWriter(tmp_path / "run", sc, "t")
    batch = RunWriter.BATCH_TICKS
    for rec in recs[:batch]:
        w.record(rec)
    assert _csv_ticks(tmp_path / "run") == []  # pending
    assert w.last_tick == batch - 1  # ... but counted: the supervisor's duplicate and stop checks see it
    w.record(recs[batch])
    assert _csv_ticks(tmp_path / "run") == list(range(batch))  # a full batch is written when the next tick comes
    w.event("freeze", batch, agent=2)
    w.flush()  # what the supervisor does when no tick came for a while
    assert _csv_ticks(tmp_path / "run") == list(range(batch + 1))
    assert read_events(tmp_path / "run")[-1]["kind"] == "freeze"
    # a crash now (no close): the directory reads as a partial run
    traj = load_trajectory(tmp_path / "run")
    assert traj.tick.tolist() == list(range(batch + 1))
    assert np.array_equal(traj.q, np.array([r.q for r in recs[: batch + 1]]))
    w.close(False, "interrupted")


def test_batches_are_written_by_time_too(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Written as soon as due, yet always behind the recording: a run stopped as soon as its file shows
    tick k has recorded tick k + 1 (what the Ctrl-C e2e test counts on)."""
    sc = resolve(**SCENES["polygon6"])
    recs = make_ticks(sc, 10, seed=2)
    monkeypatch.setattr(RunWriter, "FLUSH_SECONDS", 0.0)
    w = RunWriter(tmp_path / "run", sc, "t")
    for k, rec in enumerate(recs[:4]):
        w.record(rec)
        assert _csv_ticks(tmp_path / "run") == list(range(k))
    assert w.close(False, "interrupted")["ticks"] == 3
    assert _csv_ticks(tmp_path / "run") == [0, 1, 2, 3]


def test_a_failed_batch_stays_pending_and_close_writes_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Ctrl-C (an exception) while a batch is being worked out leaves it pending: the end writes it once."""
    sc = resolve(**SCENES["polygon6"])
    recs = make_ticks(sc, 150, seed=4)
    monkeypatch.setattr(RunWriter, "FLUSH_SECONDS", 1e9)
    new = RunWriter(tmp_path / "new", sc, "t")
    real = results.csv_rows
    calls = {"n": 0}

    def interrupted_once(batch, template):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(batch, template)

    monkeypatch.setattr(results, "csv_rows", interrupted_once)
    with pytest.raises(KeyboardInterrupt):
        play(new, recs, seed=9)
    failed = 2 * RunWriter.BATCH_TICKS  # the record that found the second batch due (and failed writing it)
    assert new.last_tick == failed - 1
    # the supervisor's interrupted run ends here: results written from what was recorded
    ref = ReferenceWriter(tmp_path / "ref", sc, "t")
    play(ref, recs, seed=9, stop_before=failed)
    ref.close(False, "interrupted")
    new.close(False, "interrupted")
    assert_same_run(tmp_path / "ref", tmp_path / "new")


def test_engine_records_with_wrong_shapes_are_refused(tmp_path: Path) -> None:
    sc = resolve(**SCENES["polygon6"])
    rec = make_ticks(sc, 1, seed=0)[0]
    w = RunWriter(tmp_path / "run", sc, "t")
    with pytest.raises(ValueError, match="q has shape"):
        w.record(TickRecord(0, rec.q[:5], rec.u, rec.heading, rec.alive, rec.srm_active, rec.triggered, 0))
    w.close(False, "aborted")


# -- the fast CSV text -------------------------------------------------------------------------------


def _batch(values: np.ndarray, heading: np.ndarray, n: int, rng: np.random.Generator) -> results.TickBatch:
    b = len(values) // (4 * n)
    vals = values[: b * 4 * n].reshape(b, n, 4)
    return results.TickBatch(
        tick=np.arange(b, dtype=np.int64) * 1000003, leader=rng.integers(0, n, b), wall=np.zeros(b),
        q=vals[:, :, :2].copy(), u=vals[:, :, 2:].copy(), heading=heading[: b * n].reshape(b, n),
        alive=rng.random((b, n)) < 0.8, srm_active=rng.random((b, n)) < 0.2, triggered=np.zeros((b, n), dtype=bool),
    )


def test_fast_csv_rows_are_the_python_rows() -> None:
    """Every notation ``repr`` has (exponents both ways, zeros, huge, tiny, not finite) and odd headings."""
    assert results._json_floats_are_repr(), "pydantic-core no longer writes floats as repr: right, but the CSV is slow"
    rng = np.random.default_rng(7)
    n = 5
    magnitude = 10.0 ** rng.uniform(-12, 22, 200_000)
    values = magnitude * rng.choice([-1.0, 1.0], magnitude.shape)
    bits = rng.integers(0, 2**63, 50_000, dtype=np.int64).view(np.float64)
    values = np.concatenate([values, bits, rng.normal(size=50_000) * 20.0])
    specials = rng.random(values.shape)
    values[specials < 0.01] = 0.0
    values[(specials > 0.01) & (specials < 0.02)] = -0.0
    values[(specials > 0.02) & (specials < 0.0205)] = np.inf
    values[(specials > 0.0205) & (specials < 0.021)] = np.nan
    k = len(values) // 4
    heading = np.concatenate([
        rng.uniform(-np.pi, np.pi, k // 2), (rng.integers(-3_000_000, 3_000_000, k // 8) + 0.5) / 1e6,  # halves at 6 decimals
        (2 * rng.integers(0, 2**20, k // 8) + 1) / 2.0**27, rng.uniform(-1e-4, 1e-4, k // 8),  # exact ties; tiny
        10.0 ** rng.uniform(-8, 20, k // 8),
    ])
    heading = heading[rng.permutation(len(heading))]
    batch = _batch(values, heading, n, rng)
    template = results.csv_template(n)
    for lo in range(0, len(batch.tick), 64):  # in batches of the writer's size, and as one
        part = results.TickBatch(*(getattr(batch, f)[lo:lo + 64] for f in results.TickBatch.__dataclass_fields__))
        assert results.csv_rows(part, template) == results.csv_rows_python(part, template)
    assert results.csv_rows(batch, template) == results.csv_rows_python(batch, template)


def test_round6_is_pythons_round() -> None:
    rng = np.random.default_rng(8)
    k = rng.integers(-3_000_000, 3_000_000, 100_000)
    h = np.concatenate([
        rng.uniform(-np.pi, np.pi, 200_000), (k + 0.5) / 1e6, np.nextafter((k + 0.5) / 1e6, 9.0), np.nextafter((k + 0.5) / 1e6, -9.0),
        (2 * rng.integers(0, 2**20, 50_000) + 1) / 2.0**27, rng.uniform(-1e-6, 1e-6, 10_000),
        [0.0, -0.0, 1e3, -1e3, 5e15, 1e300, np.inf, -np.inf, np.nan],
    ])
    got = results.round6(h)
    want = [round(x, 6) if math.isfinite(x) else x for x in h.tolist()]
    assert len(got) == len(want)
    assert all((a == b and math.copysign(1, a) == math.copysign(1, b)) or (math.isnan(a) and math.isnan(b)) for a, b in zip(got, want))
