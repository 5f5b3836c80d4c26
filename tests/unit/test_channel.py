"""The emulated radio (world/channel.py): range-limited delivery, loss, delay, and the per-tick link
conditions that the fault schedule (delay, loss, burst, partition) sets.  Pure and seeded."""

from __future__ import annotations

import math

import numpy as np
import pytest

from licm_swarm.config import FaultConfig
from licm_swarm.world.channel import Broadcast, Channel, LinkConditions, in_range_matrix


def zeros(n: int) -> np.ndarray:
    return np.zeros((n, n))


def no_delay(n: int) -> np.ndarray:
    return np.zeros((n, n), dtype=np.int64)


def everyone(q: np.ndarray, tick: int = 0) -> list[Broadcast]:
    return [Broadcast(i, tick, tick + 1, (float(q[i, 0]), float(q[i, 1]))) for i in range(len(q))]


def delivered_links(due: dict[int, list[Broadcast]]) -> set[tuple[int, int]]:
    return {(b.sender, r) for r, items in due.items() for b in items}


def binomial_99(n: int, p: float) -> tuple[float, float]:
    """99% interval of a Binomial(n, p) count (normal approximation, fine for n p (1-p) >> 1)."""
    half = 2.576 * math.sqrt(n * p * (1 - p))
    return n * p - half, n * p + half


# ------------------------------------------------------------------------------------------
# in range


def test_in_range_matrix_hand_case():
    # x = 0, 1, 2.5, 10 on a line, rho_com 2.5: 0-1 (1), 0-2 (2.5, on the boundary: in), 1-2 (1.5)
    q = np.array([[0.0, 0.0], [1.0, 0.0], [2.5, 0.0], [10.0, 0.0]])
    m = in_range_matrix(q, np.ones(4, dtype=bool), 2.5)
    expected = np.zeros((4, 4), dtype=bool)
    for a, b in [(0, 1), (0, 2), (1, 2)]:
        expected[a, b] = expected[b, a] = True
    np.testing.assert_array_equal(m, expected)
    # a dead agent neither sends nor receives
    alive = np.array([True, False, True, True])
    m = in_range_matrix(q, alive, 2.5)
    assert not m[1].any() and not m[:, 1].any()
    assert m[0, 2] and m[2, 0]


def test_in_range_matrix_diagonal_is_false_even_for_coincident_agents():
    q = np.zeros((3, 2))  # all at the same point: every pair at distance 0 <= rho_com
    m = in_range_matrix(q, np.ones(3, dtype=bool), 1.0)
    assert not m.diagonal().any()
    assert m.sum() == 6


# ------------------------------------------------------------------------------------------
# Channel: delivery


def test_delivery_is_exactly_the_links_within_rho_com():
    rng = np.random.default_rng(7)
    n, rho = 14, 3.0
    q = rng.uniform(0.0, 8.0, size=(n, 2))
    ch = Channel(n, seed=1)
    res = ch.transmit(0, everyone(q), q, np.ones(n, dtype=bool), rho, zeros(n), no_delay(n))
    dist = np.linalg.norm(q[:, None] - q[None], axis=2)
    within = {(s, r) for s in range(n) for r in range(n) if s != r and dist[s, r] <= rho}
    beyond = {(s, r) for s in range(n) for r in range(n) if s != r and dist[s, r] > rho}
    assert within and beyond  # the layout has both kinds of links
    got = delivered_links(ch.due(0))
    assert got == within  # all within range, nothing beyond
    np.testing.assert_array_equal(res.passed, res.in_range)
    assert not res.dropped.any()


def test_delivered_broadcast_carries_what_was_sent_sorted_by_sender():
    n = 4
    q = np.array([[0.0, 0.0], [0.5, 0.0], [1.0, 0.0], [1.5, 0.0]])
    ch = Channel(n, seed=0)
    sent = [Broadcast(3, 12, 40, (1.5, 0.0)), Broadcast(0, 12, 7, (0.0, 0.0)), Broadcast(2, 12, 9, (1.0, 0.0))]
    ch.transmit(12, sent, q, np.ones(n, dtype=bool), 10.0, zeros(n), no_delay(n))
    due = ch.due(12)
    assert [b.sender for b in due[1]] == [0, 2, 3]  # agent 1 did not broadcast; order by sender
    assert due[1][2] == Broadcast(3, 12, 40, (1.5, 0.0))
    assert [b.sender for b in due[3]] == [0, 2]  # never its own broadcast
    assert [b.sender for b in due[0]] == [2, 3]


