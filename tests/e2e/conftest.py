"""Real processes: ``licm-swarm`` commands started in their own process group, always cleaned up."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from licm_swarm.proc import kill_process_group, pid_alive

__all__ = ["CLI", "Proc", "kill_process_group", "pid_alive", "read_json", "trajectory", "wait_for"]

CLI = [sys.executable, "-m", "licm_swarm.cli"]


class Proc:
    """A started command; ``wait`` returns (code, stdout, stderr)."""

    def __init__(self, args: list[str], cwd: Path) -> None:
        self.args = args
        self.popen = subprocess.Popen(
            [*CLI, *args], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
            start_new_session=True, text=True,
        )

    def wait(self, timeout: float = 240) -> tuple[int, str, str]:
        out, err = self.popen.communicate(timeout=timeout)
        return self.popen.returncode, out, err

    def kill_group(self) -> None:
        kill_process_group(self.popen)


@pytest.fixture
def start(tmp_path: Path):
    """``start(args)`` runs ``licm-swarm args`` in its own process group; all groups die at teardown."""
    procs: list[Proc] = []

    def _start(args: list[str]) -> Proc:
        p = Proc(args, tmp_path)
        procs.append(p)
        return p

    yield _start
    for p in procs:
        p.kill_group()


@pytest.fixture
def run_cli(start):
    """``run_cli(args)`` runs a command to its end and returns (code, stdout, stderr)."""

    def _run(args: list[str], timeout: float = 240) -> tuple[int, str, str]:
        return start(args).wait(timeout)

    return _run


def wait_for(predicate, timeout: float, interval: float = 0.05):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    return predicate()


def read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def trajectory(run_dir: Path) -> np.ndarray:
    with np.load(run_dir / "trajectory.npz") as z:
        return z["q"].copy()
