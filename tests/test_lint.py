"""The tools that check the code, run by ``./run pytest`` (and so by CI): ruff and mypy, as
configured in pyproject.toml ([tool.ruff], [tool.mypy]), must pass on the whole tree."""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *args], cwd=cwd, capture_output=True, text=True, timeout=300)


def test_ruff_passes_on_the_whole_tree():
    proc = _run(["ruff", "check", "--no-cache", "."], ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def package_tree(where: Path) -> Path:
    """The package as it is installed, as a tree of symbolic links: pyproject.toml maps agent/,
    world/, supervisor/ and configs/ into licm_swarm ([tool.setuptools] package-dir), which mypy
    cannot follow through the editable install's import hook."""
    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    pkg = where / "licm_swarm"
    pkg.mkdir(parents=True, exist_ok=True)
    for old in pkg.iterdir():
        old.unlink()
    mapped = {name.split(".")[1]: ROOT / path for name, path in tool["package-dir"].items() if name.startswith("licm_swarm.")}
    for entry in (ROOT / "licm_swarm").iterdir():
        if entry.name != "__pycache__" and entry.name not in mapped:
            (pkg / entry.name).symlink_to(entry)
    for name, path in mapped.items():
        (pkg / name).symlink_to(path)
    examples = where / "examples"  # the example laws (a top-level package of their own), checked as well
    if examples.is_symlink() or examples.exists():
        examples.unlink()
    examples.symlink_to(ROOT / "examples")
    return where


def test_mypy_passes_on_the_whole_package(tmp_path):
    tree = package_tree(ROOT / "build" / "mypy-tree")
    # a fresh cache each time: a cache kept across edits of the symlinked tree reported errors that were not there
    proc = _run(["mypy", "--config-file", str(ROOT / "pyproject.toml"), "--cache-dir", str(tmp_path / "mypy-cache"),
                 "-p", "licm_swarm", "-p", "examples"], tree)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Success" in proc.stdout and os.path.isdir(tree / "licm_swarm" / "world")