def test_dead_agents_neither_send_nor_receive():
    n = 3
    q = np.zeros((n, 2))
    alive = np.array([True, False, True])
    ch = Channel(n, seed=0)
    res = ch.transmit(0, everyone(q), q, alive, 5.0, zeros(n), no_delay(n))
    assert not res.sent[1].any() and not res.sent[:, 1].any()
    assert delivered_links(ch.due(0)) == {(0, 2), (2, 0)}


def test_delay_d_delivers_at_tick_k_plus_d():
    n = 3
    q = np.zeros((n, 2))
    delay = np.array([[0, 2, 5], [1, 0, 0], [3, 3, 0]])
    ch = Channel(n, seed=0)
    k = 10
    ch.transmit(k, everyone(q, k), q, np.ones(n, dtype=bool), 1.0, zeros(n), delay)
    expected = {(s, r): k + int(delay[s, r]) for s in range(n) for r in range(n) if s != r}
    np.testing.assert_array_equal(ch.in_flight(), (np.ones((n, n)) - np.eye(n)).astype(np.int64))
    seen: dict[tuple[int, int], int] = {}
    for tick in range(k, k + 7):
        for link in delivered_links(ch.due(tick)):
            assert link not in seen, link  # delivered once
            seen[link] = tick
    assert seen == expected
    assert not ch.in_flight().any()
    # the delivered copy is the tick-k broadcast
    ch.transmit(20, [Broadcast(0, 20, 99, (1.0, 2.0))], q, np.ones(n, dtype=bool), 1.0, zeros(n), delay)
    assert ch.due(22)[1] == [Broadcast(0, 20, 99, (1.0, 2.0))]


def test_in_flight_counts_per_link_and_discard_to_forgets_a_dead_receiver():
    n = 3
    q = np.zeros((n, 2))
    delay = np.full((n, n), 4, dtype=np.int64)
    ch = Channel(n, seed=0)
    for k in range(3):  # three ticks of broadcasts, all still in flight (due at 4, 5, 6)
        ch.transmit(k, everyone(q, k), q, np.ones(n, dtype=bool), 1.0, zeros(n), delay)
    counts = ch.in_flight()
    np.testing.assert_array_equal(counts, 3 * (np.ones((n, n)) - np.eye(n)))
    ch.discard_to(1)
    counts = ch.in_flight()
    assert not counts[:, 1].any()
    assert counts[0, 2] == 3 and counts[1, 0] == 3
    assert all(1 not in ch.due(t) for t in range(4, 7))


def test_loss_one_drops_everything():
    n = 5
    q = np.zeros((n, 2))
    ch = Channel(n, seed=3)
    for k in range(20):
        res = ch.transmit(k, everyone(q, k), q, np.ones(n, dtype=bool), 1.0, np.ones((n, n)), no_delay(n))
        assert res.sent.sum() == n * (n - 1)
        np.testing.assert_array_equal(res.dropped, res.sent)
        assert not res.passed.any()
        assert ch.due(k) == {}
    assert not ch.in_flight().any()


def test_loss_probability_is_honoured_within_a_99_percent_binomial_interval():
    n, ticks, p = 10, 200, 0.3
    q = np.zeros((n, 2))
    ch = Channel(n, seed=11)
    loss = np.full((n, n), p)
    dropped = sent = 0
    for k in range(ticks):
        res = ch.transmit(k, everyone(q, k), q, np.ones(n, dtype=bool), 1.0, loss, no_delay(n))
        dropped += int(res.dropped.sum())
        sent += int(res.sent.sum())
        # what is not dropped is delivered
        assert len(delivered_links(ch.due(k))) == int(res.passed.sum()) == int(res.sent.sum() - res.dropped.sum())
    assert sent == ticks * n * (n - 1)
    lo, hi = binomial_99(sent, p)
    assert lo <= dropped <= hi, (dropped, lo, hi)


def test_same_seed_same_drops_other_seed_other_drops():
    n = 6
    rng = np.random.default_rng(0)
    q = rng.uniform(0, 3, size=(n, 2))

    def drops(seed: int) -> list[bytes]:
        ch = Channel(n, seed)
        out = []
        for k in range(30):
            res = ch.transmit(k, everyone(q, k), q, np.ones(n, dtype=bool), 2.5, np.full((n, n), 0.5), no_delay(n))
            out.append(res.dropped.tobytes())
        return out

    assert drops(5) == drops(5)
    assert drops(5) != drops(6)


