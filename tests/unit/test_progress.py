"""The live progress line of ``up`` (supervisor/launch.py Progress.line): at most 79 columns, the rate always in it."""

from __future__ import annotations

import pytest

from licm_swarm.supervisor.launch import Progress


def test_the_usual_line_keeps_the_rate() -> None:
    full = "tick 120  alive 3/3  form. err 0.012  to target 17.500  injected loss 4  250/s"
    assert Progress.line(120, 3, 3, 0.0123, 17.5, 4, 250.0) == full
    # a wider one: the names are shortened; the rate was the figure that went, without a word
    assert Progress.line(1200, 3, 3, 0.0123, 117.5, 1234, 2500.0) == "tick 1200  alive 3/3  err 0.012  to target 117.500  loss 1234  2500/s"


@pytest.mark.parametrize("tick, n, injected, dist", [
    (1_234_567, 24, 9_876_543, 1234.5),  # a long soak: every figure wide
    (10_000_000, 100_000, 10**12, 1e9),  # as wide as the scenario allows
])
def test_a_long_line_keeps_the_tick_and_the_rate_within_79_columns(tick, n, injected, dist) -> None:
    line = Progress.line(tick, n, n, 0.5, dist, injected, 12_345.0)
    assert len(line) <= 79, line
    assert str(tick) in line and line.endswith("  12345/s"), line
