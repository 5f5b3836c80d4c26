"""Process hygiene for children of the supervisor: die with the parent, leave Ctrl-C to it."""

from __future__ import annotations

import ctypes
import gc
import os
import time
import signal

ENV_SUPERVISED = "LICM_SUPERVISED_BY"  # the supervisor's pid, set in each child's environment
_PR_SET_PDEATHSIG = 1


def become_supervised_child() -> None:
    """If started by a supervisor: ignore SIGINT and SIGHUP (the supervisor handles Ctrl-C and a
    closed terminal, and stops us in order) and ask the kernel to SIGTERM us if the supervisor
    dies, so no orphan survives it."""
    parent = os.environ.get(ENV_SUPERVISED)
    if not parent:
        return
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: the world's liveliness watch still stops agents
        pass
    if str(os.getppid()) != parent:  # the supervisor died before prctl took effect
        os._exit(143)


def settle_heap() -> None:
    """Collect once, then move every object alive now (modules, schemas, the Zenoh session) to
    the permanent generation, so that a full collection later scans only what the run creates.

    A full collection of the ~50,000 start-up objects stalls a process for 20-50 ms; in the world
    at a realtime tick that is a late command from every agent at once.  Called by each role
    process once it is set up, before its first tick.
    """
    gc.collect()
    gc.freeze()


class GcPauses:
    """Counts the garbage collector's pauses in this process while installed (``gc.callbacks``):
    the world reports them, since a long one shows up as late commands."""

    def __init__(self) -> None:
        self.count = 0
        self.total_s = 0.0
        self.max_s = 0.0
        self._t0 = 0.0

    def _callback(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
        else:
            pause = time.perf_counter() - self._t0
            self.count += 1
            self.total_s += pause
            self.max_s = max(self.max_s, pause)

    def __enter__(self) -> GcPauses:
        gc.callbacks.append(self._callback)
        return self

    def __exit__(self, *exc: object) -> None:
        gc.callbacks.remove(self._callback)

    def summary(self) -> dict[str, float]:
        return {"collections": self.count, "total_ms": round(self.total_s * 1e3, 3), "max_ms": round(self.max_s * 1e3, 3)}
