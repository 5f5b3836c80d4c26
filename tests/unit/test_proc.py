"""licm_swarm.proc: the one stop/kill/reap helper of the supervisor, the benchmark and the tests."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

from licm_swarm.proc import kill_process_group, pid_alive, stop_processes, wait_gone

DEAF = "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print(flush=True); time.sleep(60)"
PARENT = ("import subprocess, sys, time; c = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)']); "
          "print(c.pid, flush=True); time.sleep(60)")


def _start(code: str, group: bool) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, start_new_session=group)
    assert p.stdout is not None
    p.stdout.readline()  # started (its signal handlers are set)
    return p


def test_escalation_ends_a_child_that_ignores_sigterm_and_reaps_it():
    p = _start(DEAF, group=False)
    t0 = time.monotonic()
    stop_processes([p], [(None, 0.1), (signal.SIGTERM, 0.3), (signal.SIGKILL, 5.0)])
    assert p.returncode == -signal.SIGKILL and time.monotonic() - t0 < 5
    assert not pid_alive(p.pid)


def test_a_process_group_is_killed_with_its_grandchildren():
    p = subprocess.Popen([sys.executable, "-c", PARENT], stdout=subprocess.PIPE, text=True, start_new_session=True)
    assert p.stdout is not None
    grandchild = int(p.stdout.readline())
    kill_process_group(p)
    assert p.returncode == -signal.SIGKILL
    assert wait_gone(grandchild, 5.0)


def test_stopping_ended_processes_is_harmless():
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    stop_processes([p], [(signal.SIGTERM, 0.1), (signal.SIGKILL, 0.1)], group=True)
    kill_process_group(p)
    assert p.returncode == 0
