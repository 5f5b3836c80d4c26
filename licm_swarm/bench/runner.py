"""The sections of one benchmark run, their sizes (full and ``--quick``) and the JSON they produce."""

from __future__ import annotations

import datetime as _dt
import functools
import importlib.metadata
import json
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

SECTIONS = ("floor", "lockstep", "realtime", "engine", "memory", "startup", "command", "liveness", "scale")


@dataclass(frozen=True)
class Plan:
    """Sizes and durations of every section."""

    floor_sizes: tuple[int, ...] = (3, 6, 12, 24, 48)
    floor_topologies: tuple[str, ...] = ("peer", "router")
    floor_seconds: float = 3.0
    floor_direct_topologies: tuple[str, ...] = ("peer",)  # also with callbacks in Zenoh's own thread (indirect=False)
    lockstep_sizes: tuple[int, ...] = (3, 6, 12, 24, 48)
    lockstep_router_from: int = 24  # also --topology router for N >= this
    lockstep_k_max: dict[int, int] = field(default_factory=lambda: {3: 1000, 6: 1000, 12: 800, 24: 600, 48: 300})
    realtime_sizes: tuple[int, ...] = (6, 24)
    realtime_rates: tuple[float, ...] = (20.0, 50.0)
    realtime_seconds: float = 8.0  # k_max = rate * seconds
    realtime_floor: bool = True  # also the floor's barrier at the same rates
    engine_steps: dict[int, int] = field(default_factory=lambda: {6: 2000, 100: 1000, 1000: 300, 5000: 100})
    memory_n: int = 6
    memory_k_max: int = 400
    memory_rate: float = 50.0
    startup_sizes: tuple[int, ...] = (6, 24, 100)  # with the default topology (auto: the router from 48)
    startup_repeats: int = 3
    startup_k_max: int = 20
    command_repeats: int = 3  # licm-swarm up --shape triangle, as a user runs it
    liveness_kills: int = 20
    lockstep_floor_seconds: float = 3.0  # the floor measured again right before each lockstep run (back to back)
    scale_sizes: tuple[int, ...] = (100, 250)
    scale_k_max: dict[int, int] = field(default_factory=lambda: {100: 600, 250: 300})


FULL = Plan()
QUICK = Plan(
    floor_sizes=(3, 6), floor_seconds=0.5, floor_direct_topologies=(), lockstep_sizes=(3, 6), lockstep_k_max={3: 100, 6: 100},
    realtime_sizes=(6,), realtime_rates=(50.0,), realtime_seconds=1.0, realtime_floor=False, engine_steps={6: 200, 100: 100, 1000: 30},
    memory_k_max=100, startup_sizes=(6,), startup_repeats=1, startup_k_max=5, command_repeats=1, liveness_kills=5,
    lockstep_floor_seconds=0.5, scale_sizes=(48,), scale_k_max={48: 100},
)


def machine() -> dict[str, Any]:
    def version(dist: str) -> str | None:
        try:
            return importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            return None

    return {
        "nproc": os.cpu_count(), "python": sys.version.split()[0], "implementation": platform.python_implementation(),
        "platform": platform.platform(), "zenoh": version("eclipse-zenoh"), "numpy": version("numpy"), "scipy": version("scipy"),
        "pydantic": version("pydantic"), "msgpack": version("msgpack"), "licm_swarm": version("licm-swarm"),
        "loadavg_at_start": list(os.getloadavg()), "source": source(),
    }


def source() -> dict[str, Any]:
    """Which code was measured: the package's location, its git commit and uncommitted files if any."""
    import subprocess

    import licm_swarm

    root = Path(licm_swarm.__file__).resolve().parent.parent
    out: dict[str, Any] = {"path": str(root), "label": os.environ.get("LICM_BENCH_LABEL")}
    try:
        out["commit"] = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                                       timeout=10, check=True).stdout.strip()
        status = subprocess.run(["git", "-C", str(root), "status", "--porcelain"], capture_output=True, text=True, timeout=10).stdout
        out["uncommitted"] = [line[3:] for line in status.splitlines()]
    except (OSError, subprocess.SubprocessError):
        pass
    return out


def _pids(row: dict) -> list[int]:
    return list(row.pop("pids", []) or []) + list(row.pop("_pids", []) or [])


