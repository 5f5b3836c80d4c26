"""Shared geometry: norms, the speed limit, headings, contacts, formation error and the stop rule.

The one neutral module that the agents' control law (``agent/control.py``), the world
(``world/physics.py``, ``world/channel.py``, ``world/node.py``), the in-process engine and the
supervisor all import, so that each of them computes these figures with the very same IEEE
operations.  It imports numpy and the standard library only - nothing from ``agent``, ``world``
or ``supervisor`` (a unit test checks it).  Positions are (..., 2) arrays in metres.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # only for the annotations: this module stays free of the project's other modules
    from licm_swarm.config import Scenario
    from licm_swarm.formation import Formation

FloatArray = np.ndarray


# --- norms and the speed limit ---------------------------------------------------------------


def norm2(v: FloatArray) -> FloatArray:
    """Euclidean norm of each row of ``v`` (..., 2), as ``sqrt(x*x + y*y)`` (no hypot: exact IEEE ops)."""
    return np.sqrt(v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1])


def norm_one(x: float, y: float) -> float:
    """:func:`norm2` of one vector in plain floats, operation for operation."""
    return math.sqrt(x * x + y * y)


def within_range(q_a: np.ndarray, q_b: np.ndarray, radius: float) -> np.ndarray:
    """Row-wise ``|q_a - q_b| <= radius`` computed as the control law computes distances."""
    return norm2(q_a - q_b) <= radius


SMALL_BATCH = 32  # up to this many rows, plain floats beat numpy's per-call cost (the same operations)


def saturate(u: FloatArray, v_max: float) -> FloatArray:
    """Scale each row of ``u`` (B, 2) down to speed ``v_max`` if faster.

    A row with a NaN or inf component is dropped whole (zero command: never redirected); rows
    too large to square are first scaled by their largest component so the direction is kept.
    Up to :data:`SMALL_BATCH` rows row by row with :func:`saturate_one` (operation for operation
    the same, so the same bits: a test holds the two paths equal), else vectorised.
    """
    if len(u) <= SMALL_BATCH:
        return np.array([saturate_one(x, y, v_max) for x, y in u.tolist()], dtype=float).reshape(-1, 2)
    return saturate_vectorised(u, v_max)


def saturate_vectorised(u: FloatArray, v_max: float) -> FloatArray:
    """:func:`saturate` with numpy, for any number of rows."""
    u = np.where(np.isfinite(u).all(axis=1)[:, None], u, 0.0)
    largest = np.max(np.abs(u), axis=1)
    u = np.where((largest > 1e150)[:, None], u / np.where(largest > 0, largest, 1.0)[:, None], u)
    speed = norm2(u)
    scale = np.where(speed > v_max, v_max / np.where(speed > 0, speed, 1.0), 1.0)
    return u * scale[:, None]


def saturate_one(ux: float, uy: float, v_max: float) -> tuple[float, float]:
    """:func:`saturate` for one command in plain floats, operation for operation."""
    if not (math.isfinite(ux) and math.isfinite(uy)):
        ux = uy = 0.0
    largest = max(abs(ux), abs(uy))
    if largest > 1e150:
        ux, uy = ux / largest, uy / largest
    speed = norm_one(ux, uy)
    scale = v_max / speed if speed > v_max else 1.0
    return ux * scale, uy * scale


def update_heading(heading: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Direction of motion where the agent moves, else the previous heading.

    With the C library's ``atan2`` (:func:`math.atan2`), not numpy's: numpy picks an arctan2 by
    the CPU's instruction sets, and its vectorised one (AVX-512) differs from the scalar one in the
    last bit now and then - the headings, and every digest of a run, would depend on the machine."""
    if len(u) <= SMALL_BATCH:  # the same test and the same atan2, row by row
        atan2 = math.atan2
        return np.array([atan2(y, x) if abs(x) + abs(y) > 1e-12 else h for (x, y), h in zip(u.tolist(), heading.tolist())],
                        dtype=float)
    moving = (np.abs(u[:, 0]) + np.abs(u[:, 1])) > 1e-12
    out = heading.astype(float, copy=True)
    if moving.any():
        out[moving] = list(map(math.atan2, u[moving, 1].tolist(), u[moving, 0].tolist()))
    return out


