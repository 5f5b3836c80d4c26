"""The law on any graph: the gains' degree bound, the graph checks and the oscillation figures (pure)."""

from __future__ import annotations

import numpy as np
import pytest

from licm_swarm import stability
from licm_swarm.config import validate
from licm_swarm.formation import Formation
from licm_swarm.scenarios import generated_scenario_data, paper_scenario_data
from licm_swarm.supervisor.figures import OSCILLATION_WINDOW, oscillation, step_reversals, verdict
from tests.graph_family import GRAPHS, graph_edges


def _polygon(n: int, kind: str, **sections: dict) -> dict:
    data = generated_scenario_data("polygon", n)
    pts = np.array(data["agents"]["offsets"], dtype=float).T
    agents = {k: v for k, v in data["agents"].items() if k != "edges"}
    agents["edges"] = [[i + 1, j + 1] for i, j in graph_edges(kind, pts, n - 1)]
    data = {**data, "agents": agents}
    for name, values in sections.items():
        data[name] = {**data.get(name, {}), **values}
    return data


@pytest.mark.parametrize("shape", ["triangle", "square", "hexagon"])
def test_the_papers_rings_keep_their_gains(shape):
    scenario = validate(paper_scenario_data(shape))
    rep = stability.report(scenario)
    assert rep.gains == [scenario.gains.epsilon] * (scenario.n - 1) + [scenario.gains.kappa]
    assert rep.stable and stability.warnings(scenario) == []


@pytest.mark.parametrize("n", [5, 9, 16])
@pytest.mark.parametrize("kind", GRAPHS)
def test_default_gains_keep_the_loop_inside_the_unit_circle_on_every_graph(kind, n):
    scenario = validate(_polygon(n, kind))
    rep = stability.report(scenario)
    assert rep.step_max <= scenario.gains.step_bound + 1e-12  # the Gershgorin bound the cap guarantees
    assert rep.spectral_radius is not None and rep.spectral_radius < 1.0, rep


def test_random_graphs_stay_stable_with_the_default_gains_and_fail_with_fixed_ones():
    rng = np.random.default_rng(3)
    unstable_fixed = 0
    for _ in range(12):
        n = int(rng.integers(4, 14))
        data = generated_scenario_data("polygon", n)
        edges = {(i, (i + 1) % n) for i in range(n)}  # a ring keeps it connected
        edges |= {tuple(sorted(map(int, rng.choice(n, 2, replace=False)))) for _ in range(int(rng.integers(0, 3 * n)))}
        data["agents"] = {**{k: v for k, v in data["agents"].items() if k != "edges"},
                          "edges": [[i + 1, j + 1] for i, j in sorted(edges)]}
        assert stability.report(validate(data)).stable
        fixed = validate({**data, "gains": {"epsilon": 0.4, "kappa": 0.4}})  # explicit gains are taken as given
        assert fixed.gains.step_bound == 0.0
        rep = stability.report(fixed)
        if not rep.stable:
            unstable_fixed += 1
            assert any("leaves the unit circle" in w for w in stability.warnings(fixed))
    assert unstable_fixed > 0  # the family really holds graphs the old fixed gains break


def test_explicit_gains_on_the_pentagon_with_leader_to_all_are_warned():
    scenario = validate(_polygon(5, "ring+leader", gains={"kappa": 0.4}))
    lines = stability.warnings(scenario)
    assert len(lines) == 1 and lines[0].startswith("warning: gains.kappa: gain 0.4 x degree 4")
    assert stability.report(scenario).spectral_radius > 1.0  # type: ignore[operator]


def test_isolated_and_unreachable_agents_are_warned():
    data = _polygon(6, "ring")
    data["agents"]["edges"] = [[1, 2], [2, 3], [4, 5], [5, 6]]  # agents 1-3 cut off from the leader 6
    scenario = validate(data)
    rep = stability.report(scenario)
    assert rep.unreached == [1, 2, 3]
    assert any("no chain of neighbours" in w for w in stability.warnings(scenario))
    data["agents"]["edges"] = [[2, 3], [3, 4], [4, 5], [5, 6]]
    assert stability.report(validate(data)).isolated == [1]


