"""``licm-swarm sweep``: a study over any scenario keys, with repeats, tables with confidence intervals, figures.

A sweep is a grid of *cells* (one value per swept key, ``--grid KEY=V1,V2,...``, ``--loss`` and
``--delay`` lists for ``channel.loss`` / ``channel.delay``) times ``--repeats R`` *runs* per cell,
run ``r`` with ``seed = base seed + r``.  Every run is a normal run directory
(``<cell>-r<r>/``, written by ``licm-swarm sim`` or ``licm-swarm up`` started as a child
process), so that a sweep can be resumed: a run whose directory already holds a complete
``metrics.json`` of the same scenario is not run again.  Runs go in parallel, ``--jobs`` at once
(default: the cores).  At the end:

- ``sweep.csv``: one row per run, every scalar metric of its ``metrics.json``;
- ``sweep_cells.csv``: per cell the mean and a 95 % Student-t confidence interval over the
  repeats of every numeric metric, and the fraction of runs that arrived;
- figures (see :mod:`licm_swarm.supervisor.studyplots`): heatmaps for two keys, line plots with
  error bands for one key; a cell where not every run arrived is hatched and labelled, never
  coloured as good.

``sweep.json`` records what the sweep is (source, overrides, axes, repeats, engine) so that
``licm-swarm plot SWEEP_DIR`` can redraw it and a re-run of the same command can resume it.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from licm_swarm.config import ConfigError, Scenario, scenario_to_dict

SWEEP_FILE = "sweep.json"
# channel keys the in-process engine cannot model (it has the ideal channel)
CHANNEL_KEYS = ("channel.loss", "channel.delay", "channel.jitter")
# metrics that lead the table, in this order, where present; every other scalar metric follows
PREFERRED = ["complete", "reason", "arrived", "arrival_tick", "ticks", "transit_formation_error_max", "transit_formation_error_rms",
             "formation_error_max", "formation_error_rms", "final_target_distance", "final_goal_distance", "min_obstacle_clearance",
             "min_agent_separation", "collisions", "srm_triggers", "apf_active_agent_ticks", "sent", "delivered", "injected_loss",
             "incidental_loss", "measured_loss_rate"]
RUN_COLUMNS = ["run", "cell", "repeat", "seed"]
# not metrics: what identifies a run, or says how the child ended
NOT_METRICS = {"run", "cell", "repeat", "seed", "exit_code", "run_dir", "run_id", "mode", "clock", "topology", "reason",
               "leader", "complete", "arrived", "detection_latency_ms_max"}


# ----------------------------------------------------------------------------------------------
# the grid


def parse_grid(flag: str, text: str, kind: Callable[[str], float], upper: float = float("inf")) -> list:
    """``--loss`` / ``--delay``: comma-separated values, each finite, >= 0 and <= ``upper``."""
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


def split_values(text: str) -> list[str]:
    """Split ``V1,V2,...`` on the commas that are not inside brackets or quotes (``[1,2],[3,4]``)."""
    parts: list[str] = []
    depth, quote = 0, ""
    cur: list[str] = []
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append("".join(cur).strip())
            cur = []
            continue
        cur.append(ch)
    parts.append("".join(cur).strip())
    return [p for p in parts if p]


def parse_value(raw: str) -> Any:
    """A value as ``--set`` reads it: TOML (numbers, booleans, arrays, quoted strings), else the text."""
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw


def value_text(value: Any) -> str:
    """The ``--set`` text of a value (TOML), so the child reads back exactly ``value``."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    return json.dumps(value)


@dataclass(frozen=True)
class Axis:
    key: str  # scenario key path, e.g. gains.epsilon
    values: tuple
    flag: str  # the flag as typed, for error messages: --grid gains.epsilon=0.1,0.2 / --loss 0,0.2

    def sets(self, value: Any) -> str:
        return f"{self.key}={value_text(value)}"


def parse_grid_flag(text: str) -> Axis:
    """``--grid KEY=V1,V2,...`` (values read like ``--set`` values); a malformed one is a ConfigError naming the flag."""
    flag = f"--grid {text}"
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key or not all(key.split(".")):
        raise ConfigError(f"{flag}: expected KEY=V1,V2,... e.g. --grid gains.epsilon=0.1,0.2,0.4")
    values = [parse_value(v) for v in split_values(raw)]
    if not values:
        raise ConfigError(f"{flag}: no values")
    if len({json.dumps(v, sort_keys=True) for v in values}) != len(values):
        raise ConfigError(f"{flag}: a value is given twice")
    return Axis(key, tuple(values), flag)


