"""The hand-written decoders of the per-tick messages (``wire.decode_rx``, ``wire.decode_cmd``)
accept exactly what the pydantic models accept, with the same values bit for bit, and refuse the
rest with the same reason - on the unit cases of test_wire.py and on generated near-valid and
hostile payloads."""

from __future__ import annotations

import math

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from licm_swarm import wire
from licm_swarm.wire import CmdMsg, Reject, RxMsg

from .test_wire import GOOD, MESSAGES, SCHEMA_CASES, mutated

FAST = {RxMsg: wire.decode_rx, CmdMsg: wire.decode_cmd}


def pack(data) -> bytes:
    return msgpack.packb(data, use_bin_type=True)


def outcome(cls, payload: bytes, agent_from_key: int | None = None, fast: bool = False) -> tuple[str, str]:
    """("ok", repr of the field values in order) or ("reject", reason); repr tells -0.0 from 0.0
    and 1 from 1.0."""
    try:
        if fast:
            msg = FAST[cls](payload, agent_from_key)
            values = tuple(msg)
        else:
            msg = wire.decode(payload, cls, agent_from_key)
            values = tuple(getattr(msg, name) for name in cls.model_fields)
    except Reject as rej:
        return "reject", rej.reason
    return "ok", repr(values)


def same(cls, payload: bytes, agent_from_key: int | None = None) -> tuple[str, str]:
    slow = outcome(cls, payload, agent_from_key)
    assert outcome(cls, payload, agent_from_key, fast=True) == slow
    return slow


def test_the_view_fields_are_the_model_fields():
    assert wire.RxView._fields == tuple(RxMsg.model_fields)
    assert wire.CmdView._fields == tuple(CmdMsg.model_fields)


@pytest.mark.parametrize("msg", [m for m in MESSAGES if type(m) in FAST], ids=repr)
def test_the_round_trip_messages(msg):
    assert same(type(msg), wire.encode(msg))[0] == "ok"
    assert same(type(msg), wire.encode(msg), agent_from_key=msg.id)[0] == "ok"
    assert same(type(msg), wire.encode(msg), agent_from_key=msg.id + 1) == ("reject", "id_mismatch")


@pytest.mark.parametrize("cls", list(FAST), ids=lambda c: c.__name__)
def test_the_good_dict_and_its_defaults(cls):
    assert same(cls, pack(GOOD[cls]))[0] == "ok"
    optional = [name for name, f in cls.model_fields.items() if not f.is_required()]
    for name in optional:  # each default on its own
        data = {k: v for k, v in GOOD[cls].items() if k != name}
        assert same(cls, pack(data))[0] == "ok", name


@pytest.mark.parametrize("cls, changes", [(c, ch) for c, ch in SCHEMA_CASES if c in FAST])
def test_the_schema_cases(cls, changes):
    assert same(cls, mutated(cls, **changes)) == ("reject", "schema")


def test_other_kinds_and_garbage():
    for cls in FAST:
        for other in MESSAGES:
            same(cls, wire.encode(other))
        for payload in (b"", b"\xc1", b"\x93\x01\x02\x03", pack([1, 2]), pack("rx"), pack(None), b"\x00" * (wire.MAX_PAYLOAD + 1)):
            assert same(cls, payload)[0] == "reject"


# generated: every field of a good message replaced by an odd value, fields dropped and added

ODD_SCALARS = st.one_of(
    st.integers(min_value=-(1 << 63), max_value=(1 << 64) - 1),
    st.sampled_from([0, 1, -1, 2, wire.MAX_AGENTS, wire.MAX_AGENTS + 1, 1 << 62, (1 << 62) + 1, True, False, None]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1.0, 1.5, math.nan, math.inf, -math.inf, 1e308, 5e-324]),
    st.text(max_size=4),
    st.sampled_from(["rx", "cmd", "state", "1"]),
    st.binary(max_size=4),
)
ODD = st.recursive(ODD_SCALARS,
                   lambda inner: st.one_of(st.lists(inner, max_size=6), st.dictionaries(st.text(max_size=3), inner, max_size=3)),
                   max_leaves=12)


@st.composite
def near_valid(draw, cls):
    data = dict(GOOD[cls])
    for name in draw(st.lists(st.sampled_from(sorted(data)), max_size=3, unique=True)):
        action = draw(st.sampled_from(["odd", "drop", "odd-row"]))
        if action == "drop":
            data.pop(name)
        elif action == "odd-row" and isinstance(data[name], list) and data[name] and isinstance(data[name][0], list):
            row = list(data[name][0])
            row[draw(st.integers(0, len(row) - 1))] = draw(ODD_SCALARS)
            data[name] = [*data[name], row] if draw(st.booleans()) else [row]
        else:
            data[name] = draw(ODD)
    if draw(st.integers(0, 9)) == 0:
        data[draw(st.text(max_size=3))] = draw(ODD_SCALARS)
    return data


@pytest.mark.parametrize("cls", list(FAST), ids=lambda c: c.__name__)
@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_generated_near_valid_payloads(cls, data):
    payload = pack(data.draw(near_valid(cls)))
    key = data.draw(st.sampled_from([None, 1, 2]))
    same(cls, payload, key)


@pytest.mark.parametrize("cls", list(FAST), ids=lambda c: c.__name__)
@settings(max_examples=200, deadline=None)
@given(payload=st.binary(max_size=64))
def test_generated_bytes(cls, payload):
    same(cls, payload)
