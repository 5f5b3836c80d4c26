"""In-process engine steps/s: a polygon formation moving through seeded random obstacles.

The obstacles are scattered on the tracks the agents sweep during the timed steps (taken from an
obstacle-free run), never within 1.2 of a start, so the generator keeps the formation where it is
and the agents do meet obstacles: the figures
include how many agents came within ``rho_m`` of one and how many SRM kicks fired.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from licm_swarm import engine
from licm_swarm.config import Scenario, validate
from licm_swarm.scenarios import DEFAULT_START, PAPER_TARGET, generated_scenario_data

START_CLEARANCE = 1.2  # the generator backs the formation off unless every start is this far from obstacles


def far_target(n: int, steps: int, spacing: float = 1.5) -> tuple[float, float]:
    """A target in the paper's direction (start -> (14, 14)), far enough that the leader travels at
    full speed through all ``steps`` (the generator centres the polygon on the start, so for large
    ``n`` the paper's target lies inside the ring and the formation would hardly move)."""
    start = np.array(DEFAULT_START)
    direction = np.array(PAPER_TARGET) - start
    direction /= np.linalg.norm(direction)
    radius = spacing / (2.0 * math.sin(math.pi / n))
    distance = max(float(np.linalg.norm(np.array(PAPER_TARGET) - start)), radius + 0.1 * steps + 10.0)
    x, y = start + distance * direction
    return float(x), float(y)


def obstacle_scenario(n: int, steps: int, seed: int = 0, per_agent: float = 1.0) -> Scenario:
    """Polygon of ``n`` agents with about ``per_agent * n`` seeded obstacles on the tracks of its first ``steps`` ticks.

    The tracks come from an obstacle-free run of the same formation; each obstacle sits within 0.3
    of a random point of those tracks that lies clear of every start (none within 1.2 of a start).
    """
    target = far_target(n, steps)
    free = generated_scenario_data("polygon", n, seed=seed, obstacles=[], target=target)
    q0 = np.array([p[:2] for p in free["agents"]["initial"]], dtype=float)
    eng = engine.Engine(validate(free, "bench polygon (free)"))
    track = [eng.q]
    for _ in range(steps):
        eng.step()
        track.append(eng.q)
    tracks = np.stack(track).reshape(-1, 2)  # (steps + 1) * n points the agents pass through
    # only points clear of every start can hold an obstacle (the generator's rule); far down a long
    # ring, consensus has not told the agents yet that the leader moved, so many never get there
    start_tree = cKDTree(q0)
    dist, _ = start_tree.query(tracks)
    eligible = tracks[dist > START_CLEARANCE + 0.35]
    rng = np.random.default_rng([seed, n, 0xB3])
    m = max(5, int(round(per_agent * n)))
    if len(eligible):
        pick = eligible[rng.integers(0, len(eligible), size=m)]
        r = 0.3 * np.sqrt(rng.uniform(0, 1, size=m))
        a = rng.uniform(-math.pi, math.pi, size=m)
        obs = pick + np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
        obs = np.unique(np.round(obs, 6), axis=0)
        obs = obs[start_tree.query(obs)[0] > START_CLEARANCE + 1e-6]
    else:
        obs = np.zeros((0, 2))
    data = generated_scenario_data("polygon", n, seed=seed, obstacles=obs.tolist(), target=target)
    q1 = np.array([p[:2] for p in data["agents"]["initial"]], dtype=float)
    assert np.array_equal(q0, q1), "the generator moved the formation: an obstacle too close to a start"
    data["name"] = f"bench-polygon-{n}"
    return validate(data, f"bench polygon {n}")


def interaction(scenario: Scenario, steps: int) -> dict:
    """What the agents met during ``steps`` ticks: agents within ``rho_m`` of an obstacle, SRM kicks."""
    eng = engine.Engine(scenario)
    rho_m = scenario.gains.rho_m
    tree = eng.obstacle_tree
    near = np.zeros(eng.form.n, dtype=bool)
    contacts = 0
    triggers = 0
    clearance = math.inf
    for _ in range(steps + 1):
        if tree is not None:
            d, _ = tree.query(eng.q, distance_upper_bound=rho_m)
            hit = np.isfinite(d)
            near |= hit
            contacts += int(hit.sum())
            if hit.any():
                clearance = min(clearance, float(d[hit].min()))
        rec = eng.step()
        triggers += int(rec.triggered.sum())
    return {"agents_near_obstacle": int(near.sum()), "agent_ticks_in_repulsion": contacts, "srm_triggers": triggers,
            "min_obstacle_distance": clearance if math.isfinite(clearance) else None}


def measure(n: int, steps: int, seed: int = 0, check: bool = True) -> dict:
    scenario = obstacle_scenario(n, steps, seed)
    rate = engine.steps_per_second(scenario, steps)
    out = {"n": n, "steps": steps, "obstacles": len(scenario.environment.obstacles), "steps_per_s": rate,
           "agent_steps_per_s": rate * n}
    if check:
        out.update(interaction(scenario, steps))
    return out
