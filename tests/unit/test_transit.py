"""The formation keeps its shape on the way (the ``licm`` law) and the metrics show it; the paper's
literal law stays selectable and reproduces its own behaviour.  In-process engine runs through the
same run writer as ``up`` (the e2e tests check that ``up`` reports the same figures)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from licm_swarm.agent.control import clear_goal, velocity_estimate
from licm_swarm.scenarios import resolve
from licm_swarm.supervisor.sim import run_sim

PAPER = ["triangle", "square", "hexagon"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("transit")
    out = {}
    for law in ("licm", "paper"):
        for shape in PAPER:
            run_dir = root / f"{law}-{shape}"
            run_sim(resolve(shape, overrides=[f"control.law={law}"]), run_dir, plots=False, echo=lambda *_: None)
            out[law, shape] = (json.loads((run_dir / "metrics.json").read_text()), np.load(run_dir / "trajectory.npz"))
    return out


@pytest.mark.parametrize("shape", PAPER)
def test_the_default_law_keeps_the_formation_in_transit(runs, shape):
    m, _ = runs["licm", shape]
    assert m["arrived"] and m["reason"] == "arrived" and m["ticks"] <= 800
    assert m["transit_window"] == [60, m["ticks"]]
    assert m["transit_formation_error_max"] <= 0.15
    assert m["transit_formation_error_rms"] <= 0.2
    assert m["collisions"] == 0 and m["min_obstacle_clearance"] >= 0.1
    assert m["apf_active_agent_ticks"] > 0  # the formation did pass its obstacles


@pytest.mark.parametrize("shape, arrival", [("triangle", 291), ("square", 290), ("hexagon", 357)])
def test_the_paper_law_reproduces_its_behaviour_and_the_transit_metric_shows_it(runs, shape, arrival):
    m, _ = runs["paper", shape]
    # the figures of the law before the licm departures (docs/law.md)
    assert m["arrived"] and m["ticks"] == arrival
    assert m["formation_error_max"] <= 0.05  # the final error looks perfect ...
    assert m["transit_formation_error_max"] > 0.6  # ... the transit error does not
    assert m["transit_formation_error_max"] > 4 * runs["licm", shape][0]["transit_formation_error_max"]


@pytest.mark.parametrize("shape", PAPER)
def test_per_tick_arrays_agree_with_the_metrics(runs, shape):
    m, z = runs["licm", shape]
    k = len(z["tick"])
    assert z["formation_error"].shape == (k,) and z["leader_distance"].shape == (k,) and z["goal"].shape == (k, 2)
    window = z["tick"] >= 60
    assert math.isclose(float(z["formation_error"][window].max()), m["transit_formation_error_max"], rel_tol=1e-12)
    assert math.isclose(float(z["leader_distance"][-1]), m["final_goal_distance"], rel_tol=1e-12)
    assert int(z["apf_active"].sum()) == m["apf_active_agent_ticks"]
    # the leader's distance, recomputed from the poses
    rows = np.arange(k)
    d = np.hypot(*(z["q"][rows, z["leader"]] - z["goal"]).T)
    np.testing.assert_allclose(z["leader_distance"], d, rtol=0, atol=1e-12)


def test_clear_goal_hand_values():
    # nothing within rho_m: the target itself
    assert clear_goal((14.0, 14.0), [(15.0, 16.0)], 1.0) == (14.0, 14.0)
    # one body 0.5 below the target: pushed up to distance 1 from the body
    gx, gy = clear_goal((0.0, 0.0), [(0.0, -0.5)], 1.0)
    assert (gx, gy) == pytest.approx((0.0, 0.5), abs=1e-15)
    # a body exactly on the target: the goal moves by rho_m towards -x
    assert clear_goal((2.0, 3.0), [(2.0, 3.0)], 1.0) == (1.0, 3.0)
    # two bodies left and right of the target, 1.2 apart: the radial projections fall inside the
    # other disk, the nearest clear point is a crossing of the two circles, 0.8 above or below
    g = clear_goal((0.0, 0.1), [(-0.6, 0.0), (0.6, 0.0)], 1.0)
    assert g == pytest.approx((0.0, 0.8), abs=1e-12)
    for bx, by in [(-0.6, 0.0), (0.6, 0.0)]:
        assert math.hypot(g[0] - bx, g[1] - by) >= 1.0 - 1e-12


def test_velocity_estimate_from_received_broadcasts():
    assert velocity_estimate([], 2, 1.0) is None
    assert velocity_estimate([(5, 1.0, 1.0)], 2, 1.0) is None
    # the oldest broadcast within the window
    assert velocity_estimate([(3, 0.0, 0.0), (4, 0.1, 0.0), (5, 0.3, 0.2)], 2, 1.0) == pytest.approx((0.15, 0.1))
    # a gap longer than the window: no estimate rather than a wrong one
    assert velocity_estimate([(1, 0.0, 0.0), (5, 0.3, 0.2)], 2, 1.0) is None
    # ticks of dt = 0.5
    assert velocity_estimate([(4, 0.0, 0.0), (5, 0.1, 0.0)], 2, 0.5) == pytest.approx((0.2, 0.0))
