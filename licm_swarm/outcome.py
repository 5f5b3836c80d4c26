"""How a run ended, for people and for the shell: the exit code and the one-line summary.

Shared by ``licm-swarm sim`` (``supervisor/sim.py``), ``up`` / ``supervise``
(``supervisor/launch.py``) and the CLI, so that none of them imports another's private helpers.
"""

from __future__ import annotations

from typing import Any

SUMMARY_KEYS = ("arrived", "ticks", "final_target_distance", "formation_error_max", "transit_formation_error_max",
                "min_obstacle_clearance", "min_agent_separation", "collisions", "srm_triggers")


class Interruption:
    """Whether the command said it was interrupted: the CLI then does not say it again.  Commands
    that catch Ctrl-C themselves (``sim``) set :attr:`said`; ``up``, ``supervise`` and ``sweep``
    install their own signal handlers and say it there."""

    said = False


def exit_code(metrics: dict[str, Any]) -> int:
    """0: completed and arrived; 1: completed but did not arrive (k_max, leader lost, formation apart) or aborted;
    130: interrupted.  (2: bad input or refused and 3: cannot connect end before a run.)"""
    reason = str(metrics.get("reason") or "")
    if reason.startswith("interrupted"):
        return 130
    return 0 if metrics.get("complete") and metrics.get("arrived") else 1


def summary_line(metrics: dict[str, Any]) -> str:
    """``key=value`` pairs of the run's headline figures (floats to 4 significant digits)."""

    def fmt(v: object) -> str:
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    return "  ".join(f"{k}={fmt(metrics.get(k))}" for k in SUMMARY_KEYS)
