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

Rows are collected in memory and committed to the file every ``flush_every``
rows and on :meth:`CycleLog.close` (every exit path of the loop closes it)
through :class:`runtime.logs.CommitFile`: a crash loses at most the rows since
the last commit (100 cycles = 1 s by default), every line on disk is complete,
and a write that fails (a full disk) drops and counts the pending rows
(``dropped``, a warning on the first failure) instead of raising into the
control loop; writing resumes when space is back. When a file reaches
``max_bytes`` it is renamed ``<stem>.1<suffix>`` (older ones shift to .2, ...;
at most ``backups`` are kept) and a new file with the header is started, so
every file is self-contained. :func:`load_cycle_record` reads the whole
rotated set back in chronological order; a malformed file is a
:class:`runtime.errors.RecordError` naming the file and line (an incomplete
last line, as a crash can leave it, is skipped with a warning).
"""
from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any, Iterable, NamedTuple, Sequence

import numpy as np

from .errors import RecordError
from .logs import CommitFile, WriteFaults, rotate, rotated_files

__all__ = ["COLUMNS", "INTEGER_COLUMNS", "CycleRow", "CycleLog", "load_cycle_record", "load_csv_record",
           "rotated_files", "record_gaps", "PREDICTED_STATE_COLUMNS", "MEASURED_STATE_COLUMNS",
           "controller_state"]

log = logging.getLogger(__name__)

COLUMNS: tuple[str, ...] = (
    "cycle", "t", "wall", "trigger", "y", "e", "v", "p_A", "p_B", "r", "leaf", "depth", "u",
    "clamped", "feasible", "mode", "faults", "compute_us", "latency_ms", "period_ms",
    "deadline_miss", "lost", "y_pred", "e_pred", "v_pred", "p_A_pred",
)
#: The columns of the state the controller was given when the delay compensation was on.
PREDICTED_STATE_COLUMNS: tuple[str, ...] = ("e_pred", "v_pred", "p_A_pred", "r")
#: The columns of the measured extended state.
MEASURED_STATE_COLUMNS: tuple[str, ...] = ("e", "v", "p_A", "r")
#: Columns a record of an older version may lack (written before the delay compensation).
_OPTIONAL_COLUMNS = frozenset({"y_pred", "e_pred", "v_pred", "p_A_pred"})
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


class CycleLog(WriteFaults):
    """Writes cycle rows to ``path`` (CSV) with size-based rotation; never raises once open.

    :param path: file name of the current file (``.csv``).
    :param max_bytes: rotate when the current file reaches this size.
    :param backups: rotated files kept (0: none; the current file restarts empty).
    :param flush_every: commit the rows to the file every this many rows.
    :param columns: the column names (default :data:`COLUMNS`).
    :param integer: the columns written as integers (default :data:`INTEGER_COLUMNS`).

    ``rows`` counts the rows given, ``written`` those on disk, ``dropped`` those lost to
    write errors (``last_error``); ``complete`` is False once any was dropped. Raises
    ``OSError`` only when the first file cannot be created.
    """

    what, unit = "the record", "rows"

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
        self.written = 0
        self.rotations = 0
        self.closed = False
        self._init_faults()
        self._need_rotate = False
        self._since_flush = 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: CommitFile | None = None
        self._open()

    def _open(self) -> None:
        f = CommitFile(self.path)
        f.write(self._header)
        try:
            f.commit()
        except OSError:
            f.close()
            raise
        self._fh = f

    def write(self, row: Sequence[float]) -> None:
        """Append one row in the order of ``columns`` (ints for the integer columns)."""
        if self.closed:
            return
        try:
            line = ",".join(str(int(value)) if is_int else _fmt(value)
                            for value, is_int in zip(row, self._int)) + "\n"
        except (TypeError, ValueError, OverflowError) as exc:   # a NaN in an integer column ...
            self._error(exc, 1)
            return
        self.rows += 1
        self._since_flush += 1
        fh = self._fh
        if fh is None:                       # no file (a rotation failed): retry now and then
            self.dropped += 1
            if self._since_flush >= self.flush_every:
                self._since_flush = 0
                self._reopen()
            return
        fh.write(line)
        if self._since_flush >= self.flush_every or fh.committed + fh.pending >= self.max_bytes:
            self.flush()

    def write_many(self, rows: Iterable[Sequence[float]]) -> None:
        """Append several rows."""
        for row in rows:
            self.write(row)

    def flush(self) -> None:
        """Commit the pending rows to the file (a failure drops and counts them)."""
        n, self._since_flush = self._since_flush, 0
        fh = self._fh
        if self.closed or fh is None or fh.closed:
            return
        try:
            wrote = fh.commit()
        except OSError as exc:
            self._error(exc, n)
            return
        self.written += n
        self._written(wrote)
        if fh.committed >= self.max_bytes:
            self._rotate()

    def _rotate(self) -> None:
        self._need_rotate = True
        self._reopen()

    def _reopen(self) -> None:
        try:
            if self._need_rotate:
                if self._fh is not None:
                    fh, self._fh = self._fh, None
                    fh.close()
                rotate(self.path, self.backups)
                self.rotations += 1
                self._need_rotate = False
            self._open()
        except OSError as exc:
            self._fh = None
            self._error(exc, 0)

    def close(self) -> None:
        """Commit, fsync and close (idempotent; never raises)."""
        if self.closed:
            return
        self.flush()
        self.closed = True
        fh, self._fh = self._fh, None
        if fh is not None:
            try:
                fh.close()
            except OSError as exc:
                self._error(exc, 0)

    def stats(self) -> dict[str, Any]:
        """Counters for a run summary (JSON-able)."""
        return {"path": str(self.path), "rows": self.rows, "written": self.written, "dropped": self.dropped,
                "write_errors": self.write_errors, "rotations": self.rotations,
                "files": len(rotated_files(self.path)), "complete": self.complete,
                "last_error": self.last_error}

    def __enter__(self) -> "CycleLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _read_csv_file(f: Path, header: list[str] | None) -> tuple[list[str], list[list[float]]]:
    """(header, rows) of one CSV file; RecordError for anything malformed but a torn last line."""
    try:
        text = f.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise RecordError(f"{f}: not a text record (byte {exc.start} is not UTF-8)") from None
    except OSError as exc:
        raise RecordError(f"{f}: cannot read: {exc.strerror or exc}") from None
    lines = text.split("\n")
    torn = lines[-1] != ""                  # no newline at the end: the last line may be cut
    if len(lines) < 2:
        raise RecordError(f"{f}: no header line of column names (the file ends inside it: "
                          f"{lines[0][:60]!r})")
    cols = lines[0].strip().split(",") if lines[0].strip() else []
    if not cols or not all(c and c.replace("_", "").isalnum() for c in cols):
        raise RecordError(f"{f}: no header line of column names (got {lines[0][:60]!r})")
    if header is not None and cols != header:
        raise RecordError(f"{f}: header differs from the rest of the record")
    rows: list[list[float]] = []
    body = lines[1:]
    for k, ln in enumerate(body):
        if not ln:
            continue
        values = ln.split(",")
        last = k == len(body) - 1
        try:
            if len(values) != len(cols):
                raise ValueError(f"{len(values)} values, the header names {len(cols)}")
            rows.append([float(v) for v in values])
        except ValueError as exc:
            if last and torn:
                log.warning("%s: line %d is incomplete (the run was killed?): skipped", f, k + 2)
                continue
            raise RecordError(f"{f}: line {k + 2}: {exc}") from None
    return cols, rows


def load_csv_record(path: str | os.PathLike, what: str = "record") -> dict[str, np.ndarray]:
    """All rows of a (rotated) CSV log as ``{column: float array}``, oldest file first.

    ``RecordError`` (one line: file, line, what is wrong) for a missing or malformed file.
    """
    files = rotated_files(path)
    if not files:
        raise RecordError(f"{path}: no {what}")
    header: list[str] | None = None
    chunks: list[list[float]] = []
    for f in files:
        header, rows = _read_csv_file(f, header)
        chunks.extend(rows)
    assert header is not None
    arr = np.array(chunks, dtype=float).reshape(-1, len(header))
    return {name: arr[:, i] for i, name in enumerate(header)}


def load_cycle_record(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """All rows of a (rotated) cycle record as ``{column: array}`` (float; ints exact)."""
    rec = load_csv_record(path, "cycle record")
    missing = [c for c in COLUMNS if c not in rec and c not in _OPTIONAL_COLUMNS]
    if missing:
        raise RecordError(f"{path}: not a cycle record (no column {', '.join(missing[:5])}"
                          f"{' ...' if len(missing) > 5 else ''})")
    return rec


def record_gaps(record: dict[str, np.ndarray]) -> dict[str, int]:
    """What a cycle record misses: ``first_cycle`` (> 0: older rotated files are gone,
    ``backups`` exceeded) and ``missing_cycles`` (cycle numbers absent between the first and the
    last row: rows dropped by write errors)."""
    cyc = np.asarray(record.get("cycle", ()), dtype=float)
    cyc = cyc[np.isfinite(cyc)]
    if not cyc.size:
        return {"first_cycle": 0, "missing_cycles": 0}
    first, last = int(cyc.min()), int(cyc.max())
    return {"first_cycle": first, "missing_cycles": int(last - first + 1 - np.unique(cyc).size)}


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
