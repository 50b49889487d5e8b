"""Per-cycle record of the control loop: one CSV row per cycle, size-based rotation.

Columns (:data:`COLUMNS`; SI units, NaN where not available):

=================  ==========================================================
``cycle``          cycle index (0, 1, ...)
``t``              loop clock at the cycle start, seconds since the loop started
``wall``           wall-clock time (``time.time()``) at the cycle start
``trigger``        1: triggered by a position frame, 0: run by the deadline watchdog
``y``              measured position [m]
``e v p_A r``      the measured extended state x~: e = r - y (saturated), the
                   velocity estimate, the measured p_A, the reference
``p_B``            measured chamber B pressure [Pa]
``leaf depth``     leaf evaluated (-1: none) and comparisons made
``u``              valve command sent (1 VENT, 2 HOLD, 3 FILL)
``clamped``        x~ had to be clamped into the tree's box
``feasible``       the leaf is feasible
``mode faults``    ControllerStatus Mode and FaultBits of the cycle
``compute_us``     state build + lookup time [us]
``latency_ms``     trigger frame receive timestamp -> valve frame sent [ms]
``period_ms``      time since the previous cycle start [ms]
``deadline_miss``  1 if this cycle missed its reaction deadline
``lost``           position frames lost (AliveCounter jumps) since the previous cycle
``y_pred e_pred``  with valve-delay compensation (``[predictor]``): the state
``v_pred p_A_pred``  predicted over the delay with the command in flight, and
                   e = r - y_pred (saturated); the controller got
                   x~ = [e_pred, v_pred, p_A_pred, r]. NaN without compensation
                   (then it got [e, v, p_A, r])
=================  ==========================================================

Metrics and costs use the measured columns (``y``, ``p_A``); the state the
controller decided on is :func:`controller_state` of a row set.

The loop makes one :data:`CycleRow` per cycle, a ``NamedTuple`` generated
from :data:`COLUMNS` (so ``row.mode``, never a position). :class:`CycleLog`
writes rows of any column list (``columns``): a recorder that adds columns of
its own (e.g. ground truth joined to the cycles) uses the same writer.

Rows are buffered by the file object and flushed every ``flush_every`` rows
and on :meth:`CycleLog.close` (every exit path of the loop closes it), so no
row is lost on exit, on an error or on Ctrl-C. When a file reaches
``max_bytes`` it is renamed ``<stem>.1<suffix>`` (older ones shift to .2, ...;
at most ``backups`` are kept) and a new file with the header is started, so
every file is self-contained. :func:`load_cycle_record` reads the whole
rotated set back in chronological order.
"""
from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Iterable, NamedTuple, Sequence

import numpy as np

__all__ = ["COLUMNS", "INTEGER_COLUMNS", "CycleRow", "CycleLog", "load_cycle_record", "rotated_files",
           "PREDICTED_STATE_COLUMNS", "MEASURED_STATE_COLUMNS", "controller_state"]

COLUMNS: tuple[str, ...] = (
    "cycle", "t", "wall", "trigger", "y", "e", "v", "p_A", "p_B", "r", "leaf", "depth", "u",
    "clamped", "feasible", "mode", "faults", "compute_us", "latency_ms", "period_ms",
    "deadline_miss", "lost", "y_pred", "e_pred", "v_pred", "p_A_pred",
)
#: The columns of the state the controller was given when the delay compensation was on.
PREDICTED_STATE_COLUMNS: tuple[str, ...] = ("e_pred", "v_pred", "p_A_pred", "r")
#: The columns of the measured extended state.
MEASURED_STATE_COLUMNS: tuple[str, ...] = ("e", "v", "p_A", "r")
#: Columns written as integers.
INTEGER_COLUMNS = frozenset({"cycle", "trigger", "leaf", "depth", "u", "clamped", "feasible", "mode",
                             "faults", "deadline_miss", "lost"})

#: One cycle of the record: fields named and ordered as :data:`COLUMNS`.
CycleRow = NamedTuple("CycleRow", [(name, int if name in INTEGER_COLUMNS else float) for name in COLUMNS])
CycleRow.__doc__ = "One row of the cycle record (fields: :data:`COLUMNS`; SI units, NaN where not available)."


def _fmt(value: float) -> str:
    if value != value:  # NaN
        return "nan"
    return repr(float(value))


