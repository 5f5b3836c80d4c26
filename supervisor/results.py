"""Run directories: the resolved scenario, the trajectory, events and metrics, written as the run goes.

Layout of a run directory (documented in docs/results.md):

- ``scenario.json``   the resolved scenario (loadable with ``--config``-equivalent ``load_json``)
- ``trajectory.csv``  one row per agent per tick, streamed: ``tick, agent, x, y, ux, uy, heading,
  alive, srm_active, leader`` (agent ids 1-based; ``u`` is the command applied from tick k to k+1)
- ``events.jsonl``    one JSON object per line, streamed: ``{"tick", "wall", "kind", ...}``
  (``wall``: seconds since the writer opened, taken when the tick or event reached the writer),
  in tick order (see :meth:`RunWriter.event`; docs/results.md)
- ``trajectory.npz``  the same trajectory as arrays, written when the run ends (also on Ctrl-C)
- ``metrics.json``    written at the start with ``complete: false`` and rewritten at the end

Ticks are written in batches (:attr:`RunWriter.BATCH_TICKS` ticks, or :attr:`RunWriter.FLUSH_SECONDS`
after the previous batch, whichever comes first): the rows, contacts and events of a batch are
worked out with one set of numpy operations instead of per tick, which is most of the
supervisor's CPU.  A crash leaves ``trajectory.csv`` and ``events.jsonl`` readable up to the
last written batch; :func:`load_trajectory` reads either form.
"""

from __future__ import annotations

import functools
import itertools
import json
import math
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Protocol

import numpy as np

from licm_swarm import geometry, wire
from licm_swarm.config import Scenario, scenario_to_dict
from licm_swarm.formation import Formation
from licm_swarm.geometry import BatchContacts, batch_contacts
from licm_swarm.supervisor.figures import TickFigures, oscillation, tick_figures, transit
from licm_swarm.supervisor.spill import SPILL_DIR, Spill

if TYPE_CHECKING:  # the annotation only: the module is imported where the warnings are made
    from licm_swarm.stability import GraphReport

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


class TickLike(Protocol):
    """What :meth:`RunWriter.record` reads: an engine :class:`licm_swarm.engine.TickRecord`, or a telemetry record
    (:class:`licm_swarm.supervisor.monitor.TelemetryRecord`) that also carries ``raw``, the
    tick's fields as the little-endian bytes they arrived in (then no array is made per tick)."""

    tick: int
    leader: int


# the per-tick fields a batch is built from: name in ``raw``, dtype, trailing shape (n = agents)
_TICK_FIELDS: tuple[tuple[str, str, tuple[int, ...]], ...] = tuple(  # the telemetry's record, from the wire's table
    (g.name, g.dtype, g.dims(1)[1:]) for g in wire.TELEMETRY_RECORD)
_RECORD_ATTR = {"q": "q", "u": "u", "heading": "heading", "alive": "alive", "srm": "srm_active", "trig": "triggered"}


def tick_bytes(rec: Any, n: int) -> dict[str, bytes]:
    """A :class:`licm_swarm.engine.TickRecord`'s fields in the telemetry's byte layout (the writer's one input form)."""
    raw = {}
    for key, dtype, tail in _TICK_FIELDS:
        arr = np.asarray(getattr(rec, _RECORD_ATTR[key]))
        if arr.shape != (n, *tail):
            raise ValueError(f"tick {rec.tick}: {_RECORD_ATTR[key]} has shape {arr.shape}, expected {(n, *tail)}")
        raw[key] = np.ascontiguousarray(arr, dtype=bool if dtype == "u1" else dtype).tobytes()
    return raw


