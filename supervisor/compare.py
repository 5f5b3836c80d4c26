"""``licm-swarm compare RUN_OR_SWEEP ... --out DIR``: runs and sweeps side by side.

An *entry* is a run directory (one run) or a cell of a sweep (its repeats).  The table
(``compare.csv``, and printed) gives per entry the runs, the fraction that arrived, and the mean
and 95 % confidence interval of every numeric metric; the figures are the formation error and the
leader's distance to its goal over the ticks of every run (``trajectory.npz`` arrays
``formation_error`` / ``leader_distance``), and bar charts of the main metrics.  An entry where not
every run arrived is hatched in the bar charts and marked in the table.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from licm_swarm.config import ConfigError
from licm_swarm.supervisor.sweep import SWEEP_FILE, cell_rows, fmt_value, load_study, read_metrics, scalar_metrics, write_csv

OUT_FILES = ("compare.csv", "compare-errors.png", "compare-metrics.png")
TABLE = [("runs", "runs"), ("arrived_fraction", "arrived"), ("transit_formation_error_max", "transit max"),
         ("transit_formation_error_rms", "transit rms"), ("arrival_tick", "arrival"), ("ticks", "ticks"),
         ("formation_error_max", "final err"), ("min_obstacle_clearance", "clearance"), ("collisions", "collisions"),
         ("srm_triggers", "SRM"), ("injected_loss", "inj. loss"), ("incidental_loss", "inc. loss")]
BARS = [("transit_formation_error_max", "transit formation error, max"), ("transit_formation_error_rms", "transit formation error, rms"),
        ("arrival_tick", "arrival tick"), ("min_obstacle_clearance", "min obstacle clearance"), ("collisions", "collisions"),
        ("srm_triggers", "SRM triggers")]


@dataclass
class Entry:
    label: str
    run_dirs: list[Path]
    rows: list[dict]  # one per run: its scalar metrics


def check_out(out: Path, inputs: list[Path]) -> None:
    """``--out``: new, empty, or an earlier comparison (its files are replaced); never one of the inputs."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a directory")
    if any(out.absolute() == Path(p).absolute() for p in inputs):
        raise ConfigError(f"--out {out}: is one of the directories compared; write the comparison elsewhere")
    if out.is_dir() and any(out.iterdir()) and not (out / "compare.csv").exists():
        raise ConfigError(f"--out {out}: not empty and not an earlier comparison (no compare.csv); use another directory")


def _run_row(run_dir: Path) -> dict:
    m = read_metrics(run_dir)
    row = scalar_metrics(m)
    row.setdefault("complete", False)
    row.setdefault("arrived", False)
    return row


def load_entries(dirs: list[Path], labels: list[str] | None = None) -> list[Entry]:
    entries: list[Entry] = []
    for i, d in enumerate(dirs):
        d = Path(d)
        name = labels[i] if labels else (d.name or str(d))
        if (d / SWEEP_FILE).is_file():
            study = load_study(d)
            cells: dict[str, Entry] = {}
            for r in study.get("runs", []):
                run_dir = d / r["run"]
                if not (run_dir / "metrics.json").is_file():
                    continue
                cell = next((c for c in study["cells"] if c["cell"] == r["cell"]), {"cell": r["cell"]})
                what = ", ".join(f"{a['key']}={fmt_value(cell.get(a['key']))}" for a in study["axes"]) or "all runs"
                e = cells.setdefault(r["cell"], Entry(f"{name}: {what}", [], []))
                e.run_dirs.append(run_dir)
                e.rows.append(_run_row(run_dir))
            if not cells:
                raise ConfigError(f"{d}: a sweep without finished runs (no metrics.json in its run directories)")
            entries.extend(cells.values())
        elif (d / "metrics.json").is_file():
            entries.append(Entry(name, [d], [_run_row(d)]))
        else:
            raise ConfigError(f"{d}: not a run directory (no metrics.json) nor a sweep directory (no {SWEEP_FILE})")
    return entries


def summarize(entries: list[Entry]) -> list[dict]:
    rows = []
    for e in entries:
        tagged = [{**r, "cell": e.label} for r in e.rows]
        (cell,) = cell_rows(tagged, [])
        cell = {"entry": e.label, **{k: v for k, v in cell.items() if k != "cell"},
                "run_dirs": ";".join(str(p) for p in e.run_dirs)}
        rows.append(cell)
    return rows