def test_diagonal_of_loss_and_delay_is_never_used():
    # poison the diagonal (certain loss, a negative delay): nothing changes for the real links
    n = 4
    q = np.zeros((n, 2))
    loss = zeros(n)
    np.fill_diagonal(loss, 1.0)
    delay = no_delay(n)
    np.fill_diagonal(delay, -5)
    ch = Channel(n, seed=0)
    res = ch.transmit(3, everyone(q, 3), q, np.ones(n, dtype=bool), 1.0, loss, delay)
    assert not res.dropped.any() and not res.sent.diagonal().any() and not res.in_range.diagonal().any()
    assert len(delivered_links(ch.due(3))) == n * (n - 1)
    assert ch.due(-2) == {}
    assert not ch.in_flight().diagonal().any()


# ------------------------------------------------------------------------------------------
# LinkConditions: base channel and faults


def conditions(n: int, faults: list[FaultConfig], loss: float = 0.0, delay: int = 0, jitter: int = 0, seed: int = 0, rate_hz=None):
    return LinkConditions(n, loss, delay, jitter, faults, seed, rate_hz)


def test_base_channel_conditions():
    lc = conditions(4, [], loss=0.2, delay=3)
    for tick in (0, 1, 50):
        loss, delay = lc.at(tick)
        assert loss.shape == delay.shape == (4, 4)
        np.testing.assert_allclose(loss, 0.2, atol=1e-15)
        assert delay.dtype.kind == "i"
        np.testing.assert_array_equal(delay, 3)


def test_base_jitter_spans_delay_to_delay_plus_jitter():
    lc = conditions(5, [], delay=2, jitter=3, seed=4)
    seen = set()
    for tick in range(200):
        _, delay = lc.at(tick)
        seen |= set(np.unique(delay).tolist())
    assert seen == {2, 3, 4, 5}


def test_link_conditions_are_seeded():
    def run(seed: int):
        lc = conditions(4, [FaultConfig(kind="burst", p_good_bad=0.2, p_bad_good=0.3)], delay=1, jitter=4, seed=seed)
        return [tuple(a.tobytes() for a in lc.at(t)) for t in range(40)]

    assert run(1) == run(1)
    assert run(1) != run(2)


def test_partition_cuts_exactly_the_crossing_links_inside_its_window():
    n = 5
    lc = conditions(n, [FaultConfig(kind="partition", agents=[1, 2], start=10, end=20)])
    group = np.array([True, True, False, False, False])
    crossing = group[:, None] != group[None, :]
    for tick in range(25):
        loss, _ = lc.at(tick)
        if 10 <= tick < 20:
            np.testing.assert_array_equal(loss[crossing], 1.0)
            np.testing.assert_array_equal(loss[~crossing], 0.0)  # inside each side: untouched
        else:
            np.testing.assert_array_equal(loss, 0.0)


def test_partition_through_the_channel_delivers_nothing_across():
    n = 4
    q = np.zeros((n, 2))
    lc = conditions(n, [FaultConfig(kind="partition", agents=[4], start=2, end=4)], loss=0.0)
    ch = Channel(n, seed=0)
    per_tick = []
    for k in range(6):
        loss, delay = lc.at(k)
        ch.transmit(k, everyone(q, k), q, np.ones(n, dtype=bool), 1.0, loss, delay)
        per_tick.append(delivered_links(ch.due(k)))
    cut = {(3, r) for r in range(3)} | {(s, 3) for s in range(3)}
    full = {(s, r) for s in range(n) for r in range(n) if s != r}
    assert per_tick[0] == per_tick[1] == per_tick[4] == per_tick[5] == full
    assert per_tick[2] == per_tick[3] == full - cut


def test_delay_fault_only_on_its_links_and_only_in_its_window():
    n = 4
    f = FaultConfig(kind="delay", ticks=4, links=[(1, 2), (3, 1)], start=5, end=8)
    lc = conditions(n, [f], delay=1)
    hit = np.zeros((n, n), dtype=bool)
    hit[0, 1] = hit[2, 0] = True  # directed: sender 1 -> receiver 2 and 3 -> 1 (1-based)
    for tick in range(11):
        _, delay = lc.at(tick)
        if 5 <= tick < 8:
            np.testing.assert_array_equal(delay[hit], 5)
            np.testing.assert_array_equal(delay[~hit], 1)
            assert delay[1, 0] == 1  # the reverse link is not delayed
        else:
            np.testing.assert_array_equal(delay, 1)


