"""Issue 11 at the level of the handlers: a message that passes the schema but not the run - an id
that is no agent of the run, a tick nobody asked about, a second answer, an odd liveliness token,
a sequence number that goes backwards - is counted by reason and changes nothing (world, agent and
supervisor; no Zenoh here, the e2e fuzz test does it over the network)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import zenoh

from licm_swarm import wire
from licm_swarm.agent.node import AgentNode
from licm_swarm.config import ConfigError, FaultConfig
from licm_swarm.scenarios import resolve
from licm_swarm.supervisor.monitor import Intake
from licm_swarm.world.channel import Broadcast, LinkConditions
from licm_swarm.world.node import World
from licm_swarm.zsession import Endpoints

from .test_agent_node import UNIT_KEY, _Sample

PUT, DELETE = zenoh.SampleKind.PUT, zenoh.SampleKind.DELETE
ODD_IDS = ["0", "5", "-1", "007", "x", "1e3", "", "99999999999", "1.0", "२"]  # square: N = 4


def cmd(agent: int, k: int, **fields) -> bytes:
    return wire.encode_raw({"v": 1, "kind": "cmd", "id": agent, "k": k, "u": [0.05, 0.0], **fields})


def square_world() -> World:
    w = World(resolve(shape="square"), "unit", Endpoints(), key=UNIT_KEY)
    w.alive[:] = True
    return w


def test_key_ids_are_bounded_by_the_run():
    k = wire.Keys("run1")
    for text in ODD_IDS:
        assert k.parse_agent_key(f"licm/run1/agent/{text}/cmd", 4) is None, text
        assert k.parse_alive_agent(f"licm/run1/alive/agent/{text}", 4) is None, text
    assert k.parse_agent_key("licm/run1/agent/4/cmd", 4) == (4, "cmd")
    assert k.parse_agent_key("licm/run1/agent/5/cmd") == (5, "cmd")  # without n: the schema's bound only
    assert k.parse_agent_key(f"licm/run1/agent/{wire.MAX_AGENTS + 1}/cmd") is None
    assert k.parse_agent_key("licm/run2/agent/1/cmd", 4) is None  # another run's prefix
    assert k.parse_alive_agent("licm/run2/alive/agent/1", 4) is None


def test_a_command_for_agent_n_plus_1_is_a_bad_key_and_never_reaches_an_array():
    # the reported crash: cmd on agent/5/cmd of a 4-agent run -> IndexError in _take_late_commands
    w = square_world()
    w.inbox.open("cmd", 3, {1, 2, 3, 4})
    for k in (0, 2, 3, 1 << 40):
        w.inbox.offer(_Sample(w.keys.cmd(5), cmd(5, k, next=[1, 0.0, 0.0, 0.0])))
    for text in ODD_IDS:
        w.inbox.offer(_Sample(f"{w.keys.prefix}/agent/{text}/cmd", cmd(1, 3)))
    w.inbox.offer(_Sample(f"{w.keys.prefix}/agent/1/other", cmd(1, 3)))
    assert w.inbox.rejects == {"bad_key": 4 + len(ODD_IDS) + 1}
    assert not w.inbox.round.got and not w.inbox.late_cmds and not w.inbox.late
    late_delivered, late_broadcasts = w.core.take_late_commands(w._late_commands())
    assert not late_delivered.any() and not late_broadcasts.any()


def test_answers_are_checked_against_the_rounds():
    w = square_world()
    keys = w.keys
    w.inbox.open("cmd", 7, {1, 2, 3})  # agent 4 is dead: it got no rx(7)
    def offer(a: int, k: int, **f: object) -> None:
        w.inbox.offer(_Sample(keys.cmd(a), cmd(a, k, **f)))

    offer(1, 7)
    offer(1, 7)  # a second answer
    offer(4, 7)  # not asked
    offer(2, 8)  # the future
    offer(2, 6)  # a tick no round was kept for
    w.inbox.offer(_Sample(keys.pose(2), wire.encode_raw({"v": 1, "kind": "pose", "id": 2, "k": 7, "seq": 1, "q": [0, 0], "t": 0})))
    assert w.inbox.rejects == {"duplicate": 1, "not_expected": 1, "wrong_tick": 3}
    assert sorted(w.inbox.wait(0.0)) == [1]
    # closed: the missing ones may answer late, once; the others cannot
    offer(2, 7, next=[5, 0.0, 0.0, 0.0])
    offer(2, 7, next=[5, 0.0, 0.0, 0.0])
    offer(1, 7)
    offer(4, 7)
    assert [(m.id, m.k) for m in w.inbox.late_cmds] == [(2, 7)] and w.inbox.late == {2: 1}
    assert w.inbox.rejects == {"duplicate": 3, "not_expected": 2, "wrong_tick": 3}
    w.inbox.open("cmd", 8, {1, 2, 3})
    offer(3, 7)  # still missing at 7: late
    assert w.inbox.late == {2: 1, 3: 1}
    # rounds older than KEEP_ROUNDS are forgotten: an answer for them is a wrong tick
    for k in range(9, 10 + w.inbox.KEEP_ROUNDS):
        w.inbox.open("cmd", k, set())
    offer(1, 8)
    assert w.inbox.rejects["wrong_tick"] == 4


def test_odd_liveliness_tokens_are_counted_and_change_no_membership():
    w = World(resolve(shape="square"), "unit", Endpoints(), key=UNIT_KEY)
    for text in ODD_IDS:
        for kind in (PUT, DELETE):
            w._on_alive(_Sample(f"{w.keys.prefix}/alive/agent/{text}", b"", kind))
    assert w.inbox.rejects == {"bad_key": len(ODD_IDS)} and not w.alive.any() and not w.membership
    w._on_alive(_Sample(w.keys.alive_agent(4), b"", PUT))
    assert w.alive.tolist() == [False, False, False, True]


def test_the_world_ignores_a_sequence_that_goes_backwards_or_jumps_too_far():
    w = square_world()
    def b(s: int, tick: int, seq: int) -> Broadcast:
        return Broadcast(s, tick, seq, (0.0, 0.0))

    gaps, kept = w.core.sequence_gaps([b(0, 0, 1), b(1, 0, 1)])
    assert len(kept) == 2 and not gaps.any()
    gaps, kept = w.core.sequence_gaps([b(0, 1, 3), b(1, 1, 1)])  # 0: one lost; 1: replayed
    assert [x.sender for x in kept] == [0] and gaps.tolist() == [1, 0, 0, 0]
    gaps, kept = w.core.sequence_gaps([b(1, 2, 1 << 62), b(2, 2, 0)])  # far too far; seq 0 is never sent
    assert kept == [] and w.inbox.rejects["bad_seq"] == 3
    gaps, kept = w.core.sequence_gaps([b(1, 3, 2)])  # the real stream goes on
    assert len(kept) == 1 and gaps[1] == 0


def test_the_agent_counts_odd_tokens_and_ignores_ticks_past_the_run(tmp_path):
    node = AgentNode(resolve(shape="square"), 2, "unit", Endpoints(), key=UNIT_KEY)
    for text in ODD_IDS:
        node._on_agent_alive(_Sample(f"{node.keys.prefix}/alive/agent/{text}", b"", PUT))
    node._on_agent_alive(_Sample(node.keys.alive_agent(3), b"", DELETE))
    assert node.brain.rejects == {"bad_key": len(ODD_IDS)} and node.brain.dead == {2}
    k_max = node.brain.k_max
    def rx(k: int) -> bytes:
        return wire.encode_raw({"v": 1, "kind": "rx", "id": 2, "k": k, "q": [0.0, 0.0]})

    node.pub_cmd = node.pub_pose = type("Pub", (), {"put": lambda self, data: sent.append(data)})()
    sent: list[bytes] = []
    for k in (k_max, 1 << 40):
        node._on_sample(_Sample(node.rx_key, rx(k)))
    node._on_sample(_Sample(node.keys.state(2), wire.encode_raw({"v": 1, "kind": "state", "id": 2, "k": 3, "q": [0.0, 0.0]})))
    assert not sent and node.brain.rejects["wrong_tick"] == 3
    node._on_sample(_Sample(node.rx_key, rx(0)))
    reply = wire.decode_cmd(sent[-1], 2)
    assert reply.k == 0 and reply.rej == {"bad_key": len(ODD_IDS), "wrong_tick": 3}
    node._on_ctl(_Sample(node.keys.ctl, wire.encode_raw({"v": 1, "kind": "ctl", "cmd": "halt"})))
    assert node.brain.rejects["schema"] == 1 and not node.stop.is_set()


def telemetry(w: World, tick: int) -> bytes:
    n = w.form.n
    z = np.zeros(n)
    return w.core.telemetry(tick, n - 1, w.core.q, np.zeros((n, 2)), z, np.ones(n, bool), np.zeros(n, bool), np.zeros(n, bool), None,
                             np.zeros((n, n), np.uint8), np.full((n, n), -1, np.int32), [], 0.0, np.zeros(n, np.int64))


def test_the_supervisor_takes_telemetry_in_order_and_resyncs_only_on_a_run_of_ticks():
    w = square_world()
    intake = Intake(w.keys, 4, k_max=100)
    assert intake.telemetry(telemetry(w, 0)) is not None
    assert intake.telemetry(telemetry(w, 0)) is None and intake.rejects == {"old_tick": 1}
    assert intake.telemetry(telemetry(w, 101)) is None  # past k_max
    assert intake.telemetry(telemetry(w, 60)) is None  # far ahead: forged, or a lost stretch
    assert intake.telemetry(telemetry(w, 1)) is not None
    assert intake.rejects == {"old_tick": 1, "wrong_tick": 2}
    ticks = [intake.telemetry(telemetry(w, k)) is not None for k in range(40, 40 + Intake.RESYNC)]
    assert ticks == [False] * (Intake.RESYNC - 1) + [True] and intake.last_tick == 40 + Intake.RESYNC - 1
    bad = wire.encode_raw({**wire.unpack(telemetry(w, 50)), "late": [5]})
    assert intake.telemetry(bad) is None and intake.rejects["schema"] == 1


def test_a_telemetry_message_is_taken_tick_by_tick_and_refused_whole_only_when_it_is_no_message():
    w = square_world()
    intake = Intake(w.keys, 4, k_max=100)
    taken = intake.telemetry_message(wire.telemetry_message([telemetry(w, k) for k in range(3)]))
    assert [t.record.tick for t in taken] == [0, 1, 2] and not intake.rejects
    # within a message each tick is checked on its own: an old one and a malformed one are refused, the next taken
    bad = wire.encode_raw({**wire.unpack(telemetry(w, 3)), "late": [5]})
    taken = intake.telemetry_message(wire.telemetry_message([telemetry(w, 2), bad, telemetry(w, 3)]))
    assert [t.record.tick for t in taken] == [3] and intake.rejects == {"old_tick": 1, "schema": 1}
    # no message at all: a bare map, an empty array, too many ticks, garbage - one reject each
    for payload in (telemetry(w, 4), wire.encode_raw([]), wire.encode_raw([{}] * (wire.TELEMETRY_BATCH_MAX + 1)), b"\xc1"):
        assert intake.telemetry_message(payload) == []
    assert intake.rejects == {"old_tick": 1, "schema": 3, "oversized": 1, "undecodable": 1} and intake.last_tick == 3


def test_the_world_batches_telemetry_but_never_past_its_limits_nor_around_a_process_fault(monkeypatch):
    from licm_swarm.world import node as world_node
    from licm_swarm.world.node import TelemetryBatch, urgent_ticks

    now = [100.0]
    monkeypatch.setattr(world_node.time, "monotonic", lambda: now[0])
    sent: list[list[int]] = []
    batch = TelemetryBatch(lambda payload: sent.append([m["k"] for m in wire.unpack(payload)]), urgent={50}, max_ticks=4,
                           max_wait_s=0.02)
    batch.add(0, wire.encode_raw({"k": 0}))  # the first tick goes out at once
    for k in range(1, 9):
        batch.add(k, wire.encode_raw({"k": k}))
    assert sent == [[0], [1, 2, 3, 4], [5, 6, 7, 8]]  # max_ticks
    batch.add(9, wire.encode_raw({"k": 9}))
    now[0] += 0.05
    batch.add(10, wire.encode_raw({"k": 10}))  # 50 ms since the last message: both go
    batch.add(49, wire.encode_raw({"k": 49}))
    batch.add(50, wire.encode_raw({"k": 50}))  # urgent: at once, with what waited
    batch.add(51, wire.encode_raw({"k": 51}))
    batch.flush()
    batch.flush()  # nothing waits: nothing is sent
    assert sent[3:] == [[9, 10], [49, 50], [51]]
    # the world's own batch: 20 ms under lockstep, at most half a period under the realtime clock
    assert square_world().telemetry.max_wait_s == 0.02
    def realtime(hz: int) -> World:
        return World(resolve(shape="square", overrides=["clock.mode=realtime", f"clock.rate_hz={hz}"]), "unit", Endpoints(), key=UNIT_KEY)

    assert realtime(50).telemetry.max_wait_s == 0.01 and realtime(10).telemetry.max_wait_s == 0.02
    faults = [FaultConfig(kind="crash", target=2, start=100, restart_after=30), FaultConfig(kind="freeze", target=1, start=10, end=20),
              FaultConfig(kind="loss", p=0.5, start=300, end=400)]
    ticks = urgent_ticks(faults)
    assert {100, 101, 130, 131, 10, 11, 20, 21} <= ticks and not ticks & set(range(300, 400)) and 200 not in ticks


def status(kind: str, **fields) -> bytes:
    return wire.encode_raw({"v": 1, "kind": kind, **fields})


def test_the_supervisor_checks_statuses_against_the_run():
    faults = [FaultConfig(kind="loss", p=0.1, start=20, end=40), FaultConfig(kind="crash", target=2, start=5)]
    w = square_world()
    intake = Intake(w.keys, 4, k_max=100, faults=faults)
    assert intake.status(status("error", reason="x")) is not None  # before the first tick: the world's start-up error
    for k in range(3):
        intake.telemetry(telemetry(w, k))
    refused = [status("done", ticks=101), status("done", ticks=1), status("error", reason="forged"),
               status("agent_down", agent=5, tick=2), status("agent_up", agent="1", tick=2), status("agent_up", agent=1, tick=1000),
               status("fault_start", index=1, tick=5), status("fault_start", index=7, tick=20), status("fault_start", index=0, tick=21),
               status("fault_end", index=0, tick=20), status("done", ticks=-1)]
    assert all(intake.status(p) is None for p in refused)
    assert intake.rejects == {"wrong_tick": 5, "old_tick": 1, "bad_id": 4, "schema": 1}
    start = intake.status(status("fault_start", index=0, tick=20, wall=1.0))
    assert start is not None and intake.status(status("fault_start", index=0, tick=20)) is None
    assert intake.rejects["duplicate"] == 1
    assert intake.fault_fields(start) == {"index": 0, "fault": "loss", "p": 0.1, "start": 20, "end": 40, "links": "all"}
    assert intake.status(status("done", ticks=2)) is not None and intake.status(status("agent_up", agent=4, tick=2)) is not None


def test_the_supervisor_counts_tokens_of_no_agent():
    keys = wire.Keys("unit")
    intake = Intake(keys, 4, k_max=100)
    assert intake.token(keys.alive_agent(3), True) == 3 and intake.token(keys.alive_world, False) is None
    for text in ODD_IDS:
        assert intake.token(f"{keys.prefix}/alive/agent/{text}", True) is None
        assert intake.token(f"{keys.prefix}/alive/agent/{text}", False) is None
    assert intake.token(f"{keys.prefix}/alive/other", True) is None
    assert intake.rejects == {"bad_key": len(ODD_IDS) + 1}


def test_channel_faults_start_and_end_at_their_ticks():
    faults = [FaultConfig(kind="delay", ticks=2, start=30, end=50), FaultConfig(kind="crash", target="1", start=3),
              FaultConfig(kind="partition", agents=[1], start=0), FaultConfig(kind="loss", p=0.5, links=[(1, 2)], start=5, end=6)]
    c = LinkConditions(3, 0.0, 0, 0, faults, 0)
    events = [(t, e) for t in range(100) for e in c.changes(t)]
    assert events == [(0, ("fault_start", 2)), (5, ("fault_start", 3)), (6, ("fault_end", 3)), (30, ("fault_start", 0)),
                      (50, ("fault_end", 0))]
    assert c.describe(2)["links"] == [[1, 2], [1, 3], [2, 1], [3, 1]] and c.describe(3)["links"] == [[1, 2]]
    assert c.describe(1) is None and c.describe(0)["ticks"] == 2


def test_a_fault_target_may_be_an_integer_in_toml(tmp_path):
    base = (Path(__file__).parents[2] / "configs" / "square.toml").read_text()
    text = tmp_path / "f.toml"
    text.write_text(base + '\n[[faults]]\nkind = "crash"\ntarget = 2\nstart = 10\n'
                    '\n[[faults]]\nkind = "freeze"\ntarget = "leader"\nstart = 5\nend = 9\n')
    assert [f.target for f in resolve(config=text).faults][-2:] == ["2", "leader"]
    bad = tmp_path / "bad.toml"
    for target in ("9", "true", "-1", "2.0"):
        bad.write_text(base + f'\n[[faults]]\nkind = "crash"\ntarget = {target}\nstart = 10\n')
        with pytest.raises(ConfigError):
            resolve(config=bad)


def test_messages_without_the_run_key_s_tag_are_counted_and_change_nothing():
    """Untagged, wrongly tagged, or tagged for another key: every handler drops them as
    ``unauthenticated`` before decoding; ``ctl stop`` and ``ctl down`` included."""
    w = World(resolve(shape="square"), "unit", Endpoints(), key=UNIT_KEY)
    w.inbox.open("cmd", 3, {1, 2, 3, 4})
    good = wire.encode_cmd(1, 3, (0.1, 0.1), False, False, [], {}, (1, 0.0, 0.0, 0.0))
    w.inbox.offer(_Sample(w.keys.cmd(1), good, tagged=False))
    moved = _Sample(w.keys.cmd(2), good)  # agent 1's tagged command replayed on agent 2's key
    moved.key_expr = w.keys.cmd(2)
    moved.attachment = _Sample(w.keys.cmd(1), good).attachment
    w.inbox.offer(moved)
    stop = wire.encode_ctl("stop", "forged")
    w._on_ctl(_Sample(w.keys.ctl, stop, tagged=False))
    w._on_ctl(_Sample(w.keys.ctl, wire.encode_ctl("down", agent=4), tagged=False))
    assert w.inbox.rejects == {"unauthenticated": 4} and not w.inbox.round.got and not w.stop_requested.is_set()
    w.inbox.offer(_Sample(w.keys.cmd(1), good))  # the real one is still taken
    assert set(w.inbox.round.got) == {1}
    w._on_alive(_Sample(w.keys.alive_agent(4), b"", PUT))
    w._on_ctl(_Sample(w.keys.ctl, wire.encode_ctl("down", agent=4, seq=1)))  # the supervisor's word: the process exited
    assert w.alive.tolist() == [False, False, False, False] and 4 in w.inbox.dead
    w._on_alive(_Sample(w.keys.alive_agent(4), b"", PUT))  # a token cannot bring it back
    assert not w.alive[3]
    w._on_ctl(_Sample(w.keys.ctl, wire.encode_ctl("up", agent=4, seq=2)))  # restarted: its token counts again
    assert w.alive[3]
    w._on_ctl(_Sample(w.keys.ctl, wire.encode_ctl("down", agent=4, seq=1)))  # the first one replayed: old
    assert w.alive[3] and w.inbox.rejects["old_tick"] == 1
    node = AgentNode(resolve(shape="square"), 2, "unit", Endpoints(), key=UNIT_KEY)
    node.pub_cmd = node.pub_pose = type("Pub", (), {"put": lambda self, data: sent.append(data)})()
    sent: list[bytes] = []
    rx = wire.encode_raw({"v": 1, "kind": "rx", "id": 2, "k": 0, "q": [3.0, 0.0]})
    node._on_sample(_Sample(node.rx_key, rx, tagged=False))
    node._on_ctl(_Sample(node.keys.ctl, stop, tagged=False))
    assert not sent and not node.stop.is_set() and node.brain.rejects == {"unauthenticated": 2}
    node._on_sample(_Sample(node.rx_key, rx))
    assert len(sent) == 1
    # the supervisor's ctl down holds for an agent whose token this agent never saw come up (it was
    # up before this agent's subscriber), and a token then does not bring it back
    node._on_ctl(_Sample(node.keys.ctl, wire.encode_ctl("down", agent=4, seq=1)))
    assert 3 in node.brain.dead
    node._on_agent_alive(_Sample(node.keys.alive_agent(4), b"", PUT))
    assert 3 in node.brain.dead
