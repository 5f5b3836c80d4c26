"""A 5,000-tick lockstep soak at 6 agents: the world's and every agent's memory stays flat, the
results files hold every tick, nothing is lost by accident (licm_swarm/bench/soak.py; the long
versions are run by hand, figures in the README)."""

from __future__ import annotations

from licm_swarm.bench.soak import soak


def test_lockstep_soak_memory_is_flat_and_the_record_complete(tmp_path):
    report: dict = {}
    soak(5000, 6, "lockstep", 20.0, tmp_path / "run", interval=0.5, max_growth=5.0, echo=lambda *_: None, report=report)
    assert report["exit"] == 1 and report["ticks"] == 5000  # ran its whole length: k_max, not arrived
    assert report["complete"] and report["incidental_loss"] == 0
    growth = report["growth"]
    assert set(growth) == {"supervisor", "world", *(f"agent {i}" for i in range(1, 7))}
    # no role grows while the run goes (the supervisor keeps the trajectory on disk until the end)
    for role, g in growth.items():
        assert g <= 5.0, (role, g)
