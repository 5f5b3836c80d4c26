"""Where a lockstep run spends its time: CPU per tick of each process, and py-spy stacks if available.

``python -m licm_swarm.bench.profile --agents 6 --k-max 3000 [--py-spy DIR]``

CPU seconds (user + system, all threads) are read from ``/proc/<pid>/stat`` once the ticks
have started (``trajectory.csv`` has rows) and again just before each process exits; divided
by the ticks in between they give milliseconds of CPU per tick for the world, each agent and the
supervisor.  On two cores their sum bounds the lockstep rate: ticks/s <= 2000 / (sum ms/tick).
With ``--py-spy DIR`` (``pip install py-spy``), the world, agent 1 and the supervisor are also
sampled (``py-spy record --nonblocking --format raw``) and the hottest functions printed.
"""

from __future__ import annotations

import argparse
import collections
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from licm_swarm.bench import emulator
from licm_swarm.bench.floor import cpu_seconds
from licm_swarm.bench.procs import Group, pid_alive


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
        spies = {}
        if py_spy is not None:
            exe = shutil.which("py-spy") or str(Path(sys.executable).parent / "py-spy")
            py_spy.mkdir(parents=True, exist_ok=True)
            for name in ("world", "agent-1", "supervisor"):
                args = [exe, "record", "--pid", str(pids[name]), "--rate", str(rate), "--format", "raw", "--nonblocking",
                        "--output", str(py_spy / f"{name}.txt")]
                if spy_seconds:
                    args += ["--duration", str(int(spy_seconds))]
                spies[name] = g.start(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        last = dict(cpu0)
        while any(pid_alive(p) for k, p in pids.items() if k != "supervisor"):
            for k, p in pids.items():
                c = cpu_seconds(p)
                if c is not None:
                    last[k] = c
            time.sleep(0.02)
        state.update(t0=t0, tick0=tick0, cpu0=cpu0, cpu1=last, wall=time.monotonic() - t0)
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
        summary["py_spy"] = {name: top_functions(py_spy / f"{name}.txt") for name in ("world", "agent-1", "supervisor")
                             if (py_spy / f"{name}.txt").exists()}
    return summary


def cpu_summary(n: int, topology: str, m: dict, state: dict) -> dict:
    if not state:
        return {"n": n, "topology": topology, "ticks": m.get("ticks"), "cpu_ms_per_tick": {}}
    ticks = (m.get("ticks") or 0) - state["tick0"]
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
    return summary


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
        if not frames:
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
