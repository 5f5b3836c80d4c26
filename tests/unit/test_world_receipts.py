"""The world's loss accounting from the commands: a command of tick k is the receipt of rx(k),
less the rows the agent refused (world/core.py ``WorldCore.confirmations``,
``WorldCore.take_late_commands``), and the inbox that keeps a late answer (world/node.py)."""

from __future__ import annotations

import numpy as np

from licm_swarm import wire
from licm_swarm.scenarios import resolve
from licm_swarm.world.core import WorldCore, relayed
from licm_swarm.world.node import Inbox

from .test_agent_node import _Sample


def cmd(agent: int, k: int, refused=(), next_=(1, 0.0, 0.0, 0.0)) -> wire.CmdView:
    return wire.decode_cmd(wire.encode_cmd(agent, k, (0.0, 0.0), False, False, list(refused), {}, next_), agent)


def world() -> WorldCore:
    w = WorldCore(resolve(shape="triangle"))
    w.alive[:] = True
    return w


def given_at_10() -> dict[int, tuple]:
    # receiver 0 got 1's broadcast of tick 10 and two of 2's (ticks 7 and 9: a delayed channel);
    # receiver 1 got 0's of tick 10; receiver 2 got nothing - as WorldCore.rx_messages returns it
    w = world()
    sent: dict[int, bytes] = {}
    due = {0: [relayed(1, 10, 11, (0.0, 0.0)), relayed(2, 7, 8, (1.0, 1.0)), relayed(2, 9, 10, (1.0, 1.5))],
           1: [relayed(0, 10, 11, (2.0, 2.0))]}
    given = w.rx_messages(10, w.alive, np.array([], dtype=np.int64), due, sent.__setitem__)
    assert given == {0: ((1, 10), (2, 7), (2, 9)), 1: ((0, 10),), 2: ()}
    rows = [wire.decode_rx(sent[i], i + 1).poses for i in range(3)]
    assert [[(r[0] - 1, r[1]) for r in p] for p in rows] == [list(given[i]) for i in range(3)]  # the same rows, in order
    return given


def test_every_delivery_of_an_answered_rx_is_confirmed_with_the_age_of_the_newest():
    w = world()
    delivered, age = w.confirmations(10, {1: cmd(1, 10), 2: cmd(2, 10), 3: cmd(3, 10)}, w.alive, given_at_10())
    expected = np.zeros((3, 3), np.uint8)
    expected[1, 0], expected[2, 0], expected[0, 1] = 1, 2, 1  # [sender, receiver]
    assert delivered.tolist() == expected.tolist()
    assert (age[1, 0], age[2, 0], age[0, 1]) == (0, 1, 0)  # 2 -> 0: the newest of the two is 1 tick old
    assert (age[delivered == 0] == -1).all()


def test_refused_rows_and_unanswered_receivers_are_not_confirmed():
    w = world()
    # agent 1 refused row 1 (2's broadcast of tick 7); agent 2 did not answer
    delivered, age = w.confirmations(10, {1: cmd(1, 10, refused=[1])}, w.alive, given_at_10())
    assert delivered[:, 0].tolist() == [0, 1, 1] and age[2, 0] == 1
    assert delivered[:, 1].tolist() == [0, 0, 0] and (age[:, 1] == -1).all()
    # a row number beyond the rx and a repeated one change nothing
    again, _ = w.confirmations(10, {1: cmd(1, 10, refused=[1, 1, 99])}, w.alive, given_at_10())
    assert again.tolist() == delivered.tolist()
    # a dead receiver's command is not taken
    w.alive[0] = False
    none, _ = w.confirmations(10, {1: cmd(1, 10)}, w.alive, given_at_10())
    assert not none.any()


def test_a_late_command_confirms_its_rx_as_delivered_late():
    w = world()
    w.history = {10: given_at_10()}
    late_delivered, late_broadcasts = w.take_late_commands([cmd(1, 10, refused=[0]), cmd(2, 10, next_=(3, 0.0, 0.0, 0.0))])
    assert late_delivered[:, 0].tolist() == [0, 0, 2] and late_delivered[:, 1].tolist() == [1, 0, 0]
    assert late_broadcasts.tolist() == [1, 1, 0]
    # a late command for a tick the history no longer holds confirms nothing, but its broadcast came
    late_delivered, late_broadcasts = w.take_late_commands([cmd(3, 2)])
    assert not late_delivered.any() and late_broadcasts.tolist() == [0, 0, 1]


def test_an_answer_after_the_wait_is_late_not_lost():
    # the deadline passed with agent 3 missing; its command then comes before the next round
    # opens: it must be kept as late (its receipt and its broadcast are accounted), not dropped
    # into the closed round
    keys = wire.Keys("unit")
    inbox = Inbox(keys, 3)
    inbox.open("cmd", 5, {1, 2, 3})
    for a in (1, 2):
        inbox.offer(_Sample(keys.cmd(a), wire.encode_raw({"v": 1, "kind": "cmd", "id": a, "k": 5, "u": [0.0, 0.0]})))
    got = inbox.wait(0.0)  # deadline already over
    assert sorted(got) == [1, 2]
    inbox.offer(_Sample(keys.cmd(3), wire.encode_raw({"v": 1, "kind": "cmd", "id": 3, "k": 5, "u": [0.0, 0.0],
                                                         "next": [6, 0.0, 0.0, 0.0]})))
    assert [(m.id, m.k) for m in inbox.late_cmds] == [(3, 5)]
    assert inbox.late[3] == 1 and 3 not in inbox.round.got
    # a second answer for a tick that was answered in time is a duplicate: neither late nor accounted
    # again (and so is a second late one)
    inbox.offer(_Sample(keys.cmd(1), wire.encode_raw({"v": 1, "kind": "cmd", "id": 1, "k": 5, "u": [0.0, 0.0]})))
    inbox.offer(_Sample(keys.cmd(3), wire.encode_raw({"v": 1, "kind": "cmd", "id": 3, "k": 5, "u": [0.0, 0.0]})))
    assert inbox.late[1] == 0 and inbox.late[3] == 1 and len(inbox.late_cmds) == 1
    assert inbox.rejects["duplicate"] == 2
    # the next round takes answers again
    inbox.open("cmd", 6, {1, 2, 3})
    inbox.offer(_Sample(keys.cmd(3), wire.encode_raw({"v": 1, "kind": "cmd", "id": 3, "k": 6, "u": [0.0, 0.0]})))
    assert 3 in inbox.round.got
