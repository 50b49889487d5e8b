"""The one logging layer of every qempc node: log files that survive a crash, a full
disk and repeated Ctrl-C, and stay bounded.

Every log of the runtime, the plant emulator and the test bench (the bus logs,
the cycle CSV, the plant's ``truth.csv``) is written through :class:`CommitFile`:
rows/frames are collected in memory and *committed* to the file with ``os.write``
at a fixed interval (the bus log every ``flush_interval`` seconds, 1 s by default;
the CSV logs every ``flush_every`` rows). So:

- **crash-safe**: after SIGKILL (or a power cut after the page cache is
  written) the file ends at the last commit: at most the last interval is lost,
  every line / BLF container before it is complete;
- **a full disk never stops the node**: a commit that fails (``ENOSPC``,
  ``EIO``, ...) truncates the file back to the last good commit and drops
  what was pending; the drops are counted (``dropped``), the first failure
  of an episode is logged as a warning, and writing resumes by itself when
  space is back. Nothing is raised to the caller;
- **bounded**: when a file reaches ``max_bytes`` it is renamed
  ``<stem>.1<suffix>`` (older ones shift to ``.2`` ...; at most ``backups`` are
  kept) and a new self-contained file is started (:func:`rotate`,
  :func:`rotated_files` reads the set back oldest first). Rotation happens
  at a commit, so a file can exceed ``max_bytes`` by one commit.

:class:`BusLog` is the bus log: a ``can.Listener`` (and a
:class:`qempc.logsinks.FrameSink`) that writes with python-can's own writers (by
suffix, :data:`BUS_LOG_SUFFIXES`: ``.blf`` Vector binary, ``.log``
can-utils/``candump -l`` text, ``.asc``, ``.csv``, ``.trc``) into a
:class:`CommitFile`. Every frame, received or sent, is stamped from one
clock, :class:`LogClock` (the wall clock read once at start plus the
monotonic time since then), so a log reads in order with ``can.LogReader`` and
``python -m can.logconvert`` with absolute, non-decreasing timestamps, whatever
clock the bus driver or a simulation used. On an interface that hands a node
its own frames back (``udp_multicast``, ``receive_own_messages=True``) the
echo of a frame already logged as sent is not logged again (``echoes``).
For ``.blf`` each commit writes one compressed container and refreshes the
file header (start time, size, object count), so a killed BLF file is as
readable as a text one. Compressed (``.gz``) and database formats are refused
(:func:`check_bus_log_name`): they cannot be committed piecewise.

:class:`CsvLog` is the rotating CSV log (a header line of column names, one line
per row, integer columns as integers, floats as ``repr``); :func:`load_csv_record`
reads a rotated set back as ``{column: array}`` (a torn last line, as a crash can
leave it, is skipped with a warning; anything else malformed is a
:class:`LogReadError` naming the file and line).

Both are :class:`qempc.logsinks.LogSink` s: a node talks to them through that
interface only.
"""
from __future__ import annotations

import collections
import copy
import logging
import math
import os
import re
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Optional, Sequence

import can
import can.io.logger
import numpy as np

from .errors import QempcError
from .logsinks import FrameSink, LogSink
from .tomlconf import read_text

__all__ = ["LogClock", "CommitFile", "BusLog", "CsvLog", "WriteFaults", "LogReadError", "BUS_LOG_SUFFIXES",
           "rotate", "rotated_name", "rotated_files", "read_bus_log", "bus_echoes", "check_bus_log_name",
           "check_bus_log_file_name",
           "load_csv_record", "MAX_RECORD_BYTES", "check_distinct_logs"]

log = logging.getLogger(__name__)

#: The bus log formats offered (python-can writers that can be committed piecewise).
BUS_LOG_SUFFIXES = (".blf", ".log", ".asc", ".csv", ".trc")
#: Formats python-can writes that cannot be committed piecewise (refused with a reason).
_NOT_PIECEWISE = {".gz": "a compressed file cannot be committed piecewise (a crash would leave it unreadable)",
                  ".db": "a database cannot be committed piecewise", ".mf4": "an MF4 file cannot be "
                  "committed piecewise"}


