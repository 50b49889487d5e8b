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
``r_N``            only in the record of a problem with ``[problem] preview``
                   (:func:`columns`, after ``r``): the previewed reference the
                   controller got as the 5th entry of x~ (r itself on a fallback)
``y_pred e_pred``  with valve-delay compensation (``[predictor]``): the state
``v_pred p_A_pred``  predicted over the delay with the command in flight, and
                   e = r - y_pred (saturated); the controller got
                   x~ = [e_pred, v_pred, p_A_pred, r]. NaN without compensation
                   (then it got [e, v, p_A, r])
=================  ==========================================================

Metrics and costs use the measured columns (``y``, ``p_A``); the state the
controller decided on is :func:`controller_state` of a row set (with ``r_N``
where the record has the column). The column set of a record without preview is
:data:`COLUMNS`, unchanged by preview, so such files stay as they were.

The loop makes one :data:`CycleRow` per cycle, a ``NamedTuple`` generated
from :data:`COLUMNS` (so ``row.mode``, never a position). :class:`CycleLog`
writes rows of any column list (``columns``): a recorder that adds columns of
its own (e.g. ground truth joined to the cycles) uses the same writer.

The file mechanics are the logging layer's (:class:`qempc.logfiles.CsvLog`, shared
with the plant's ``truth.csv``). Rows are collected in memory and committed to the
file every ``flush_every`` rows and on :meth:`CycleLog.close` (every exit path of the
loop closes it): a crash loses at most the rows since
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

import functools
import os
from typing import Iterable, NamedTuple, Sequence

import numpy as np

from qempc.logfiles import CsvLog, LogReadError, load_csv_record

from .errors import RecordError

__all__ = ["COLUMNS", "INTEGER_COLUMNS", "CycleRow", "CycleLog", "load_cycle_record", "record_gaps",
           "check_record_order",
           "PREDICTED_STATE_COLUMNS", "MEASURED_STATE_COLUMNS", "controller_state", "PREVIEW_COLUMN",
           "columns", "row_type", "PreviewCycleRow", "trajectory_columns"]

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

#: The column of the previewed reference r_N (records of a problem with preview only; after ``r``).
PREVIEW_COLUMN = "r_N"


def trajectory_columns(points: int) -> tuple[str, ...]:
    """The columns of a trajectory preview's r_1..r_N (after ``r``).

    >>> trajectory_columns(3)
    ('r_1', 'r_2', 'r_3')
    """
    return tuple(f"r_{k}" for k in range(1, points + 1))


def columns(preview: bool = False, points: int = 0) -> tuple[str, ...]:
    """The columns of the record: :data:`COLUMNS`, with :data:`PREVIEW_COLUMN` after ``r`` when
    the problem has reference preview, or r_1..r_N there for a trajectory preview of ``points``.

    >>> columns(True)[columns(True).index("r") + 1]
    'r_N'
    >>> columns(True, 2)[9:12]
    ('r', 'r_1', 'r_2')
    >>> columns() == COLUMNS
    True
    """
    if not preview:
        return COLUMNS
    i = COLUMNS.index("r") + 1
    extra = trajectory_columns(points) if points else (PREVIEW_COLUMN,)
    return COLUMNS[:i] + extra + COLUMNS[i:]


def _row_type(name: str, names: Sequence[str]) -> type:
    return NamedTuple(name, [(n, int if n in INTEGER_COLUMNS else float) for n in names])


#: One cycle of the record: fields named and ordered as :data:`COLUMNS`.
CycleRow = _row_type("CycleRow", COLUMNS)
CycleRow.__doc__ = "One row of the cycle record (fields: :data:`COLUMNS`; SI units, NaN where not available)."
#: One cycle of the record of a problem with preview: fields ``columns(True)``.
PreviewCycleRow = _row_type("PreviewCycleRow", columns(True))
PreviewCycleRow.__doc__ = "One row of the cycle record with preview (fields: ``columns(True)``, r_N after r)."


@functools.cache
def row_type(preview: bool = False, points: int = 0) -> type:
    """:data:`CycleRow`, :data:`PreviewCycleRow` for a problem with reference preview, or the row
    with r_1..r_N for a trajectory preview of ``points``."""
    if points:
        return _row_type("TrajectoryCycleRow", columns(True, points))
    return PreviewCycleRow if preview else CycleRow


class CycleLog(CsvLog):
    """The cycle record: a :class:`qempc.logfiles.CsvLog` of :data:`COLUMNS` (rotated, crash-safe).

    :param path: file name of the current file (``.csv``).
    :param max_bytes: rotate when the current file reaches this size (``[log] max_bytes``).
    :param backups: rotated files kept (``[log] backups``).
    :param flush_every: commit every this many rows (``[log] flush_every``).
    :param columns: the column names (default :data:`COLUMNS`; a recorder adding columns of its
        own passes its list).
    :param integer: the columns written as integers (default :data:`INTEGER_COLUMNS`).
    """

    def __init__(self, path: str | os.PathLike, max_bytes: int = 50_000_000, backups: int = 20,
                 flush_every: int = 100, *, columns: Sequence[str] = COLUMNS,
                 integer: Iterable[str] = INTEGER_COLUMNS) -> None:
        super().__init__(path, columns, integer, max_bytes=max_bytes, backups=backups,
                         flush_every=flush_every)


