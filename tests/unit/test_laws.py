"""Control laws as plugins (agent/laws.py, docs/laws.md): the registry, the parameters, the
built-in laws through the interface, the example laws and a law that misbehaves, in `sim`."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from licm_swarm import engine
from licm_swarm.agent import laws
from licm_swarm.agent.control import LawParams, SrmOne, one_agent_command
from licm_swarm.agent.node import AgentBrain
from licm_swarm.config import ConfigError, scenario_to_dict
from licm_swarm.scenarios import resolve
from licm_swarm.supervisor.sim import run_sim


class PerAgentPaper(laws.PaperLaw):
    """The paper's law without its batched form: the engine then calls it agent by agent."""

    batched = False


def test_builtin_laws_come_through_the_registry():
    assert laws.resolve("licm") is laws.LicmLaw and laws.resolve("paper") is laws.PaperLaw
    names = [name for name, _ in laws.available()]
    assert names[:2] == ["licm", "paper"]
    # this project's own pyproject.toml registers the examples as entry points, as any package can
    assert {"plain-consensus", "distance-formation"} <= set(names)
    assert laws.resolve("plain-consensus").__module__ == "examples.plain_consensus"
    brain = AgentBrain(resolve("triangle"), 1)
    assert isinstance(brain.law, laws.LicmLaw)
    assert isinstance(engine.Engine(resolve("triangle", overrides=["control.law=paper"])).law, laws.PaperLaw)


@pytest.mark.parametrize("override, says", [
    ("control.law=nosuch", "unknown law 'nosuch': use one of licm, paper, distance-formation, plain-consensus"),
    ("control.law=nosuch.module:Law", "cannot import nosuch.module: ModuleNotFoundError"),
    ("control.law=examples.plain_consensus:Nope", "examples.plain_consensus has no Nope"),
    ("control.law=json:dumps", "is not a subclass of licm_swarm.agent.laws.Law"),
    ("control.params.leader_waits=3", "control.params.leader_waits: Input should be a valid boolean"),
    ("control.params.speed=3", "control.params.speed: unknown parameter"),
])
def test_a_bad_law_or_bad_params_is_one_line(override, says):
    overrides = [override] if "params" not in override else ["control.law=examples.plain_consensus:Law", override]
    with pytest.raises(ConfigError) as err:
        resolve("triangle", overrides=overrides)
    assert says in str(err.value) and "\n" not in str(err.value)


def test_builtin_laws_take_no_params():
    with pytest.raises(ConfigError, match="control.params.gain: unknown parameter"):
        resolve("triangle", overrides=["control.params.gain=1"])


def test_params_are_recorded_with_their_defaults():
    s = resolve("triangle", overrides=["control.law=examples.distance_formation:Law", "control.params.gain=0.03"])
    control = scenario_to_dict(s)["control"]
    assert control["law"] == "examples.distance_formation:Law"
    assert control["params"] == {"gain": 0.03, "leader_speed": 0.05, "avoid": True, "leader_yields": False}
    assert resolve("triangle").control.params == {}


