"""Ground-truth recording of the plant node (``truth.csv``): its one writer and its one reader.

One row per recorded instant with the columns of :data:`COLUMNS`:
``t`` simulated time [s], ``y`` position [m], ``v`` velocity [m/s], ``p_A``,
``p_B`` chamber pressures [Pa], ``z`` LuGre friction state [m], ``u_cmd``
the last valid commanded valve (0 before the first valid command), ``u_applied``
the valve state acting on the plant (0 CLOSED, 1 VENT, 2 HOLD, 3 FILL) and
``w_v`` the valve mass flow into chamber A [kg/s].

:class:`Recorder` writes it, for ``qempc-plant`` and the HIL bench alike, through
the logging layer (:class:`qempc.logfiles.CsvLog`): committed every ``flush_every``
rows (a SIGKILL loses at most those, every line on disk is complete), rotated at
``max_bytes`` keeping ``backups`` files (``truth.1.csv`` ...), never raising into
the simulation once open (a full disk drops and counts rows). :func:`load_recording`
reads a recording back with all its rotated files.

:func:`open_run_logs` opens both files of a plant run (the recording and the
:class:`qempc.logfiles.BusLog`) with the node's ``[log]`` settings.
"""
from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from qempc.logfiles import BusLog, CsvLog, LogClock, LogReadError, bus_echoes, load_csv_record, rotated_files

from .errors import RecordingError

if TYPE_CHECKING:
    import can

    from .nodeconfig import NodeConfig

__all__ = ["COLUMNS", "INTEGER_COLUMNS", "SUFFIXES", "Recorder", "load_recording", "open_run_logs"]

COLUMNS: tuple[str, ...] = ("t", "y", "v", "p_A", "p_B", "z", "u_cmd", "u_applied", "w_v")
#: Columns written (and read back) as integers.
INTEGER_COLUMNS = frozenset({"u_cmd", "u_applied"})
SUFFIXES = (".csv",)


class Recorder(CsvLog):
    """Writes ground-truth rows to ``path`` (``.csv``), crash-safe and rotated (module docstring).

    :param path: the recording (``truth.csv``).
    :param max_bytes: rotate when the file reaches this size.
    :param backups: rotated files kept.
    :param flush_every: commit every this many rows (1000: one second at 1 kHz).
    :param columns: the column names (default :data:`COLUMNS`).
    :raises RecordingError: for another suffix or a file that cannot be created.
    """

    what = "the recording"

    def __init__(self, path: str | os.PathLike, *, max_bytes: int = 50_000_000, backups: int = 20,
                 flush_every: int = 1000, columns: Sequence[str] = COLUMNS) -> None:
        path = Path(path)
        if path.suffix.lower() not in SUFFIXES:
            raise RecordingError(f"{path}: recording must end in .csv")
        try:
            super().__init__(path, columns, INTEGER_COLUMNS, max_bytes=max_bytes, backups=backups,
                             flush_every=flush_every)
        except OSError as exc:
            raise RecordingError(f"{path}: cannot write recording: {exc}") from exc

    def __enter__(self) -> "Recorder":
        return self


def load_recording(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """A recording with its rotated files, oldest first, as ``{column: array}`` (ints for
    :data:`INTEGER_COLUMNS`).

    :raises RecordingError: a missing or malformed recording (naming file and line).
    """
    path = Path(path)
    if path.suffix.lower() not in SUFFIXES:
        raise RecordingError(f"{path}: recording must end in .csv")
    if not rotated_files(path):
        raise RecordingError(f"{path}: recording not found")
    try:
        rec = load_csv_record(path, "recording")
    except LogReadError as exc:
        raise RecordingError(str(exc)) from exc
    return {c: (a.astype(np.int64) if c in INTEGER_COLUMNS else a) for c, a in rec.items()}


def open_run_logs(stack: contextlib.ExitStack, recording: Path, bus_log: Path, config: "NodeConfig",
                  bus: "can.BusABC | None" = None) -> tuple[Recorder, BusLog]:
    """The recording and the bus log of a plant run, closed when ``stack`` closes.

    Both follow ``config.log`` (:class:`plant_emulator.nodeconfig.LogSettings`): rotated at
    ``max_bytes`` keeping ``backups``, committed every ``flush_every`` samples. The bus log's
    frames carry the node's simulated time (``timestamps="offset"`` from one :class:`LogClock`);
    ``bus``: the node's bus (its own frames handed back are not logged twice).

    :raises RecordingError: a file that cannot be created or a bus log format not offered.
    """
    settings = config.log
    recorder = stack.enter_context(Recorder(recording, max_bytes=settings.max_bytes, backups=settings.backups,
                                            flush_every=settings.flush_every * config.rows_per_sample()))
    try:
        log = BusLog(bus_log, max_bytes=settings.max_bytes, backups=settings.backups,
                     flush_interval=settings.flush_every * config.sample_period(), clock=LogClock(),
                     timestamps="offset", echoes=bus is not None and bus_echoes(bus))
    except (ValueError, OSError) as exc:
        raise RecordingError(f"{bus_log}: cannot open the bus log: {exc}") from exc
    stack.callback(log.stop)
    return recorder, log
