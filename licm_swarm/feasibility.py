"""Configurations that cannot work, said at the start of a run (pure: a scenario in, lines out).

An agent drops a neighbour whose newest pose is older than ``channel.stale_after`` ticks.  A delay
longer than that makes every neighbour stale on arrival: the followers see nobody, stop, and the
formation falls apart.  Loss so high that a neighbour is regularly unheard for a whole staleness
window has the same effect in bursts.  Neither is an error (it may be the point of a study), but
the user hears about it before the run, and the run's ``arrived`` says what came of it.
"""

from __future__ import annotations

import math

from licm_swarm.config import Scenario

# a neighbour unheard for a whole staleness window in at least this share of windows
STALE_SHARE = 0.01


def _delay_ticks(ticks: int, ms: float, scenario: Scenario) -> int:
    if scenario.clock.mode == "realtime" and ms > 0:
        return max(ticks, math.ceil(ms * scenario.clock.rate_hz / 1000.0 - 1e-9))
    return ticks


def warnings(scenario: Scenario) -> list[str]:
    """One line per way the scenario's channel keeps neighbours from ever being fresh."""
    stale = scenario.channel.stale_after
    out = []
    delays = [("channel.delay", scenario.channel.delay, scenario.channel.jitter)]
    for i, f in enumerate(scenario.faults):
        if f.kind == "delay":
            delays.append((f"faults[{i}] (delay from tick {f.start})", _delay_ticks(f.ticks, f.ms, scenario) + scenario.channel.delay,
                           _delay_ticks(f.jitter, f.jitter_ms, scenario) + scenario.channel.jitter))
    for name, delay, jitter in delays:
        if delay > stale:
            out.append(f"warning: {name}: a delay of {delay} ticks is more than channel.stale_after = {stale}: every "
                       "neighbour's pose arrives stale, the agents ignore each other and the formation falls apart")
        elif delay + jitter > stale:
            out.append(f"warning: {name}: delay {delay} + jitter up to {jitter} ticks exceeds channel.stale_after = {stale}: "
                       "some poses arrive stale and are ignored")
    losses = [("channel.loss", scenario.channel.loss)] + [
        (f"faults[{i}] (loss from tick {f.start})", f.p) for i, f in enumerate(scenario.faults) if f.kind == "loss"
    ]
    # a neighbour is fresh while one of the broadcasts sent in the last stale_after - delay + 1 ticks came through
    window = max(stale - scenario.channel.delay + 1, 1)
    for name, p in losses:
        if p >= 1.0:
            out.append(f"warning: {name}: loss 1 delivers nothing: the agents never hear each other")
        elif p > 0 and p**window >= STALE_SHARE:
            out.append(f"warning: {name}: with loss {p:g} a neighbour goes unheard for the {window} ticks that keep it fresh "
                       f"(channel.stale_after {stale}, delay {scenario.channel.delay}) in {p**window:.1%} of windows: "
                       "agents often act without it")
    return out