class LogReadError(QempcError):
    """A recorded log (CSV record, recording) is missing, truncated or malformed."""


#: Largest file of a CSV record read back [bytes]: a file rotates at ``[log] max_bytes``
#: (50 MB by default) plus one commit; a larger one is refused, not read into memory.
MAX_RECORD_BYTES = 2 ** 30
_CHANNEL_NAME = re.compile(r"^[A-Za-z0-9_]+$")
#: The system call that writes a commit (tests replace it to simulate a full disk).
_write = os.write


# --------------------------------------------------------------------------- the one clock
class LogClock:
    """Absolute time from one clock: the wall clock at start plus the monotonic time since.

    Non-decreasing by construction (an NTP step of the wall clock during the run
    does not reach the log); ``at(t_mono)`` maps a ``time.monotonic`` value.
    """

    def __init__(self, wall: Callable[[], float] = time.time,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        self._mono = monotonic
        self.mono0 = monotonic()
        self.wall0 = wall()

    def now(self) -> float:
        """Seconds since the epoch, from the monotonic clock."""
        return self.wall0 + (self._mono() - self.mono0)

    def at(self, t_mono: float) -> float:
        """The absolute time of a ``time.monotonic`` reading."""
        return self.wall0 + (t_mono - self.mono0)


# --------------------------------------------------------------------------- rotation
def rotated_name(path: Path, i: int) -> Path:
    """``stem.<i>.suffix`` (``cycles.csv`` -> ``cycles.3.csv``)."""
    return path.with_name(f"{path.stem}.{i}{path.suffix}")


def rotate(path: Path, backups: int) -> None:
    """Shift ``path`` to ``stem.1.suffix`` (and ``.1`` -> ``.2`` ...), keeping at most ``backups``."""
    if backups <= 0:
        path.unlink(missing_ok=True)
        return
    oldest = rotated_name(path, backups)
    oldest.unlink(missing_ok=True)
    for i in range(backups - 1, 0, -1):
        src = rotated_name(path, i)
        if src.exists():
            os.replace(src, rotated_name(path, i + 1))
    if path.exists():
        os.replace(path, rotated_name(path, 1))


def rotated_files(path: str | os.PathLike) -> list[Path]:
    """The files of a rotated log, oldest first (``stem.N.suffix`` ... ``stem.1.suffix``, ``path``)."""
    path = Path(path)
    pattern = re.compile(re.escape(path.stem) + r"\.(\d+)" + re.escape(path.suffix) + "$")
    rotated = []
    if path.parent.is_dir():
        for p in path.parent.iterdir():
            m = pattern.match(p.name)
            if m:
                rotated.append((int(m.group(1)), p))
    files = [p for _, p in sorted(rotated, reverse=True)]
    if path.exists():
        files.append(path)
    return files


def _same_file(a: Path, b: Path) -> bool:
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)          # hard links, bind mounts
    except OSError:
        return False


def _rotated_of(log: Path, other: Path) -> bool:
    """``other`` is (or becomes) one of ``log``'s rotated backups ``stem.N.suffix``."""
    pattern = re.compile(re.escape(log.stem) + r"\.(\d+)" + re.escape(log.suffix) + "$")
    return bool(pattern.match(other.name)) and _same_file(log.parent, other.parent)


