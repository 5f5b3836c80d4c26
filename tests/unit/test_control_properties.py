"""Property tests of the control law (hypothesis): bounded floats, no degenerate zero distances."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from licm_swarm.agent.control import attraction, consensus, norm2, repulsion, saturate

FAST = settings(max_examples=150, deadline=None, database=None)

coord = st.floats(min_value=-100.0, max_value=100.0, allow_nan=False, allow_infinity=False)
point = st.tuples(coord, coord)
angle = st.floats(min_value=-math.pi, max_value=math.pi, allow_nan=False)
action_range = st.floats(min_value=0.1, max_value=5.0)
gain = st.floats(min_value=0.1, max_value=10.0)


def _one(q_self, q_src, rng, k_r):
    return repulsion(1, np.zeros(1, dtype=np.int64), np.array([q_self], float), np.array([q_src], float), rng, k_r)[0]


def _at(src, theta, dist):
    return (src[0] + dist * math.cos(theta), src[1] + dist * math.sin(theta))


@FAST
@given(src=point, theta=angle, rng=action_range, factor=st.floats(min_value=1.001, max_value=20.0), k_r=gain)
def test_repulsion_zero_beyond_range(src, theta, rng, factor, k_r):
    q = _at(src, theta, rng * factor)
    f = _one(q, src, rng, k_r)
    np.testing.assert_array_equal(f, [0.0, 0.0])


@FAST
@given(src=point, theta=angle, rng=action_range, factor=st.floats(min_value=0.05, max_value=0.99), k_r=gain)
def test_repulsion_points_away_within_range(src, theta, rng, factor, k_r):
    q = _at(src, theta, rng * factor)
    away = np.subtract(q, src)
    f = _one(q, src, rng, k_r)
    assert float(f @ away) > 0.0
    # parallel to grad(rho): the cross product is tiny relative to |f| |away|
    cross = f[0] * away[1] - f[1] * away[0]
    assert abs(cross) <= 1e-9 * norm2(f) * norm2(away)


@FAST
@given(
    src=point,
    theta=angle,
    rng=action_range,
    far=st.floats(min_value=0.05, max_value=0.99),
    shrink=st.floats(min_value=0.1, max_value=0.95),
    k_r=gain,
)
def test_repulsion_grows_as_distance_shrinks(src, theta, rng, far, shrink, k_r):
    d_far = rng * far
    d_near = d_far * shrink
    f_far = norm2(_one(_at(src, theta, d_far), src, rng, k_r))
    f_near = norm2(_one(_at(src, theta, d_near), src, rng, k_r))
    assert f_near > f_far > 0.0


@st.composite
def formations(draw):
    n = draw(st.integers(min_value=2, max_value=8))
    offsets = np.array(draw(st.lists(point, min_size=n, max_size=n)), dtype=float) / 10.0
    pairs = [(i, j) for i in range(n) for j in range(n) if i != j]
    mask = draw(st.lists(st.booleans(), min_size=len(pairs), max_size=len(pairs)))
    edges = [p for p, m in zip(pairs, mask) if m]
    return n, offsets, edges


@FAST
@given(form=formations(), p=point)
def test_consensus_zero_in_formation(form, p):
    # q_i = p + d_i for any p: every (q_j - q_i) - (d_j - d_i) vanishes (up to rounding)
    n, d, edges = form
    q = np.asarray(p, dtype=float)[None, :] + d
    owner = np.array([i for i, _ in edges], dtype=np.int64)
    other = np.array([j for _, j in edges], dtype=np.int64)
    c = consensus(n, owner, q[owner], q[other], d[other] - d[owner]) if edges else consensus(
        n, owner, np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2))
    )
    assert c.shape == (n, 2)
    np.testing.assert_allclose(c, 0.0, atol=1e-10)


@FAST
@given(form=formations(), p=point, shift=point)
def test_consensus_sees_an_agent_off_its_slot(form, p, shift):
    # displace agent 0 by `shift`: an agent i != 0 with 0 among its neighbours gets
    # c_i = (q_0 - q_i) - (d_0 - d_i) = shift (its other neighbours are in formation); an agent
    # not adjacent to 0 gets 0.
    n, d, edges = form
    shift = np.asarray(shift, dtype=float) / 10.0
    assume(norm2(shift[None, :])[0] > 1e-3)
    q = np.asarray(p, dtype=float)[None, :] + d
    q[0] += shift
    edges = sorted(set(edges) | {(1, 0)})
    owner = np.array([i for i, _ in edges], dtype=np.int64)
    other = np.array([j for _, j in edges], dtype=np.int64)
    c = consensus(n, owner, q[owner], q[other], d[other] - d[owner])
    for i in range(1, n):
        expected = shift if (i, 0) in edges else np.zeros(2)
        np.testing.assert_allclose(c[i], expected, atol=1e-9)


finite_or_not = st.one_of(
    st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False),
    st.sampled_from([float("nan"), float("inf"), -float("inf"), 0.0, -0.0]),
)


@FAST
@given(
    u=st.lists(st.tuples(finite_or_not, finite_or_not), min_size=1, max_size=20),
    v_max=st.floats(min_value=1e-3, max_value=100.0),
)
def test_saturate_never_exceeds_v_max(u, v_max):
    out = saturate(np.array(u, dtype=float), v_max)
    assert np.all(np.isfinite(out))
    assert np.all(norm2(out) <= v_max * (1.0 + 1e-12))


@FAST
@given(
    u=st.lists(st.tuples(coord, coord), min_size=1, max_size=20),
    v_max=st.floats(min_value=1e-3, max_value=100.0),
)
def test_saturate_keeps_direction_and_slow_commands(u, v_max):
    u = np.array(u, dtype=float)
    out = saturate(u, v_max)
    speed = norm2(u)
    slow = speed <= v_max
    np.testing.assert_array_equal(out[slow], u[slow])
    fast = ~slow
    np.testing.assert_allclose(norm2(out[fast]), v_max, rtol=1e-12)
    # same direction: positive dot product, negligible cross product
    dot = np.sum(out[fast] * u[fast], axis=1)
    cross = out[fast, 0] * u[fast, 1] - out[fast, 1] * u[fast, 0]
    assert np.all(dot > 0)
    assert np.all(np.abs(cross) <= 1e-9 * norm2(out[fast]) * speed[fast])


@FAST
@given(q=point, t=point, g=st.floats(min_value=1e-3, max_value=10.0))
def test_attraction_points_to_target(q, t, g):
    qa, ta = np.array([q], float), np.array(t, float)
    to_target = ta - qa[0]
    dist = float(norm2(to_target[None, :])[0])
    assume(dist > 1e-3)
    f = attraction(qa, ta, g)[0]
    assert float(f @ to_target) > 0.0
    assert abs(f[0] * to_target[1] - f[1] * to_target[0]) <= 1e-9 * float(norm2(f[None, :])[0]) * dist
    assert math.isclose(float(norm2(f[None, :])[0]), g * dist, rel_tol=1e-12)


@FAST
@given(
    u=st.lists(st.tuples(finite_or_not | st.sampled_from([0.0, -0.0, 1e151, -1e300]), finite_or_not | st.sampled_from([0.0, -0.0])),
               min_size=0, max_size=32),
    v_max=st.floats(min_value=1e-3, max_value=100.0),
)
def test_saturate_row_by_row_is_the_vectorised_saturation_bit_for_bit(u, v_max):
    from licm_swarm.geometry import SMALL_BATCH, saturate_vectorised

    a = np.array(u, dtype=float).reshape(-1, 2)
    assert len(a) <= SMALL_BATCH
    small, wide = saturate(a, v_max), saturate_vectorised(a, v_max)
    assert small.shape == wide.shape and small.dtype == wide.dtype and small.tobytes() == wide.tobytes()


def _stop_scenario(law: str):
    from licm_swarm.scenarios import resolve

    # obstacles on and around the target, so that the goal really moves (and moves by different amounts)
    obstacles = "[[50.0, 50.0], [50.6, 50.3], [49.2, 50.9], [51.5, 48.8]]"
    return resolve("hexagon", overrides=[f"control.law={law}", f"environment.obstacles={obstacles}", "environment.target=[50.0, 50.0]",
                                         "stop.arrival_tolerance=0.3", "stop.formation_tolerance=2.0"])


@FAST
@given(law=st.sampled_from(["licm", "paper"]), r=st.floats(min_value=0.0, max_value=6.0), theta=angle,
       spread=st.floats(min_value=0.0, max_value=1.5), dead=st.integers(0, 5), seed=st.integers(0, 2**31))
def test_the_stop_rule_is_stop_reached_at_the_leaders_goal(law, r, theta, spread, dead, seed):
    from licm_swarm.formation import Formation
    from licm_swarm.geometry import leader_goal, stop_reached, stop_rule

    sc = _stop_scenario(law)
    form = Formation.from_scenario(sc)
    rng = np.random.default_rng(seed)
    leader = form.leader
    # the formation in its slots around the leader, a little off; the leader r from the target
    q = form.target + np.array([r * math.cos(theta), r * math.sin(theta)]) + (form.offsets - form.offsets[leader])
    q = q + rng.normal(0.0, spread, q.shape)
    q[leader] = form.target + np.array([r * math.cos(theta), r * math.sin(theta)])
    alive = np.ones(form.n, dtype=bool)
    if dead:
        alive[(leader + dead) % form.n] = False  # a body: a source of its own near the formation
    stop = sc.stop
    goal = leader_goal(sc, form, q, alive, leader)
    expected = stop_reached(q, form, leader, alive, stop.arrival_tolerance, stop.formation_tolerance, goal)
    assert stop_rule(sc, form, q, alive, leader) == expected


def test_the_stop_rules_shortcut_is_taken_and_both_answers_happen():
    """The property above is not empty: arrivals and non-arrivals both occur near the target, and
    far from it the goal is not worked out at all."""
    from unittest import mock

    from licm_swarm import geometry
    from licm_swarm.formation import Formation

    sc = _stop_scenario("licm")
    form = Formation.from_scenario(sc)
    at_target = form.target + (form.offsets - form.offsets[form.leader])  # the leader senses the obstacles there
    goal = geometry.leader_goal(sc, form, at_target, np.ones(form.n, bool), form.leader)
    assert np.linalg.norm(goal - form.target) > 0.3  # the obstacle on the target moves the goal
    settled = goal + (form.offsets - form.offsets[form.leader])
    assert geometry.stop_rule(sc, form, settled, np.ones(form.n, bool), form.leader)
    assert not geometry.stop_rule(sc, form, settled + 0.5, np.ones(form.n, bool), form.leader)
    with mock.patch.object(geometry, "leader_goal", side_effect=AssertionError("worked out far from the target")):
        assert not geometry.stop_rule(sc, form, settled + 10.0, np.ones(form.n, bool), form.leader)


@FAST
@given(
    u=st.lists(st.tuples(finite_or_not | st.sampled_from([0.0, -0.0, 1e-13, 5e-13]), finite_or_not | st.sampled_from([0.0, -0.0, 1e-13])),
               min_size=0, max_size=80),
    seed=st.integers(0, 2**31),
)
def test_headings_are_the_c_librarys_atan2_of_the_moving_rows_on_both_paths(u, seed):
    # numpy's arctan2 is chosen by the CPU (its AVX-512 one differs in the last bit): headings are
    # math.atan2 row by row, the same on every machine, whether the batch is small or not
    from licm_swarm.geometry import update_heading

    a = np.array(u, dtype=float).reshape(-1, 2)
    before = np.random.default_rng(seed).uniform(-math.pi, math.pi, len(a))
    got = update_heading(before, a)
    want = [math.atan2(y, x) if abs(x) + abs(y) > 1e-12 else h for (x, y), h in zip(a.tolist(), before.tolist())]
    assert got.dtype == np.float64 and got.shape == (len(a),)
    assert got.tobytes() == np.array(want, dtype=float).tobytes()
