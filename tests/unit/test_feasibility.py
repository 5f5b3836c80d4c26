"""Configurations that cannot work are said at the start (licm_swarm/feasibility.py)."""

from __future__ import annotations

import pytest

from licm_swarm import feasibility
from licm_swarm.scenarios import resolve


@pytest.mark.parametrize("overrides", [[], ["channel.loss=0.3"], ["channel.delay=5"], ["channel.delay=2", "channel.jitter=3"]])
def test_workable_channels_get_no_warning(overrides):
    assert feasibility.warnings(resolve("triangle", overrides=overrides)) == []


@pytest.mark.parametrize("overrides, words", [
    (["channel.delay=6"], "every neighbour's pose arrives stale"),
    (["channel.delay=3", "channel.jitter=3"], "some poses arrive stale"),
    (["channel.loss=1"], "delivers nothing"),
    (["channel.loss=0.5"], "in 1.6% of windows"),
    (["channel.delay=5", "channel.loss=0.5"], "in 50.0% of windows"),  # the README sweep's broken cell
    (["channel.stale_after=2", "channel.delay=3"], "more than channel.stale_after = 2"),
])
def test_channels_that_keep_neighbours_stale_are_warned_about(overrides, words):
    lines = feasibility.warnings(resolve("triangle", overrides=overrides))
    assert len(lines) == 1 and lines[0].startswith("warning: ") and words in lines[0]


def test_delay_faults_count_on_top_of_the_channel_delay_and_realtime_ms_round_up():
    s = resolve("triangle", overrides=["channel.delay=2", 'faults=[{kind="delay", ticks=4, start=100}]'])
    assert "faults[0] (delay from tick 100): a delay of 6 ticks" in feasibility.warnings(s)[0]
    s = resolve("triangle", overrides=["clock.mode=realtime", "clock.rate_hz=20", 'faults=[{kind="delay", ms=260}]'])
    assert "a delay of 6 ticks" in feasibility.warnings(s)[0]  # 260 ms at 20 Hz: 5.2 -> 6 ticks


# -- placement: where the agents start and the leader goes -----------------------------------------

@pytest.mark.parametrize("shape", ["triangle", "square", "hexagon"])
def test_the_papers_placements_get_no_warning(shape):
    assert feasibility.placement_warnings(resolve(shape)) == [] and feasibility.unreachable_target(resolve(shape)) is None


@pytest.mark.parametrize("overrides, words", [
    # agent 1 0.05 from obstacle 1 (0, 1.5): in contact at tick 0
    (["agents.initial=[[0.05, 1.5, 0.0], [-2.5, -4.0, 0.0], [-6.0, -2.6, 0.0]]"],
     "agent 1 starts 0.05 from obstacle 1 (0, 1.5), within the collision distance 0.1"),
    (["agents.initial=[[0.5, 1.5, 0.0], [-2.5, -4.0, 0.0], [-6.0, -2.6, 0.0]]"], "agent 1 starts 0.5 from obstacle 1 (0, 1.5), within its "
     "action distance gains.rho_m = 1"),
    (["agents.initial=[[-4.0, -1.5, 0.0], [-4.05, -1.5, 0.0], [-6.0, -2.6, 0.0]]"], "agents 1 and 2 start 0.05 apart"),
    (["environment.target=[0.22, 1.5]"], "environment.target (0.22, 1.5) is 0.22 from obstacle 1 (0, 1.5), within gains.rho_m = 1"),
])
def test_placements_that_work_against_the_run_are_warned_about(overrides, words):
    lines = feasibility.placement_warnings(resolve("triangle", overrides=overrides))
    assert len(lines) == 1 and words in lines[0] and lines[0].startswith("warning: ")


def test_a_target_inside_an_obstacles_body_is_unreachable():
    problem = feasibility.unreachable_target(resolve("triangle", overrides=["environment.target=[0.05, 1.5]"]))
    assert problem is not None and "inside its body" in problem and "never reach" in problem
    assert feasibility.unreachable_target(resolve("triangle", overrides=["environment.target=[0.22, 1.5]"])) is None


def test_many_agents_in_contact_are_a_few_lines():
    sc = resolve("polygon", agents=40, overrides=["limits.agent_radius=5"])
    pairs = [line for line in feasibility.placement_warnings(sc) if "apart" in line or "pairs" in line]
    assert len(pairs) == feasibility.PLACEMENT_LINES + 1 and "more pairs of agents in contact" in pairs[-1]
