"""docs/scenario.md is what the models of licm_swarm/config.py accept (licm_swarm/scenario_doc.py)."""

from __future__ import annotations

import subprocess
import sys

from pydantic import BaseModel

from licm_swarm import config, scenario_doc


def test_the_scenario_page_is_the_one_the_code_generates() -> None:
    assert scenario_doc.PAGE.read_text(encoding="utf-8") == scenario_doc.render(), (
        "docs/scenario.md differs from licm_swarm/config.py: regenerate it with python -m licm_swarm.scenario_doc")


def test_every_key_of_every_section_is_on_the_page() -> None:
    page = scenario_doc.render()
    keys = []
    for name, field in config.Scenario.model_fields.items():
        model = field.annotation
        if isinstance(model, type) and issubclass(model, BaseModel):
            keys += [f"`{name}.{key}`" for key in model.model_fields]
        else:
            keys.append(f"`{name}`")
    keys += [f"`faults[].{key}`" for key in config.FaultConfig.model_fields]
    assert [k for k in keys if k not in page] == []
    # a row: the type, the default and the range of a key
    assert "| `gains.rho_m` | float | `1.0` | (0, 100] | Obstacle action distance (eq. 7). |" in page
    assert "| `agents.initial` | list of [float, float, float] | required |" in page


def test_check_says_when_the_page_is_stale(tmp_path) -> None:
    stale = tmp_path / "scenario.md"
    stale.write_text("old\n")
    cmd = [sys.executable, "-m", "licm_swarm.scenario_doc", "--check", "--out", str(stale)]
    assert subprocess.run(cmd, capture_output=True, timeout=60).returncode == 1
    subprocess.run([sys.executable, "-m", "licm_swarm.scenario_doc", "--out", str(stale)], check=True, capture_output=True, timeout=60)
    assert subprocess.run(cmd, capture_output=True, timeout=60).returncode == 0
