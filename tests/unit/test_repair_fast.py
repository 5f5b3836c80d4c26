"""``repair`` and the supervisor's spill without processes: a run of the in-process engine stands
for a finished one, a run writer left unclosed for a supervisor killed mid-run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from licm_swarm.engine import TickRecord
from licm_swarm.scenarios import resolve
from licm_swarm.supervisor import repair
from licm_swarm.supervisor.results import RunWriter
from licm_swarm.supervisor.sim import run_sim
from licm_swarm.supervisor.spill import SPILL_DIR, Spill


def _finished_run(out: Path) -> Path:
    scenario = resolve("triangle", overrides=["stop.k_max=40"])
    run_sim(scenario, out, plots=False, echo=lambda line: None)
    return out


def test_repair_refuses_a_complete_run_and_leaves_it_as_it_is(tmp_path: Path) -> None:
    run_dir = _finished_run(tmp_path / "run")
    before = {p.name: p.read_bytes() for p in run_dir.iterdir()}
    assert json.loads(before["metrics.json"])["complete"] is True
    with pytest.raises(repair.RepairError, match="complete"):
        repair.repair(run_dir)
    proc = subprocess.run([sys.executable, "-m", "licm_swarm.cli", "repair", str(run_dir)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "complete" in proc.stderr and "nothing to repair" in proc.stderr
    assert {p.name: p.read_bytes() for p in run_dir.iterdir()} == before  # still complete, byte for byte


def test_the_run_writer_spills_into_its_run_directory_and_close_removes_it(tmp_path: Path) -> None:
    scenario = resolve("triangle")
    writer = RunWriter(tmp_path / "run", scenario, "t")
    q = np.zeros((3, 2))
    for tick in range(3):
        writer.record(TickRecord(tick, q, q, np.zeros(3), np.ones(3, bool), np.zeros(3, bool), np.zeros(3, bool), 2))
    writer.flush()
    assert (tmp_path / "run" / SPILL_DIR / "ticks").is_dir()  # where a killed supervisor leaves it, for repair
    writer.close(True, "k_max")
    assert not (tmp_path / "run" / SPILL_DIR).exists()


def test_a_spill_left_behind_reads_back_whole_rows(tmp_path: Path) -> None:
    spill = Spill(tmp_path / SPILL_DIR / "links")
    a = np.arange(12, dtype=np.uint8).reshape(3, 2, 2)
    spill.append({"tick": np.arange(3, dtype=np.int64), "grid": a})
    spill.append({"tick": np.arange(3, 5, dtype=np.int64), "grid": a[:2]})
    for f in spill._files.values():  # what a SIGKILL leaves: the bytes written, no close
        f.flush()
    with open(tmp_path / SPILL_DIR / "links" / "1.bin", "ab") as torn:  # and a torn last write
        torn.write(b"\1\2")
    left = Spill.reopen(tmp_path / SPILL_DIR / "links")
    assert left is not None and left.rows == 5
    assert np.array_equal(left.column("tick"), np.arange(5)) and np.array_equal(left.column("grid"), np.concatenate([a, a[:2]]))
    spill.close()
    assert not (tmp_path / SPILL_DIR).exists()
    assert Spill.reopen(tmp_path / "nothing") is None


def test_events_are_written_in_tick_order(tmp_path: Path) -> None:
    """The world's report of tick k + 1 (agent_down) reaches the supervisor before its telemetry of tick k
    (whose late agents are logged when it is recorded): the file is still in tick order."""
    scenario = resolve("triangle")
    writer = RunWriter(tmp_path / "run", scenario, "t")
    q = np.array([[-5.0, -5.0], [-6.0, -5.0], [-7.0, -5.0]])  # clear of each other and of every obstacle

    def record(tick: int) -> None:
        writer.record(TickRecord(tick, q, q, np.zeros(3), np.ones(3, bool), np.zeros(3, bool), np.zeros(3, bool), 2))

    for tick in range(3):
        record(tick)
    writer.event("agent_down", 4, agent=1)  # ahead of the recorded ticks
    record(3)
    writer.event("late", 3, agent=2)
    writer.flush()  # a batch boundary between the report and its tick
    writer.event("fault_start", 9, fault=0)  # a report of a tick the run never records
    record(4)
    writer.event("late", 4, agent=3)
    writer.close(False, "interrupted")
    events = [json.loads(line) for line in (tmp_path / "run" / "events.jsonl").read_text().splitlines()]
    assert [(e["tick"], e["kind"]) for e in events] == [(3, "late"), (4, "agent_down"), (4, "late"), (9, "fault_start"), (4, "end")]
