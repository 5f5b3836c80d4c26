"""``licm-swarm sweep`` helpers (supervisor/sweep.py): grid parsing, collecting a cell's
metrics.json, and the heatmap figure.  No runs are launched here."""

from __future__ import annotations

import json

import pytest

from licm_swarm.config import ConfigError
from licm_swarm.supervisor.sweep import COLUMNS, cell_name, collect, heatmaps, parse_grid


@pytest.mark.parametrize(
    "text, kind, expected",
    [
        ("0,0.1,0.2", float, [0.0, 0.1, 0.2]),
        ("0.3", float, [0.3]),
        (" 0 , 0.5 ,", float, [0.0, 0.5]),  # spaces and a trailing comma
        ("0,2,5", int, [0, 2, 5]),
        ("1, 2 ,3", int, [1, 2, 3]),
    ],
)
def test_parse_grid_good(text, kind, expected):
    values = parse_grid("--loss", text, kind)
    assert values == expected
    assert all(type(v) is kind for v in values)


@pytest.mark.parametrize(
    "flag, text, kind, needle",
    [
        ("--loss", "a,b", float, "comma-separated numbers"),
        ("--loss", "0.1;0.2", float, "comma-separated numbers"),
        ("--delay", "0.5,1", int, "comma-separated numbers"),  # ticks are whole numbers
        ("--delay", "", int, "no values"),
        ("--delay", " , ,", int, "no values"),
    ],
)
def test_parse_grid_bad(flag, text, kind, needle):
    with pytest.raises(ConfigError) as exc:
        parse_grid(flag, text, kind)
    msg = str(exc.value)
    assert flag in msg and needle in msg and "\n" not in msg


def test_cell_names_are_distinct_per_cell():
    names = {cell_name(l, d) for l in (0.0, 0.1, 0.25) for d in (0, 2, 10)}
    assert len(names) == 9
    assert cell_name(0.1, 2) == "loss0.1-delay2"


METRICS = {
    "complete": True, "arrived": True, "arrival_tick": 412, "ticks": 460, "final_target_distance": 0.04,
    "formation_error_max": 0.031, "collisions": 0, "min_obstacle_clearance": 0.52, "min_agent_separation": 0.9,
    "sent": 1000, "delivered": 700, "injected_loss": 290, "incidental_loss": 10, "unrelated": "ignored",
}


def test_collect_reads_a_cell(tmp_path):
    run = tmp_path / cell_name(0.3, 2)
    run.mkdir()
    (run / "metrics.json").write_text(json.dumps(METRICS))
    row = collect(run, 0.3, 2)
    assert set(row) == set(COLUMNS)
    assert row["loss"] == 0.3 and row["delay"] == 2
    assert row["complete"] is True and row["arrived"] is True
    assert row["arrival_tick"] == 412 and row["formation_error_max"] == 0.031 and row["collisions"] == 0
    assert row["measured_loss_rate"] == pytest.approx(0.3)  # 1 - 700/1000
    assert row["run_dir"] == str(run)
    assert "unrelated" not in row


def test_collect_of_a_failed_or_missing_cell(tmp_path):
    missing = collect(tmp_path / "nope", 0.1, 0)
    assert missing["complete"] is False and missing["arrived"] is False
    assert missing["measured_loss_rate"] is None and missing["arrival_tick"] is None
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "metrics.json").write_text("{not json")
    row = collect(broken, 0.1, 0)
    assert row["complete"] is False and row["loss"] == 0.1
    # nothing sent: no rate rather than a division by zero
    quiet = tmp_path / "quiet"
    quiet.mkdir()
    (quiet / "metrics.json").write_text(json.dumps({"complete": False, "sent": 0, "delivered": 0}))
    assert collect(quiet, 0.0, 0)["measured_loss_rate"] is None


def test_heatmaps_write_a_png(tmp_path):
    losses, delays = [0.0, 0.2], [0, 3, 6]
    rows = []
    for i, l in enumerate(losses):
        for j, d in enumerate(delays):
            run = tmp_path / cell_name(l, d)
            run.mkdir()
            m = dict(METRICS, arrival_tick=400 + 10 * i + j, collisions=i)
            if (i, j) == (1, 2):
                m.update(arrived=False, arrival_tick=None)  # never arrived: a blank cell
            (run / "metrics.json").write_text(json.dumps(m))
            rows.append(collect(run, l, d))
    rows.append(collect(tmp_path / "missing", 0.2, 0) | {"loss": 0.2, "delay": 0})  # a cell without metrics
    out = tmp_path / "sweep.png"
    heatmaps(rows, losses, delays, out, "triangle")
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(data) > 10_000
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert width > 3 * height  # three panels side by side
