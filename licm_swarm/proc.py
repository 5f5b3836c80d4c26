"""Process hygiene: children of the supervisor die with their parent and leave Ctrl-C to it; the
supervisor, the benchmark and the tests stop, kill and reap their children with one helper
(:func:`stop_processes`, :func:`kill_process_group`), and tell a live process from a zombie."""

from __future__ import annotations

import contextlib
import ctypes
import gc
import os
import signal
import subprocess
import time
from pathlib import Path
from typing import Any, Protocol, Sequence

ENV_SUPERVISED = "LICM_SUPERVISED_BY"  # the supervisor's pid, set in each child's environment
_PR_SET_PDEATHSIG = 1


def process_age_s() -> float | None:
    """Seconds since this process started (Linux: its start time in ``/proc/self/stat``, in clock
    ticks since boot, against the boot-time clock; 10 ms resolution); None elsewhere."""
    try:
        with open("/proc/self/stat", encoding="ascii") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        started = int(fields[19]) / os.sysconf("SC_CLK_TCK")  # field 22 of stat(5); fields[0] is field 3
        return time.clock_gettime(time.CLOCK_BOOTTIME) - started
    except (OSError, ValueError, IndexError, AttributeError):
        return None


def become_supervised_child() -> None:
    """If started by a supervisor: ignore SIGINT and SIGHUP (the supervisor handles Ctrl-C and a
    closed terminal, and stops us in order) and ask the kernel to SIGTERM us if the supervisor
    dies, so no orphan survives it."""
    parent = os.environ.get(ENV_SUPERVISED)
    if not parent:
        return
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    die_with_parent(signal.SIGTERM)  # not Linux: the world's liveliness watch still stops agents
    if str(os.getppid()) != parent:  # the supervisor died before prctl took effect
        os._exit(143)


def die_with_parent(sig: int = signal.SIGKILL) -> bool:
    """Ask the kernel to send ``sig`` to this process when its parent dies (Linux's
    ``PR_SET_PDEATHSIG``); False where that is not available."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_PDEATHSIG, sig, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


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

    def _callback(self, phase: str, info: dict[str, Any]) -> None:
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


# --- stopping children -----------------------------------------------------------------------


class ChildProcess(Protocol):
    """What stopping needs of a child: a :class:`subprocess.Popen`, or one forked by the launcher."""

    @property
    def pid(self) -> int: ...

    @property
    def returncode(self) -> int | None: ...

    def poll(self) -> int | None: ...

    def wait(self, timeout: float | None = None) -> int: ...

    def send_signal(self, sig: int) -> None: ...


# (signal, seconds to wait for the processes to end after it); None: only wait (they were asked to stop)
Escalation = Sequence[tuple["signal.Signals | None", float]]


def _send(popen: ChildProcess, sig: int, group: bool) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        if group:
            os.killpg(popen.pid, sig)
        else:
            popen.send_signal(sig)


def stop_processes(popens: Sequence[ChildProcess], steps: Escalation, group: bool = False) -> None:
    """Stop ``popens`` step by step: at each ``(signal, wait)`` send ``signal`` (None: nothing) to
    those still running, then wait up to ``wait`` seconds for them to end; every one that ended is
    reaped.  With ``group`` (children started with ``start_new_session=True``) each signal goes to
    the child's whole process group, and a final SIGKILL goes to every group even where the
    leader has ended (its own children may live on in the group)."""
    for sig, wait in steps:
        running = [p for p in popens if p.poll() is None]
        last_kill = group and sig == signal.SIGKILL
        if not running and not last_kill:
            return
        if sig is not None:
            for p in popens if last_kill else running:
                _send(p, sig, group)
        end = time.monotonic() + wait
        for p in running:
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=max(0.0, end - time.monotonic()))


def kill_process_group(popen: subprocess.Popen, timeout: float = 10.0) -> None:
    """SIGKILL the process group of ``popen`` (started with ``start_new_session=True``) and reap its leader."""
    stop_processes([popen], [(signal.SIGKILL, timeout)], group=True)


def pid_alive(pid: int) -> bool:
    """True while ``pid`` exists and is not a zombie (a zombie still answers ``kill(pid, 0)``)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


def wait_gone(pid: int, timeout: float) -> bool:
    """Wait until ``pid`` is gone (or a zombie); False if it is still there after ``timeout`` seconds."""
    end = time.monotonic() + timeout
    while pid_alive(pid):
        if time.monotonic() > end:
            return False
        time.sleep(0.01)
    return True
