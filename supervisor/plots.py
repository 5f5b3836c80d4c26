"""Figures of a run directory: the paths, the paper's four scenes and the error curves.

``write_all(run_dir)`` reads ``scenario.json``, the trajectory (``trajectory.npz``, or the streamed
CSV of a partial run) and ``events.jsonl`` and writes three PNGs next to them:

- ``paths.png``   every agent's path, the obstacles (black x, the paper's style) with their action
  range ``rho_m``, start positions, the target, the formation outline at several instants, SRM
  triggers, collisions, lost agents, and a zoom on the first obstacle the formation meets (the
  paper's "local enlarged figure"), beside the paths under the legend, its area boxed on them;
- ``scenes.png``  the paper's four scenes in time order: (a) start, (b) and (c) the leader meets the
  first obstacle and a follower meets an obstacle, whichever comes first is (b), (d) the last tick;
  the agents' labels placed where they overlap neither each other nor the dots and arrows;
- ``errors.png``  formation error (max and rms), the leader's distance to the target and the
  clearances (nearest obstacle, nearest other agent) against the tick, with SRM triggers.

The pure parts (which ticks the scenes show, the error and distance series) are small functions of
numpy arrays so they can be tested without drawing. Figures are built as ``matplotlib.figure.Figure``
objects rendered by the Agg canvas: nothing is registered with pyplot, no display is needed, and
every figure is freed once written.

Indices: ``k`` below is a row of the trajectory arrays (``traj.tick[k]`` is its tick number); agent
indices are 0-based, labels are the paper's (``Leader``, followers ``R1``, ``R2``, ...).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, cast

import matplotlib

matplotlib.use("Agg")  # no display, ever; harmless when the backend is already Agg

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle

from licm_swarm import geometry
from licm_swarm.config import Scenario, load_json
from licm_swarm.formation import Formation
from licm_swarm.geometry import formation_errors_batch
from licm_swarm.proc import die_with_parent
from licm_swarm.supervisor.figures import OSCILLATION_SHARE, OSCILLATION_WINDOW, step_reversals
from licm_swarm.supervisor.results import Trajectory, load_trajectory, read_events

DPI = 130
LEADER_COLOR = "#d62728"
OBSTACLE_RANGE_COLOR = "#7f7f7f"
SRM_COLOR = "#ff7f0e"  # curves (errors.png): no agent colours there
SRM_MARKER_COLOR = "#ffe100"  # markers on paths, black-edged: distinct from every agent colour
COLLISION_COLOR = "#9400d3"
TARGET_COLOR = "#ffd700"
MAX_LEGEND_AGENTS = 16


# -------------------------------------------------------------------------------------------------
# pure parts
# -------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Scene:
    """One panel of the scenes figure: which trajectory row it shows and whether its event happened."""

    title: str  # e.g. "(b) leader meets an obstacle"
    index: int  # row of the trajectory arrays
    happened: bool  # False: the event never happened and ``index`` is a fallback (nearest approach)


def obstacle_distances(q: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
    """Distance of every agent to its nearest obstacle, (K, N); ``inf`` when there are no obstacles.

    ``q`` is (K, N, 2) positions, ``obstacles`` (M, 2) points (same length unit).
    """
    q = np.asarray(q, dtype=float)
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 2)
    if len(obstacles) == 0:
        return np.full(q.shape[:2], np.inf)
    dist, _ = nearest_obstacle(q.reshape(-1, 2), obstacles)
    return dist.reshape(q.shape[:2])


BRUTE_FORCE_PAIRS = 4_000_000  # point-obstacle pairs up to which plain numpy does the nearest-obstacle query
_CHUNK_PAIRS = 250_000  # pairs per numpy pass (a (points, obstacles, 2) difference array of 4 MB)


def nearest_obstacle(points: np.ndarray, obstacles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each point (P, 2): the distance to the nearest of the obstacles (M, 2), M >= 1, and its
    index.  Plain numpy while P x M is small - the paper's fields have a handful of obstacles, and
    scipy's import costs a small run's figures 0.4 s - a k-d tree beyond."""
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    if len(points) * len(obstacles) > BRUTE_FORCE_PAIRS:
        from scipy.spatial import cKDTree

        dist, index = cKDTree(obstacles).query(points)
        return np.asarray(dist, dtype=float), np.asarray(index, dtype=np.intp)
    dist = np.empty(len(points))
    index = np.empty(len(points), dtype=np.intp)
    step = max(1, _CHUNK_PAIRS // len(obstacles))
    for start in range(0, len(points), step):
        d = geometry.norm2(points[start:start + step, None, :] - obstacles[None, :, :])
        j = d.argmin(axis=1)
        index[start:start + step] = j
        dist[start:start + step] = d[np.arange(len(j)), j]
    return dist, index


def leader_positions(q: np.ndarray, leader: np.ndarray) -> np.ndarray:
    """The leader's position at every row, (K, 2), following ``leader`` (K,) 0-based (failover-safe)."""
    return q[np.arange(len(q)), np.asarray(leader, dtype=np.int64)]


def formation_error_series(
    q: np.ndarray, offsets: np.ndarray, leader: np.ndarray, alive: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Max and rms formation error over live agents at every row, two (K,) arrays.

    The error of agent i is ``|(q_i - q_leader) - (d_i - d_leader)|`` with the leader of that row;
    the leader counts with its error 0, as in ``metrics.json``. NaN where no agent is alive.
    ``q`` (K, N, 2), ``offsets`` (N, 2), ``leader`` (K,) 0-based, ``alive`` (K, N) bool.
    """
    q = np.asarray(q, dtype=float)
    offsets = np.asarray(offsets, dtype=float)
    leader = np.asarray(leader, dtype=np.int64)
    alive = np.asarray(alive, dtype=bool)
    err = formation_errors_batch(q, offsets, leader, alive)  # the supervisor's and the world's own error
    live = alive.any(axis=1)
    err_max = np.full(len(q), np.nan)
    err_rms = np.full(len(q), np.nan)
    if live.any():
        err_max[live] = np.nanmax(err[live], axis=1)
        err_rms[live] = np.sqrt(np.nanmean(err[live] ** 2, axis=1))
    return err_max, err_rms


def target_distance_series(q: np.ndarray, leader: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The leader's distance to the target at every row, (K,)."""
    return np.linalg.norm(leader_positions(q, leader) - np.asarray(target, dtype=float), axis=1)


def agent_separation_series(q: np.ndarray, alive: np.ndarray) -> np.ndarray:
    """Smallest distance between two live agents at every row, (K,); ``inf`` with fewer than two."""
    q = np.asarray(q, dtype=float)
    n = q.shape[1]
    if n < 2:
        return np.full(len(q), np.inf)
    i, j = np.triu_indices(n, 1)
    d = np.linalg.norm(q[:, i] - q[:, j], axis=2)
    both = alive[:, i] & alive[:, j]
    d = np.where(both, d, np.inf)
    return d.min(axis=1)


def _first_within(dist: np.ndarray, rho_m: float) -> int | None:
    hits = np.flatnonzero(dist <= rho_m)
    return int(hits[0]) if len(hits) else None


def choose_scenes(
    q: np.ndarray,
    leader: np.ndarray,
    alive: np.ndarray,
    obstacles: np.ndarray,
    rho_m: float,
    arrived: bool = True,
) -> list[Scene]:
    """The four scenes of the paper's figure, as rows of the trajectory, in time order.

    (a) the first row; (b) and (c) the first row where the leader (of that row) is within ``rho_m``
    of an obstacle and the first row where a live follower is, the earlier of the two first; (d) the
    last row. When (b) or (c) never
    happens, the scene falls back to the row of nearest approach (``happened`` False); without any
    obstacle at all, to the middle row. ``arrived`` only names scene (d).
    """
    q = np.asarray(q, dtype=float)
    leader = np.asarray(leader, dtype=np.int64)
    alive = np.asarray(alive, dtype=bool)
    k = len(q)
    if k == 0:
        raise ValueError("empty trajectory")
    rows = np.arange(k)
    dist = np.where(alive, obstacle_distances(q, obstacles), np.inf)
    is_leader = np.zeros_like(alive)
    is_leader[rows, leader] = True
    lead_d = np.where(is_leader, dist, np.inf).min(axis=1)
    foll_d = np.where(is_leader, np.inf, dist).min(axis=1)

    def encounter(d: np.ndarray, what: str, tag: str) -> Scene:
        hit = _first_within(d, rho_m)
        if hit is not None:
            return Scene(f"{tag} {what} meets an obstacle", hit, True)
        nearest = int(np.argmin(d)) if np.isfinite(d).any() else k // 2
        return Scene(f"{tag} {what}: no encounter (nearest approach)", nearest, False)

    scenes = [
        Scene("(a) start", 0, True),
        encounter(lead_d, "leader", "(b)"),
        encounter(foll_d, "follower", "(c)"),
        Scene("(d) arrival" if arrived else "(d) end (target not reached)", k - 1, arrived),
    ]
    # an encounter that did not happen (a short or partial run) must not repeat another panel:
    # show the run at a third and two thirds of its length instead, and say so
    chosen = [sc.index for sc in scenes]
    for i, third in ((1, k // 3), (2, (2 * k) // 3)):
        sc = scenes[i]
        if not sc.happened and chosen.count(sc.index) > 1:
            who = "leader" if i == 1 else "follower"
            scenes[i] = Scene(f"{sc.title.split(' ')[0]} {who}: no obstacle met yet", third, False)
    # the panels read in time order: a follower that meets an obstacle before the leader is (b)
    middle = sorted(scenes[1:3], key=lambda sc: sc.index)
    scenes[1:3] = [Scene(f"{tag} {sc.title.split(' ', 1)[1]}", sc.index, sc.happened) for tag, sc in zip(("(b)", "(c)"), middle)]
    return scenes


def outline_indices(q: np.ndarray, leader: np.ndarray, count: int = 6) -> list[int]:
    """Rows at which to draw the formation outline: the first, the last and, in between, rows evenly
    spaced in the leader's progress (the running maximum of its distance from its start: not time,
    so outlines spread out where the formation moves, and blind to a leader chattering in place).
    An intermediate row whose leader is within half a spacing of a neighbouring kept row's leader is
    dropped, so a formation that stalls is not drawn twice in the same place."""
    k = len(q)
    if k == 0:
        return []
    path = leader_positions(np.asarray(q, dtype=float), leader)
    s = np.maximum.accumulate(np.linalg.norm(path - path[0], axis=1))
    if k <= 2 or count <= 2 or s[-1] <= 0:
        return sorted({0, k - 1})
    picks = np.clip(np.searchsorted(s, np.linspace(0, s[-1], count)), 0, k - 1)
    gap = 0.5 * s[-1] / (count - 1)

    def near(a: int, b: int) -> bool:
        return bool(np.linalg.norm(path[a] - path[b]) < gap)

    kept = [k - 1]
    for p in picks[-2:0:-1]:
        if 0 < p < kept[-1] and not near(p, kept[-1]) and not near(p, 0):
            kept.append(int(p))
    kept.append(0)
    return sorted(set(kept))


def event_rows(tick: np.ndarray, events: list[dict[str, Any]], kind: str) -> list[tuple[int, dict[str, Any]]]:
    """(row, event) for every event of ``kind`` whose tick is in the trajectory (row = its index)."""
    tick = np.asarray(tick)
    out = []
    for ev in events:
        if ev.get("kind") != kind or "tick" not in ev:
            continue
        row = int(np.searchsorted(tick, ev["tick"]))
        if row < len(tick) and tick[row] == ev["tick"]:
            out.append((row, ev))
    return out


def srm_trigger_rows(traj: Trajectory, events: list[dict[str, Any]]) -> list[tuple[int, int]]:
    """(row, agent 0-based) of every SRM trigger: from the events, else the rising edges of
    ``srm_active`` (a run without an events file)."""
    found = [(row, int(ev["agent"]) - 1) for row, ev in event_rows(traj.tick, events, "srm_trigger") if "agent" in ev]
    if found or any(ev.get("kind") == "start" for ev in events):
        return found
    active = np.asarray(traj.srm_active, dtype=bool)
    rising = active[1:] & ~active[:-1]
    rows, agents = np.nonzero(np.vstack([active[:1], rising]))
    return [(int(r), int(a)) for r, a in zip(rows, agents)]


def death_rows(alive: np.ndarray) -> dict[int, int]:
    """Agent (0-based) -> last row it was alive, for every agent dead at the end of the run."""
    alive = np.asarray(alive, dtype=bool)
    out = {}
    for i in np.flatnonzero(~alive[-1]):
        rows = np.flatnonzero(alive[:, i])
        out[int(i)] = int(rows[-1]) if len(rows) else 0
    return out


def agent_labels(n: int, leader: int) -> list[str]:
    """The paper's names: the leader is ``Leader``, follower i (1-based id) is ``R<i>``."""
    return ["Leader" if i == leader else f"R{i + 1}" for i in range(n)]


def emptiest_corner(
    points: np.ndarray, xlim: tuple[float, float], ylim: tuple[float, float], frac: float = 0.38
) -> tuple[str, float]:
    """The axes corner ('upper left', ...) whose ``frac`` x ``frac`` box holds the fewest points,
    and the fraction of the points in it (0 when the corner is empty)."""
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    u = (points[:, 0] - xlim[0]) / (xlim[1] - xlim[0])
    v = (points[:, 1] - ylim[0]) / (ylim[1] - ylim[0])
    boxes = {
        "upper left": (u < frac) & (v > 1 - frac),
        "lower right": (u > 1 - frac) & (v < frac),
        "upper right": (u > 1 - frac) & (v > 1 - frac),
        "lower left": (u < frac) & (v < frac),
    }
    best = min(boxes, key=lambda name: int(boxes[name].sum()))  # ties: first in the order above
    return best, float(boxes[best].sum()) / max(len(points), 1)


# -------------------------------------------------------------------------------------------------
# drawing
# -------------------------------------------------------------------------------------------------
@dataclass
class _Run:
    """Everything a figure needs, loaded once."""

    dir: Path
    scenario: Scenario
    form: Formation
    traj: Trajectory
    events: list[dict[str, Any]]
    metrics: dict[str, Any]

    @property
    def n(self) -> int:
        return self.form.n

    @property
    def rho_m(self) -> float:
        return float(self.scenario.gains.rho_m)

    @property
    def start_leader(self) -> int:
        return int(self.traj.leader[0])

    def colors(self) -> list[Any]:
        n, lead = self.n, self.start_leader
        followers = [i for i in range(n) if i != lead]
        if len(followers) <= 9:
            palette = [c for j, c in enumerate(cast(list, cast(ListedColormap, matplotlib.colormaps["tab10"]).colors)) if j != 3]  # no red
        elif len(followers) <= 18:
            palette = [c for j, c in enumerate(cast(list, cast(ListedColormap, matplotlib.colormaps["tab20"]).colors)) if j not in (6, 7)]
        else:
            cmap = matplotlib.colormaps["viridis"]
            palette = [cmap(x) for x in np.linspace(0.0, 0.9, len(followers))]
        out: list[Any] = [None] * n
        for j, i in enumerate(followers):
            out[i] = palette[j % len(palette)]
        out[lead] = LEADER_COLOR
        return out

    def edges(self) -> list[tuple[int, int]]:
        return sorted({(int(min(i, j)), int(max(i, j))) for i, j in zip(self.form.edge_i, self.form.edge_j)})

    def status(self) -> str:
        m = self.metrics
        if not m.get("complete", False):
            return f"partial run, {len(self.traj.tick) - 1} ticks"
        if m.get("arrived"):
            return f"arrived at k={m.get('arrival_tick')}"
        why = "oscillating" if m.get("oscillating") else m.get("reason", "ended")
        return f"not arrived ({why}, k={m.get('ticks')})"


def _load(run_dir: Path) -> _Run:
    run_dir = Path(run_dir)
    scenario = load_json(run_dir / "scenario.json")
    traj = load_trajectory(run_dir)
    if len(traj.tick) == 0:
        raise ValueError(f"{run_dir}: empty trajectory")
    try:
        metrics = json.loads((run_dir / "metrics.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        metrics = {"complete": False}
    return _Run(run_dir, scenario, Formation.from_scenario(scenario), traj, read_events(run_dir), metrics)


def _save(fig: Figure, path: Path, tight: bool = False) -> Path:
    FigureCanvasAgg(fig)
    extra: dict[str, Any] = {"bbox_inches": "tight", "pad_inches": 0.12} if tight else {}
    fig.savefig(path, dpi=DPI, **extra)
    fig.clear()
    return path


def _limits(points: np.ndarray, margin: float) -> tuple[tuple[float, float], tuple[float, float]]:
    lo = points.min(axis=0) - margin
    hi = points.max(axis=0) + margin
    return (float(lo[0]), float(hi[0])), (float(lo[1]), float(hi[1]))


def _draw_obstacles(ax: Axes, run: _Run, size: float = 60) -> None:
    obs = run.form.obstacles
    if len(obs):
        ax.scatter(obs[:, 0], obs[:, 1], marker="x", s=size, c="black", linewidths=2.0, zorder=6)


def _draw_ranges(ax: Axes, run: _Run, resolution: int = 300) -> None:
    """Shade the union of the obstacles' action ranges (distance <= rho_m) over the axes' current
    limits: one region, so overlapping ranges do not pile up into dark blobs. Call after set_xlim."""
    if len(run.form.obstacles) == 0:
        return
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    xs, ys = np.linspace(x0, x1, resolution), np.linspace(y0, y1, resolution)
    gx, gy = np.meshgrid(xs, ys)
    dist, _ = nearest_obstacle(np.column_stack([gx.ravel(), gy.ravel()]), run.form.obstacles)
    dist = dist.reshape(gx.shape)
    if dist.min() > run.rho_m:
        return
    ax.contourf(gx, gy, dist, levels=[-1.0, run.rho_m], colors=[OBSTACLE_RANGE_COLOR], alpha=0.16, zorder=1)
    ax.contour(gx, gy, dist, levels=[run.rho_m], colors=[OBSTACLE_RANGE_COLOR], linewidths=0.6, linestyles="--", zorder=1)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)


def _draw_target(ax: Axes, run: _Run, size: float = 260) -> None:
    t = run.form.target
    ax.scatter([t[0]], [t[1]], marker="*", s=size, c=TARGET_COLOR, edgecolors="black", linewidths=0.8, zorder=7)
    tol = float(run.scenario.stop.arrival_tolerance)
    ax.add_patch(Circle(tuple(t), tol, fill=False, edgecolor="black", linewidth=0.6, linestyle=":", zorder=6))


def _draw_outline(ax: Axes, run: _Run, k: int, colors: list[Any], alpha: float, dot: float = 22, label_tick: bool = False) -> None:
    q, alive = run.traj.q[k], run.traj.alive[k]
    segs = [(q[i], q[j]) for i, j in run.edges() if alive[i] and alive[j]]
    if segs:
        ax.add_collection(LineCollection(segs, colors="0.25", linewidths=0.9, alpha=alpha, zorder=4))
    lead = int(run.traj.leader[k])
    live = np.flatnonzero(alive)
    followers = [i for i in live if i != lead]
    if followers:
        ax.scatter(q[followers, 0], q[followers, 1], s=dot, c=[colors[i] for i in followers], edgecolors="black",
                   linewidths=0.4, alpha=max(alpha, 0.6), zorder=5)
    if alive[lead]:
        ax.scatter([q[lead, 0]], [q[lead, 1]], s=dot * 2.2, marker="D", c=LEADER_COLOR, edgecolors="black",
                   linewidths=0.6, alpha=max(alpha, 0.6), zorder=5)
    if label_tick:
        ax.annotate(f"k={int(run.traj.tick[k])}", q[lead], xytext=(6, -10), textcoords="offset points", fontsize=7,
                    color="0.3", zorder=8)


def _paths(ax: Axes, run: _Run, colors: list[Any], lw: float = 1.3, labels: bool = True) -> list[Line2D]:
    handles = []
    names = agent_labels(run.n, run.start_leader)
    handovers = _handover_rows(run.traj.leader)
    if handovers:
        names[run.start_leader] = f"R{run.start_leader + 1}, leader to k={int(run.traj.tick[handovers[0]])}"
    q, alive = run.traj.q, run.traj.alive
    many = run.n > MAX_LEGEND_AGENTS
    order = [run.start_leader] + [i for i in range(run.n) if i != run.start_leader]  # legend: leader first
    for i in order:
        rows = np.flatnonzero(alive[:, i])
        end = rows[-1] + 1 if len(rows) else 1
        is_lead = i == run.start_leader
        label = names[i] if labels and (is_lead or not many) else None
        (line,) = ax.plot(q[:end, i, 0], q[:end, i, 1], color=colors[i], lw=lw * (1.6 if is_lead else 1.0),
                          label=label, zorder=3 if is_lead else 2)
        if label:
            handles.append(line)
    if labels and many:
        handles.append(Line2D([], [], color=colors[(run.start_leader + 1) % run.n], lw=lw,
                              label=f"followers ({run.n - 1})"))
    return handles


def _markers(ax: Axes, run: _Run, srm: list[tuple[int, int]], collisions: list[tuple[int, dict[str, Any]]],
             deaths: dict[int, int], handovers: list[int], size: float = 1.0) -> list[Line2D]:
    """SRM triggers, collisions, lost agents and leader handovers; the legend handles of those present."""
    q = run.traj.q
    handles = []
    if srm:
        pts = np.array([q[r, a] for r, a in srm])
        ax.scatter(pts[:, 0], pts[:, 1], marker="^", s=42 * size, c=SRM_MARKER_COLOR, edgecolors="black", linewidths=0.8, zorder=8)
        handles.append(Line2D([], [], ls="", marker="^", mfc=SRM_MARKER_COLOR, mec="black", mew=0.8, ms=7,
                              label=f"SRM trigger ({len(srm)})"))
    pts = np.array([q[r, int(ev["agent"]) - 1] for r, ev in collisions if "agent" in ev]).reshape(-1, 2)
    if len(pts):
        ax.scatter(pts[:, 0], pts[:, 1], marker="o", s=60 * size, facecolors="none", edgecolors=COLLISION_COLOR, linewidths=1.4, zorder=8)
        handles.append(Line2D([], [], ls="", marker="o", mfc="none", mec=COLLISION_COLOR, mew=1.4, label=f"collision ({len(collisions)})"))
    if deaths:
        pts = np.array([q[r, a] for a, r in deaths.items()])
        ax.scatter(pts[:, 0], pts[:, 1], marker="X", s=110 * size, c="white", edgecolors="black", linewidths=1.3, zorder=9)
        if size >= 1:
            for a, r in deaths.items():
                ax.annotate(f"R{a + 1} lost (k={int(run.traj.tick[r])})", q[r, a], xytext=(7, 5), textcoords="offset points",
                            fontsize=7.5, zorder=9)
        handles.append(Line2D([], [], ls="", marker="X", mfc="white", mec="black", ms=9, label="agent lost"))
    if handovers:
        pts = np.array([q[r, run.traj.leader[r]] for r in handovers])
        ax.scatter(pts[:, 0], pts[:, 1], marker="D", s=80 * size, facecolors="none", edgecolors=LEADER_COLOR, linewidths=1.5, zorder=9)
        handles.append(Line2D([], [], ls="", marker="D", mfc="none", mec=LEADER_COLOR, mew=1.5, label="new leader"))
    return handles


# where a label may go around its point: (dx, dy) in points from it, and its alignment; first the
# upper left (the place it always had), then the others
LABEL_SPOTS = [((-5, 6), "right", "bottom"), ((5, 6), "left", "bottom"), ((-5, -6), "right", "top"), ((5, -6), "left", "top"),
               ((-8, 0), "right", "center"), ((8, 0), "left", "center"), ((0, 9), "center", "bottom"), ((0, -9), "center", "top")]


def place_labels(points: np.ndarray, widths: np.ndarray, avoid: np.ndarray, height: float = 9.0,
                 clearance: float = 3.5) -> list[int]:
    """For each label of a point (``points`` (N, 2) in points, ``widths`` (N,) in points) the index of
    its spot in :data:`LABEL_SPOTS`: greedily, the first spot whose box overlaps no label placed before
    and covers no point of ``avoid`` (M, 2) (the dots, the arrows' tips) within ``clearance``, else the
    spot that overlaps least (pure: no matplotlib)."""
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    avoid = np.asarray(avoid, dtype=float).reshape(-1, 2)
    boxes: list[tuple[float, float, float, float]] = []
    chosen = []

    def box(i: int, spot: int) -> tuple[float, float, float, float]:
        (dx, dy), ha, va = LABEL_SPOTS[spot]
        x, y, w = points[i, 0] + dx, points[i, 1] + dy, float(widths[i])
        x0 = x - w if ha == "right" else x - w / 2 if ha == "center" else x
        y0 = y - height if va == "top" else y - height / 2 if va == "center" else y
        return x0, y0, x0 + w, y0 + height

    def overlap(a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> float:
        return max(0.0, min(a[2], b[2]) - max(a[0], b[0])) * max(0.0, min(a[3], b[3]) - max(a[1], b[1]))

    for i in range(len(points)):
        others = avoid[~np.all(np.abs(avoid - points[i]) < 1e-9, axis=1)]  # its own dot is beside it by design
        costs = []
        for spot in range(len(LABEL_SPOTS)):
            b = box(i, spot)
            covered = ((others[:, 0] > b[0] - clearance) & (others[:, 0] < b[2] + clearance)
                       & (others[:, 1] > b[1] - clearance) & (others[:, 1] < b[3] + clearance))
            costs.append(sum(overlap(b, other) for other in boxes) + 40.0 * float(covered.sum()))
        best = int(np.argmin(costs))  # ties: the earlier spot
        chosen.append(best)
        boxes.append(box(i, best))
    return chosen


def _handover_rows(leader: np.ndarray) -> list[int]:
    return [int(r) for r in np.flatnonzero(np.diff(np.asarray(leader)) != 0) + 1]


def _zoom_region(run: _Run) -> tuple[int, np.ndarray] | None:
    """(row, obstacle) of the first obstacle any live agent comes within rho_m of, if any."""
    obs = run.form.obstacles
    if len(obs) == 0:
        return None
    dist = np.where(run.traj.alive, obstacle_distances(run.traj.q, obs), np.inf)
    row = _first_within(dist.min(axis=1), run.rho_m)
    if row is None:
        return None
    agent = int(np.argmin(dist[row]))
    _, j = nearest_obstacle(run.traj.q[row, agent], obs)
    return row, obs[int(j[0])]


def _obstacle_handles(run: _Run) -> list[Line2D]:
    if len(run.form.obstacles) == 0:
        return []
    return [
        Line2D([], [], ls="", marker="x", color="black", mew=2, ms=8, label="obstacle"),
        Line2D([], [], ls="", marker="o", ms=11, mfc=(0.5, 0.5, 0.5, 0.2), mec=OBSTACLE_RANGE_COLOR,
               label=f"action range ρm={run.rho_m:g}"),
    ]


def plot_paths(run: _Run, path: Path) -> Path:
    q, n = run.traj.q, run.n
    colors = run.colors()
    fig = Figure(figsize=(9.2, 7.4))
    fig.subplots_adjust(left=0.08, right=0.80, bottom=0.07, top=0.95)
    ax = fig.add_subplot()
    _draw_obstacles(ax, run)
    _draw_target(ax, run)
    outlines = outline_indices(q, run.traj.leader, 6)
    for m, k in enumerate(outlines):
        _draw_outline(ax, run, k, colors, alpha=0.35 + 0.55 * m / max(len(outlines) - 1, 1), label_tick=True)
    handles = _paths(ax, run, colors)
    ax.scatter(q[0, :, 0], q[0, :, 1], s=40, facecolors="white", edgecolors=colors, linewidths=1.5, zorder=6)
    srm = srm_trigger_rows(run.traj, run.events)
    collisions = event_rows(run.traj.tick, run.events, "collision")
    deaths = death_rows(run.traj.alive)
    handovers = _handover_rows(run.traj.leader)
    handles += _markers(ax, run, srm, collisions, deaths, handovers)
    handles += [
        Line2D([], [], ls="", marker="o", mfc="white", mec="0.3", mew=1.5, label="start"),
        Line2D([], [], color="0.25", lw=0.9, marker="o", ms=4, mfc="0.5", mec="black", label="formation at k"),
        *_obstacle_handles(run),
        Line2D([], [], ls="", marker="*", ms=14, mfc=TARGET_COLOR, mec="black", label="target"),
    ]
    pts = np.vstack([q.reshape(-1, 2), run.form.obstacles.reshape(-1, 2), run.form.target[None, :]])
    xlim, ylim = _limits(pts, max(run.rho_m, 0.8) + 0.3)
    ax.set_xlim(xlim)
    ax.set_ylim(ylim)
    ax.set_aspect("equal", adjustable="box")
    _draw_ranges(ax, run, 400)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.grid(True, alpha=0.25)
    ax.set_title(f"{run.scenario.name}: paths of {n} agents ({run.status()})")
    # legend outside the axes, anchored to its right edge (which moves with the equal-aspect box);
    # the figure is saved with a tight bounding box so nothing is clipped
    legend = ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0, fontsize=8.5,
                       frameon=False, ncol=2 if len(handles) > 26 else 1)
    zoom = _zoom_region(run)
    if zoom is not None:
        _inset(ax, legend, run, colors, zoom, srm, collisions, deaths)
    return _save(fig, path, tight=True)


# the zoom's side, in inches, and the least that is still readable
ZOOM_INCHES = 2.6
ZOOM_MIN_INCHES = 1.8


def _inset(ax: Axes, legend: Any, run: _Run, colors: list[Any], zoom: tuple[int, np.ndarray], srm: list[tuple[int, int]],
           collisions: list[tuple[int, dict[str, Any]]], deaths: dict[int, int]) -> None:
    """The zoom on the first obstacle met, beside the paths (under the legend, else right of it): inside
    the axes it would hide part of the paths, and the paper's shapes leave no corner free."""
    row, centre = zoom
    half = 2.2 * run.rho_m
    fig = cast("Figure", ax.get_figure())
    ax.apply_aspect()  # the equal-aspect box as it is drawn: the legend and the zoom are placed by it
    renderer = FigureCanvasAgg(fig).get_renderer()  # the legend's size, as savefig will lay it out
    to_axes = ax.transAxes.inverted()
    box = legend.get_window_extent(renderer)
    (legend_x1, legend_y0) = to_axes.transform((box.x1, box.y0))
    axes_box = ax.get_window_extent(renderer)
    inch = fig.dpi
    title_room, labels_room = 22.0 / axes_box.height, 18.0 / axes_box.width  # its title above, its y tick labels left
    side_h = ZOOM_INCHES * inch / axes_box.height
    room = legend_y0 - title_room - 0.02
    if room * axes_box.height >= ZOOM_MIN_INCHES * inch:  # under the legend
        side_h = min(side_h, room)
        x0, y0 = 1.02 + labels_room, 0.0
    else:  # a long legend: right of it, at the bottom
        x0, y0 = legend_x1 + 0.03 + labels_room, 0.0
    side_w = side_h * axes_box.height / axes_box.width
    axins = ax.inset_axes((x0, y0, side_w, side_h))
    _draw_obstacles(axins, run, size=40)
    _paths(axins, run, colors, lw=1.1, labels=False)
    _draw_outline(axins, run, row, colors, alpha=0.9, dot=16)
    _markers(axins, run, srm, collisions, deaths, [], size=0.7)
    axins.set_xlim(centre[0] - half, centre[0] + half)
    axins.set_ylim(centre[1] - half, centre[1] + half)
    axins.set_aspect("equal")
    _draw_ranges(axins, run, 200)
    axins.tick_params(labelsize=6.5)
    axins.set_title(f"zoom (dashed box): first obstacle met,\nformation at k={int(run.traj.tick[row])}", fontsize=7.5)
    axins.set_facecolor("white")
    from matplotlib.patches import Rectangle

    ax.add_patch(Rectangle((centre[0] - half, centre[1] - half), 2 * half, 2 * half, fill=False, edgecolor="0.35", lw=1.0, ls="--",
                           zorder=7))


def plot_scenes(run: _Run, path: Path) -> Path:
    traj, form = run.traj, run.form
    colors = run.colors()
    arrived = bool(target_distance_series(traj.q[-1:], traj.leader[-1:], form.target)[0] <= run.scenario.stop.arrival_tolerance)
    scenes = choose_scenes(traj.q, traj.leader, traj.alive, form.obstacles, run.rho_m, arrived=arrived)
    # one window size for all panels (comparable scale): the widest formation plus the action range
    live_q = np.where(traj.alive[..., None], traj.q, np.nan)
    with warnings.catch_warnings():  # rows where every agent is dead are all-NaN: fine here
        warnings.simplefilter("ignore", RuntimeWarning)
        spread = np.nanmax(np.abs(live_q - np.nanmean(live_q, axis=1, keepdims=True)))
    half = float(np.nan_to_num(spread, nan=1.0)) + run.rho_m + 1.0
    fig = Figure(figsize=(9.6, 9.6), layout="constrained")
    axes = fig.subplots(2, 2)
    lead_path = leader_positions(traj.q, traj.leader)
    for ax, scene in zip(axes.flat, scenes):
        k = scene.index
        _draw_obstacles(ax, run)
        _draw_target(ax, run)
        for i in range(run.n):
            ax.plot(traj.q[: k + 1, i, 0], traj.q[: k + 1, i, 1], color=colors[i], lw=1.0, alpha=0.35, zorder=2)
        _draw_desired(ax, run, k)
        _draw_outline(ax, run, k, colors, alpha=1.0, dot=40)
        _draw_commands(ax, run, k, half)
        hot = np.flatnonzero(traj.alive[k] & traj.srm_active[k])
        if len(hot):
            ax.scatter(traj.q[k, hot, 0], traj.q[k, hot, 1], s=170, facecolors="none", edgecolors=SRM_MARKER_COLOR, linewidths=2.5,
                       zorder=4)
        lost = np.flatnonzero(~traj.alive[k])
        if len(lost):
            ax.scatter(traj.q[k, lost, 0], traj.q[k, lost, 1], marker="X", s=110, c="white", edgecolors="black", linewidths=1.3, zorder=9)
        centre = np.nanmean(live_q[k], axis=0) if traj.alive[k].any() else lead_path[k]
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        if run.n <= 12:
            _label_agents(ax, run, k, half, centre)
        ax.set_aspect("equal")
        _draw_ranges(ax, run, 250)
        ax.grid(True, alpha=0.25)
        ax.tick_params(labelsize=8)
        title = f"{scene.title}\nk={int(traj.tick[k])}"
        ax.set_title(title, fontsize=10, color="black" if scene.happened else "0.4")
    legend = [
        Line2D([], [], ls="", marker="D", mfc=LEADER_COLOR, mec="black", ms=7, label="leader"),
        Line2D([], [], ls="", marker="o", mfc=colors[(run.start_leader + 1) % run.n], mec="black", ms=6, label="follower"),
        Line2D([], [], color="0.25", lw=0.9, label="graph edge"),
        Line2D([], [], color="0.45", lw=0.8, ls="--", marker="o", mfc="none", ms=6, label="desired shape"),
        Line2D([], [], color="0.1", lw=1.0, marker=r"$\rightarrow$", ms=9, ls="", label="command u"),
        *_obstacle_handles(run),
        Line2D([], [], ls="", marker="*", ms=13, mfc=TARGET_COLOR, mec="black", label="target"),
    ]
    if (~traj.alive).any():
        legend.append(Line2D([], [], ls="", marker="X", mfc="white", mec="black", ms=9, label="agent lost"))
    if traj.srm_active.any():
        legend.append(Line2D([], [], ls="", marker="o", ms=13, mfc="none", mec=SRM_MARKER_COLOR, mew=2.5, label="SRM active"))
    fig.legend(handles=legend, loc="outside lower center", ncol=4, fontsize=8.5, frameon=False)
    fig.suptitle(f"{run.scenario.name}: four scenes ({run.status()})")
    return _save(fig, path)


def _label_agents(ax: Axes, run: _Run, k: int, half: float, centre: np.ndarray) -> None:
    """"Leader", "R1", ... beside the live agents of row ``k``, each where it overlaps no other label,
    dot or arrow tip (see :func:`place_labels`)."""
    traj = run.traj
    live = np.flatnonzero(traj.alive[k])
    if not len(live):
        return
    fig = cast("Figure", ax.get_figure())
    ax_pt = min(ax.get_position().width * fig.get_size_inches()[0], ax.get_position().height * fig.get_size_inches()[1]) * 72.0
    per_unit = ax_pt / (2 * half)  # points per data unit: the window is square, of side 2 * half

    def pt(xy: np.ndarray) -> np.ndarray:
        return (np.asarray(xy) - centre) * per_unit

    names = ["Leader" if i == traj.leader[k] else f"R{i + 1}" for i in live.tolist()]
    scale = 0.12 * half / float(run.scenario.limits.v_max)  # as _draw_commands draws them
    tips = traj.q[k, live] + traj.u[k, live] * scale
    middles = traj.q[k, live] + traj.u[k, live] * scale / 2
    dots = pt(traj.q[k, live])
    spots = place_labels(dots, np.array([4.6 * len(name) for name in names]), np.vstack([dots, pt(tips), pt(middles)]))
    for i, name, spot in zip(live.tolist(), names, spots):
        offset, ha, va = LABEL_SPOTS[spot]
        ax.annotate(name, traj.q[k, i], xytext=offset, textcoords="offset points", fontsize=7.5, ha=ha, va=va, color="0.15", zorder=9)


def _draw_desired(ax: Axes, run: _Run, k: int) -> None:
    """The desired shape placed on the leader of row k (hollow circles, dashed edges)."""
    lead = int(run.traj.leader[k])
    want = run.traj.q[k, lead] + run.form.offsets - run.form.offsets[lead]
    segs = [(want[i], want[j]) for i, j in run.edges()]
    if segs:
        ax.add_collection(LineCollection(segs, colors="0.45", linewidths=0.8, linestyles="--", alpha=0.7, zorder=3))
    ax.scatter(want[:, 0], want[:, 1], s=40, facecolors="none", edgecolors="0.45", linewidths=0.8, zorder=3)


def _draw_commands(ax: Axes, run: _Run, k: int, half: float) -> None:
    q, u, alive = run.traj.q[k], run.traj.u[k], run.traj.alive[k]
    v_max = float(run.scenario.limits.v_max)
    live = np.flatnonzero(alive & (np.linalg.norm(u, axis=1) > 0))
    if len(live) == 0:
        return
    scale = 0.12 * half / v_max  # an arrow at full speed is 12 % of the window's half-width
    ax.quiver(q[live, 0], q[live, 1], u[live, 0] * scale, u[live, 1] * scale, angles="xy", scale_units="xy", scale=1,
              width=0.006, color="0.1", zorder=7)


def plot_errors(run: _Run, path: Path) -> Path:
    traj, form = run.traj, run.form
    t = traj.tick
    err_max, err_rms = formation_error_series(traj.q, form.offsets, traj.leader, traj.alive)
    dist = target_distance_series(traj.q, traj.leader, form.target)
    clear = np.where(traj.alive, obstacle_distances(traj.q, form.obstacles), np.inf).min(axis=1)
    sep = agent_separation_series(traj.q, traj.alive)
    tol = float(run.scenario.stop.arrival_tolerance)
    lim = run.scenario.limits

    fig = Figure(figsize=(9.0, 10.4), layout="constrained")
    ax1, ax2, ax3, ax4 = fig.subplots(4, 1, sharex=True, height_ratios=[1.0, 1.0, 1.0, 0.6])
    ax1.plot(t, err_max, color="C0", lw=1.4, label="max over agents")
    ax1.plot(t, err_rms, color="C2", lw=1.2, label="rms over agents")
    ax1.axhline(run.scenario.stop.formation_tolerance, color="0.4", ls=":", lw=1.0,
                label=f"formation tolerance {run.scenario.stop.formation_tolerance:g}")
    start = run.scenario.stop.transit_from
    inside = t >= start
    if inside.any() and np.isfinite(err_max[inside]).any():
        # the transit window of metrics.json's transit_formation_error_max: what the final error hides
        worst = float(np.nanmax(err_max[inside]))
        ax1.axvline(start, color="0.55", lw=0.9, ls="--", label=f"transit from k={start}")
        ax1.axhline(worst, color="C3", lw=1.0, ls="--", label=f"transit max {worst:.3g}")
    ax1.set_ylabel("formation error")
    ax2.plot(t, dist, color=LEADER_COLOR, lw=1.4, label="leader to target")
    ax2.axhline(tol, color="0.4", ls=":", lw=1.0, label=f"arrival tolerance {tol:g}")
    ax2.set_ylabel("distance to target")
    if np.isfinite(clear).any():
        ax3.plot(t, np.where(np.isfinite(clear), clear, np.nan), color="black", lw=1.2, label="nearest obstacle")
        ax3.axhline(run.rho_m, color="0.4", ls="--", lw=1.0, label=f"action range ρm={run.rho_m:g}")
        ax3.axhline(lim.agent_radius + lim.obstacle_radius, color=COLLISION_COLOR, ls=":", lw=1.0, label="agent–obstacle contact")
    if np.isfinite(sep).any():
        ax3.plot(t, np.where(np.isfinite(sep), sep, np.nan), color="C0", lw=1.2, label="nearest other agent")
        ax3.axhline(2 * lim.agent_radius, color="C0", ls=":", lw=1.0, label="agent–agent contact")
    ax3.set_ylabel("clearance")
    _reversals(ax4, run)
    ax4.set_xlabel("tick k")
    for ax in (ax1, ax2, ax3):
        ax.set_yscale("log")
        ax.grid(True, which="major", alpha=0.3)
        ax.grid(True, which="minor", alpha=0.08)
    _event_marks(ax1, ax2, ax3, run)
    for ax in (ax1, ax2, ax3, ax4):
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    span = max(int(t[-1] - t[0]), 1)
    ax4.set_xlim(t[0], t[0] + span * 1.015)  # a little room so a line at the last tick shows
    fig.suptitle(f"{run.scenario.name}: errors and clearances ({run.status()})")
    return _save(fig, path)


def _reversals(ax: Axes, run: _Run) -> None:
    """The oscillation panel: for the worst agent, the share of its last ``OSCILLATION_WINDOW`` steps
    that reversed (the verdict's figure, tick by tick), and the verdict's threshold."""
    traj, lim = run.traj, run.scenario.limits
    rev = step_reversals(traj.q, traj.alive, lim.v_max * lim.dt).astype(float)
    if len(rev):
        window = np.ones(OSCILLATION_WINDOW) / OSCILLATION_WINDOW
        trailing = np.stack([np.convolve(rev[:, i], window)[: len(rev)] for i in range(rev.shape[1])], axis=1)
        ax.plot(traj.tick[2:], trailing.max(axis=1), color="C4", lw=1.3,
                label=f"worst agent: share of its last {OSCILLATION_WINDOW} steps reversed")
    ax.axhline(OSCILLATION_SHARE, color="0.4", ls=":", lw=1.0, label=f"oscillating from {OSCILLATION_SHARE:.0%}")
    ax.set_ylim(-0.03, 1.03)
    ax.set_ylabel("reversals")
    ax.grid(True, alpha=0.3)


def _event_marks(ax1: Axes, ax2: Axes, ax3: Axes, run: _Run) -> None:
    """SRM triggers as a rug along the bottom of every panel, SRM-active spans shaded, arrival,
    collisions, lost agents and leader handovers as vertical lines."""
    traj = run.traj
    t = traj.tick
    srm = srm_trigger_rows(traj, run.events)
    active = np.asarray(traj.srm_active, dtype=bool).any(axis=1)
    for ax in (ax1, ax2, ax3):
        if active.any():
            ax.fill_between(t, 0, 1, where=active, transform=ax.get_xaxis_transform(), color=SRM_COLOR, alpha=0.12,
                            linewidth=0, step="post", label="SRM active" if ax is ax1 else None)
        if srm:
            ts = [t[r] for r, _ in srm]
            ax.plot(ts, [0.02] * len(ts), ls="", marker="|", ms=12, mew=1.5, color=SRM_COLOR, transform=ax.get_xaxis_transform(),
                    label=f"SRM trigger ({len(srm)})" if ax is ax1 else None, zorder=5)
        for row, _ in event_rows(t, run.events, "arrival")[:1]:
            ax.axvline(t[row], color="green", lw=1.0, ls="--", label=f"arrival k={t[row]}" if ax is ax2 else None)
        for m, (row, _ev) in enumerate(event_rows(t, run.events, "collision")):
            ax.axvline(t[row], color=COLLISION_COLOR, lw=0.8, alpha=0.6, label="collision" if ax is ax3 and m == 0 else None)
        for m, row in enumerate(death_rows(traj.alive).values()):
            ax.axvline(t[row], color="black", lw=1.0, ls="-.", label="agent lost" if ax is ax1 and m == 0 else None)
        for m, row in enumerate(_handover_rows(traj.leader)):
            ax.axvline(t[row], color=LEADER_COLOR, lw=1.0, ls="-.", label="leader handover" if ax is ax2 and m == 0 else None)


def write_all(run_dir: Path, parallel: bool = True) -> list[Path]:
    """Draw the figures of a run directory into it; returns the paths of the PNGs written.

    With ``parallel`` the scenes (the slowest figure) are drawn in a forked child while this
    process draws the other two, so on two cores the three take about the time of two: the
    triangle's figures 2.2-3.2 -> 1.3-1.8 s here (alternating, warm), most of what
    ``up --shape triangle`` waited for after its last tick.  Where that child cannot be forked,
    fails or takes too long, this process draws the scenes itself (so a drawing error is raised
    here, as without it)."""
    run = _load(Path(run_dir))
    scenes = run.dir / "scenes.png"
    aside = scenes.with_name(f".scenes-{os.getpid()}.png")  # the child's, renamed when complete
    child = _draw_in_child(lambda: plot_scenes(run, aside)) if parallel else None
    exit_code: int | None = None  # the child's, once reaped
    try:
        paths = plot_paths(run, run.dir / "paths.png")
        errors = plot_errors(run, run.dir / "errors.png")
        if child is not None:
            exit_code = _wait_child(child)
    finally:
        if child is not None and exit_code is None:  # an error here, Ctrl-C, or a child still drawing: it goes now
            _stop_child(child)
        if exit_code != 0:
            aside.unlink(missing_ok=True)
    if exit_code == 0:
        os.replace(aside, scenes)
    else:
        plot_scenes(run, scenes)
    return [paths, scenes, errors]


CHILD_TIMEOUT_S = 120.0  # a child drawing longer than this is taken for stuck: the figure is drawn here


def _draw_in_child(draw: Callable[[], object]) -> int | None:
    """Fork a child that runs ``draw`` and exits 0 (1 on any error, silently: the parent draws it
    again and raises); None where there is no fork (or no ``/proc/self/fd``, see
    :func:`reopen_font_files`).  The child ignores Ctrl-C (the parent stops it) and dies with the
    parent (``PR_SET_PDEATHSIG``): no orphan either way."""
    if not hasattr(os, "fork") or not os.path.isdir(FD_DIR):
        return None
    try:
        pid = os.fork()
    except OSError:
        return None
    if pid:
        return pid
    code = 1
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        die_with_parent()
        reopen_font_files()
        draw()
        code = 0
    except BaseException:  # any error: the parent draws it again and reports it
        pass
    finally:
        os._exit(code)


FD_DIR = "/proc/self/fd"
FONT_SUFFIXES = (".ttf", ".otf", ".ttc", ".afm", ".pfa", ".pfb")


def reopen_font_files() -> int:
    """In a forked child: give every font file it inherited open a file description of its own,
    on the same descriptor number; returns how many.

    A forked child shares its parent's open file descriptions, and with them their offsets.
    FreeType reads a font by seeking and reading, and matplotlib keeps the fonts it used open (in
    font objects a child can still reach, e.g. through the mathtext cache): two processes drawing
    text from the same font then move each other's offset between a seek and its read, and one of
    them reads another glyph's bytes (``FT_Load_Glyph ... invalid outline``)."""
    count = 0
    for name in os.listdir(FD_DIR):
        try:
            fd = int(name)
            path = os.readlink(f"{FD_DIR}/{name}")
        except (ValueError, OSError):  # the listing's own descriptor, closed since
            continue
        if not path.lower().endswith(FONT_SUFFIXES):
            continue
        offset = os.lseek(fd, 0, os.SEEK_CUR)
        fresh = os.open(path, os.O_RDONLY)
        try:
            os.dup2(fresh, fd, inheritable=os.get_inheritable(fd))
        finally:
            os.close(fresh)
        os.lseek(fd, offset, os.SEEK_SET)
        count += 1
    return count


def _wait_child(pid: int) -> int | None:
    """The child's exit code, or None if it is still running after :data:`CHILD_TIMEOUT_S`."""
    deadline = time.monotonic() + CHILD_TIMEOUT_S
    while time.monotonic() < deadline:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            return os.waitstatus_to_exitcode(status)
        time.sleep(0.01)
    return None


def _stop_child(pid: int) -> None:
    """Kill and reap a child not reaped yet (its pid cannot have been reused)."""
    with contextlib.suppress(ProcessLookupError, ChildProcessError):
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)


__all__ = [
    "Scene",
    "agent_labels",
    "agent_separation_series",
    "choose_scenes",
    "death_rows",
    "emptiest_corner",
    "event_rows",
    "formation_error_series",
    "leader_positions",
    "nearest_obstacle",
    "obstacle_distances",
    "outline_indices",
    "plot_errors",
    "plot_paths",
    "plot_scenes",
    "srm_trigger_rows",
    "target_distance_series",
    "write_all",
]
