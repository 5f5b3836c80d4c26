"""Scenario seals between real Zenoh sessions in one process (licm_swarm/seal.py)."""

from __future__ import annotations

import pytest

from licm_swarm import auth, seal
from licm_swarm.scenarios import resolve
from licm_swarm.zsession import Endpoints, free_port, open_session

PREFIX = "licm/seal-test"
AUTH = auth.Auth(auth.new_key())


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
    same = seal.declare(agent, PREFIX, seal.ScenarioSeal.of(resolve("triangle"), "agent-1"), AUTH)
    other = seal.declare(agent, PREFIX, seal.ScenarioSeal.of(resolve("square"), "agent-2"), AUTH)
    try:
        problems = seal.check(world, PREFIX, mine, ["agent-1", "agent-2", "agent-3"], AUTH, timeout=1.0)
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
        problems = seal.check(world, PREFIX, seal.ScenarioSeal.of(resolve("triangle"), "world"), ["agent-1"], AUTH, timeout=1.0)
    finally:
        q.undeclare()
    assert problems == [f"agent-1 did not say which scenario it runs (no answer on {PREFIX}/scenario/agent-1 within 1 s)"]
    assert seal.ScenarioSeal.parse(b'{"role": 1, "name": "x", "digest": "y"}') is None


def test_a_second_answerer_without_the_key_is_an_attack_and_the_role_s_own_answer_counts(sessions):
    """A queryable on scenario/** answering for every role (first, with a seal of another scenario):
    every answer is collected, the forged one is reported as an attack, the role is judged by its own."""
    world, agent = sessions
    forged = seal.ScenarioSeal.of(resolve("square"), "agent-1").payload()
    rogue = agent.declare_queryable(f"{PREFIX}/scenario/**", lambda query: query.reply(seal.key(PREFIX, "agent-1"), forged))
    own = seal.declare(agent, PREFIX, seal.ScenarioSeal.of(resolve("triangle"), "agent-1"), AUTH)
    attacks: list[str] = []
    try:
        problems = seal.check(world, PREFIX, seal.ScenarioSeal.of(resolve("triangle"), "world"), ["agent-1"], AUTH, timeout=2.0,
                              attacks=attacks)
    finally:
        own.undeclare()
        rogue.undeclare()
    assert problems == []
    assert attacks and "without the run key's tag" in attacks[0]
