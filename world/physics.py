"""Physics of the world: single-integrator motion and the speed limit.

Pure functions of numpy arrays; the world process, the agents (to predict their next pose) and
the in-process engine call them.  The geometry they share with the control law and the
supervisor (norms, saturation, contacts, formation error, the stop rule) is
:mod:`licm_swarm.geometry`, re-exported here under its old names.
Positions are (N, 2) arrays in metres, commands (N, 2) in metres per unit time.
"""

from __future__ import annotations

import numpy as np

from licm_swarm.geometry import (  # re-exported: the world's physics under their old names
    Proximity,
    arrived,
    formation_errors,
    norm2,
    proximity,
    saturate,
    saturate_one,
    within_range,
)

__all__ = ["Proximity", "arrived", "formation_errors", "norm2", "proximity", "saturate", "saturate_one", "single_integrator",
           "step", "step_one", "within_range"]


def single_integrator(q: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Dynamics ``f(q, u) = u`` (paper eq. 1): the velocity of each agent is its command."""
    return u


def step(q: np.ndarray, u: np.ndarray, dt: float, v_max: float, moving: np.ndarray | None = None) -> np.ndarray:
    """Integrate one tick, ``q[k+1] = q[k] + dt * sat(u)`` (eq. 11), enforcing ``v_max``.

    ``moving`` (N,) bool freezes agents that are not moving (dead bodies stay where they stopped).
    The limit is enforced here whatever an agent sent; NaN/inf commands become zero.
    """
    velocity = single_integrator(q, saturate(u, v_max))
    if moving is not None:
        velocity = np.where(moving[:, None], velocity, 0.0)
    return q + dt * velocity


def step_one(qx: float, qy: float, ux: float, uy: float, dt: float, v_max: float) -> tuple[float, float]:
    """:func:`step` for one moving agent in plain floats, bit for bit (an agent predicts the pose
    its command leads to with it, without numpy's per-call overhead)."""
    vx, vy = saturate_one(ux, uy, v_max)
    return qx + dt * vx, qy + dt * vy