def check_distinct_logs(logs: dict[str, "str | os.PathLike | None"]) -> None:
    """Refuse two logs of one run that name the same file (they would be written interleaved,
    each truncating the other) or where one is a rotated backup name of the other (rotation
    would overwrite it). ``logs``: the option (or file) name -> its path (None: not written).

    The one rule of every node that writes more than one log (``qempc-runtime run --cycle-log
    / --bus-log``, ``qempc-hil run --bus-log`` next to ``cycles.csv`` and ``truth.csv``).

    >>> check_distinct_logs({"--cycle-log": "run/c.csv", "--bus-log": "run/b.blf"})
    >>> check_distinct_logs({"--cycle-log": "run/c.csv", "--bus-log": "run/./c.csv"})
    Traceback (most recent call last):
    ...
    ValueError: --cycle-log run/c.csv and --bus-log run/c.csv name the same file: give each log its own path

    :raises ValueError: naming both options and paths.
    """
    items = [(name, Path(p)) for name, p in logs.items() if p is not None]
    for i, (name_a, a) in enumerate(items):
        for name_b, b in items[i + 1:]:
            if _same_file(a, b):
                raise ValueError(f"{name_a} {a} and {name_b} {b} name the same file: give each log its own path")
            if _rotated_of(a, b) or _rotated_of(b, a):
                raise ValueError(f"{name_a} {a} and {name_b} {b}: one is a rotated backup name of the other "
                                 "(rotation would overwrite it): give each log its own path")


