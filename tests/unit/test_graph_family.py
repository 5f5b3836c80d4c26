"""The default law on the family of formations of ``tests/graph_family.py`` (the in-process engine).

Every formation arrives within its k_max, with no collision and no limit cycle - but one whose place
at the target lies within an obstacle's range, which gets its warning before the run instead.  The transit error
is held to 0.3 where no obstacle stands in the way (the empty field); among obstacles docs/graphs.md
gives each case's figure, both laws side by side.
"""

from __future__ import annotations

import pytest

from licm_swarm import stability
from licm_swarm.config import validate
from tests.graph_family import cases, run

CASES = list(cases())


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_the_default_law_arrives_without_collision_or_limit_cycle(case):
    o = run(case)
    if stability.blocked_places(validate(case.data)):  # a place at the target inside an obstacle's range: said before the run
        assert any("may never settle" in w for w in stability.warnings(validate(case.data)))
    else:
        assert o.arrived, f"{case.name}: not arrived in {o.k_max} ticks"
    assert o.collisions == 0 and not o.oscillating, o
    if case.name.endswith("/ empty"):
        assert o.transit <= 0.3, o


@pytest.mark.parametrize(("shape", "transit", "arrival"), [("triangle", 0.010, 472), ("square", 0.038, 461), ("hexagon", 0.126, 563)])
def test_the_papers_shapes_are_as_good_as_before(shape, transit, arrival):
    o = run(next(c for c in CASES if c.name == shape))
    assert o.arrived and o.ticks <= arrival and o.transit <= transit + 5e-4, o
