"""Scenario seals between real Zenoh sessions in one process (licm_swarm/seal.py)."""

from __future__ import annotations

import pytest

from licm_swarm import seal
from licm_swarm.scenarios import resolve
from licm_swarm.zsession import Endpoints, free_port, open_session

PREFIX = "licm/seal-test"


@pytest.fixture
def sessions():
    port = free_port()
    a = open_session(Endpoints(mode="peer", listen=(f"tcp/127.0.0.1:{port}",)))
    b = open_session(Endpoints(mode="peer", connect=(f"tcp/127.0.0.1:{port}",)))
    try:
        yield a, b
    finally:
        b.close()
        a.close()


def test_the_seal_ignores_endpoints_but_not_the_scenario():
    base = seal.ScenarioSeal.of(resolve("triangle"), "world")
    assert base.digest == seal.ScenarioSeal.of(resolve("triangle", overrides=['zenoh.connect=["tcp/10.0.0.1:7447"]']), "x").digest
    assert base.digest != seal.ScenarioSeal.of(resolve("square"), "world").digest
    assert base.digest != seal.ScenarioSeal.of(resolve("triangle", overrides=["gains.epsilon=0.3"]), "world").digest


def test_peers_with_the_same_scenario_pass_and_another_scenario_is_named(sessions):
    world, agent = sessions
    mine = seal.ScenarioSeal.of(resolve("triangle"), "world")
    same = seal.declare(agent, PREFIX, seal.ScenarioSeal.of(resolve("triangle"), "agent-1"))
    other = seal.declare(agent, PREFIX, seal.ScenarioSeal.of(resolve("square"), "agent-2"))
    try:
        problems = seal.check(world, PREFIX, mine, ["agent-1", "agent-2", "agent-3"], timeout=1.0)
    finally:
        same.undeclare()
        other.undeclare()
    assert len(problems) == 2
    assert problems[0].startswith("agent-2 runs scenario 'square'") and "this world runs 'triangle'" in problems[0]
    assert problems[1].startswith("agent-3 did not say which scenario it runs")


def test_a_hostile_answer_is_no_answer(sessions):
    world, rogue = sessions
    q = rogue.declare_queryable(seal.key(PREFIX, "agent-1"), lambda query: query.reply(seal.key(PREFIX, "agent-1"), b"\xff{not json"))
    try:
        problems = seal.check(world, PREFIX, seal.ScenarioSeal.of(resolve("triangle"), "world"), ["agent-1"], timeout=1.0)
    finally:
        q.undeclare()
    assert problems == [f"agent-1 did not say which scenario it runs (no answer on {PREFIX}/scenario/agent-1 within 1 s)"]
    assert seal.ScenarioSeal.parse(b'{"role": 1, "name": "x", "digest": "y"}') is None
