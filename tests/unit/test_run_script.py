"""``./run``: the system tools are installed only for the tests that use them (end to end), and a
first install says what it is doing.  Run with a PATH of stubs: no apt-get, no pip is really called."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
TOOLS = ("bash", "sha1sum", "cut", "dirname", "id", "realpath", "touch", "rm", "env", "cat")


@pytest.fixture
def stub_path(tmp_path: Path) -> tuple[Path, Path]:
    """A PATH with the few tools ./run needs, an apt-get that only logs its arguments, and no chromium,
    docker-compose or ip: as on a fresh machine."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for tool in TOOLS:
        found = shutil.which(tool)
        assert found, tool
        (bin_dir / tool).symlink_to(found)
    log = tmp_path / "apt.log"
    (bin_dir / "apt-get").write_text(f"#!/bin/sh\necho \"$@\" >> {log}\n")
    (bin_dir / "apt-get").chmod(0o755)
    return bin_dir, log


def _installed() -> bool:
    """Whether the project's .venv is installed for this pyproject.toml (./run's own stamp)."""
    stamp = hashlib.sha1((ROOT / "pyproject.toml").read_bytes()).hexdigest()[:12]
    return (ROOT / ".venv" / f".installed-{stamp}").exists()


def _run(bin_dir: Path, *args: str) -> subprocess.CompletedProcess:
    if os.geteuid() != 0:
        pytest.skip("./run installs system tools only as root")
    if not _installed():  # ./run would reinstall it, and with a PATH of stubs it would remove the project's .venv
        pytest.skip("the project's .venv is not installed for this pyproject.toml: run ./run once first")
    return subprocess.run([str(ROOT / "run"), *args], env={"PATH": str(bin_dir), "HOME": os.environ.get("HOME", "/root")},
                          capture_output=True, text=True, timeout=120)


def test_unit_tests_install_no_system_tool(stub_path: tuple[Path, Path]) -> None:
    bin_dir, log = stub_path
    proc = _run(bin_dir, "pytest", "tests/unit/test_progress.py", "-q", "-k", "usual", "-p", "no:cacheprovider")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert not log.exists(), log.read_text()


@pytest.mark.parametrize("args", [["tests/e2e/test_compose.py::nothing", "--collect-only"], ["--version"]])  # --version: the whole suite
def test_end_to_end_tests_and_the_whole_suite_install_them(stub_path: tuple[Path, Path], args: list[str]) -> None:
    bin_dir, log = stub_path
    _run(bin_dir, "pytest", "-q", "-p", "no:cacheprovider", *args)
    assert log.exists() and "chromium" in log.read_text()


def test_a_first_install_says_so_before_pip_runs(tmp_path: Path) -> None:
    """A copy of ./run beside a pyproject.toml it has not installed, with a python3 that fails at once."""
    (tmp_path / "run").write_text((ROOT / "run").read_text())
    (tmp_path / "run").chmod(0o755)
    (tmp_path / "pyproject.toml").write_text("[project]\nname = 'x'\n")
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for tool in TOOLS:
        (bin_dir / tool).symlink_to(shutil.which(tool) or tool)
    (bin_dir / "python3").write_text("#!/bin/sh\nexit 1\n")
    (bin_dir / "python3").chmod(0o755)
    proc = subprocess.run([str(tmp_path / "run"), "true"], env={"PATH": str(bin_dir)}, capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0
    first = proc.stderr.splitlines()[0]
    assert first.startswith("./run: installing the environment") and "about a minute" in first