# --- the goal clear of obstacles -------------------------------------------------------------


def clear_goal(target: tuple[float, float], sources: list, clearance: float) -> tuple[float, float]:
    """The point nearest to ``target`` at least ``clearance`` from every source (plain floats).

    ``sources`` are ``(x, y)`` points (obstacles, bodies of dead agents).  Only sources closer than
    ``2 * clearance`` to the target can matter; when none is closer than ``clearance`` the target
    itself is returned.  Otherwise the answer lies on the boundary of the union of the disks of
    radius ``clearance``: either the radial projection of the target onto one circle or a crossing
    of two circles; the nearest such point outside every disk wins (ties: the first in source
    order).  A source exactly on the target pushes the goal towards -x.  If the disks enclose the
    target completely, the target is returned (nothing better exists within reach).

    The ``licm`` law's leader heads for it (``agent/control.py``, which re-exports it); the world's
    and the supervisor's stop rule (:func:`leader_goal`) work it out from the truth.
    """
    tx, ty = target
    near = []
    for sx, sy in sources:
        d = norm_one(tx - sx, ty - sy)
        if d < 2.0 * clearance:
            near.append((sx, sy, d))
    if not any(d < clearance for _, _, d in near):
        return (tx, ty)
    candidates = []
    for sx, sy, d in near:
        if d > 0.0:
            candidates.append((sx + clearance * (tx - sx) / d, sy + clearance * (ty - sy) / d))
        else:
            candidates.append((sx - clearance, sy))
    for a in range(len(near)):
        ax, ay, _ = near[a]
        for b in range(a + 1, len(near)):
            bx, by, _ = near[b]
            d = norm_one(bx - ax, by - ay)
            if 0.0 < d < 2.0 * clearance:
                half = math.sqrt(clearance * clearance - (d / 2.0) * (d / 2.0))
                mx, my = (ax + bx) / 2.0, (ay + by) / 2.0
                px, py = -(by - ay) / d, (bx - ax) / d
                candidates.append((mx + half * px, my + half * py))
                candidates.append((mx - half * px, my - half * py))
    best, best_d = (tx, ty), math.inf
    for cx, cy in candidates:
        if all(norm_one(cx - sx, cy - sy) >= clearance * (1.0 - 1e-12) for sx, sy, _ in near):
            d = norm_one(cx - tx, cy - ty)
            if d < best_d:
                best, best_d = (cx, cy), d
    return best


# --- formation error and the stop rule -------------------------------------------------------


def formation_errors(q: np.ndarray, offsets: np.ndarray, leader: int, alive: np.ndarray | None = None) -> np.ndarray:
    """Per-agent formation error ``|(q_i - q_leader) - (d_i - d_leader)|`` (N,) at one tick, NaN for dead agents."""
    err = norm2((q - q[leader]) - (offsets - offsets[leader]))
    if alive is not None:
        err = np.where(alive, err, np.nan)
    return err


def formation_errors_batch(q: np.ndarray, offsets: np.ndarray, leader: np.ndarray, alive: np.ndarray) -> np.ndarray:
    """(B, N) :func:`formation_errors` of B ticks, NaN for dead agents; ``q`` (B, N, 2), ``leader`` (B,) 0-based."""
    rows = np.arange(len(q))
    rel_q = q - q[rows, leader][:, None, :]
    rel_d = offsets[None, :, :] - offsets[leader][:, None, :]
    err = norm2(rel_q - rel_d)
    return np.where(alive, err, np.nan)


