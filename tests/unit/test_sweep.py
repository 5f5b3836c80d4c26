"""``licm-swarm sweep`` / ``compare`` helpers (supervisor/sweep.py, studyplots.py, compare.py): grid
parsing, cells, the tables with their Student-t intervals, and the figures on synthetic run
directories.  No runs are launched here."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats

from licm_swarm.config import ConfigError
from licm_swarm.scenarios import resolve
from licm_swarm.supervisor import compare, studyplots
from licm_swarm.supervisor.sweep import (
    Axis,
    make_cells,
    mean_ci,
    parse_grid,
    parse_grid_flag,
    plan,
    read_csv,
    scalar_metrics,
    split_values,
    write_tables,
)


@pytest.mark.parametrize(
    "text, kind, expected",
    [("0,0.1,0.2", float, [0.0, 0.1, 0.2]), (" 0 , 0.5 ,", float, [0.0, 0.5]), ("0,2,5", int, [0, 2, 5])],
)
def test_parse_grid_good(text, kind, expected):
    values = parse_grid("--loss", text, kind)
    assert values == expected and all(type(v) is kind for v in values)


@pytest.mark.parametrize(
    "flag, text, kind, needle",
    [("--loss", "a,b", float, "comma-separated numbers"), ("--delay", "0.5,1", int, "comma-separated numbers"),
     ("--delay", " , ,", int, "no values"), ("--loss", "0,1.5", float, "out of range")],
)
def test_parse_grid_bad(flag, text, kind, needle):
    with pytest.raises(ConfigError) as exc:
        parse_grid(flag, text, kind, upper=1.0)
    assert flag in str(exc.value) and needle in str(exc.value)


def test_grid_flag_values_read_like_set_values():
    a = parse_grid_flag("gains.epsilon=0.1, 0.2,0.4")
    assert a.key == "gains.epsilon" and a.values == (0.1, 0.2, 0.4)
    assert parse_grid_flag("srm.enabled=true,false").values == (True, False)
    assert parse_grid_flag("control.law=licm,paper").values == ("licm", "paper")
    assert parse_grid_flag("stop.k_max=100,200").values == (100, 200)
    assert split_values("[1,2],[3,4], 'a,b'") == ["[1,2]", "[3,4]", "'a,b'"]
    assert parse_grid_flag("environment.target=[14,14],[10,12]").values == ([14, 14], [10, 12])
    for bad in ("gains.epsilon", "=1,2", "gains.epsilon=", "gains..x=1", "gains.epsilon=1,1"):
        with pytest.raises(ConfigError) as exc:
            parse_grid_flag(bad)
        assert str(exc.value).startswith(f"--grid {bad}")


def test_cells_are_the_product_with_distinct_names():
    axes = [parse_grid_flag("gains.epsilon=0.1,0.2"), parse_grid_flag("control.law=licm,paper"), Axis("channel.loss", (0.0, 0.2), "--loss")]
    cells = make_cells(axes)
    assert len(cells) == 8 and len({c.name for c in cells}) == 8
    assert cells[0].name == "epsilon0.1-lawlicm-loss0" and cells[-1].values == (0.2, "paper", 0.2)
    assert make_cells([])[0].name == "run"


def _resolver(shape="triangle"):
    return lambda overrides: resolve(shape=shape, overrides=overrides)


def test_plan_refuses_unknown_keys_bad_values_and_channel_on_sim():
    src = {"shape": "triangle", "config": None, "agents": None}
    cases = [
        ([parse_grid_flag("gains.bogus=1,2")], "up", ["--grid gains.bogus=1,2", "unknown key"]),
        ([parse_grid_flag("gains.epsilon=0.1,-1")], "up", ["--grid gains.epsilon=0.1,-1", "gains.epsilon=-1"]),
        ([parse_grid_flag("channel.loss=0,0.2")], "sim", ["--grid channel.loss=0,0.2", "--engine up"]),
        ([Axis("channel.delay", (0, 2), "--delay 0,2")], "sim", ["--delay 0,2", "--engine up"]),
        ([parse_grid_flag("zenoh.listen=[]")], "up", ["zenoh.* cannot be swept"]),
        ([parse_grid_flag("gains.epsilon=0.1"), parse_grid_flag("gains.epsilon=0.2")], "up", ["swept twice"]),
    ]
    for axes, engine, needles in cases:
        with pytest.raises(ConfigError) as exc:
            plan(src, [], axes, 1, engine, _resolver())
        msg = str(exc.value)
        assert "\n" not in msg and all(n in msg for n in needles), (msg, needles)


def test_plan_seeds_per_repeat_and_law_defaults():
    src = {"shape": "triangle", "config": None, "agents": None}
    study = plan(src, ["seed=10"], [parse_grid_flag("control.law=licm,paper")], 3, "sim", _resolver())
    assert [r.seed for r in study.runs] == [10, 11, 12, 10, 11, 12]
    assert [r.name for r in study.runs][:2] == ["lawlicm-r0", "lawlicm-r1"]
    paper = study.runs[3].scenario
    assert paper["control"]["law"] == "paper" and paper["gains"]["kappa"] == 0.05  # the law's own gains, as --set gives them


def test_mean_ci_is_student_t():
    vals = [1.0, 2.0, 4.0]
    mean, lo, hi = mean_ci(vals)
    half = stats.t.ppf(0.975, 2) * np.std(vals, ddof=1) / np.sqrt(3)
    assert mean == pytest.approx(7 / 3) and lo == pytest.approx(mean - half) and hi == pytest.approx(mean + half)
    assert mean_ci([5.0]) == (5.0, None, None)
    assert mean_ci([None, None]) == (None, None, None)
    assert mean_ci([3, 3, 3]) == (3.0, 3.0, 3.0)


def _fake_run(path, arrived=True, err=0.01, tick=400, seed=0):
    path.mkdir(parents=True)
    m = {"complete": True, "arrived": arrived, "reason": "arrived" if arrived else "k_max", "arrival_tick": tick if arrived else None,
         "ticks": tick if arrived else 800, "transit_formation_error_max": err, "transit_formation_error_rms": err / 2,
         "min_obstacle_clearance": 0.5, "collisions": 0, "srm_triggers": 1, "goal": [14, 14], "world": {"ticks_per_s": 500.0},
         "sent": 100, "injected_loss": 20, "incidental_loss": 0}
    (path / "metrics.json").write_text(json.dumps(m))
    k = np.arange(m["ticks"] + 1)
    np.savez(path / "trajectory.npz", tick=k, formation_error=err * np.exp(-k / 100.0), leader_distance=20 - k / 40.0)
    return m


def test_tables_and_figures_of_a_two_key_sweep(tmp_path):
    src = {"shape": "triangle", "config": None, "agents": None}
    axes = [parse_grid_flag("gains.epsilon=0.2,0.4"), parse_grid_flag("srm.enabled=true,false")]
    study = plan(src, [], axes, 2, "sim", _resolver())
    for i, r in enumerate(study.runs):
        broken = r.cell.values == (0.4, False) and r.repeat == 1
        _fake_run(tmp_path / r.name, arrived=not broken, err=0.01 * (1 + i))
    (tmp_path / "sweep.json").write_text(json.dumps(study.to_json()))
    rows = write_tables(study, tmp_path)
    assert len(rows) == 8 and rows[0]["world.ticks_per_s"] == 500.0 and rows[0]["measured_loss_rate"] == 0.2
    table = read_csv(tmp_path / "sweep.csv")
    assert [r["seed"] for r in table[:2]] == [0, 1] and table[0]["gains.epsilon"] == 0.2 and table[0]["srm.enabled"] is True
    cells = read_csv(tmp_path / "sweep_cells.csv")
    assert len(cells) == 4
    last = cells[-1]
    assert last["arrived_fraction"] == 0.5 and last["runs"] == 2 and last["arrival_tick_n"] == 1
    m, lo, hi = mean_ci([0.07, 0.08])
    assert last["transit_formation_error_max_mean"] == pytest.approx(m)
    assert last["transit_formation_error_max_ci95_low"] == pytest.approx(lo)
    paths = studyplots.sweep_figures(tmp_path)
    assert [p.name for p in paths] == ["sweep.png", "sweep-lines.png"]
    assert all(p.read_bytes()[:4] == b"\x89PNG" and p.stat().st_size > 20_000 for p in paths)


def test_compare_runs_and_sweep_cells(tmp_path):
    a = tmp_path / "licm"
    b = tmp_path / "paper"
    _fake_run(a, err=0.01)
    _fake_run(b, err=0.6, tick=290)
    entries = compare.load_entries([a, b])
    assert [e.label for e in entries] == ["licm", "paper"]
    out = tmp_path / "cmp"
    compare.check_out(out, [a, b])
    lines = compare.write_comparison(entries, out)
    assert lines[0].startswith("entry") and "licm" in lines[1] and "paper" in lines[2]
    table = read_csv(out / "compare.csv")
    assert table[1]["transit_formation_error_max_mean"] == 0.6 and table[0]["arrived_fraction"] == 1.0
    assert (out / "compare-errors.png").stat().st_size > 20_000 and (out / "compare-metrics.png").stat().st_size > 20_000
    compare.check_out(out, [a, b])  # an earlier comparison may be replaced
    with pytest.raises(ConfigError, match="not a run directory"):
        compare.load_entries([tmp_path / "nope"])
    with pytest.raises(ConfigError, match="not an earlier comparison"):
        compare.check_out(tmp_path, [a])


def test_scalar_metrics_keeps_scalars_and_world():
    got = scalar_metrics({"a": 1, "b": None, "c": [1], "d": {"x": 1}, "world": {"rtf": 1.0, "gc": {}}, "sent": 0, "injected_loss": 0})
    assert got == {"a": 1, "b": None, "world.rtf": 1.0, "sent": 0, "injected_loss": 0, "measured_loss_rate": None}


def _study(tmp_path, broken):
    """A 2 x 2 sweep of fake runs, 2 repeats per cell; ``broken(run)``: that run did not arrive."""
    src = {"shape": "triangle", "config": None, "agents": None}
    axes = [parse_grid_flag("gains.epsilon=0.2,0.4"), parse_grid_flag("srm.enabled=true,false")]
    study = plan(src, [], axes, 2, "sim", _resolver())
    for i, r in enumerate(study.runs):
        _fake_run(tmp_path / r.name, arrived=not broken(r), err=0.01 * (1 + i))
    (tmp_path / "sweep.json").write_text(json.dumps(study.to_json()))
    write_tables(study, tmp_path)


def _drawn(monkeypatch) -> list:
    figures: list = []
    make = studyplots._figure

    def recorded(w: float, h: float):
        figures.append(make(w, h))
        return figures[-1]

    monkeypatch.setattr(studyplots, "_figure", recorded)
    return figures


def test_a_cell_where_no_run_arrived_is_not_drawn_as_arrival_tick_0(tmp_path, monkeypatch):
    _study(tmp_path, lambda r: r.cell.values == (0.4, False))
    figures = _drawn(monkeypatch)
    studyplots.sweep_figures(tmp_path)
    heat, lines_ = figures
    arrival = next(ax for ax in lines_.axes if ax.get_title() == "leader's arrival tick")
    points = [(list(line.get_xdata()), list(line.get_ydata()), line.get_marker()) for line in arrival.get_lines()]
    assert not [p for p in points if p[2] == "x" and 0.0 in p[1]]  # no cross at tick 0: that would look best
    blank = [p for p in points if p[2] == "v"]  # the mark of "no value", on the top edge (axes fraction)
    assert blank == [([0.4], [0.97], "v")]
    assert any(studyplots.NO_VALUE in t.get_text() for t in lines_.legends[0].get_texts())
    heat_arrival = next(ax for ax in heat.axes if ax.get_title().startswith("leader's arrival tick"))
    assert "\u2014\n0/2 arrived" in [t.get_text() for t in heat_arrival.texts]
    assert studyplots.NOT_ARRIVED in heat.legends[0].get_texts()[0].get_text()


def test_a_study_where_nothing_arrives_has_no_colour_bar(tmp_path, monkeypatch):
    _study(tmp_path, lambda r: True)
    figures = _drawn(monkeypatch)
    studyplots.sweep_figures(tmp_path)
    heat = figures[0]
    panels = [ax for ax in heat.axes if ax.get_visible() and ax.get_title()]
    assert panels and all("nothing coloured" in ax.get_title() for ax in panels)
    assert len(heat.axes) == 6  # the 2 x 3 panels, and no colour bar beside any of them
