"""Where a lockstep run spends its time: CPU per tick of each process, and py-spy stacks if available.

``python -m licm_swarm.bench.profile --agents 6 --k-max 3000 [--py-spy DIR]``

CPU seconds (user + system, all threads) are read from ``/proc/<pid>/stat`` once the ticks
have started (``trajectory.csv`` has rows) and again each time new rows arrive, the last reading
before the run ends counting (shutting down is not a per-tick cost); divided by the ticks in
between they give milliseconds of CPU per tick for the world, each agent and the supervisor.  On two cores
their sum bounds the lockstep rate: ticks/s <= 2000 / (sum ms/tick).
With ``--py-spy DIR`` (``pip install py-spy``), the world, agent 1 and the supervisor are also
sampled (``py-spy record --nonblocking --format raw``) and the hottest functions printed.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from licm_swarm.bench import emulator
from licm_swarm.bench.floor import cpu_seconds
from licm_swarm.bench.procs import Group, pid_alive

_TCK = os.sysconf("SC_CLK_TCK")
THREADS_OF = ("world", "agent-1", "supervisor")  # per-thread split for these


def thread_cpu(pid: int) -> dict[str, float]:
    """CPU seconds of ``pid`` by thread kind: ``python`` (the main thread and Zenoh's Python callback
    threads) and Zenoh's runtime threads by pool (``rx``, ``tx``, ``net``, ``acc``, ``app``)."""
    out: dict[str, float] = collections.defaultdict(float)
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return {}
    for t in tasks:
        try:
            comm = (t / "comm").read_text().strip()
            fields = (t / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        kind = "python" if comm.startswith("python") else comm.split("-")[0]
        out[kind] += (int(fields[11]) + int(fields[12])) / _TCK
    return dict(out)


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0


def _csv_ticks(path: Path, n: int) -> int:
    try:
        with open(path, "rb") as f:
            return max(0, (sum(1 for _ in f) - 1) // n)
    except OSError:
        return 0


def profile_up(n: int, k_max: int, out: Path, topology: str = "peer", py_spy: Path | None = None, rate: int = 100,
               spy_seconds: float | None = None) -> dict:
    state: dict = {}

    def watch(g: Group, processes: dict) -> None:
        pids = {"world": processes["world"], **{f"agent-{a}": p for a, p in processes["agents"].items()},
                "supervisor": processes["supervisor"]}
        csv = out / "trajectory.csv"
        while _csv_ticks(csv, n) < 1 and pid_alive(pids["world"]):
            time.sleep(0.01)
        t0 = time.monotonic()
        tick0 = _csv_ticks(csv, n)
        cpu0 = {k: cpu_seconds(p) for k, p in pids.items()}
        thr0 = {k: thread_cpu(pids[k]) for k in THREADS_OF}
        spies = {}
        if py_spy is not None:
            exe = shutil.which("py-spy") or str(Path(sys.executable).parent / "py-spy")
            py_spy.mkdir(parents=True, exist_ok=True)
            for name in ("world", "agent-1", "supervisor"):
                # --gil: only the thread holding the GIL, i.e. where Python code runs (idle callback
                # threads parked in Zenoh's native recv would otherwise count as busy)
                args = [exe, "record", "--pid", str(pids[name]), "--rate", str(rate), "--format", "raw", "--nonblocking", "--gil",
                        "--output", str(py_spy / f"{name}.txt")]
                if spy_seconds:
                    args += ["--duration", str(int(spy_seconds))]
                spies[name] = g.start(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        last = dict(cpu0)
        last_ticks = 0
        thr1 = dict(thr0)
        thr_ticks = 0
        size = _size(csv)
        while any(pid_alive(p) for k, p in pids.items() if k != "supervisor"):
            if _size(csv) != size:  # new ticks were written: still ticking, take the CPU figures now
                # (not at exit: closing sessions and writing results are not per-tick costs)
                size = _size(csv)
                ticks_now = _csv_ticks(csv, n) - tick0
                snap_cpu = {k: cpu_seconds(p) for k, p in pids.items()}
                snap = {k: thread_cpu(pids[k]) for k in THREADS_OF}
                if all(v is not None for v in snap_cpu.values()):
                    last, last_ticks = snap_cpu, ticks_now
                if all(snap.values()):
                    thr1, thr_ticks = snap, ticks_now
            time.sleep(0.02)
        state.update(t0=t0, tick0=tick0, cpu0=cpu0, cpu1=last, cpu_ticks=last_ticks, wall=time.monotonic() - t0, thr0=thr0,
                     thr1=thr1, thr_ticks=thr_ticks)
        for s in spies.values():
            try:
                s.wait(timeout=20)  # py-spy writes its file when the target exits
            except subprocess.TimeoutExpired:
                s.terminate()

    m = emulator.up(n, out, k_max=k_max, topology=topology, watch=watch)
    summary = cpu_summary(n, topology, m, state)
    summary["_pids"] = m.get("_pids", [])
    summary["metrics"] = m
    if py_spy is not None:
        spy = {}
        for name in ("world", "agent-1", "supervisor"):
            path = py_spy / f"{name}.txt"
            if path.exists():
                t = top_functions(path)
                # samples are taken at `rate` per second of wall time while the GIL is held
                t["gil_ms_per_tick"] = t["samples"] / rate * 1e3 / max(1, summary.get("ticks_in_window") or 1)
                spy[name] = t
        summary["py_spy"] = spy
    return summary


def cpu_summary(n: int, topology: str, m: dict, state: dict) -> dict:
    if not state:
        return {"n": n, "topology": topology, "ticks": m.get("ticks"), "cpu_ms_per_tick": {}}
    ticks = state.get("cpu_ticks") or 0
    per_tick = {k: (state["cpu1"][k] - state["cpu0"][k]) * 1e3 / ticks for k in state["cpu0"]
                if state["cpu0"][k] is not None and ticks > 0}
    agents = [v for k, v in per_tick.items() if k.startswith("agent-")]
    summary = {
        "n": n, "topology": topology, "ticks": m.get("ticks"), "ticks_in_window": ticks,
        "ticks_per_s": (m.get("world") or {}).get("ticks_per_s"),
        "cpu_ms_per_tick": {"world": per_tick.get("world"), "supervisor": per_tick.get("supervisor"),
                            "agent_mean": sum(agents) / len(agents) if agents else None,
                            "all_agents": sum(agents), "total": sum(per_tick.values())},
        "per_process_cpu_ms_per_tick": per_tick,
    }
    k = state.get("thr_ticks") or 0
    if k > 0:
        summary["threads_ms_per_tick"] = {
            name: {kind: round((state["thr1"][name].get(kind, 0.0) - state["thr0"][name].get(kind, 0.0)) * 1e3 / k, 3)
                   for kind in sorted(state["thr1"][name])} for name in THREADS_OF if state["thr0"].get(name)}
    return summary


# leaf frames of threads that wait (py-spy may count them as active when they block in native code)
IDLE_LEAVES = {"Thread.run", "Condition.wait", "Event.wait", "Popen._wait", "_wait_for_tstate_lock", "select", "sleep"}


def top_functions(path: Path, top: int = 25) -> dict:
    """Self and inclusive shares of each function in a py-spy ``raw`` (collapsed) file."""
    own: collections.Counter[str] = collections.Counter()
    incl: collections.Counter[str] = collections.Counter()
    total = 0
    for line in Path(path).read_text(errors="replace").splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit():
            continue
        c = int(count)
        total += c
        frames = [f for f in stack.split(";") if f and not f.startswith("thread") and not f.startswith("process")]
        if not frames or frames[-1].split(" (")[0] in IDLE_LEAVES:
            total -= c  # a thread blocked in a wait: not work
            continue
        own[_short(frames[-1])] += c
        for f in {_short(f) for f in frames}:
            incl[f] += c
    pct = (lambda v: round(100.0 * v / total, 1)) if total else (lambda v: 0.0)
    return {"samples": total, "self_pct": [(f, pct(v)) for f, v in own.most_common(top)],
            "inclusive_pct": [(f, pct(v)) for f, v in incl.most_common(top)]}


def _short(frame: str) -> str:
    # "func (path/to/module.py:123)" -> "func (module.py:123)"
    name, _, where = frame.partition(" (")
    where = where.rstrip(")")
    return f"{name} ({where.rsplit('/', 1)[-1]})" if where else name


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m licm_swarm.bench.profile", description=__doc__)
    p.add_argument("--agents", "-n", type=int, default=6)
    p.add_argument("--k-max", type=int, default=3000)
    p.add_argument("--topology", default="peer")
    p.add_argument("--py-spy", type=Path, default=None, help="directory for py-spy raw stacks (world, agent-1, supervisor)")
    p.add_argument("--rate", type=int, default=100, help="py-spy samples per second")
    p.add_argument("--out", type=Path, default=None, help="write the summary as JSON")
    args = p.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="licm-profile-"))
    try:
        summary = profile_up(args.agents, args.k_max, work / "run", args.topology, args.py_spy, args.rate)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    summary.pop("_pids", None)
    summary["metrics"] = emulator.figures(summary["metrics"])
    text = json.dumps(summary, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