def arrived(q_leader: np.ndarray, target: np.ndarray, tolerance: float) -> bool:
    """The leader is within ``tolerance`` of the target."""
    return bool(norm2(np.asarray(q_leader) - np.asarray(target)) <= tolerance)


def leader_goal(scenario: Scenario, form: Formation, q: np.ndarray, alive: np.ndarray, leader: int) -> np.ndarray:
    """The point the leader heads for at this tick, worked out from the truth as the leader works
    it out from what it senses: the target (``paper`` law and plugin laws), or the target moved
    clear by ``rho_m`` of the obstacles and dead bodies within the leader's sensing range (``licm``
    law; see :func:`clear_goal`).  The world's and the supervisor's stop rule."""
    if scenario.control.law != "licm":
        return form.target
    bodies = q[~alive]
    sources = np.concatenate([form.obstacles, bodies]) if len(bodies) else form.obstacles
    if len(sources):
        sensed = sources[within_range(sources, q[leader][None, :], scenario.limits.sensing_range)]
    else:
        sensed = sources
    return np.array(clear_goal((float(form.target[0]), float(form.target[1])), sensed.tolist(), scenario.gains.rho_m))


GOAL_REACH = 3.0  # clear_goal's answer is within this many clearances of the target (see stop_rule)


def stop_rule(scenario: Scenario, form: Formation, q: np.ndarray, alive: np.ndarray, leader: int) -> bool:
    """:func:`stop_reached` with the leader's goal in effect (:func:`leader_goal`) - the world's
    and the engine's stop rule.

    The goal is only worked out when the leader is near enough the target to be within the arrival
    tolerance of any goal :func:`clear_goal` can return: a radial projection lies within one
    clearance of the target, the crossing of two circles around sources within two clearances of
    it within three, so no goal is further than ``GOAL_REACH`` clearances (the ``paper`` law's is
    the target itself).  Farther away the answer is False either way; the goal's cost (sensing the
    obstacles and bodies, the candidates) is then not paid on every tick of the way."""
    stop = scenario.stop
    reach = stop.arrival_tolerance + (0.0 if scenario.control.law != "licm" else GOAL_REACH * scenario.gains.rho_m)
    lx, ly = q[leader].tolist()
    tx, ty = form.target.tolist()
    if norm_one(lx - tx, ly - ty) > reach * (1.0 + 1e-9) + 1e-12:
        return False
    goal = leader_goal(scenario, form, q, alive, leader)
    return stop_reached(q, form, leader, alive, stop.arrival_tolerance, stop.formation_tolerance, goal)


def stop_reached(
    q: np.ndarray, form: Formation, leader: int, alive: np.ndarray, arrival_tolerance: float, formation_tolerance: float,
    goal: np.ndarray | None = None,
) -> bool:
    """Arrived and settled: the leader within tolerance of its goal (default: the target) and the
    formation of the live agents within tolerance."""
    if not arrived(q[leader], form.target if goal is None else goal, arrival_tolerance):
        return False
    errors = formation_errors(q, form.offsets, leader, alive)
    return bool(np.nanmax(errors) <= formation_tolerance) if np.any(alive) else True


# --- contacts --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Proximity:
    """Closest approaches at one tick (inf where there is nothing to compare)."""

    min_obstacle_distance: float
    min_agent_distance: float
    obstacle_hits: list[tuple[int, int, float]]  # (agent, obstacle, distance) closer than the bodies allow
    agent_hits: list[tuple[int, int, float]]  # (agent, agent, distance), i < j


def brute_force_contacts(n: int, m: int) -> bool:
    """Whether :func:`proximity` (and the supervisor's batches) compare all pairs rather than build k-d trees."""
    return n * max(n, m) <= 4096  # brute force beats building trees for a few agents


