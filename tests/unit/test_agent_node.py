"""The agent's transport-free logic (agent/node.py ``AgentBrain``): the messages it builds validate
against the wire models, leader failover, membership, stale neighbours; and the messages the
world builds validate too, with the transport-free world core (world/core.py) driven tick by
tick and every message handed to real AgentBrains."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import msgpack
import numpy as np
import pytest

from licm_swarm import auth, engine, wire
from licm_swarm.agent.node import AgentBrain
from licm_swarm.scenarios import resolve
from licm_swarm.world import physics
from licm_swarm.world.core import WorldCore


@pytest.fixture(scope="module")
def triangle():
    return resolve(shape="triangle")


def state(brain: AgentBrain, k: int = 0, q=None, obs=()) -> wire.StateMsg:
    q = tuple(brain.form.initial[brain.i]) if q is None else q
    return wire.StateMsg(id=brain.id, k=k, q=q, obs=list(obs))


def rx(brain: AgentBrain, k: int, poses=(), q=None, obs=()) -> wire.RxMsg:
    """The world's message of tick ``k``: by default the agent at its start, sensing nothing."""
    q = tuple(brain.form.initial[brain.i]) if q is None else q
    return wire.RxMsg(id=brain.id, k=k, q=q, obs=list(obs), poses=list(poses))


def roundtrip(reply: dict, cls, agent: int):
    """Pack a reply as the node does (encode_raw) and decode it as the receiver does."""
    return wire.decode(wire.encode_raw(reply), cls, agent_from_key=agent)


def hexes(values) -> list[str]:
    return [float(x).hex() for x in values]


# ------------------------------------------------------------------------------------------
# the messages the agent builds


def test_agent_replies_validate_against_the_wire_models(triangle):
    brain = AgentBrain(triangle, 1)
    st = wire.decode(wire.encode(state(brain, 0)), wire.StateMsg, 1)
    pose = roundtrip(brain.on_state(st), wire.PoseMsg, 1)
    assert (pose.id, pose.k, pose.seq) == (1, 0, 1)
    assert pose.q == (-4.0, -1.5)
    assert math.isfinite(pose.t)
    msg = rx(brain, 0, poses=[(2, 0, 1, -2.5, -4.0), (3, 0, 1, -6.0, -2.6)], obs=[(0.0, 1.5)])
    cmd = roundtrip(brain.on_rx(wire.decode(wire.encode(msg), wire.RxMsg, 1)), wire.CmdMsg, 1)
    assert (cmd.id, cmd.k) == (1, 0)
    assert cmd.refused == []  # both deliveries received
    assert cmd.rej == {}
    assert all(np.isfinite(cmd.u)) and np.hypot(*cmd.u) <= triangle.limits.v_max * (1 + 1e-12)
    assert np.hypot(*cmd.u) > 0  # out of formation: it moves
    # the command carries the broadcast for tick 1: the second broadcast, the pose it leads to
    assert cmd.next is not None and cmd.next[0] == 2
    assert all(math.isfinite(x) for x in cmd.next[1:])
    assert cmd.next[1:3] != pose.q
    # the next tick counts its broadcasts on
    cmd2 = roundtrip(brain.on_rx(rx(brain, 1, q=cmd.next[1:3])), wire.CmdMsg, 1)
    assert (cmd2.k, cmd2.next[0]) == (1, 3)


@pytest.mark.parametrize("law", ["licm", "paper"])
def test_agent_command_is_the_control_law_for_what_it_received(law):
    # the leader (agent 3) with no deliveries: pure attraction toward the target (14, 14) along
    # the direction from its start (-6, -2.6), saturated to v_max (paper) or bounded to the
    # leader speed (licm: the goal term is bounded before anything else is added)
    triangle = resolve(shape="triangle", overrides=[f"control.law={law}"])
    brain = AgentBrain(triangle, 3)
    brain.on_state(state(brain, 0))
    cmd = roundtrip(brain.on_rx(rx(brain, 0)), wire.CmdMsg, 3)
    d = np.array([14.0, 14.0]) - np.array([-6.0, -2.6])
    speed = triangle.limits.v_max if law == "paper" else triangle.control.leader_speed
    np.testing.assert_allclose(cmd.u, speed * d / np.linalg.norm(d), rtol=1e-12)
    # and its next broadcast is one tick of motion at that speed
    np.testing.assert_allclose(cmd.next[1:3], np.array([-6.0, -2.6]) + triangle.limits.dt * np.array(cmd.u), rtol=1e-12)


def test_agent_uses_the_pose_and_obstacles_of_the_rx(triangle):
    # localisation and sensing now arrive with every rx: they replace what state(0) said
    brain = AgentBrain(triangle, 1)
    brain.on_state(state(brain, 0))
    brain.on_rx(rx(brain, 0, q=(1.0, 2.0), obs=[(0.0, 1.5), (4.0, 3.0)]))
    inp = brain.inputs()
    assert inp.q == (1.0, 2.0)
    assert inp.obstacles == [(0.0, 1.5), (4.0, 3.0)]
    brain.on_rx(rx(brain, 1, q=(1.5, 2.5)))  # nothing sensed any more
    inp = brain.inputs()
    assert inp.q == (1.5, 2.5)
    assert inp.obstacles == []


