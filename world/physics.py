"""Physics of the world: single-integrator motion, the speed limit, collisions, arrival.

Pure functions of numpy arrays; the world process and the in-process engine both call them.
Positions are (N, 2) arrays in metres, commands (N, 2) in metres per unit time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from licm_swarm.agent.control import norm2, saturate, saturate_one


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


def within_range(q_a: np.ndarray, q_b: np.ndarray, radius: float) -> np.ndarray:
    """Row-wise ``|q_a - q_b| <= radius`` computed as the control law computes distances."""
    return norm2(q_a - q_b) <= radius


@dataclass(frozen=True)
class Proximity:
    """Closest approaches at one tick (inf where there is nothing to compare)."""

    min_obstacle_distance: float
    min_agent_distance: float
    obstacle_hits: list[tuple[int, int, float]]  # (agent, obstacle, distance) closer than the bodies allow
    agent_hits: list[tuple[int, int, float]]  # (agent, agent, distance), i < j


def proximity(
    q: np.ndarray,
    obstacles: np.ndarray,
    agent_radius: float,
    obstacle_radius: float,
    obstacle_tree=None,  # noqa: ANN001 - scipy.spatial.cKDTree, imported only when needed
) -> Proximity:
    """Nearest distances and contacts between agents and obstacles and among agents.

    A contact is an agent-obstacle distance below ``agent_radius + obstacle_radius`` or an
    agent-agent distance below ``2 * agent_radius``.  Uses k-d trees, O(N log N).
    """
    n = len(q)
    obstacle_hits: list[tuple[int, int, float]] = []
    agent_hits: list[tuple[int, int, float]] = []
    min_obs = min_agent = float("inf")
    small = n * max(n, len(obstacles)) <= 4096  # brute force beats building trees for a few agents
    if len(obstacles):
        limit = agent_radius + obstacle_radius
        if small:
            d_all = norm2(q[:, None, :] - obstacles[None, :, :])
            min_obs = float(d_all.min())
            obstacle_hits = [(int(i), int(j), float(d_all[i, j])) for i, j in zip(*np.nonzero(d_all < limit))]
        else:
            from scipy.spatial import cKDTree  # agents import this module too: keep scipy out of their start-up

            tree = obstacle_tree if obstacle_tree is not None else cKDTree(obstacles)
            dist, _ = tree.query(q, k=1)
            min_obs = float(np.min(dist))
            for i in np.flatnonzero(dist < limit):
                for j in sorted(tree.query_ball_point(q[i], limit)):
                    d = float(norm2(q[i] - obstacles[j]))
                    if d < limit:
                        obstacle_hits.append((int(i), int(j), d))
    if n > 1:
        limit = 2.0 * agent_radius
        if small:
            d_all = norm2(q[:, None, :] - q[None, :, :])
            upper = np.triu(np.ones((n, n), dtype=bool), k=1)
            min_agent = float(d_all[upper].min())
            agent_hits = [(int(i), int(j), float(d_all[i, j])) for i, j in zip(*np.nonzero((d_all < limit) & upper))]
        else:
            from scipy.spatial import cKDTree

            agent_tree = cKDTree(q)
            dist, _ = agent_tree.query(q, k=2)
            min_agent = float(np.min(dist[:, 1]))
            if min_agent < limit:
                for i, j in sorted(agent_tree.query_pairs(limit)):
                    d = float(norm2(q[i] - q[j]))
                    if d < limit:
                        agent_hits.append((int(i), int(j), d))
    return Proximity(min_obs, min_agent, obstacle_hits, agent_hits)


def formation_errors(q: np.ndarray, offsets: np.ndarray, leader: int, alive: np.ndarray | None = None) -> np.ndarray:
    """Per-agent formation error ``|(q_i - q_leader) - d_i|`` (N,), NaN for dead agents."""
    err = norm2((q - q[leader]) - (offsets - offsets[leader]))
    if alive is not None:
        err = np.where(alive, err, np.nan)
    return err


def arrived(q_leader: np.ndarray, target: np.ndarray, tolerance: float) -> bool:
    """The leader is within ``tolerance`` of the target."""
    return bool(norm2(np.asarray(q_leader) - np.asarray(target)) <= tolerance)
