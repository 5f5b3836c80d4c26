"""Figures of a sweep (heatmaps for two keys, line plots with error bands for one) and of a comparison.

Drawn from the tables alone (``sweep.json``, ``sweep_cells.csv``), so ``licm-swarm plot SWEEP_DIR``
redraws them without touching the runs.  A cell where not every run arrived is never coloured as
good: in a heatmap it is grey and hatched with its value (an em dash where no run has one) and "k/n
arrived" written in it, named in the legend, and a panel with no coloured cell has no colour bar; in
a line plot its point is a red cross, labelled "not every run arrived", and a point without a value
(the arrival tick where no run arrived) a red triangle on the top edge, never a point at 0.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path
from typing import Any

import numpy as np

from licm_swarm.supervisor.sweep import fmt_value, load_study, read_csv

# (metric, title, lower is better)
PANELS = [
    ("transit_formation_error_max", "transit formation error, max", True),
    ("transit_formation_error_rms", "transit formation error, rms", True),
    ("arrival_tick", "leader's arrival tick", True),
    ("min_obstacle_clearance", "min obstacle clearance", False),
    ("collisions", "collisions", True),
    ("srm_triggers", "SRM triggers", True),
]
NOT_ARRIVED = "not every run arrived"
NO_VALUE = "no run arrived, no value"


def _figure(w: float, h: float):
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), layout="constrained")


def _num(v: Any) -> float:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and v is not None else float("nan")


def _panels(cells: list[dict]) -> list[tuple[str, str, bool]]:
    return [p for p in PANELS if any(c.get(f"{p[0]}_mean") is not None for c in cells)]


def _numeric_axis(values: list) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)


def sweep_figures(root: Path) -> list[Path]:
    """Write the sweep's figures into its directory; returns their paths."""
    root = Path(root)
    study = load_study(root)
    cells = read_csv(root / "sweep_cells.csv")
    axes = study["axes"]
    for old in root.glob("sweep*.png"):
        old.unlink()
    out = []
    if len(axes) == 2:
        out.append(heatmaps(cells, axes, root / "sweep.png", f"{study['name']}: {axes[0]['key']} x {axes[1]['key']} "
                            f"({study['engine']}, {study['repeats']} repeat(s) per cell)"))
    if axes:
        out.append(lines(cells, axes, root / ("sweep-lines.png" if len(axes) == 2 else "sweep.png"),
                         f"{study['name']}: over {axes[0]['key']} ({study['engine']}, {study['repeats']} repeat(s), mean and 95 % CI)"))
    return out


def heatmaps(cells: list[dict], axes: list[dict], path: Path, title: str) -> Path:
    """One panel per metric: rows the first key's values, columns the second's; the mean per cell."""
    from matplotlib.colors import Normalize

    ya, xa = axes[0], axes[1]
    panels = _panels(cells)
    cols = min(3, len(panels)) or 1
    rows_n = math.ceil(len(panels) / cols) or 1
    fig = _figure(5.2 * cols, 4.3 * rows_n)
    axs = np.atleast_1d(fig.subplots(rows_n, cols)).ravel()
    index = {(fmt_value(c[ya["key"]]), fmt_value(c[xa["key"]])): c for c in cells}
    for ax, (key, name, lower_better) in zip(axs, panels):
        grid = np.full((len(ya["values"]), len(xa["values"])), np.nan)
        ok = np.zeros_like(grid, dtype=bool)
        frac = np.full_like(grid, np.nan)
        for i, yv in enumerate(ya["values"]):
            for j, xv in enumerate(xa["values"]):
                c = index.get((fmt_value(yv), fmt_value(xv)))
                if c is None:
                    continue
                grid[i, j] = _num(c.get(f"{key}_mean"))
                frac[i, j] = _num(c.get("arrived_fraction"))
                ok[i, j] = frac[i, j] == 1.0
        good = np.where(ok, grid, np.nan)  # only cells where every run arrived get a colour
        finite = good[np.isfinite(good)]
        norm = Normalize(vmin=float(finite.min()) if finite.size else 0.0,
                         vmax=float(finite.max()) if finite.size and finite.max() > finite.min()
                         else (float(finite.min()) + 1 if finite.size else 1.0))
        cmap = "viridis_r" if lower_better else "viridis"
        im = ax.imshow(good, cmap=cmap, norm=norm, origin="lower", aspect="auto")
        for (i, j), v in np.ndenumerate(grid):
            if not ok[i, j]:
                ax.add_patch(_hatch(j, i))
            text = "\u2014" if np.isnan(v) else f"{v:.3g}"  # an em dash: no run has a value (none arrived, or none ran)
            if not ok[i, j] and np.isfinite(frac[i, j]):
                n_runs = index.get((fmt_value(ya["values"][i]), fmt_value(xa["values"][j])), {}).get("runs") or 0
                text += f"\n{round(float(frac[i, j]) * n_runs)}/{n_runs} arrived"
            ax.text(j, i, text, ha="center", va="center", fontsize=8, color="black",
                    bbox={"facecolor": "white", "alpha": 0.6, "pad": 1.2, "edgecolor": "none"})
        ax.set_xticks(range(len(xa["values"])), [fmt_value(v) for v in xa["values"]])
        ax.set_yticks(range(len(ya["values"])), [fmt_value(v) for v in ya["values"]])
        ax.set_xlabel(xa["key"])
        ax.set_ylabel(ya["key"])
        if finite.size:
            ax.set_title(f"{name} (mean)", fontsize=10)
            bar = fig.colorbar(im, ax=ax, shrink=0.85)
            if finite.max() == finite.min():  # one value: its tick only, not the made-up span around it
                bar.set_ticks([float(finite.min())])
        else:  # a colour bar would span a made-up 0..1: there is no coloured cell to read it by
            ax.set_title(f"{name} (mean)\nno cell where every run arrived: nothing coloured", fontsize=10)
    for ax in axs[len(panels):]:
        ax.set_visible(False)
    from matplotlib.patches import Patch

    fig.legend([Patch(facecolor="0.85", edgecolor="0.35", hatch="///")],
               [f"{NOT_ARRIVED}: never coloured; the mean of the runs that have a value, or \u2014 (none has), and k/n arrived"],
               loc="outside lower center", fontsize=9)
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=100)
    return path


