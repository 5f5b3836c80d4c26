"""Children of the benchmark: started in their own process group, always killed, verifiably gone."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import IO, Iterator, Sequence

PYTHON = sys.executable


class Group:
    """The children one measurement starts; :meth:`close` kills every process group and reaps it."""

    def __init__(self) -> None:
        self.popens: list[subprocess.Popen] = []
        self.pids: list[int] = []  # every pid ever started (also the grandchildren we learn about)

    def start(self, args: Sequence[str], *, stdout: int | IO | None = subprocess.DEVNULL, stderr: int | IO | None = subprocess.DEVNULL,
              env: dict[str, str] | None = None, cwd: Path | None = None, text: bool = False) -> subprocess.Popen:
        """Start ``args`` in a new session (hence its own process group)."""
        popen = subprocess.Popen(list(args), stdout=stdout, stderr=stderr, stdin=subprocess.DEVNULL, env=env, cwd=cwd,
                                 start_new_session=True, text=text)
        self.popens.append(popen)
        self.pids.append(popen.pid)
        return popen

    def python(self, module: str, *args: str, **kwargs) -> subprocess.Popen:  # noqa: ANN003
        return self.start([PYTHON, "-m", module, *args], **kwargs)

    def adopt(self, pids: Sequence[int]) -> None:
        """Remember pids started by a child (e.g. the world and agents of ``licm-swarm up``)."""
        self.pids.extend(int(p) for p in pids)

    def close(self, grace: float = 0.0) -> None:
        """SIGTERM (after ``grace`` seconds of letting them end by themselves), then SIGKILL each group."""
        if grace > 0:
            end = time.monotonic() + grace
            for p in self.popens:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.wait(timeout=max(0.0, end - time.monotonic()))
        for sig in (signal.SIGTERM, signal.SIGKILL):
            for p in self.popens:
                if p.poll() is None or sig == signal.SIGKILL:
                    kill_group(p.pid, sig)
            if sig == signal.SIGTERM:
                end = time.monotonic() + 1.0
                for p in self.popens:
                    with contextlib.suppress(subprocess.TimeoutExpired):
                        p.wait(timeout=max(0.0, end - time.monotonic()))
        for p in self.popens:
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=5.0)
        for pid in self.pids:  # adopted grandchildren live in the child's group, killed above
            wait_gone(pid, 5.0)

    def alive(self) -> list[int]:
        return [pid for pid in self.pids if pid_alive(pid)]


@contextlib.contextmanager
def group() -> Iterator[Group]:
    g = Group()
    try:
        yield g
    finally:
        g.close()


def kill_group(pgid: int, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pgid, sig)


def pid_alive(pid: int) -> bool:
    """True while ``pid`` exists and is not a zombie."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


def wait_gone(pid: int, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while pid_alive(pid):
        if time.monotonic() > end:
            return False
        time.sleep(0.01)
    return True


def proc_status(pid: int) -> dict[str, int]:
    """The ``Vm*`` lines of ``/proc/<pid>/status`` in kB (empty if the process is gone)."""
    out: dict[str, int] = {}
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return out
    for line in text.splitlines():
        if line.startswith("Vm") and line.endswith(" kB"):
            key, value = line.split(":", 1)
            out[key] = int(value.split()[0])
    return out
