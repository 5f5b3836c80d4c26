"""Columns of per-tick arrays kept on disk instead of in memory while a run goes.

The supervisor records every tick for ``trajectory.npz`` and ``links.npz``, written at the end;
held in memory that grows with the run (a 20-minute realtime run of 24 agents: +137 MB, most of
it the (N, N) link grids of every tick).  A :class:`Spill` appends each batch's arrays, as raw
bytes, to one file per column in a directory inside the run directory (``.spill/``, see
:data:`SPILL_DIR`) and reads a column back whole, with its dtype and trailing shape, when the
run's files are written: the values are the very arrays that were appended, so the outputs are
unchanged byte for byte.

The directory is the run's, not the system temp dir's: a run that ends removes it, and a
supervisor killed mid-run leaves it where ``licm-swarm repair`` finds it (``layout.json`` names
each column's file, dtype and trailing shape, so :meth:`Spill.reopen` reads it back).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import BinaryIO

import numpy as np

# the run directory's subdirectory that holds every spill of the run
SPILL_DIR = ".spill"
LAYOUT = "layout.json"


class Spill:
    """Append-only columns of arrays whose first axis is the tick, in ``directory`` (made at the first append)."""

    def __init__(self, directory: Path) -> None:
        self._dir = Path(directory)
        self._files: dict[str, BinaryIO] = {}
        self._paths: dict[str, Path] = {}
        self._layout: dict[str, tuple[np.dtype, tuple[int, ...]]] = {}
        self.rows = 0

    @property
    def directory(self) -> Path:
        return self._dir

    @classmethod
    def reopen(cls, directory: Path) -> Spill | None:
        """The spill a killed process left in ``directory`` (None without a readable one), read-only:
        each column cut to the rows every column holds whole (the last write may be torn)."""
        try:
            layout = json.loads((Path(directory) / LAYOUT).read_text(encoding="utf-8"))
            spill = cls(directory)
            for name, entry in layout.items():
                spill._layout[name] = (np.dtype(entry["dtype"]), tuple(int(d) for d in entry["shape"]))
                spill._paths[name] = Path(directory) / str(entry["file"])
            sizes = [p.stat().st_size // max(spill._row_bytes(name), 1) for name, p in spill._paths.items()]
        except (OSError, ValueError, KeyError, TypeError):
            return None
        spill.rows = min(sizes) if sizes else 0
        return spill

    def _row_bytes(self, name: str) -> int:
        dtype, tail = self._layout[name]
        return int(dtype.itemsize * int(np.prod(tail, dtype=np.int64)))

    def append(self, columns: dict[str, np.ndarray]) -> None:
        """One batch: every column with the same number of rows, the same columns each time."""
        rows = {len(a) for a in columns.values()}
        if len(rows) != 1:
            raise ValueError(f"spill: columns of different lengths {sorted(rows)}")
        new_column = False
        for name, arr in columns.items():
            arr = np.ascontiguousarray(arr)
            layout = (arr.dtype, arr.shape[1:])
            known = self._layout.setdefault(name, layout)
            if known != layout:
                raise ValueError(f"spill: column {name} changed from {known} to {layout}")
            f = self._files.get(name)
            if f is None:
                self._dir.mkdir(parents=True, exist_ok=True)
                path = self._paths[name] = self._dir / f"{len(self._files)}.bin"
                f = self._files[name] = open(path, "ab")  # closed in close()
                new_column = True
            f.write(arr.tobytes())
            f.flush()  # on disk by the end of the batch: a SIGKILL loses no whole batch
        if new_column:  # what reopen needs to read the files back
            layout_json = {n: {"file": p.name, "dtype": self._layout[n][0].str, "shape": list(self._layout[n][1])}
                           for n, p in self._paths.items()}
            (self._dir / LAYOUT).write_text(json.dumps(layout_json), encoding="utf-8")
        self.rows += rows.pop()

    def column(self, name: str) -> np.ndarray | None:
        """A column as one array (None if it was never appended)."""
        path = self._paths.get(name)
        if path is None:
            return None
        f = self._files.get(name)
        if f is not None:
            f.flush()
        dtype, tail = self._layout[name]
        count = self.rows * int(np.prod(tail, dtype=np.int64))
        return np.fromfile(path, dtype=dtype, count=count).reshape((-1, *tail))

    def close(self) -> None:
        """Close and delete the files (and the run's ``.spill`` directory once no spill is left in it)."""
        for f in self._files.values():
            f.close()
        self._files.clear()
        self._paths.clear()
        if self._dir.exists():
            shutil.rmtree(self._dir, ignore_errors=True)
        parent = self._dir.parent
        if parent.name == SPILL_DIR:
            try:
                parent.rmdir()
            except OSError:  # another spill is still in it, or it is gone
                pass

    def __del__(self) -> None:  # a writer that was never closed (an error path) leaves nothing behind
        try:
            if self._files:
                self.close()
        except Exception:  # interpreter shutdown: nothing left to clean
            pass
