"""``--topology auto`` picks the peer mesh for small runs and the router from ROUTER_FROM agents on."""

from __future__ import annotations

import pytest

from licm_swarm.supervisor.launch import ROUTER_FROM, choose_topology


@pytest.mark.parametrize(("n", "expected"), [(3, "peer"), (ROUTER_FROM - 1, "peer"), (ROUTER_FROM, "router"), (250, "router")])
def test_auto_chooses_by_size(n: int, expected: str) -> None:
    assert choose_topology("auto", n) == expected


@pytest.mark.parametrize("asked", ["peer", "router"])
def test_an_explicit_topology_is_kept(asked: str) -> None:
    assert choose_topology(asked, 3) == asked
    assert choose_topology(asked, 250) == asked
