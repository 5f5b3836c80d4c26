"""Diagnostics of the role processes (world, agent, supervise) through :mod:`logging`, one format.

A role process calls :func:`configure` once with its role; its modules log to
``logging.getLogger("licm_swarm.<module>")``.  Lines go to stderr (the supervisor's ``logs/`` files
for the processes it starts) as ``licm-swarm <role>: <LEVEL>: <message>``.  What the CLI prints
for its user (progress, summaries, one-line errors) is not logging and stays as it is.
"""

from __future__ import annotations

import logging
import sys

FORMAT = "licm-swarm {role}: %(levelname)s: %(message)s"


def configure(role: str, level: int = logging.INFO) -> None:
    """Route the ``licm_swarm`` loggers to stderr with the role's prefix (idempotent)."""
    root = logging.getLogger("licm_swarm")
    for handler in list(root.handlers):
        if getattr(handler, "_licm_swarm", False):
            root.removeHandler(handler)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(FORMAT.format(role=role)))
    handler._licm_swarm = True  # type: ignore[attr-defined]
    root.addHandler(handler)
    root.setLevel(level)
    root.propagate = False
