"""Wire format and key space (licm_swarm/wire.py): round trips of every message, and every way
``decode`` must refuse a payload (with the reason the nodes count it under)."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from licm_swarm import wire
from licm_swarm.wire import CmdMsg, CtlMsg, PoseMsg, Reject, RxMsg, StateMsg, StatusMsg

NAN, INF = math.nan, math.inf


def pack(data) -> bytes:
    return msgpack.packb(data, use_bin_type=True)


def reject_reason(payload: bytes, expected, agent_from_key=None) -> str:
    with pytest.raises(Reject) as exc:
        wire.decode(payload, expected, agent_from_key)
    return exc.value.reason


# ------------------------------------------------------------------------------------------
# round trips

MESSAGES = [
    StateMsg(id=1, k=0, q=(-4.0, -1.5)),
    StateMsg(id=3, k=123, q=(0.25, 1e-300), obs=[(0.0, 1.5), (4.0, 3.0)]),
    RxMsg(id=2, k=7, q=(-2.5, -4.0)),
    RxMsg(id=2, k=7, q=(0.25, 1e-300), obs=[(0.0, 1.5), (4.0, 3.0)], poses=[(1, 7, 8, -4.0, -1.5), (3, 5, 6, 0.1, -0.2)]),
    PoseMsg(id=1, k=9, seq=10, q=(1.0, 2.0), t=1712345678.123456),
    CmdMsg(id=3, k=9, u=(0.07, -0.07)),
    CmdMsg(id=3, k=9, u=(0.0, 0.1), srm=True, trig=True, refused=[0, 2], rej={"old_tick": 3, "bad_delivery": 1}),
    CmdMsg(id=3, k=9, u=(0.0, 0.1), next=(11, -5.9, -2.5, 1712345678.123456)),
    CmdMsg(id=1, k=0, u=(0.0, 0.0), next=(0, 0.0, -0.0, 0.0)),
    CtlMsg(cmd="start"),
    CtlMsg(cmd="stop", reason="interrupted by the user"),
    StatusMsg(v=1, kind="running"),
    StatusMsg(v=1, kind="done", reason="arrived", ticks=412, wall_s=3.5, world_rejects={"schema": 2},
              in_flight=np.zeros((3, 3), "<i8").tobytes(), late_answers={"2": 1}),
    StatusMsg(v=1, kind="agent_down", agent=2, tick=40, wall=1.0),
]


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: f"{type(m).__name__}-{getattr(m, 'kind', '')}")
def test_encode_decode_round_trip(msg):
    payload = wire.encode(msg)
    assert isinstance(payload, bytes) and len(payload) < wire.MAX_PAYLOAD
    back = wire.decode(payload, type(msg))
    assert back == msg
    assert type(back) is type(msg)
    assert back.model_dump() == msg.model_dump()


def test_round_trip_keeps_float_bits():
    q = (0.1 + 0.2, -1.0 / 3.0)
    back = wire.decode(wire.encode(PoseMsg(id=1, k=0, seq=1, q=q, t=0.0)), PoseMsg)
    assert back.q[0].hex() == q[0].hex() and back.q[1].hex() == q[1].hex()


def test_round_trip_keeps_float_bits_of_the_new_fields():
    # rx carries the agent's true pose and cmd its broadcast for the next tick: both must arrive
    # bit for bit (the emulator reproduces the engine's trajectory exactly)
    q = (0.1 + 0.2, -1.0 / 3.0)
    nxt = (7, math.nextafter(1.0, 2.0), -2.0 / 3.0, 1712345678.123456)
    rx = wire.decode(wire.encode(RxMsg(id=1, k=0, q=q, obs=[q])), RxMsg)
    cmd = wire.decode(wire.encode(CmdMsg(id=1, k=0, u=(0.0, 0.0), next=nxt)), CmdMsg)
    assert [x.hex() for x in rx.q] == [x.hex() for x in q]
    assert [x.hex() for x in rx.obs[0]] == [x.hex() for x in q]
    assert cmd.next[0] == 7 and type(cmd.next[0]) is int
    assert [x.hex() for x in cmd.next[1:]] == [x.hex() for x in nxt[1:]]


def test_cmd_next_is_optional():
    # absent (or nil) ``next``: a command without a broadcast, decoded as None
    data = dict(GOOD[CmdMsg])
    data.pop("next")
    assert wire.decode(pack(data), CmdMsg).next is None
    assert wire.decode(pack({**data, "next": None}), CmdMsg).next is None
    assert CmdMsg(id=1, k=0, u=(0.0, 0.0)).next is None
    # a list on the wire becomes the tuple (seq, x, y, t)
    assert wire.decode(pack(GOOD[CmdMsg]), CmdMsg).next == (4, 0.5, -0.25, 1.5)


def test_rx_requires_the_agent_s_pose():
    # the tick's only world -> agent message carries the agent's localisation: without it the
    # agent cannot act, so it is a schema reject rather than a default
    data = dict(GOOD[RxMsg])
    data.pop("q")
    assert reject_reason(pack(data), RxMsg) == "schema"
    with pytest.raises(ValueError):
        RxMsg(id=1, k=0)
    data = dict(GOOD[RxMsg])
    data.pop("obs")
    assert wire.decode(pack(data), RxMsg).obs == []  # nothing sensed


def test_message_types_table():
    for kind, cls in wire.MESSAGE_TYPES.items():
        if cls is not StatusMsg:
            assert cls.model_fields["kind"].default == kind
    assert set(wire.MESSAGE_TYPES) == {"state", "rx", "pose", "cmd", "ctl", "status"}


def test_decode_with_matching_key_id():
    msg = StateMsg(id=2, k=1, q=(0.0, 0.0))
    assert wire.decode(wire.encode(msg), StateMsg, agent_from_key=2) == msg


# ------------------------------------------------------------------------------------------
# rejects: undecodable, oversized


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"\xc1",  # the one byte msgpack never uses
        b"\x92\x01",  # array of 2 with one element: truncated
        b"\x81\x01\x02",  # a map with an integer key
        b"\x01\x02",  # two objects: extra data
        b"\xdb\xff\xff\xff\xff",  # str32 claiming 4 GiB
    ],
)
def test_undecodable_bytes(payload):
    assert reject_reason(payload, StateMsg) == "undecodable"


def test_random_bytes_are_always_rejected_never_raise_anything_else():
    rng = np.random.default_rng(1234)
    reasons = []
    for _ in range(500):
        payload = rng.integers(0, 256, size=int(rng.integers(1, 64)), dtype=np.uint8).tobytes()
        for cls in (StateMsg, RxMsg, CmdMsg):
            try:
                wire.decode(payload, cls, 1)
            except Reject as rej:
                reasons.append(rej.reason)
            else:  # pragma: no cover - a failure message
                raise AssertionError(f"random bytes {payload!r} decoded as {cls.__name__}")
    assert set(reasons) <= {"undecodable", "schema"}
    assert reasons.count("undecodable") > len(reasons) // 2


@pytest.mark.parametrize("data", [[1, 2], "state", 7, None, 1.5, b"bytes"])
def test_valid_msgpack_that_is_not_a_map_is_a_schema_reject(data):
    assert reject_reason(pack(data), StateMsg) == "schema"


def test_oversized_payloads():
    assert reject_reason(b"\x00" * (wire.MAX_PAYLOAD + 1), StateMsg) == "oversized"
    # checked before anything else: a well-formed map that is too big is still "oversized"
    big = pack({"v": 1, "kind": "state", "id": 1, "k": 0, "q": [0.0, 0.0], "pad": "x" * wire.MAX_PAYLOAD})
    assert reject_reason(big, StateMsg) == "oversized"
    # exactly MAX_PAYLOAD bytes is allowed in (and then refused for its content)
    edge = pack({"pad": "x" * (wire.MAX_PAYLOAD - 10)})
    assert len(edge) == wire.MAX_PAYLOAD
    assert reject_reason(edge, StateMsg) == "schema"


# ------------------------------------------------------------------------------------------
# rejects: schema

GOOD = {
    StateMsg: {"v": 1, "kind": "state", "id": 2, "k": 5, "q": [1.0, 2.0], "obs": [[0.0, 1.5]]},
    RxMsg: {"v": 1, "kind": "rx", "id": 1, "k": 3, "q": [1.0, 2.0], "obs": [[0.0, 1.5]], "poses": [[2, 3, 1, 0.5, 0.5]]},
    PoseMsg: {"v": 1, "kind": "pose", "id": 1, "k": 3, "seq": 1, "q": [0.0, 0.0], "t": 1.5},
    CmdMsg: {"v": 1, "kind": "cmd", "id": 1, "k": 3, "u": [0.1, 0.0], "srm": False, "trig": False, "refused": [1], "rej": {"schema": 2},
             "next": [4, 0.5, -0.25, 1.5]},
    CtlMsg: {"v": 1, "kind": "ctl", "cmd": "start", "reason": ""},
    StatusMsg: {"v": 1, "kind": "done", "reason": "arrived", "ticks": 3},
}


@pytest.mark.parametrize("cls", list(GOOD), ids=lambda c: c.__name__)
def test_the_good_dicts_decode(cls):
    msg = wire.decode(pack(GOOD[cls]), cls)
    assert isinstance(msg, cls)


def mutated(cls, **changes) -> bytes:
    data = dict(GOOD[cls])
    for key, value in changes.items():
        if value is DROP:
            data.pop(key)
        else:
            data[key] = value
    return pack(data)


DROP = object()

SCHEMA_CASES = [
    # wrong shapes
    (StateMsg, dict(q=[1.0])),
    (StateMsg, dict(q=[1.0, 2.0, 3.0])),
    (StateMsg, dict(q={"x": 1.0, "y": 2.0})),
    (StateMsg, dict(obs=[[1.0, 2.0, 3.0]])),
    (StateMsg, dict(obs=[1.0, 2.0])),
    (StateMsg, dict(obs=[[0.0, 0.0]] * 10_001)),
    (RxMsg, dict(poses=[[2, 3, 1, 0.5]])),
    (RxMsg, dict(poses=[2, 3, 1, 0.5, 0.5])),
    (CmdMsg, dict(refused=[[2]])),
    (CmdMsg, dict(refused=2)),
    (CmdMsg, dict(rej=4)),  # by reason, not a bare total
    (CmdMsg, dict(rej={"schema": -1})),
    (CmdMsg, dict(rej={"schema": True})),
    (CmdMsg, dict(rej={"schema": 1.0})),
    (CmdMsg, dict(rej={"x" * 33: 1})),
    (CmdMsg, dict(rej={f"r{i}": 1 for i in range(17)})),
    (CmdMsg, dict(rej=[["schema", 1]])),
    (CmdMsg, dict(u=[0.1])),
    (RxMsg, dict(q=DROP)),
    (RxMsg, dict(q=[1.0])),
    (RxMsg, dict(q=[1.0, 2.0, 3.0])),
    (RxMsg, dict(obs=[[1.0, 2.0, 3.0]])),
    (RxMsg, dict(obs=[1.0, 2.0])),
    (RxMsg, dict(obs=[[0.0, 0.0]] * 10_001)),
    (CmdMsg, dict(next=[])),
    (CmdMsg, dict(next=[4])),
    (CmdMsg, dict(next=[4, 0.5, -0.25])),  # no send time
    (CmdMsg, dict(next=[0.5, -0.25, 1.5])),  # no seq
    (CmdMsg, dict(next=[4, 0.5, -0.25, 1.5, 0.0])),
    (CmdMsg, dict(next=[[4, 0.5, -0.25, 1.5]])),
    (CmdMsg, dict(next={"seq": 4, "x": 0.5, "y": -0.25, "t": 1.5})),
    (CmdMsg, dict(next=4)),
    # wrong types
    (StateMsg, dict(q="1,2")),
    (StateMsg, dict(obs="none")),
    (CmdMsg, dict(srm=1)),  # int where a bool belongs
    (CmdMsg, dict(trig="yes")),
    (RxMsg, dict(q="1,2")),
    (CmdMsg, dict(next="4,0.5,-0.25,1.5")),
    (CtlMsg, dict(cmd="restart")),
    (CtlMsg, dict(reason="x" * 201)),
    (StatusMsg, dict(kind="bogus")),
    (StatusMsg, dict(v=DROP)),
    # strings where ints belong
    (StateMsg, dict(id="2")),
    (StateMsg, dict(k="5")),
    (RxMsg, dict(poses=[["2", 3, 1, 0.5, 0.5]])),
    (PoseMsg, dict(seq="1")),
    (CmdMsg, dict(rej="0")),
    (CmdMsg, dict(next=["4", 0.5, -0.25, 1.5])),
    (StatusMsg, dict(ticks="3")),
    # floats (and bools) where ints belong
    (StateMsg, dict(id=2.0)),
    (StateMsg, dict(k=5.0)),
    (StateMsg, dict(id=True)),
    (RxMsg, dict(poses=[[2, 3.0, 1, 0.5, 0.5]])),
    (PoseMsg, dict(seq=1.5)),
    (CmdMsg, dict(refused=[2.0])),
    (CmdMsg, dict(refused=[-1])),
    (CmdMsg, dict(refused=[True])),
    (CmdMsg, dict(rx=[[2, 1]])),  # the old receipt field is unknown now
    (CmdMsg, dict(next=[4.0, 0.5, -0.25, 1.5])),
    (CmdMsg, dict(next=[True, 0.5, -0.25, 1.5])),
    # NaN and inf where finite floats belong
    (StateMsg, dict(q=[NAN, 0.0])),
    (StateMsg, dict(q=[0.0, INF])),
    (StateMsg, dict(obs=[[-INF, 0.0]])),
    (RxMsg, dict(poses=[[2, 3, 1, NAN, 0.5]])),
    (PoseMsg, dict(t=NAN)),
    (PoseMsg, dict(q=[INF, INF])),
    (CmdMsg, dict(u=[NAN, NAN])),
    (CmdMsg, dict(u=[0.0, -INF])),
    (RxMsg, dict(q=[NAN, 0.0])),
    (RxMsg, dict(q=[0.0, -INF])),
    (RxMsg, dict(obs=[[0.0, NAN]])),
    (CmdMsg, dict(next=[4, NAN, -0.25, 1.5])),
    (CmdMsg, dict(next=[4, 0.5, NAN, 1.5])),
    (CmdMsg, dict(next=[4, 0.5, -0.25, NAN])),
    (CmdMsg, dict(next=[4, INF, -0.25, 1.5])),
    (CmdMsg, dict(next=[4, 0.5, -INF, 1.5])),
    (CmdMsg, dict(next=[4, 0.5, -0.25, INF])),
    # out of range
    (StateMsg, dict(id=0)),
    (StateMsg, dict(id=wire.MAX_AGENTS + 1)),
    (StateMsg, dict(k=-1)),
    (StateMsg, dict(k=1 << 63)),
    (PoseMsg, dict(seq=-1)),
    (RxMsg, dict(poses=[[0, 3, 1, 0.5, 0.5]])),
    (RxMsg, dict(k=-1)),
    (CmdMsg, dict(next=[-1, 0.5, -0.25, 1.5])),
    (CmdMsg, dict(next=[1 << 63, 0.5, -0.25, 1.5])),
    # envelope
    (StateMsg, dict(v=2)),
    (StateMsg, dict(v="1")),
    (StateMsg, dict(kind="rx")),
    (StateMsg, dict(id=DROP)),
    (StateMsg, dict(extra=1)),
    (CmdMsg, dict(kind="pose")),
]


@pytest.mark.parametrize("cls, changes", SCHEMA_CASES, ids=[f"{c.__name__}-{'-'.join(ch)}-{i}" for i, (c, ch) in enumerate(SCHEMA_CASES)])
def test_schema_rejects(cls, changes):
    assert reject_reason(mutated(cls, **changes), cls) == "schema"


def test_a_message_decoded_as_another_kind_is_a_schema_reject():
    pose = wire.encode(PoseMsg(id=1, k=0, seq=1, q=(0.0, 0.0), t=0.0))
    assert reject_reason(pose, CmdMsg) == "schema"
    assert reject_reason(pose, StateMsg) == "schema"
    # a state (tick 0) is not an rx: it has no poses field but the kind differs, and vice versa
    state = wire.encode(StateMsg(id=1, k=0, q=(0.0, 0.0)))
    assert reject_reason(state, RxMsg) == "schema"
    assert reject_reason(wire.encode(RxMsg(id=1, k=0, q=(0.0, 0.0))), StateMsg) == "schema"


def test_id_mismatch_with_the_key():
    for msg in (StateMsg(id=2, k=1, q=(0.0, 0.0)), RxMsg(id=2, k=1, q=(0.0, 0.0)), PoseMsg(id=2, k=1, seq=1, q=(0.0, 0.0), t=0.0),
                CmdMsg(id=2, k=1, u=(0.0, 0.0)), CmdMsg(id=2, k=1, u=(0.0, 0.0), next=(2, 0.0, 0.0, 0.0))):
        assert reject_reason(wire.encode(msg), type(msg), agent_from_key=3) == "id_mismatch"
        assert wire.decode(wire.encode(msg), type(msg), agent_from_key=2) == msg


def test_reject_message_and_reason():
    rej = Reject("schema", "int_type")
    assert rej.reason == "schema" and str(rej) == "schema: int_type"
    assert str(Reject("oversized")) == "oversized"


# ------------------------------------------------------------------------------------------
# key space


def test_keys_layout():
    k = wire.Keys("run-1_A")
    assert k.prefix == "licm/run-1_A"
    assert k.state(3) == "licm/run-1_A/world/state/3"
    assert k.rx(3) == "licm/run-1_A/world/rx/3"
    assert k.pose(2) == "licm/run-1_A/agent/2/pose"
    assert k.cmd(2) == "licm/run-1_A/agent/2/cmd"
    assert k.alive_agent(4) == "licm/run-1_A/alive/agent/4"
    assert k.telemetry == "licm/run-1_A/telemetry" and k.status == "licm/run-1_A/status" and k.ctl == "licm/run-1_A/ctl"


@pytest.mark.parametrize("run_id", ["", "a/b", "a b", "x" * 65, "run*", "ü", "a\n"])
def test_bad_run_ids(run_id):
    with pytest.raises(ValueError):
        wire.Keys(run_id)


def test_parse_agent_key_good():
    k = wire.Keys("run1")
    assert k.parse_agent_key(k.pose(3)) == (3, "pose")
    assert k.parse_agent_key(k.cmd(12)) == (12, "cmd")
    assert k.parse_agent_key("licm/run1/agent/5/whatever") == (5, "whatever")  # kind is the caller's check


@pytest.mark.parametrize(
    "key",
    [
        "licm/run2/agent/3/pose",  # another run
        "licm/run10/agent/3/pose",  # a run whose id starts with ours
        "licm/run1/agent/x/pose",
        "licm/run1/agent/-1/pose",
        "licm/run1/agent/3",
        "licm/run1/agent/3/pose/extra",
        "licm/run1/agent//pose",
        "licm/run1/world/state/3",
        "licm/run1/agent/ 3/pose",
        "",
    ],
)
def test_parse_agent_key_bad(key):
    assert wire.Keys("run1").parse_agent_key(key) is None


def test_parse_alive_agent():
    k = wire.Keys("run1")
    assert k.parse_alive_agent(k.alive_agent(7)) == 7
    for bad in ["licm/run1/alive/agent/", "licm/run1/alive/agent/x", "licm/run1/alive/world", "licm/run2/alive/agent/7",
                "licm/run1/alive/agent/7/extra", "licm/run1/alive/agent/-7"]:
        assert k.parse_alive_agent(bad) is None, bad


@pytest.mark.parametrize(
    "tail",
    [
        "\u00b2",  # superscript two: str.isdigit() is True, int() refuses it
        "9" * 5000,  # more digits than int() converts (Python >= 3.11 limit of 4300)
    ],
    ids=["superscript", "5000-digits"],
)
def test_key_parsers_never_raise_on_odd_digits(tail):
    # Both parsers run inside Zenoh callbacks (world Inbox.offer, World._on_alive, the agent's
    # liveliness callback): a hostile key must be "not ours" (None), not an exception.
    k = wire.Keys("run1")
    assert k.parse_agent_key(f"licm/run1/agent/{tail}/pose") is None
    assert k.parse_alive_agent(f"licm/run1/alive/agent/{tail}") is None


# --- typed encoders and the telemetry's field table ----------------------------------------------


def test_typed_encoders_make_the_models_messages():
    assert wire.decode(wire.encode_state(2, 0, (1.0, 2.0), [[3.0, 4.0]]), StateMsg, 2) == StateMsg(id=2, k=0, q=(1.0, 2.0),
                                                                                                     obs=[(3.0, 4.0)])
    rx = wire.decode(wire.encode_rx(1, 5, [0.5, 0.5], [], [[2, 5, 6, 1.0, 1.0]]), RxMsg, 1)
    assert rx == RxMsg(id=1, k=5, q=(0.5, 0.5), poses=[(2, 5, 6, 1.0, 1.0)])
    assert wire.decode_rx(wire.encode_rx(1, 5, [0.5, 0.5], [], [[2, 5, 6, 1.0, 1.0]]), 1) == tuple(rx.model_dump().values())
    assert wire.decode(wire.encode_pose(3, 0, 1, (1.0, 1.0), 12.5), PoseMsg, 3) == PoseMsg(id=3, k=0, seq=1, q=(1.0, 1.0), t=12.5)
    cmd = wire.encode_cmd(3, 7, (0.1, 0.0), True, False, [0], {"old_tick": 2}, (8, 1.0, 2.0, 3.0))
    assert wire.decode(cmd, CmdMsg, 3) == CmdMsg(id=3, k=7, u=(0.1, 0.0), srm=True, refused=[0], rej={"old_tick": 2},
                                                 next=(8, 1.0, 2.0, 3.0))
    assert wire.decode(wire.encode_ctl("stop", "bye"), CtlMsg) == CtlMsg(cmd="stop", reason="bye")
    assert wire.decode(wire.encode_status("done", reason="arrived", ticks=3), StatusMsg).ticks == 3


def test_hand_decoder_limits_come_from_the_models():
    assert wire._TICK_MAX == wire.RxMsg.model_fields["k"].metadata[-1].le
    assert wire._MAX_OBS == 10_000 and wire._MAX_POSES == wire.MAX_AGENTS and wire._MAX_REJ == wire.MAX_REASONS
    assert wire._REASON_MAX_LENGTH == 32


def test_telemetry_round_trip_through_the_field_table():
    import numpy as np

    from licm_swarm.supervisor.monitor import decode_telemetry

    n = 3
    grids = {g.name: bytes(g.size(n)) for g in wire.TELEMETRY_GRIDS}
    grids["q"] = np.arange(2 * n, dtype="<f8").tobytes()
    tel = decode_telemetry(wire.encode_telemetry(4, n, 2, grids, [1], 0.5, 0, 0), n)
    assert tel.record.tick == 4 and tel.record.leader == 2 and tel.late == [1]
    assert tel.record.q.tolist() == [[0.0, 1.0], [2.0, 3.0], [4.0, 5.0]]
    assert set(msgpack.unpackb(wire.encode_telemetry(4, n, 2, grids, [], 0.0, 0, 0))) == set(wire.telemetry_fields())


def _doc_telemetry_table() -> dict[str, str]:
    from pathlib import Path

    text = (Path(__file__).resolve().parents[2] / "docs" / "protocol.md").read_text(encoding="utf-8")
    section = text.split("## Telemetry fields", 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 2 and cells[0].startswith("`") and cells[1].startswith("`"):
            rows[cells[0].strip("`")] = cells[1].strip("`")
    return rows


def test_protocol_doc_names_every_telemetry_field_and_its_encoding():
    assert _doc_telemetry_table() == wire.telemetry_fields()


@pytest.mark.parametrize("rows", [0, 1, 15, 16, 17, 300, 70_000])
def test_an_rx_spliced_from_packed_rows_is_the_same_bytes(rows):
    # fixarray (< 16 rows), array16 and array32 headers; ids and ticks of every msgpack int width
    poses = [[1 + r % 999, r * 37 % (1 << 40), r * 1001, r / 7, -r * 1e-3] for r in range(rows)]
    for agent, k in ((1, 0), (99, 300), (999, 1 << 33)):
        q, obs = [0.25, -1e300], [[1.0, 2.0], [3.5, -4.0]]
        spliced = wire.encode_rx_rows(agent, k, q, obs, [wire.pack_row(p) for p in poses])
        assert spliced == wire.encode_rx(agent, k, q, obs, poses)