def brain_situations(triangle):
    """(brain, rx) pairs covering a saturated leader, an unsaturated leader near the target, a
    follower with neighbours and obstacles close by (repulsion, SRM) and a pose far from the origin."""
    v_max, target = triangle.limits.v_max, np.array(triangle.environment.target)
    out = []
    b = AgentBrain(triangle, 3)
    out.append((b, rx(b, 0)))
    b = AgentBrain(triangle, 3)
    out.append((b, rx(b, 4, q=tuple(target - [0.1 * v_max, -0.37 * v_max]))))
    b = AgentBrain(triangle, 1)
    out.append((b, rx(b, 7, q=(0.1 + 0.2, 1.1), obs=[(0.0, 1.5), (0.9, 1.6)],
                      poses=[(2, 7, 8, 0.7, 1.2), (3, 6, 7, -0.3, 0.4)])))
    b = AgentBrain(triangle, 2)
    out.append((b, rx(b, 3, q=(12345.678901, -98765.4321), poses=[(3, 3, 4, 12346.0, -98765.0)])))
    return out


def test_next_is_the_world_integration_of_q_and_u_bit_for_bit(triangle):
    lim = triangle.limits
    saturated = 0
    for brain, msg in brain_situations(triangle):
        cmd = roundtrip(brain.on_rx(msg), wire.CmdMsg, brain.id)
        # the agent's own view: one row
        alone = physics.step(np.array([msg.q]), np.array([cmd.u]), lim.dt, lim.v_max)[0]
        assert hexes(cmd.next[1:3]) == hexes(alone), (brain.id, msg.k)
        # the world's: every agent in one batch, with the moving mask, from the decoded command
        q = np.array([[3.0, -7.0], msg.q, [1e3, 1e-3]])
        u = np.array([[5.0, 5.0], cmd.u, [0.0, -1e-9]])
        world = physics.step(q, u, lim.dt, lim.v_max, np.array([True, True, False]))[1]
        assert hexes(cmd.next[1:3]) == hexes(world), (brain.id, msg.k)
        saturated += np.hypot(*cmd.u) >= lim.v_max * (1 - 1e-12)
    assert 0 < saturated < len(brain_situations(triangle))  # both regimes covered


def test_seq_counts_every_broadcast_and_nothing_else(triangle):
    brain = AgentBrain(triangle, 2)
    seqs = [brain.on_state(state(brain, 0))["seq"]]
    assert brain.on_state(state(brain, 0)) is None  # rejected: no broadcast, no seq
    for k in range(6):
        seqs.append(brain.on_rx(rx(brain, k))["next"][0])
        assert brain.on_rx(rx(brain, k)) is None  # a repeat: rejected, no seq
    assert seqs == [1, 2, 3, 4, 5, 6, 7]
    assert brain.rejects["old_tick"] == 7


def test_state_is_accepted_only_before_the_first_rx(triangle):
    brain = AgentBrain(triangle, 1)
    assert brain.on_state(state(brain, 0)) is not None
    assert brain.on_state(state(brain, 0)) is None  # not newer
    assert brain.rejects["old_tick"] == 1
    assert brain.on_rx(rx(brain, 0)) is not None
    for k in (0, 1, 5, 1000):  # once it has answered an rx, no state is taken, whatever its tick
        assert brain.on_state(state(brain, k, q=(9.0, 9.0))) is None
    assert brain.rejects["old_tick"] == 2 and brain.rejects["wrong_tick"] == 3  # the world sends state(0) only
    assert brain.answered == 0 and brain.seq == 2
    assert brain.q == tuple(brain.form.initial[0])  # the rejected states changed nothing
    # the same for a brain that never saw a state
    fresh = AgentBrain(triangle, 1)
    fresh.on_rx(rx(fresh, 3))
    assert fresh.on_state(state(fresh, 4)) is None
    assert fresh.on_state(state(fresh, 0)) is None
    assert fresh.rejects["wrong_tick"] == 1 and fresh.rejects["old_tick"] == 1


def test_rx_for_an_answered_tick_is_rejected(triangle):
    brain = AgentBrain(triangle, 1)
    brain.on_state(state(brain, 0))
    assert brain.on_rx(rx(brain, 5)) is not None
    assert brain.answered == 5
    for k in (5, 4, 0):
        assert brain.on_rx(rx(brain, k, q=(9.0, 9.0))) is None
    assert brain.rejects["old_tick"] == 3
    assert brain.answered == brain.tick == 5 and brain.seq == 2
    assert brain.q == tuple(brain.form.initial[0])  # the rejected rx changed nothing
    # a skipped tick is fine: it answers whatever is newer
    cmd = roundtrip(brain.on_rx(rx(brain, 7)), wire.CmdMsg, 1)
    assert (cmd.k, cmd.next[0]) == (7, 3)