def test_the_cli_lists_laws_and_refuses_a_bad_one(tmp_path):
    cli = [sys.executable, "-m", "licm_swarm.cli"]
    done = subprocess.run([*cli, "laws"], capture_output=True, text=True, timeout=60, cwd=tmp_path)
    lines = done.stdout.splitlines()
    assert done.returncode == 0 and lines[0].startswith("licm ") and lines[1].startswith("paper ")
    assert any(line.startswith("plain-consensus ") for line in lines)
    bad = subprocess.run([*cli, "sim", "--shape", "triangle", "--set", "control.law=nosuch", "--out", str(tmp_path / "r")],
                         capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "unknown law 'nosuch'" in bad.stderr
    assert not (tmp_path / "r").exists()  # refused before anything started
    for args in (["up", "--shape", "triangle", "--set", "control.law=examples.plain_consensus:Law", "--set", "control.params.x=1"],
                 ["sweep", "--engine", "sim", "--shape", "triangle", "--grid", "control.law=licm,nosuch"]):
        bad = subprocess.run([*cli, *args, "--out", str(tmp_path / "r")], capture_output=True, text=True, timeout=60, cwd=tmp_path)
        assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "Traceback" not in bad.stderr, bad.stderr
        assert not (tmp_path / "r").exists()


def test_the_builtin_wrapper_is_one_agent_command_itself():
    """The per-agent form of the built-in law is one_agent_command's arithmetic, untouched."""
    s = resolve("triangle")
    p = LawParams.from_scenario(s)
    law = laws.build("licm", {}, p)
    view = laws.AgentView(1, 3, (0.5, -1.0), False, (14.0, 14.0), [(1.0, 0.2, 0.0, 3.0), (-0.3, 0.4, 1.5, 1.5)], [2, 3], [3, 3],
                          [(0.0, 1.5)], [(1.0, 0.2), (-0.3, 0.4)], [2, 3], [(0.01, 0.02)], 2, (-1.5, 1.5), (2, 3))
    got = laws.call(law, "licm", view, SrmOne())
    want = one_agent_command(view.q, False, view.target, view.nbr, view.obstacles, view.agents, SrmOne(), p, view.velocities, 2)
    assert got.u == want.u and got.state == want.srm and got.srm_active == want.srm_active


def test_the_engine_calls_a_per_agent_law_agent_by_agent_bit_for_bit():
    """The paper's law through the per-agent fallback (every agent and obstacle in range, as an
    agent process is given them) makes the batched path's trajectory, bit for bit."""
    over = ["stop.k_max=150", "gains.epsilon=0.2", "gains.kappa=0.05"]  # the paper's gains: a plugin's default are licm's
    batched = engine.Engine(resolve("triangle", overrides=["control.law=paper", *over]))
    per_agent = engine.Engine(resolve("triangle", overrides=[f"control.law={__name__}:PerAgentPaper", *over]))
    assert not per_agent.law.batched
    for _ in range(150):
        a, b = batched.step(), per_agent.step()
        assert np.array_equal(a.q, b.q) and np.array_equal(a.u, b.u) and np.array_equal(a.srm_active, b.srm_active)


def _sim(tmp_path: Path, law: str, *more: str, shape: str = "triangle") -> tuple[int, dict, list[dict]]:
    out = tmp_path / law.replace(":", "_").replace("=", "_")
    code = run_sim(resolve(shape, overrides=[f"control.law={law}", *more]), out, plots=False, echo=lambda *_: None)
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    return code, json.loads((out / "metrics.json").read_text()), events


def test_plain_consensus_runs_into_the_papers_obstacles(tmp_path):
    """Without APF nothing steers the formation around the paper's obstacles: the metrics say so."""
    _, m, _ = _sim(tmp_path, "examples.plain_consensus:Law")
    radius = resolve("triangle").limits.agent_radius
    assert m["collisions"] > 0 and m["min_obstacle_clearance"] < radius
    _, licm, _ = _sim(tmp_path, "licm")
    assert licm["collisions"] == 0 and licm["min_obstacle_clearance"] > 0.5 and licm["arrived"]


def test_distance_formation_holds_its_distances_not_its_orientation(tmp_path):
    """The distance-based gradient law brings the leader to the target past the paper's obstacles
    without a collision and holds the triangle's edge lengths (its own objective), but not the
    offsets' orientation: the offset-based formation error stays large, so the run never counts
    as arrived - what the metrics say of a law that needs no common frame."""
    code, m, _ = _sim(tmp_path, "examples.distance_formation:Law", "stop.k_max=600")
    assert m["final_target_distance"] < 0.1 and m["collisions"] == 0 and m["min_obstacle_clearance"] > 0.5
    traj = np.load(tmp_path / "examples.distance_formation_Law" / "trajectory.npz")
    q = traj["q"][-1]
    offsets = np.array(resolve("triangle").agents.offsets).T
    for i, j in ((0, 1), (0, 2), (1, 2)):
        assert abs(np.linalg.norm(q[i] - q[j]) - np.linalg.norm(offsets[i] - offsets[j])) < 0.01
    assert code == 1 and not m["arrived"] and m["formation_error_max"] > 1.0


@pytest.mark.parametrize("how, says", [
    ("raise", "raised ZeroDivisionError: division by zero in the author's code"),
    ("nan", "command (nan, 0.0) is not finite"),
    ("inf", "command (0.0, inf) is not finite"),
    ("shape", "is not a pair of numbers"),
    ("type", "returned str, not a Command or (u, state)"),
])
def test_a_misbehaving_law_aborts_the_sim_run_naming_agent_and_law(tmp_path, how, says):
    law = "tests.laws_misbehaving:Law"
    code, m, events = _sim(tmp_path, law, f"control.params.how={how!r}".replace("'", '"'), "stop.k_max=50")
    assert code == 1 and m["complete"] is False
    assert m["reason"].startswith(f"aborted: agent 2: law '{law}' failed at tick 5: ") and says in m["reason"]
    error = next(e for e in events if e["kind"] == "error")
    assert error["agent"] == 2 and error["law"] == law and error["tick"] == 5
    out = tmp_path / law.replace(":", "_")
    ticks = np.load(out / "trajectory.npz")["tick"]
    assert ticks.tolist() == [0, 1, 2, 3, 4] and m["ticks"] == 4  # every tick before the failure is kept
    assert len((out / "trajectory.csv").read_text().splitlines()) == 1 + 5 * 3


def test_an_agent_brain_gives_its_law_what_it_received_and_reports_a_failure():
    """AgentBrain builds the view from its rx (ids, ticks, offsets, adjacency row) and a law that
    misbehaves goes to its failure hook (the process exits with LAW_FAILED_EXIT) with no command sent."""
    from licm_swarm import wire

    s = resolve("triangle", overrides=["control.law=tests.laws_misbehaving:Law", 'control.params.how="nan"', "control.params.at_tick=1"])
    brain = AgentBrain(s, 2)
    seen: list[laws.LawFailure] = []
    brain.on_law_failure = seen.append
    brain.on_state(wire.StateMsg(id=2, k=0, q=(-2.5, -4.0)))
    reply = brain.on_rx(wire.RxMsg(id=2, k=0, q=(-2.5, -4.0), obs=[(0.0, 1.5)], poses=[(3, 0, 1, -6.0, -2.6), (1, 0, 1, -4.0, -1.5)]))
    assert reply is not None  # tick 0: the law answers
    view = brain.inputs()
    assert (view.agent, view.tick, view.nbr_ids, view.nbr_ticks, view.agent_ids) == (2, 0, [1, 3], [0, 0], [1, 3])
    assert view.offset == (-1.5, -1.5) and view.adjacency == (1, 3) and view.degree == 2 and view.obstacles == [(0.0, 1.5)]
    assert view.nbr[0] == (-4.0, -1.5, 0.0, 3.0)  # (x_1, y_1, d_1 - d_2)
    assert brain.on_rx(wire.RxMsg(id=2, k=1, q=(-2.49, -4.0), obs=[], poses=[])) is None
    assert len(seen) == 1 and str(seen[0]) == "agent 2: law 'tests.laws_misbehaving:Law' failed at tick 1: command (nan, 0.0) is not finite"


class BatchedBroken(laws.LicmLaw):
    """A batched law whose batch comes back one row short from tick 3 on."""

    def commands(self, inputs, state):
        out = super().commands(inputs, state)
        return out if int(state.age.max()) < 2 else laws.BatchCommand(out.u[:-1], out.state, out.srm_active, out.triggered)


def test_a_batched_law_that_fails_as_a_whole_aborts_the_sim_run(tmp_path):
    code, m, events = _sim(tmp_path, f"{__name__}:BatchedBroken", "stop.k_max=50")
    error = next(e for e in events if e["kind"] == "error")
    assert code == 1 and not m["complete"] and error["agent"] is None and error["tick"] == 3
    assert m["reason"] == f"aborted: all agents (batched): law '{__name__}:BatchedBroken' failed at tick 3: " \
                          "commands() returned shape (2, 2), not (3, 2)"


@pytest.mark.parametrize("how, agent, says", [
    ("init", None, "all agents (batched): law 'tests.laws_misbehaving:Law' failed at tick 0: could not be built: RuntimeError: "
                   "no licence for the solver"),
    ("state", None, "all agents (batched): law 'tests.laws_misbehaving:Law' failed at tick 0: initial state: raised KeyError: 2"),
])
def test_a_law_that_cannot_start_aborts_the_sim_run(tmp_path, how, agent, says):
    code, m, events = _sim(tmp_path, "tests.laws_misbehaving:Law", f'control.params.how="{how}"')
    error = next(e for e in events if e["kind"] == "error")
    assert code == 1 and not m["complete"] and m["reason"] == f"aborted: {says}" and error["agent"] is agent


def test_an_agent_whose_law_cannot_start_names_itself():
    s = resolve("triangle", overrides=["control.law=tests.laws_misbehaving:Law", 'control.params.how="state"'])
    AgentBrain(s, 1)  # agent 1's state is fine
    with pytest.raises(laws.LawFailure, match="^agent 2: law 'tests.laws_misbehaving:Law' failed at tick 0: initial state"):
        AgentBrain(s, 2)