def test_delay_fault_with_jitter_stays_in_range_and_open_ended_window():
    f = FaultConfig(kind="delay", ticks=2, jitter=2, start=3)
    lc = conditions(3, [f])
    off = ~np.eye(3, dtype=bool)
    seen = set()
    for tick in range(100):
        _, delay = lc.at(tick)
        if tick < 3:
            np.testing.assert_array_equal(delay, 0)
        else:
            seen |= set(delay[off].tolist())
    assert seen == {2, 3, 4}


def test_fault_jitter_is_independent_of_the_base_jitter():
    # base channel jitter 0..2 plus a delay fault's jitter 0..2: two independent uniform extras,
    # so every total 0..4 occurs (with one shared random draw only 0, 2 and 4 could)
    lc = conditions(3, [FaultConfig(kind="delay", jitter=2)], jitter=2, seed=0)
    off = ~np.eye(3, dtype=bool)
    seen = set()
    for tick in range(300):
        seen |= set(lc.at(tick)[1][off].tolist())
    assert seen == {0, 1, 2, 3, 4}


@pytest.mark.parametrize(
    "ms, rate_hz, ticks",
    [
        (50.0, 20.0, 1),  # exactly one 50 ms period
        (51.0, 20.0, 2),  # rounded up
        (100.0, 20.0, 2),
        (1.0, 20.0, 1),
        (250.0, 10.0, 3),  # 2.5 periods -> 3
        (30.0, 100.0, 3),
    ],
)
def test_delay_in_ms_becomes_ticks_rounded_up(ms, rate_hz, ticks):
    lc = conditions(3, [FaultConfig(kind="delay", ms=ms)], rate_hz=rate_hz)
    _, delay = lc.at(0)
    off = ~np.eye(3, dtype=bool)
    np.testing.assert_array_equal(delay[off], ticks)


def test_jitter_ms_becomes_ticks():
    # 20 Hz: jitter 100 ms = 2 ticks on top of ms 50 = 1 tick -> delays 1..3
    lc = conditions(3, [FaultConfig(kind="delay", ms=50.0, jitter_ms=100.0)], rate_hz=20.0, seed=2)
    off = ~np.eye(3, dtype=bool)
    seen = set()
    for tick in range(100):
        seen |= set(lc.at(tick)[1][off].tolist())
    assert seen == {1, 2, 3}


def test_loss_fault_combines_with_base_loss_on_its_links():
    n = 3
    lc = conditions(n, [FaultConfig(kind="loss", p=0.5, links=[(2, 3)], start=1, end=2)], loss=0.2)
    loss0, _ = lc.at(0)
    np.testing.assert_allclose(loss0, 0.2, atol=1e-15)
    loss1, _ = lc.at(1)
    # survive both: 0.8 * 0.5 = 0.4 -> loss 0.6 on link 2 -> 3 only
    assert loss1[1, 2] == pytest.approx(0.6, abs=1e-15)
    others = np.ones((n, n), dtype=bool)
    others[1, 2] = False
    np.testing.assert_allclose(loss1[others], 0.2, atol=1e-15)


def test_faults_on_all_links_leave_the_diagonal_alone():
    n = 4
    faults = [FaultConfig(kind="loss", p=1.0), FaultConfig(kind="delay", ticks=7)]
    loss, delay = conditions(n, faults).at(0)
    off = ~np.eye(n, dtype=bool)
    np.testing.assert_array_equal(loss[off], 1.0)
    np.testing.assert_array_equal(delay[off], 7)
    np.testing.assert_array_equal(loss.diagonal(), 0.0)
    np.testing.assert_array_equal(delay.diagonal(), 0)


def _burst(p: float, **kw) -> FaultConfig:
    # Gilbert-Elliott with a lossless good state, a lossy bad state, mean burst 4 ticks, mean loss p
    return FaultConfig(kind="burst", p_good_bad=p * 0.25 / (1 - p), p_bad_good=0.25, loss_good=0.0, loss_bad=1.0, **kw)


