"""Process hygiene for children of the supervisor: die with the parent, leave Ctrl-C to it."""

from __future__ import annotations

import ctypes
import os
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