def load_cycle_record(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """All rows of a (rotated) cycle record as ``{column: array}`` (float; ints exact).

    :raises runtime.errors.RecordError: a missing or malformed file, or one without the columns.
    """
    try:
        rec = load_csv_record(path, "cycle record")
    except LogReadError as exc:
        raise RecordError(str(exc)) from exc
    missing = [c for c in COLUMNS if c not in rec and c not in _OPTIONAL_COLUMNS]
    if missing:
        raise RecordError(f"{path}: not a cycle record (no column {', '.join(missing[:5])}"
                          f"{' ...' if len(missing) > 5 else ''})")
    return rec


def record_gaps(record: dict[str, np.ndarray]) -> dict[str, int]:
    """What a cycle record misses: ``first_cycle`` (> 0: older rotated files are gone,
    ``backups`` exceeded) and ``missing_cycles`` (cycle numbers absent between the first and the
    last row: rows dropped by write errors); and what it has too much of: ``duplicate_cycles``
    (rows whose cycle number came before) and ``out_of_order`` (rows whose cycle number is not
    above the previous row's: a concatenated or reordered record, :func:`check_record_order`).

    >>> record_gaps({"cycle": np.array([0, 1, 2, 0, 1, 2])})
    {'first_cycle': 0, 'missing_cycles': 0, 'duplicate_cycles': 3, 'out_of_order': 1}
    """
    cyc = np.asarray(record.get("cycle", ()), dtype=float)
    cyc = cyc[np.isfinite(cyc)]
    if not cyc.size:
        return {"first_cycle": 0, "missing_cycles": 0, "duplicate_cycles": 0, "out_of_order": 0}
    first, last = int(cyc.min()), int(cyc.max())
    unique = int(np.unique(cyc).size)
    return {"first_cycle": first, "missing_cycles": int(last - first + 1 - unique),
            "duplicate_cycles": int(cyc.size - unique), "out_of_order": int(np.sum(np.diff(cyc) <= 0))}


def check_record_order(record: dict[str, np.ndarray], source: str | os.PathLike = "<record>") -> None:
    """Refuse a cycle record whose cycle numbers repeat or go back (the loop numbers its cycles
    0, 1, 2, ... and every rotated file follows the one before): the rows of two runs, or of one
    run reordered, would count every cycle, switch and violation twice.

    >>> check_record_order({"cycle": np.array([0, 1, 2, 0, 1])}, "cycles.csv")
    Traceback (most recent call last):
    ...
    runtime.errors.RecordError: cycles.csv: cycle numbers go back at row 4 (cycle 0 after 2): 2 rows repeat a cycle, 1 step back; the record holds more than one run or is out of order

    :raises runtime.errors.RecordError: naming the first row where the numbers go back and the counts
    """
    cyc = np.asarray(record.get("cycle", ()), dtype=float)
    cyc = cyc[np.isfinite(cyc)]
    back = np.flatnonzero(np.diff(cyc) <= 0)
    if back.size:
        gaps = record_gaps(record)
        i = int(back[0]) + 1
        raise RecordError(f"{source}: cycle numbers go back at row {i + 1} (cycle {int(cyc[i])} after "
                          f"{int(cyc[i - 1])}): {gaps['duplicate_cycles']} rows repeat a cycle, "
                          f"{gaps['out_of_order']} step{'s' if gaps['out_of_order'] != 1 else ''} back; "
                          "the record holds more than one run or is out of order")


def controller_state(record: dict[str, np.ndarray]) -> np.ndarray:
    """The x~ = [e, v, p_A, r] each cycle's controller was given, shape (n, 4); with the column
    ``r_N`` (a problem with preview) x~ = [e, v, p_A, r, dr] with dr = r_N - r, shape (n, 5).

    The predicted state (``e_pred, v_pred, p_A_pred, r``) where the record has it
    (finite ``e_pred``), else the measured one (``e, v, p_A, r``; also for records
    written before the prediction columns existed).
    """
    measured = np.column_stack([np.asarray(record[c], dtype=float) for c in MEASURED_STATE_COLUMNS])
    if "e_pred" in record:
        pred = np.column_stack([np.asarray(record[c], dtype=float) for c in PREDICTED_STATE_COLUMNS])
        use = np.isfinite(pred[:, 0])
        measured[use] = pred[use]
    if PREVIEW_COLUMN in record:
        dr = np.asarray(record[PREVIEW_COLUMN], dtype=float) - measured[:, 3]
        measured = np.column_stack([measured, dr])
    elif "r_1" in record:                    # a trajectory preview: dr_k = r_k - r
        names = [c for c in trajectory_columns(len(record)) if c in record]
        dr = [np.asarray(record[c], dtype=float) - measured[:, 3] for c in names]
        measured = np.column_stack([measured] + dr)
    return measured
