"""The agent's transport-free logic (agent/node.py ``AgentBrain``): the messages it builds validate
against the wire models, leader failover, membership, stale neighbours; and the plain-dict
messages the world builds (world/node.py) validate too, with the world driven in-process by
fake publishers that hand every message to real AgentBrains."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from licm_swarm import engine, wire
from licm_swarm.agent.node import AgentBrain
from licm_swarm.scenarios import resolve


@pytest.fixture(scope="module")
def triangle():
    return resolve(shape="triangle")


def state(brain: AgentBrain, k: int, q=None, obs=()) -> wire.StateMsg:
    q = tuple(brain.form.initial[brain.i]) if q is None else q
    return wire.StateMsg(id=brain.id, k=k, q=q, obs=list(obs))


def roundtrip(reply: dict, cls, agent: int):
    """Pack a reply as the node does (encode_raw) and decode it as the receiver does."""
    return wire.decode(wire.encode_raw(reply), cls, agent_from_key=agent)


# ------------------------------------------------------------------------------------------
# the messages the agent builds


def test_agent_replies_validate_against_the_wire_models(triangle):
    brain = AgentBrain(triangle, 1)
    st = wire.decode(wire.encode(state(brain, 0, obs=[(0.0, 1.5)])), wire.StateMsg, 1)
    pose_dict = brain.on_state(st)
    pose = roundtrip(pose_dict, wire.PoseMsg, 1)
    assert (pose.id, pose.k, pose.seq) == (1, 0, 1)
    assert pose.q == (-4.0, -1.5)
    rx = wire.RxMsg(id=1, k=0, poses=[(2, 0, 1, -2.5, -4.0), (3, 0, 1, -6.0, -2.6)])
    cmd_dict = brain.on_rx(wire.decode(wire.encode(rx), wire.RxMsg, 1))
    cmd = roundtrip(cmd_dict, wire.CmdMsg, 1)
    assert (cmd.id, cmd.k) == (1, 0)
    assert cmd.rx == [(2, 1), (3, 1)]
    assert cmd.rej == 0
    assert all(np.isfinite(cmd.u)) and np.hypot(*cmd.u) <= triangle.limits.v_max * (1 + 1e-12)
    assert np.hypot(*cmd.u) > 0  # out of formation: it moves
    # the second tick counts its broadcasts on
    pose2 = roundtrip(brain.on_state(state(brain, 1)), wire.PoseMsg, 1)
    assert pose2.seq == 2 and pose2.k == 1


def test_agent_command_is_the_control_law_for_what_it_received(triangle):
    # the leader (agent 3) with no deliveries: pure attraction toward the target (14, 14),
    # saturated to v_max along the direction from its start (-6, -2.6)
    brain = AgentBrain(triangle, 3)
    brain.on_state(state(brain, 0))
    cmd = roundtrip(brain.on_rx(wire.RxMsg(id=3, k=0)), wire.CmdMsg, 3)
    d = np.array([14.0, 14.0]) - np.array([-6.0, -2.6])
    np.testing.assert_allclose(cmd.u, triangle.limits.v_max * d / np.linalg.norm(d), rtol=1e-12)


def test_agent_ignores_old_ticks_and_bad_deliveries(triangle):
    brain = AgentBrain(triangle, 1)
    assert brain.on_state(state(brain, 5)) is not None
    assert brain.on_state(state(brain, 5)) is None  # not newer
    assert brain.on_state(state(brain, 4)) is None
    assert brain.rejects["old_tick"] == 2
    assert brain.on_rx(wire.RxMsg(id=1, k=4)) is None  # not the current tick
    assert brain.rejects["wrong_tick"] == 1
    # its own broadcast, a sender beyond N and a broadcast from the future are not used
    rx = wire.RxMsg(id=1, k=5, poses=[(1, 5, 1, 0.0, 0.0), (9, 5, 1, 0.0, 0.0), (2, 6, 1, 0.0, 0.0), (3, 5, 4, -6.0, -2.6)])
    cmd = roundtrip(brain.on_rx(rx), wire.CmdMsg, 1)
    assert cmd.rx == [(3, 4)]
    assert brain.rejects["bad_delivery"] == 3
    assert cmd.rej == sum(brain.rejects.values()) == 6


def test_agent_id_out_of_range(triangle):
    for bad in (0, 4):
        with pytest.raises(ValueError):
            AgentBrain(triangle, bad)


# ------------------------------------------------------------------------------------------
# leader failover


def test_configured_leader_while_it_lives(triangle):
    brain = AgentBrain(triangle, 1)
    assert brain.leader() == 2  # 0-based: agent 3
    brain.on_membership(2, False)  # a follower dies: no change
    assert brain.leader() == 2


def test_failover_to_the_highest_live_id(triangle):
    brain = AgentBrain(triangle, 1)
    assert brain.failover is True  # the default
    brain.on_membership(3, False)
    assert brain.leader() == 1  # agent 2
    brain.on_membership(2, False)
    assert brain.leader() == 0  # agent 1: itself
    brain.on_membership(3, True)  # the configured leader is back (restarted)
    assert brain.leader() == 2


def test_failover_is_seen_in_the_inputs(triangle):
    brain = AgentBrain(triangle, 2)
    brain.on_state(state(brain, 0))
    assert not brain.inputs().is_leader[0]
    brain.on_membership(3, False)
    assert brain.inputs().is_leader[0]


def test_without_failover_the_configured_leader_stays(triangle):
    s = resolve(shape="triangle", overrides=["agents.failover=false"])
    brain = AgentBrain(s, 2)
    brain.on_membership(3, False)
    assert brain.leader() == 2
    brain.on_state(state(brain, 0))
    assert not brain.inputs().is_leader[0]


def test_membership_of_itself_and_unknown_ids_is_ignored(triangle):
    brain = AgentBrain(triangle, 3)
    brain.on_membership(3, False)  # its own token: it is evidently alive
    brain.on_membership(0, False)
    brain.on_membership(99, False)
    assert brain.dead == set()
    assert brain.leader() == 2


def test_failover_matches_the_world_rule(triangle):
    # the world's World.leader and every agent's AgentBrain.leader must agree on who leads
    from licm_swarm.world.node import World
    from licm_swarm.zsession import Endpoints

    world = World(triangle, "unit", Endpoints())
    for dead in [(), (3,), (2, 3), (1, 3), (1,), (1, 2)]:
        alive = np.array([i + 1 not in dead for i in range(3)])
        for me in (i + 1 for i in range(3) if alive[i]):
            brain = AgentBrain(triangle, me)
            for d in dead:
                brain.on_membership(d, False)
            assert brain.leader() == world.leader(alive), (dead, me)


# ------------------------------------------------------------------------------------------
# the neighbour table: membership and staleness


def test_a_dead_agent_leaves_the_table_at_once(triangle):
    brain = AgentBrain(triangle, 1)
    brain.on_state(state(brain, 0))
    brain.on_rx(wire.RxMsg(id=1, k=0, poses=[(2, 0, 1, -2.5, -4.0), (3, 0, 1, -6.0, -2.6)]))
    assert set(brain.table) == {1, 2}
    brain.on_membership(2, False)
    assert set(brain.table) == {2}
    inp = brain.inputs()
    np.testing.assert_array_equal(inp.nbr_q, [[-6.0, -2.6]])
    np.testing.assert_array_equal(inp.agent_q, [[-6.0, -2.6]])


def test_stale_neighbours_are_not_used(triangle):
    stale_after = triangle.channel.stale_after
    brain = AgentBrain(triangle, 1)
    brain.on_state(state(brain, 0))
    brain.on_rx(wire.RxMsg(id=1, k=0, poses=[(2, 0, 1, -2.5, -4.0), (3, 0, 1, -6.0, -2.6)]))
    # from now on only agent 3 is heard from
    for k in range(1, stale_after + 2):
        brain.on_state(state(brain, k))
        brain.on_rx(wire.RxMsg(id=1, k=k, poses=[(3, k, k + 1, -6.0, -2.6)]))
        inp = brain.inputs()
        if k <= stale_after:  # age k <= stale_after: still used
            np.testing.assert_array_equal(inp.nbr_q, [[-2.5, -4.0], [-6.0, -2.6]])
        else:  # age stale_after + 1: dropped from consensus and collision avoidance
            np.testing.assert_array_equal(inp.nbr_q, [[-6.0, -2.6]])
            np.testing.assert_array_equal(inp.agent_q, [[-6.0, -2.6]])
            np.testing.assert_array_equal(inp.nbr_offset_diff, [np.array([0.0, 0.0]) - np.array([-1.5, 1.5])])
    assert inp.nbr_owner.tolist() == [0] and inp.agent_owner.tolist() == [0]


def test_an_older_delivery_does_not_overwrite_a_newer_one(triangle):
    brain = AgentBrain(triangle, 1)
    brain.on_state(state(brain, 10))
    brain.on_rx(wire.RxMsg(id=1, k=10, poses=[(2, 10, 11, 1.0, 1.0), (2, 8, 9, 5.0, 5.0)]))  # delayed copy after
    assert brain.table[1] == (10, 11, (1.0, 1.0))


def test_the_stale_limit_is_the_scenario_s():
    s = resolve(shape="triangle", overrides=["channel.stale_after=1"])
    brain = AgentBrain(s, 1)
    brain.on_state(state(brain, 0))
    brain.on_rx(wire.RxMsg(id=1, k=0, poses=[(2, 0, 1, -2.5, -4.0)]))
    brain.on_state(state(brain, 1))
    assert len(brain.inputs().nbr_q) == 1
    brain.on_state(state(brain, 2))
    assert len(brain.inputs().nbr_q) == 0


# ------------------------------------------------------------------------------------------
# the world's messages, built by the real World loop with fake publishers


class _Payload:
    def __init__(self, data: bytes) -> None:
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data


class _Sample:
    def __init__(self, key: str, data: bytes, kind=None) -> None:
        self.key_expr = key
        self.payload = _Payload(data)
        self.kind = kind


class _Pub:
    def __init__(self, put) -> None:
        self.put = put


def run_world_in_process(scenario, on_telemetry=None, run_id: str = "unit"):
    """Run World._run_ticks with every publisher replaced by a function: the world's state and rx
    messages are decoded with wire.decode and fed to one AgentBrain per agent, whose replies go
    back through the world's own Inbox.offer.  ``on_telemetry(world, brains, record)`` sees each
    unpacked telemetry record.  Returns (world, brains, statuses, telemetry records, exit code)."""
    from licm_swarm.world.node import World
    from licm_swarm.zsession import Endpoints

    world = World(scenario, run_id, Endpoints(), startup_timeout=5.0)
    keys = world.keys
    n = world.form.n
    brains = [AgentBrain(scenario, a) for a in range(1, n + 1)]
    statuses: list = []
    telemetry: list = []

    def to_agent(a: int, cls, handler, reply_key):
        def put(data: bytes) -> None:
            msg = wire.decode(data, cls, agent_from_key=a)  # raises on a bad world message
            reply = handler(brains[a - 1], msg)
            if reply is not None:
                world.inbox.offer(_Sample(reply_key(a), wire.encode_raw(reply)))

        return _Pub(put)

    def status(data: bytes) -> None:
        msg = wire.decode(data, wire.StatusMsg)
        statuses.append(msg)
        if msg.kind == "done":
            world.stop_requested.set()  # the supervisor's "stop" after the done status

    def tel(data: bytes) -> None:
        record = msgpack.unpackb(data)
        telemetry.append(record)
        if on_telemetry is not None:
            on_telemetry(world, brains, record)

    world.pub_state = [to_agent(a, wire.StateMsg, lambda b, m: b.on_state(m), keys.pose) for a in range(1, n + 1)]
    world.pub_rx = [to_agent(a, wire.RxMsg, lambda b, m: b.on_rx(m), keys.cmd) for a in range(1, n + 1)]
    world.pub_tel = _Pub(tel)
    world.pub_status = _Pub(status)
    world.alive[:] = True
    world.ever_alive[:] = True
    world.started.set()
    code = world._run_ticks()
    return world, brains, statuses, telemetry, code


def spy_on_states(monkeypatch) -> list[wire.StateMsg]:
    """Every StateMsg any AgentBrain is given, in order."""
    got: list[wire.StateMsg] = []
    original = AgentBrain.on_state

    def spy(self, msg):
        got.append(msg)
        return original(self, msg)

    monkeypatch.setattr(AgentBrain, "on_state", spy)
    return got


def test_world_messages_validate_and_the_loop_matches_the_engine():
    s = resolve(shape="triangle", overrides=["stop.k_max=40"])
    world, brains, statuses, telemetry, code = run_world_in_process(s)
    assert code == 0
    assert [m.kind for m in statuses] == ["running", "done"]
    assert statuses[-1].reason == "k_max" and statuses[-1].ticks == 40
    assert sum(world.inbox.rejects.values()) == 0, world.inbox.rejects
    assert all(sum(b.rejects.values()) == 0 for b in brains), [b.rejects for b in brains]
    assert all(b.tick == 39 for b in brains)
    assert [t["k"] for t in telemetry] == list(range(41))  # one per tick and the final pose row
    assert all(t["late"] == [] for t in telemetry)
    # the ideal channel in lockstep: the same trajectory as the in-process engine, bit for bit
    eng = engine.Engine(s)
    for _ in range(40):
        eng.step()
    assert world.q.tobytes() == eng.q.tobytes()


def test_world_state_messages_carry_sensed_obstacles(monkeypatch):
    # obstacles near the starts: agent 1 (-4, -1.5) senses (-3, -1) (1.12 away) and (-2.5, -3.5)
    # (2.5 away); agent 2 (-2.5, -4) senses only (-2.5, -3.5); nobody senses (10, 10); sensing_range 3
    s = resolve(shape="triangle", overrides=["stop.k_max=1", "environment.obstacles=[[-3.0, -1.0], [10.0, 10.0], [-2.5, -3.5]]"])
    got = spy_on_states(monkeypatch)
    run_world_in_process(s)
    by_id = {m.id: m for m in got}
    assert set(by_id) == {1, 2, 3}
    assert by_id[1].obs == [(-3.0, -1.0), (-2.5, -3.5)]  # in obstacle-index order
    assert by_id[2].obs == [(-2.5, -3.5)]
    assert by_id[3].q == (-6.0, -2.6)
    obstacles = np.array(s.environment.obstacles)
    for m in got:
        expected = [tuple(o) for o in obstacles if np.linalg.norm(o - np.array(m.q)) <= s.limits.sensing_range]
        assert m.obs == expected


def test_world_and_agents_fail_over_together_when_the_leader_dies(monkeypatch):
    # at the telemetry of tick 10 the leader's liveliness token goes away: from tick 11 on the
    # world reports agent_down (a valid StatusMsg), names agent 2 the leader, stops sending to
    # agent 3 and reports its body to the others as an obstacle
    import zenoh

    s = resolve(shape="triangle", overrides=["stop.k_max=30"])
    got = spy_on_states(monkeypatch)

    def kill_leader_at_10(world, brains, record):
        if record["k"] == 10:
            world._on_alive(_Sample(world.keys.alive_agent(3), b"", kind=zenoh.SampleKind.DELETE))
            for b in brains:
                b.on_membership(3, False)

    world, brains, statuses, telemetry, code = run_world_in_process(s, kill_leader_at_10)
    assert code == 0
    downs = [m for m in statuses if m.kind == "agent_down"]
    assert len(downs) == 1 and downs[0].model_extra["agent"] == 3 and downs[0].model_extra["tick"] == 11
    assert [t["leader"] for t in telemetry[:11]] == [2] * 11
    assert all(t["leader"] == 1 for t in telemetry[11:])
    assert brains[0].leader() == brains[1].leader() == 1
    assert max(m.k for m in got if m.id == 3) == 10  # no state to the dead agent after its death
    body = tuple(world.q[2])
    sensed_by = [m for m in got if m.id != 3 and m.k >= 11 and np.linalg.norm(np.array(m.q) - body) <= s.limits.sensing_range]
    assert sensed_by  # the others pass within sensing range of the body
    assert all(body in m.obs for m in sensed_by)
