"""Scale: one ``up`` run of many agents (100, 250), its start-up, tick rate and memory.

Memory is the summed PSS of every process of the run (``/proc/<pid>/smaps_rollup``: a page
shared by k processes counts 1/k in each, so the sum is what the run really holds; summed RSS
counts every shared page once per process and is reported beside it), sampled every
``interval`` seconds while the run goes; the peak of the sum is reported.  The roles are forked
from the pre-imported launcher, so they share its modules' pages: an agent's PSS is set against
a bare process started the usual way (``python -m licm_swarm.bench.bare``: the emulator's
dependencies imported, one session opened in the agents' mode) during the same run.

The scenario is the generated polygon, which starts at least as far from the target as the
paper's: the run travels (the figures say how far the leader got).  Reading ``smaps_rollup`` of
every process costs CPU (0.3 ms a process: 30 ms a sample at 100 agents), so the run is sampled
once a second; at five samples a second the 100-agent run's tick rate fell by about a quarter.
"""

from __future__ import annotations

import math
import select
import statistics
import subprocess
import time
from pathlib import Path

from licm_swarm.bench import emulator
from licm_swarm.bench.floor import child_env
from licm_swarm.bench.procs import Group, pid_alive, proc_pss_kb, proc_status


def _mb(kb: float | None) -> float | None:
    return None if kb is None else round(kb / 1024.0, 1)


def measure(n: int, out: Path, k_max: int, topology: str = "auto", interval: float = 1.0) -> dict:
    peak: dict = {}
    bare: dict = {}

    def watch(g: Group, processes: dict) -> None:
        client = processes.get("topology") == "router"
        bare_args = ["--mode", "client", "--connect", processes["hub"]] if client else \
            ["--mode", "peer", "--connect", processes["hub"], "--listen", "tcp/127.0.0.1:0"]
        b = g.python("licm_swarm.bench.bare", *bare_args, stdout=subprocess.PIPE, env=child_env(), text=True)
        roles = {"world": processes["world"], **{f"agent-{a}": p for a, p in processes["agents"].items()}}
        others = {k: processes[k] for k in ("supervisor", "launcher") if processes.get(k)}
        while any(pid_alive(p) for p in roles.values()):
            if not bare.get("ready") and b.stdout is not None and select.select([b.stdout], [], [], 0)[0]:
                bare["ready"] = b.stdout.readline().strip() == "ready"  # its imports take a while: the run is sampled meanwhile
            if bare.get("ready"):
                bare["pss_kB"] = max(bare.get("pss_kB", 0), proc_pss_kb(b.pid) or 0)
            pss = {name: proc_pss_kb(pid) for name, pid in {**roles, **others}.items()}
            if any(v is None for v in pss.values()):
                break  # a process ended: the run is closing
            total = sum(v for v in pss.values() if v is not None)
            if total > peak.get("pss_kB", 0):
                rss = {name: proc_status(pid).get("VmRSS", 0) for name, pid in {**roles, **others}.items()}
                agents = [v for k, v in pss.items() if k.startswith("agent-") and v is not None]
                peak.update(pss_kB=total, rss_kB=sum(rss.values()), largest_rss_kB=max(rss.values()),
                            largest=max(rss, key=lambda k: rss[k]), agent_pss_kB_median=statistics.median(agents),
                            agent_pss_kB_max=max(agents), world_pss_kB=pss["world"], processes=len(pss),
                            supervisor_pss_kB=pss.get("supervisor"), launcher_pss_kB=pss.get("launcher"))
            time.sleep(interval)
        b.terminate()

    m = emulator.up(n, out, k_max=k_max, topology=topology, watch=watch, timeout=1200.0)
    scenario = emulator.read_json(out / "scenario.json") or {}
    start = (scenario.get("agents") or {}).get("initial") or []
    target = (scenario.get("environment") or {}).get("target")
    start_distance = math.dist(start[-1][:2], target) if start and target else None  # the leader is the last agent
    med = peak.get("agent_pss_kB_median")
    return {
        "n": n, "k_max": k_max, "topology": (emulator.read_json(out / "processes.json") or {}).get("topology", topology),
        **emulator.figures(m),
        "start_distance": round(start_distance, 2) if start_distance is not None else None,
        "final_target_distance": m.get("final_target_distance"),
        "pss_total_mb": _mb(peak.get("pss_kB")), "rss_total_mb": _mb(peak.get("rss_kB")),
        "largest_rss_mb": _mb(peak.get("largest_rss_kB")), "largest": peak.get("largest"),
        "agent_pss_mb_median": _mb(med), "agent_pss_mb_max": _mb(peak.get("agent_pss_kB_max")),
        "world_pss_mb": _mb(peak.get("world_pss_kB")), "supervisor_pss_mb": _mb(peak.get("supervisor_pss_kB")),
        "launcher_pss_mb": _mb(peak.get("launcher_pss_kB")), "processes": peak.get("processes"),
        "bare_pss_mb": _mb(bare.get("pss_kB")), "bare_ready": bare.get("ready"),
        "agent_over_bare": round(med / bare["pss_kB"], 3) if (med and bare.get("pss_kB")) else None,
        "_pids": m.get("_pids", []),
    }
