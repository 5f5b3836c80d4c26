"""Soak: one long ``licm-swarm up`` run, the resident memory of every role sampled as it goes.

    python -m licm_swarm.bench.soak --ticks 100000 --agents 6                      # lockstep
    python -m licm_swarm.bench.soak --minutes 20 --agents 24 --clock realtime --rate 20

The run is a generated polygon heading for a target 7,000 away, so it runs the whole length.
Printed at the end: per role (supervisor, world, each agent) the RSS after warm-up (10 % of
the run after its first ticks reached the trajectory file, at least 2 s), at 95 % of the run and
its peak and at the end with the growth in per cent, the run's incidental loss and late
commands, and whether the results files hold every tick.  Exit 0 when every role's RSS grew by at
most ``--max-growth`` per cent (default 5), the files are complete and no broadcast was lost by
accident; 1 otherwise.  A benchmark that prints figures, not a timed test.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

from licm_swarm.bench.procs import Group


def rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


def soak(ticks: int, agents: int, clock: str, rate: float, out: Path, interval: float, max_growth: float,
         echo: Callable[[str], None] = print, report: dict | None = None) -> int:
    """Run it; print the figures; fill ``report`` (growth per role in per cent, completeness, loss)."""
    group = Group()
    args = [sys.executable, "-m", "licm_swarm.cli", "up", "--shape", "polygon", "--agents", str(agents), "--clock", clock,
            "--out", str(out), "--force", "--quiet", "--no-plots",
            "--set", f"stop.k_max={ticks}", "--set", "environment.target=[5000.0, 5000.0]"]
    if clock == "realtime":  # up refuses a rate for the lockstep clock, which has none
        args += ["--rate", str(rate)]
    if agents >= 24:
        args += ["--topology", "router"]
    samples: dict[str, list[tuple[float, int]]] = {}
    ticking: float | None = None
    t0 = time.monotonic()
    try:
        up = group.start(args, stdout=None, stderr=None)
        pids: dict[str, int] = {}
        while up.poll() is None:
            if not pids and (out / "processes.json").exists():
                try:
                    procs = json.loads((out / "processes.json").read_text())
                    pids = {"supervisor": int(procs["supervisor"]), "world": int(procs["world"]),
                            **{f"agent {a}": int(p) for a, p in procs["agents"].items()}}
                    group.adopt(pids.values())
                except (ValueError, KeyError):
                    pids = {}
            now = time.monotonic() - t0
            if ticking is None and pids:
                try:  # the ticks have begun once the trajectory has rows: start-up is over
                    if (out / "trajectory.csv").stat().st_size > 4096:
                        ticking = now
                except OSError:
                    pass
            for name, pid in pids.items():
                kb = rss_kb(pid)
                if kb is not None:
                    samples.setdefault(name, []).append((now, kb))
            time.sleep(interval)
        code = up.returncode
    finally:
        group.close()
    wall = time.monotonic() - t0
    metrics = json.loads((out / "metrics.json").read_text())
    rows = sum(1 for _ in open(out / "trajectory.csv", encoding="utf-8")) - 1
    recorded = metrics.get("ticks", 0)
    complete = bool(metrics.get("complete")) and rows == (recorded + 1) * agents
    echo(f"soak: {recorded} ticks, {agents} agents, {clock}" + (f" {rate:g} Hz" if clock == "realtime" else "")
         + f", {wall:.0f} s wall, exit {code}")
    worst = 0.0
    for name, series in samples.items():
        if len(series) < 3:
            continue
        first = ticking if ticking is not None else series[0][0]
        span = series[-1][0] - first
        warm = next(kb for t, kb in series if t >= first + max(2.0, 0.1 * span))
        # the run's own memory at 95 % of it; the last samples may catch the supervisor writing
        # trajectory.npz (its whole trajectory read back once), reported apart as the peak
        end = next(kb for t, kb in series if t >= first + 0.95 * span)
        peak = max(kb for _, kb in series)
        growth = 100.0 * (end - warm) / warm
        worst = max(worst, growth)
        if report is not None:
            report.setdefault("growth", {})[name] = growth
        echo(f"  {name:<12} RSS after warm-up {warm / 1024:7.1f} MB, at 95 % {end / 1024:7.1f} MB ({growth:+.1f} %), "
             f"peak {peak / 1024:7.1f} MB")
    world = metrics.get("world", {}) or {}
    incidental = metrics.get("incidental_loss")
    echo(f"  incidental loss {incidental}, late commands {world.get('late_cmds')}, overruns {world.get('overruns')}, "
         f"real-time factor {world.get('real_time_factor')}, ticks/s {world.get('ticks_per_s')}")
    echo(f"  results files complete: {complete} (trajectory.csv {rows} rows for {recorded + 1} ticks x {agents} agents)")
    ok = worst <= max_growth and complete and incidental == 0
    if report is not None:
        report.update(complete=complete, incidental_loss=incidental, ticks=recorded, exit=code)
    echo(f"  worst RSS growth {worst:+.1f} % (limit {max_growth:g} %): {'ok' if ok else 'FAILED'}")
    return 0 if ok else 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m licm_swarm.bench.soak", description=__doc__.split("\n")[0])
    parser.add_argument("--ticks", type=int, default=5000)
    parser.add_argument("--minutes", type=float, default=None, help="realtime: run this long (sets --ticks from --rate)")
    parser.add_argument("--agents", type=int, default=6)
    parser.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    parser.add_argument("--rate", type=float, default=20.0)
    parser.add_argument("--interval", type=float, default=1.0, help="seconds between RSS samples")
    parser.add_argument("--max-growth", type=float, default=5.0)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    ticks = int(args.minutes * 60 * args.rate) if args.minutes else args.ticks
    if args.out is not None:
        return soak(ticks, args.agents, args.clock, args.rate, args.out, args.interval, args.max_growth)
    with tempfile.TemporaryDirectory(prefix="licm-soak-") as tmp:
        return soak(ticks, args.agents, args.clock, args.rate, Path(tmp) / "run", args.interval, args.max_growth)


if __name__ == "__main__":
    sys.exit(main())
