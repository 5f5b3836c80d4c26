"""The viewer's pure core (licm_swarm.view.frames, animate.frame_rows): numpy in, numpy out."""

from __future__ import annotations

import numpy as np
import pytest

from licm_swarm.scenarios import resolve
from licm_swarm.view import frames
from licm_swarm.view.animate import frame_rows


def test_lambda2_of_known_graphs():
    path = np.zeros((3, 3), dtype=bool)
    path[0, 1] = path[1, 2] = True  # one direction is enough: i ~ j when a message went either way
    assert frames.lambda2(path, np.ones(3, dtype=bool)) == pytest.approx(1.0)
    complete = ~np.eye(4, dtype=bool)
    assert frames.lambda2(complete, np.ones(4, dtype=bool)) == pytest.approx(4.0)
    split = np.zeros((4, 4), dtype=bool)
    split[0, 1] = split[2, 3] = True
    assert frames.lambda2(split, np.ones(4, dtype=bool)) == pytest.approx(0.0, abs=1e-12)
    # a dead agent is not part of the graph: the path without its middle is disconnected
    assert frames.lambda2(path, np.array([True, False, True])) == pytest.approx(0.0, abs=1e-12)
    assert frames.lambda2(complete, np.array([True, False, False, False])) == 0.0


def test_lambda2_batch_is_lambda2_tick_by_tick():
    rng = np.random.default_rng(7)
    connected = rng.random((30, 7, 7)) < 0.3
    alive = rng.random((30, 7)) < 0.8
    alive[0] = False
    alive[1] = [True] + [False] * 6
    got = frames.lambda2_batch(connected, alive)
    want = [frames.lambda2(connected[r], alive[r]) for r in range(30)]
    assert np.allclose(got, want, atol=1e-9)
    assert (got > 1e-9).any() and (got < 1e-9).any()


def test_link_state_puts_dropped_over_late_over_delivered():
    delivered = np.array([[0, 1, 1, 1], [0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]], dtype=np.uint8)
    late = np.array([[0, 0, 1, 1], [0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]], dtype=np.uint8)
    dropped = np.array([[0, 0, 0, 1], [1, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]], dtype=np.uint8)
    state = frames.link_state(delivered, late, dropped)
    names = [frames.LINK_STATES[v] for v in state[0]]
    assert names == ["silent", "delivered", "late", "dropped"]
    assert frames.LINK_STATES[state[1, 0]] == "dropped"
    assert frames.link_state(delivered, None, None)[0].tolist() == [0, 1, 1, 1]


def test_link_halves_run_from_the_sender_to_the_midpoint_and_fade_with_age():
    q = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 4.0]])
    in_range = np.zeros((3, 3), dtype=bool)
    in_range[0, 1] = in_range[1, 0] = in_range[2, 0] = True
    state = np.zeros((3, 3), dtype=np.int8)
    state[0, 1] = 1
    age = np.full((3, 3), -1, dtype=np.int32)
    age[0, 1], age[1, 0] = 0, 3
    seg, col, pairs = frames.link_halves(q, in_range, state, age)
    assert pairs.tolist() == [[0, 1], [1, 0], [2, 0]]
    assert seg.tolist() == [[[0, 0], [1, 0]], [[2, 0], [1, 0]], [[0, 4], [0, 2]]]
    assert col[0, :3].tolist() == list(frames.LINK_DELIVERED) and col[0, 3] == 255
    assert col[1, 3] == 255 - 3 * frames.AGE_FADE
    assert col[2, 3] == frames.MIN_ALPHA  # never delivered


def test_agent_colors_and_desired_positions():
    alive = np.array([True, True, False, True])
    frozen = np.array([False, True, False, False])
    c = frames.agent_colors(alive, frozen, leader=3)
    assert [tuple(x) for x in c] == [frames.FOLLOWER, frames.FROZEN, frames.DEAD, frames.LEADER]
    offsets = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    q = np.array([[5.0, 5.0], [0.0, 0.0], [0.0, 0.0]])
    assert frames.desired_positions(q, 0, offsets).tolist() == [[5, 5], [6, 5], [5, 6]]


