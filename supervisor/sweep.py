"""``licm-swarm sweep``: a loss x delay grid of emulator runs, a table and heatmaps.

Each cell is a normal ``licm-swarm up`` run directory under the sweep directory; cells run as
separate supervisor processes, as many at once as there are cores (each cell is itself N + 2
processes, so more would only make them slower).
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

from licm_swarm.config import ConfigError, Scenario, scenario_to_dict
from licm_swarm.supervisor.results import default_run_dir

COLUMNS = ["loss", "delay", "complete", "arrived", "arrival_tick", "ticks", "final_target_distance", "formation_error_max",
           "collisions", "min_obstacle_clearance", "min_agent_separation", "sent", "delivered", "injected_loss",
           "incidental_loss", "measured_loss_rate", "run_dir"]


def parse_grid(flag: str, text: str, kind: Callable[[str], float], upper: float = float("inf")) -> list:
    """Comma-separated values, each finite, >= 0 and <= ``upper``."""
    try:
        values = [kind(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ConfigError(f"{flag} {text!r}: expected comma-separated numbers") from None
    if not values:
        raise ConfigError(f"{flag}: no values")
    bad = [v for v in values if not (v == v and 0 <= v < float("inf") and v <= upper)]
    if bad:
        raise ConfigError(f"{flag} {text!r}: {bad[0]} is out of range")
    return values


def cell_name(loss: float, delay: int) -> str:
    return f"loss{loss:g}-delay{delay}"


def run_sweep(scenario: Scenario, losses: list[float], delays: list[int], out: Path | None, parallel: int = 0, echo=print) -> int:
    root = Path(out) if out is not None else default_run_dir(f"sweep-{scenario.name}")
    root.mkdir(parents=True, exist_ok=True)
    base = root / "scenario.json"
    base.write_text(json.dumps(scenario_to_dict(scenario), indent=2) + "\n")
    cells = [(l, d) for l in losses for d in delays]
    parallel = parallel or max(1, min(os.cpu_count() or 1, len(cells)))
    running: list[tuple[tuple[float, int], subprocess.Popen]] = []
    todo = list(cells)
    t0 = time.monotonic()
    try:
        while todo or running:
            while todo and len(running) < parallel:
                loss, delay = todo.pop(0)
                cmd = [sys.executable, "-m", "licm_swarm.cli", "up", "--config", str(base), "--set", f"channel.loss={loss}",
                       "--set", f"channel.delay={delay}", "--out", str(root / cell_name(loss, delay)), "--quiet", "--no-plots"]
                running.append(((loss, delay), subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)))
            for item in list(running):
                (loss, delay), p = item
                if p.poll() is not None:
                    running.remove(item)
                    echo(f"cell loss={loss:g} delay={delay}: exit {p.returncode}  ({time.monotonic() - t0:.0f} s)")
            time.sleep(0.1)
    finally:
        for _, p in running:
            p.terminate()
        for _, p in running:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
    rows = [collect(root / cell_name(l, d), l, d) for l, d in cells]
    with open(root / "sweep.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)
    heatmaps(rows, losses, delays, root / "sweep.png", scenario.name)
    echo(f"sweep table: {root / 'sweep.csv'}  heatmaps: {root / 'sweep.png'}")
    return 0 if all(r["complete"] for r in rows) else 1


def collect(run_dir: Path, loss: float, delay: int) -> dict:
    try:
        m = json.loads((run_dir / "metrics.json").read_text())
    except (OSError, ValueError):
        m = {}
    sent = m.get("sent") or 0
    lost = (m.get("injected_loss") or 0) + (m.get("incidental_loss") or 0)  # not counting what is still in flight
    row = {c: m.get(c) for c in COLUMNS}
    row.update(loss=loss, delay=delay, complete=bool(m.get("complete")), arrived=bool(m.get("arrived")), run_dir=str(run_dir),
               measured_loss_rate=round(lost / sent, 6) if sent else None)
    return row


def heatmaps(rows: list[dict], losses: list[float], delays: list[int], path: Path, name: str) -> None:
    """Arrival tick, final formation error (log colour scale) and collisions over the grid."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.colors import LogNorm, Normalize
    from matplotlib.figure import Figure

    def grid_of(key: str) -> np.ndarray:
        grid = np.full((len(losses), len(delays)), np.nan)
        for r in rows:
            if r.get(key) is not None:
                grid[losses.index(r["loss"]), delays.index(r["delay"])] = float(r[key])
        return grid

    errors = grid_of("formation_error_max")
    broken = errors > 0.1  # the leader may arrive while the formation has fallen apart
    panels = [
        ("arrival_tick", "leader's arrival tick (- never; * formation broken)", "viridis", None, "{:.0f}"),
        ("formation_error_max", "final formation error (log scale)", "magma",
         LogNorm(vmin=max(1e-3, np.nanmin(errors) if np.isfinite(errors).any() else 1e-3),
                 vmax=max(1.0, np.nanmax(errors) if np.isfinite(errors).any() else 1.0)), "{:.3f}"),
        ("collisions", "collisions", "Reds", Normalize(vmin=0, vmax=max(1.0, np.nanmax(grid_of("collisions")) if rows else 1.0)), "{:.0f}"),
    ]
    fig = Figure(figsize=(5.4 * len(panels), 4.6), layout="constrained")
    for ax, (key, title, cmap, norm, fmt) in zip(fig.subplots(1, len(panels)), panels):
        grid = grid_of(key)
        im = ax.imshow(grid, cmap=cmap, norm=norm, origin="lower", aspect="auto")
        ax.set_xticks(range(len(delays)), [str(d) for d in delays])
        ax.set_yticks(range(len(losses)), [f"{l:g}" for l in losses])
        ax.set_xlabel("delay (ticks)")
        ax.set_ylabel("loss probability")
        ax.set_title(title, fontsize=10)
        for (i, j), v in np.ndenumerate(grid):
            text = "-" if np.isnan(v) else fmt.format(v) + ("*" if key == "arrival_tick" and broken[i, j] else "")
            ax.text(j, i, text, ha="center", va="center", color="white", fontsize=9,
                    bbox={"facecolor": "black", "alpha": 0.35, "pad": 1.5, "edgecolor": "none"})
        fig.colorbar(im, ax=ax, shrink=0.85)
    fig.suptitle(f"{name}: loss x delay sweep ({len(rows)} emulator runs)")
    fig.savefig(path, dpi=110)