def test_a_restarted_brain_takes_rx_at_any_tick_without_state(triangle):
    # a restarted process (fresh brain) joins a run in progress: the world only sends rx
    for k in (0, 1, 57, triangle.stop.k_max - 2):
        brain = AgentBrain(triangle, 2)
        cmd = roundtrip(brain.on_rx(rx(brain, k, poses=[(3, k, 9, -6.0, -2.6)])), wire.CmdMsg, 2)
        assert (cmd.k, cmd.next[0], cmd.refused) == (k, 1, [])  # its broadcasts count from 1 again
        assert brain.answered == brain.tick == k
        assert sum(brain.rejects.values()) == 0
        assert brain.on_rx(rx(brain, k + 1))["next"][0] == 2
        assert brain.on_state(state(brain, 0)) is None
    # but not at a tick the run never reaches: that one message would silence it for the rest of the run
    brain = AgentBrain(triangle, 2)
    for k in (triangle.stop.k_max, 1 << 40):
        assert brain.on_rx(rx(brain, k)) is None
    assert brain.rejects["wrong_tick"] == 2 and brain.answered == -1
    assert brain.on_rx(rx(brain, 3)) is not None


def test_agent_ignores_bad_deliveries(triangle):
    brain = AgentBrain(triangle, 1)
    assert brain.on_rx(rx(brain, 4)) is not None
    assert brain.on_rx(rx(brain, 4)) is None  # not newer
    assert brain.rejects["old_tick"] == 1
    # its own broadcast, a sender beyond N and a broadcast from the future are not used
    msg = rx(brain, 5, poses=[(1, 5, 1, 0.0, 0.0), (9, 5, 1, 0.0, 0.0), (2, 6, 1, 0.0, 0.0), (3, 5, 4, -6.0, -2.6)])
    cmd = roundtrip(brain.on_rx(msg), wire.CmdMsg, 1)
    assert cmd.refused == [0, 1, 2]  # rows of the rx, the last one received
    assert brain.rejects["bad_delivery"] == 3
    assert cmd.rej == dict(brain.rejects) and sum(cmd.rej.values()) == 4
    assert set(brain.table) == {2}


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
    assert not brain.inputs().is_leader
    brain.on_membership(3, False)
    assert brain.inputs().is_leader


def test_without_failover_the_configured_leader_stays(triangle):
    s = resolve(shape="triangle", overrides=["agents.failover=false"])
    brain = AgentBrain(s, 2)
    brain.on_membership(3, False)
    assert brain.leader() == 2
    brain.on_state(state(brain, 0))
    assert not brain.inputs().is_leader


def test_membership_of_itself_and_unknown_ids_is_ignored(triangle):
    brain = AgentBrain(triangle, 3)
    brain.on_membership(3, False)  # its own token: it is evidently alive
    brain.on_membership(0, False)
    brain.on_membership(99, False)
    assert brain.dead == set()
    assert brain.leader() == 2


def test_failover_matches_the_world_rule(triangle):
    # the world's WorldCore.leader and every agent's AgentBrain.leader must agree on who leads
    world = WorldCore(triangle)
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
    brain.on_rx(rx(brain, 0, poses=[(2, 0, 1, -2.5, -4.0), (3, 0, 1, -6.0, -2.6)]))
    assert set(brain.table) == {1, 2}
    brain.on_membership(2, False)
    assert set(brain.table) == {2}
    inp = brain.inputs()
    assert [r[:2] for r in inp.nbr] == [(-6.0, -2.6)]
    assert inp.agents == [(-6.0, -2.6)]


def test_stale_neighbours_are_not_used(triangle):
    stale_after = triangle.channel.stale_after
    brain = AgentBrain(triangle, 1)
    brain.on_state(state(brain, 0))
    brain.on_rx(rx(brain, 0, poses=[(2, 0, 1, -2.5, -4.0), (3, 0, 1, -6.0, -2.6)]))
    # from now on only agent 3 is heard from
    for k in range(1, stale_after + 2):
        brain.on_rx(rx(brain, k, poses=[(3, k, k + 1, -6.0, -2.6)]))
        inp = brain.inputs()
        if k <= stale_after:  # age k <= stale_after: still used
            assert [r[:2] for r in inp.nbr] == [(-2.5, -4.0), (-6.0, -2.6)]
        else:  # age stale_after + 1: dropped from consensus and collision avoidance
            assert [r[:2] for r in inp.nbr] == [(-6.0, -2.6)]
            assert inp.agents == [(-6.0, -2.6)]
            assert [r[2:] for r in inp.nbr] == [tuple(np.array([0.0, 0.0]) - np.array([-1.5, 1.5]))]
    assert len(inp.nbr) == 1 and len(inp.agents) == 1


def test_an_older_delivery_does_not_overwrite_a_newer_one(triangle):
    brain = AgentBrain(triangle, 1)
    brain.on_rx(rx(brain, 10, poses=[(2, 10, 11, 1.0, 1.0), (2, 8, 9, 5.0, 5.0)]))  # delayed copy after
    assert brain.table[1] == (10, 11, (1.0, 1.0))


