"""Columns of per-tick arrays kept on disk instead of in memory while a run goes.

The supervisor records every tick for ``trajectory.npz`` and ``links.npz``, written at the end;
held in memory that grows with the run (a 20-minute realtime run of 24 agents: +137 MB, most of
it the (N, N) link grids of every tick).  A :class:`Spill` appends each batch's arrays, as raw
bytes, to one file per column in a private temporary directory and reads a column back whole,
with its dtype and trailing shape, when the run's files are written: the values are the very
arrays that were appended, so the outputs are unchanged byte for byte.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import BinaryIO

import numpy as np


class Spill:
    """Append-only columns of arrays whose first axis is the tick."""

    def __init__(self, prefix: str = "licm-spill-") -> None:
        self._dir: Path | None = None
        self._prefix = prefix
        self._files: dict[str, BinaryIO] = {}
        self._layout: dict[str, tuple[np.dtype, tuple[int, ...]]] = {}
        self.rows = 0

    def append(self, columns: dict[str, np.ndarray]) -> None:
        """One batch: every column with the same number of rows, the same columns each time."""
        if self._dir is None:
            self._dir = Path(tempfile.mkdtemp(prefix=self._prefix))
        rows = {len(a) for a in columns.values()}
        if len(rows) != 1:
            raise ValueError(f"spill: columns of different lengths {sorted(rows)}")
        for name, arr in columns.items():
            arr = np.ascontiguousarray(arr)
            layout = (arr.dtype, arr.shape[1:])
            known = self._layout.setdefault(name, layout)
            if known != layout:
                raise ValueError(f"spill: column {name} changed from {known} to {layout}")
            f = self._files.get(name)
            if f is None:
                f = self._files[name] = open(self._dir / f"{len(self._files)}.bin", "ab")  # closed in close()
            f.write(arr.tobytes())
        self.rows += rows.pop()

    def column(self, name: str) -> np.ndarray | None:
        """A column as one array (None if it was never appended)."""
        f = self._files.get(name)
        if f is None:
            return None
        f.flush()
        dtype, tail = self._layout[name]
        return np.fromfile(f.name, dtype=dtype).reshape((-1, *tail))

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        self._files.clear()
        if self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None

    def __del__(self) -> None:  # a writer that was never closed (an error path) leaves nothing behind
        try:
            self.close()
        except Exception:  # interpreter shutdown: nothing left to clean
            pass