def test_a_directed_adjacency_is_honoured_not_made_undirected():
    data = paper_scenario_data("triangle")
    data["agents"]["adjacency"] = [[0, 1, 1], [0, 0, 1], [0, 0, 0]]  # 1 listens to 2 and 3, 2 to 3; the leader to none
    scenario = validate(data)
    form = Formation.from_scenario(scenario)
    assert form.neighbours == ((1, 2), (2,), ())
    rep = stability.report(scenario)
    assert rep.directed and rep.degree == [2, 1, 0] and rep.unreached == [] and rep.isolated == []


def test_step_reversals_see_a_period_two_cycle_and_not_a_turn():
    v = 0.1
    t = np.arange(60)
    cycle = np.stack([np.where(t % 2 == 0, 0.0, v), np.zeros(60)], axis=1)[:, None, :]  # back and forth at v_max
    turn = np.stack([np.minimum(t, 30) * v, np.maximum(t - 30, 0) * v], axis=1)[:, None, :]  # a 90 degree corner
    q = np.concatenate([cycle, turn], axis=1)
    alive = np.ones((60, 2), dtype=bool)
    rev = step_reversals(q, alive, v)
    assert rev[:, 0].all() and not rev[:, 1].any()
    osc = oscillation(q, alive, v, 1.0)
    assert osc["oscillating"] == [1] and osc["chatter"]["2"] == 0.0
    line = verdict({"reason": "k_max", **osc})
    assert line.startswith("oscillating (k_max): agent 1 ") and f"last {OSCILLATION_WINDOW} ticks" in line
    assert verdict({"reason": "k_max", **oscillation(q[:, 1:], alive[:, 1:], v, 1.0)}) == "k_max"


def test_seeded_start_jitter_moves_every_start_by_at_most_its_bound():
    base = paper_scenario_data("hexagon")
    plain = Formation.from_scenario(validate(base)).initial
    moved = [Formation.from_scenario(validate({**base, "seed": s, "agents": {**base["agents"], "start_jitter": 0.5}})).initial
             for s in (1, 2, 1)]
    assert np.abs(moved[0] - plain).max() <= 0.5 and not np.array_equal(moved[0], plain)
    assert not np.array_equal(moved[0], moved[1]) and np.array_equal(moved[0], moved[2])


def test_the_seed_moves_a_generated_start():
    from licm_swarm.scenarios import resolve

    a, b = resolve("wedge", agents=5), resolve("wedge", agents=5, overrides=["seed=5"])
    assert a.agents.initial != b.agents.initial and b.seed == 5


def test_the_repair_rule_adopts_the_live_agents_and_gives_way_back():
    form = Formation.from_scenario(validate(paper_scenario_data("hexagon")))  # ring 1-2-...-6-1
    assert form.neighbours_in_effect(0, {1}, repair=True) == (1, 5)  # one neighbour left: as the formation says
    assert form.neighbours_in_effect(0, {1, 5}, repair=True) == (2, 3, 4)
    assert form.neighbours_in_effect(0, {1, 5}, repair=False) == (1, 5)


def test_ringing_slower_than_period_two_is_oscillating_too():
    v = 0.1
    t = np.arange(200)
    angle = t * v / 0.3  # a circle of radius 0.3 at v_max: fast, going nowhere, never reversing
    circling = (0.3 * np.stack([np.cos(angle), np.sin(angle)], axis=1))[:, None, :]
    travelling = np.stack([t * v, np.zeros(200)], axis=1)[:, None, :]
    q = np.concatenate([circling, travelling], axis=1)
    alive = np.ones((200, 2), dtype=bool)
    osc = oscillation(q, alive, v, 1.0)
    assert osc["chatter"]["1"] == 0.0 and osc["oscillating"] == [1]
    assert "without settling" in verdict({"reason": "k_max", **osc})