@dataclass
class TickBatch:
    """Consecutive recorded ticks as arrays: row b is one tick (B rows, N agents)."""

    tick: np.ndarray  # (B,) int64
    leader: np.ndarray  # (B,) int64, 0-based
    wall: np.ndarray  # (B,) float: time.time() when the tick was recorded
    q: np.ndarray  # (B, N, 2)
    u: np.ndarray  # (B, N, 2)
    heading: np.ndarray  # (B, N)
    alive: np.ndarray  # (B, N) bool
    srm_active: np.ndarray  # (B, N) bool
    triggered: np.ndarray  # (B, N) bool

    @classmethod
    def from_pending(cls, pending: list[tuple[int, int, float, dict[str, bytes]]], n: int) -> TickBatch:
        """One ``frombuffer`` per field over the joined bytes of every pending tick."""
        b = len(pending)
        cols = {}
        for key, dtype, tail in _TICK_FIELDS:
            arr = np.frombuffer(b"".join([p[3][key] for p in pending]), dtype=dtype).reshape(b, n, *tail)
            cols[key] = arr != 0 if dtype == "u1" else arr.astype(np.float64)  # bytes other than 0/1 read as True
        return cls(
            tick=np.array([p[0] for p in pending], dtype=np.int64),
            leader=np.array([p[1] for p in pending], dtype=np.int64),
            wall=np.array([p[2] for p in pending], dtype=float),
            q=cols["q"], u=cols["u"], heading=cols["heading"], alive=cols["alive"], srm_active=cols["srm"], triggered=cols["trig"],
        )


def csv_template(n: int) -> str:
    """``%``-format of one tick's N rows (see :func:`csv_rows_python`)."""
    return "".join(f"%d,{i + 1},%r,%r,%r,%r,%r,%d,%d,%d\n" for i in range(n))


def csv_rows_python(batch: TickBatch, template: str) -> str:
    """The batch's ``trajectory.csv`` rows with Python's own float formatting, one ``%`` over the batch.

    Floats are written with ``repr`` (shortest round-trip) and the heading with ``round(h, 6)``:
    the definition of the format, and the path when :func:`csv_rows` cannot take its fast one.
    """
    b, n = batch.alive.shape
    leader_col = np.arange(n)[None, :] == batch.leader[:, None]
    cols = (
        np.repeat(batch.tick, n).tolist(),
        batch.q[:, :, 0].ravel().tolist(), batch.q[:, :, 1].ravel().tolist(),
        batch.u[:, :, 0].ravel().tolist(), batch.u[:, :, 1].ravel().tolist(),
        list(map(round, batch.heading.ravel().tolist(), itertools.repeat(6))),
        batch.alive.ravel().tolist(), batch.srm_active.ravel().tolist(), leader_col.ravel().tolist(),
    )
    return (template * b) % tuple(itertools.chain.from_iterable(zip(*cols)))


def round6(h: np.ndarray) -> list[float]:
    """``[round(x, 6) for x in h]``, vectorised.

    Python rounds the exact binary value to 6 decimals (half to even) and reads the decimal back
    as the nearest float.  ``rint(h * 1e6) / 1e6`` does the same wherever the product, itself
    rounded (by at most 2**-24 while |h| < 1e3), cannot have crossed a half: the integer is then
    the correctly rounded one, and dividing two exact floats is the correctly rounded quotient,
    i.e. the nearest float to the decimal.  The rest (within 1e-6 of a half, or |h| >= 1e3, or not
    finite) take Python's ``round``; among real headings that is about one in a few hundred thousand.
    """
    p = h * 1e6
    out = (np.rint(p) / 1e6).tolist()
    with np.errstate(invalid="ignore"):
        unsure = ~(np.abs(p - np.floor(p) - 0.5) >= 1e-6) | ~(np.abs(h) < 1e3)
    if unsure.any():
        values = h.tolist()
        for k in np.flatnonzero(unsure).tolist():
            out[k] = round(values[k], 6)
    return out


# pydantic-core writes the digits repr writes (shortest round-trip); below 1e-4 the notation differs
_UNPADDED_EXPONENT = re.compile(r"e-(\d)(?=[,\]])")  # 1e-7: repr writes 1e-07
_FOUR_ZEROS = re.compile(r",(-?)0\.0000([1-9])(\d*)")  # 0.00001234 (1e-5 <= |x| < 1e-4): repr writes 1.234e-05


def repr_notation(text: str) -> str:
    """pydantic-core's JSON numbers, each after a comma, in ``repr``'s notation."""
    if "e-" in text:
        text = _UNPADDED_EXPONENT.sub(r"e-0\1", text)
    if "0.0000" in text:
        text = _FOUR_ZEROS.sub(lambda m: f",{m[1]}{m[2]}{'.' if m[3] else ''}{m[3]}e-05", text)
    return text


