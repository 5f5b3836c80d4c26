"""The pure LICM control law (agent/control.py) against hand-computed values.

Every expected number below is worked out by hand in the comment next to it; the paper's
equations are cited by number (5 attraction, 7/14 repulsion, 9 SRM, 12 consensus,
15 leader, 16 follower).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from licm_swarm.agent.control import (
    NEVER,
    ControlInputs,
    LawParams,
    SrmState,
    attraction,
    consensus,
    licm_commands,
    local_minimum,
    norm2,
    repulsion,
    saturate,
    scatter_sum,
    stress_response,
)

I64 = np.int64


def params(**kw) -> LawParams:
    # the paper's law by default: the hand values below are its equations; the licm law's own tests say so
    base = dict(epsilon=0.1, gamma=0.05, kappa=0.1, mu=0.02, k_r=1.0, rho_m=1.0, rho_a=0.6, v_max=0.1, law="paper")
    base.update(kw)
    return LawParams(**base)


def arr(rows, width=2) -> np.ndarray:
    a = np.asarray(rows, dtype=float)
    return a.reshape(-1, width) if a.size else np.zeros((0, width))


def idx(values) -> np.ndarray:
    return np.asarray(values, dtype=I64).reshape(-1)


def inputs(q, is_leader, target, nbr=(), agents=(), obs=(), vel=()) -> ControlInputs:
    """Build ControlInputs from lists of (owner, q_j, d_j - d_i) / (owner, q_j) / (owner, q_obs) / (owner, v_j)."""
    return ControlInputs(
        q=arr(q),
        is_leader=np.asarray(is_leader, dtype=bool),
        target=np.asarray(target, dtype=float),
        nbr_owner=idx([r[0] for r in nbr]),
        nbr_q=arr([r[1] for r in nbr]),
        nbr_offset_diff=arr([r[2] for r in nbr]),
        agent_owner=idx([r[0] for r in agents]),
        agent_q=arr([r[1] for r in agents]),
        obs_owner=idx([r[0] for r in obs]),
        obs_q=arr([r[1] for r in obs]),
        vel_owner=idx([r[0] for r in vel]),
        vel=arr([r[1] for r in vel]),
    )


# ------------------------------------------------------------------------------------------
# helpers: norm2, scatter_sum


def test_norm2_rows():
    # |(3, 4)| = 5, |(-5, 12)| = 13, |(0, 0)| = 0
    np.testing.assert_array_equal(norm2(arr([[3, 4], [-5, 12], [0, 0]])), [5.0, 13.0, 0.0])


def test_scatter_sum_adds_rows_by_owner():
    # owner 0: (1,2) + (3,4) = (4,6); owner 1: nothing = (0,0); owner 2: (-1, 0.5)
    out = scatter_sum(3, idx([0, 0, 2]), arr([[1, 2], [3, 4], [-1, 0.5]]))
    np.testing.assert_array_equal(out, [[4, 6], [0, 0], [-1, 0.5]])


def test_scatter_sum_empty_gives_zeros_of_batch_shape():
    out = scatter_sum(4, idx([]), arr([]))
    assert out.shape == (4, 2)
    np.testing.assert_array_equal(out, np.zeros((4, 2)))


# ------------------------------------------------------------------------------------------
# eq. (5) attraction


def test_attraction_hand_values():
    # gamma (q_t - q): 0.5 * ((14,14) - (2,4)) = 0.5 * (12,10) = (6, 5)
    # and for q = (14, 10): 0.5 * (0, 4) = (0, 2)
    f = attraction(arr([[2, 4], [14, 10]]), np.array([14.0, 14.0]), 0.5)
    np.testing.assert_allclose(f, [[6.0, 5.0], [0.0, 2.0]], rtol=0, atol=1e-15)


def test_attraction_magnitude_is_gamma_times_distance():
    # q = (-4, -1.5) is at distance sqrt(18^2 + 15.5^2) from (14, 14)
    q = arr([[-4.0, -1.5]])
    f = attraction(q, np.array([14.0, 14.0]), 0.05)
    assert norm2(f)[0] == pytest.approx(0.05 * math.sqrt(18.0**2 + 15.5**2), rel=1e-14)


def test_attraction_zero_at_target():
    f = attraction(arr([[14.0, 14.0]]), np.array([14.0, 14.0]), 0.05)
    np.testing.assert_array_equal(f, [[0.0, 0.0]])


# ------------------------------------------------------------------------------------------
# eq. (7) / (14) repulsion


def test_repulsion_example_from_the_brief():
    # agent (0.5, 0), obstacle (0, 0), k_r = 1, rho_m = 1:
    # (1/0.5 - 1/1) * (1/0.5^2) = 1 * 4 = 4, along grad(rho) = +x
    f = repulsion(1, idx([0]), arr([[0.5, 0.0]]), arr([[0.0, 0.0]]), 1.0, 1.0)
    np.testing.assert_allclose(f, [[4.0, 0.0]], rtol=1e-15, atol=0)


def test_repulsion_gain_and_range_enter_as_in_eq7():
    # agent (0, -0.25), obstacle (0, 0), k_r = 2, rho_m = 0.5:
    # 2 * (1/0.25 - 1/0.5) * (1/0.0625) = 2 * 2 * 16 = 64, along -y
    f = repulsion(1, idx([0]), arr([[0.0, -0.25]]), arr([[0.0, 0.0]]), 0.5, 2.0)
    np.testing.assert_allclose(f, [[0.0, -64.0]], rtol=1e-15, atol=1e-12)


def test_repulsion_oblique_direction():
    # agent (0.3, 0.4), obstacle origin: rho = 0.5, magnitude 4 (as above),
    # unit vector away = (0.6, 0.8) -> (2.4, 3.2)
    f = repulsion(1, idx([0]), arr([[0.3, 0.4]]), arr([[0.0, 0.0]]), 1.0, 1.0)
    np.testing.assert_allclose(f, [[2.4, 3.2]], rtol=1e-14)


def test_repulsion_source_not_at_origin():
    # agent (7.5, 5), obstacle (7, 5): same geometry as the brief's example -> (4, 0)
    f = repulsion(1, idx([0]), arr([[7.5, 5.0]]), arr([[7.0, 5.0]]), 1.0, 1.0)
    np.testing.assert_allclose(f, [[4.0, 0.0]], rtol=1e-14)


def test_repulsion_zero_beyond_and_at_the_range():
    # rho = 1.2 > rho_m = 1 -> 0 ; rho = 1 = rho_m -> (1/1 - 1/1) = 0
    f = repulsion(2, idx([0, 1]), arr([[1.2, 0.0], [0.0, 1.0]]), arr([[0.0, 0.0], [0.0, 0.0]]), 1.0, 1.0)
    np.testing.assert_array_equal(f, [[0.0, 0.0], [0.0, 0.0]])


def test_repulsion_sums_sources_eq14():
    # agent at origin; obstacle (-0.5, 0) pushes (4, 0); obstacle (0, 0.5) pushes (0, -4);
    # obstacle (3, 3) is out of range -> total (4, -4)
    q_self = arr([[0.0, 0.0]] * 3)
    f = repulsion(1, idx([0, 0, 0]), q_self, arr([[-0.5, 0.0], [0.0, 0.5], [3.0, 3.0]]), 1.0, 1.0)
    np.testing.assert_allclose(f, [[4.0, -4.0]], rtol=1e-14)


def test_repulsion_agent_range_rho_a():
    # agent (0, 0), other agent (0.3, 0), rho_a = 0.6, k_r = 1:
    # (1/0.3 - 1/0.6) / 0.09 = (10/3 - 5/3) / 0.09 = (5/3) / 0.09 = 18.5185..., along -x
    f = repulsion(1, idx([0]), arr([[0.0, 0.0]]), arr([[0.3, 0.0]]), 0.6, 1.0)
    np.testing.assert_allclose(f, [[-(5.0 / 3.0) / 0.09, 0.0]], rtol=1e-12)
    # the same pair at 0.7 > rho_a: no force
    f = repulsion(1, idx([0]), arr([[0.0, 0.0]]), arr([[0.7, 0.0]]), 0.6, 1.0)
    np.testing.assert_array_equal(f, [[0.0, 0.0]])


def test_repulsion_coincident_source_is_finite():
    # rho = 0 has no direction: the law must not produce NaN/inf
    f = repulsion(1, idx([0]), arr([[1.0, 1.0]]), arr([[1.0, 1.0]]), 1.0, 1.0)
    assert np.all(np.isfinite(f))


def test_repulsion_per_owner():
    # two agents of a batch, each with its own obstacle: rows go to their owners only
    f = repulsion(2, idx([0, 1]), arr([[0.5, 0.0], [10.0, 10.25]]), arr([[0.0, 0.0], [10.0, 10.0]]), 0.5, 1.0)
    # agent 0: rho = 0.5 = range -> 0 ; agent 1: rho = 0.25: (4 - 2) * 16 = 32 along +y
    np.testing.assert_allclose(f, [[0.0, 0.0], [0.0, 32.0]], rtol=1e-14, atol=1e-12)


# ------------------------------------------------------------------------------------------
# eq. (12) consensus

TRI_D = np.array([[-1.5, 1.5], [-1.5, -1.5], [0.0, 0.0]])  # paper's triangle d~ columns


def _complete_graph_rows(q, d):
    """Rows (owner i, q_j, d_j - d_i) of the complete graph, ordered by (i, j)."""
    owner, qj, diff = [], [], []
    n = len(q)
    for i in range(n):
        for j in range(n):
            if i != j:
                owner.append(i)
                qj.append(q[j])
                diff.append(d[j] - d[i])
    return idx(owner), arr(qj), arr(diff)


def test_consensus_hand_value():
    # triangle offsets; q1 = (0,0), q2 = (1,0), q3 = (2,1)
    # c_1 = [(q2-q1) - (d2-d1)] + [(q3-q1) - (d3-d1)]
    #     = [(1,0) - (0,-3)] + [(2,1) - (1.5,-1.5)] = (1,3) + (0.5,2.5) = (1.5, 5.5)
    # c_2 = [(q1-q2) - (d1-d2)] + [(q3-q2) - (d3-d2)]
    #     = [(-1,0) - (0,3)] + [(1,1) - (1.5,1.5)] = (-1,-3) + (-0.5,-0.5) = (-1.5, -3.5)
    # c_3 = [(q1-q3) - (d1-d3)] + [(q2-q3) - (d2-d3)]
    #     = [(-2,-1) - (-1.5,1.5)] + [(-1,-1) - (-1.5,-1.5)] = (-0.5,-2.5) + (0.5,0.5) = (0, -2)
    q = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 1.0]])
    owner, qj, diff = _complete_graph_rows(q, TRI_D)
    c = consensus(3, owner, q[owner], qj, diff)
    np.testing.assert_allclose(c, [[1.5, 5.5], [-1.5, -3.5], [0.0, -2.0]], atol=1e-15)


def test_consensus_zero_in_formation():
    # leader at (5, 5): q1 = (3.5, 6.5), q2 = (3.5, 3.5) -> every (q_j - q_i) equals (d_j - d_i)
    q = np.array([5.0, 5.0]) + TRI_D
    owner, qj, diff = _complete_graph_rows(q, TRI_D)
    c = consensus(3, owner, q[owner], qj, diff)
    np.testing.assert_array_equal(c, np.zeros((3, 2)))


def test_consensus_respects_adjacency():
    # square ring 1-2-3-4-1 (paper's A): agent 1's neighbours are 2 and 4 only.
    # d = [(-3,0), (-3,-3), (0,-3), (0,0)]; everyone in formation around leader (0,0) except
    # agent 3, displaced by (+1, +2).  c_1 ignores agent 3 -> 0 ; c_2 = (q3-q2)-(d3-d2) = (1,2)
    d = np.array([[-3.0, 0.0], [-3.0, -3.0], [0.0, -3.0], [0.0, 0.0]])
    q = d.copy()
    q[2] += (1.0, 2.0)
    pairs = [(0, 1), (0, 3), (1, 0), (1, 2), (2, 1), (2, 3), (3, 0), (3, 2)]
    owner = idx([i for i, _ in pairs])
    qj = arr([q[j] for _, j in pairs])
    diff = arr([d[j] - d[i] for i, j in pairs])
    c = consensus(4, owner, q[owner], qj, diff)
    # c_3 = [(q2-q3)-(d2-d3)] + [(q4-q3)-(d4-d3)] = (-1,-2) + (-1,-2) = (-2,-4); c_4 = (1,2)
    np.testing.assert_allclose(c, [[0, 0], [1, 2], [-2, -4], [1, 2]], atol=1e-15)


# ------------------------------------------------------------------------------------------
# saturation


def test_saturate_caps_speed_and_keeps_direction():
    # (3, 4) has speed 5 > 1 -> scaled by 1/5 -> (0.6, 0.8)
    out = saturate(arr([[3.0, 4.0]]), 1.0)
    np.testing.assert_allclose(out, [[0.6, 0.8]], rtol=1e-15)


def test_saturate_leaves_slow_commands_untouched():
    u = arr([[0.03, 0.04], [0.0, -0.1], [0.0, 0.0]])  # speeds 0.05, 0.1 (= v_max), 0
    np.testing.assert_array_equal(saturate(u, 0.1), u)


def test_saturate_negative_direction():
    # (-6, 8): speed 10 -> v_max 0.1 -> (-0.06, 0.08)
    np.testing.assert_allclose(saturate(arr([[-6.0, 8.0]]), 0.1), [[-0.06, 0.08]], rtol=1e-14)


def test_saturate_nan_and_inf_rows_become_zero():
    u = arr([[np.nan, np.nan], [np.inf, np.inf], [-np.inf, np.nan], [np.inf, -np.inf]])
    np.testing.assert_array_equal(saturate(u, 0.1), np.zeros((4, 2)))


def test_saturate_partially_non_finite_command_is_dropped_not_redirected():
    # A command (inf, 1) means "as fast as possible along +x"; (nan, 0.05) is corrupt.  Neither
    # may turn into a move along +y (keeping the finite component changes the direction).
    out = saturate(arr([[np.inf, 1.0], [np.nan, 0.05]]), 0.1)
    np.testing.assert_array_equal(out, np.zeros((2, 2)))


def test_saturate_huge_finite_command_keeps_direction():
    # (1e160, 1e160) is finite and faster than v_max: it must become v_max along (1,1)/sqrt(2),
    # i.e. (0.0707..., 0.0707...).  (x*x overflows to inf in a naive norm.)
    out = saturate(arr([[1e160, 1e160]]), 0.1)
    np.testing.assert_allclose(out, [[0.1 / math.sqrt(2.0)] * 2], rtol=1e-12)


# ------------------------------------------------------------------------------------------
# LawParams


@pytest.mark.parametrize(
    "bad",
    [
        dict(epsilon=0.0),
        dict(gamma=-1.0),
        dict(v_max=0.0),
        dict(rho_m=-1.0),
        dict(mu=-0.1),
        dict(k_r=-1.0),
        dict(kappa=-0.1),
        dict(srm_magnitude=1.0),
        dict(srm_magnitude=0.0),
        dict(srm_window=0),
        dict(srm_hold=0),
        dict(srm_stall_window=0),
        dict(srm_stall_distance=-0.01),
        dict(srm_stall_goal_force=-0.01),
        dict(srm_stall_distance=float("nan")),
        dict(epsilon=float("nan")),
    ],
)
def test_law_params_rejects_bad_values(bad):
    with pytest.raises(ValueError):
        params(**bad)


def test_law_params_from_scenario_kappa_is_its_own_gain():
    from licm_swarm.scenarios import resolve

    # kappa defaults to its law's value whatever epsilon is (no longer "default epsilon")
    s = resolve(shape="triangle", overrides=["gains.epsilon=0.3", "srm.window=5", "limits.v_max=0.2"])
    p = LawParams.from_scenario(s)
    assert p.epsilon == 0.3 and p.kappa == 0.4 and p.law == "licm"
    assert p.srm_window == 5 and p.v_max == 0.2
    s = resolve(shape="triangle", overrides=["control.law=paper", "gains.epsilon=0.3"])
    p = LawParams.from_scenario(s)
    assert p.epsilon == 0.3 and p.kappa == 0.05 and p.law == "paper"
    s = resolve(shape="triangle", overrides=["gains.kappa=0.07"])
    assert LawParams.from_scenario(s).kappa == 0.07
    s = resolve(shape="triangle", overrides=["gains.kappa=0"])
    assert LawParams.from_scenario(s).kappa == 0.0


def test_law_params_from_scenario_carries_the_stall_detector():
    from licm_swarm.scenarios import resolve

    p = LawParams.from_scenario(resolve(shape="triangle"))
    assert (p.srm_stall_window, p.srm_stall_distance, p.srm_stall_goal_force) == (20, 0.05, 0.05)  # SrmConfig defaults
    s = resolve(shape="triangle", overrides=["srm.stall_window=7", "srm.stall_distance=0.2", "srm.stall_goal_force=0.01"])
    p = LawParams.from_scenario(s)
    assert (p.srm_stall_window, p.srm_stall_distance, p.srm_stall_goal_force) == (7, 0.2, 0.01)


# ------------------------------------------------------------------------------------------
# eq. (15) leader, eq. (16) follower


def test_leader_and_follower_command_composition():
    # gains: epsilon 0.1, gamma 0.05, kappa 0.2, mu 0.02, k_r 1, rho_m 1; v_max large (no cap).
    # agent 0 = follower at (-2, 1), d_0 = (-1, 0); agent 1 = leader at (0, 0), d_1 = (0, 0).
    # target (10, 0).
    # leader:   attraction 0.05 * (10, 0) = (0.5, 0)
    #           c_N = (q_0 - q_N) - (d_0 - d_N) = (-2, 1) - (-1, 0) = (-1, 1) -> kappa c = (-0.2, 0.2)
    #           obstacle (0, 0.5) -> f = (0, -4) -> mu f = (0, -0.08)
    #           u_N = (0.5 - 0.2, 0.2 - 0.08) = (0.3, 0.12)
    # follower: c_0 = (q_N - q_0) - (d_N - d_0) = (2, -1) - (1, 0) = (1, -1) -> eps c = (0.1, -0.1)
    #           obstacle (-2.5, 1) -> f = (4, 0) -> mu f = (0.08, 0)
    #           u_0 = (0.18, -0.1)        (no attraction to the target for a follower)
    p = params(epsilon=0.1, gamma=0.05, kappa=0.2, mu=0.02, v_max=100.0, srm_enabled=False)
    inp = inputs(
        q=[[-2.0, 1.0], [0.0, 0.0]],
        is_leader=[False, True],
        target=[10.0, 0.0],
        nbr=[(0, [0.0, 0.0], [1.0, 0.0]), (1, [-2.0, 1.0], [-1.0, 0.0])],
        obs=[(0, [-2.5, 1.0]), (1, [0.0, 0.5])],
    )
    out = licm_commands(inp, SrmState.initial(2), p)
    np.testing.assert_allclose(out.u, [[0.18, -0.1], [0.3, 0.12]], atol=1e-15)
    np.testing.assert_allclose(out.goal, [[0.1, -0.1], [0.3, 0.2]], atol=1e-15)
    np.testing.assert_allclose(out.repulsive, [[0.08, 0.0], [0.0, -0.08]], atol=1e-15)
    assert not out.triggered.any() and not out.srm_active.any()


def test_kappa_zero_leader_ignores_neighbours_epsilon_does_not_affect_leader():
    # kappa = 0: u_N = gamma (q_t - q_N) = 0.05 * (10, 0) = (0.5, 0), whatever its neighbour does,
    # and whatever epsilon is.
    q = [[-2.0, 1.0], [0.0, 0.0]]
    nbr = [(0, [0.0, 0.0], [1.0, 0.0]), (1, [-2.0, 1.0], [-1.0, 0.0])]
    for eps in (0.1, 5.0):
        p = params(epsilon=eps, kappa=0.0, v_max=100.0, srm_enabled=False)
        out = licm_commands(inputs(q, [False, True], [10.0, 0.0], nbr=nbr), SrmState.initial(2), p)
        np.testing.assert_allclose(out.u[1], [0.5, 0.0], atol=1e-15)
        # follower: eps * (1, -1)
        np.testing.assert_allclose(out.u[0], [eps, -eps], rtol=1e-15)


def test_agent_repulsion_uses_rho_a_and_mu():
    # follower alone at (0, 0), another agent's received pose (0.3, 0), rho_a = 0.6:
    # f = -(5/3)/0.09 x (see test_repulsion_agent_range_rho_a); u = mu f = 0.02 * (-18.5185, 0)
    p = params(mu=0.02, v_max=100.0, srm_enabled=False)
    out = licm_commands(inputs([[0.0, 0.0]], [False], [14.0, 14.0], agents=[(0, [0.3, 0.0])]), SrmState.initial(1), p)
    np.testing.assert_allclose(out.u, [[-0.02 * (5.0 / 3.0) / 0.09, 0.0]], rtol=1e-12)
    # at 0.7 (beyond rho_a = 0.6, but within rho_m = 1) another agent does not push
    out = licm_commands(inputs([[0.0, 0.0]], [False], [14.0, 14.0], agents=[(0, [0.7, 0.0])]), SrmState.initial(1), p)
    np.testing.assert_array_equal(out.u, [[0.0, 0.0]])


def test_commands_are_saturated_to_v_max():
    # leader at origin, target (14, 14), gamma 0.05: attraction (0.7, 0.7), speed 0.99 > 0.1
    # -> 0.1 * (1, 1)/sqrt(2)
    p = params(v_max=0.1, srm_enabled=False)
    out = licm_commands(inputs([[0.0, 0.0]], [True], [14.0, 14.0]), SrmState.initial(1), p)
    np.testing.assert_allclose(out.u, [[0.1 / math.sqrt(2.0)] * 2], rtol=1e-14)
    # the unsaturated goal force is still reported
    np.testing.assert_allclose(out.goal, [[0.7, 0.7]], rtol=1e-14)


def test_nan_received_pose_gives_zero_command():
    p = params(srm_enabled=False)
    out = licm_commands(
        inputs([[0.0, 0.0]], [False], [14.0, 14.0], nbr=[(0, [np.nan, np.nan], [1.0, 0.0])]),
        SrmState.initial(1),
        p,
    )
    np.testing.assert_array_equal(out.u, [[0.0, 0.0]])


# ------------------------------------------------------------------------------------------
# eq. (9) SRM


def test_local_minimum_condition():
    p = params(srm_force_ratio=0.1, srm_min_goal_force=1e-3)
    goal = arr([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1e-4, 0.0], [0.0, 2.0]])
    rep = arr([[-0.95, 0.0], [-0.85, 0.0], [0.0, 0.0], [-1e-4, 0.0], [0.0, -2.0]])
    # |res|: 0.05 < 0.1 yes ; 0.15 > 0.1 no ; no repulsion -> no ; goal 1e-4 < 1e-3 (at goal) -> no ;
    # exact cancellation 0 < 0.2 -> yes
    np.testing.assert_array_equal(local_minimum(goal, rep, p), [True, False, False, False, True])


def _lmp_pair():
    """goal (0, 2) cancelled by repulsion (0, -2): a local minimum. Gamma direction:
    goal rotated +90 deg = (-2, 0)/2 = (-1, 0); magnitude 0.5 -> (-0.5, 0)."""
    return arr([[0.0, 2.0]]), arr([[0.0, -2.0]])


FREE = (arr([[0.0, 2.0]]), arr([[0.0, 0.0]]))  # no repulsion: never a local minimum
HERE = arr([[0.0, 0.0]])  # a fixed position for the force-detector tests


def _run(seq, p, state=None, qs=None):
    """Feed (goal, repulsive) pairs, at positions ``qs`` (default: always HERE)."""
    state = state or SrmState.initial(1)
    gammas, trig = [], []
    for k, (goal, rep) in enumerate(seq):
        q = HERE if qs is None else arr([qs[k]])
        g, state, t = stress_response(q, goal, rep, state, p)
        gammas.append(g[0].copy())
        trig.append(bool(t[0]))
    return np.array(gammas), trig, state


def force_only(**kw) -> LawParams:
    """Params whose stall detector cannot fire within these short sequences (window 1000)."""
    return params(srm_stall_window=1000, **kw)


def test_srm_triggers_only_after_window_consecutive_ticks():
    p = force_only(srm_window=3, srm_hold=4, srm_magnitude=0.5)
    lmp = _lmp_pair()
    # LMP, LMP, free (resets), LMP, LMP -> never 3 in a row -> no trigger
    gam, trig, _ = _run([lmp, lmp, FREE, lmp, lmp], p)
    assert trig == [False] * 5
    np.testing.assert_array_equal(gam, np.zeros((5, 2)))
    # three in a row: triggers at the third tick exactly
    gam, trig, state = _run([lmp, lmp, lmp], p)
    assert trig == [False, False, True]
    np.testing.assert_array_equal(gam[:2], np.zeros((2, 2)))
    np.testing.assert_allclose(gam[2], [-0.5, 0.0], atol=1e-16)
    assert state.hold[0] == 4


def test_srm_holds_for_hold_ticks_then_stops():
    p = force_only(srm_window=2, srm_hold=4, srm_magnitude=0.5)
    lmp = _lmp_pair()
    # ticks 0,1 LMP -> trigger at tick 1; Gamma on at ticks 1,2,3,4 (4 ticks) even though the
    # condition is gone, off from tick 5.
    gam, trig, state = _run([lmp, lmp, FREE, FREE, FREE, FREE, FREE, FREE], p)
    assert trig == [False, True, False, False, False, False, False, False]
    on = norm2(gam) > 0
    assert on.tolist() == [False, True, True, True, True, False, False, False]
    np.testing.assert_allclose(gam[1:5], [[-0.5, 0.0]] * 4, atol=1e-16)
    assert state.hold[0] == 0


def test_srm_direction_is_goal_rotated_plus_90_and_frozen_while_held():
    p = force_only(srm_window=1, srm_hold=3, srm_magnitude=0.5)
    # goal (3, 4) against repulsion (-3, -4): rotated +90 deg = (-4, 3)/5 -> 0.5 * (-0.8, 0.6)
    goal, rep = arr([[3.0, 4.0]]), arr([[-3.0, -4.0]])
    g, state, t = stress_response(HERE, goal, rep, SrmState.initial(1), p)
    assert t[0]
    np.testing.assert_allclose(g, [[-0.4, 0.3]], rtol=1e-14)
    # counter-clockwise of the goal: cross(goal, Gamma) > 0, dot = 0
    assert goal[0, 0] * g[0, 1] - goal[0, 1] * g[0, 0] > 0
    assert abs(goal[0] @ g[0]) < 1e-15
    # while held, a different goal does not turn Gamma
    g2, state, t2 = stress_response(HERE, arr([[1.0, 0.0]]), arr([[0.0, 0.0]]), state, p)
    assert not t2[0]
    np.testing.assert_allclose(g2, [[-0.4, 0.3]], rtol=1e-14)


def test_srm_counts_one_trigger_per_activation():
    p = force_only(srm_window=2, srm_hold=5, srm_magnitude=0.5)
    lmp = _lmp_pair()
    # a persistent minimum: trigger at tick 1; held for ticks 1..5 with no new trigger; the
    # condition keeps counting, so it re-triggers as soon as the hold ends (tick 6): 2 triggers
    # in 8 ticks, never two in a row, Gamma continuously on from tick 1.
    gam, trig, _ = _run([lmp] * 8, p)
    assert trig == [False, True, False, False, False, False, True, False]
    assert sum(trig) == 2
    assert (norm2(gam[1:]) > 0).all()
    # a single activation followed by free motion counts once
    _, trig, _ = _run([lmp, lmp] + [FREE] * 10, p)
    assert sum(trig) == 1


def test_srm_disabled_gives_zero_and_leaves_state():
    p = params(srm_enabled=False, srm_window=1, srm_stall_window=1)
    goal, rep = _lmp_pair()
    state = SrmState(np.array([7]), np.array([3]), np.array([[0.0, 1.0]]), np.array([[0.0, 0.0]]), np.array([19]), np.array([True]),
                     np.array([NEVER]))
    g, new, t = stress_response(HERE, goal, rep, state, p)
    np.testing.assert_array_equal(g, [[0.0, 0.0]])
    assert not t.any()
    np.testing.assert_array_equal(new.stuck, [7])
    np.testing.assert_array_equal(new.hold, [3])
    np.testing.assert_array_equal(new.age, [19])  # the progress window does not advance either
    np.testing.assert_array_equal(new.repelled, [True])


# ------------------------------------------------------------------------------------------
# eq. (9), second detector: stall (no net progress over a window while repulsion acts)

STALL_W = 20
# goal (1, 0) against a repulsion (-0.5, 0) that does not cancel it: |resultant| 0.5 > 0.1 * 1, so
# the force detector never fires; Gamma of a stall = 0.5 * rot90((1, 0)) = (0, 0.5)
PUSHED = (arr([[1.0, 0.0]]), arr([[-0.5, 0.0]]))
UNPUSHED = (arr([[1.0, 0.0]]), arr([[0.0, 0.0]]))


def stall_params(**kw) -> LawParams:
    base = dict(srm_stall_window=STALL_W, srm_stall_distance=0.05, srm_stall_goal_force=0.05, srm_hold=15, srm_magnitude=0.5)
    base.update(kw)
    return params(**base)


def oscillating(ticks: int) -> list[list[float]]:
    """Positions of an agent that steps +0.1, -0.1, +0.1, ... along x from the origin."""
    return [[0.1 if k % 2 == 0 else 0.0, 0.0] for k in range(ticks)]


def test_pushed_pair_is_not_a_force_local_minimum():
    # precondition of the stall tests below: only the stall detector can fire on PUSHED
    assert not local_minimum(*PUSHED, stall_params())[0]


def test_srm_initial_state_with_and_without_positions():
    q = arr([[1.0, 2.0], [3.0, 4.0], [-5.0, 6.0]])
    s = SrmState.initial(3, q)
    np.testing.assert_array_equal(s.anchor, q)
    np.testing.assert_array_equal(s.age, [0, 0, 0])
    np.testing.assert_array_equal(s.repelled, [False] * 3)
    np.testing.assert_array_equal(s.hold, [0, 0, 0])
    np.testing.assert_array_equal(s.stuck, [0, 0, 0])
    q[0, 0] = 99.0  # the state keeps its own copy
    assert s.anchor[0, 0] == 1.0
    s = SrmState.initial(3)
    np.testing.assert_array_equal(s.age, [-1, -1, -1])  # anchor set by the first call
    assert s.anchor.shape == (3, 2) and s.direction.shape == (3, 2)
    one = SrmState.initial(3, arr([[1.0, 2.0], [3.0, 4.0], [-5.0, 6.0]])).take(np.array([2]))
    np.testing.assert_array_equal(one.anchor, [[-5.0, 6.0]])
    assert one.age.shape == (1,) and one.repelled.shape == (1,)


def test_stall_oscillation_in_front_of_an_obstacle_triggers_at_the_end_of_the_window():
    # anchor (0, 0) at age 0; call k has age k + 1, so the window ends at call W - 1 = 19, where the
    # oscillating agent is back at x = 0: net motion 0 < 0.05 although every step is 0.1 long.
    p = stall_params()
    gam, trig, state = _run([PUSHED] * STALL_W, p, SrmState.initial(1, HERE), oscillating(STALL_W))
    assert trig == [False] * (STALL_W - 1) + [True]
    np.testing.assert_array_equal(gam[:-1], np.zeros((STALL_W - 1, 2)))
    np.testing.assert_allclose(gam[-1], [0.0, 0.5], atol=1e-16)  # goal (1, 0) turned +90 degrees
    assert state.hold[0] == 15
    # a fresh window starts at the trigger tick
    assert state.age[0] == 0
    np.testing.assert_array_equal(state.anchor, [[0.0, 0.0]])


def test_stall_keeps_triggering_window_after_window_with_hold_in_between():
    # 40 ticks of oscillation: triggers at 19 and 39; Gamma on for the 15 ticks 19..33 and from 39
    p = stall_params()
    gam, trig, _ = _run([PUSHED] * (2 * STALL_W), p, SrmState.initial(1, HERE), oscillating(2 * STALL_W))
    assert [k for k, t in enumerate(trig) if t] == [19, 39]
    assert [k for k, g in enumerate(gam) if norm2(g[None])[0] > 0] == list(range(19, 34)) + [39]


def test_stall_does_not_retrigger_while_gamma_is_held():
    # window 4: windows end at ticks 3, 7, 11, 15, 19 and all are stalls; the hold of 15 ticks set at
    # tick 3 runs out at tick 18, so the stalls at 7, 11 and 15 are not counted: triggers 3 and 19
    p = stall_params(srm_stall_window=4)
    _, trig, _ = _run([PUSHED] * 20, p, SrmState.initial(1, HERE), oscillating(20))
    assert [k for k, t in enumerate(trig) if t] == [3, 19]


def test_stall_window_starts_at_the_first_call_without_an_initial_position():
    # SrmState.initial(1): the first call anchors (age 0), so the window ends one call later, at 20
    p = stall_params()
    _, trig, _ = _run([PUSHED] * (STALL_W + 1), p, SrmState.initial(1), oscillating(STALL_W + 1))
    assert [k for k, t in enumerate(trig) if t] == [STALL_W]


@pytest.mark.parametrize(
    "step, stalls",
    [
        (0.1, False),  # v_max-like steady motion: 2.0 over the window
        (0.01, False),  # slow but steady: 0.2 > 0.05
        (0.002, True),  # a creep of 0.04 over the window is below stall_distance 0.05
    ],
)
def test_stall_steady_motion_is_progress(step, stalls):
    ticks = 3 * STALL_W
    qs = [[step * (k + 1), 0.0] for k in range(ticks)]
    _, trig, _ = _run([PUSHED] * ticks, stall_params(), SrmState.initial(1, HERE), qs)
    if stalls:
        assert trig[STALL_W - 1]
    else:
        assert not any(trig)


def test_stall_needs_repulsion_in_the_window():
    p = stall_params()
    ticks = 3 * STALL_W
    # the same oscillation without repulsion (e.g. a period-2 consensus wobble in free space): never
    _, trig, _ = _run([UNPUSHED] * ticks, p, SrmState.initial(1, HERE), oscillating(ticks))
    assert not any(trig)
    # repulsion at a single tick (5) of the first window is enough for that window, and it does not
    # carry over into the second and third windows
    seq = [PUSHED if k == 5 else UNPUSHED for k in range(ticks)]
    _, trig, _ = _run(seq, p, SrmState.initial(1, HERE), oscillating(ticks))
    assert [k for k, t in enumerate(trig) if t] == [STALL_W - 1]


@pytest.mark.parametrize(
    "goal_x, stalls",
    [
        (0.01, False),  # near its goal: goal force 0.01 < stall_goal_force 0.05
        (0.04, False),
        (0.06, True),
    ],
)
def test_stall_needs_a_goal_force_far_from_the_goal(goal_x, stalls):
    # repulsion half the goal force: never a force-detector local minimum
    pair = (arr([[goal_x, 0.0]]), arr([[-goal_x / 2, 0.0]]))
    p = stall_params()
    assert not local_minimum(*pair, p)[0]
    _, trig, _ = _run([pair] * STALL_W, p, SrmState.initial(1, HERE), oscillating(STALL_W))
    assert trig == [False] * (STALL_W - 1) + [stalls]


def test_stall_is_per_agent_in_a_batch():
    # agent 0 oscillates, agent 1 moves steadily, both pushed: only agent 0 triggers
    p = stall_params()
    state = SrmState.initial(2, arr([[0.0, 0.0], [5.0, 5.0]]))
    goal, rep = arr([[1.0, 0.0], [1.0, 0.0]]), arr([[-0.5, 0.0], [-0.5, 0.0]])
    fired = []
    for k in range(STALL_W):
        q = arr([[0.1 if k % 2 == 0 else 0.0, 0.0], [5.0 + 0.05 * (k + 1), 5.0]])
        _, state, t = stress_response(q, goal, rep, state, p)
        fired.append(t.tolist())
    assert fired[-1] == [True, False]
    assert not any(any(f) for f in fired[:-1])


def test_srm_gamma_enters_the_leader_command():
    # leader at (0,0), target (2,0), gamma 0.25: goal = 0.25 * (2, 0) = (0.5, 0).
    # obstacle (0.5, 0): f = (-4, 0); mu = 0.125 -> mu f = (-0.5, 0): resultant exactly 0 -> LMP.
    # srm_window 1: triggers now; Gamma = 0.5 * rot90((1, 0)) = (0, 0.5); u = (0, 0.5) (v_max 1).
    p = params(gamma=0.25, mu=0.125, v_max=1.0, srm_window=1, srm_hold=2, srm_magnitude=0.5)
    inp = inputs([[0.0, 0.0]], [True], [2.0, 0.0], obs=[(0, [0.5, 0.0])])
    out = licm_commands(inp, SrmState.initial(1), p)
    assert out.triggered.tolist() == [True] and out.srm_active.tolist() == [True]
    np.testing.assert_allclose(out.u, [[0.0, 0.5]], atol=1e-15)
    # without SRM the agent is stuck: u = 0
    out = licm_commands(inp, SrmState.initial(1), params(gamma=0.25, mu=0.125, v_max=1.0, srm_enabled=False))
    np.testing.assert_allclose(out.u, [[0.0, 0.0]], atol=1e-15)


def test_srm_gamma_enters_the_follower_command():
    # follower at (0,0): neighbour at (2,0) wants it at relative (0,0) -> c = (2,0), eps 0.25 ->
    # goal (0.5, 0); obstacle (0.5, 0), mu 0.125 -> (-0.5, 0) -> LMP -> Gamma (0, 0.5)
    p = params(epsilon=0.25, mu=0.125, v_max=1.0, srm_window=1, srm_magnitude=0.5)
    inp = inputs([[0.0, 0.0]], [False], [14.0, 14.0], nbr=[(0, [2.0, 0.0], [0.0, 0.0])], obs=[(0, [0.5, 0.0])])
    out = licm_commands(inp, SrmState.initial(1), p)
    assert out.triggered[0]
    np.testing.assert_allclose(out.u, [[0.0, 0.5]], atol=1e-15)


# ------------------------------------------------------------------------------------------
# batch == single agent, bit for bit


def _random_tick(rng: np.random.Generator, b: int, n_obs: int = 6):
    """Random inputs of B agents with rows ordered by (owner, other id)."""
    q = rng.uniform(-2.0, 2.0, size=(b, 2))
    obstacles = rng.uniform(-2.5, 2.5, size=(n_obs, 2))
    offsets = rng.uniform(-3.0, 3.0, size=(b, 2))
    offsets[-1] = 0.0
    nbr, agents, obs, vel = [], [], [], []
    for i in range(b):
        for j in range(b):
            if j == i:
                continue
            if rng.random() < 0.5:  # a neighbour, with a received (slightly stale) pose
                nbr.append((i, q[j] + rng.normal(0, 0.05, 2), offsets[j] - offsets[i]))
            if rng.random() < 0.6:  # another agent's pose for collision avoidance
                agents.append((i, q[j] + rng.normal(0, 0.05, 2)))
        for m in range(n_obs):
            if rng.random() < 0.5:
                obs.append((i, obstacles[m]))
        for row in nbr:
            if row[0] == i and rng.random() < 0.7:  # a neighbour with a velocity estimate
                vel.append((i, rng.normal(0, 0.1, 2)))
    is_leader = np.zeros(b, dtype=bool)
    leader = int(rng.integers(0, b))
    is_leader[leader] = True
    target = rng.uniform(-5, 5, 2)
    if rng.random() < 0.5:  # an obstacle (a wreck) on or next to the target: the goal moves
        obs.append((leader, target + rng.normal(0, 0.3, 2)))
        obs.sort(key=lambda r: r[0])
    return inputs(q, is_leader, target, nbr=nbr, agents=agents, obs=obs, vel=vel)


def _single(inp: ControlInputs, b: int) -> ControlInputs:
    """Agent b's own view: its rows only, in the same order, owner renumbered to 0."""
    def sel(owner: np.ndarray) -> np.ndarray:
        return np.flatnonzero(owner == b)

    n_, a_, o_, v_ = sel(inp.nbr_owner), sel(inp.agent_owner), sel(inp.obs_owner), sel(inp.vel_owner)
    return ControlInputs(
        q=inp.q[b : b + 1].copy(),
        is_leader=inp.is_leader[b : b + 1].copy(),
        target=inp.target.copy(),
        nbr_owner=np.zeros(len(n_), dtype=I64),
        nbr_q=inp.nbr_q[n_].copy(),
        nbr_offset_diff=inp.nbr_offset_diff[n_].copy(),
        agent_owner=np.zeros(len(a_), dtype=I64),
        agent_q=inp.agent_q[a_].copy(),
        obs_owner=np.zeros(len(o_), dtype=I64),
        obs_q=inp.obs_q[o_].copy(),
        vel_owner=np.zeros(len(v_), dtype=I64),
        vel=inp.vel[v_].copy(),
        degree=None if inp.degree is None else inp.degree[b : b + 1].copy(),
    )


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    a, b = np.ascontiguousarray(a), np.ascontiguousarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


