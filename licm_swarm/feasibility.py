"""Configurations that cannot work, said at the start of a run (pure: a scenario in, lines out).

An agent drops a neighbour whose newest pose is older than ``channel.stale_after`` ticks.  A delay
longer than that makes every neighbour stale on arrival: the followers see nobody, stop, and the
formation falls apart.  Loss so high that a neighbour is regularly unheard for a whole staleness
window has the same effect in bursts.  Neither is an error (it may be the point of a study), but
the user hears about it before the run, and the run's ``arrived`` says what came of it.

Where the agents start and where the leader goes (:func:`placement_warnings`): a start in contact
with an obstacle or another agent counts a collision at tick 0, a start within ``rho_m`` of an
obstacle is pushed from the first tick, a target within ``rho_m`` of an obstacle holds the leader
off it.  Those are warnings; a target inside an obstacle's body (:func:`unreachable_target`) can
never be reached and is refused.
"""

from __future__ import annotations

import math

import numpy as np

from licm_swarm.config import Scenario

# a neighbour unheard for a whole staleness window in at least this share of windows
STALE_SHARE = 0.01


def _delay_ticks(ticks: int, ms: float, scenario: Scenario) -> int:
    if scenario.clock.mode == "realtime" and ms > 0:
        return max(ticks, math.ceil(ms * scenario.clock.rate_hz / 1000.0 - 1e-9))
    return ticks


def warnings(scenario: Scenario) -> list[str]:
    """One line per way the scenario's channel keeps neighbours from ever being fresh."""
    stale = scenario.channel.stale_after
    out = []
    delays = [("channel.delay", scenario.channel.delay, scenario.channel.jitter)]
    for i, f in enumerate(scenario.faults):
        if f.kind == "delay":
            delays.append((f"faults[{i}] (delay from tick {f.start})", _delay_ticks(f.ticks, f.ms, scenario) + scenario.channel.delay,
                           _delay_ticks(f.jitter, f.jitter_ms, scenario) + scenario.channel.jitter))
    for name, delay, jitter in delays:
        if delay > stale:
            out.append(f"warning: {name}: a delay of {delay} ticks is more than channel.stale_after = {stale}: every "
                       "neighbour's pose arrives stale, the agents ignore each other and the formation falls apart")
        elif delay + jitter > stale:
            out.append(f"warning: {name}: delay {delay} + jitter up to {jitter} ticks exceeds channel.stale_after = {stale}: "
                       "some poses arrive stale and are ignored")
    losses = [("channel.loss", scenario.channel.loss)] + [
        (f"faults[{i}] (loss from tick {f.start})", f.p) for i, f in enumerate(scenario.faults) if f.kind == "loss"
    ]
    # a neighbour is fresh while one of the broadcasts sent in the last stale_after - delay + 1 ticks came through
    window = max(stale - scenario.channel.delay + 1, 1)
    for name, p in losses:
        if p >= 1.0:
            out.append(f"warning: {name}: loss 1 delivers nothing: the agents never hear each other")
        elif p > 0 and p**window >= STALE_SHARE:
            out.append(f"warning: {name}: with loss {p:g} a neighbour goes unheard for the {window} ticks that keep it fresh "
                       f"(channel.stale_after {stale}, delay {scenario.channel.delay}) in {p**window:.1%} of windows: "
                       "agents often act without it")
    return out


# -- where the agents start and where the leader goes ---------------------------------------------
# (the scenario's geometry only: the graph and the gains are for another function)

# at most this many lines of one kind: a generated swarm among many obstacles would print thousands
PLACEMENT_LINES = 5


