"""A .npy file written row by row with plain writes.

The stream stage used to write its chunk arrays through memory maps; on a full disk a store into a mapped
page that cannot be backed raises SIGBUS and kills the process without a word. Plain `write` calls turn the
same condition into an OSError (ENOSPC) the pipeline reports, and a chunk still never has to fit in RAM.
The file is an ordinary .npy (format 1.0 header, C order), readable by `np.load`, memory-mapped or not.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def complete_rows(path: str | Path) -> int:
    """How many whole rows a row-written .npy file holds (fewer than its header declares when suspended or
    torn); ValueError when it is not a format 1.0 .npy file."""
    with open(path, "rb") as handle:
        if np.lib.format.read_magic(handle) != (1, 0):
            raise ValueError(f"{path}: not a format 1.0 .npy file")
        shape, _, dtype = np.lib.format.read_array_header_1_0(handle)
        row_bytes = dtype.itemsize * int(np.prod(shape[1:], dtype=np.int64))
        body = os.fstat(handle.fileno()).st_size - handle.tell()
    return min(shape[0], body // row_bytes) if row_bytes else shape[0]


class NpyRowWriter:
    """`rows` arrays of `row_shape` and `dtype`, appended in order; `close()` checks that all were written."""

    def __init__(self, path: str | Path, dtype, rows: int, row_shape: tuple[int, ...], *, written: int = 0) -> None:
        """A new file; with `written` > 0, the file a `suspend()` left, continued after its first `written`
        rows (its header must declare the same rows, shape and dtype; anything after those rows is cut)."""
        self.path = Path(path)
        self.dtype = np.dtype(dtype)
        self.rows, self.row_shape = rows, tuple(row_shape)
        self.written = written
        header = {"descr": np.lib.format.dtype_to_descr(self.dtype), "fortran_order": False,
                  "shape": (rows, *self.row_shape)}
        if not written:
            self._file = open(self.path, "wb")
            np.lib.format.write_array_header_1_0(self._file, header)
            return
        self._file = open(self.path, "r+b")
        try:
            version = np.lib.format.read_magic(self._file)
            if version != (1, 0):
                raise ValueError(f"{self.path}: .npy format {version}, expected 1.0")
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(self._file)
            if (shape, fortran, dtype) != (header["shape"], False, self.dtype):
                raise ValueError(f"{self.path}: holds {shape} {dtype}, expected {header['shape']} {self.dtype}")
            end = self._file.tell() + written * self.dtype.itemsize * int(np.prod(self.row_shape, dtype=np.int64))
            if os.fstat(self._file.fileno()).st_size < end:
                raise ValueError(f"{self.path}: shorter than its {written} written rows")
            self._file.truncate(end)
            self._file.seek(end)
        except BaseException:
            self._file.close()
            raise

    def write(self, row: np.ndarray) -> None:
        row = np.ascontiguousarray(row, dtype=self.dtype)
        if row.shape != self.row_shape:
            raise ValueError(f"{self.path}: row of shape {row.shape}, expected {self.row_shape}")
        if self.written >= self.rows:
            raise ValueError(f"{self.path}: all {self.rows} rows are written")
        self._file.write(row.tobytes())
        self.written += 1

    def close(self) -> None:
        """Flush and fsync; raises if fewer rows than declared were written (the file would be torn)."""
        if self._file.closed:
            return
        try:
            self._file.flush()
            os.fsync(self._file.fileno())
        finally:
            self._file.close()
        if self.written != self.rows:
            raise ValueError(f"{self.path}: {self.written} of {self.rows} rows written")

    def suspend(self) -> int:
        """Flush, fsync and close with rows still missing (to be continued by `NpyRowWriter(..., written=n)`);
        returns the rows written."""
        if not self._file.closed:
            try:
                self._file.flush()
                os.fsync(self._file.fileno())
            finally:
                self._file.close()
        return self.written

    def abort(self) -> None:
        if not self._file.closed:
            self._file.close()