# --------------------------------------------------------------------------- the file
class CommitFile:
    """A write-only file whose content only grows by whole commits.

    ``write`` (str or bytes) collects in memory; :meth:`commit` writes what is
    pending with ``os.write``. A failed commit raises the ``OSError`` after the
    file was truncated back to the last good commit (the pending data is gone).
    ``seek``/``tell`` support what python-can's BLF writer needs (rewriting its
    header at offset 0). Not thread-safe (its owner locks).
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.name = str(path)
        self.fd = os.open(self.name, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
        self.committed = 0
        self.closed = False
        self._pending: list[bytes] = []
        self._pending_len = 0
        self._pos: Optional[int] = None    # None: at the end; else a positioned (header) write
        self._dirty = False                # a failed commit may have left bytes past `committed`
        self._newline: Optional[str] = None    # text written translates "\n" to this (TRC: "\r\n")

    @property
    def pending(self) -> int:
        """Bytes written but not yet committed."""
        return self._pending_len

    def reconfigure(self, *, newline: Optional[str] = None) -> None:
        """What :class:`io.TextIOWrapper` offers and python-can's TRC writer calls: text written
        afterwards has each ``"\n"`` translated to ``newline``."""
        self._newline = newline if newline not in ("", "\n") else None

    def write(self, data: str | bytes) -> int:
        if isinstance(data, str) and self._newline is not None:
            data = data.replace("\n", self._newline)
        b = data.encode("utf-8") if isinstance(data, str) else bytes(data)
        if self._pos is not None:          # rewriting committed bytes in place (a header)
            os.pwrite(self.fd, b, self._pos)
            self._pos += len(b)
        else:
            self._pending.append(b)
            self._pending_len += len(b)
        return len(data)

    def writelines(self, lines: Iterable[str | bytes]) -> None:
        """Write each of ``lines`` (python-can's TRC writer writes its header this way)."""
        for line in lines:
            self.write(line)

    def tell(self) -> int:
        return self._pos if self._pos is not None else self.committed + self._pending_len

    def seekable(self) -> bool:
        return True

    def seek(self, offset: int, whence: int = 0) -> int:
        end = self.committed + self._pending_len
        target = offset if whence == os.SEEK_SET else (end + offset if whence == os.SEEK_END
                                                       else self.tell() + offset)
        if target >= end:
            self._pos = None
            return end
        self.commit()
        self._pos = target
        return target

    def flush(self) -> None:
        """No-op: data reaches the file only through :meth:`commit`."""

    def commit(self) -> int:
        """Write what is pending; returns the bytes written (OSError: nothing of it is kept)."""
        if not self._pending:
            return 0
        data = b"".join(self._pending)
        self._pending.clear()
        self._pending_len = 0
        try:
            if self._dirty:
                os.ftruncate(self.fd, self.committed)
                self._dirty = False
            os.lseek(self.fd, self.committed, os.SEEK_SET)
            view = memoryview(data)
            while view:
                n = _write(self.fd, view)
                view = view[n:]
        except OSError:
            self._dirty = True
            try:
                os.ftruncate(self.fd, self.committed)
                self._dirty = False
            except OSError:
                pass
            raise
        self.committed += len(data)
        return len(data)

    def discard(self) -> None:
        """Forget what is pending."""
        self._pending.clear()
        self._pending_len = 0

    def fsync(self) -> None:
        os.fsync(self.fd)

    def close(self) -> None:
        """Commit and fsync (errors propagate, the file is closed anyway) and close (idempotent)."""
        if self.closed:
            return
        try:
            self.commit()
            os.fsync(self.fd)
        finally:
            self.closed = True
            os.close(self.fd)


# --------------------------------------------------------------------------- write faults
class WriteFaults(LogSink):
    """Counting and reporting of failed commits, shared by the bus log and the CSV logs.

    The owner sets ``path``, ``what`` ("the bus log") and ``unit`` ("frames"); the counters
    are ``dropped``, ``write_errors``, ``last_error`` and ``complete`` (False once any record
    was lost). The first failure of an episode and the recovery are logged as warnings.
    """

    path: Path
    what = "the log"
    unit = "records"

    def _init_faults(self) -> None:
        self.dropped = 0
        self.write_errors = 0
        self.last_error: Optional[str] = None
        self.complete = True
        self._failing = False

    @property
    def fault(self) -> bool:
        """Writing fails at the moment (records are being dropped)."""
        return self._failing

    def _error(self, exc: BaseException, lost: int) -> None:
        self.dropped += lost
        self.write_errors += 1
        self.complete = False
        self.last_error = f"{type(exc).__name__}: {exc}"
        if not self._failing:
            self._failing = True
            log.warning("%s: cannot write %s (%s): %s are dropped and counted, control goes on",
                        self.path, self.what, self.last_error, self.unit)

    def _written(self, wrote: int) -> None:
        """A commit put ``wrote`` bytes on disk (a recovery, if it was failing)."""
        if self._failing and wrote:
            self._failing = False
            log.warning("%s: writing again (%d %s dropped so far)", self.path, self.dropped, self.unit)


# --------------------------------------------------------------------------- the bus log
class _AscWriter(can.ASCWriter):
    """python-can's ASC writer with the header's milliseconds zero-padded: python-can 4.6
    writes 12:00:01.005 as ``12:00:01.5``, which its reader (and CANoe) take as .500, so the
    frames of a file that started in the first 100 ms of a second read up to 0.9 s late."""

    FORMAT_DATE = "%a %b %d %H:%M:%S.{:03d} %Y"


#: our writers where python-can's need a fix (by suffix)
_WRITERS: dict[str, type] = {".asc": _AscWriter}


def check_bus_log_name(path: str | os.PathLike) -> str:
    """The format suffix of a bus log name (ValueError naming the offered ones).

    The one rule for every node's ``--bus-log``: one of :data:`BUS_LOG_SUFFIXES`;
    ``.gz`` (and the other formats that cannot be committed piecewise) is refused
    with the reason.

    :raises ValueError: for a suffix not offered, naming the offered ones.
    """
    suffix = Path(path).suffix.lower()
    offered = f"use one of {', '.join(BUS_LOG_SUFFIXES)}: crash-safe, rotated"
    if suffix in _NOT_PIECEWISE:
        raise ValueError(f"bus log format {suffix!r} not offered: {_NOT_PIECEWISE[suffix]} ({offered})")
    if suffix not in BUS_LOG_SUFFIXES or suffix not in can.io.logger.MESSAGE_WRITERS:
        raise ValueError(f"bus log format {suffix or '(no suffix)'!r} not offered ({offered})")
    return suffix


def check_bus_log_file_name(name: str) -> str:
    """The format suffix of a ``--bus-log`` option: a plain file name (it is written in
    the output directory) with an offered suffix (:func:`check_bus_log_name`).

    >>> check_bus_log_file_name("bus.blf")
    '.blf'

    :raises ValueError: if ``name`` has a directory part or no offered suffix.
    """
    if Path(name).name != name or not Path(name).suffix:
        raise ValueError(f"give a plain file name with a suffix, e.g. bus.blf ({', '.join(BUS_LOG_SUFFIXES)})")
    return check_bus_log_name(name)


def bus_echoes(bus: Any) -> bool:
    """Whether ``bus`` hands the node its own sent frames back (udp_multicast, receive_own_messages)."""
    if type(bus).__name__ == "UdpMulticastBus":
        return True
    return bool(getattr(bus, "receive_own_messages", False))


class BusLog(WriteFaults, FrameSink, can.Listener):
    """The crash-safe, rotated, error-tolerant bus log (module docstring).

    :param path: file name; the suffix picks python-can's writer (:data:`BUS_LOG_SUFFIXES`).
    :param max_bytes: rotate when the file reaches this size.
    :param backups: rotated files kept.
    :param flush_interval: seconds between commits (what a crash can lose at most).
    :param clock: the :class:`LogClock` (one per run; share it between the logs of a run).
    :param timestamps: ``"now"``: each frame is stamped when it is logged (or with the
        stamp given to :meth:`log`); ``"offset"``: ``msg.timestamp`` is seconds since the
        start of a simulation and becomes ``clock.wall0 + msg.timestamp``.
    :param echoes: the bus hands our own frames back: drop a received frame equal
        (id, data) to one logged as sent in the last ``echo_window`` seconds.
    :raises OSError: when the first file cannot be created.
    :raises ValueError: for an unknown format or ``timestamps`` value.

    Afterwards it never raises.
    """

    what, unit = "the bus log", "frames"

    def __init__(self, path: str | os.PathLike, *, max_bytes: int = 50_000_000, backups: int = 20,
                 flush_interval: float = 1.0, clock: Optional[LogClock] = None, timestamps: str = "now",
                 echoes: bool = False, echo_window: float = 0.5) -> None:
        if timestamps not in ("now", "offset"):
            raise ValueError(f"timestamps must be 'now' or 'offset', got {timestamps!r}")
        self.path = Path(path)
        self.suffix = check_bus_log_name(self.path)
        self._writer_class = _WRITERS.get(self.suffix) or can.io.logger.MESSAGE_WRITERS[self.suffix]
        self.max_bytes = int(max_bytes)
        self.backups = int(backups)
        self.flush_interval = float(flush_interval)
        self.clock = clock if clock is not None else LogClock()
        self.timestamps = timestamps
        self.echoes = bool(echoes)
        self.echo_window = float(echo_window)
        #: frames on disk (committed), dropped (write errors: ``dropped``), not logged as echoes
        self.frames = 0
        self.echoes_dropped = 0
        self.rotations = 0
        self.closed = False
        self._init_faults()
        self._lock = threading.Lock()
        self._last_stamp = -math.inf
        self._last_commit = -math.inf
        self._pending = 0
        self._need_rotate = False
        self._sent: dict[tuple[int, bytes], int] = collections.Counter()
        self._sent_order: collections.deque = collections.deque()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: Optional[CommitFile] = None
        self._writer: Any = None
        self._open()

    # ------------------------------------------------------------------ files
    def _open(self) -> None:
        f = CommitFile(self.path)
        try:
            writer = self._writer_class(f)
            f.commit()
        except BaseException:
            f.discard()
            f.close()
            raise
        self._file, self._writer = f, writer

    def _close_writer(self) -> None:
        writer, f = self._writer, self._file
        self._writer = self._file = None
        if writer is None:
            return
        try:
            writer.stop()            # BLF: last container + final header; text: trailer; closes f
        finally:
            if f is not None and not f.closed:
                f.discard()
                f.close()

    def _rotate(self) -> None:
        """Close the file, shift it to ``.1`` and start a new one (failures: retried later).

        ``_need_rotate`` stays set until the shift is done, so a retry after a new file
        could not be started (disk full) reopens it instead of shifting the backups again.
        """
        try:
            if self._need_rotate or self._writer is not None:
                self._need_rotate = True
                self._close_writer()
                rotate(self.path, self.backups)
                self.rotations += 1
                self._need_rotate = False
            self._open()
        except (OSError, ValueError) as exc:   # the next commit interval tries again
            self._error(exc, 0)

    # ------------------------------------------------------------------ logging
    def stamp(self) -> float:
        """The log's time now (seconds since the epoch)."""
        return self.clock.now()

    def write(self, record: tuple[float, can.Message]) -> None:
        """:class:`qempc.logsinks.FrameSink` API: log ``(stamp, msg)``."""
        self.log(record[1], record[0])

    def on_message_received(self, msg: can.Message) -> None:
        """python-can Listener API: log ``msg`` (stamped per ``timestamps``)."""
        stamp = self.clock.now() if self.timestamps == "now" else self.clock.wall0 + float(msg.timestamp)
        self.log(msg, stamp)

    def log(self, msg: can.Message, stamp: float) -> None:
        """Log a copy of ``msg`` at ``stamp`` (absolute; clamped to be non-decreasing)."""
        with self._lock:
            if self.closed:
                return
            if stamp < self._last_stamp:
                stamp = self._last_stamp
            self._last_stamp = stamp
            if self.echoes and self._is_echo(msg, stamp):
                self.echoes_dropped += 1
                return
            if self._writer is None:
                self.dropped += 1
                if stamp - self._last_commit >= self.flush_interval:
                    self._last_commit = stamp
                    self._rotate()   # try a fresh file
                return
            m = copy.copy(msg)
            m.timestamp = stamp
            ch = m.channel
            if not (isinstance(ch, int) or (isinstance(ch, str) and _CHANNEL_NAME.match(ch))):
                m.channel = None
            try:
                self._writer.on_message_received(m)
                self._pending += 1
            except Exception as exc:  # noqa: BLE001 - a frame a writer cannot take is dropped
                self._error(exc, 1)
            if stamp - self._last_commit >= self.flush_interval or \
                    (self._file is not None and self._file.pending >= self.max_bytes):
                self._commit(stamp)

    def _is_echo(self, msg: can.Message, stamp: float) -> bool:
        sent, order = self._sent, self._sent_order
        while order and order[0][0] < stamp - self.echo_window:
            _, key = order.popleft()
            sent[key] -= 1
            if sent[key] <= 0:
                del sent[key]
        key = (msg.arbitration_id, bytes(msg.data))
        if not msg.is_rx:
            sent[key] += 1
            order.append((stamp, key))
            return False
        if sent.get(key, 0) > 0:
            sent[key] -= 1        # each sent frame explains one echo
            return True
        return False

    def _commit(self, stamp: float) -> None:
        self._last_commit = stamp
        f, writer = self._file, self._writer
        if f is None or writer is None:
            return
        try:
            if self.suffix == ".blf":
                writer._flush()           # the objects so far as one compressed container
            wrote = f.commit()
        except OSError as exc:
            self._error(exc, self._pending)
            self._pending = 0
            return
        self.frames += self._pending
        self._pending = 0
        if self.suffix == ".blf":         # header with the true start time, size and count
            try:
                end = f.tell()
                f.seek(0)
                writer._write_header(end)
            except OSError as exc:
                self._error(exc, 0)
            finally:
                f.seek(0, os.SEEK_END)
        self._written(wrote)
        if f.committed >= self.max_bytes:
            self._rotate()

    def flush(self) -> None:
        """Commit now."""
        with self._lock:
            if not self.closed:
                self._commit(self.clock.now())

    # ------------------------------------------------------------------ the end
    def stop(self) -> None:
        """Commit, fsync and close (idempotent; never raises). ``complete`` says if all is on disk."""
        with self._lock:
            if self.closed:
                return
            self.closed = True
            self._commit(self.clock.now())
            try:
                self._close_writer()      # BLF: final header; ASC: trailer; commit + fsync + close
            except (OSError, ValueError) as exc:
                self._error(exc, 0)

    close = stop

    def stats(self) -> dict[str, Any]:
        """Counters for a run summary (JSON-able)."""
        return {"path": str(self.path), "frames": self.frames, "dropped": self.dropped,
                "echoes_not_logged": self.echoes_dropped, "write_errors": self.write_errors,
                "rotations": self.rotations, "files": len(rotated_files(self.path)),
                "complete": self.complete, "last_error": self.last_error}


def read_bus_log(path: str | os.PathLike) -> list[can.Message]:
    """Every frame of a (rotated) bus log, oldest file first, read with ``can.LogReader``
    (absolute timestamps in every format: ASC files are read with ``relative_timestamp=False``).
    An empty file holds no commit (a rotation that a crash cut before its first one): skipped."""
    out: list[can.Message] = []
    for f in rotated_files(path):
        if f.stat().st_size == 0:
            continue
        kwargs = {"relative_timestamp": False} if f.suffix.lower() == ".asc" else {}
        with can.LogReader(str(f), **kwargs) as reader:
            out.extend(reader)
    return out


# --------------------------------------------------------------------------- the CSV log
def _fmt(value: float) -> str:
    if value != value:  # NaN
        return "nan"
    return repr(float(value))


class CsvLog(WriteFaults):
    """Writes rows to ``path`` (CSV) with size-based rotation; never raises once open.

    :param path: file name of the current file (``.csv``).
    :param columns: the column names (the header line).
    :param integer: the columns written as integers.
    :param max_bytes: rotate when the current file reaches this size.
    :param backups: rotated files kept (0: none; the current file restarts empty).
    :param flush_every: commit the rows to the file every this many rows.

    ``rows`` counts the rows given, ``written`` those on disk, ``dropped`` those lost to
    write errors (``last_error``); ``complete`` is False once any was dropped. Raises
    ``OSError`` only when the first file cannot be created.
    """

    what, unit = "the record", "rows"

    def __init__(self, path: str | os.PathLike, columns: Sequence[str], integer: Iterable[str] = (), *,
                 max_bytes: int = 50_000_000, backups: int = 20, flush_every: int = 100) -> None:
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

    def __enter__(self) -> "CsvLog":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _csv_header(f: Path, lines: list[str], header: list[str] | None) -> list[str]:
    """The column names of one CSV file's first line (LogReadError if it is not one)."""
    if len(lines) < 2:
        raise LogReadError(f"{f}: no header line of column names (the file ends inside it: "
                           f"{lines[0][:60]!r})")
    cols = lines[0].strip().split(",") if lines[0].strip() else []
    if not cols or not all(c and c.replace("_", "").isalnum() for c in cols):
        raise LogReadError(f"{f}: no header line of column names (got {lines[0][:60]!r})")
    if header is not None and cols != header:
        raise LogReadError(f"{f}: header differs from the rest of the record")
    return cols


def _read_csv_file(f: Path, header: list[str] | None) -> tuple[list[str], list[list[float]]]:
    """(header, rows) of one CSV file; LogReadError for anything malformed but a torn last line."""
    text = read_text(f, "record", LogReadError, max_bytes=MAX_RECORD_BYTES, regular=True,
                     hint="not a text record")
    lines = text.split("\n")
    torn = lines[-1] != ""                  # no newline at the end: the last line may be cut
    cols = _csv_header(f, lines, header)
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
            raise LogReadError(f"{f}: line {k + 2}: {exc}") from exc
    return cols, rows


def load_csv_record(path: str | os.PathLike, what: str = "record") -> dict[str, np.ndarray]:
    """All rows of a (rotated) CSV log as ``{column: float array}``, oldest file first.

    :raises LogReadError: a missing or malformed file (one line: file, line, what is wrong), one
        that is not a regular file, is larger than :data:`MAX_RECORD_BYTES` or not UTF-8 text.
    """
    files = rotated_files(path)
    if not files:
        raise LogReadError(f"{path}: no {what}")
    header: list[str] | None = None
    chunks: list[list[float]] = []
    try:
        for f in files:
            header, rows = _read_csv_file(f, header)
            chunks.extend(rows)
        assert header is not None
        arr = np.array(chunks, dtype=float).reshape(-1, len(header))
    except MemoryError as exc:
        raise LogReadError(f"{path}: the {what} is too large to read into memory") from exc
    return {name: arr[:, i] for i, name in enumerate(header)}
