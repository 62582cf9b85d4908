"""A service's per-step series, written to disk as the run goes.

A run of hours at 1 kHz must not hold its series in memory: rows go into one
block of float64 and each full block is appended to a raw file in the run
folder, so a service's memory stays that of one block however long it runs.
At the end the rows become the named arrays of the run's .npz.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


class SeriesWriter:
    """Rows of named float64 columns (name -> width), appended one step at a time."""

    BLOCK_ROWS = 4096  # 4096 rows x 22 columns (the controller's): 720 kB

    def __init__(self, path: Path, columns: dict[str, int]):
        self.path = Path(path)
        self.columns: dict[str, slice] = {}
        width = 0
        for name, n in columns.items():
            self.columns[name] = slice(width, width + n)
            width += n
        self.width = width
        self.rows = 0
        self._block = np.empty((self.BLOCK_ROWS, width))
        self._filled = 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")  # noqa: SIM115 - open for the whole run

    def append(self, row) -> None:
        """One step's row: a flat sequence of `width` numbers, in the columns' order."""
        self._block[self._filled] = row
        self._filled += 1
        self.rows += 1
        if self._filled == self.BLOCK_ROWS:
            self._flush()

    def _flush(self) -> None:
        if self._filled:
            self._file.write(self._block[: self._filled].tobytes())
            self._filled = 0

    def save(self, npz_path: Path, **extra) -> dict[str, np.ndarray]:
        """Write the columns by name (and ``extra`` arrays) to ``npz_path``, remove the
        raw file, and give the columns: (rows,) for a column of width 1, else (rows,
        width). They are read from the file as numpy writes them, through a memory
        map: saving a long run does not load it all."""
        self._flush()
        self._file.close()
        if self.rows:
            data = np.memmap(self.path, dtype=np.float64, mode="r", shape=(self.rows, self.width))
        else:
            data = np.zeros((0, self.width))
        columns = {
            name: data[:, cols.start] if cols.stop - cols.start == 1 else data[:, cols]
            for name, cols in self.columns.items()
        }
        np.savez_compressed(npz_path, **extra, **columns)
        self.path.unlink()  # the map stays readable until the views go
        return columns
