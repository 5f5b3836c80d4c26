"""``--out DIR`` and ``--force``: a run directory is either new, empty, or an old run replaced on request.

A run never writes beside another run's files: a non-empty ``--out`` is refused unless
``--force``, which first deletes the old run's files (the files a run or a sweep writes, and the
cells of a sweep), so no figure of the old run stays beside the new data.  A non-empty directory
that holds no run (no ``scenario.json``, ``metrics.json`` or ``sweep.csv``) is refused even with
``--force``: it is somebody else's directory.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

from licm_swarm.config import ConfigError

RUN_MARKERS = ("scenario.json", "metrics.json", "sweep.csv")
RUN_FILES = (
    "scenario.json", "metrics.json", "trajectory.csv", "trajectory.npz", "events.jsonl", "links.csv", "links.npz",
    "processes.json", "sweep.csv",
    "links_ticks.npz", "run.rrd", "run.mcap", "run.gif", "run.mp4",  # the view's (licm_swarm.view): replay, --view, view, export
)


def is_run_dir(path: Path) -> bool:
    return path.is_dir() and any((path / m).exists() for m in RUN_MARKERS)


def check_out(out: Path | None, force: bool, flag: str = "--out") -> None:
    """Refuse an ``--out`` that cannot hold a new run (raises :class:`ConfigError`, one line).

    Creates nothing: a directory that has to be made is made to see that it can be, then removed
    again (the run makes it when it starts)."""
    if out is None:
        return
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{flag} {out}: exists and is not a directory")
    if path.is_dir():
        if any(path.iterdir()):
            if not force:
                raise ConfigError(f"{flag} {out}: not empty (an earlier run?); use --force to replace it, or another directory")
            if not is_run_dir(path):
                raise ConfigError(f"{flag} {out}: not empty and not a run directory (no scenario.json); not replacing it")
        try:
            tempfile.TemporaryFile(dir=path).close()
        except OSError as exc:
            raise ConfigError(f"{flag} {out}: cannot write there: {exc.strerror or exc}") from None
        return
    made = []
    p = path.absolute()
    while not p.exists():
        made.append(p)
        p = p.parent
    try:
        for d in reversed(made):
            d.mkdir()
        tempfile.TemporaryFile(dir=path).close()
    except OSError as exc:
        raise ConfigError(f"{flag} {out}: cannot create it: {exc.strerror or exc}") from None
    finally:
        for d in made:  # deepest first
            try:
                d.rmdir()
            except OSError:
                pass


def clear_run_dir(path: Path) -> list[str]:
    """Delete an old run's files from ``path`` (see the module's docstring); returns what went."""
    path = Path(path)
    if not path.is_dir():
        return []
    gone = []
    for entry in sorted(path.iterdir()):
        name = entry.name
        if entry.is_dir() and not entry.is_symlink():
            # a run's logs, a killed supervisor's spill, its own credentials (up --secure), a sweep's cells
            if name in ("logs", ".spill") or (name == "secure" and (entry / "manifest.json").is_file()) or is_run_dir(entry):
                shutil.rmtree(entry)
                gone.append(name + "/")
        elif name in RUN_FILES or name.endswith(".png") or name.endswith(".tmp"):
            os.unlink(entry)
            gone.append(name)
    return gone
