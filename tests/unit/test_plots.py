"""Figures of a run: the pure helpers against hand-built trajectories, and the PNGs of real runs."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import struct
import time
from pathlib import Path

import numpy as np
import pytest
from matplotlib import font_manager, ft2font

from licm_swarm.scenarios import resolve
from licm_swarm.supervisor import plots
from licm_swarm.supervisor.results import load_trajectory
from licm_swarm.supervisor.sim import run_sim
from licm_swarm.world import physics

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
FIGURES = ("paths.png", "scenes.png", "errors.png")


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) from the IHDR chunk; fails on anything that is not a PNG."""
    head = path.read_bytes()[:24]
    assert head[:8] == PNG_SIGNATURE, f"{path.name} is not a PNG"
    assert head[12:16] == b"IHDR"
    return struct.unpack(">II", head[16:24])


def assert_figures(run_dir: Path, written: list[Path]) -> None:
    assert [p.name for p in written] == list(FIGURES)
    for name in FIGURES:
        path = run_dir / name
        assert path.exists(), name
        width, height = png_size(path)
        assert 600 <= width <= 4000 and 600 <= height <= 4000, (name, width, height)
        assert path.stat().st_size > 20_000, name  # a blank canvas compresses to a few kB


def quiet(*_args) -> None:
    pass