def test_the_stale_limit_is_the_scenario_s():
    s = resolve(shape="triangle", overrides=["channel.stale_after=1"])
    brain = AgentBrain(s, 1)
    brain.on_state(state(brain, 0))
    brain.on_rx(rx(brain, 0, poses=[(2, 0, 1, -2.5, -4.0)]))
    brain.on_rx(rx(brain, 1))
    assert len(brain.inputs().nbr) == 1
    brain.on_rx(rx(brain, 2))
    assert len(brain.inputs().nbr) == 0


def test_velocity_estimates_come_from_the_received_broadcasts(triangle):
    # agent 1's neighbours are 2 and 3; agent 2 moves +0.1 in x per tick, agent 3 is heard once
    brain = AgentBrain(triangle, 1)
    brain.on_state(state(brain, 0))
    for k in range(3):
        brain.on_rx(rx(brain, k, poses=[(2, k, k + 1, -2.5 + 0.1 * k, -4.0)] + ([(3, 0, 1, -6.0, -2.6)] if k == 0 else [])))
    inp = brain.inputs()
    assert inp.velocities == [pytest.approx((0.1, 0.0))]  # over the window of 2 ticks: (0.2 - 0.0) / 2
    assert brain.history[1] == [(0, -2.5, -4.0), (1, -2.4, -4.0), (2, -2.5 + 0.2, -4.0)]
    # the paper's law keeps no history and estimates nothing
    paper = AgentBrain(resolve(shape="triangle", overrides=["control.law=paper"]), 1)
    for k in range(3):
        paper.on_rx(rx(paper, k, poses=[(2, k, k + 1, -2.5 + 0.1 * k, -4.0)]))
    assert paper.history == {} and paper.inputs().velocities == []


@pytest.mark.parametrize("mode", ["hold", "extrapolate"])
def test_a_neighbour_heard_through_a_delay_is_taken_as_heard_unless_told_to_extrapolate(mode):
    # broadcasts of ticks 0..2 arrive with a delay of 3 ticks: at tick 5 the newest is tick 2
    brain = AgentBrain(resolve(shape="triangle", overrides=[f"control.delayed_neighbours={mode}"]), 1)
    brain.on_state(state(brain, 0))
    for k in range(6):
        sent = k - 3
        brain.on_rx(rx(brain, k, poses=[(2, sent, sent + 1, -2.5 + 0.1 * sent, -4.0)] if sent >= 0 else []))
    inp = brain.inputs()
    if mode == "hold":  # as heard, and not copied: the step stays a convex combination of poses
        assert inp.nbr[0][:2] == pytest.approx((-2.5 + 0.1 * 2, -4.0)) and inp.velocities == []
    else:  # seen at tick 2, moved on 3 ticks at 0.1, and copied
        assert inp.nbr[0][:2] == pytest.approx((-2.5 + 0.1 * 5, -4.0)) and inp.velocities == [pytest.approx((0.1, 0.0))]


def test_a_pose_lost_on_an_undelayed_channel_is_placed_where_its_velocity_says_it_is_now(triangle):
    # ticks 0..2 arrive on time, then agent 2's broadcasts are lost: at tick 5 its newest is tick 2
    brain = AgentBrain(triangle, 1)
    brain.on_state(state(brain, 0))
    for k in range(6):
        brain.on_rx(rx(brain, k, poses=[(2, k, k + 1, -2.5 + 0.1 * k, -4.0)] if k <= 2 else []))
    inp = brain.inputs()
    assert inp.nbr[0][:2] == pytest.approx((-2.5 + 0.1 * 5, -4.0)) and len(inp.velocities) == 1


def test_the_leader_waits_only_for_neighbours_it_hears_now(triangle):
    brain = AgentBrain(triangle, 3)  # the leader; neighbours 1 and 2
    brain.on_state(state(brain, 0))
    brain.on_rx(rx(brain, 0, poses=[(1, 0, 1, -4.0, -1.5), (2, 0, 1, -2.5, -4.0)]))
    assert len(brain.inputs().nbr) == 2
    brain.on_rx(rx(brain, 1, poses=[(1, 1, 2, -4.0, -1.5)]))  # agent 2's pose of tick 1 is late
    inp = brain.inputs()
    assert [r[:2] for r in inp.nbr] == [(-4.0, -1.5)]
    assert inp.agents == [(-4.0, -1.5), (-2.5, -4.0)]  # still avoided: collision avoidance uses it
    # a follower keeps using a fresh but not current neighbour; the paper's leader too
    paper = AgentBrain(resolve(shape="triangle", overrides=["control.law=paper"]), 3)
    paper.on_rx(rx(paper, 0, poses=[(1, 0, 1, -4.0, -1.5), (2, 0, 1, -2.5, -4.0)]))
    paper.on_rx(rx(paper, 1, poses=[(1, 1, 2, -4.0, -1.5)]))
    assert len(paper.inputs().nbr) == 2


# ------------------------------------------------------------------------------------------
# the world's messages, built by the transport-free world core (world/core.py) and answered by
# real AgentBrains


class _Payload:
    def __init__(self, data: bytes) -> None:
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data


