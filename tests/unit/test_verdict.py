"""The report's verdict is the record's reading (supervisor/launch.py Supervisor._verdict)."""

from __future__ import annotations

from licm_swarm.scenarios import resolve
from licm_swarm.supervisor.launch import Supervisor, UpOptions


def check(reason: str, status: dict, **derived):
    sup = Supervisor(resolve("square", overrides=["stop.k_max=400"]), None, UpOptions(run_id="verdict"))
    return sup._verdict(reason, status)({"ticks": 400, "arrived": False, **derived})


def test_a_world_that_agrees_with_the_record_is_taken():
    assert check("k_max", {"ticks": 400, "world_rejects": {"schema": 2}}) == (True, "k_max", [])
    assert check("arrived", {"ticks": 250}, ticks=250, arrived=True) == (True, "arrived", [])


def test_claims_the_record_does_not_bear_out_are_events_not_the_report():
    complete, reason, notes = check("arrived", {"ticks": 400})  # arrived, says the done; not by the record
    assert (complete, reason) == (True, "k_max") and notes[0]["field"] == "reason"
    complete, reason, notes = check("k_max", {"ticks": 102}, ticks=102)  # a k_max at tick 102 of 400
    assert not complete and reason.startswith("unconfirmed") and notes[0]["field"] == "reason"
    _, _, notes = check("k_max", {"ticks": 399})
    assert [n["field"] for n in notes] == ["ticks"]
