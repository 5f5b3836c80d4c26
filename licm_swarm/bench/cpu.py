"""How busy the machine is: the benchmark's figures mean little while other work shares the cores."""

from __future__ import annotations

import os
import resource
import time
from dataclasses import dataclass

_TICK = os.sysconf("SC_CLK_TCK")


def _fields() -> list[int]:
    with open("/proc/stat") as f:
        return [int(x) for x in f.readline().split()[1:]]


def _stat() -> tuple[float, float]:
    """(busy, total) CPU seconds of the whole machine since boot, from ``/proc/stat`` (steal excluded:
    time the hypervisor gave to other guests is neither ours nor idle)."""
    fields = _fields()
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    total = sum(fields[:7])  # user nice system idle iowait irq softirq
    return (total - idle) / _TICK, total / _TICK


def _steal() -> float:
    fields = _fields()
    return fields[7] / _TICK if len(fields) > 7 else 0.0


def _own() -> float:
    """CPU seconds of this process and of every descendant already reaped."""
    s = resource.getrusage(resource.RUSAGE_SELF)
    c = resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


@dataclass
class Meter:
    """CPU used by others than the benchmark (and its reaped descendants) between start and stop."""

    busy0: float = 0.0
    own0: float = 0.0
    steal0: float = 0.0
    t0: float = 0.0

    def start(self) -> Meter:
        self.busy0, _ = _stat()
        self.steal0 = _steal()
        self.own0 = _own()
        self.t0 = time.monotonic()
        return self

    def stop(self) -> dict[str, float]:
        busy, _ = _stat()
        wall = time.monotonic() - self.t0
        foreign = max(0.0, (busy - self.busy0) - (_own() - self.own0))
        cores = os.cpu_count() or 1
        steal = _steal() - self.steal0  # a virtual machine's vCPUs taken away by the host
        return {"foreign_cpu_s": round(foreign, 2), "foreign_cpu_frac": round(foreign / (wall * cores), 3) if wall > 0 else 0.0,
                "steal_frac": round(steal / (wall * cores), 3) if wall > 0 else 0.0}


def busy_fraction(seconds: float = 1.0) -> float:
    """Share of all cores busy over the next ``seconds``."""
    b0, t0 = _stat()
    time.sleep(seconds)
    b1, t1 = _stat()
    return (b1 - b0) / (t1 - t0) if t1 > t0 else 0.0


def wait_quiet(max_wait: float, threshold: float = 0.25) -> float:
    """Wait (at most ``max_wait`` s) until less than ``threshold`` of the cores are busy; returns the last reading."""
    end = time.monotonic() + max_wait
    while True:
        b = busy_fraction(1.0)
        if b < threshold or time.monotonic() >= end:
            return b