@pytest.fixture(scope="module")
def triangle_run(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("plots") / "run"
    assert run_sim(resolve("triangle"), run_dir, plots=True, echo=quiet) == 0
    return run_dir


# -- scene selection on a hand-built trajectory ---------------------------------------------------
# Agent 1 (index 1, the leader) walks along y = 0: q = (k, 0). Agent 0 trails it at (k - 2, 0.5).
# One obstacle at (5, 0) with rho_m = 1: the leader is within 1 of it first at k = 4 (distance 1),
# the follower when |k - 7| <= sqrt(0.75), first at k = 7.
K = 9


def hand_trajectory(follower_y: float = 0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    k = np.arange(K, dtype=float)
    q = np.zeros((K, 2, 2))
    q[:, 0] = np.column_stack([k - 2, np.full(K, follower_y)])
    q[:, 1] = np.column_stack([k, np.zeros(K)])
    return q, np.full(K, 1), np.ones((K, 2), dtype=bool)


OBSTACLE = np.array([[5.0, 0.0]])


def test_scenes_pick_first_encounters():
    q, leader, alive = hand_trajectory()
    scenes = plots.choose_scenes(q, leader, alive, OBSTACLE, rho_m=1.0)
    assert [s.index for s in scenes] == [0, 4, 7, K - 1]
    assert all(s.happened for s in scenes)
    assert scenes[1].title.startswith("(b)") and "leader" in scenes[1].title


def test_scene_without_follower_encounter_falls_back_to_nearest_approach():
    q, leader, alive = hand_trajectory(follower_y=3.0)  # never closer than 3
    scenes = plots.choose_scenes(q, leader, alive, OBSTACLE, rho_m=1.0)
    assert scenes[1].index == 4 and scenes[1].happened
    assert scenes[2].index == 7 and not scenes[2].happened  # nearest: (5, 3) at k = 7
    assert "no encounter" in scenes[2].title


def test_scenes_follow_the_leader_of_each_tick():
    q, _, alive = hand_trajectory()
    leader = np.array([1, 1, 1] + [0] * (K - 3))  # failover to agent 0 at row 3
    scenes = plots.choose_scenes(q, leader, alive, OBSTACLE, rho_m=1.0)
    # the leader is now agent 0 (first within range at k = 7); agent 1 is the follower (k = 4): the
    # follower's scene comes first, as (b), so that the panels read in time order
    assert [s.index for s in scenes] == [0, 4, 7, K - 1]
    assert scenes[1].title == "(b) follower meets an obstacle" and scenes[2].title == "(c) leader meets an obstacle"


def test_dead_agents_do_not_meet_obstacles():
    q, leader, alive = hand_trajectory()
    alive[6:, 0] = False  # the follower dies before it reaches the obstacle
    scenes = plots.choose_scenes(q, leader, alive, OBSTACLE, rho_m=1.0)
    assert not scenes[2].happened
    assert scenes[2].index == 5  # nearest approach while alive: (3, 0.5) at k = 5


def test_scenes_without_obstacles_and_not_arrived():
    q, leader, alive = hand_trajectory()
    scenes = plots.choose_scenes(q, leader, alive, np.zeros((0, 2)), rho_m=1.0, arrived=False)
    # no encounter to show: panels (b) and (c) do not repeat each other (or the start / end), they
    # show the run at a third and two thirds of its length and say so
    assert [s.index for s in scenes] == [0, K // 3, (2 * K) // 3, K - 1]
    assert [s.happened for s in scenes] == [True, False, False, False]
    assert "no obstacle met yet" in scenes[1].title and "no obstacle met yet" in scenes[2].title
    assert "not reached" in scenes[3].title


# -- error series ---------------------------------------------------------------------------------
def test_formation_error_series_by_hand():
    offsets = np.array([[-1.0, 0.0], [0.0, 0.0]])  # agent 0 one unit behind the leader (agent 1)
    q = np.array(
        [
            [[-1.0, 0.0], [0.0, 0.0]],  # in place: 0
            [[-1.0, 1.0], [0.0, 0.0]],  # agent 0 off by 1; the leader counts with 0
            [[9.0, 9.0], [0.0, 0.0]],  # agent 0 dead: only the leader
            [[9.0, 9.0], [5.0, 5.0]],  # nobody alive
        ]
    )
    alive = np.array([[True, True], [True, True], [False, True], [False, False]])
    err_max, err_rms = plots.formation_error_series(q, offsets, np.array([1, 1, 1, 1]), alive)
    np.testing.assert_allclose(err_max[:3], [0.0, 1.0, 0.0])
    np.testing.assert_allclose(err_rms[:3], [0.0, np.sqrt(0.5), 0.0])
    assert np.isnan(err_max[3]) and np.isnan(err_rms[3])


def test_formation_error_uses_the_leader_of_each_tick():
    offsets = np.array([[-1.0, 0.0], [0.0, 0.0], [0.0, -1.0]])
    q = np.array([[[-1.0, 0.0], [0.0, 2.0], [0.0, -1.0]]])  # agent 1 two units off its place
    alive = np.ones((1, 3), dtype=bool)
    # leader 1: agents 0 and 2 both look 2 off (errors 2, 0, 2); leader 0: only agent 1 does (0, 2, 0)
    _, rms_1 = plots.formation_error_series(q, offsets, np.array([1]), alive)
    _, rms_0 = plots.formation_error_series(q, offsets, np.array([0]), alive)
    assert rms_1[0] == pytest.approx(np.sqrt(8 / 3))
    assert rms_0[0] == pytest.approx(np.sqrt(4 / 3))


def test_target_distance_and_separation_series():
    q, leader, alive = hand_trajectory()
    dist = plots.target_distance_series(q, leader, np.array([8.0, 0.0]))
    np.testing.assert_allclose(dist, 8.0 - np.arange(K))
    sep = plots.agent_separation_series(q, alive)
    np.testing.assert_allclose(sep, np.hypot(2.0, 0.5))
    alive[:, 0] = False
    assert np.all(np.isinf(plots.agent_separation_series(q, alive)))


def test_error_series_matches_metrics_of_a_real_run(triangle_run):
    traj = load_trajectory(triangle_run)
    run = plots._load(triangle_run)
    err_max, err_rms = plots.formation_error_series(traj.q, run.form.offsets, traj.leader, traj.alive)
    metrics = json.loads((triangle_run / "metrics.json").read_text())
    assert err_max[-1] == pytest.approx(metrics["formation_error_max"], rel=1e-9)
    assert err_rms[-1] == pytest.approx(metrics["formation_error_rms"], rel=1e-9)
    row = len(traj.tick) // 3
    expect = physics.formation_errors(traj.q[row], run.form.offsets, int(traj.leader[row]), traj.alive[row])
    assert err_max[row] == pytest.approx(np.nanmax(expect))


# -- other helpers --------------------------------------------------------------------------------
def test_outline_indices_spread_and_skip_a_stall():
    q, leader, _ = hand_trajectory()
    assert plots.outline_indices(q, leader, 5) == [0, 2, 4, 6, 8]  # uniform motion: evenly spaced
    stalled = np.concatenate([q, np.repeat(q[-1:], 50, axis=0)])  # stands still for 50 more ticks
    picks = plots.outline_indices(stalled, np.full(len(stalled), 1), 5)
    assert picks[0] == 0 and picks[-1] == len(stalled) - 1
    positions = stalled[picks, 1]
    gaps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    assert np.all(gaps > 1.0), picks  # no two outlines drawn on the same spot
    assert plots.outline_indices(q[:1], leader[:1]) == [0]


def test_emptiest_corner():
    lower_left = np.random.default_rng(0).uniform(0, 3, size=(50, 2))
    corner, crowded = plots.emptiest_corner(lower_left, (0.0, 10.0), (0.0, 10.0))
    assert corner != "lower left" and crowded == 0.0
    upper_left = lower_left + [0.0, 7.0]
    corner, _ = plots.emptiest_corner(np.vstack([upper_left, lower_left + [7.0, 0.0]]), (0.0, 10.0), (0.0, 10.0))
    assert corner in ("upper right", "lower left")
    everywhere = np.array([[1.0, 1.0], [9.0, 1.0], [1.0, 9.0], [9.0, 9.0]])
    assert plots.emptiest_corner(everywhere, (0.0, 10.0), (0.0, 10.0))[1] == pytest.approx(0.25)


def test_srm_rows_from_events_or_from_rising_edges():
    traj = load_trajectory_like(ticks=6, n=2)
    traj.srm_active[2:4, 1] = True
    traj.srm_active[5, 0] = True
    events = [{"tick": 0, "kind": "start"}, {"tick": 3, "kind": "srm_trigger", "agent": 2}]
    assert plots.srm_trigger_rows(traj, events) == [(3, 1)]
    assert plots.srm_trigger_rows(traj, []) == [(2, 1), (5, 0)]  # no events file: rising edges


def test_death_rows_and_labels():
    alive = np.ones((5, 3), dtype=bool)
    alive[3:, 1] = False
    alive[:, 2] = False
    assert plots.death_rows(alive) == {1: 2, 2: 0}
    assert plots.agent_labels(3, 2) == ["R1", "R2", "Leader"]


def load_trajectory_like(ticks: int, n: int):
    from licm_swarm.supervisor.results import Trajectory

    return Trajectory(
        np.arange(ticks), np.zeros((ticks, n, 2)), np.zeros((ticks, n, 2)), np.zeros((ticks, n)),
        np.ones((ticks, n), dtype=bool), np.zeros((ticks, n), dtype=bool), np.full(ticks, n - 1),
    )


# -- whole figures --------------------------------------------------------------------------------
def test_sim_writes_three_pngs(triangle_run):
    assert_figures(triangle_run, [triangle_run / name for name in FIGURES])
    # and write_all redraws them, returning their paths
    for name in FIGURES:
        (triangle_run / name).unlink()
    assert_figures(triangle_run, plots.write_all(triangle_run))


def test_scenes_drawn_in_a_child_are_the_same_bytes_and_leave_nothing(triangle_run, tmp_path):
    """write_all draws the scenes in a forked child: the same PNGs as drawn one after the other,
    no child left, no file but the three."""
    run_dir = tmp_path / "parallel"
    shutil.copytree(triangle_run, run_dir)
    plots.write_all(run_dir, parallel=False)
    serial = {name: (run_dir / name).read_bytes() for name in FIGURES}
    before = set(run_dir.iterdir())
    children: list[int] = []
    fork = plots._draw_in_child

    def counted(draw):
        pid = fork(draw)
        children.append(pid)
        return pid

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(plots, "_draw_in_child", counted)
        assert_figures(run_dir, plots.write_all(run_dir))
    assert len(children) == 1 and children[0] is not None
    with pytest.raises(ChildProcessError):  # reaped: not a zombie, not running
        os.waitpid(children[0], os.WNOHANG)
    assert {name: (run_dir / name).read_bytes() for name in FIGURES} == serial
    assert set(run_dir.iterdir()) == before


def test_a_drawing_child_reads_its_fonts_through_file_offsets_of_its_own(triangle_run, tmp_path):
    """A forked child shares its parent's file offsets: the child that draws the scenes reopens the
    font files it inherited, so its reads cannot move this process's (two processes reading one
    font raced: 'FT_Load_Glyph ... invalid outline')."""
    run_dir = tmp_path / "fonts"
    shutil.copytree(triangle_run, run_dir)
    plots.write_all(run_dir, parallel=False)  # fonts opened here, and kept open by matplotlib
    # and one held here, as a cache would hold it (matplotlib's own font cache is emptied in a child)
    held = ft2font.FT2Font(font_manager.findfont("DejaVu Sans"))
    held.set_text("held", 0.0)
    fonts = []
    for name in os.listdir("/proc/self/fd"):
        with contextlib.suppress(OSError):
            if os.readlink(f"/proc/self/fd/{name}").lower().endswith(plots.FONT_SUFFIXES):
                fonts.append(int(name))
    assert fonts
    before = {fd: os.lseek(fd, 0, os.SEEK_CUR) for fd in fonts}

    def move_every_font_offset() -> None:  # what a child reading its fonts does to the offsets
        for fd in fonts:
            with contextlib.suppress(OSError):  # a font object the child dropped: closed there
                os.lseek(fd, before[fd] + 7919, os.SEEK_SET)

    pid = plots._draw_in_child(move_every_font_offset)
    assert pid is not None
    assert os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]) == 0
    assert {fd: os.lseek(fd, 0, os.SEEK_CUR) for fd in fonts} == before
    assert held.get_width_height()[0] > 0


def test_a_failed_child_is_drawn_again_here_and_an_error_here_stops_the_child(triangle_run, tmp_path):
    run_dir = tmp_path / "fallback"
    shutil.copytree(triangle_run, run_dir)
    (run_dir / "scenes.png").unlink()

    def failing_child(draw):
        pid = os.fork()
        if pid == 0:
            os._exit(1)  # a child that drew nothing
        return pid

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(plots, "_draw_in_child", failing_child)
        assert_figures(run_dir, plots.write_all(run_dir))  # the scenes too, drawn by this process
    # an error in this process while the child draws: the error is raised, the child is stopped
    children: list[int] = []

    def slow_child(draw):
        pid = os.fork()
        if pid == 0:
            time.sleep(60)
            os._exit(0)
        children.append(pid)
        return pid

    def broken(run, path):
        raise RuntimeError("drawing failed")

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(plots, "_draw_in_child", slow_child)
        mp.setattr(plots, "plot_errors", broken)
        t0 = time.monotonic()
        with pytest.raises(RuntimeError, match="drawing failed"):
            plots.write_all(run_dir)
    assert time.monotonic() - t0 < 30
    with pytest.raises(ChildProcessError):
        os.waitpid(children[0], os.WNOHANG)
    assert not [p for p in run_dir.iterdir() if p.name.startswith(".scenes-")]


@pytest.mark.filterwarnings("ignore:Some errors were detected")  # genfromtxt on the torn last row
def test_partial_run_from_csv_still_plots(triangle_run, tmp_path):
    run_dir = tmp_path / "partial"
    shutil.copytree(triangle_run, run_dir)
    for name in FIGURES:
        (run_dir / name).unlink()
    (run_dir / "trajectory.npz").unlink()
    lines = (run_dir / "trajectory.csv").read_text().splitlines()
    n = 3
    keep = lines[: 1 + n * 120] + [lines[1 + n * 120][:7]]  # 120 ticks and a torn last row
    (run_dir / "trajectory.csv").write_text("\n".join(keep))
    (run_dir / "metrics.json").write_text(json.dumps({"complete": False, "mode": "sim", "ticks": 0}))
    events = (run_dir / "events.jsonl").read_text().splitlines()
    (run_dir / "events.jsonl").write_text("\n".join(events[:1]) + '\n{"tick": 5, "ki')  # torn line
    assert len(load_trajectory(run_dir).tick) == 120
    assert_figures(run_dir, plots.write_all(run_dir))
    assert (run_dir / "paths.png").read_bytes() != (triangle_run / "paths.png").read_bytes()


def test_faults_are_drawn(triangle_run, tmp_path):
    """A dead agent, a leader handover, SRM triggers and a collision: everything still plots."""
    run_dir = tmp_path / "faults"
    shutil.copytree(triangle_run, run_dir)
    with np.load(run_dir / "trajectory.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["alive"][150:, 0] = False
    arrays["q"][150:, 0] = arrays["q"][149, 0]
    arrays["leader"][200:] = 1
    arrays["srm_active"][60:70, 1] = True
    np.savez_compressed(run_dir / "trajectory.npz", **arrays)
    extra = [
        {"tick": 60, "kind": "srm_trigger", "agent": 2},
        {"tick": 90, "kind": "collision", "agent": 3, "with_": "obstacle", "distance": 0.05},
        {"tick": 150, "kind": "crash", "agent": 1},
    ]
    with open(run_dir / "events.jsonl", "a", encoding="utf-8") as f:
        f.writelines(json.dumps(e) + "\n" for e in extra)
    assert_figures(run_dir, plots.write_all(run_dir))
    assert plots.death_rows(load_trajectory(run_dir).alive) == {0: 149}


def test_run_without_obstacles(tmp_path):
    scenario = resolve("triangle", overrides=["environment.obstacles=[]", "stop.k_max=40"])
    run_dir = tmp_path / "empty"
    assert run_sim(scenario, run_dir, plots=True, echo=quiet) == 1  # k_max: completed, not arrived
    assert_figures(run_dir, [run_dir / name for name in FIGURES])


# -- paths.png's zoom, the scenes' labels, the GIF's legend -----------------------------------------
def _drawn_titles(monkeypatch: pytest.MonkeyPatch) -> list[list[str]]:
    """The titles of every axes and inset of each figure plots saves, as it saves it."""
    titles: list[list[str]] = []
    save = plots._save

    def recorded(fig, path, tight=False):
        titles.append([a.get_title() for a in fig.axes] + [c.get_title() for a in fig.axes for c in a.child_axes])
        return save(fig, path, tight)

    monkeypatch.setattr(plots, "_save", recorded)
    return titles


@pytest.mark.parametrize("shape", ["triangle", "hexagon"])
def test_paths_zoom_on_the_first_obstacle_met_for_the_papers_shapes(shape, tmp_path, monkeypatch):
    run_dir = tmp_path / shape
    assert run_sim(resolve(shape), run_dir, plots=False, echo=quiet) == 0
    titles = _drawn_titles(monkeypatch)
    plots.plot_paths(plots._load(run_dir), tmp_path / "paths.png")
    zooms = [t for t in titles[0] if t.startswith("zoom")]
    assert len(zooms) == 1 and "first obstacle met" in zooms[0]


def test_labels_of_close_agents_do_not_overlap():
    # three agents 6 points apart in a row: the upper-left spot of each would cover its neighbour's label
    points = np.array([[0.0, 0.0], [6.0, 0.0], [12.0, 0.0]])
    widths = np.full(3, 20.0)
    spots = plots.place_labels(points, widths, points)
    boxes = []
    for (x, y), w, spot in zip(points, widths, spots):
        (dx, dy), ha, va = plots.LABEL_SPOTS[spot]
        x0 = x + dx - (w if ha == "right" else w / 2 if ha == "center" else 0)
        y0 = y + dy - (9 if va == "top" else 4.5 if va == "center" else 0)
        boxes.append((x0, y0, x0 + w, y0 + 9))
    for a in range(3):
        for b in range(a + 1, 3):
            A, B = boxes[a], boxes[b]
            assert min(A[2], B[2]) <= max(A[0], B[0]) or min(A[3], B[3]) <= max(A[1], B[1]), (spots, A, B)
    assert spots[0] == 0  # the first keeps the usual place
    assert plots.place_labels(np.array([[0.0, 0.0]]), np.array([20.0]), np.zeros((0, 2))) == [0]


def test_gif_frames_have_a_legend(triangle_run):
    from licm_swarm.view import animate
    from licm_swarm.view.rundata import load_run

    labels = [h.get_label() for h in animate.legend_handles(load_run(triangle_run))]
    assert labels[:2] == ["leader", "follower"] and "dead" not in labels  # nobody died in this run
    assert {"SRM active", "graph edge", "path", "obstacle", "target"} <= set(labels)