@functools.lru_cache(maxsize=1)
def _json_floats_are_repr() -> bool:
    """Whether pydantic-core (pydantic's serialiser, a dependency) writes finite floats as ``repr``
    does, once :func:`repr_notation` has put numbers below 1e-4 in ``repr``'s notation.

    Checked once per process, on the notation's edges, on halfway cases (two shortest candidates)
    and on random doubles of every exponent; any difference and the fast path is not used.
    """
    try:
        from pydantic_core import to_json
    except ImportError:
        return False
    rng = np.random.default_rng(20240601)
    bits = rng.integers(0, 2**64, 3000, dtype=np.uint64).view(np.float64)
    edges = [1e-5, 1e-4, 1e15, 1e16, 1e17, 1e21, 1e22, 2.0**53, 9999999999999998.0, 5e-324, 2.2250738585072014e-308]
    edges += [float(np.nextafter(e, d)) for e in edges for d in (0.0, np.inf)] + [1.7976931348623157e308]
    ties = (rng.integers(2**49, 2**50, 200) + 0.25).tolist()  # two shortest candidates: half to even
    values = [0.0, -0.0, 0.1, 1 / 3, 2.5, 100.0, -123.456, *edges, *ties, *(rng.normal(size=500) * 10.0).tolist(),
              *(10.0 ** rng.uniform(-9, -3, 500)).tolist(), *bits[np.isfinite(bits)].tolist()]
    values += [-v for v in values]
    rows = [(7, i, v, 1) for i, v in enumerate(values)]
    try:
        return repr_notation(to_json(rows).decode()) == "[" + ",".join(f"[7,{i},{v!r},1]" for i, v in enumerate(values)) + "]"
    except Exception:  # any failure means: not usable
        return False


def csv_rows(batch: TickBatch, template: str) -> str:
    """The batch's ``trajectory.csv`` rows, exactly as :func:`csv_rows_python` writes them.

    ``repr`` of a float costs about half a microsecond, five per agent per tick: most of the
    supervisor's time.  pydantic-core's JSON writer gives the same text ten times faster (see
    :func:`_json_floats_are_repr`), so the rows go out as one JSON array of arrays whose inner
    brackets become line ends; rows with a value that is not finite are written by Python.
    """
    if not _json_floats_are_repr():
        return csv_rows_python(batch, template)
    from pydantic_core import to_json

    b, n = batch.alive.shape
    q, u = batch.q.reshape(b * n, 2), batch.u.reshape(b * n, 2)
    heading = round6(batch.heading.ravel())
    leader_col = np.arange(n)[None, :] == batch.leader[:, None]
    rows = list(zip(
        np.repeat(batch.tick, n).tolist(), list(range(1, n + 1)) * b,
        q[:, 0].tolist(), q[:, 1].tolist(), u[:, 0].tolist(), u[:, 1].tolist(), heading,
        batch.alive.ravel().view(np.uint8).tolist(), batch.srm_active.ravel().view(np.uint8).tolist(),
        leader_col.ravel().view(np.uint8).tolist(),
    ))
    text = to_json(rows).decode()  # "[[tick,agent,x,...],[...]]": floats never come first in a row
    floats = np.concatenate([q, u, batch.heading.reshape(b * n, 1)], axis=1)
    with np.errstate(invalid="ignore"):
        if ((floats != 0.0) & (np.abs(floats) < 1e-4)).any():  # (a heading rounds below 1e-4 only from below it)
            text = repr_notation(text)
    text = text[2:-2]
    odd = np.flatnonzero(~np.isfinite(floats).all(axis=1))
    if not len(odd):
        return text.replace("],[", "\n") + "\n"
    lines = text.split("],[")
    for k in odd.tolist():
        t, i, x, y, ux, uy, h, al, sr, ld = rows[k]
        lines[k] = f"{t},{i},{x!r},{y!r},{ux!r},{uy!r},{h!r},{al},{sr},{ld}"
    return "\n".join(lines) + "\n"


def scenario_warnings(scenario: Scenario, graph: GraphReport | None = None) -> list[str]:
    """What in the scenario keeps it from working, one line each: its placement and channel
    (:mod:`licm_swarm.feasibility`), its formation graph and gains (:mod:`licm_swarm.stability`; ``graph``:
    its report, when already made)."""
    from licm_swarm import feasibility, stability

    return [*feasibility.placement_warnings(scenario), *feasibility.warnings(scenario), *stability.warnings(scenario, graph)]


