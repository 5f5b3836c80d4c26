"""Mistakes a new user makes, through the real CLI: one line that names the mistake first, exit 2."""

from __future__ import annotations

from pathlib import Path

from tests.unit.test_config import CONFIGS, assert_one_line_error, run_cli

TRIANGLE = (CONFIGS / "triangle.toml").read_text()


def _variant(tmp_path: Path, old: str, new: str) -> Path:
    assert old in TRIANGLE
    path = tmp_path / "scenario.toml"
    path.write_text(TRIANGLE.replace(old, new))
    return path


def test_a_misspelt_section_is_named_first_with_the_key_it_resembles(tmp_path: Path) -> None:
    path = _variant(tmp_path, "[environment]", "[enviroment]")
    line = assert_one_line_error(run_cli("validate", str(path), cwd=tmp_path), "enviroment: unknown key", "did you mean environment")
    assert line.index("enviroment") < line.index("environment?")


def test_a_misspelt_key_of_a_section_with_defaults_names_the_known_key(tmp_path: Path) -> None:
    proc = run_cli("validate", "--shape", "triangle", "--set", "gains.epsilonn=0.3", cwd=tmp_path)
    assert_one_line_error(proc, "--set gains.epsilonn=0.3: unknown key (did you mean epsilon?)")


def test_offsets_given_as_pairs_say_the_shape_given_and_the_shape_expected(tmp_path: Path) -> None:
    path = _variant(tmp_path, "offsets = [[-1.5, -1.5, 0.0], [1.5, -1.5, 0.0]]", "offsets = [[-1.5, 1.5], [-1.5, -1.5], [0.0, 0.0]]")
    assert_one_line_error(run_cli("validate", str(path), cwd=tmp_path), "agents.offsets", "given as 3 x 2", "2 x N")


def test_poses_without_theta_say_each_pose_needs_x_y_theta(tmp_path: Path) -> None:
    path = _variant(tmp_path, "initial = [[-4.0, -1.5, 0.0], [-2.5, -4.0, 0.7853981633974483], [-6.0, -2.6, -0.7853981633974483]]",
                    "initial = [[-4.0, -1.5], [-2.5, -4.0], [-6.0, -2.6]]")
    assert_one_line_error(run_cli("validate", str(path), cwd=tmp_path), "agents.initial", "agent 1's pose [-4.0, -1.5]", "x, y, θ")


def test_a_rate_without_the_realtime_clock_is_refused(tmp_path: Path) -> None:
    proc = run_cli("up", "--rate", "50", "--out", str(tmp_path / "run"), cwd=tmp_path)
    assert_one_line_error(proc, "--rate 50", "lockstep", "--clock realtime")
    assert not (tmp_path / "run").exists()  # refused before anything started


def test_validate_takes_shape_agents_and_set_and_warns_about_the_placement(tmp_path: Path) -> None:
    import json

    proc = run_cli("validate", "--shape", "polygon", "--agents", "5", "--set", "environment.target=[0.22, 1.5]", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    scenario = json.loads(proc.stdout)
    assert len(scenario["agents"]["initial"]) == 5 and scenario["environment"]["target"] == [0.22, 1.5]
    assert "environment.target (0.22, 1.5) is 0.22 from obstacle" in proc.stderr and proc.stderr.startswith("warning: ")


def test_validate_and_the_runs_refuse_a_target_inside_an_obstacle(tmp_path: Path) -> None:
    for command in ("validate", "sim", "up"):
        proc = run_cli(command, "--shape", "triangle", "--set", "environment.target=[0.05, 1.5]", "--out", str(tmp_path / "run"),
                       cwd=tmp_path) if command != "validate" else run_cli(command, "--shape", "triangle", "--set",
                                                                             "environment.target=[0.05, 1.5]", cwd=tmp_path)
        assert_one_line_error(proc, "environment.target (0.05, 1.5)", "inside its body", "never reach")
    assert not (tmp_path / "run").exists()
