"""The bodies of ``licm-swarm view`` and ``licm-swarm export`` (the CLI only parses and calls these).

Every error a user can cause raises :class:`CommandError` with one line; the CLI prints it and
exits 2.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from licm_swarm.view import ViewUnavailable, require
from licm_swarm.view.rundata import NotARun, RunData, load_run

FORMATS = ("mcap", "gif", "mp4")


class CommandError(Exception):
    """One line for the user; exit code 2."""


def _load(run_dir: Path) -> RunData:
    try:
        return load_run(run_dir)
    except NotARun as exc:
        raise CommandError(str(exc)) from None


def _check_out(out: Path) -> None:
    if out.is_dir():
        raise CommandError(f"--out {out}: is a directory; give a file name")
    if not out.parent.is_dir():
        raise CommandError(f"--out {out}: {out.parent} does not exist")


def export(run_dir: Path, fmt: str, out: Path | None, echo: Callable[[str], None] = print, max_frames: int = 200) -> Path:
    """``export RUN_DIR --format mcap|gif|mp4 [--out FILE] [--frames N]``: the file written."""
    if fmt not in FORMATS:
        raise CommandError(f"--format {fmt}: use mcap, gif or mp4")
    if not 1 <= max_frames <= 100_000:
        raise CommandError(f"--frames {max_frames}: the most frames of the animation, >= 1")
    if fmt == "mcap":
        try:
            require("mcap", "mcap_protobuf", "foxglove_schemas_protobuf", what="export --format mcap")
        except ViewUnavailable as exc:
            raise CommandError(str(exc)) from None
    data = _load(run_dir)
    path = Path(out) if out is not None else data.dir / f"run.{fmt}"
    _check_out(path)
    if fmt == "mcap":
        from licm_swarm.view.mcap_export import export_mcap

        count = export_mcap(data, path)
        what = f"{count} ticks, Foxglove schemas"
    else:
        from licm_swarm.view.animate import NoEncoder, animate

        try:
            count = animate(data, path, fmt, max_frames=max_frames)
        except NoEncoder as exc:
            raise CommandError(str(exc)) from None
        what = f"{count} frames of {len(data.ticks)} ticks"
    echo(f"{path}: {what}" + (" (partial run)" if data.partial else ""))
    return path


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def view(run_dir: Path, out: Path | None, mode: str, echo: Callable[[str], None] = print) -> Path:
    """``view RUN_DIR``: write ``run.rrd`` next to the run's files, then show it (``mode``: auto,
    native, web or none; auto is native with a display, else just the file and how to open it)."""
    if mode not in ("auto", "native", "web", "none"):
        raise CommandError(f"--open {mode}: use auto, native, web or none")
    try:
        require("rerun", what="view")
    except ViewUnavailable as exc:
        raise CommandError(str(exc)) from None
    data = _load(run_dir)
    path = Path(out) if out is not None else data.dir / "run.rrd"
    _check_out(path)
    from licm_swarm.view.rerun_log import write_rrd

    write_rrd(data, path)
    echo(f"{path}: {len(data.ticks)} ticks (links: {data.links_source})" + (" (partial run)" if data.partial else ""))
    if mode == "auto":
        mode = "native" if has_display() else "none"
        if mode == "none":
            echo(f"no display here: open it with `rerun {path}`, or in a browser: licm-swarm view {run_dir} --open web")
    if mode == "none":
        return path
    from licm_swarm.view.server import ViewerServer

    with ViewerServer(web=mode == "web", files=[path]) as server:
        if mode == "web":
            echo(f"web viewer: {server.url} (Ctrl-C stops it)")
        else:
            echo("native viewer started (close its window or Ctrl-C to stop)")
        server.wait()
    return path
