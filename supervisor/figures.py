"""Per-tick figures of a run, worked out from the true poses (pure: numpy in, numpy out).

The run writer computes them batch by batch for ``sim`` and ``up`` alike, so the two report the
same numbers for the same trajectory:

- the formation error of the live agents (``|(q_i - q_leader) - (d_i - d_leader)|``), as the
  per-tick maximum and as the sum of squares with its count (for an rms over agent-ticks);
- the leader's goal in effect (:func:`licm_swarm.geometry.leader_goal`: the target, or with the
  ``licm`` law the target moved clear of sensed bodies) and the leader's distance to it;
- which agents feel the APF repulsion: an obstacle or a dead body within ``rho_m`` (and within
  sensing range), or another live agent within ``rho_a`` (and within radio range) - the
  condition of the control law's repulsion term under the ideal channel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from licm_swarm import geometry
from licm_swarm.config import Scenario
from licm_swarm.formation import Formation
from licm_swarm.geometry import formation_errors_batch as formation_errors


@dataclass
class TickFigures:
    """Figures of B consecutive ticks."""

    formation_error: np.ndarray  # (B,) max over live agents (NaN without live agents)
    error_sq_sum: np.ndarray  # (B,) sum over live agents of the squared error
    live: np.ndarray  # (B,) number of live agents
    goal: np.ndarray  # (B, 2) the leader's goal in effect
    leader_distance: np.ndarray  # (B,) leader to its goal
    apf_active: np.ndarray  # (B, N) bool: repulsion acts on the agent at that tick

    @classmethod
    def empty(cls, n: int) -> TickFigures:
        return cls(np.zeros(0), np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros((0, 2)), np.zeros(0), np.zeros((0, n), dtype=bool))


def apf_active(scenario: Scenario, form: Formation, q: np.ndarray, alive: np.ndarray) -> np.ndarray:
    """(N,) whether the repulsion acts on each live agent at one tick (see the module docstring)."""
    lim, gains = scenario.limits, scenario.gains
    n = len(q)
    live = np.flatnonzero(alive)
    out = np.zeros(n, dtype=bool)
    if len(live) == 0:
        return out
    sources = np.concatenate([form.obstacles, q[~alive]]) if (~alive).any() else form.obstacles
    reach_obs = min(gains.rho_m, lim.sensing_range)
    reach_agent = min(gains.rho_a, lim.rho_com)
    if len(live) * (len(sources) + len(live)) <= 250_000:
        if len(sources):
            d = geometry.norm2(q[live][:, None, :] - sources[None, :, :])
            out[live] |= ((d > 0.0) & (d <= reach_obs)).any(axis=1)
        d = geometry.norm2(q[live][:, None, :] - q[live][None, :, :])
        out[live] |= ((d > 0.0) & (d <= reach_agent)).any(axis=1)
        return out
    from scipy.spatial import cKDTree

    tree = cKDTree(q[live])
    for a, b in tree.query_pairs(reach_agent * (1 + 1e-9)):
        dist = float(geometry.norm2(q[live[a]] - q[live[b]]))
        if 0.0 < dist <= reach_agent:
            out[live[a]] = out[live[b]] = True
    if len(sources):
        for a, near in enumerate(cKDTree(sources).query_ball_point(q[live], reach_obs * (1 + 1e-9))):
            d = geometry.norm2(sources[near] - q[live[a]]) if near else np.zeros(0)
            out[live[a]] |= bool(((d > 0.0) & (d <= reach_obs)).any())
    return out


def apf_active_batch(scenario: Scenario, form: Formation, q: np.ndarray, alive: np.ndarray) -> np.ndarray:
    """(B, N) :func:`apf_active` of B ticks; one set of array operations when the batch is small."""
    b, n = alive.shape
    m = len(form.obstacles)
    if b * n * (m + n) > 2_000_000:
        return np.stack([apf_active(scenario, form, q[r], alive[r]) for r in range(b)]) if b else np.zeros((0, n), dtype=bool)
    lim, gains = scenario.limits, scenario.gains
    reach_obs = min(gains.rho_m, lim.sensing_range)
    reach_agent = min(gains.rho_a, lim.rho_com)
    d = geometry.norm2(q[:, :, None, :] - q[:, None, :, :])  # (B, N, N)
    near = (d > 0.0) & (d <= reach_agent) & alive[:, None, :]
    body = (d > 0.0) & (d <= reach_obs) & ~alive[:, None, :]  # dead bodies are obstacles (rho_m)
    active = (near | body).any(axis=2)
    if m:
        d = geometry.norm2(q[:, :, None, :] - form.obstacles[None, None, :, :])  # (B, N, M)
        active |= ((d > 0.0) & (d <= reach_obs)).any(axis=2)
    return active & alive


def goals(scenario: Scenario, form: Formation, q: np.ndarray, alive: np.ndarray, leader: np.ndarray) -> np.ndarray:
    """(B, 2) the leader's goal in effect at each of B ticks (:func:`licm_swarm.geometry.leader_goal`)."""
    goal = np.repeat(form.target[None, :], len(q), axis=0)
    if scenario.control.law == "paper" or not len(q):
        return goal
    # the goal can only move where a source lies within 2 rho_m of the target: a static obstacle
    # (then every tick is worked out) or a body (the ticks with a dead agent)
    static = len(form.obstacles) and bool((geometry.norm2(form.obstacles - form.target) < 2.0 * scenario.gains.rho_m).any())
    rows = range(len(q)) if static else np.flatnonzero((~alive).any(axis=1)).tolist()
    for r in rows:
        goal[r] = geometry.leader_goal(scenario, form, q[r], alive[r], int(leader[r]))
    return goal


def tick_figures(scenario: Scenario, form: Formation, q: np.ndarray, alive: np.ndarray, leader: np.ndarray) -> TickFigures:
    """The figures of B ticks: ``q`` (B, N, 2), ``alive`` (B, N), ``leader`` (B,) 0-based."""
    err = formation_errors(q, form.offsets, leader, alive)
    live = alive.sum(axis=1)
    with np.errstate(invalid="ignore"):
        err_max = np.where(live > 0, np.max(np.where(alive, err, -np.inf), axis=1), np.nan)
    sq = np.where(alive, err, 0.0) ** 2
    goal = goals(scenario, form, q, alive, leader)
    rows = np.arange(len(q))
    distance = geometry.norm2(q[rows, leader] - goal)
    return TickFigures(err_max, sq.sum(axis=1), live.astype(np.int64), goal, distance, apf_active_batch(scenario, form, q, alive))


def transit(scenario: Scenario, ticks: np.ndarray, figures: TickFigures) -> dict[str, object]:
    """The transit figures: formation error of the live agents from tick ``stop.transit_from`` to the
    last recorded tick (the arrival tick when the run arrived), as the max and the rms over agent-ticks."""
    start = scenario.stop.transit_from
    inside = ticks >= start
    if not inside.any():
        return {"transit_window": None, "transit_formation_error_max": None, "transit_formation_error_rms": None}
    err = figures.formation_error[inside]
    count = int(figures.live[inside].sum())
    return {
        "transit_window": [int(start), int(ticks[inside][-1])],
        "transit_formation_error_max": float(np.nanmax(err)) if np.isfinite(err).any() else None,
        "transit_formation_error_rms": float(np.sqrt(figures.error_sq_sum[inside].sum() / count)) if count else None,
    }
