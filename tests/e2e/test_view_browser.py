"""``licm-swarm view RUN_DIR --open web`` in a real headless browser (Debian's chromium): the page is
served on loopback, loads the recording, and draws it (a screenshot saved by the test, checked for
the recording's own colours); the viewer process is gone once the command is stopped.

Skipped where chromium is not installed. ``LICM_SCREENSHOT_DIR=DIR`` also copies the screenshot there.
"""

from __future__ import annotations

import io
import os
import re
import shutil
import signal
import subprocess
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from licm_swarm.proc import pid_alive
from tests.e2e.browser import Browser, chromium
from tests.e2e.conftest import CLI

pytest.importorskip("rerun")
PIL = pytest.importorskip("PIL.Image")

if chromium() is None:
    pytest.skip("chromium is not installed (./run pytest installs it where it is root with apt)", allow_module_level=True)

# colours of the recording (licm_swarm.view.frames / rerun_log): the leader-distance curve and the
# delivered radio links; the viewer's own UI and its loading screen have neither
WANTED = {"leader-distance red": (214, 39, 40), "delivered-link green": (44, 160, 44)}


def _count(image: np.ndarray, rgb: tuple[int, int, int], tol: int = 24) -> int:
    return int((np.abs(image.astype(int) - rgb).max(axis=2) <= tol).sum())


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(p) for p in text.split()]


def test_web_viewer_page_shows_the_recording(tmp_path):
    run = tmp_path / "run"
    proc = subprocess.run([*CLI, "sim", "--shape", "hexagon", "--out", str(run), "--no-plots"], capture_output=True, text=True,
                          stdin=subprocess.DEVNULL, timeout=120)
    assert proc.returncode == 0, proc.stderr
    viewer = subprocess.Popen([*CLI, "view", str(run), "--open", "web"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              stdin=subprocess.DEVNULL, start_new_session=True)
    children: list[int] = []
    try:
        url = None
        assert viewer.stdout is not None
        end = time.monotonic() + 60
        while url is None and time.monotonic() < end:
            line = viewer.stdout.readline()
            if not line:
                break
            m = re.search(r"web viewer: (http://127\.0\.0\.1:\d+/\S+)", line)
            url = m.group(1) if m else None
        assert url, viewer.stderr.read() if viewer.poll() is not None and viewer.stderr else "no URL printed"
        children = _children(viewer.pid)
        assert children, "the viewer runs as a child process"
        base = url.split("?")[0]
        page = urllib.request.urlopen(base, timeout=10).read().decode()
        assert "re_viewer.js" in page  # the viewer's page, served by the viewer process on loopback
        with urllib.request.urlopen(base + "re_viewer_bg.wasm", timeout=30) as wasm:
            assert wasm.status == 200 and wasm.read(4) == b"\0asm"  # and the viewer itself, from here
        shot = tmp_path / "web-viewer.png"
        counts: dict[str, int] = {}
        with Browser() as browser:
            browser.open(url)
            end = time.monotonic() + 150
            while time.monotonic() < end:
                time.sleep(1.5)
                png = browser.screenshot()
                image = np.asarray(PIL.open(io.BytesIO(png)).convert("RGB"))
                counts = {name: _count(image, rgb) for name, rgb in WANTED.items()}
                if all(c > 100 for c in counts.values()):
                    break
            shot.write_bytes(png)
        if os.environ.get("LICM_SCREENSHOT_DIR"):
            shutil.copy(shot, Path(os.environ["LICM_SCREENSHOT_DIR"]) / "web-viewer.png")
        assert all(c > 100 for c in counts.values()), f"the recording is not drawn ({counts}); screenshot: {shot}"
    finally:
        if viewer.poll() is None:
            os.killpg(viewer.pid, signal.SIGINT)  # Ctrl-C: the command stops its viewer and exits
            try:
                code = viewer.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(viewer.pid, signal.SIGKILL)
                viewer.wait()
                code = None
        else:
            code = viewer.returncode
        for pid in children:
            if pid_alive(pid):
                os.kill(pid, signal.SIGKILL)
    assert code == 0, viewer.stderr.read() if viewer.stderr else code
    assert not any(pid_alive(pid) for pid in children), "the Rerun viewer outlived the command"


def test_the_browser_leaves_no_profile_behind(monkeypatch):
    """Chromium's user-data directory (tens of MB once a page ran) and its own temp files go with the browser."""
    import tempfile

    # a short temp dir of the test's own (pytest's tmp_path is too long for the unix sockets chromium makes there)
    tmp = Path(tempfile.mkdtemp(prefix="lb-"))
    try:
        monkeypatch.setenv("TMPDIR", str(tmp))
        monkeypatch.setattr(tempfile, "tempdir", str(tmp))
        with Browser(width=200, height=200) as browser:
            browser.open("about:blank")
            assert browser.evaluate("1 + 1") == 2
            assert any(tmp.iterdir())  # the profile is where the temp files go, while the browser runs
        assert list(tmp.iterdir()) == []
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