def fmt_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (list, dict)):
        return json.dumps(value, separators=(",", ":"))
    return str(value)


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._+-]+", "_", text).strip("_") or "_"


@dataclass(frozen=True)
class Cell:
    index: int
    name: str
    values: tuple  # one per axis

    def overrides(self, axes: list[Axis]) -> list[str]:
        return [a.sets(v) for a, v in zip(axes, self.values)]

    def labels(self, axes: list[Axis]) -> dict[str, Any]:
        return {a.key: v for a, v in zip(axes, self.values)}


def make_cells(axes: list[Axis]) -> list[Cell]:
    """The cartesian product of the axes, in the order given; names like ``epsilon0.1-loss0.2``."""
    if not axes:
        return [Cell(0, "run", ())]
    lasts = [a.key.split(".")[-1] for a in axes]
    short = [last if lasts.count(last) == 1 else a.key for a, last in zip(axes, lasts)]
    cells, seen = [], set()
    for i, combo in enumerate(itertools.product(*(a.values for a in axes))):
        name = "-".join(_safe(f"{s}{fmt_value(v)}") for s, v in zip(short, combo))
        if name in seen:  # two values that print the same
            name = f"{name}-{i}"
        seen.add(name)
        cells.append(Cell(i, name, combo))
    return cells


@dataclass
class Run:
    cell: Cell
    repeat: int
    seed: int
    scenario: dict  # the resolved scenario the child will run (for resuming)

    @property
    def name(self) -> str:
        return f"{self.cell.name}-r{self.repeat}"


@dataclass
class Study:
    """What a sweep is; stored as sweep.json."""

    source: dict  # {"shape", "config", "agents"}: how the children resolve the scenario
    overrides: list[str]
    axes: list[Axis]
    repeats: int
    engine: str
    name: str
    cells: list[Cell] = field(default_factory=list)
    runs: list[Run] = field(default_factory=list)

    def to_json(self) -> dict:
        return {
            "kind": "licm-swarm sweep", "name": self.name, "engine": self.engine, "repeats": self.repeats,
            "source": self.source, "overrides": self.overrides,
            "axes": [{"key": a.key, "values": list(a.values), "flag": a.flag} for a in self.axes],
            "cells": [{"cell": c.name, **{a.key: v for a, v in zip(self.axes, c.values)}} for c in self.cells],
            "runs": [{"run": r.name, "cell": r.cell.name, "repeat": r.repeat, "seed": r.seed} for r in self.runs],
        }


def plan(source: dict, overrides: list[str], axes: list[Axis], repeats: int, engine: str,
         resolve: Callable[[list[str]], Scenario]) -> Study:
    """Resolve every run's scenario up front: an unknown key or a bad value is refused (ConfigError
    naming the flag) before anything starts."""
    keys = [a.key for a in axes]
    for a in axes:
        if keys.count(a.key) > 1:
            raise ConfigError(f"{a.flag}: {a.key} is swept twice")
        if a.key.split(".")[0] == "zenoh":
            raise ConfigError(f"{a.flag}: a sweep's runs choose their own network (they run side by side); zenoh.* cannot be swept")
        if engine == "sim" and (a.key in CHANNEL_KEYS or a.key == "faults" or a.key.split(".")[0] == "clock"):
            what = "an ideal channel" if a.key.startswith("channel") else ("no faults" if a.key == "faults" else "no clock")
            raise ConfigError(f"{a.flag}: --engine sim (the in-process engine) has {what}; sweep {a.key} with --engine up")
    try:
        base = resolve(list(overrides))
    except ConfigError as exc:
        raise ConfigError(str(exc)) from None
    if base.zenoh.listen or base.zenoh.connect:
        raise ConfigError("sweep: zenoh.listen / zenoh.connect: a sweep's runs choose their own network "
                          "(they run side by side on free loopback ports); remove them")
    cells = make_cells(axes)
    study = Study(source, list(overrides), axes, repeats, engine, base.name, cells)
    for cell in cells:
        sets = cell.overrides(axes)
        try:
            sc = resolve(list(overrides) + sets)
        except ConfigError as exc:
            bad = _blame(str(exc), axes, cell)
            raise ConfigError(bad) from None
        if engine == "sim":
            unmodelled = [f"faults[{i}]" for i in range(len(sc.faults))]
            unmodelled += [f"channel.{k}={getattr(sc.channel, k)}" for k in ("loss", "delay", "jitter") if getattr(sc.channel, k)]
            if unmodelled:
                raise ConfigError(f"--engine sim: the in-process engine has an ideal channel and no processes, it cannot model "
                                  f"{', '.join(unmodelled)}; use --engine up")
        for r in range(repeats):
            seed = sc.seed + r
            data = scenario_to_dict(sc)
            data["seed"] = seed
            study.runs.append(Run(cell, r, seed, data))
    return study


