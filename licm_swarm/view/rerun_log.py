"""Logging :class:`SwarmTicks` to a Rerun recording, batched.

Every entity is logged as columns over a batch of ticks (``send_columns`` on the ``tick``
sequence timeline): one ``Points2D`` of all agents, one ``LineStrips2D`` of all links, one of all
graph edges, one of all trails per tick, so the cost per tick does not grow with entities.

Entities:

- ``swarm/agents`` (leader red and larger, followers blue, frozen cyan, dead grey; labels = ids),
  ``swarm/srm`` (orange rings: SRM active), ``swarm/desired`` (where the formation wants each
  agent), ``swarm/graph`` (formation graph edges), ``swarm/links`` (the tick's radio links as half
  segments from each sender: green delivered, orange late, red dropped, grey nothing confirmed;
  faded by the age of the last delivered broadcast), ``swarm/trails``, ``swarm/obstacles`` with
  ``swarm/obstacles/rho_m`` circles, ``swarm/target``, ``swarm/goal``;
- ``plots/...``: formation error, leader distance, clearances, lambda2 of the delivered graph,
  cumulative late commands, injected and unaccounted loss in total and per graph link;
- ``faults/<i>``: state lanes (a fault's span), ``events``: the run's events as text log.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from licm_swarm.view import frames
from licm_swarm.view.frames import RunStatic, SwarmTicks, TimelineState

TIMELINE = "tick"


def blueprint(static: RunStatic) -> rrb.Blueprint:
    """The layout: the swarm on the left, the timelines on the right, fault lanes and events below."""
    plots = rrb.Vertical(
        rrb.TimeSeriesView(origin="plots/formation", name="formation error / leader distance"),
        rrb.TimeSeriesView(origin="plots/clearance", name="clearances"),
        rrb.Tabs(rrb.TimeSeriesView(origin="plots/loss", name="loss: injected vs incidental (total)"),
                 rrb.TimeSeriesView(origin="plots/links", name="loss per graph link")),
        rrb.TimeSeriesView(origin="plots/network", name="network: λ₂ of the delivered graph, late commands"),
    )
    bottom = rrb.Horizontal(rrb.StateTimelineView(origin="faults", name="fault windows"), rrb.TextLogView(origin="events", name="events"))
    return rrb.Blueprint(
        rrb.Vertical(rrb.Horizontal(rrb.Spatial2DView(origin="swarm", name=f"{static.name}: swarm and radio"), plots,
                                    column_shares=[3, 2]), bottom, row_shares=[4, 1]),
        collapse_panels=True,
    )


def log_static(rec: rr.RecordingStream, static: RunStatic) -> None:
    form, n = static.form, static.n
    if len(form.obstacles):
        rec.log("swarm/obstacles", rr.Points2D(form.obstacles, colors=frames.OBSTACLE, radii=0.08,
                                               labels=[f"O{i + 1}" for i in range(len(form.obstacles))]), static=True)
        rec.log("swarm/obstacles/rho_m", rr.Ellipses2D(centers=form.obstacles, half_sizes=[[static.rho_m] * 2] * len(form.obstacles),
                                                       colors=frames.RHO_M, line_radii=0.01), static=True)
    rec.log("swarm/target", rr.Points2D([form.target], colors=frames.TARGET, radii=0.22, labels=["target"]), static=True)
    rec.log("swarm/agents", rr.Points2D.from_fields(labels=[str(i + 1) for i in range(n)], show_labels=n <= 30), static=True)
    rec.log("plots/formation/formation_error", rr.SeriesLines(colors=[31, 119, 180], names="formation error (max)"), static=True)
    rec.log("plots/formation/leader_distance", rr.SeriesLines(colors=[214, 39, 40], names="leader to goal"), static=True)
    rec.log("plots/oscillation/reversals", rr.SeriesLines(colors=[148, 103, 189], names="agents reversing their step"), static=True)
    rec.log("plots/clearance/obstacle", rr.SeriesLines(colors=[0, 0, 0], names="nearest obstacle"), static=True)
    rec.log("plots/clearance/agent", rr.SeriesLines(colors=[31, 119, 180], names="nearest other agent"), static=True)
    rec.log("plots/network/lambda2", rr.SeriesLines(colors=[148, 103, 189], names="λ₂ delivered graph"), static=True)
    rec.log("plots/network/late_commands", rr.SeriesLines(colors=[255, 127, 14], names="late commands (total)"), static=True)
    rec.log("plots/loss/injected", rr.SeriesLines(colors=[214, 39, 40], names="injected loss (total)"), static=True)
    rec.log("plots/loss/unaccounted", rr.SeriesLines(colors=[127, 127, 127],
                                                        names="incidental loss + in flight (total)"), static=True)
    links = [f"{i + 1}→{j + 1}" for i, j in frames.directed_edges(static.edges).tolist()]
    if links:
        rec.log("plots/links/injected", rr.SeriesLines(names=[f"injected {x}" for x in links]), static=True)
        rec.log("plots/links/unaccounted", rr.SeriesLines(names=[f"unaccounted {x}" for x in links]), static=True)
    for f, w in enumerate(static.faults):
        rec.log(f"faults/{f}", rr.StateConfiguration(values=[w.label], labels=[w.label]), static=True)


def _scalar(rec: rr.RecordingStream, path: str, ticks: np.ndarray, values: np.ndarray) -> None:
    values = np.asarray(values, dtype=np.float64)
    keep = np.isfinite(values)
    if keep.any():
        rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, sequence=ticks[keep])], columns=rr.Scalars.columns(scalars=values[keep]))


class RerunLogger:
    """Logs a run batch by batch (live) or at once (replay) to ``rec``."""

    def __init__(self, rec: rr.RecordingStream, static: RunStatic) -> None:
        self.rec, self.static = rec, static
        self.state = TimelineState(static.n)
        n = static.n
        self.trail_ticks = frames.TRAIL_TICKS if n <= 30 else frames.TRAIL_TICKS // 2
        self._history = np.zeros((0, n, 2))
        self._faults_on = np.zeros(len(static.faults), dtype=bool)
        rec.send_blueprint(blueprint(static))
        log_static(rec, static)

    def log(self, ticks: SwarmTicks) -> None:
        if not len(ticks):
            return
        rec, static, n = self.rec, self.static, self.static.n
        b = len(ticks)
        t = ticks.tick
        index = [rr.TimeColumn(TIMELINE, sequence=t)]
        radius = static.scenario.limits.agent_radius
        colors = np.concatenate([frames.agent_colors(ticks.alive[r], ticks.frozen[r], int(ticks.leader[r])) for r in range(b)])
        radii = np.concatenate([frames.agent_radii(n, int(ticks.leader[r]), radius) for r in range(b)])
        rec.send_columns("swarm/agents", indexes=index, columns=rr.Points2D.columns(
            positions=ticks.q.reshape(-1, 2), colors=colors, radii=radii).partition([n] * b))
        desired = np.concatenate([frames.desired_positions(ticks.q[r], int(ticks.leader[r]), static.form.offsets) for r in range(b)])
        rec.send_columns("swarm/desired", indexes=index, columns=rr.Points2D.columns(
            positions=desired, colors=[frames.DESIRED] * len(desired), radii=[0.05] * len(desired)).partition([n] * b))
        srm_rows = [np.flatnonzero(ticks.srm[r] & ticks.alive[r]) for r in range(b)]
        centers = np.concatenate([ticks.q[r][rows] for r, rows in enumerate(srm_rows)]) if b else np.zeros((0, 2))
        rec.send_columns("swarm/srm", indexes=index, columns=rr.Ellipses2D.columns(
            centers=centers, half_sizes=np.full((len(centers), 2), 2.5 * max(radius, 0.08)), colors=[frames.SRM] * len(centers),
            line_radii=[0.03] * len(centers)).partition([len(r) for r in srm_rows]))
        graph = [frames.graph_strips(ticks.q[r], ticks.alive[r], static.edges) for r in range(b)]
        self._strips("swarm/graph", index, graph, [np.tile(np.array(frames.GRAPH_EDGE, np.uint8), (len(g), 1)) for g in graph], 0.012)
        if ticks.links is not None:
            segs, cols = [], []
            lk = ticks.links
            for r in range(b):
                seg, col, _ = frames.link_halves(ticks.q[r], lk.in_range[r], lk.state(r), lk.age[r])
                segs.append(seg)
                cols.append(col)
            self._strips("swarm/links", index, segs, cols, 0.02)
        hist = np.concatenate([self._history, ticks.q])
        off = len(self._history)
        if off == 0:  # the first ticks: pad the history with the start so every trail has trail_ticks points
            hist = np.concatenate([np.repeat(hist[:1], self.trail_ticks - 1, axis=0), hist])
            off = self.trail_ticks - 1
        trail = [frames.trails(hist[off + r - self.trail_ticks + 1: off + r + 1]) for r in range(b)]
        self._strips("swarm/trails", index, trail, [np.tile(np.array([31, 119, 180, 110], np.uint8), (n, 1)) for _ in trail], 0.01)
        self._history = hist[-self.trail_ticks:]
        tl = frames.timelines(static, ticks, self.state)
        rec.send_columns("swarm/goal", indexes=index, columns=rr.Points2D.columns(
            positions=tl.goal, colors=[frames.TARGET] * b, radii=[0.1] * b).partition([1] * b))
        _scalar(rec, "plots/formation/formation_error", t, tl.formation_error)
        _scalar(rec, "plots/formation/leader_distance", t, tl.leader_distance)
        if tl.reversals is not None:
            _scalar(rec, "plots/oscillation/reversals", t, tl.reversals)
        _scalar(rec, "plots/clearance/obstacle", t, tl.obstacle_clearance)
        _scalar(rec, "plots/clearance/agent", t, tl.agent_separation)
        _scalar(rec, "plots/network/lambda2", t, tl.lambda2)
        _scalar(rec, "plots/network/late_commands", t, tl.late_cmds)
        if tl.injected is not None and tl.unaccounted is not None:
            _scalar(rec, "plots/loss/injected", t, tl.injected)
            _scalar(rec, "plots/loss/unaccounted", t, tl.unaccounted)
        if tl.link_injected is not None and tl.link_unaccounted is not None and tl.link_injected.shape[1]:
            # one entity per figure, one series per directed graph link (a batch of scalars per tick)
            e2 = tl.link_injected.shape[1]
            for name, values in (("injected", tl.link_injected), ("unaccounted", tl.link_unaccounted)):
                rec.send_columns(f"plots/links/{name}", indexes=index,
                                 columns=rr.Scalars.columns(scalars=values.reshape(-1)).partition([e2] * b))
        self._fault_lanes(t)

    def _strips(self, path: str, index: list[Any], per_tick: list[np.ndarray], colors: list[np.ndarray], width: float) -> None:
        # one (S, P, 2) array when every strip has P points: Rerun converts it at once, not strip by strip
        counts = [len(s) for s in per_tick]
        strips: Any = np.concatenate(per_tick) if per_tick else np.zeros((0, 2, 2))
        if not len(strips):
            strips = []
        color = np.concatenate(colors) if colors else np.zeros((0, 4), np.uint8)
        self.rec.send_columns(path, indexes=index, columns=rr.LineStrips2D.columns(
            strips=strips, colors=color, radii=np.full(len(strips), width, dtype=np.float32)).partition(counts))

    def _fault_lanes(self, tick: np.ndarray) -> None:
        """A fault's lane holds its label from its start tick and is cleared at its end."""
        if not self.static.faults:
            return
        active = frames.fault_active(self.static.faults, tick)
        before = np.vstack([self._faults_on[None, :], active[:-1]])
        for r, f in zip(*np.nonzero(active != before)):
            self.rec.set_time(TIMELINE, sequence=int(tick[r]))
            w = self.static.faults[f]
            if active[r, f]:
                self.rec.log(f"faults/{f}", rr.StateChange(state=w.label))
                self.rec.log("events", rr.TextLog(f"fault starts: {w.label}", level="WARN"))
            else:
                self.rec.log(f"faults/{f}", rr.StateChange.from_fields(clear_unset=True))
                self.rec.log("events", rr.TextLog(f"fault ends: {w.label}", level="INFO"))
        self._faults_on = active[-1]

    def log_events(self, events: list[dict[str, Any]]) -> None:
        """The run's events (replay) as text at their ticks."""
        for e in events:
            tick = e.get("tick")
            if not isinstance(tick, int) or e.get("kind") in ("fault_start", "fault_end"):
                continue
            self.rec.set_time(TIMELINE, sequence=tick)
            fields = ", ".join(f"{k}={v}" for k, v in e.items() if k not in ("tick", "wall", "kind"))
            level = "WARN" if e.get("kind") in ("crash", "freeze", "agent_down", "collision", "late") else "INFO"
            self.rec.log("events", rr.TextLog(f"{e.get('kind')}: {fields}" if fields else str(e.get("kind")), level=level))


def new_recording(static: RunStatic, recording_id: str | None = None) -> rr.RecordingStream:
    rec = rr.RecordingStream("licm-swarm", recording_id=recording_id, make_default=False)
    rec.set_log_time_enabled(False)  # the tick is the run's time; a wall-clock timeline would differ from run to run
    return rec


def write_rrd(data: Any, path: Any, chunk_ticks: int = 256) -> None:
    """A replayed :class:`licm_swarm.view.rundata.RunData` to an ``.rrd`` file."""
    rec = new_recording(data.static, recording_id=f"replay-{data.dir.name}")
    rec.save(path, default_blueprint=blueprint(data.static))
    logger = RerunLogger(rec, data.static)
    ticks: SwarmTicks = data.ticks
    for start in range(0, len(ticks), chunk_ticks):
        logger.log(ticks.rows(slice(start, start + chunk_ticks)))
    logger.log_events(data.events)
    rec.flush()
    rec.disconnect()