class RunWriter:
    """Streams one run to its directory in batches of ticks; :meth:`close` writes the rest and the metrics."""

    BATCH_TICKS = 64  # a batch is written when it has this many ticks ...
    FLUSH_SECONDS = 0.1  # ... or this long after the previous one (see also :meth:`flush`)

    def __init__(self, out_dir: Path, scenario: Scenario, mode: str) -> None:
        self.dir = Path(out_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.scenario = scenario
        self.mode = mode
        self.form = Formation.from_scenario(scenario)
        n, m = self.form.n, len(self.form.obstacles)
        # geometry.proximity's own choice: brute force for a few agents, k-d trees beyond
        self._vectorised_contacts = geometry.brute_force_contacts(n, m)
        self._obstacle_tree: Any = None  # the k-d tree branch's, made at its first batch
        self._t0 = time.time()
        _write_json(self.dir / "scenario.json", scenario_to_dict(scenario))
        _write_json(self.dir / "metrics.json", {"complete": False, "mode": mode, "ticks": 0})
        self._csv_file = open(self.dir / "trajectory.csv", "w", newline="", encoding="utf-8")
        self._csv_file.write(",".join(CSV_COLUMNS) + "\n")
        self._csv_template = csv_template(n)
        _json_floats_are_repr()  # the one-off check of the fast CSV path, before the ticks come
        self._events = open(self.dir / "events.jsonl", "w", encoding="utf-8")
        self._last_flush = time.monotonic()
        # recorded ticks not yet written: (tick, leader, wall, raw bytes per field)
        self._pending: list[tuple[int, int, float, dict[str, bytes]]] = []
        # events logged while ticks are pending: (pending ticks before it, JSON line); written after
        # the rows and events of those ticks, in the order the file had when every tick was written at once
        self._queued: list[tuple[int, str]] = []
        # events of ticks not recorded yet: (tick, JSON line), queued when their tick is recorded
        self._ahead: list[tuple[int, str]] = []
        self._last_tick: int | None = None
        # written ticks, for trajectory.npz and the metrics: on disk (in the run directory, removed by close),
        # so memory stays flat however long the run
        self._spill = Spill(self.dir / SPILL_DIR / "ticks")
        self._contacts: set[tuple[str, int, int]] = set()  # k-d tree branch: contacts at the last tick
        self._obstacle_contacts = np.zeros((n, m), dtype=bool)  # brute-force branch: the same as masks
        self._agent_contacts = np.zeros(n * (n - 1) // 2, dtype=bool)
        self.collisions = 0
        self.srm_triggers = np.zeros(n, dtype=np.int64)
        self.min_obstacle = math.inf
        self.min_agent = math.inf
        self.arrival_tick: int | None = None
        self._goal = self.form.target.copy()  # the leader's goal in effect at the last written tick
        self.closed = False
        from licm_swarm import stability

        self._graph = stability.report(scenario)
        self._warnings = scenario_warnings(scenario, self._graph)

    @property
    def last_tick(self) -> int | None:
        """Tick of the latest recorded tick, written or pending (None before the first)."""
        return self._last_tick

    # -- streaming -------------------------------------------------------------------------------
    def _event_line(self, kind: str, tick: int, wall: float, fields: dict[str, Any]) -> str:
        record = {"tick": int(tick), "wall": round(wall - self._t0, 6), "kind": kind, **fields}
        return json.dumps(record, default=_json_default) + "\n"

    def event(self, kind: str, tick: int, **fields: Any) -> None:
        """Log an event of ``tick``; one of a tick not recorded yet (the world's report of tick k + 1 comes
        before its telemetry of tick k) waits for that tick, so that events.jsonl stays in tick order."""
        line = self._event_line(kind, tick, time.time(), fields)
        if self._last_tick is not None and tick > self._last_tick:
            self._ahead.append((int(tick), line))
        elif self._pending:
            self._queued.append((len(self._pending), line))
        else:
            self._events.write(line)

    def record(self, rec: TickLike) -> None:
        """Append one tick (rows, SRM triggers, contacts and arrival are worked out per batch).

        A due batch is written when the next tick comes, before that tick joins the pending ones:
        the files then always stay behind what was recorded, so a run stopped as soon as its file
        shows tick k still has tick k + 1 in its results (Ctrl-C, and the e2e tests, rely on that).
        """
        raw = getattr(rec, "raw", None)
        if len(self._pending) >= self.BATCH_TICKS or (self._pending and time.monotonic() - self._last_flush > self.FLUSH_SECONDS):
            self.flush()
        self._pending.append((rec.tick, rec.leader, time.time(), raw if raw is not None else tick_bytes(rec, self.form.n)))
        self._last_tick = rec.tick
        if self._ahead:  # the events that waited for this tick: after its row, in the order they were logged
            due = [line for tick, line in self._ahead if tick <= rec.tick]
            if due:
                self._ahead = [(tick, line) for tick, line in self._ahead if tick > rec.tick]
                self._queued += [(len(self._pending), line) for line in due]

    def flush(self) -> None:
        """Write the pending ticks and events and flush both files (cheap when nothing is pending)."""
        if self._pending:
            self._write_batch()
        self._csv_file.flush()
        self._events.flush()
        self._last_flush = time.monotonic()

    def _write_batch(self) -> None:
        batch = TickBatch.from_pending(self._pending, self.form.n)
        rows = csv_rows(batch, self._csv_template)
        # events of the batch's ticks, keyed (row, order): SRM triggers, contacts, arrival, then
        # whatever was logged after that tick's record (a stable sort keeps each group's order)
        events: list[tuple[int, int, str]] = []
        ticks, walls = batch.tick.tolist(), batch.wall.tolist()
        for r, i in zip(*(a.tolist() for a in np.nonzero(batch.triggered))):
            events.append((r, 0, self._event_line("srm_trigger", ticks[r], walls[r], {"agent": i + 1})))
        contacts = self._batch_contacts(batch)
        for r, kind, i, j, dist in contacts.new:
            other = {"obstacle": j + 1} if kind == "obstacle" else {"other": j + 1}
            fields = {"agent": i + 1, "with_": kind, "distance": dist, **other}
            events.append((r, 1, self._event_line("collision", ticks[r], walls[r], fields)))
        figures = tick_figures(self.scenario, self.form, batch.q, batch.alive, batch.leader)
        before = np.vstack([self._goal[None, :], figures.goal[:-1]])  # each row's previous goal
        for r in np.flatnonzero((figures.goal != before).any(axis=1)).tolist():
            events.append((r, 2, self._event_line("goal_moved", ticks[r], walls[r], {
                "goal": figures.goal[r].tolist(), "from": before[r].tolist(), "target": self.form.target.tolist(),
                "reason": "clear again" if np.array_equal(figures.goal[r], self.form.target)
                else "target within rho_m of a sensed obstacle or body"})))
        arrival = None
        if self.arrival_tick is None:
            there = figures.leader_distance <= self.scenario.stop.arrival_tolerance
            if there.any():
                r = int(np.argmax(there))
                arrival = ticks[r]
                events.append((r, 2, self._event_line("arrival", ticks[r], walls[r], {"agent": int(batch.leader[r]) + 1})))
        events += [(pos - 1, 3, line) for pos, line in self._queued]
        events.sort(key=lambda e: e[:2])
        # commit: a few assignments and two writes, so an interrupt (Ctrl-C raises here) finds
        # either the batch pending or the batch written
        self._pending, self._queued = [], []
        self._spill.append({**{f"t.{f}": getattr(batch, f) for f in TickBatch.__dataclass_fields__},
                            **{f"f.{f}": getattr(figures, f) for f in TickFigures.__dataclass_fields__}})
        self._goal = figures.goal[-1]
        self.srm_triggers += batch.triggered.sum(axis=0)
        self.collisions += len(contacts.new)
        self.min_obstacle = min(self.min_obstacle, contacts.min_obstacle)
        self.min_agent = min(self.min_agent, contacts.min_agent)
        if arrival is not None:
            self.arrival_tick = arrival
        self._csv_file.write(rows)
        self._events.write("".join(e[2] for e in events))

    def _batch_contacts(self, batch: TickBatch) -> BatchContacts:
        lim = self.scenario.limits
        # dead bodies stay in the world as obstacles: they count in contacts too
        if self._vectorised_contacts:
            out = batch_contacts(batch.q, self.form.obstacles, lim.agent_radius, lim.obstacle_radius,
                                 self._obstacle_contacts, self._agent_contacts)
            self._obstacle_contacts, self._agent_contacts = out.last_obstacle, out.last_agent
            return out
        # many agents or obstacles: geometry.proximity's k-d trees, tick by tick
        if self._obstacle_tree is None and len(self.form.obstacles):
            # imported here, as geometry does: scipy is 0.4 s of the supervisor's start-up, which
            # every run waits for, and a few agents among a few obstacles never need it
            from scipy.spatial import cKDTree

            self._obstacle_tree = cKDTree(self.form.obstacles)
        min_obs = min_agent = math.inf
        new: list[tuple[int, str, int, int, float]] = []
        for r in range(len(batch.tick)):
            prox = geometry.proximity(batch.q[r], self.form.obstacles, lim.agent_radius, lim.obstacle_radius, self._obstacle_tree)
            min_obs, min_agent = min(min_obs, prox.min_obstacle_distance), min(min_agent, prox.min_agent_distance)
            distance = {("obstacle", i, j): d for i, j, d in prox.obstacle_hits} | {("agent", i, j): d for i, j, d in prox.agent_hits}
            new += [(r, *key, distance[key]) for key in sorted(distance.keys() - self._contacts)]
            self._contacts = set(distance)
        return BatchContacts(min_obs, min_agent, new, self._obstacle_contacts, self._agent_contacts)

    # -- end of run ------------------------------------------------------------------------------
    def _written(self) -> tuple[TickBatch | None, TickFigures]:
        """Every written tick as one batch (None before the first) and its figures, read back from the spill."""
        if self._pending:
            self.flush()
        if not self._spill.rows:
            return None, TickFigures.empty(self.form.n)
        return (TickBatch(*(self._column(f"t.{f}") for f in TickBatch.__dataclass_fields__)),
                TickFigures(*(self._column(f"f.{f}") for f in TickFigures.__dataclass_fields__)))

    def _column(self, name: str) -> np.ndarray:
        column = self._spill.column(name)
        if column is None:  # every batch appends every column: only a writer with no batch has none
            raise RuntimeError(f"run writer: column {name} was never written")
        return column

    def arrays(self, written: tuple[TickBatch | None, TickFigures] | None = None) -> dict[str, np.ndarray]:
        """The arrays of trajectory.npz (``written``: what :meth:`_written` returned, if at hand)."""
        t, fig = self._written() if written is None else written
        n = self.form.n
        return {
            "tick": t.tick if t else np.zeros(0, dtype=np.int64),
            "q": t.q if t else np.zeros((0, n, 2)),
            "u": t.u if t else np.zeros((0, n, 2)),
            "heading": t.heading if t else np.zeros((0, n)),
            "alive": t.alive if t else np.zeros((0, n), dtype=bool),
            "srm_active": t.srm_active if t else np.zeros((0, n), dtype=bool),
            "leader": t.leader if t else np.zeros(0, dtype=np.int64),
            "obstacles": self.form.obstacles,
            "target": self.form.target,
            "offsets": self.form.offsets,
            "formation_error": fig.formation_error,
            "leader_distance": fig.leader_distance,
            "goal": fig.goal,
            "apf_active": fig.apf_active,
        }

    def metrics(self, complete: bool, reason: str, written: tuple[TickBatch | None, TickFigures] | None = None) -> dict[str, Any]:
        lim = self.scenario.limits
        t, fig = self._written() if written is None else written
        if t is not None:
            q, leader, alive = t.q[-1], int(t.leader[-1]), t.alive[-1]
            err = geometry.formation_errors(q, self.form.offsets, leader, alive)
            live_err = err[np.isfinite(err)]
            steps = np.linalg.norm(np.diff(t.q, axis=0), axis=2) if len(t.q) > 1 else np.zeros((0, self.form.n))
            distance = float(geometry.norm2(q[leader] - self.form.target))
            final = {
                "ticks": int(t.tick[-1]),
                "final_target_distance": distance,
                "formation_error_max": float(np.max(live_err)) if len(live_err) else None,
                "formation_error_rms": float(np.sqrt(np.mean(live_err**2))) if len(live_err) else None,
                "path_length": {str(i + 1): float(v) for i, v in enumerate(steps.sum(axis=0))},
                "leader": leader + 1,
                "alive": [int(i) + 1 for i in np.flatnonzero(alive)],
                "goal": fig.goal[-1].tolist(),
                "final_goal_distance": float(fig.leader_distance[-1]),
            }
            stop = self.scenario.stop
            # the stop rule, as the engine and the world apply it: leader at its goal, formation formed
            arrived = bool(fig.leader_distance[-1] <= stop.arrival_tolerance
                           and (not len(live_err) or float(np.max(live_err)) <= stop.formation_tolerance))
            ticks = t.tick
            final.update(oscillation(t.q, t.alive, lim.v_max, lim.dt))
        else:
            final = {"ticks": 0, "final_target_distance": None, "formation_error_max": None, "formation_error_rms": None, "path_length": {}}
            arrived, ticks = False, np.zeros(0, dtype=np.int64)
        return {
            "complete": complete,
            "reason": reason,
            "mode": self.mode,
            "arrived": arrived,
            "arrival_tick": self.arrival_tick,
            **final,
            **transit(self.scenario, ticks, fig),
            "apf_active_agent_ticks": int(fig.apf_active.sum()),
            "min_obstacle_clearance": _finite(self.min_obstacle),
            "min_agent_separation": _finite(self.min_agent),
            "collision_limits": {"agent_obstacle": lim.agent_radius + lim.obstacle_radius, "agent_agent": 2 * lim.agent_radius},
            "collisions": self.collisions,
            "srm_triggers": int(self.srm_triggers.sum()),
            "srm_triggers_per_agent": {str(i + 1): int(v) for i, v in enumerate(self.srm_triggers)},
            "graph": self._graph.as_dict(),
            "warnings": self._warnings,
            "wall_time_s": round(time.time() - self._t0, 3),
        }

    def close(self, complete: bool, reason: str, extra: dict[str, Any] | None = None,
              check: Callable[[dict[str, Any]], tuple[bool, str, list[dict[str, Any]]]] | None = None) -> dict[str, Any]:
        """Write the pending ticks, trajectory.npz and the final metrics.json; safe to call once, also after errors.

        ``check`` (the emulator's): given the metrics derived from the record, the verdict
        (complete, reason) to write and the disagreements found, each logged as an event."""
        if self.closed:
            raise RuntimeError("run writer already closed")
        self.closed = True
        self.flush()  # the pending batch first: the end event comes after its ticks' events
        # reports of ticks that were never recorded (the run stopped between the world's report and its
        # telemetry): in tick order, before the end
        self._events.write("".join(line for _, line in sorted(self._ahead, key=lambda e: e[0])))
        self._ahead = []
        written = self._written()  # the spill read back once, for both
        derived = self.metrics(complete, reason, written)
        if check is not None:
            complete, reason, notes = check(derived)
            derived.update(complete=complete, reason=reason)
            for note in notes:
                self.event("disagreement", self._last_tick if self._last_tick is not None else 0, **note)
        self.event("end", self._last_tick if self._last_tick is not None else 0, reason=reason, complete=complete)
        self.flush()
        self._csv_file.close()
        self._events.close()
        arrays: dict[str, Any] = self.arrays(written)
        np.savez_compressed(self.dir / "trajectory.npz", **arrays)
        del arrays
        metrics = {**derived, **(extra or {})}
        del written
        self._spill.close()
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


def load_trajectory(run_dir: Path, streamed: bool = False) -> Trajectory:
    """Read ``trajectory.npz``, or rebuild it from the streamed CSV of a partial run (always from
    the CSV with ``streamed``: what the run wrote as it went, whatever the npz says)."""
    run_dir = Path(run_dir)
    npz = run_dir / "trajectory.npz"
    if npz.exists() and not streamed:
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
    events: list[dict[str, Any]] = []
    path = Path(run_dir) / "events.jsonl"
    if not path.exists():
        return events
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            events.append(json.loads(line))
        except ValueError:
            continue
    return events
