"""The functional core stays pure: no transport, no wire format, no CLI in the maths."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
FORBIDDEN = {"zenoh", "msgpack", "typer"}

PURE_FILES = [ROOT / "agent" / "control.py", ROOT / "world" / "physics.py", ROOT / "licm_swarm" / "geometry.py"]
if (ROOT / "world" / "channel.py").exists():
    PURE_FILES.append(ROOT / "world" / "channel.py")

PURE_MODULES = ["licm_swarm.agent.control", "licm_swarm.world.physics", "licm_swarm.geometry"]
if (ROOT / "world" / "channel.py").exists():
    PURE_MODULES.append("licm_swarm.world.channel")


def imported_modules(source: str) -> set[str]:
    """Every module an ``import``/``from ... import`` names, plus ``__import__``/``import_module``
    calls with a literal name, anywhere in the file (also inside functions)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
        elif isinstance(node, ast.Call):
            fn = node.func
            fname = fn.id if isinstance(fn, ast.Name) else fn.attr if isinstance(fn, ast.Attribute) else ""
            if fname in ("__import__", "import_module") and node.args and isinstance(node.args[0], ast.Constant):
                names.add(str(node.args[0].value))
    return names


def test_import_scanner_sees_every_form():
    src = "import zenoh\nfrom msgpack import packb\ndef f():\n    import typer.main\n    __import__('x.y')\n"
    assert imported_modules(src) == {"zenoh", "msgpack", "typer.main", "x.y"}


@pytest.mark.parametrize("path", PURE_FILES, ids=lambda p: p.name)
def test_pure_files_import_no_transport(path):
    found = {name.split(".")[0] for name in imported_modules(path.read_text(encoding="utf-8"))}
    assert not (found & FORBIDDEN), f"{path.name} imports {sorted(found & FORBIDDEN)}"
    assert "numpy" in found  # sanity: the scanner did read the file


STDLIB_AND_NUMPY = {"__future__", "dataclasses", "numpy", "math", "typing", "collections", "functools"}


def test_control_imports_only_numpy_stdlib_and_the_shared_geometry():
    found = _runtime_imports((ROOT / "agent" / "control.py").read_text())  # annotations may name the config
    assert {n.split(".")[0] for n in found if n != "licm_swarm.geometry"} <= STDLIB_AND_NUMPY, found


def _runtime_imports(source: str) -> set[str]:
    """The modules a file imports outside ``if TYPE_CHECKING:`` blocks."""
    tree = ast.parse(source)
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
            node.body = [ast.Pass()]
    return imported_modules(ast.unparse(tree))


def test_geometry_imports_nothing_of_the_project():
    # the neutral module: agent, world, engine and supervisor import it, never the other way round
    found = _runtime_imports((ROOT / "licm_swarm" / "geometry.py").read_text())
    assert {n.split(".")[0] for n in found} <= STDLIB_AND_NUMPY | {"scipy"}, found  # scipy: k-d trees, lazily


@pytest.mark.parametrize("path, forbidden", [
    ("world/physics.py", ("licm_swarm.agent", "licm_swarm.engine", "licm_swarm.supervisor", "licm_swarm.cli")),
    ("world/channel.py", ("licm_swarm.agent", "licm_swarm.engine", "licm_swarm.supervisor", "licm_swarm.cli")),
    ("world/node.py", ("licm_swarm.agent", "licm_swarm.engine", "licm_swarm.supervisor", "licm_swarm.cli")),
    ("agent/node.py", ("licm_swarm.world.node", "licm_swarm.engine", "licm_swarm.supervisor", "licm_swarm.cli")),
    ("supervisor/launch.py", ("licm_swarm.cli",)),
    ("supervisor/sim.py", ("licm_swarm.cli",)),
])
def test_no_import_runs_backwards(path, forbidden):
    found = _runtime_imports((ROOT / path).read_text())
    bad = {n for n in found for f in forbidden if n == f or n.startswith(f + ".")}
    # ``from licm_swarm import engine`` names the package; its imported names are checked too
    tree = ast.parse((ROOT / path).read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module == "licm_swarm":
            bad |= {f"licm_swarm.{a.name}" for a in node.names if f"licm_swarm.{a.name}" in forbidden}
    assert not bad, f"{path} imports {sorted(bad)}"


_PROBE = """
import json, sys
for name in sys.argv[1:]:
    __import__(name)
print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in {'zenoh', 'msgpack', 'typer'})))
"""


def _loaded_after_import(*modules: str) -> list[str]:
    proc = subprocess.run(
        [sys.executable, "-c", _PROBE, *modules], capture_output=True, text=True, timeout=60, cwd=ROOT
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_probe_detects_a_transport_import():
    # the subprocess probe really sees a forbidden module when one is imported
    assert "msgpack" in _loaded_after_import("msgpack")


@pytest.mark.parametrize("module", PURE_MODULES)
def test_importing_the_core_pulls_in_no_transport(module):
    assert _loaded_after_import(module) == []