class _Sample:
    """A Zenoh sample for the shells' handlers (world/node.py ``Inbox``, agent/node.py ``AgentNode``)."""

    def __init__(self, key: str, data: bytes, kind=None, tagged: bool = True) -> None:
        self.key_expr = key
        self.payload = _Payload(data)
        self.kind = kind
        # the run key's tag, as a role of the run sends it (the shells under test hold UNIT_KEY)
        self.attachment = _Payload(UNIT_AUTH.tag(key, data)) if tagged else None


UNIT_KEY = bytes(range(32))
UNIT_AUTH = auth.Auth(UNIT_KEY)


@dataclass
class InProcessRun:
    world: WorldCore
    brains: list[AgentBrain]  # the current brain of each agent (a restart replaces one)
    statuses: list[wire.StatusMsg]
    telemetry: list[dict]
    reason: str
    trace: list[tuple[int, object, dict | None]]  # (agent id, decoded world message, reply), in order
    changes: list = field(default_factory=list)  # liveliness changes to apply before the next tick

    def q_at(self, k: int) -> np.ndarray:
        """The world's true poses at tick ``k`` as its telemetry reported them."""
        return np.frombuffer(self.telemetry[k]["q"], "<f8").reshape(-1, 2)

    def received(self, agent: int, cls=wire.RxMsg) -> list:
        return [(m, r) for a, m, r in self.trace if a == agent and isinstance(m, cls)]

    def set_alive(self, agent: int, up: bool) -> None:
        """A liveliness token appears or goes: the world sees it at the start of the next tick."""
        self.changes.append(self.world.set_alive(agent, up))


def run_world_in_process(scenario, on_telemetry=None, tamper=None, use_step: bool = False) -> InProcessRun:
    """Drive a :class:`WorldCore` tick by tick, as the world process does but without transport:
    its state(0) and rx messages are decoded with wire.decode and fed to one AgentBrain per agent,
    whose replies (pose(0), then cmd(k) with the next broadcast) are decoded as the world's inbox
    decodes them and handed back to the core.

    ``on_telemetry(world, run, {"k": k})`` runs between ticks k and k + 1 - every command of tick
    k is in, nothing of tick k + 1 is out; liveliness changes it makes (``run.set_alive``) are
    applied before tick k + 1 opens.  ``tamper(agent, reply)`` may replace a reply on its way to
    the world (the trace keeps the original).  ``use_step`` drives the core with
    :meth:`WorldCore.step` (no membership changes then)."""
    statuses: list[wire.StatusMsg] = []
    core = WorldCore(scenario, status=lambda kind, **f: statuses.append(wire.decode(wire.encode_status(kind, **f), wire.StatusMsg)))
    n = core.form.n
    run = InProcessRun(core, [AgentBrain(scenario, a) for a in range(1, n + 1)], statuses, [], "", [])
    core.apply_membership([core.set_alive(a, True) for a in range(1, n + 1)], -1)  # the start-up tokens

    def answer(i: int, cls, handler, decode, payload: bytes):
        a = i + 1
        msg = wire.decode(payload, cls, agent_from_key=a)  # raises on a bad world message
        reply = handler(run.brains[i], msg)
        run.trace.append((a, msg, reply))
        if reply is not None and tamper is not None:
            reply = tamper(a, reply)
        return None if reply is None else decode(wire.encode_raw(reply), a)

    poses = {}
    for i, payload in core.state_messages():
        pose = answer(i, wire.StateMsg, lambda b, m: b.on_state(m), lambda p, a: wire.decode(p, wire.PoseMsg, a), payload)
        if pose is not None:
            poses[i + 1] = pose
    core.first_poses(poses)
    core.running = True

    def commands(rx: list[tuple[int, bytes]]) -> dict:
        cmds = {}
        for i, payload in rx:
            c = answer(i, wire.RxMsg, lambda b, m: b.on_rx(m), wire.decode_cmd, payload)
            if c is not None:
                cmds[i + 1] = c
        return cmds

    def telemetry(payload: bytes | None) -> None:
        if payload is not None:
            run.telemetry.append(msgpack.unpackb(payload))

    if use_step:
        cmds: dict = {}
        while True:
            rx, tel = core.step(cmds)
            telemetry(tel)
            if not rx:
                break
            cmds = commands(rx)
        run.reason = core.end_reason
    else:
        while True:
            if on_telemetry is not None and core.tick >= 1:
                on_telemetry(core, run, {"k": core.tick - 1})
            changes, run.changes = run.changes, []
            core.apply_membership(changes, core.tick)
            opened = core.open_tick()
            if opened is None:
                run.reason = core.end_reason
                break
            rx: list[tuple[int, bytes]] = []
            core.send_rx(opened, lambda i, payload, out=rx: out.append((i, payload)))  # bound now: out is this tick's
            telemetry(core.take_telemetry())
            run.reason = core.close_tick(commands(rx))
            if run.reason:
                break
        telemetry(core.take_telemetry())
    telemetry(core.final_telemetry([]))
    return run