def proximity(
    q: np.ndarray,
    obstacles: np.ndarray,
    agent_radius: float,
    obstacle_radius: float,
    obstacle_tree: Any = None,  # scipy.spatial.cKDTree of the obstacles, imported only when needed
) -> Proximity:
    """Nearest distances and contacts between agents and obstacles and among agents.

    A contact is an agent-obstacle distance below ``agent_radius + obstacle_radius`` or an
    agent-agent distance below ``2 * agent_radius``.  Uses k-d trees, O(N log N).
    """
    n = len(q)
    obstacle_hits: list[tuple[int, int, float]] = []
    agent_hits: list[tuple[int, int, float]] = []
    min_obs = min_agent = float("inf")
    small = brute_force_contacts(n, len(obstacles))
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


@dataclass
class BatchContacts:
    """Closest approaches and new contacts over a batch of ticks (see :func:`batch_contacts`)."""

    min_obstacle: float
    min_agent: float
    new: list[tuple[int, str, int, int, float]]  # (row, "agent" | "obstacle", i, j, distance), in event order
    last_obstacle: np.ndarray  # (N, M) bool: contacts at the batch's last tick, carried into the next batch
    last_agent: np.ndarray  # (P,) bool over the pairs i < j of np.triu_indices(N, 1)


def _began(hit: np.ndarray, prev: np.ndarray) -> np.ndarray:
    """(B, ...) contacts that hold at a row and did not at the row before (``prev`` before row 0)."""
    new = hit.copy()
    new[0] &= ~prev
    new[1:] &= ~hit[:-1]
    return new


@functools.lru_cache(maxsize=8)
def agent_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Agent pairs i < j in (i, j) order."""
    return np.triu_indices(n, k=1)


def batch_contacts(q: np.ndarray, obstacles: np.ndarray, agent_radius: float, obstacle_radius: float,
                   prev_obstacle: np.ndarray, prev_agent: np.ndarray) -> BatchContacts:
    """:func:`proximity`'s brute-force branch over a (B, N, 2) batch of poses.

    Distances are the same IEEE operations as there (``norm2`` of the differences, agent pairs
    i < j only), so minima and contact distances are bit for bit those of the per-tick computation.
    A contact is new at a tick where it holds and did not at the tick before (``prev_*``: the tick
    before the batch).  Per tick, new agent-agent contacts come before agent-obstacle ones, each
    by (i, j), as the sorted ``("agent" | "obstacle", i, j)`` keys of the per-tick accounting did.
    """
    n = q.shape[1]
    min_obs = min_agent = math.inf
    found: list[tuple[int, int, str, int, int, float]] = []  # (row, kind order, kind, i, j, distance)
    last_obs, last_ag = prev_obstacle, prev_agent
    if len(obstacles):
        d = norm2(q[:, :, None, :] - obstacles[None, None, :, :])
        min_obs = float(d.min())
        hit = d < agent_radius + obstacle_radius
        if hit.any() or prev_obstacle.any():  # contacts are rare: most batches stop here
            rows, i, j = np.nonzero(_began(hit, prev_obstacle))
            found += [(r, 1, "obstacle", a, o, float(d[r, a, o])) for r, a, o in zip(rows.tolist(), i.tolist(), j.tolist())]
        last_obs = hit[-1]
    if n > 1:
        pi, pj = agent_pairs(n)
        d = norm2(q[:, pi] - q[:, pj])
        min_agent = float(d.min())
        hit = d < 2.0 * agent_radius
        if hit.any() or prev_agent.any():
            rows, k = np.nonzero(_began(hit, prev_agent))
            found += [(r, 0, "agent", int(pi[p]), int(pj[p]), float(d[r, p])) for r, p in zip(rows.tolist(), k.tolist())]
        last_ag = hit[-1]
    found.sort(key=lambda c: c[:2])  # stable: (i, j) order stays within a tick and kind
    return BatchContacts(min_obs, min_agent, [(r, kind, i, j, dist) for r, _, kind, i, j, dist in found], last_obs, last_ag)
