"""Ground-truth recording of the plant node.

One row per recorded instant with the columns of :data:`COLUMNS`:
``t`` simulated time [s], ``y`` position [m], ``v`` velocity [m/s], ``p_A``,
``p_B`` chamber pressures [Pa], ``z`` LuGre friction state [m], ``u_cmd``
the last valid commanded valve (0 before the first valid command), ``u_applied``
the valve state acting on the plant (0 CLOSED, 1 VENT, 2 HOLD, 3 FILL) and
``w_v`` the valve mass flow into chamber A [kg/s].

``.csv`` files are streamed and flushed after every ``flush_every`` rows (default
every row) so nothing already simulated is lost when the process ends; ``.npz``
files are kept in memory and written (atomically) on :meth:`Recorder.close`.
Use the recorder as a context manager so every exit path closes it.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np

from .errors import RecordingError

COLUMNS: tuple[str, ...] = ("t", "y", "v", "p_A", "p_B", "z", "u_cmd", "u_applied", "w_v")
_INT_COLUMNS = frozenset({"u_cmd", "u_applied"})
SUFFIXES = (".csv", ".npz")


class Recorder:
    """Writes ground-truth rows to ``path`` (.csv streamed, .npz on close)."""

    def __init__(self, path: str | os.PathLike, columns: Sequence[str] = COLUMNS,
                 flush_every: int = 1) -> None:
        self.path = Path(path)
        self.columns = tuple(columns)
        self.suffix = self.path.suffix.lower()
        if self.suffix not in SUFFIXES:
            raise RecordingError(f"{self.path}: recording must end in .csv or .npz")
        if flush_every < 1:
            raise RecordingError(f"flush_every: must be >= 1, got {flush_every!r}")
        self.flush_every = flush_every
        self.rows = 0
        self._int = [c in _INT_COLUMNS for c in self.columns]
        self._buffer: list[tuple] = []
        self._fh = None
        self.closed = False
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            if self.suffix == ".csv":
                self._fh = open(self.path, "w", newline="")
                self._fh.write(",".join(self.columns) + "\n")
                self._fh.flush()
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot write recording: {exc}") from None

    def write(self, row: Sequence[float]) -> None:
        """Append one row (values in the order of ``columns``)."""
        if self.closed:
            raise RecordingError(f"{self.path}: recorder is closed")
        if len(row) != len(self.columns):
            raise RecordingError(f"{self.path}: row has {len(row)} values, expected {len(self.columns)}")
        self.rows += 1
        if self._fh is None:
            self._buffer.append(tuple(row))
            return
        self._fh.write(",".join(str(int(v)) if is_int else repr(float(v))
                                for v, is_int in zip(row, self._int)) + "\n")
        if self.rows % self.flush_every == 0:
            self._fh.flush()

    def flush(self) -> None:
        if self._fh is not None and not self._fh.closed:
            self._fh.flush()

    def close(self) -> None:
        """Flush and close (idempotent); an .npz file is written now."""
        if self.closed:
            return
        self.closed = True
        if self._fh is not None:
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self._fh.close()
            return
        data = np.array(self._buffer, dtype=np.float64).reshape(-1, len(self.columns))
        arrays = {c: (data[:, i].astype(np.int64) if self._int[i] else data[:, i])
                  for i, c in enumerate(self.columns)}
        tmp = self.path.with_name(self.path.name + ".part")
        try:
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)
            os.replace(tmp, self.path)
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot write recording: {exc}") from None

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


def load_recording(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a recording back as ``{column: array}`` (.csv or .npz)."""
    path = Path(path)
    suffix = path.suffix.lower()
    try:
        if suffix == ".npz":
            with np.load(path) as data:
                return {k: data[k] for k in data.files}
        if suffix == ".csv":
            with open(path) as fh:
                header = fh.readline().strip().split(",")
                if not header or header == [""]:
                    raise RecordingError(f"{path}: empty recording (no header)")
                table = np.loadtxt(fh, delimiter=",", ndmin=2)
            if table.size == 0:
                table = table.reshape(0, len(header))
            if table.shape[1] != len(header):
                raise RecordingError(f"{path}: {table.shape[1]} columns, header names {len(header)}")
            return {c: (table[:, i].astype(np.int64) if c in _INT_COLUMNS else table[:, i])
                    for i, c in enumerate(header)}
    except FileNotFoundError:
        raise RecordingError(f"{path}: recording not found") from None
    except (OSError, ValueError) as exc:
        raise RecordingError(f"{path}: cannot read recording: {exc}") from None
    raise RecordingError(f"{path}: recording must end in .csv or .npz")