def _blame(message: str, axes: list[Axis], cell: Cell) -> str:
    """Name the --grid (or --loss/--delay) flag whose value a validation error is about."""
    for a, v in zip(axes, cell.values):
        if f": {a.key}" in message or message.startswith(a.key) or f"{a.key}:" in message:
            return f"{a.flag}: {a.key}={fmt_value(v)}: {message.split(a.key + ':', 1)[-1].strip()}"
    parts = [a.key.split(".")[0] for a in axes]
    for a, v, p in zip(axes, cell.values, parts):
        if f": {p}" in message:
            return f"{a.flag}: {a.key}={fmt_value(v)}: {message.split(': ', 1)[-1]}"
    if axes:
        return f"{axes[0].flag if len(axes) == 1 else 'sweep'}: cell {cell.name}: {message}"
    return message


# ----------------------------------------------------------------------------------------------
# running


def is_finished(run_dir: Path, scenario: dict) -> bool:
    """A run directory that holds a complete metrics.json of this very scenario: not run again."""
    try:
        m = json.loads((run_dir / "metrics.json").read_text())
        s = json.loads((run_dir / "scenario.json").read_text())
    except (OSError, ValueError):
        return False
    return bool(isinstance(m, dict) and m.get("complete")) and s == scenario


def child_command(study: Study, run: Run, run_dir: Path) -> list[str]:
    cmd = [sys.executable, "-m", "licm_swarm.cli", study.engine]
    src = study.source
    if src.get("config"):
        cmd += ["--config", str(src["config"])]
    if src.get("shape"):
        cmd += ["--shape", str(src["shape"])]
    if src.get("agents") is not None:
        cmd += ["--agents", str(src["agents"])]
    for s in [*study.overrides, *run.cell.overrides(study.axes), f"seed={run.seed}"]:
        cmd += ["--set", s]
    cmd += ["--out", str(run_dir), "--no-plots"]
    if study.engine == "up":
        cmd += ["--quiet"]
    if run_dir.exists() and any(run_dir.iterdir()):
        cmd += ["--force"]
    return cmd


class _Stop(Exception):
    pass


class Bar:
    """Progress with ETA: a rich bar on a terminal, one line per finished run otherwise."""

    def __init__(self, total: int, done: int, enabled: bool, echo: Callable[[str], None]) -> None:
        self.total, self.done, self.echo = total, done, echo
        self.t0 = time.monotonic()
        self.ran = 0
        self.progress = None
        if enabled and sys.stdout.isatty():
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

            self.progress = Progress(TextColumn("sweep"), BarColumn(), MofNCompleteColumn(), TextColumn("ETA"),
                                     TimeRemainingColumn(), TimeElapsedColumn(), TextColumn("{task.description}"))
            self.progress.start()
            self.task = self.progress.add_task("", total=total, completed=done)
        self.enabled = enabled

    def advance(self, text: str) -> None:
        self.done += 1
        self.ran += 1
        if self.progress is not None:
            self.progress.update(self.task, advance=1, description=text)
        elif self.enabled:
            left = self.total - self.done
            per = (time.monotonic() - self.t0) / self.ran
            eta = f"ETA {per * left:.0f} s" if left else "done"
            self.echo(f"run {self.done}/{self.total} {text}  ({eta})")

    def close(self) -> None:
        if self.progress is not None:
            self.progress.stop()


