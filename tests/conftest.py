"""Test tiers, marked here once for the whole suite.

- ``e2e``: real processes over real Zenoh (``tests/e2e/``);
- ``net``: real Zenoh sessions in one process (``tests/integration/``) or across processes;
- ``browser``: a headless chromium (the web viewer);
- ``proc``: a test that starts a process (the CLI, a fork) or waits on the wall clock;
- ``slow``: any of those, and the sweeps of many runs (the family of formations).

``./run pytest -m "not slow"`` is the inner loop: the pure core, the wire and the configuration,
in one process. ``./run pytest`` (what CI runs) is everything.
"""

from __future__ import annotations

from pathlib import Path

import pytest

MARKERS = {
    "e2e": "real processes over real Zenoh (tests/e2e)",
    "net": "real Zenoh sessions",
    "browser": "a headless chromium",
    "proc": "starts a process or waits on the wall clock",
    "slow": "e2e, net, browser, proc, or a sweep of many runs: left out of the inner loop",
}
# a test function that names one of these starts a process or sleeps
SPAWNING_NAMES = {"subprocess", "run_cli", "Popen", "CLI", "fork", "sleep", "run_sim", "run_up"}
SPAWNING_FIXTURES = {"run_cli", "start", "lan", "sim_runs"}
# files whose tests start processes through helpers of their own (interpreters, forks, the benchmark)
PROC_FILES = {"test_bench_smoke.py", "test_startup_imports.py", "test_purity.py", "test_proc.py", "test_run_script.py",
              "test_plots.py"}
SLOW_FILES = {"test_graph_family.py"}  # many runs of the engine
HERE = Path(__file__).parent


def pytest_configure(config: pytest.Config) -> None:
    for name, text in MARKERS.items():
        config.addinivalue_line("markers", f"{name}: {text}")


def _spawns(item: pytest.Item) -> bool:
    if SPAWNING_FIXTURES & set(getattr(item, "fixturenames", ())):
        return True
    function = getattr(item, "function", None)
    if function is None:
        return False
    return bool(SPAWNING_NAMES & set(function.__code__.co_names))


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        parts = Path(str(item.path)).relative_to(HERE).parts
        marks = set()
        if parts[0] == "e2e":
            marks |= {"e2e", "net", "proc"}
        if parts[0] == "integration":
            marks.add("net")
        if "browser" in parts[-1]:
            marks.add("browser")
        if parts[-1] in PROC_FILES or _spawns(item):
            marks.add("proc")
        if marks or parts[-1] in SLOW_FILES:
            marks.add("slow")
        for mark in sorted(marks):
            item.add_marker(getattr(pytest.mark, mark))
