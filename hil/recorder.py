"""The bench's cycle record (``cycles.csv``): the loop's rows joined with the plant's ground truth.

The runtime's cycle record (:data:`runtime.cyclelog.COLUMNS`) knows nothing of
the plant. On the bench the plant also publishes ``PlantTruth`` (true
velocity, applied valve) each sample; :class:`BenchCycleLog` sees every frame
the loop receives (the loop's ``frame_tap``) and writes each triggered cycle's
row with the ``PlantTruth`` values of the *same* sample appended
(:data:`TRUTH_COLUMNS`: ``v_true`` [m/s], ``u_applied``; NaN / -1 for
watchdog cycles and when the plant sends no truth) to ``cycles.csv`` (a
:class:`runtime.cyclelog.CycleLog` with :data:`COLUMNS`). When the truth frame of a
sample arrives after its cycle ran (a real bus), the row waits for it until
the next sample's position frame, the next row or :meth:`BenchCycleLog.close`.
Its :meth:`BenchCycleLog.velocity` is the loop's ``velocity_source`` of a
``--velocity truth`` run.

The plant's 1 kHz ground truth (``truth.csv``) has one writer and one reader, the
plant's own (:class:`plant_emulator.recorder.Recorder`,
:func:`plant_emulator.recorder.load_recording`).

:func:`load_run` reads a run directory back: ``cycles.csv`` (this record) and
``truth.csv``, each with all its rotated files in order. Rotated files that were deleted
(more than ``backups``) are not there to count: :func:`hil.metrics.compute_metrics`
says so (``record_complete``, ``cycles_missing``). What the files cannot say themselves,
rows cut off at the end, :func:`check_against_summary` finds from the run's ``summary.json``
(the rows the run gave its record); a record whose cycle numbers repeat or go back (two runs
concatenated, reordered rows) is refused (:func:`runtime.cyclelog.check_record_order`).
"""
from __future__ import annotations

import json
import logging
import math
import os
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from dbc.codec import DecodedFrame
from plant_emulator.recorder import load_recording
from qempc.logsinks import LogSink
from qempc.tomlconf import read_text
from runtime.contract import POSITION
from runtime.cyclelog import COLUMNS as LOOP_COLUMNS
from runtime.cyclelog import INTEGER_COLUMNS as LOOP_INTEGER_COLUMNS
from runtime.cyclelog import CycleLog, check_record_order, load_cycle_record, record_gaps
from runtime.cyclelog import columns as loop_columns

from .errors import HilError

__all__ = ["TRUTH", "TRUTH_COLUMNS", "COLUMNS", "BenchCycleLog", "load_run", "summary_rows", "check_against_summary"]

log = logging.getLogger(__name__)

#: The plant's ground-truth message (test bench only).
TRUTH = "PlantTruth"
#: Columns appended to the loop's record.
TRUTH_COLUMNS: tuple[str, ...] = ("v_true", "u_applied")
#: The columns of a bench run's ``cycles.csv``.
COLUMNS: tuple[str, ...] = LOOP_COLUMNS + TRUTH_COLUMNS
_NO_TRUTH = (math.nan, -1)
_TRIGGER = LOOP_COLUMNS.index("trigger")


def _truth_values(frame: Optional[DecodedFrame]) -> tuple[float, int]:
    if frame is None:
        return _NO_TRUTH
    s = frame.signals
    return float(s.get("Velocity", math.nan)), int(s.get("AppliedValve", -1))


