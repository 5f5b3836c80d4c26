"""Figures of a run (placeholder until the plotting module lands)."""
from pathlib import Path


def write_all(run_dir: Path) -> list[Path]:
    return []
