"""Configuration: the paper's scenarios (every number), bad files through the real CLI,
``--set`` overrides, and the formation generators."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from collections import deque
from pathlib import Path

import numpy as np
import pytest

from licm_swarm.config import (
    ConfigError,
    Scenario,
    apply_overrides,
    parse_override,
    read_toml,
    scenario_to_dict,
    validate,
)
from licm_swarm.scenarios import DEFAULT_START, GENERATED_SHAPES, generated_scenario_data, paper_scenario_data, resolve

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"

PI = math.pi
SQ3 = math.sqrt(3.0)

# ---- the paper's Simulation section, written out literally -------------------------------
PAPER_OBSTACLES = [[0, 1.5], [4, 3], [3, 8.8], [7, 5], [15, 16]]
PAPER_TARGET = [14, 14]
PAPER = {
    "triangle": dict(
        n=3,
        q_ini=[[-4, -1.5, 0], [-2.5, -4, PI / 4], [-6, -2.6, -PI / 4]],
        A=[[0, 1, 1], [1, 0, 1], [1, 1, 0]],
        d=[[-1.5, -1.5, 0], [1.5, -1.5, 0]],
    ),
    "square": dict(
        n=4,
        q_ini=[[-6, -0.5, 0], [-4, -4.5, PI / 4], [-3, -3, -PI / 4], [-3.5, -2, PI / 4]],
        A=[[0, 1, 0, 1], [1, 0, 1, 0], [0, 1, 0, 1], [1, 0, 1, 0]],
        d=[[-3, -3, 0, 0], [0, -3, -3, 0]],
    ),
    "hexagon": dict(
        n=6,
        q_ini=[
            [-4, -1.5, 0],
            [-2.5, -4, PI / 4],
            [-6, -2.4, -PI / 4],
            [-5, -2, PI / 4],
            [-3, -1.5, PI / 6],
            [-2, -3, -PI / 6],
        ],
        # ring 1-2-3-4-5-6-1
        A=[
            [0, 1, 0, 0, 0, 1],
            [1, 0, 1, 0, 0, 0],
            [0, 1, 0, 1, 0, 0],
            [0, 0, 1, 0, 1, 0],
            [0, 0, 0, 1, 0, 1],
            [1, 0, 0, 0, 1, 0],
        ],
        d=[[-1, -3, -4, -3, -1, 0], [SQ3, SQ3, 0, -SQ3, -SQ3, 0]],
    ),
}


def _floats(rows):
    return [[float(v) for v in row] for row in rows]


@pytest.mark.parametrize("shape", ["triangle", "square", "hexagon"])
def test_paper_toml_matches_the_paper_exactly(shape):
    paper = PAPER[shape]
    raw = read_toml(CONFIGS / f"{shape}.toml")
    assert _floats(raw["agents"]["initial"]) == _floats(paper["q_ini"])
    assert raw["agents"]["adjacency"] == paper["A"]
    assert _floats(raw["agents"]["offsets"]) == _floats(paper["d"])
    assert _floats(raw["environment"]["obstacles"]) == _floats(PAPER_OBSTACLES)
    assert [float(v) for v in raw["environment"]["target"]] == [14.0, 14.0]
    assert raw["stop"]["k_max"] == 800
    assert raw["agents"].get("leader") in (None, paper["n"])


@pytest.mark.parametrize("shape", ["triangle", "square", "hexagon"])
def test_paper_scenario_resolves_to_the_paper(shape):
    paper = PAPER[shape]
    s = resolve(shape=shape)
    assert isinstance(s, Scenario)
    assert s.n == paper["n"]
    assert s.agents.leader_id == paper["n"]  # the N-th agent is the leader
    assert [list(p) for p in s.agents.initial] == _floats(paper["q_ini"])
    assert s.agents.adjacency == paper["A"]
    assert [list(r) for r in s.agents.offsets] == _floats(paper["d"])
    assert [list(o) for o in s.environment.obstacles] == _floats(PAPER_OBSTACLES)
    assert tuple(s.environment.target) == (14.0, 14.0)
    assert s.stop.k_max == 800
    assert s.gains.rho_m == 1.0  # the paper's rho_m = 1
    # undirected graph: A symmetric; edge list of the paper's A
    a = np.array(paper["A"])
    assert (a == a.T).all()
    expected_edges = sorted((i, j) for i in range(paper["n"]) for j in range(i + 1, paper["n"]) if a[i, j])
    assert s.agents.edge_list() == expected_edges
    # the packaged copy is the same file
    assert paper_scenario_data(shape) == read_toml(CONFIGS / f"{shape}.toml")


def test_hexagon_ring_edges_literally():
    s = resolve(shape="hexagon")
    assert s.agents.edge_list() == [(0, 1), (0, 5), (1, 2), (2, 3), (3, 4), (4, 5)]


def test_triangle_offsets_mean_agent1_upper_left_of_leader():
    # design brief: agent 1 at (-1.5, 1.5), agent 2 at (-1.5, -1.5) from the leader
    s = resolve(shape="triangle")
    d = np.array(s.agents.offsets).T
    np.testing.assert_array_equal(d, [[-1.5, 1.5], [-1.5, -1.5], [0.0, 0.0]])


def test_default_shape_is_the_triangle():
    assert resolve() == resolve(shape="triangle")


# ---- bad configuration through the real CLI ----------------------------------------------


def _cli_cmd() -> list[str]:
    return [sys.executable, "-m", "licm_swarm.cli"]


def run_cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("LICM_")}
    env["NO_COLOR"] = "1"
    env["COLUMNS"] = "200"
    return subprocess.run(
        [*_cli_cmd(), *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=120
    )


def assert_one_line_error(proc: subprocess.CompletedProcess, *needles: str) -> str:
    out = proc.stdout + proc.stderr
    assert "Traceback" not in out, out
    assert proc.returncode == 2, (proc.returncode, out)
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    line = lines[0]
    for needle in needles:
        assert needle in line, (needle, line)
    assert proc.stdout.strip() == "", proc.stdout
    return line


TRIANGLE = (CONFIGS / "triangle.toml").read_text(encoding="utf-8")


def bad_copy(tmp_path: Path, old: str | None, new: str, name: str = "bad.toml") -> Path:
    """A copy of configs/triangle.toml with ``old`` replaced by ``new`` (or ``new`` appended)."""
    if old is None:
        text = TRIANGLE + "\n" + new + "\n"
    else:
        assert TRIANGLE.count(old) == 1, old
        text = TRIANGLE.replace(old, new)
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


ADJ = "adjacency = [[0, 1, 1], [1, 0, 1], [1, 1, 0]]"
OFF = "offsets = [[-1.5, -1.5, 0.0], [1.5, -1.5, 0.0]]"


def test_cli_has_a_main_guard_and_good_file_validates(tmp_path):
    assert 'if __name__ == "__main__":' in (ROOT / "licm_swarm" / "cli.py").read_text()
    proc = run_cli("validate", str(CONFIGS / "triangle.toml"), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    json.loads(proc.stdout)


BAD_CASES = {
    "adjacency_two_rows": (ADJ, "adjacency = [[0, 1, 1], [1, 0, 1]]", ["adjacency", "square"]),
    "adjacency_ragged": (ADJ, "adjacency = [[0, 1], [1, 0, 1], [1, 1, 0]]", ["adjacency"]),
    "offsets_wrong_columns": (OFF, "offsets = [[-1.5, -1.5], [1.5, -1.5]]", ["offsets"]),
    "offsets_three_rows": (OFF, "offsets = [[-1.5, -1.5, 0.0], [1.5, -1.5, 0.0], [0.0, 0.0, 0.0]]", ["offsets"]),
    "leader_offset_not_zero": (OFF, "offsets = [[-1.5, -1.5, 0.5], [1.5, -1.5, 0.0]]", ["leader", "offset"]),
    "negative_gain": (None, "[gains]\nepsilon = -0.1", ["gains.epsilon"]),
    "unknown_key_in_section": (None, "[gains]\nepsilonn = 0.1", ["epsilonn", "unknown key"]),
    "unknown_top_level_key": ("seed = 0", "seed = 0\ncolour = \"red\"", ["colour", "unknown key"]),
    "unknown_section": (None, "[gainz]\nepsilon = 0.1", ["gainz", "unknown key"]),
    "malformed_toml": (None, "this is = = not toml [", ["malformed TOML"]),
    "malformed_toml_unclosed_array": (ADJ, "adjacency = [[0, 1, 1], [1, 0, 1]", ["malformed TOML"]),
    "adjacency_entry_not_binary": (ADJ, "adjacency = [[0, 2, 1], [1, 0, 1], [1, 1, 0]]", ["adjacency"]),
    "nan_in_initial": ("[-4.0, -1.5, 0.0]", "[nan, -1.5, 0.0]", ["agents.initial"]),
    # the fault schedule ([[faults]] tables)
    "fault_end_not_after_start": (
        None, '[[faults]]\nkind = "loss"\np = 0.5\nstart = 10\nend = 10', ["faults.0", "end (10) must be after start (10)"]
    ),
    "fault_crash_without_target": (None, '[[faults]]\nkind = "crash"\nstart = 10', ["faults.0", "crash needs target"]),
    "fault_target_out_of_range": (
        None, '[[faults]]\nkind = "crash"\nstart = 10\ntarget = "7"', ["faults", "[7]", "not in 1..3"]
    ),
    "fault_partition_without_agents": (
        None, '[[faults]]\nkind = "partition"\nstart = 1\nend = 5', ["faults.0", "partition needs agents"]
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_cli_validate_rejects_bad_file_in_one_line(tmp_path, case):
    old, new, needles = BAD_CASES[case]
    path = bad_copy(tmp_path, old, new)
    proc = run_cli("validate", str(path), cwd=tmp_path)
    line = assert_one_line_error(proc, *needles)
    assert str(path) in line  # says which file


def test_cli_validate_non_existent_file(tmp_path):
    missing = tmp_path / "nope.toml"
    proc = run_cli("validate", str(missing), cwd=tmp_path)
    assert_one_line_error(proc, "no such file", "nope.toml")


def test_cli_validate_directory(tmp_path):
    proc = run_cli("validate", str(tmp_path), cwd=tmp_path)
    assert_one_line_error(proc, "directory")


def test_cli_sim_unknown_shape(tmp_path):
    proc = run_cli("sim", "--shape", "blob", cwd=tmp_path)
    assert_one_line_error(proc, "unknown shape", "blob")
    assert list(tmp_path.iterdir()) == []  # no run directory was created


def test_cli_bad_override_value(tmp_path):
    proc = run_cli("validate", str(CONFIGS / "triangle.toml"), "--set", "gains.epsilon=-1", cwd=tmp_path)
    assert_one_line_error(proc, "gains.epsilon")
    proc = run_cli("validate", str(CONFIGS / "triangle.toml"), "--set", "gains.epsilon", cwd=tmp_path)
    assert_one_line_error(proc, "key.path=value")
    proc = run_cli("validate", str(CONFIGS / "triangle.toml"), "--set", "agents.initial.x=1", cwd=tmp_path)
    assert_one_line_error(proc, "not a section")


def test_cli_toml_date_value_is_a_config_error_not_a_crash(tmp_path):
    # TOML has date values; a user who writes one where a number belongs made a configuration
    # error: one line, exit 2, naming the field - not a TypeError traceback.
    path = bad_copy(tmp_path, "seed = 0", "seed = 1979-05-27")
    proc = run_cli("validate", str(path), cwd=tmp_path)
    assert_one_line_error(proc, "seed")


def test_cli_bad_flag_value_is_one_line(tmp_path):
    # cli.py promises: errors a user can cause (bad configuration, bad flags) print one line, exit 2
    proc = run_cli("sim", "--agents", "abc", cwd=tmp_path)
    assert_one_line_error(proc, "--agents")


# ---- --set overrides ----------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, path, value",
    [
        ("gains.epsilon=0.3", ["gains", "epsilon"], 0.3),
        ("stop.k_max=100", ["stop", "k_max"], 100),
        ("gains.mu = 1e-3", ["gains", "mu"], 1e-3),
        ("srm.enabled=false", ["srm", "enabled"], False),
        ("srm.enabled=true", ["srm", "enabled"], True),
        ("environment.target=[10, 12.5]", ["environment", "target"], [10, 12.5]),
        ("environment.obstacles=[[1,2],[3,4]]", ["environment", "obstacles"], [[1, 2], [3, 4]]),
        ("name=hello", ["name"], "hello"),
        ('name="two words"', ["name"], "two words"),
        ("seed=-3", ["seed"], -3),
    ],
)
def test_parse_override_types(text, path, value):
    p, v = parse_override(text)
    assert p == path
    assert v == value and type(v) is type(value)


@pytest.mark.parametrize("text", ["gains.epsilon", "=3", " . =1"])
def test_parse_override_rejects_malformed(text):
    with pytest.raises(ConfigError):
        parse_override(text)


def test_apply_overrides_copies_and_creates_sections():
    data = {"agents": {"x": 1}}
    merged = apply_overrides(data, ["gains.epsilon=0.5", "agents.x=2"])
    assert merged == {"agents": {"x": 2}, "gains": {"epsilon": 0.5}}
    assert data == {"agents": {"x": 1}}  # input untouched
    with pytest.raises(ConfigError, match="not a section"):
        apply_overrides(data, ["agents.x.y=1"])


def test_overrides_reach_the_scenario():
    s = resolve(
        shape="square",
        overrides=[
            "gains.epsilon=0.3",
            "srm.enabled=false",
            "environment.target=[10, 12.5]",
            "stop.k_max=123",
            "limits.v_max=0.25",
            "name=custom",
        ],
    )
    # kappa is its own gain now (default 0.05), not tied to epsilon
    assert s.gains.epsilon == 0.3 and s.gains.kappa == 0.4  # the licm law's kappa
    assert s.srm.enabled is False
    assert tuple(s.environment.target) == (10.0, 12.5)
    assert s.stop.k_max == 123 and s.limits.v_max == 0.25 and s.name == "custom"
    # untouched values stay the paper's
    assert s.n == 4 and [list(o) for o in s.environment.obstacles] == _floats(PAPER_OBSTACLES)


def test_overrides_apply_to_a_config_file_too(tmp_path):
    s = resolve(config=CONFIGS / "hexagon.toml", overrides=["agents.leader=6", "channel.loss=0.2"])
    assert s.agents.leader_id == 6 and s.channel.loss == 0.2
    with pytest.raises(ConfigError, match="leader"):
        resolve(config=CONFIGS / "hexagon.toml", overrides=["agents.leader=7"])


def test_validate_prints_json_of_the_resolved_scenario(tmp_path):
    sets = ["gains.epsilon=0.3", "srm.enabled=false", "environment.target=[10, 12.5]"]
    args = ["validate", str(CONFIGS / "triangle.toml")]
    for s in sets:
        args += ["--set", s]
    proc = run_cli(*args, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)
    assert data == scenario_to_dict(resolve(config=CONFIGS / "triangle.toml", overrides=sets))
    assert data["gains"]["epsilon"] == 0.3
    assert data["srm"]["enabled"] is False
    assert data["environment"]["target"] == [10.0, 12.5]
    # resolved: defaults of sections the file does not mention are filled in
    for section in ("gains", "srm", "limits", "stop", "channel", "clock", "zenoh"):
        assert section in data
    assert data["stop"]["k_max"] == 800
    # and the JSON validates back to the same scenario
    assert validate(data) == resolve(config=CONFIGS / "triangle.toml", overrides=sets)


def test_config_errors_are_one_line():
    bad = read_toml(CONFIGS / "triangle.toml")
    bad["gains"] = {"epsilon": -1, "gamma": -1}
    with pytest.raises(ConfigError) as exc:
        validate(bad, "x.toml")
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith("x.toml: ") and "more" in msg


def test_resolve_rejects_conflicting_arguments():
    with pytest.raises(ConfigError, match="not both"):
        resolve(shape="triangle", config=CONFIGS / "triangle.toml")
    with pytest.raises(ConfigError, match="fixed number"):
        resolve(shape="triangle", agents=5)
    with pytest.raises(ConfigError, match="unknown shape"):
        resolve(shape="blob")
    with pytest.raises(ConfigError, match="at least 3"):
        resolve(shape="polygon", agents=2)


# ---- generators ---------------------------------------------------------------------------


def _connected(n: int, edges: list[tuple[int, int]]) -> bool:
    adj: list[list[int]] = [[] for _ in range(n)]
    for a, b in edges:
        adj[a].append(b)
        adj[b].append(a)
    seen = {0}
    todo = deque([0])
    while todo:
        for nb in adj[todo.popleft()]:
            if nb not in seen:
                seen.add(nb)
                todo.append(nb)
    return len(seen) == n


def test_bfs_helper_detects_disconnection():
    assert _connected(4, [(0, 1), (1, 2), (2, 3)])
    assert not _connected(4, [(0, 1), (2, 3)])


GEN_CASES = [(shape, n) for shape in GENERATED_SHAPES for n in (2, 3, 4, 5, 7, 8, 12, 25, 60) if not (shape == "polygon" and n < 3)]


@pytest.mark.parametrize("shape, n", GEN_CASES)
def test_generated_scenarios_are_valid(shape, n):
    s = resolve(shape=shape, agents=n)
    assert isinstance(s, Scenario) and s.n == n
    assert s.agents.leader_id == n
    d = np.array(s.agents.offsets, dtype=float).T
    assert d.shape == (n, 2)
    assert d[n - 1].tolist() == [0.0, 0.0]  # leader offset exactly zero
    edges = s.agents.edge_list()
    assert edges and _connected(n, edges)
    # desired slots distinct: no two closer than the spacing (1.5)
    dd = np.linalg.norm(d[:, None, :] - d[None, :, :], axis=2) + np.eye(n) * 1e9
    assert dd.min() >= 1.5 - 1e-9
    # leader in front: no follower's slot lies ahead of it along the direction to the target
    # (the generator faces the direction from its start point to the target)
    heading = np.array(s.environment.target) - np.array(DEFAULT_START)
    heading /= np.linalg.norm(heading)
    assert (d @ heading).max() <= 1e-9
    q = np.array([p[:2] for p in s.agents.initial])
    # starts: no two agents closer than 0.3, none within 1.0 of an obstacle
    qq = np.linalg.norm(q[:, None, :] - q[None, :, :], axis=2) + np.eye(n) * 1e9
    assert qq.min() >= 0.3
    obs = np.array(s.environment.obstacles, dtype=float)
    assert np.linalg.norm(q[:, None, :] - obs[None], axis=2).min() >= 1.0
    assert [list(o) for o in s.environment.obstacles] == _floats(PAPER_OBSTACLES)
    assert tuple(s.environment.target) == (14.0, 14.0)
    assert all(len(p) == 3 and math.isfinite(p[2]) for p in s.agents.initial)


def test_generators_default_to_8_agents_and_are_seeded():
    assert resolve(shape="wedge").n == 8
    a = generated_scenario_data("grid", 9, seed=1)
    assert a == generated_scenario_data("grid", 9, seed=1)
    assert a["agents"]["initial"] != generated_scenario_data("grid", 9, seed=2)["agents"]["initial"]
    with pytest.raises(ConfigError):
        generated_scenario_data("blob", 5)


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("shape", GENERATED_SHAPES)
def test_generated_starts_clear_of_obstacles_for_other_seeds(shape, seed):
    data = generated_scenario_data(shape, 10, seed=seed)
    s = validate(data)
    q = np.array([p[:2] for p in s.agents.initial])
    obs = np.array(s.environment.obstacles)
    assert np.linalg.norm(q[:, None, :] - obs[None], axis=2).min() >= 1.0
    qq = np.linalg.norm(q[:, None, :] - q[None, :, :], axis=2) + np.eye(10) * 1e9
    assert qq.min() >= 0.3


def test_generated_scenario_json_roundtrip_through_overrides():
    s = resolve(shape="line", agents=6, overrides=["gains.gamma=0.07"])
    assert s.gains.gamma == 0.07
    assert validate(scenario_to_dict(s)) == s


def test_name_pattern_of_generated():
    assert re.fullmatch(r"polygon-5", resolve(shape="polygon", agents=5).name)