def expected_obs(scenario, q, bodies=()) -> list[tuple[float, float]]:
    """What an agent at ``q`` senses: the obstacles in range in index order, then the dead bodies in range."""
    points = [tuple(o) for o in scenario.environment.obstacles] + [tuple(b) for b in bodies]
    return [p for p in points if np.linalg.norm(np.array(p) - np.array(q)) <= scenario.limits.sensing_range]


@pytest.mark.parametrize("use_step", [False, True], ids=["phases", "step"])
def test_world_messages_validate_and_the_loop_matches_the_engine(use_step):
    s = resolve(shape="triangle", overrides=["stop.k_max=40"])
    run = run_world_in_process(s, use_step=use_step)
    world, brains, n = run.world, run.brains, 3
    assert run.reason == "k_max" and world.tick == 40
    assert run.statuses == []  # no membership change, no channel fault
    assert sum(world.rejects.values()) == 0, world.rejects
    assert world.late_cmds == 0
    assert all(sum(b.rejects.values()) == 0 for b in brains), [b.rejects for b in brains]
    assert all(b.tick == b.answered == 39 for b in brains)
    assert [t["k"] for t in run.telemetry] == list(range(41))  # one per tick and the final pose row
    assert all(t["late"] == [] for t in run.telemetry)
    assert all(not np.frombuffer(t["uplink_gaps"], "<i8").any() for t in run.telemetry)
    # the ideal channel in lockstep: the same trajectory and commands as the in-process engine, bit for bit
    eng = engine.Engine(s)
    for k in range(40):
        rec = eng.step()
        assert run.q_at(k).tobytes() == rec.q.tobytes(), k
        # the telemetry (and the trajectory) holds the command as applied: saturated as physics.step does it
        assert run.telemetry[k]["u"] == physics.saturate(np.asarray(rec.u), s.limits.v_max).astype("<f8").tobytes(), k
    assert world.q.tobytes() == eng.q.tobytes() == run.q_at(40).tobytes()
    # one round per tick: state(0) -> pose(0) once, then rx(k) -> cmd(k) for k = 0..39
    for a in range(1, n + 1):
        msgs = [m for b, m, _ in run.trace if b == a]
        assert [type(m).__name__ for m in msgs] == ["StateMsg"] + ["RxMsg"] * 40
        assert [m.k for m in msgs] == [0] + list(range(40))
        (st, pose), = run.received(a, wire.StateMsg)
        assert hexes(st.q) == hexes(world.form.initial[a - 1]) and st.obs == []
        assert (pose["kind"], pose["k"], pose["seq"], pose["q"]) == ("pose", 0, 1, list(st.q))
        for k, (m, cmd) in enumerate(run.received(a)):
            # rx(k) carries the true pose at k, cmd(k) the broadcast for k + 1: the true pose at k + 1
            assert hexes(m.q) == hexes(run.q_at(k)[a - 1]), (a, k)
            assert m.obs == expected_obs(s, m.q), (a, k)
            assert cmd["k"] == k and cmd["next"][0] == k + 2
            assert hexes(cmd["next"][1:3]) == hexes(run.q_at(k + 1)[a - 1]), (a, k)
            # what neighbours use at tick k is the sender's pose at tick k (paper eq. 11-16)
            assert [p[0] for p in m.poses] == sorted(p[0] for p in m.poses)
            for sender, tick, seq, x, y in m.poses:
                assert (tick, seq) == (k, k + 1), (a, k, sender)
                assert hexes((x, y)) == hexes(run.q_at(k)[sender - 1]), (a, k, sender)
            assert cmd["refused"] == []  # the command is the receipt of every delivery of rx(k)
    # every broadcast in range reached its receiver, and the receivers confirmed it
    for t in run.telemetry[:40]:
        in_range = np.frombuffer(t["in_range"], np.uint8).reshape(n, n)
        assert np.frombuffer(t["delivered"], np.uint8).reshape(n, n).tolist() == in_range.tolist()
        assert np.frombuffer(t["sent"], np.uint8).reshape(n, n).tolist() == in_range.tolist()
    assert any(np.frombuffer(t["in_range"], np.uint8).any() for t in run.telemetry[:40])


def test_world_rx_messages_carry_the_pose_and_sensed_obstacles():
    # obstacles near the starts: agent 1 (-4, -1.5) senses (-3, -1) (1.12 away) and (-2.5, -3.5)
    # (2.5 away); agent 2 (-2.5, -4) senses only (-2.5, -3.5); nobody senses (10, 10); sensing_range 3
    s = resolve(shape="triangle", overrides=["stop.k_max=5", "environment.obstacles=[[-3.0, -1.0], [10.0, 10.0], [-2.5, -3.5]]"])
    run = run_world_in_process(s)
    first = {a: run.received(a)[0][0] for a in (1, 2, 3)}
    assert all(m.k == 0 for m in first.values())
    assert first[1].obs == [(-3.0, -1.0), (-2.5, -3.5)]  # in obstacle-index order
    assert first[2].obs == [(-2.5, -3.5)]
    assert first[3].obs == [] and first[3].q == (-6.0, -2.6)
    for a in (1, 2, 3):
        got = run.received(a)
        assert [m.k for m, _ in got] == list(range(5))
        for m, _ in got:
            assert m.obs == expected_obs(s, m.q)
        # and the brain acts on what the last rx said
        assert run.brains[a - 1].inputs().obstacles == got[-1][0].obs
        assert run.brains[a - 1].inputs().q == got[-1][0].q