def table_lines(summary: list[dict]) -> list[str]:
    def fmt(row: dict, key: str) -> str:
        if key == "runs":
            return str(row["runs"])
        if key == "arrived_fraction":
            n = row["runs"]
            k = round(row["arrived_fraction"] * n)
            return f"{k}/{n}" + ("" if k == n else " !")
        v = row.get(f"{key}_mean")
        if v is None:
            return "-"
        lo, hi = row.get(f"{key}_ci95_low"), row.get(f"{key}_ci95_high")
        text = f"{v:.4g}"
        if lo is not None and hi is not None and hi > lo:
            text += f"±{(hi - lo) / 2:.2g}"
        return text

    keys = [(k, h) for k, h in TABLE if k in ("runs", "arrived_fraction") or any(r.get(f"{k}_mean") is not None for r in summary)]
    head = ["entry"] + [h for _, h in keys]
    body = [[r["entry"]] + [fmt(r, k) for k, _ in keys] for r in summary]
    widths = [max(len(x[i]) for x in [head, *body]) for i in range(len(head))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(x, widths)).rstrip() for x in [head, *body]]
    lines.append("(mean±half-width of the 95 % CI over the runs of an entry; ! = not every run arrived)")
    return lines


def write_comparison(entries: list[Entry], out: Path) -> list[str]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for name in OUT_FILES:
        (out / name).unlink(missing_ok=True)
    summary = summarize(entries)
    first = ["entry", "runs", "complete_fraction", "arrived_fraction"]
    rest = [c for c in summary[0] if c not in first and c != "run_dirs"]
    write_csv(out / "compare.csv", summary, first + rest + ["run_dirs"])
    lines = table_lines(summary)
    paths = [out / "compare.csv", errors_figure(entries, out / "compare-errors.png"), metrics_figure(summary, out / "compare-metrics.png")]
    (out / "compare.json").write_text(json.dumps({"entries": [{"label": e.label, "runs": [str(p) for p in e.run_dirs]} for e in entries]},
                                                 indent=2) + "\n")
    return lines + [f"written: {p}" for p in paths]


def _figure(w: float, h: float):
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), layout="constrained")


def errors_figure(entries: list[Entry], path: Path) -> Path:
    """Formation error and leader distance over the ticks, every run of every entry (one colour per entry)."""
    fig = _figure(13, 4.8)
    ax_e, ax_d = fig.subplots(1, 2)
    for i, e in enumerate(entries):
        color = f"C{i % 10}"
        for j, d in enumerate(e.run_dirs):
            try:
                with np.load(d / "trajectory.npz") as z:
                    tick, err, dist = z["tick"], z["formation_error"], z["leader_distance"]
            except (OSError, KeyError, ValueError):
                continue
            label = e.label if j == 0 else None
            ax_e.plot(tick, err, color=color, lw=1.0, alpha=0.9 if len(e.run_dirs) == 1 else 0.5, label=label)
            ax_d.plot(tick, dist, color=color, lw=1.0, alpha=0.9 if len(e.run_dirs) == 1 else 0.5, label=label)
    ax_e.set_yscale("symlog", linthresh=1e-2)
    ax_e.set(title="formation error (max over live agents)", xlabel="tick", ylabel="error")
    ax_d.set(title="leader's distance to its goal", xlabel="tick", ylabel="distance")
    for ax in (ax_e, ax_d):
        ax.grid(alpha=0.3)
    handles, labels = ax_e.get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside lower center", ncol=min(3, len(labels)), fontsize=8)
    fig.suptitle("compare: every run of every entry over its ticks")
    fig.savefig(path, dpi=100)
    return path


def metrics_figure(summary: list[dict], path: Path) -> Path:
    """Bar charts, one per metric: the mean per entry with its 95 % CI; hatched where not every run arrived."""
    bars = [b for b in BARS if any(r.get(f"{b[0]}_mean") is not None for r in summary)]
    cols = min(3, len(bars)) or 1
    rows_n = -(-len(bars) // cols) or 1
    fig = _figure(5.0 * cols, 3.0 + 0.25 * len(summary) + 3.2 * (rows_n - 1))
    axs = np.atleast_1d(fig.subplots(rows_n, cols)).ravel()
    y = np.arange(len(summary))
    for ax, (key, title) in zip(axs, bars):
        for i, r in enumerate(summary):
            v = r.get(f"{key}_mean")
            lo, hi = r.get(f"{key}_ci95_low"), r.get(f"{key}_ci95_high")
            ok = r["arrived_fraction"] == 1.0
            if v is None:
                ax.text(0, i, "  n/a", va="center", fontsize=8)
                continue
            err = None if lo is None or hi is None else [[v - lo], [hi - v]]
            ax.barh(i, v, xerr=err, color=f"C{i % 10}" if ok else "0.85", hatch=None if ok else "///", edgecolor="0.3" if not ok else None,
                    capsize=3)
            ax.text(v, i, f" {v:.3g}" + ("" if ok else f" ({round(r['arrived_fraction'] * r['runs'])}/{r['runs']} arrived)"),
                    va="center", fontsize=8)
        ax.set_yticks(y, [r["entry"] for r in summary], fontsize=8)
        ax.invert_yaxis()
        ax.set_title(title, fontsize=10)
        ax.grid(axis="x", alpha=0.3)
    for ax in axs[len(bars):]:
        ax.set_visible(False)
    fig.suptitle("compare: mean and 95 % CI per entry (hatched grey: not every run arrived)", fontsize=10)
    fig.savefig(path, dpi=100)
    return path
