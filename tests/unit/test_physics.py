"""The world's physics (world/physics.py): integration, speed limit, contacts, errors, arrival."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from licm_swarm.world.physics import arrived, formation_errors, proximity, single_integrator, step, within_range


def test_single_integrator_velocity_is_the_command():
    u = np.array([[0.1, -0.2]])
    np.testing.assert_array_equal(single_integrator(np.zeros((1, 2)), u), u)


def test_step_integrates_slow_commands():
    # q + dt * u with |u| <= v_max: (1, 2) + 1 * (0.03, -0.04) = (1.03, 1.96)
    q = np.array([[1.0, 2.0], [0.0, 0.0]])
    u = np.array([[0.03, -0.04], [0.0, 0.0]])
    np.testing.assert_allclose(step(q, u, 1.0, 0.1), [[1.03, 1.96], [0.0, 0.0]], rtol=0, atol=1e-15)


def test_step_enforces_v_max_and_uses_dt():
    # u = (3, 4) (speed 5) capped to v_max 0.1 -> (0.06, 0.08); dt = 2 -> displacement (0.12, 0.16)
    q = np.array([[1.0, 1.0]])
    np.testing.assert_allclose(step(q, np.array([[3.0, 4.0]]), 2.0, 0.1), [[1.12, 1.16]], atol=1e-15)
    np.testing.assert_allclose(step(q, np.array([[3.0, 4.0]]), 1.0, 0.1), [[1.06, 1.08]], atol=1e-15)


@pytest.mark.parametrize(
    "u",
    [
        [1e6, -1e6],
        [np.nan, np.nan],
        [np.inf, -np.inf],
        [np.inf, 1.0],
        [np.nan, 5.0],
        [1e300, 1e300],
        [-7.0, 0.0],
    ],
)
def test_step_never_moves_faster_than_v_max(u):
    q = np.array([[2.0, -3.0]])
    for dt in (0.5, 1.0, 3.0):
        nxt = step(q, np.array([u], dtype=float), dt, 0.1)
        assert np.all(np.isfinite(nxt))
        assert math.hypot(*(nxt[0] - q[0])) <= dt * 0.1 * (1 + 1e-12)


def test_step_random_commands_respect_v_max():
    rng = np.random.default_rng(3)
    q = rng.uniform(-10, 10, size=(200, 2))
    u = rng.normal(scale=rng.choice([1e-3, 1.0, 1e4], size=(200, 1)), size=(200, 2))
    nxt = step(q, u, 1.0, 0.25)
    assert np.all(np.hypot(*(nxt - q).T) <= 0.25 * (1 + 1e-12))
    slow = np.hypot(*u.T) <= 0.25
    np.testing.assert_allclose(nxt[slow], q[slow] + u[slow], atol=1e-12)


def test_frozen_agents_do_not_move():
    q = np.array([[0.0, 0.0], [5.0, 5.0], [1.0, -1.0]])
    u = np.array([[0.05, 0.0], [0.05, 0.05], [1.0, 1.0]])
    moving = np.array([True, False, False])
    nxt = step(q, u, 1.0, 0.1, moving)
    np.testing.assert_array_equal(nxt[1:], q[1:])
    np.testing.assert_allclose(nxt[0], [0.05, 0.0], atol=1e-15)


def test_within_range_inclusive_boundary():
    a = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 1.0]])
    b = np.array([[3.0, 4.0], [3.0, 4.1], [1.0, 1.0]])
    np.testing.assert_array_equal(within_range(a, b, 5.0), [True, False, True])


def test_proximity_finds_contacts_and_minima():
    # agents: 0 at (0,0), 1 at (0.15, 0), 2 at (5, 5); obstacles (0, 0.05), (10, 10).
    # agent_radius 0.1, obstacle_radius 0: agent-obstacle contact below 0.1, agent-agent below 0.2.
    # agent 0 - obstacle 0: 0.05 -> hit; agent 1 - obstacle 0: sqrt(0.15^2 + 0.05^2) = 0.158 -> no.
    # agents 0-1: 0.15 < 0.2 -> hit; others far.  min obstacle distance 0.05, min agent 0.15.
    q = np.array([[0.0, 0.0], [0.15, 0.0], [5.0, 5.0]])
    obs = np.array([[0.0, 0.05], [10.0, 10.0]])
    p = proximity(q, obs, agent_radius=0.1, obstacle_radius=0.0)
    assert p.min_obstacle_distance == pytest.approx(0.05)
    assert p.min_agent_distance == pytest.approx(0.15)
    assert [(i, j) for i, j, _ in p.obstacle_hits] == [(0, 0)]
    assert p.obstacle_hits[0][2] == pytest.approx(0.05)
    assert [(i, j) for i, j, _ in p.agent_hits] == [(0, 1)]
    assert p.agent_hits[0][2] == pytest.approx(0.15)


def test_proximity_obstacle_radius_and_several_hits():
    # obstacle radius 0.5 + agent radius 0.1 = 0.6: agent 0 at (0,0) touches obstacles at
    # (0.5, 0) and (0, -0.55) but not (0.7, 0); agent 1 at (3, 0) is 0.8 from (3.8, 0): no.
    q = np.array([[0.0, 0.0], [3.0, 0.0]])
    obs = np.array([[0.5, 0.0], [0.0, -0.55], [0.7, 0.0], [3.8, 0.0]])
    p = proximity(q, obs, agent_radius=0.1, obstacle_radius=0.5)
    assert sorted((i, j) for i, j, _ in p.obstacle_hits) == [(0, 0), (0, 1)]
    assert p.min_obstacle_distance == pytest.approx(0.5)
    assert p.min_agent_distance == pytest.approx(3.0)
    assert p.agent_hits == []


def test_proximity_no_contacts():
    q = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]])
    obs = np.array([[4.0, 3.0]])
    p = proximity(q, obs, agent_radius=0.1, obstacle_radius=0.0)
    # nearest obstacle: agent (1,0) to (4,3) = sqrt(18); (0,2) to (4,3) = sqrt(17) -> sqrt(17)
    assert p.min_obstacle_distance == pytest.approx(math.sqrt(17.0))
    assert p.min_agent_distance == pytest.approx(1.0)
    assert p.obstacle_hits == [] and p.agent_hits == []


def test_proximity_agent_pairs_sorted_i_lt_j():
    # three agents in a cluster: all three pairs closer than 2 * 0.1 = 0.2
    q = np.array([[0.1, 0.0], [0.0, 0.0], [0.0, 0.1]])
    p = proximity(q, np.zeros((0, 2)), agent_radius=0.1, obstacle_radius=0.0)
    assert [(i, j) for i, j, _ in p.agent_hits] == [(0, 1), (0, 2), (1, 2)]
    d = {(i, j): dist for i, j, dist in p.agent_hits}
    assert d[(0, 2)] == pytest.approx(math.sqrt(0.02))
    assert p.min_obstacle_distance == math.inf


def test_proximity_single_agent_and_tree_reuse():
    obs = np.array([[0.0, 1.5], [4.0, 3.0]])
    q = np.array([[0.0, 1.45]])
    p = proximity(q, obs, agent_radius=0.1, obstacle_radius=0.0)
    assert p.min_agent_distance == math.inf and p.agent_hits == []
    p2 = proximity(q, obs, 0.1, 0.0, obstacle_tree=cKDTree(obs))
    assert p2 == p
    assert [(i, j) for i, j, _ in p.obstacle_hits] == [(0, 0)]


TRI_D = np.array([[-1.5, 1.5], [-1.5, -1.5], [0.0, 0.0]])


def test_formation_errors_zero_in_formation():
    q = np.array([3.0, -2.0]) + TRI_D
    np.testing.assert_array_equal(formation_errors(q, TRI_D, leader=2), [0.0, 0.0, 0.0])


def test_formation_errors_hand_value():
    # agent 0 displaced by (0.3, 0.4) -> error 0.5; others 0
    q = np.array([3.0, -2.0]) + TRI_D
    q[0] += (0.3, 0.4)
    np.testing.assert_allclose(formation_errors(q, TRI_D, leader=2), [0.5, 0.0, 0.0], atol=1e-14)
    # moving the leader by (0, 1) instead: both followers are off by 1, the leader by 0
    q = np.array([3.0, -2.0]) + TRI_D
    q[2] += (0.0, 1.0)
    np.testing.assert_allclose(formation_errors(q, TRI_D, leader=2), [1.0, 1.0, 0.0], atol=1e-14)


def test_formation_errors_dead_agents_are_nan_and_leader_offset_is_relative():
    q = np.array([3.0, -2.0]) + TRI_D
    err = formation_errors(q, TRI_D, leader=2, alive=np.array([True, False, True]))
    assert math.isnan(err[1]) and err[0] == 0.0 and err[2] == 0.0
    # offsets need not put the leader at (0,0): only differences count
    shifted = TRI_D + (7.0, 7.0)
    np.testing.assert_allclose(formation_errors(q, shifted, leader=2), [0.0, 0.0, 0.0], atol=1e-14)
    # a new leader (agent 0): errors measured from agent 0
    np.testing.assert_allclose(formation_errors(q, TRI_D, leader=0), [0.0, 0.0, 0.0], atol=1e-14)


def test_arrived():
    t = np.array([14.0, 14.0])
    assert arrived(np.array([14.0, 14.05]), t, 0.1) is True
    assert arrived(np.array([14.0, 14.2]), t, 0.1) is False
    # exactly on the tolerance (a 3-4-5 triangle in binary fractions: 0.375, 0.5 -> 0.625): inclusive
    assert arrived(np.array([14.375, 14.5]), t, 0.625) is True
    assert arrived(np.array([14.375, 14.5]), t, 0.624) is False
    assert arrived(np.array([-4.0, -2.0]), t, 0.1) is False


def test_step_one_is_step_bit_for_bit():
    """The agent's plain-float prediction and the world's batch integration give the same bits."""
    from licm_swarm.world.physics import step, step_one

    rng = np.random.default_rng(7)
    q = rng.normal(0, 10, size=(500, 2))
    u = np.concatenate([rng.normal(0, 0.05, size=(250, 2)), rng.normal(0, 5, size=(245, 2)),
                        [[np.nan, 1.0], [np.inf, 0.0], [1e200, -1e200], [0.0, 0.0], [0.1, 0.0]]])
    batch = step(q, u, 0.7, 0.1, np.ones(500, dtype=bool))
    single = np.array([step_one(qx, qy, ux, uy, 0.7, 0.1) for (qx, qy), (ux, uy) in zip(q.tolist(), u.tolist())])
    assert batch.tobytes() == single.tobytes()