def test_world_and_agents_fail_over_together_when_the_leader_dies():
    # at the telemetry of tick 10 the leader's liveliness token goes away: from tick 11 on the
    # world reports agent_down (a valid StatusMsg), names agent 2 the leader, stops sending to
    # agent 3, drops its last broadcast and reports its body to the others as an obstacle
    s = resolve(shape="triangle", overrides=["stop.k_max=30"])

    def kill_leader_at_10(world, run, record):
        if record["k"] == 10:
            run.set_alive(3, False)
            for b in run.brains:
                b.on_membership(3, False)

    run = run_world_in_process(s, kill_leader_at_10)
    world, brains, telemetry = run.world, run.brains, run.telemetry
    assert run.reason == "k_max"
    downs = [m for m in run.statuses if m.kind == "agent_down"]
    assert len(downs) == 1 and downs[0].model_extra["agent"] == 3 and downs[0].model_extra["tick"] == 11
    assert [t["leader"] for t in telemetry[:11]] == [2] * 11
    assert all(t["leader"] == 1 for t in telemetry[11:])
    assert brains[0].leader() == brains[1].leader() == 1
    assert sum(world.rejects.values()) == 0 and world.late_cmds == 0
    # no rx to the dead agent after its death; its last command (tick 10) was applied
    assert [m.k for m, _ in run.received(3)] == list(range(11))
    assert brains[2].answered == 10
    last_cmd = run.received(3)[-1][1]
    body = tuple(world.q[2])
    assert hexes(body) == hexes(run.q_at(11)[2]) == hexes(last_cmd["next"][1:3])  # it stopped where it was going
    assert all(run.q_at(k)[2].tobytes() == run.q_at(11)[2].tobytes() for k in range(11, len(telemetry)))
    # its broadcast for tick 11 (carried by cmd(10)) is not relayed: a dead sender is silent
    for a in (1, 2):
        for m, _ in run.received(a):
            if m.k >= 11:
                assert 3 not in [p[0] for p in m.poses], (a, m.k)
                assert m.obs == expected_obs(s, m.q, bodies=[body]), (a, m.k)  # obstacles first, then the body
    assert any(3 in [p[0] for p in m.poses] for a in (1, 2) for m, _ in run.received(a)[:11])  # it was heard before
    sensed_by = [m for a in (1, 2) for m, _ in run.received(a)
                 if m.k >= 11 and np.linalg.norm(np.array(m.q) - body) <= s.limits.sensing_range]
    assert sensed_by  # the others pass within sensing range of the body
    assert all(m.obs[-1] == body for m in sensed_by)


def test_a_restarted_agent_rejoins_with_rx_only():
    # agent 1's process dies at the telemetry of tick 10 and a new one (a fresh AgentBrain, no
    # memory) is up at the telemetry of tick 14: the world sends it rx(15) and nothing else, the
    # fresh brain answers it, and its broadcasts, counted from 1 again, are relayed; the relay's
    # gap count starts over with the new process (one broadcast of the new process is lost)
    s = resolve(shape="triangle", overrides=["stop.k_max=30"])
    old: list[AgentBrain] = []

    def crash_and_restart(world, run, record):
        if record["k"] == 10:
            old.append(run.brains[0])
            run.set_alive(1, False)
            for b in run.brains[1:]:
                b.on_membership(1, False)
        elif record["k"] == 14:
            run.brains[0] = AgentBrain(s, 1)
            run.set_alive(1, True)
            for b in run.brains[1:]:
                b.on_membership(1, True)

    def lose_the_broadcast_for_18(agent, reply):
        if agent == 1 and reply["kind"] == "cmd" and reply["k"] == 17:
            return {key: value for key, value in reply.items() if key != "next"}  # a valid cmd without a broadcast
        return reply

    run = run_world_in_process(s, crash_and_restart, tamper=lose_the_broadcast_for_18)
    world, telemetry = run.world, run.telemetry
    assert run.reason == "k_max"
    events = [(m.kind, m.model_extra["agent"], m.model_extra["tick"]) for m in run.statuses if m.kind.startswith("agent_")]
    assert events == [("agent_down", 1, 11), ("agent_up", 1, 15)]
    assert sum(world.rejects.values()) == 0 and world.late_cmds == 0
    assert all(sum(b.rejects.values()) == 0 for b in run.brains + old)
    gaps = [np.frombuffer(t["uplink_gaps"], "<i8").tolist() for t in telemetry]
    assert gaps[19] == [1, 0, 0]  # seq 3 (made at 17 for 18) never reached the relay: 2, then 4
    assert all(g == [0, 0, 0] for k, g in enumerate(gaps) if k != 19)
    # what agent 1 was sent: state(0) and rx(0..10) (old process), then rx(15..29) (new process)
    got = [(type(m).__name__, m.k) for a, m, _ in run.trace if a == 1]
    assert got == [("StateMsg", 0)] + [("RxMsg", k) for k in range(11)] + [("RxMsg", k) for k in range(15, 30)]
    assert old[0].answered == 10 and run.brains[0].answered == 29
    new = run.received(1)[11:]
    assert [cmd["next"][0] for _, cmd in new] == list(range(1, 16))
    for m, cmd in new:
        assert hexes(m.q) == hexes(run.q_at(m.k)[0])
        assert hexes(cmd["next"][1:3]) == hexes(run.q_at(m.k + 1)[0])
    # frozen while dead, at the pose its last command led to
    assert all(run.q_at(k)[0].tobytes() == run.q_at(11)[0].tobytes() for k in range(11, 16))
    assert np.frombuffer(telemetry[12]["alive"], np.uint8).tolist() == [0, 1, 1]
    assert np.frombuffer(telemetry[15]["alive"], np.uint8).tolist() == [1, 1, 1]
    # the others hear the new process from tick 16 on, with its new sequence numbers
    heard = {m.k: [p for p in m.poses if p[0] == 1] for m, _ in run.received(2)}
    assert all(heard[k] == [] for k in range(11, 16))
    for k in range(16, 30):
        assert [(p[1], p[2]) for p in heard[k]] in ([], [(k, k - 15)])
        assert k != 18 or heard[k] == []
    assert any(heard[k] for k in range(16, 30) if k != 18)