class BenchCycleLog(LogSink):
    """The bench's ``cycles.csv``: a record sink of the control loop that joins ``PlantTruth``
    to each triggered cycle (module docstring).

    :param path: the ``cycles.csv`` to write (a :class:`runtime.cyclelog.CycleLog`
        with :data:`COLUMNS`; rotation arguments as there).
    :param preview: the problem has reference preview (``r_N`` after ``r``).
    :param points: a trajectory preview's N (``r_1 .. r_N`` after ``r`` instead of ``r_N``).

    ``fault`` and ``complete`` are the file's; its counters are the rig's to report
    (:meth:`hil.rig.Rig.log_stats`), so :meth:`stats` gives none to the loop.
    """

    def __init__(self, path: str | os.PathLike, max_bytes: int = 50_000_000, backups: int = 20,
                 flush_every: int = 100, *, preview: bool = False, points: int = 0) -> None:
        self.log = CycleLog(path, max_bytes, backups, flush_every,
                            columns=loop_columns(preview, points) + TRUTH_COLUMNS,
                            integer=LOOP_INTEGER_COLUMNS | {"u_applied"})
        self._pending: Optional[Sequence[float]] = None   # a row waiting for its truth frame
        self._slot: Optional[DecodedFrame] = None          # a truth frame waiting for its row
        self._latest: Optional[DecodedFrame] = None        # the latest truth frame seen

    # the loop's hooks -----------------------------------------------------
    def observe(self, frame: DecodedFrame) -> None:
        """``frame_tap``: a new position frame starts a sample; a truth frame completes one."""
        if frame.name == POSITION:
            self._slot = None
            self._flush()
        elif frame.name == TRUTH:
            self._latest = frame
            if self._pending is not None:
                self._write(self._pending, frame)
                self._pending = None
            else:
                self._slot = frame

    def velocity(self) -> Optional[float]:
        """``velocity_source``: the latest ``PlantTruth.Velocity`` (None before the first)."""
        return None if self._latest is None else self._latest.signals["Velocity"]

    # the record sink -------------------------------------------------------
    def write(self, row: Sequence[float]) -> None:
        """A cycle row of the loop (written now, or when its sample's truth frame comes)."""
        self._flush()
        if not row[_TRIGGER]:
            self._write(row, None)
        elif self._slot is None and self._latest is not None:
            self._pending = row
        else:
            self._write(row, self._slot)
            self._slot = None

    def close(self) -> None:
        """Write a row still waiting (without truth), flush and close the file."""
        self._flush()
        self.log.close()

    @property
    def fault(self) -> bool:
        """Writing ``cycles.csv`` fails at the moment."""
        return self.log.fault

    @property
    def complete(self) -> bool:  # type: ignore[override]
        """Every row given is on disk."""
        return self.log.complete

    def _flush(self) -> None:
        if self._pending is not None:
            self._write(self._pending, None)
            self._pending = None

    def _write(self, row: Sequence[float], truth: Optional[DecodedFrame]) -> None:
        self.log.write(tuple(row) + _truth_values(truth))


def load_run(run_dir: str | os.PathLike, truth: str | os.PathLike | None = None
             ) -> tuple[dict[str, np.ndarray], Optional[dict[str, np.ndarray]]]:
    """(cycle record, truth recording or None) of a run directory (``truth``: another recording),
    each with all its rotated files.

    :raises runtime.errors.RecordError: a missing or malformed ``cycles.csv``.
    :raises plant_emulator.errors.RecordingError: a malformed truth recording.
    """
    run_dir = Path(run_dir)
    cycles = load_cycle_record(run_dir / "cycles.csv")
    truth_path = Path(truth) if truth is not None else run_dir / "truth.csv"
    return cycles, (load_recording(truth_path) if truth_path.exists() else None)


def summary_rows(run_dir: str | os.PathLike) -> Optional[int]:
    """The rows the run gave its cycle record (``summary.json``: ``logs.cycles.rows``), or None
    when the directory has no summary (a vehicle's record) or it does not say.

    :raises hil.errors.HilError: a ``summary.json`` that is too large, not UTF-8 or not JSON
    """
    path = Path(run_dir) / "summary.json"
    if not path.exists():
        return None
    text = read_text(path, "run summary", HilError, max_bytes=2 ** 24)
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise HilError(f"{path}: not a run summary (invalid JSON: {exc})") from exc
    rows = data.get("logs", {}).get("cycles", {}).get("rows") if isinstance(data, dict) and \
        isinstance(data.get("logs"), dict) and isinstance(data["logs"].get("cycles"), dict) else None
    return rows if isinstance(rows, int) and not isinstance(rows, bool) and rows >= 0 else None


def check_against_summary(run_dir: str | os.PathLike, cycles: dict[str, np.ndarray],
                          metrics: dict) -> dict:
    """``metrics`` of :func:`hil.metrics.compute_metrics` with what the files alone cannot say:
    when the record ends before the last of the rows the run gave it (:func:`summary_rows`; rows
    cut off: a truncated or restored file), those cycles are added to ``cycles_missing`` and
    ``record_complete`` is false. Without a summary (a vehicle's record) the metrics stay.

    :raises runtime.errors.RecordError: cycle numbers that repeat or go back
        (:func:`runtime.cyclelog.check_record_order`)
    :raises hil.errors.HilError: an unreadable ``summary.json``
    """
    check_record_order(cycles, Path(run_dir) / "cycles.csv")
    out = dict(metrics)
    run = summary_rows(run_dir)
    if run is None:
        return out
    cyc = np.asarray(cycles.get("cycle", ()), dtype=float)
    cyc = cyc[np.isfinite(cyc)]
    recorded_to = int(cyc.max()) + 1 if cyc.size else 0
    cut = run - recorded_to
    if cut > 0:
        gaps = record_gaps(cycles)
        out["cycles_missing"] = gaps["first_cycle"] + gaps["missing_cycles"] + cut
        out["record_complete"] = False
        log.warning("%s: the record ends at cycle %d of the %d the run recorded (summary.json): %d cycles "
                    "cut off", Path(run_dir) / "cycles.csv", recorded_to, run, cut)
    elif cut < 0:    # rows a write error refused are not counted as given: no proof of another run
        log.warning("%s: holds cycles up to %d, the run gave its record %d rows (summary.json)",
                    Path(run_dir) / "cycles.csv", recorded_to - 1, run)
    return out
