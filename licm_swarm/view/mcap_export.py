"""A run directory as an MCAP file with Foxglove schemas (opens in Foxglove's 3D, Plot and Log panels).

Channels (one message per tick on each per-tick channel; the time axis is ``tick / clock.rate_hz``
seconds, so tick k is at ``k * 1e9 / rate_hz`` ns):

- ``/swarm/agents``  ``foxglove.SceneUpdate``: entity ``agents``, one sphere per agent at its
  position (z = 0), coloured as in the Rerun view; entity metadata holds the tick and the leader;
- ``/swarm/links``   ``foxglove.SceneUpdate``: entity ``links``, one line list of the tick's radio
  links (half segments from each sender; green delivered, orange late, red dropped, grey silent)
  and entity ``graph``, the formation graph's edges;
- ``/swarm/static``  ``foxglove.SceneUpdate`` once at tick 0: obstacles, their ``rho_m`` circles, the target;
- ``/figures``       JSON (``jsonschema``): tick, formation error, leader distance, clearances,
  λ₂, late commands, injected / unaccounted loss: every field plots in Foxglove's Plot panel;
- ``/events``        ``foxglove.Log``: the run's events.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from mcap.writer import Writer
from mcap_protobuf.schema import register_schema

from licm_swarm.view import frames
from licm_swarm.view.frames import TimelineState
from licm_swarm.view.rundata import RunData

FRAME = "world"
FIGURE_FIELDS = ("formation_error", "leader_distance", "obstacle_clearance", "agent_separation", "lambda2", "late_commands",
                 "injected_loss", "unaccounted_loss")


def _color(c: tuple[int, ...] | np.ndarray) -> Color:
    return Color(r=float(c[0]) / 255, g=float(c[1]) / 255, b=float(c[2]) / 255, a=float(c[3]) / 255 if len(c) > 3 else 1.0)


def _entity(eid: str, ns: int, tick: int, **meta: Any) -> SceneEntity:
    e = SceneEntity(id=eid, frame_id=FRAME)
    e.timestamp.FromNanoseconds(ns)
    e.metadata.add(key="tick", value=str(tick))
    for k, v in meta.items():
        e.metadata.add(key=k, value=str(v))
    return e


def _sphere(e: SceneEntity, xy: Any, size: float, color: Any) -> None:
    s: SpherePrimitive = e.spheres.add()
    s.pose.position.x, s.pose.position.y = float(xy[0]), float(xy[1])
    s.pose.orientation.w = 1.0
    s.size.x = s.size.y = s.size.z = size
    s.color.CopyFrom(_color(color))


def _lines(e: SceneEntity, segments: np.ndarray, colors: np.ndarray | None, color: Any, thickness: float) -> None:
    line: LinePrimitive = e.lines.add()
    line.type = LinePrimitive.LINE_LIST
    line.pose.orientation.w = 1.0
    line.thickness = thickness
    line.color.CopyFrom(_color(color))
    for s in segments:
        line.points.extend([Point3(x=float(s[0, 0]), y=float(s[0, 1])), Point3(x=float(s[1, 0]), y=float(s[1, 1]))])
    if colors is not None:
        for c in colors:
            line.colors.extend([_color(c), _color(c)])


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def export_mcap(data: RunData, out: Path) -> int:
    """Write the MCAP; returns the number of ticks written."""
    static, ticks = data.static, data.ticks
    n = static.n
    period_ns = round(1e9 / float(static.scenario.clock.rate_hz))
    radius = max(static.scenario.limits.agent_radius, 0.08)
    tl = frames.timelines(static, ticks, TimelineState(n))
    with open(out, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="licm-swarm")
        scene = register_schema(w, SceneUpdate)
        log_schema = register_schema(w, Log)
        fig_schema = w.register_schema(name="licm_swarm.Figures", encoding="jsonschema", data=json.dumps({
            "type": "object", "properties": {"tick": {"type": "integer"}, **{k: {"type": ["number", "null"]} for k in FIGURE_FIELDS}},
        }).encode())
        ch = {name: w.register_channel(topic=name, message_encoding="protobuf", schema_id=scene)
              for name in ("/swarm/agents", "/swarm/links", "/swarm/static")}
        ch_fig = w.register_channel(topic="/figures", message_encoding="json", schema_id=fig_schema)
        ch_log = w.register_channel(topic="/events", message_encoding="protobuf", schema_id=log_schema)

        t0 = int(ticks.tick[0]) * period_ns
        up = SceneUpdate()
        e = _entity("static", t0, int(ticks.tick[0]))
        for o in static.form.obstacles:
            _sphere(e, o, 0.16, frames.OBSTACLE)
        if len(static.form.obstacles):
            angle = np.linspace(0, 2 * np.pi, 49)
            ring = static.rho_m * np.stack([np.cos(angle), np.sin(angle)], axis=1)
            segs = np.concatenate([np.stack([o + ring[:-1], o + ring[1:]], axis=1) for o in static.form.obstacles])
            _lines(e, segs, None, frames.RHO_M, 0.02)
        _sphere(e, static.form.target, 0.4, frames.TARGET)
        up.entities.append(e)
        w.add_message(ch["/swarm/static"], log_time=t0, publish_time=t0, data=up.SerializeToString())

        lk = ticks.links
        for r in range(len(ticks)):
            k = int(ticks.tick[r])
            ns = k * period_ns
            leader = int(ticks.leader[r])
            up = SceneUpdate()
            e = _entity("agents", ns, k, leader=leader + 1, alive=int(ticks.alive[r].sum()))
            colors = frames.agent_colors(ticks.alive[r], ticks.frozen[r], leader)
            for i in range(n):
                _sphere(e, ticks.q[r, i], 2 * radius * (1.6 if i == leader else 1.0), colors[i])
            up.entities.append(e)
            w.add_message(ch["/swarm/agents"], log_time=ns, publish_time=ns, sequence=r, data=up.SerializeToString())
            up = SceneUpdate()
            e = _entity("links", ns, k)
            if lk is not None:
                seg, col, _ = frames.link_halves(ticks.q[r], lk.in_range[r], lk.state(r), lk.age[r])
                _lines(e, seg, col, frames.LINK_SILENT, 0.03)
            up.entities.append(e)
            g = _entity("graph", ns, k)
            _lines(g, frames.graph_strips(ticks.q[r], ticks.alive[r], static.edges), None, frames.GRAPH_EDGE, 0.015)
            up.entities.append(g)
            w.add_message(ch["/swarm/links"], log_time=ns, publish_time=ns, sequence=r, data=up.SerializeToString())
            values = {"formation_error": tl.formation_error[r], "leader_distance": tl.leader_distance[r],
                      "obstacle_clearance": tl.obstacle_clearance[r], "agent_separation": tl.agent_separation[r],
                      "lambda2": tl.lambda2[r], "late_commands": tl.late_cmds[r],
                      "injected_loss": tl.injected[r] if tl.injected is not None else math.nan,
                      "unaccounted_loss": tl.unaccounted[r] if tl.unaccounted is not None else math.nan}
            w.add_message(ch_fig, log_time=ns, publish_time=ns, sequence=r, data=json.dumps(
                {"tick": k, **{key: _finite(float(v)) for key, v in values.items()}}).encode())
        for seq, ev in enumerate(data.events):
            tick = ev.get("tick")
            if not isinstance(tick, int):
                continue
            ns = max(tick, 0) * period_ns
            msg = Log(level=Log.WARNING if ev.get("kind") in ("crash", "freeze", "agent_down", "collision", "late") else Log.INFO,
                      name="licm-swarm", message=json.dumps(ev))
            msg.timestamp.FromNanoseconds(ns)
            w.add_message(ch_log, log_time=ns, publish_time=ns, sequence=seq, data=msg.SerializeToString())
        w.finish()
    return len(ticks)