def _nearest_obstacles(points: np.ndarray, obstacles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each point its nearest obstacle: (index (P,), distance (P,)); in chunks, for 100,000 agents."""
    index = np.zeros(len(points), dtype=np.int64)
    dist = np.full(len(points), math.inf)
    for start in range(0, len(points), 4096):
        d = np.hypot(*(points[start:start + 4096, None, :] - obstacles[None, :, :]).transpose(2, 0, 1))
        index[start:start + 4096] = d.argmin(axis=1)
        dist[start:start + 4096] = d.min(axis=1)
    return index, dist


def _limited(lines: list[str], what: str) -> list[str]:
    if len(lines) <= PLACEMENT_LINES:
        return lines
    return [*lines[:PLACEMENT_LINES], f"warning: ... and {len(lines) - PLACEMENT_LINES} more {what}"]


def placement_warnings(scenario: Scenario) -> list[str]:
    """One line per start or target that works against the run: an agent that starts in contact with an
    obstacle (a collision is counted at tick 0) or within its action distance rho_m (the repulsion acts
    from the first tick), two agents that start in contact, a target within rho_m of an obstacle (the
    leader is held off it: the licm law moves its goal rho_m clear, the paper law's repulsion balances
    the attraction short of it).  A target that can never be reached is :func:`unreachable_target`'s to refuse."""
    lim, rho_m = scenario.limits, scenario.gains.rho_m
    obstacles = np.array(scenario.environment.obstacles, dtype=float).reshape(-1, 2)
    starts = np.array(scenario.agents.initial, dtype=float)[:, :2]
    contact = lim.agent_radius + lim.obstacle_radius
    out: list[str] = []
    if len(obstacles):
        index, dist = _nearest_obstacles(starts, obstacles)
        touching = [f"warning: agent {i + 1} starts {dist[i]:.3g} from obstacle {index[i] + 1} {_xy(obstacles[index[i]])}, within the "
                    f"collision distance {contact:g} (limits.agent_radius + limits.obstacle_radius): a collision is counted at tick 0"
                    for i in np.flatnonzero(dist < contact).tolist()]
        near = [f"warning: agent {i + 1} starts {dist[i]:.3g} from obstacle {index[i] + 1} {_xy(obstacles[index[i]])}, within its "
                f"action distance gains.rho_m = {rho_m:g}: the repulsion pushes it from the first tick"
                for i in np.flatnonzero((dist >= contact) & (dist < rho_m)).tolist()]
        out += _limited(touching, "agents in contact with an obstacle") + _limited(near, "agents within rho_m of an obstacle")
        target = np.array(scenario.environment.target, dtype=float)
        d = np.hypot(*(obstacles - target).T)
        for j in np.flatnonzero((d >= contact) & (d < rho_m)).tolist():
            out.append(f"warning: environment.target {_xy(target)} is {d[j]:.3g} from obstacle {j + 1} {_xy(obstacles[j])}, within "
                       f"gains.rho_m = {rho_m:g}: the leader is held off the target ("
                       + ("the licm law moves its goal rho_m clear of the obstacle: the run arrives there, not at the target)"
                          if scenario.control.law == "licm" else
                          "the paper law's repulsion stops it short of the target: the run may never arrive)"))
    if 1 < len(starts) <= 20_000:  # pairwise: (N, N) distances
        gap = np.hypot(*(starts[:, None, :] - starts[None, :, :]).transpose(2, 0, 1))
        first, second = np.nonzero(np.triu(gap < 2 * lim.agent_radius, k=1))
        out += _limited([f"warning: agents {a + 1} and {b + 1} start {gap[a, b]:.3g} apart, within the collision distance "
                         f"{2 * lim.agent_radius:g} (2 limits.agent_radius): a collision is counted at tick 0"
                         for a, b in zip(first.tolist(), second.tolist())], "pairs of agents in contact")
    return out


def unreachable_target(scenario: Scenario) -> str | None:
    """Why the target can never be reached (None if it can): it lies inside an obstacle's body, i.e. the
    leader's body cannot be at the target without overlapping the obstacle's."""
    lim = scenario.limits
    obstacles = np.array(scenario.environment.obstacles, dtype=float).reshape(-1, 2)
    if not len(obstacles):
        return None
    target = np.array(scenario.environment.target, dtype=float)
    d = np.hypot(*(obstacles - target).T)
    j = int(d.argmin())
    contact = lim.agent_radius + lim.obstacle_radius
    if d[j] >= contact:
        return None
    return (f"environment.target {_xy(target)} is {d[j]:.3g} from obstacle {j + 1} {_xy(obstacles[j])}, inside its body "
            f"(limits.agent_radius + limits.obstacle_radius = {contact:g}): the leader can never reach it; move the target")


def _xy(p: np.ndarray) -> str:
    return f"({p[0]:g}, {p[1]:g})"