class Runner:
    """Runs the selected sections into ``results``; ``on_section`` sees each one as it completes."""

    def __init__(self, plan: Plan, sections: tuple[str, ...], workdir: Path | None = None, keep: bool = False,
                 echo: Callable[[str], None] = print, wait_idle: float = 0.0) -> None:
        self.plan = plan
        self.wait_idle = wait_idle
        self.sections = sections
        self.keep = keep
        self.echo = echo
        self.workdir = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="licm-bench-"))
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.started = 0  # processes started (and checked gone after each measurement)
        self.leftover: set[int] = set()
        self.results: dict[str, Any] = {
            "date": _dt.datetime.now(_dt.timezone.utc).astimezone().isoformat(timespec="seconds"),
            "machine": machine(), "quick": plan is QUICK, "sections": {},
        }

    # -- helpers ---------------------------------------------------------------------------------
    def _row(self, fn: Callable[[], dict], label: str, **keys: Any) -> dict:
        from licm_swarm.bench import cpu

        busy_before = cpu.wait_quiet(self.wait_idle, 0.15) if self.wait_idle > 0 else None
        t0 = time.monotonic()
        self.echo(f"  {label} ..." + (f" (cores {busy_before:.0%} busy before)" if busy_before is not None else ""))
        meter = cpu.Meter().start()
        try:
            row = fn()
        except Exception as exc:  # one failed measurement must not lose the others
            row = {**keys, "error": f"{type(exc).__name__}: {exc}"}
            self.echo(f"  {label}: ERROR {row['error']}")
            if os.environ.get("LICM_BENCH_DEBUG"):
                traceback.print_exc()
        from licm_swarm.bench.procs import pid_alive, wait_gone

        pids = _pids(row)
        for pid in pids:
            wait_gone(pid, 2.0)
        leftover = sorted({pid for pid in pids if pid_alive(pid)})
        if leftover:
            row["leftover_processes"] = leftover
            self.leftover.update(leftover)
        self.started += len(set(pids))
        # other work on the machine skews every figure: record how much there was
        row.update(meter.stop())
        if busy_before is not None:
            row["cpu_busy_before"] = round(busy_before, 3)
        row["bench_s"] = round(time.monotonic() - t0, 2)
        row["loadavg_1m"] = round(os.getloadavg()[0], 2)
        return row

    def _run_dir(self, name: str) -> Path:
        return self.workdir / name

    # -- sections --------------------------------------------------------------------------------
    def floor(self) -> list[dict]:
        from licm_swarm.bench import floor

        p = self.plan
        runs = [(t, "indirect") for t in p.floor_topologies] + [(t, "direct") for t in p.floor_direct_topologies]
        return [self._row(functools.partial(floor.measure, n, t, duration=p.floor_seconds, callbacks=cb),
                          f"floor n={n} {t} callbacks={cb}", n=n, topology=t, callbacks=cb)
                for t, cb in runs for n in p.floor_sizes]

    def lockstep(self) -> list[dict]:
        from licm_swarm.bench import emulator, floor, profile

        p = self.plan
        rows = []
        for n in p.lockstep_sizes:
            for topo in ("peer", "router") if n >= p.lockstep_router_from else ("peer",):
                k = p.lockstep_k_max.get(n, 200)

                def one(n: int = n, topo: str = topo, k: int = k) -> dict:
                    # the plain barrier first, then the emulator: back to back, so both see the same machine
                    f = floor.measure(n, topo, duration=p.lockstep_floor_seconds)
                    s = profile.profile_up(n, k, self._run_dir(f"lockstep-{n}-{topo}"), topo)
                    c = s["cpu_ms_per_tick"]
                    row = {"n": n, "topology": topo, "k_max": k, **emulator.figures(s["metrics"]),
                           "world_cpu_ms_per_tick": c.get("world"), "agent_cpu_ms_per_tick": c.get("agent_mean"),
                           "supervisor_cpu_ms_per_tick": c.get("supervisor"), "total_cpu_ms_per_tick": c.get("total"),
                           "threads_ms_per_tick": s.get("threads_ms_per_tick"), "_pids": [*s["_pids"], *f.get("pids", [])],
                           "floor_ticks_per_s": f.get("ticks_per_s")}
                    fl, t = row["floor_ticks_per_s"], row.get("ticks_per_s")
                    row["ratio_to_floor"] = (t / fl) if (fl and t) else None
                    return row

                rows.append(self._row(one, f"lockstep n={n} {topo} k_max={k} (after the floor, back to back)", n=n, topology=topo))
        return rows

    def realtime(self) -> list[dict]:
        from licm_swarm.bench import emulator

        p = self.plan
        rows = []
        for n in p.realtime_sizes:
            for hz in p.realtime_rates:
                k = max(10, int(round(hz * p.realtime_seconds)))

                def one(n: int = n, hz: float = hz, k: int = k) -> dict:
                    m = emulator.up(n, self._run_dir(f"realtime-{n}-{hz:g}"), k_max=k, clock="realtime", rate=hz)
                    return {"kind": "emulator", "n": n, "rate_hz": hz, "k_max": k, **emulator.figures(m), "_pids": m["_pids"]}

                rows.append(self._row(one, f"realtime n={n} {hz:g} Hz k_max={k}", n=n, rate_hz=hz))
        if p.realtime_floor:
            from licm_swarm.bench import floor

            # the same rates with nothing but Zenoh: how often does the bare barrier miss those deadlines?
            for n in p.realtime_sizes:
                for hz in p.realtime_rates:
                    def one_floor(n: int = n, hz: float = hz) -> dict:
                        r = floor.measure(n, "peer", duration=p.realtime_seconds, rate=hz, warmup=20)
                        return {"kind": "floor", "late_rounds": r.get("over_095_period"), **r}

                    rows.append(self._row(one_floor, f"realtime floor n={n} {hz:g} Hz", n=n, rate_hz=hz, kind="floor"))
        return rows

    def engine(self) -> list[dict]:
        from licm_swarm.bench import engine_bench

        return [self._row(functools.partial(engine_bench.measure, n, s), f"engine n={n} steps={s}", n=n)
                for n, s in self.plan.engine_steps.items()]

    def memory(self) -> list[dict]:
        from licm_swarm.bench import memory

        p = self.plan
        return [self._row(lambda: memory.measure(self._run_dir("memory"), n=p.memory_n, k_max=p.memory_k_max, rate=p.memory_rate),
                          f"memory n={p.memory_n} realtime {p.memory_rate:g} Hz k_max={p.memory_k_max}", n=p.memory_n)]

    def startup(self) -> list[dict]:
        from licm_swarm.bench import emulator

        p = self.plan
        rows = []
        for n in p.startup_sizes:

            def one(n: int = n) -> dict:
                values, commands, pids = [], [], []
                for i in range(p.startup_repeats):
                    m = emulator.up(n, self._run_dir(f"startup-{n}-{i}"), k_max=p.startup_k_max)
                    values.append(m.get("up_to_first_tick_s"))
                    commands.append(m.get("command_to_first_tick_s"))
                    pids += m["_pids"]

                def median(xs: list) -> float | None:
                    ok = [v for v in xs if v is not None]
                    return statistics.median(ok) if ok else None

                return {"n": n, "runs": len(values), "up_to_first_tick_s_median": median(values), "up_to_first_tick_s": values,
                        "command_to_first_tick_s_median": median(commands), "command_to_first_tick_s": commands, "_pids": pids}

            rows.append(self._row(one, f"startup n={n} x{p.startup_repeats}", n=n))
        return rows

    def command(self) -> list[dict]:
        from licm_swarm.bench import command

        p = self.plan
        return [self._row(lambda: command.measure(self._run_dir("command"), p.command_repeats),
                          f"command: licm-swarm up --shape triangle x{p.command_repeats}, then its figures alone")]

    def scale(self) -> list[dict]:
        from licm_swarm.bench import scale

        p = self.plan
        return [self._row(functools.partial(scale.measure, n, self._run_dir(f"scale-{n}"), p.scale_k_max.get(n, 300)),
                          f"scale n={n} k_max={p.scale_k_max.get(n, 300)} (topology auto)", n=n) for n in p.scale_sizes]

    def liveness(self) -> list[dict]:
        from licm_swarm.bench import liveness

        return [self._row(lambda: liveness.measure(self.plan.liveness_kills), f"liveness {self.plan.liveness_kills} kills")]

    # -- the run ---------------------------------------------------------------------------------
    def run(self, on_section: Callable[[str, list[dict]], None] | None = None) -> dict[str, Any]:
        t0 = time.monotonic()
        try:
            for name in SECTIONS:
                if name not in self.sections:
                    continue
                self.echo(f"[{name}]")
                rows = getattr(self, name)()
                self.results["sections"][name] = rows
                if on_section is not None:
                    on_section(name, rows)
        finally:
            self.results["leftover_processes"] = sorted(self.leftover)
            self.results["processes_started"] = self.started
            self.results["machine"]["loadavg_at_end"] = list(os.getloadavg())
            self.results["bench_s"] = round(time.monotonic() - t0, 1)
            if not self.keep:
                shutil.rmtree(self.workdir, ignore_errors=True)
            else:
                self.results["workdir"] = str(self.workdir)
        return self.results


def write_json(path: Path, results: dict) -> None:
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(results, indent=2, default=str) + "\n", encoding="utf-8")
    os.replace(tmp, path)