def test_ideal_links_are_the_live_pairs_in_range():
    q = np.array([[[0.0, 0.0], [1.0, 0.0], [10.0, 0.0]]])
    links = frames.ideal_links(q, np.array([[True, True, True]]), rho_com=2.0)
    assert links.in_range[0].tolist() == [[False, True, False], [True, False, False], [False, False, False]]
    links = frames.ideal_links(q, np.array([[True, False, True]]), rho_com=20.0)
    assert links.in_range[0].tolist() == [[False, False, True], [False, False, False], [True, False, False]]


def test_timelines_carry_the_cumulative_loss_across_batches():
    scenario = resolve(shape="triangle", config=None, agents=None, overrides=[])
    static = frames.RunStatic.of(scenario)
    n = static.n
    q = np.repeat(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])[None], 4, axis=0)
    alive = np.ones((4, n), dtype=bool)
    one = np.ones((4, n, n), dtype=np.uint8) - np.eye(n, dtype=np.uint8)[None]
    dropped = np.zeros_like(one)
    dropped[:, 0, 1] = 1
    links = frames.LinkTicks(one.astype(bool), one - dropped, np.zeros((4, n, n), np.int32), one, dropped, np.zeros_like(one))
    ticks = frames.SwarmTicks(np.arange(4), q, alive, np.zeros((4, n), bool), np.full(4, n - 1), np.zeros((4, n), bool),
                              np.array([0, 1, 0, 2]), links)
    state = frames.TimelineState(n)
    first = frames.timelines(static, ticks.rows(slice(0, 2)), state)
    second = frames.timelines(static, ticks.rows(slice(2, 4)), state)
    assert np.concatenate([first.injected, second.injected]).tolist() == [1, 2, 3, 4]
    assert np.concatenate([first.unaccounted, second.unaccounted]).tolist() == [0, 0, 0, 0]  # every sent one accounted for
    assert np.concatenate([first.late_cmds, second.late_cmds]).tolist() == [0, 1, 1, 3]


def test_fault_windows_and_frame_rows():
    windows = [frames.FaultWindow("a", 2, 4), frames.FaultWindow("b", 3, None)]
    active = frames.fault_active(windows, np.arange(6))
    assert active[:, 0].tolist() == [False, False, True, True, False, False]
    assert active[:, 1].tolist() == [False, False, False, True, True, True]
    assert frame_rows(0) == []
    assert frame_rows(5, 10) == [0, 1, 2, 3, 4]
    rows = frame_rows(1001, 200)
    assert rows[0] == 0 and rows[-1] == 1000 and len(rows) <= 201 and np.all(np.diff(rows) > 0)


def test_the_web_viewer_plays_the_newest_data_first_to_a_late_viewer(monkeypatch):
    """A viewer that connects mid-run is shown the moment it connected first, not tick 0 (docs/live-view.md)."""
    import subprocess

    from licm_swarm.view import server

    started: list[list[str]] = []

    class Refused(Exception):
        pass

    def popen(args, **kwargs):
        started.append(list(args))
        raise Refused

    monkeypatch.setattr(subprocess, "Popen", popen)
    viewer = server.ViewerServer(web=True)
    try:
        viewer.__enter__()
    except Refused:
        pass
    finally:
        viewer.close()
    assert started and "--serve-web" in started[0] and "--newest-first" in started[0]


def test_the_live_viewers_log_is_in_the_run_directory(monkeypatch, tmp_path):
    """The live view's viewer writes its log into the run's logs/, not the temp dir: a supervisor killed
    mid-run (no close) leaves nothing there."""
    import subprocess
    import tempfile

    from licm_swarm.view import server

    temp = tmp_path / "tmp"
    temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(temp))

    class Refused(Exception):
        pass

    def popen(args, **kwargs):
        raise Refused

    monkeypatch.setattr(subprocess, "Popen", popen)
    viewer = server.ViewerServer(web=True, log_dir=tmp_path / "run" / "logs")
    try:
        viewer.__enter__()
    except Refused:
        pass
    assert list(temp.iterdir()) == []  # before close too: what a SIGKILL would leave
    viewer.close()
    assert (tmp_path / "run" / "logs" / "viewer.log").is_file() and list(temp.iterdir()) == []
