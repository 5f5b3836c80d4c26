"""Peak RSS (VmHWM) and peak PSS of the emulator's processes during a run, against a bare Zenoh process.

The roles are forked from the pre-imported launcher and share its pages: RSS counts those in every
process, PSS (``smaps_rollup``) divides them among the processes sharing them.

``/proc/<pid>/status`` is polled while the run goes; VmHWM only grows, so the last value read
before a process exits is its peak.  The bare process (:mod:`licm_swarm.bench.bare`) joins the
same run's hub with the same session mode and endpoints as an agent, so both see the same mesh.
"""

from __future__ import annotations

import statistics
import subprocess
import time
from pathlib import Path

from licm_swarm.bench import emulator
from licm_swarm.bench.bare import DEPENDENCIES
from licm_swarm.bench.floor import HOST, child_env
from licm_swarm.bench.procs import Group, pid_alive, proc_pss_kb, proc_status

# the baselines: every dependency of the emulator, and Zenoh + numpy alone (design.md section 6's figure)
BARES = {"bare": ",".join(DEPENDENCIES), "bare-zenoh-numpy": "zenoh,numpy"}


def measure(out: Path, n: int = 6, k_max: int = 400, rate: float = 50.0, topology: str = "peer", interval: float = 0.05) -> dict:
    peaks: dict[str, dict[str, int]] = {}
    bare_info: dict = {}

    def watch(g: Group, processes: dict) -> None:
        hub = processes["hub"]
        if topology == "router":
            bare_args = ["--mode", "client", "--connect", hub]
        else:
            bare_args = ["--mode", "peer", "--connect", hub, "--listen", f"tcp/{HOST}:0"]
        bares = {name: g.python("licm_swarm.bench.bare", *bare_args, "--imports", imports, stdout=subprocess.PIPE,
                                env=child_env(), text=True) for name, imports in BARES.items()}
        bare_info["ready"] = all(b.stdout is not None and b.stdout.readline().strip() == "ready" for b in bares.values())
        pids = {"world": processes["world"], **{f"agent-{a}": p for a, p in processes["agents"].items()},
                **{name: b.pid for name, b in bares.items()}}
        supervisor = processes.get("supervisor")
        if supervisor:
            pids["supervisor"] = supervisor
        while True:
            running = [name for name, pid in pids.items() if not name.startswith("bare") and pid_alive(pid)]
            for name, pid in pids.items():
                st = proc_status(pid)
                if st.get("VmHWM"):
                    pss = proc_pss_kb(pid) or 0  # shared pages counted once across the processes sharing them
                    peaks[name] = {"VmHWM_kB": st["VmHWM"], "VmRSS_kB": st.get("VmRSS", 0),
                                   "Pss_kB": max(pss, peaks.get(name, {}).get("Pss_kB", 0))}
            if not any(r.startswith("agent-") for r in running):
                break
            time.sleep(interval)
        for b in bares.values():
            b.terminate()

    metrics = emulator.up(n, out, k_max=k_max, clock="realtime", rate=rate, topology=topology, watch=watch)
    agents = [v["VmHWM_kB"] for k, v in peaks.items() if k.startswith("agent-")]
    agent_pss = [v["Pss_kB"] for k, v in peaks.items() if k.startswith("agent-") and v.get("Pss_kB")]
    bare_kb = peaks.get("bare", {}).get("VmHWM_kB")
    med = statistics.median(agents) if agents else None
    return {
        "n": n, "k_max": k_max, "rate_hz": rate, "topology": topology, "ticks": metrics.get("ticks"),
        "agent_vmhwm_mb_median": _mb(med), "agent_vmhwm_mb_max": _mb(max(agents) if agents else None),
        "world_vmhwm_mb": _mb(peaks.get("world", {}).get("VmHWM_kB")),
        "supervisor_vmhwm_mb": _mb(peaks.get("supervisor", {}).get("VmHWM_kB")),
        "bare_vmhwm_mb": _mb(bare_kb), "bare_zenoh_numpy_vmhwm_mb": _mb(peaks.get("bare-zenoh-numpy", {}).get("VmHWM_kB")),
        "bare_ready": bare_info.get("ready"),
        "agent_over_bare_mb": _mb(med - bare_kb) if (med is not None and bare_kb) else None,
        "agent_pss_mb_median": _mb(statistics.median(agent_pss) if agent_pss else None),
        "bare_pss_mb": _mb(peaks.get("bare", {}).get("Pss_kB")),
        "per_process_kB": peaks, "_pids": metrics.get("_pids", []),
    }


def _mb(kb: float | None) -> float | None:
    return None if kb is None else round(kb / 1024.0, 1)