@pytest.mark.parametrize("step_bound", [0.0, 0.5])
@pytest.mark.parametrize("law", ["paper", "licm"])
@pytest.mark.parametrize("seed", range(6))
def test_batch_equals_single_agent_bit_for_bit(seed, law, step_bound):
    rng = np.random.default_rng(seed)
    b = int(rng.integers(2, 9))
    # even seeds: the stall detector does the triggering (any motion is "no progress", force
    # condition strict); odd seeds: a generous force condition does.  Short holds so both
    # triggers and holds are exercised.
    stall_seed = seed % 2 == 0
    p = params(
        epsilon=0.3, gamma=0.07, kappa=0.13, mu=0.11, k_r=1.3, rho_m=1.1, rho_a=0.7, v_max=0.37,
        srm_force_ratio=0.01 if stall_seed else 0.95, srm_window=1 + (seed // 2) % 2, srm_hold=3, srm_magnitude=0.4,
        srm_stall_window=2 + seed % 3, srm_stall_distance=10.0 if stall_seed else 0.05, srm_stall_goal_force=0.05,
        law=law, leader_speed=0.05 + 0.01 * seed, step_bound=step_bound,
    )
    degree = rng.integers(0, 7, size=b).astype(I64)  # formation degrees: the gains' bound, when set, caps some
    batch_state = SrmState(
        rng.integers(0, 3, size=b).astype(I64),
        rng.integers(0, 3, size=b).astype(I64),
        rng.normal(size=(b, 2)),
        rng.uniform(-2.0, 2.0, size=(b, 2)),
        rng.integers(-1, 3, size=b).astype(I64),  # includes -1: anchor not set yet
        rng.random(b) < 0.5,
        # ticks since the last trigger, from a stream of their own (the ticks' draws stay as they were):
        # some followers kick gently, some in full
        np.random.default_rng(seed + 100).choice([0, 5, 10**6], size=b).astype(I64),
    )
    single_states = [batch_state.take(np.array([i])) for i in range(b)]
    triggers = active = stall_triggers = 0
    for _tick in range(40):
        inp = dataclasses.replace(_random_tick(rng, b), degree=degree)
        out = licm_commands(inp, batch_state, p)
        for i in range(b):
            one = licm_commands(_single(inp, i), single_states[i], p)
            for name in ("u", "goal", "repulsive", "triggered", "srm_active"):
                assert _same_bits(getattr(out, name)[i : i + 1], getattr(one, name)), (name, i)
            if inp.is_leader[i]:
                assert out.target == one.target
            for name in ("stuck", "hold", "direction", "anchor", "age", "repelled", "since"):
                assert _same_bits(getattr(out.srm, name)[i : i + 1], getattr(one.srm, name)), (name, i)
            single_states[i] = one.srm
        batch_state = out.srm
        triggers += int(out.triggered.sum())
        active += int(out.srm_active.sum())
        # a trigger at a tick without a force local minimum came from the stall detector
        stall_triggers += int((out.triggered & ~local_minimum(out.goal, out.repulsive, p)).sum())
    # the random ticks really exercised the SRM branch (and, on even seeds, the stall detector)
    assert triggers > 0 and active > 0
    if stall_seed:
        assert stall_triggers > 0


def test_batch_equals_single_with_agents_without_rows():
    # an agent with no neighbours, no agents and no obstacles sits next to busy ones
    rng = np.random.default_rng(42)
    inp = _random_tick(rng, 5)
    def keep(owner: np.ndarray) -> np.ndarray:
        return owner != 2

    inp = ControlInputs(
        q=inp.q, is_leader=inp.is_leader, target=inp.target,
        vel_owner=inp.vel_owner[keep(inp.vel_owner)], vel=inp.vel[keep(inp.vel_owner)],
        nbr_owner=inp.nbr_owner[keep(inp.nbr_owner)], nbr_q=inp.nbr_q[keep(inp.nbr_owner)],
        nbr_offset_diff=inp.nbr_offset_diff[keep(inp.nbr_owner)],
        agent_owner=inp.agent_owner[keep(inp.agent_owner)], agent_q=inp.agent_q[keep(inp.agent_owner)],
        obs_owner=inp.obs_owner[keep(inp.obs_owner)], obs_q=inp.obs_q[keep(inp.obs_owner)],
    )
    p = params(v_max=10.0)
    state = SrmState.initial(5)
    out = licm_commands(inp, state, p)
    for i in range(5):
        one = licm_commands(_single(inp, i), state.take(np.array([i])), p)
        assert _same_bits(out.u[i : i + 1], one.u)
    if not inp.is_leader[2]:
        np.testing.assert_array_equal(out.u[2], [0.0, 0.0])  # a lone follower does not move
