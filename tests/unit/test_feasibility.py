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
