"""What a run's start-up imports: every `up` waits for the supervisor's imports and for the
launcher's (the role modules), so neither may pull in what only some runs need."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

# only for large fields (k-d trees), plots, the viewer: imported where they are used
HEAVY = ("scipy", "matplotlib", "rerun", "mcap")


@pytest.mark.parametrize("modules", [
    ["licm_swarm.agent.node", "licm_swarm.world.node"],  # what the launcher imports before its first fork
    ["licm_swarm.cli", "licm_swarm.supervisor.launch"],  # what `licm-swarm up` imports before its run starts
], ids=["roles", "supervisor"])
def test_start_up_imports_nothing_heavy(modules):
    code = (f"import sys, json; [__import__(m) for m in {modules!r}]; "
            "print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))")
    loaded = json.loads(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                                       timeout=60).stdout)
    assert "numpy" in loaded and "zenoh" in loaded  # the check sees the imports at all
    assert not set(HEAVY) & set(loaded), sorted(set(HEAVY) & set(loaded))
