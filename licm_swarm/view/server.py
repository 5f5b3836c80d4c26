"""The Rerun viewer as a child process, on loopback only.

``rerun --serve-web`` (the viewer compiled to wasm, served by the ``rerun`` executable that comes
with ``rerun-sdk``) or the native ``rerun`` window, bound to 127.0.0.1 on ports picked when it
starts.  The SDK's own ``serve_grpc`` / ``serve_web_viewer`` listen on every interface, which is
why the executable is used.  The child runs in its own process group and is stopped (SIGTERM,
then SIGKILL) when the ``with`` block ends, on success, error and Ctrl-C alike.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import TracebackType
from typing import Any
from urllib.parse import quote

from licm_swarm.zsession import free_port

HOST = "127.0.0.1"


class ViewerError(Exception):
    """The viewer could not be started (one line for the user)."""


def rerun_executable() -> list[str]:
    """The ``rerun`` command of the installed SDK (next to this Python first)."""
    here = Path(sys.executable).with_name("rerun")
    if here.is_file():
        return [str(here)]
    found = shutil.which("rerun")
    if found:
        return [found]
    return [sys.executable, "-m", "rerun_cli"]


def _listening(port: int) -> bool:
    try:
        with socket.create_connection((HOST, port), timeout=0.2):
            return True
    except OSError:
        return False


class ViewerServer:
    """``with ViewerServer(web=True) as s: ... s.url``; ``files``: .rrd files the viewer opens."""

    START_TIMEOUT = 30.0

    def __init__(self, web: bool, files: list[Path] | None = None, log_dir: Path | None = None) -> None:
        """``log_dir``: where the viewer's output goes (``viewer.log``, kept: a run's ``logs/``); without
        it a temporary file, removed by :meth:`close`."""
        self.web = web
        self.files = [Path(f) for f in files or []]
        self.grpc_port = free_port(HOST)
        self.web_port = free_port(HOST) if web else 0
        self.proc: subprocess.Popen | None = None
        self._keep_log = log_dir is not None
        if log_dir is not None:
            Path(log_dir).mkdir(parents=True, exist_ok=True)
            self._log: Any = open(Path(log_dir) / "viewer.log", "w+b")  # closed in close()
        else:
            self._log = tempfile.NamedTemporaryFile(prefix="licm-rerun-", suffix=".log", delete=False)

    @property
    def grpc_url(self) -> str:
        return f"rerun+http://{HOST}:{self.grpc_port}/proxy"

    @property
    def url(self) -> str:
        """The web viewer's address, already pointed at this server's recording."""
        return f"http://{HOST}:{self.web_port}/?url={quote(self.grpc_url, safe='')}"

    def __enter__(self) -> ViewerServer:
        args = [*rerun_executable(), "--bind", HOST, "--port", str(self.grpc_port)]
        if self.web:
            # a viewer that connects mid-run gets the newest data first: the moment it connected, then the
            # history (docs/live-view.md)
            args += ["--serve-web", "--web-viewer-port", str(self.web_port), "--newest-first"]
        args += [str(f) for f in self.files]
        self.proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True)
        end = time.monotonic() + self.START_TIMEOUT
        wanted = [self.grpc_port] + ([self.web_port] if self.web else [])
        while not all(_listening(p) for p in wanted):
            if self.proc.poll() is not None or time.monotonic() > end:
                tail = Path(self._log.name).read_text(errors="replace").strip().splitlines()[-1:]
                self.close()
                raise ViewerError("the Rerun viewer did not start" + (f": {tail[0]}" if tail else ""))
            time.sleep(0.05)
        return self

    def wait(self) -> None:
        """Until the viewer exits (its window closed) or Ctrl-C."""
        try:
            while self.proc is not None and self.proc.poll() is None:
                time.sleep(0.2)
        except KeyboardInterrupt:
            pass

    def close(self) -> None:
        proc, self.proc = self.proc, None
        if proc is not None and proc.poll() is None:
            for sig, grace in ((signal.SIGTERM, 3.0), (signal.SIGKILL, 5.0)):
                try:
                    os.killpg(proc.pid, sig)
                except ProcessLookupError:
                    break
                try:
                    proc.wait(timeout=grace)
                    break
                except subprocess.TimeoutExpired:
                    continue
        if proc is not None:
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass
        self._log.close()
        if not self._keep_log:
            Path(self._log.name).unlink(missing_ok=True)

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.close()