def _hatch(x: float, y: float):
    from matplotlib.patches import Rectangle

    return Rectangle((x - 0.5, y - 0.5), 1, 1, facecolor="0.85", edgecolor="0.35", hatch="///", linewidth=0.0, zorder=1.5)


def lines(cells: list[dict], axes: list[dict], path: Path, title: str) -> Path:
    """x: the first key; one line per combination of the other keys; mean and a 95 % CI band."""
    xa, rest = axes[0], axes[1:]
    xs_vals = xa["values"]
    numeric = _numeric_axis(xs_vals)
    xpos = [float(v) for v in xs_vals] if numeric else list(range(len(xs_vals)))
    panels = _panels(cells) + [("arrived_fraction", "fraction of runs arrived", False)]
    cols = min(3, len(panels))
    rows_n = math.ceil(len(panels) / cols)
    fig = _figure(5.0 * cols, 3.8 * rows_n)
    axs = np.atleast_1d(fig.subplots(rows_n, cols)).ravel()
    combos = list(itertools.product(*(a["values"] for a in rest))) or [()]
    marked = blank_marked = False
    for ax, (key, name, _) in zip(axs, panels):
        for ci, combo in enumerate(combos):
            color = f"C{ci % 10}"
            label = ", ".join(f"{a['key']}={fmt_value(v)}" for a, v in zip(rest, combo)) or None
            ys_l: list[float] = []
            lo_l: list[float] = []
            hi_l: list[float] = []
            ok_l: list[bool] = []
            for xv in xs_vals:
                c = next((c for c in cells if fmt_value(c[xa["key"]]) == fmt_value(xv)
                          and all(fmt_value(c[a["key"]]) == fmt_value(v) for a, v in zip(rest, combo))), None)
                if key == "arrived_fraction":
                    y = _num(c.get("arrived_fraction")) if c else np.nan
                    ys_l.append(y)
                    lo_l.append(y)
                    hi_l.append(y)
                else:
                    ys_l.append(_num(c.get(f"{key}_mean")) if c else np.nan)
                    lo_l.append(_num(c.get(f"{key}_ci95_low")) if c else np.nan)
                    hi_l.append(_num(c.get(f"{key}_ci95_high")) if c else np.nan)
                ok_l.append(_num(c.get("arrived_fraction")) == 1.0 if c else False)
            ys, lo, hi, ok = map(np.asarray, (ys_l, lo_l, hi_l, ok_l))
            ax.plot(xpos, ys, "-", color=color, label=label, lw=1.4)
            band = np.isfinite(lo) & np.isfinite(hi)
            if band.any():
                ax.fill_between(np.asarray(xpos)[band], lo[band], hi[band], color=color, alpha=0.2, lw=0)
            ax.plot(np.asarray(xpos)[ok], ys[ok], "o", color=color, ms=5)
            valued = ~ok & np.isfinite(ys)
            if valued.any():
                ax.plot(np.asarray(xpos)[valued], ys[valued], "x", color="red", ms=9, mew=2,
                        label=NOT_ARRIVED if not marked else None)
                marked = True
            blank = ~ok & ~np.isfinite(ys)
            if blank.any():  # no value to draw (e.g. no arrival tick where no run arrived): a mark on the top edge, not at 0
                ax.plot(np.asarray(xpos)[blank], np.full(int(blank.sum()), 0.97), "v", color="red", ms=9, mfc="none", mew=2,
                        transform=ax.get_xaxis_transform(), clip_on=False, label=NO_VALUE if not blank_marked else None)
                blank_marked = True
        ax.set_title(name, fontsize=10)
        ax.set_xlabel(xa["key"])
        if not numeric:
            ax.set_xticks(xpos, [fmt_value(v) for v in xs_vals])
        ax.grid(alpha=0.3)
    for ax in axs[len(panels):]:
        ax.set_visible(False)
    handles, labels = [], []
    for ax in axs[: len(panels)]:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    if handles:
        fig.legend(handles, labels, loc="outside lower center", ncol=min(4, len(labels)), fontsize=8)
    fig.suptitle(title + "\nband: 95 % CI over the repeats; red x: " + NOT_ARRIVED + "; red \u25bd on the top edge: " + NO_VALUE,
                 fontsize=10)
    fig.savefig(path, dpi=100)
    return path