def _drop_series(n: int, fault: FaultConfig, ticks: int, seed: int) -> np.ndarray:
    """(ticks, links) bool: which broadcasts the channel actually dropped, all links in range."""
    q = np.zeros((n, 2))
    lc = conditions(n, [fault], seed=seed)
    ch = Channel(n, seed)
    off = ~np.eye(n, dtype=bool)
    out = []
    for k in range(ticks):
        loss, delay = lc.at(k)
        res = ch.transmit(k, everyone(q, k), q, np.ones(n, dtype=bool), 1.0, loss, delay)
        ch.due(k)
        out.append(res.dropped[off])
    return np.array(out)


def _p_loss_after_loss(drops: np.ndarray) -> float:
    prev, cur = drops[:-1], drops[1:]
    return float((prev & cur).sum() / prev.sum())


def test_burst_loss_has_the_configured_mean_and_comes_in_bursts():
    p = 0.2
    burst = _drop_series(6, _burst(p), 2000, seed=3)
    mean = float(burst.mean())
    assert abs(mean - p) < 0.02, mean
    after = _p_loss_after_loss(burst)
    assert after > 0.6, after  # the bad state persists: 1 - p_bad_good = 0.75
    # Bernoulli loss of the same mean is memoryless
    bern = _drop_series(6, FaultConfig(kind="loss", p=p), 2000, seed=3)
    assert abs(float(bern.mean()) - p) < 0.02
    assert abs(_p_loss_after_loss(bern) - p) < 0.03
    assert after > 2.5 * _p_loss_after_loss(bern)


def test_burst_acts_only_inside_its_window():
    n = 4
    lc = conditions(n, [_burst(0.5, start=50, end=150)], seed=1)
    inside = []
    for tick in range(200):
        loss, _ = lc.at(tick)
        if 50 <= tick < 150:
            inside.append(loss)
        else:
            np.testing.assert_array_equal(loss, 0.0)
    inside = np.array(inside)
    assert set(np.unique(inside).tolist()) <= {0.0, 1.0}  # good state lossless, bad state certain
    assert 0.3 < inside[:, ~np.eye(n, dtype=bool)].mean() < 0.7


# ------------------------------------------------------------------------------------------
# the plain-Python schedule of small ideal ticks equals numpy's


@pytest.mark.parametrize("seed", range(40))
def test_small_ideal_transmit_equals_the_numpy_path(seed, monkeypatch):
    from licm_swarm.world import channel as channel_module

    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, channel_module.SMALL_CHANNEL + 1))
    q = rng.uniform(0.0, 6.0, size=(n, 2))
    if n > 2 and seed % 3 == 0:
        q[1] = q[0] + [2.5, 0.0]  # exactly on the boundary of rho_com
    alive = rng.random(n) < 0.8
    heard = [b for b in everyone(q, 7) if alive[b.sender] and rng.random() < 0.9]
    after = int(rng.integers(0, 3))
    delay = np.full((n, n), after, dtype=np.int64)
    small, big = Channel(n, seed), Channel(n, seed)
    got = small.transmit(7, heard, q, alive, 2.5, zeros(n), delay)
    monkeypatch.setattr(channel_module, "SMALL_CHANNEL", 0)
    want = big.transmit(7, heard, q, alive, 2.5, zeros(n), delay)
    for name in ("in_range", "sent", "dropped", "passed"):
        assert getattr(got, name).dtype == getattr(want, name).dtype == np.bool_
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    assert small.due(7 + after) == big.due(7 + after)
    assert not small.due(7 + after + 1) and not small._pending


def test_the_small_path_is_taken_only_for_an_ideal_uniform_channel():
    n = 4
    q = np.zeros((n, 2))
    ch = Channel(n, 0)
    assert ch._uniform_delay(zeros(n), np.full((n, n), 2, dtype=np.int64)) == 2
    assert ch._uniform_delay(np.full((n, n), 0.1), no_delay(n)) is None  # loss: draws
    jitter = no_delay(n)
    jitter[0, 1] = 1
    assert ch._uniform_delay(zeros(n), jitter) is None  # several due ticks
    res = ch.transmit(0, everyone(q), q, np.ones(n, dtype=bool), 1.0, np.full((n, n), 1.0), no_delay(n))
    assert res.dropped.sum() == n * (n - 1)  # the lossy path ran: every link dropped