class CycleLog:
    """Writes cycle rows to ``path`` (CSV) with size-based rotation.

    :param path: file name of the current file (``.csv``).
    :param max_bytes: rotate when the current file reaches this size.
    :param backups: rotated files kept (0: none; the current file restarts empty).
    :param flush_every: flush the file every this many rows.
    :param columns: the column names (default :data:`COLUMNS`).
    :param integer: the columns written as integers (default :data:`INTEGER_COLUMNS`).
    """

    def __init__(self, path: str | os.PathLike, max_bytes: int = 50_000_000, backups: int = 20,
                 flush_every: int = 100, *, columns: Sequence[str] = COLUMNS,
                 integer: Iterable[str] = INTEGER_COLUMNS) -> None:
        self.path = Path(path)
        self.columns = tuple(columns)
        self._int = [name in frozenset(integer) for name in self.columns]
        self._header = ",".join(self.columns) + "\n"
        self.max_bytes = int(max_bytes)
        self.backups = int(backups)
        self.flush_every = max(1, int(flush_every))
        self.rows = 0
        self.rotations = 0
        self.closed = False
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "w", newline="", buffering=1 << 16)
        self._fh.write(self._header)
        self._bytes = len(self._header)
        self._since_flush = 0

    def write(self, row: Sequence[float]) -> None:
        """Append one row in the order of ``columns`` (ints for the integer columns)."""
        if self.closed:
            return
        line = ",".join(str(int(value)) if is_int else _fmt(value)
                        for value, is_int in zip(row, self._int)) + "\n"
        self._fh.write(line)
        self._bytes += len(line)
        self.rows += 1
        self._since_flush += 1
        if self._since_flush >= self.flush_every:
            self.flush()
        if self._bytes >= self.max_bytes:
            self._rotate()

    def write_many(self, rows: Iterable[Sequence[float]]) -> None:
        """Append several rows."""
        for row in rows:
            self.write(row)

    def flush(self) -> None:
        """Flush the current file."""
        if not self.closed and not self._fh.closed:
            self._fh.flush()
        self._since_flush = 0

    def _rotated(self, i: int) -> Path:
        return self.path.with_name(f"{self.path.stem}.{i}{self.path.suffix}")

    def _rotate(self) -> None:
        self._fh.flush()
        self._fh.close()
        if self.backups > 0:
            oldest = self._rotated(self.backups)
            if oldest.exists():
                oldest.unlink()
            for i in range(self.backups - 1, 0, -1):
                src = self._rotated(i)
                if src.exists():
                    os.replace(src, self._rotated(i + 1))
            os.replace(self.path, self._rotated(1))
        self.rotations += 1
        self._fh = open(self.path, "w", newline="", buffering=1 << 16)
        self._fh.write(self._header)
        self._bytes = len(self._header)

    def close(self) -> None:
        """Flush and close (idempotent)."""
        if self.closed:
            return
        try:
            self._fh.flush()
            os.fsync(self._fh.fileno())
        except (OSError, ValueError):
            pass
        finally:
            self._fh.close()
            self.closed = True

    def __enter__(self) -> "CycleLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def rotated_files(path: str | os.PathLike) -> list[Path]:
    """The files of a rotated record, oldest first (``stem.N.csv`` ... ``stem.1.csv``, ``stem.csv``)."""
    path = Path(path)
    pattern = re.compile(re.escape(path.stem) + r"\.(\d+)" + re.escape(path.suffix) + "$")
    rotated = []
    if path.parent.exists():
        for p in path.parent.iterdir():
            m = pattern.match(p.name)
            if m:
                rotated.append((int(m.group(1)), p))
    files = [p for _, p in sorted(rotated, reverse=True)]
    if path.exists():
        files.append(path)
    return files


def load_cycle_record(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """All rows of a (rotated) cycle record as ``{column: array}`` (float; ints exact)."""
    files = rotated_files(path)
    if not files:
        raise FileNotFoundError(f"{path}: no cycle record")
    chunks: list[np.ndarray] = []
    header = None
    for f in files:
        with open(f, newline="") as fh:
            first = fh.readline().strip()
            cols = first.split(",")
            if header is None:
                header = cols
            elif cols != header:
                raise ValueError(f"{f}: header differs from the rest of the record")
            lines = [ln for ln in fh.read().splitlines() if ln]
        if lines:
            data = np.array([[float(v) for v in ln.split(",")] for ln in lines], dtype=float)
            chunks.append(data)
    assert header is not None
    arr = np.vstack(chunks) if chunks else np.empty((0, len(header)))
    return {name: arr[:, i] for i, name in enumerate(header)}


def controller_state(record: dict[str, np.ndarray]) -> np.ndarray:
    """The x~ = [e, v, p_A, r] each cycle's controller was given, shape (n, 4).

    The predicted state (``e_pred, v_pred, p_A_pred, r``) where the record has it
    (finite ``e_pred``), else the measured one (``e, v, p_A, r``; also for records
    written before the prediction columns existed).
    """
    measured = np.column_stack([np.asarray(record[c], dtype=float) for c in MEASURED_STATE_COLUMNS])
    if "e_pred" not in record:
        return measured
    pred = np.column_stack([np.asarray(record[c], dtype=float) for c in PREDICTED_STATE_COLUMNS])
    use = np.isfinite(pred[:, 0])
    measured[use] = pred[use]
    return measured