# ------------------------------------------------------------------------------------------
# the agent process's set-up: Zenoh runtime, scheduling policy, the opt-in nice (tune_process)


def test_asked_tuning_defaults_and_overrides():
    from licm_swarm.agent.node import asked_tuning

    assert asked_tuning({}) == {"zenoh_runtime": "single worker", "sched": "batch"}
    opted_out = {"LICM_AGENT_ZENOH_RUNTIME": "zenoh", "LICM_AGENT_SCHED": "normal"}
    assert asked_tuning(opted_out) == {"zenoh_runtime": "zenoh", "sched": "normal"}
    assert asked_tuning({"ZENOH_RUNTIME": "(rx: (worker_threads: 3))"})["zenoh_runtime"] == "ZENOH_RUNTIME"  # the user's own wins
    assert asked_tuning({"LICM_AGENT_ZENOH_RUNTIME": "(app: (worker_threads: 2))"})["zenoh_runtime"] == "(app: (worker_threads: 2))"
    assert asked_tuning({"LICM_AGENT_SCHED": "fifo"})["sched"] == "normal"  # unknown: not applied


def test_tune_process_sets_the_runtime_and_the_policy_it_says(monkeypatch, caplog):
    from licm_swarm.agent import node as agent_node

    calls: list[int] = []
    monkeypatch.setattr(agent_node.os, "sched_setscheduler", lambda pid, policy, param: calls.append(policy))
    monkeypatch.delenv("ZENOH_RUNTIME", raising=False)
    applied = agent_node.tune_process({})
    assert applied == {"zenoh_runtime": "single worker", "sched": "batch", "nice": 0}
    assert agent_node.os.environ["ZENOH_RUNTIME"] == agent_node.SINGLE_WORKER_RUNTIME and calls == [agent_node.os.SCHED_BATCH]
    monkeypatch.delenv("ZENOH_RUNTIME")
    calls.clear()
    applied = agent_node.tune_process({"LICM_AGENT_ZENOH_RUNTIME": "zenoh", "LICM_AGENT_SCHED": "normal"})
    assert applied["sched"] == "normal" and calls == [] and "ZENOH_RUNTIME" not in agent_node.os.environ

    def refuse(pid: int, policy: int, param: object) -> None:
        raise PermissionError("not here")

    monkeypatch.setattr(agent_node.os, "sched_setscheduler", refuse)
    assert agent_node.tune_process({"LICM_AGENT_ZENOH_RUNTIME": "zenoh"})["sched"] == "normal"  # refused: said, not claimed
    assert "SCHED_BATCH not available" in caplog.text


def test_lower_priority_is_opt_in_and_ignores_bad_values(monkeypatch):
    from licm_swarm.agent import node as agent_node

    steps: list[int] = []
    monkeypatch.setattr(agent_node.os, "nice", lambda step: steps.append(step) or step)
    assert agent_node.lower_priority({}) == 0
    assert agent_node.lower_priority({"LICM_AGENT_NICE": " "}) == 0
    assert agent_node.lower_priority({"LICM_AGENT_NICE": "five"}) == 0
    assert steps == []
    assert agent_node.lower_priority({"LICM_AGENT_NICE": "5"}) == 5
    assert steps == [5]

    def refuse(step: int) -> int:
        raise PermissionError("not allowed")

    monkeypatch.setattr(agent_node.os, "nice", refuse)
    assert agent_node.lower_priority({"LICM_AGENT_NICE": "-5"}) == 0  # a negative step without the privilege