def run_sweep(study: Study, root: Path, jobs: int, progress: bool = True, plots: bool = True, echo=print) -> int:
    """Run what is not finished yet, then write the tables and figures.  Exit code: 0 every run
    completed, 1 some run did not complete (aborted), 130 interrupted (finished runs stay)."""
    root.mkdir(parents=True, exist_ok=True)
    (root / SWEEP_FILE).write_text(json.dumps(study.to_json(), indent=2) + "\n")
    base = {k: v for k, v in study.runs[0].scenario.items() if k != "seed"} if study.runs else {}
    (root / "scenario.json").write_text(json.dumps(base, indent=2) + "\n")
    todo = [r for r in study.runs if not is_finished(root / r.name, r.scenario)]
    skipped = len(study.runs) - len(todo)
    if skipped:
        echo(f"resuming {root}: {skipped} of {len(study.runs)} runs already finished, {len(todo)} to run")
    jobs = max(1, min(jobs, len(todo) or 1))
    bar = Bar(len(study.runs), skipped, progress, echo)
    running: list[tuple[Run, subprocess.Popen, float]] = []
    interrupted = None
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}

    def stop(signum: int, frame: Any) -> None:
        raise _Stop(signal.Signals(signum).name)

    for s in previous:
        signal.signal(s, stop)
    try:
        while todo or running:
            while todo and len(running) < jobs:
                run = todo.pop(0)
                run_dir = root / run.name
                cmd = child_command(study, run, run_dir)
                log = open(root / f".{run.name}.log", "wb")  # the child's own output, kept when it fails
                child = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
                running.append((run, child, time.monotonic()))
                log.close()
            for item in list(running):
                run, p, t0 = item
                if p.poll() is not None:
                    running.remove(item)
                    m = read_metrics(root / run.name)
                    state = "arrived" if m.get("arrived") else ("not arrived" if m.get("complete") else f"failed (exit {p.returncode})")
                    if m.get("complete"):
                        _unlink(root / f".{run.name}.log")
                    bar.advance(f"{run.name}: {state}, {time.monotonic() - t0:.1f} s")
            time.sleep(0.05)
    except _Stop as exc:
        interrupted = str(exc)
    finally:
        for s in previous:
            signal.signal(s, signal.SIG_IGN)
        bar.close()
        for _, p, _ in running:  # an interrupted run is left partial (complete: false): it runs again on resume
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        end = time.monotonic() + 15
        for _, p, _ in running:
            try:
                p.wait(timeout=max(0.1, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for s, h in previous.items():
            signal.signal(s, h)
    rows = write_tables(study, root)
    done = [r for r in rows if r.get("complete")]
    if plots and done:
        from licm_swarm.supervisor import studyplots

        for path in studyplots.sweep_figures(root):
            echo(f"figure: {path}")
    echo(f"sweep: {len(done)} of {len(rows)} runs complete, {sum(bool(r.get('arrived')) for r in rows)} arrived")
    echo(f"sweep table: {root / 'sweep.csv'}  per cell: {root / 'sweep_cells.csv'}")
    if interrupted:
        echo(f"interrupted ({interrupted}); finished runs are kept: run the same command again to resume")
        return 130
    return 0 if len(done) == len(rows) else 1


def _unlink(path: Path) -> None:
    try:
        path.unlink()
    except OSError:
        pass


# ----------------------------------------------------------------------------------------------
# tables


def read_metrics(run_dir: Path) -> dict:
    try:
        m = json.loads((Path(run_dir) / "metrics.json").read_text())
    except (OSError, ValueError):
        return {}
    return m if isinstance(m, dict) else {}


def scalar_metrics(m: dict) -> dict:
    """Every scalar of a metrics.json (and the scalars of its ``world`` section as ``world.*``)."""
    out = {}
    for k, v in m.items():
        if v is None or isinstance(v, (bool, int, float, str)):
            out[k] = v
        elif k == "world" and isinstance(v, dict):
            out.update({f"world.{kk}": vv for kk, vv in v.items() if vv is None or isinstance(vv, (bool, int, float))})
    sent = m.get("sent")
    if isinstance(sent, int) and "injected_loss" in m:
        lost = (m.get("injected_loss") or 0) + (m.get("incidental_loss") or 0)
        out["measured_loss_rate"] = round(lost / sent, 6) if sent else None
    return out


def run_row(study: Study, run: Run, root: Path) -> dict:
    m = read_metrics(root / run.name)
    row = {"run": run.name, "cell": run.cell.name, "repeat": run.repeat, "seed": run.seed, **run.cell.labels(study.axes)}
    row.update(scalar_metrics(m))
    row.setdefault("complete", False)
    row.setdefault("arrived", False)
    row["run_dir"] = str(root / run.name)
    return row


def columns_of(rows: list[dict], first: list[str]) -> list[str]:
    present = set().union(*rows) if rows else set()
    cols = [c for c in first if c in present or c in ("complete", "arrived")]
    cols += [c for c in PREFERRED if c in present and c not in cols]
    cols += sorted(c for c in present if c not in cols and c != "run_dir")
    return cols + ["run_dir"] if "run_dir" in present else cols


def numeric_metrics(rows: list[dict], exclude: set[str]) -> list[str]:
    keys = []
    for r in rows:
        for k, v in r.items():
            if k not in exclude and k not in NOT_METRICS and not isinstance(v, bool) and isinstance(v, (int, float)) and k not in keys:
                keys.append(k)
    order = {k: i for i, k in enumerate(PREFERRED)}
    return sorted(keys, key=lambda k: (order.get(k, len(order)), k))


def mean_ci(values: Sequence[float | None], level: float = 0.95) -> tuple[float | None, float | None, float | None]:
    """Mean and the Student-t confidence interval over the repeats (None where undefined: no value, or one)."""
    vals = [float(v) for v in values if v is not None and isinstance(v, (int, float)) and math.isfinite(float(v))]
    if not vals:
        return None, None, None
    n = len(vals)
    mean = sum(vals) / n
    if n < 2:
        return mean, None, None
    from scipy import stats

    sd = math.sqrt(sum((v - mean) ** 2 for v in vals) / (n - 1))
    half = float(stats.t.ppf(0.5 + level / 2, n - 1)) * sd / math.sqrt(n)
    return mean, mean - half, mean + half


def cell_rows(rows: list[dict], axis_keys: list[str]) -> list[dict]:
    """Per cell: runs, completed and arrived fractions, and mean / 95 % CI / count of every numeric metric."""
    metrics = numeric_metrics(rows, set(axis_keys))
    out = []
    by_cell: dict[str, list[dict]] = {}
    for r in rows:
        by_cell.setdefault(r["cell"], []).append(r)
    for name, rs in by_cell.items():
        row = {"cell": name, **{k: rs[0].get(k) for k in axis_keys}, "runs": len(rs),
               "complete_fraction": sum(bool(r.get("complete")) for r in rs) / len(rs),
               "arrived_fraction": sum(bool(r.get("arrived")) for r in rs) / len(rs)}
        done = [r for r in rs if r.get("complete")]
        for k in metrics:
            mean, lo, hi = mean_ci([r.get(k) for r in done])
            row[f"{k}_mean"], row[f"{k}_ci95_low"], row[f"{k}_ci95_high"] = mean, lo, hi
            row[f"{k}_n"] = sum(r.get(k) is not None for r in done)
        out.append(row)
    return out


def _csv_value(v: Any) -> Any:
    if isinstance(v, (list, dict)):
        return json.dumps(v, separators=(",", ":"))
    if isinstance(v, float):
        return repr(round(v, 10))
    return "" if v is None else v


def write_csv(path: Path, rows: list[dict], cols: list[str]) -> None:
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({c: _csv_value(r.get(c)) for c in cols})
    os.replace(tmp, path)


def write_tables(study: Study, root: Path) -> list[dict]:
    axis_keys = [a.key for a in study.axes]
    rows = [run_row(study, r, root) for r in study.runs]
    write_csv(root / "sweep.csv", rows, columns_of(rows, RUN_COLUMNS + axis_keys))
    cells = cell_rows(rows, axis_keys)
    first = ["cell", *axis_keys, "runs", "complete_fraction", "arrived_fraction"]
    rest = [c for c in (cells[0] if cells else {}) if c not in first]
    write_csv(root / "sweep_cells.csv", cells, first + rest)
    return rows


def parse_cell(text: str) -> Any:
    """A CSV field back to a value: '' -> None, True/False, int, float, JSON, else the text."""
    if text == "":
        return None
    if text in ("True", "False"):
        return text == "True"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    if text[:1] in "[{":
        try:
            return json.loads(text)
        except ValueError:
            pass
    return text


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return [{k: parse_cell(v) for k, v in r.items()} for r in csv.DictReader(f)]


def load_study(root: Path) -> dict:
    """sweep.json of a sweep directory (a ConfigError when it is not one)."""
    try:
        data = json.loads((Path(root) / SWEEP_FILE).read_text())
    except FileNotFoundError:
        raise ConfigError(f"{root}: not a sweep directory (no {SWEEP_FILE})") from None
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{root}: cannot read {SWEEP_FILE}: {exc}") from None
    if not isinstance(data, dict) or data.get("kind") != "licm-swarm sweep":
        raise ConfigError(f"{root}: {SWEEP_FILE} is not a licm-swarm sweep")
    return data
