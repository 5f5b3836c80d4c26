"""An animation of a run's paths (GIF or MP4) for slides and papers: matplotlib only.

Each frame shows the obstacles with their ``rho_m`` circles, the target, every agent's path so
far, the agents (leader red, dead grey, frozen cyan, SRM active ringed orange), the formation
graph's edges, the tick counter, and a legend of those marks below the axes.  Long runs are subsampled to at most ``max_frames`` frames
(:func:`frame_rows`); the last tick is always the last frame.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # no display, ever

import numpy as np
from matplotlib.animation import FFMpegWriter, FuncAnimation, PillowWriter
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle

from licm_swarm.view import frames
from licm_swarm.view.rundata import RunData

MAX_FRAMES = 200
FPS = 20


class NoEncoder(Exception):
    """MP4 needs ffmpeg, which is not installed (one line for the user)."""


def frame_rows(k: int, max_frames: int = MAX_FRAMES) -> list[int]:
    """Rows of a K-row trajectory that become frames: every ``ceil(K / max_frames)``-th row, and the last."""
    if k <= 0:
        return []
    step = max(1, -(-k // max_frames))
    rows = list(range(0, k, step))
    if rows[-1] != k - 1:
        rows.append(k - 1)
    return rows


def _rgb(c: tuple[int, ...]) -> tuple[float, float, float, float]:
    return (c[0] / 255, c[1] / 255, c[2] / 255, (c[3] if len(c) > 3 else 255) / 255)


def legend_handles(data: RunData) -> list[Line2D]:
    """What a frame's marks mean: the agents' colours (dead and frozen only when the run has them), the
    SRM ring, the graph, the paths, the obstacles with their action range, the target."""
    ticks = data.ticks

    def dot(color: tuple[int, ...], label: str, size: float = 6.5) -> Line2D:
        return Line2D([], [], ls="", marker="o", ms=size, mfc=_rgb(color), mec="black", mew=0.5, label=label)

    handles = [dot(frames.LEADER, "leader", 8.5), dot(frames.FOLLOWER, "follower")]
    if (~ticks.alive).any():
        handles.append(dot(frames.DEAD, "dead"))
    if ticks.frozen.any():
        handles.append(dot(frames.FROZEN, "frozen"))
    handles += [
        Line2D([], [], ls="", marker="o", ms=11, mfc="none", mec=_rgb(frames.SRM), mew=1.5, label="SRM active"),
        Line2D([], [], color=_rgb(frames.GRAPH_EDGE), lw=0.8, label="graph edge"),
        Line2D([], [], color=_rgb(frames.FOLLOWER), lw=1.0, alpha=0.5, label="path"),
    ]
    if len(data.static.form.obstacles):
        handles += [Line2D([], [], ls="", marker="x", color="black", ms=7, label="obstacle"),
                    Line2D([], [], ls="", marker="o", ms=11, mfc="none", mec=_rgb(frames.RHO_M),
                           label=f"action range ρm={data.static.rho_m:g}")]
    handles.append(Line2D([], [], ls="", marker="*", ms=12, mfc=_rgb(frames.TARGET), mec="black", label="target"))
    return handles


def animate(data: RunData, out: Path, fmt: str, max_frames: int = MAX_FRAMES, fps: int = FPS, dpi: int = 80) -> int:
    """Write the animation; returns the number of frames."""
    if fmt == "mp4" and shutil.which("ffmpeg") is None:
        raise NoEncoder("export --format mp4 needs ffmpeg, which is not installed here (e.g. apt-get install ffmpeg); "
                        "--format gif needs nothing more")
    static, ticks = data.static, data.ticks
    q, n = ticks.q, static.n
    rows = frame_rows(len(ticks), max_frames)
    fig = Figure(figsize=(6.4, 6.6))
    fig.subplots_adjust(left=0.1, right=0.97, top=0.94, bottom=0.19)  # the legend below the axes
    ax = fig.add_subplot(1, 1, 1)
    pts = np.concatenate([q.reshape(-1, 2), static.form.obstacles.reshape(-1, 2), static.form.target[None, :]])
    lo, hi = pts.min(axis=0) - 1.0, pts.max(axis=0) + 1.0
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.grid(True, alpha=0.2)
    for o in static.form.obstacles:
        ax.add_patch(Circle((float(o[0]), float(o[1])), static.rho_m, fill=False, ls="--", lw=0.8, color=_rgb(frames.RHO_M)))
    if len(static.form.obstacles):
        ax.scatter(static.form.obstacles[:, 0], static.form.obstacles[:, 1], marker="x", color="black", s=50, zorder=3)
    ax.scatter([static.form.target[0]], [static.form.target[1]], marker="*", s=250, color=_rgb(frames.TARGET), edgecolor="black", zorder=3)
    paths = LineCollection([], linewidths=1.0, colors=[_rgb(frames.FOLLOWER)], alpha=0.5)
    edges = LineCollection([], linewidths=0.8, colors=[_rgb(frames.GRAPH_EDGE)])
    ax.add_collection(paths)
    ax.add_collection(edges)
    agents = ax.scatter(q[0, :, 0], q[0, :, 1], s=40, zorder=4, edgecolors="black", linewidths=0.5)
    srm = ax.scatter([], [], s=160, facecolors="none", edgecolors=[_rgb(frames.SRM)], linewidths=1.5, zorder=5)
    label = ax.text(0.02, 0.97, "", transform=ax.transAxes, va="top", fontsize=11, family="monospace")
    ax.set_title(f"{static.name} ({n} agents)" + (" - partial run" if data.partial else ""))
    fig.legend(handles=legend_handles(data), loc="lower center", ncol=4, fontsize=7.5, frameon=False)

    def draw(frame: int) -> None:
        r = rows[frame]
        paths.set_segments([q[: r + 1, i] for i in range(n)])
        edges.set_segments(list(frames.graph_strips(q[r], ticks.alive[r], static.edges)))
        leader = int(ticks.leader[r])
        agents.set_offsets(q[r])
        agents.set_facecolor([_rgb(tuple(c)) for c in frames.agent_colors(ticks.alive[r], ticks.frozen[r], leader).tolist()])
        sizes = np.full(n, 40.0)
        sizes[leader] = 90.0
        agents.set_sizes(sizes)
        on = ticks.srm[r] & ticks.alive[r]
        srm.set_offsets(q[r][on] if on.any() else np.zeros((0, 2)))
        label.set_text(f"k = {int(ticks.tick[r])}   alive {int(ticks.alive[r].sum())}/{n}")

    anim = FuncAnimation(fig, draw, frames=len(rows), interval=1000 / fps, blit=False, repeat=False)
    writer = PillowWriter(fps=fps) if fmt == "gif" else FFMpegWriter(fps=fps, codec="libx264", extra_args=["-pix_fmt", "yuv420p"])
    anim.save(str(out), writer=writer, dpi=dpi)
    return len(rows)
