"""Lockstep ``up`` run directories of the paper's shapes against digests stored before a refactoring.

The digests (``tests/e2e/digests.json``) were made from the code as it was before issue 13's
refactoring; they cover ``trajectory.csv``, ``links.csv``, every array of ``trajectory.npz`` and
``links.npz``, ``events.jsonl`` without its wall times and process ids, and ``metrics.json``
without its wall-clock, timing and process fields. The headings alone were regenerated once, when
they moved from numpy's arctan2 (chosen by the CPU's instruction sets: the stored headings differed
in the last bit from a fresh machine's, whose numpy agreed with the C library) to the C library's atan2;
the metrics alone once more, when metrics.json gained the oscillation figures (``chatter``,
``control_effort``, ``oscillating``), the formation graph's (``graph``) and the ``warnings`` (without
those keys the new runs' metrics had the stored digest). Every other digest is the one made before the
refactoring. Regenerate them (only when an output is meant
to change) with ``./run python -m tests.e2e.test_digests --write``.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

PAPER = ["triangle", "square", "hexagon"]
STORE = Path(__file__).with_name("digests.json")

# event fields that depend on the wall clock or the OS (pids, ports), not on the run's logic
EVENT_VOLATILE = {"wall", "seconds", "world_pid", "agent_pids", "hub", "latency_ms"}
# metrics fields that depend on the wall clock or the OS
METRICS_VOLATILE = {"wall_time_s", "run_id", "processes", "exit_codes", "up_to_first_tick_s", "command_to_first_tick_s", "detections",
                    "detection_latency_ms_max", "supervisor_ticks_per_s"}
# of metrics["world"], only what the run's logic decides (the rest is timing)
WORLD_KEPT = {"overruns", "late_cmds", "late_answers", "clipped", "real_time_factor"}


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _npz(path: Path) -> dict[str, str]:
    with np.load(path) as z:
        return {key: _sha(f"{z[key].dtype.str}{z[key].shape}".encode() + np.ascontiguousarray(z[key]).tobytes())
                for key in sorted(z.files)}


def digests(run_dir: Path) -> dict[str, object]:
    """The digest of everything in a lockstep run directory that the run's logic alone decides."""
    events = [{k: v for k, v in json.loads(line).items() if k not in EVENT_VOLATILE}
              for line in (run_dir / "events.jsonl").read_text().splitlines() if line.strip()]
    metrics = {k: v for k, v in json.loads((run_dir / "metrics.json").read_text()).items() if k not in METRICS_VOLATILE}
    metrics["world"] = {k: v for k, v in metrics.get("world", {}).items() if k in WORLD_KEPT}
    return {
        "trajectory.csv": _sha((run_dir / "trajectory.csv").read_bytes()),
        "links.csv": _sha((run_dir / "links.csv").read_bytes()),
        "trajectory.npz": _npz(run_dir / "trajectory.npz"),
        "links.npz": _npz(run_dir / "links.npz"),
        "events": _sha(json.dumps(events, sort_keys=True).encode()),
        "metrics": _sha(json.dumps(metrics, sort_keys=True).encode()),
    }


def run_up(shape: str, out: Path) -> None:
    subprocess.run([sys.executable, "-m", "licm_swarm.cli", "up", "--shape", shape, "--out", str(out), "--quiet",
                    "--no-plots"], check=True, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, timeout=240,
                   start_new_session=True)


@pytest.mark.parametrize("shape", PAPER)
def test_lockstep_up_matches_stored_digests(shape, tmp_path):
    stored = json.loads(STORE.read_text())[shape]
    run_up(shape, tmp_path / shape)
    got = digests(tmp_path / shape)
    for key in stored:
        assert got[key] == stored[key], f"{shape}: {key} differs from the stored digest"


if __name__ == "__main__":  # pragma: no cover - regenerating the store
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python -m tests.e2e.test_digests --write")
    with tempfile.TemporaryDirectory() as tmp:
        table = {}
        for name in PAPER:
            run_up(name, Path(tmp) / name)
            table[name] = digests(Path(tmp) / name)
    STORE.write_text(json.dumps(table, indent=1, sort_keys=True) + "\n")
    print(f"wrote {STORE}")
