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
    if scenario.control.law != "licm" or not len(q):  # only licm moves the goal clear of bodies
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


# --- oscillation -----------------------------------------------------------------------------
# A step "reverses" when it turns by more than 120 degrees from the agent's step before it while
# both are longer than half of v_max dt: the signature of a discrete-time loop overshooting back
# and forth (a period-2 cycle), not of a turn, of a stop or of an obstacle's slow push.
REVERSAL_SPEED = 0.5  # share of v_max
REVERSAL_COS = -0.5  # cos 120 degrees
# the run's verdict: an agent whose steps reverse in this share of the last OSCILLATION_WINDOW ticks is
# oscillating; so is one that moved at over REVERSAL_SPEED of v_max on average over them but got less
# than WANDER_NET of that distance away from where it was (ringing slower than period 2, as under loss and delay)
OSCILLATION_WINDOW = 50
OSCILLATION_SHARE = 0.25
WANDER_NET = 0.25


def step_reversals(q: np.ndarray, alive: np.ndarray, step_limit: float) -> np.ndarray:
    """(B - 2, N) bool: row r says whether the steps q[r] -> q[r+1] -> q[r+2] reverse (see above),
    seen at tick r + 2; ``q`` (B, N, 2) consecutive poses, ``alive`` (B, N), ``step_limit`` v_max dt."""
    if len(q) < 3:
        return np.zeros((0, q.shape[1]), dtype=bool)
    s = np.diff(q, axis=0)
    a, b = s[:-1], s[1:]
    la, lb = geometry.norm2(a), geometry.norm2(b)
    fast = (la >= REVERSAL_SPEED * step_limit) & (lb >= REVERSAL_SPEED * step_limit)
    turned = (a * b).sum(axis=-1) < REVERSAL_COS * la * lb
    return fast & turned & alive[:-2] & alive[1:-1] & alive[2:]


def oscillation(q: np.ndarray, alive: np.ndarray, v_max: float, dt: float) -> dict[str, object]:
    """The oscillation figures of a whole run: per agent the share of its ticks whose step reversed
    (``chatter``) and its control effort sum |u| dt (the distance its commands asked for; the world
    applies them saturated, so it is the path length unless a command was clipped), and the agents
    oscillating over the last ``OSCILLATION_WINDOW`` ticks (the verdict's ``oscillating``)."""
    n = q.shape[1]
    rev = step_reversals(q, alive, v_max * dt)
    live = alive[:-2] & alive[1:-1] & alive[2:] if len(q) >= 3 else np.zeros((0, n), dtype=bool)
    count = live.sum(axis=0)
    share = np.where(count > 0, rev.sum(axis=0) / np.maximum(count, 1), 0.0)
    tail, tail_live = rev[-OSCILLATION_WINDOW:], live[-OSCILLATION_WINDOW:]
    tail_share = np.where(tail_live.sum(axis=0) > 0, tail.sum(axis=0) / np.maximum(tail_live.sum(axis=0), 1), 0.0)
    full = len(tail) >= OSCILLATION_WINDOW
    steps = geometry.norm2(np.diff(q, axis=0)) if len(q) > 1 else np.zeros((0, n))
    last = q[-OSCILLATION_WINDOW - 1:]
    path = steps[-OSCILLATION_WINDOW:].sum(axis=0)
    net = geometry.norm2(last[-1] - last[0]) if len(last) else np.zeros(n)
    wandering = (path >= REVERSAL_SPEED * v_max * dt * OSCILLATION_WINDOW) & (net < WANDER_NET * path)
    if len(alive) > OSCILLATION_WINDOW:
        wandering &= alive[-OSCILLATION_WINDOW - 1:].all(axis=0)
    oscillating = [i + 1 for i in np.flatnonzero(full & ((tail_share >= OSCILLATION_SHARE) | wandering) & alive[-1]).tolist()]
    effort = steps.sum(axis=0)
    return {
        "chatter": {str(i + 1): round(float(v), 6) for i, v in enumerate(share)},
        "chatter_max": round(float(share.max()), 6) if n else 0.0,
        "control_effort": {str(i + 1): float(v) for i, v in enumerate(effort)},
        "oscillating": oscillating,
        "oscillating_share": {str(i): round(float(tail_share[i - 1]), 6) for i in oscillating},
    }


def verdict(metrics: dict[str, object]) -> str:
    """Why a run that ended did not arrive, in a line: its reason, and an oscillation when there was one."""
    reason = str(metrics.get("reason"))
    oscillating = metrics.get("oscillating") or []
    if not oscillating or not isinstance(oscillating, list):
        return reason
    shares = metrics.get("oscillating_share") or {}
    worst = max(float(v) for v in shares.values()) if isinstance(shares, dict) and shares else 0.0
    who = ", ".join(str(i) for i in oscillating[:8]) + (" ..." if len(oscillating) > 8 else "")
    if worst >= OSCILLATION_SHARE:
        return (f"oscillating ({reason}): agent{'s' if len(oscillating) > 1 else ''} {who} reversed their step in up to "
                f"{worst:.0%} of the last {OSCILLATION_WINDOW} ticks")
    return (f"oscillating ({reason}): agent{'s' if len(oscillating) > 1 else ''} {who} kept moving at speed over the last "
            f"{OSCILLATION_WINDOW} ticks without settling")
