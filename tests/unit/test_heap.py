"""licm_swarm.proc.settle_heap and GcPauses: the role processes' garbage-collector set-up."""

from __future__ import annotations

import gc

from licm_swarm.proc import GcPauses, settle_heap


def test_settle_heap_freezes_what_is_alive():
    gc.unfreeze()
    kept = [[i] for i in range(1000)]  # tracked objects alive at set-up
    try:
        settle_heap()
        assert gc.get_freeze_count() >= len(kept)
        # what the run creates later is still collected
        cycle = []
        cycle.append(cycle)
        del cycle
        assert gc.collect() >= 1
    finally:
        gc.unfreeze()


def test_gc_pauses_are_counted_while_installed():
    with GcPauses() as pauses:
        gc.collect()
        gc.collect(0)
    summary = pauses.summary()
    assert summary["collections"] == 2
    assert 0 < summary["max_ms"] <= summary["total_ms"]
    gc.collect()  # uninstalled: no longer counted
    assert pauses.count == 2
