"""Children of the benchmark: started in their own process group, always killed, verifiably gone."""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
from pathlib import Path
from typing import IO, Any, Iterable, Iterator, Sequence

from licm_swarm.proc import pid_alive, stop_processes, wait_gone

PYTHON = sys.executable
__all__ = ["Group", "group", "pid_alive", "proc_pss_kb", "proc_status", "wait_gone"]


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

    def python(self, module: str, *args: str, **kwargs: Any) -> subprocess.Popen:
        return self.start([PYTHON, "-m", module, *args], **kwargs)

    def adopt(self, pids: Iterable[int]) -> None:
        """Remember pids started by a child (e.g. the world and agents of ``licm-swarm up``)."""
        self.pids.extend(int(p) for p in pids)

    def close(self, grace: float = 0.0) -> None:
        """SIGTERM (after ``grace`` seconds of letting them end by themselves), then SIGKILL each group."""
        stop_processes(self.popens, [(None, grace), (signal.SIGTERM, 1.0), (signal.SIGKILL, 5.0)], group=True)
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


def proc_pss_kb(pid: int) -> int | None:
    """Proportional set size of ``pid`` in kB (``/proc/<pid>/smaps_rollup``: each shared page counted
    once across the processes sharing it), or None if the process is gone."""
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None
