"""The one interface between a node and its logs: :class:`LogSink`.

A node (the control loop, the plant) hands its records to sinks and never asks
what they are, as python-can's ``Notifier`` hands frames to any ``Listener``:

- :class:`LogSink`: ``write(record)``, ``flush()``, ``close()``, ``stats()`` (counters
  for a summary, None: none kept), ``fault`` (writing fails at the moment) and
  ``complete`` (every record given is on disk). The crash-safe logs of
  :mod:`qempc.logfiles` (``CsvLog``, ``BusLog``) are sinks;
- :class:`FrameSink`: a sink of bus frames, records ``(stamp, can.Message)``, with
  ``stamp()`` (the log's time now); :func:`frame_sink` wraps any ``can.Listener``
  (``can.Logger(...)``) as one, :func:`record_sink` any object with ``write(row)`` /
  ``close()``;
- :class:`GuardedSink`: what the node holds: a sink whose failures never reach the
  node. A raising ``write`` drops and counts the records (a warning on the first of
  an episode), a raising ``close`` is reported in ``close_error``.
"""
from __future__ import annotations

import abc
import logging
from typing import Any, Iterable, Optional

import can

__all__ = ["LogSink", "FrameSink", "ListenerSink", "RecordWriterSink", "GuardedSink", "frame_sink",
           "record_sink", "close_all"]

log = logging.getLogger(__name__)


class LogSink(abc.ABC):
    """Where a node writes its records (rows, frames); see the module docstring."""

    #: every record given is on disk (False once any was lost)
    complete: bool = True

    @abc.abstractmethod
    def write(self, record: Any) -> None:
        """Take one record."""

    def flush(self) -> None:
        """Put what was taken on disk now (default: nothing to do)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Flush and close (idempotent)."""

    def stats(self) -> Optional[dict[str, Any]]:
        """Counters for a run summary (JSON-able); None: the sink keeps none."""
        return None

    @property
    def fault(self) -> bool:
        """Writing fails at the moment (records are being dropped)."""
        return False


class FrameSink(LogSink):
    """A sink of bus frames: each record is ``(stamp, msg)``, ``stamp`` from :meth:`stamp`."""

    def stamp(self) -> float:
        """The log's time now (seconds since the epoch); 0.0: the sink keeps the frames' own."""
        return 0.0


class ListenerSink(FrameSink):
    """Any ``can.Listener`` (e.g. ``can.Logger("bus.blf")``) as a :class:`FrameSink`:
    frames are passed as they are (their own timestamps), ``close`` stops the listener."""

    def __init__(self, listener: can.Listener) -> None:
        self.listener = listener

    def write(self, record: tuple[float, can.Message]) -> None:
        self.listener.on_message_received(record[1])

    def close(self) -> None:
        self.listener.stop()


class RecordWriterSink(LogSink):
    """Any object with ``write(row)`` and ``close()`` as a :class:`LogSink`."""

    def __init__(self, writer: Any) -> None:
        self.writer = writer

    def write(self, record: Any) -> None:
        self.writer.write(record)

    def close(self) -> None:
        self.writer.close()


def frame_sink(obj: FrameSink | can.Listener) -> FrameSink:
    """``obj`` itself if it is a :class:`FrameSink`, else a :class:`ListenerSink` of it."""
    return obj if isinstance(obj, FrameSink) else ListenerSink(obj)


def record_sink(obj: Any) -> LogSink:
    """``obj`` itself if it is a :class:`LogSink`, else a :class:`RecordWriterSink` of it."""
    return obj if isinstance(obj, LogSink) else RecordWriterSink(obj)


class GuardedSink:
    """A :class:`LogSink` as a node holds it: its failures are counted, never raised.

    :param name: how messages and :attr:`dropped` name it (``"cycle log"``).
    :param sink: the sink.

    ``dropped`` counts the records lost to raising calls (None: none raised yet),
    ``raising`` says the latest write raised, ``close_error`` what ``close`` raised.
    """

    def __init__(self, name: str, sink: LogSink) -> None:
        self.name = name
        self.key = name.replace(" ", "_")
        self.sink = sink
        self.dropped: Optional[int] = None
        self.raising = False
        self.close_error: Optional[str] = None

    def write_all(self, records: Iterable[Any], n: int) -> None:
        """Write ``n`` records in order; a raising write drops (and counts) all ``n``."""
        try:
            for record in records:
                self.sink.write(record)
        except Exception as exc:  # noqa: BLE001 - logging must never stop the node
            self._failed(exc, n)
        else:
            self.raising = False

    def close(self) -> None:
        """Close the sink; what it raises is counted and kept in ``close_error``."""
        try:
            self.sink.close()
        except Exception as exc:  # noqa: BLE001 - reported, the other logs are closed too
            self._failed(exc, 0)
            self.close_error = f"{self.name}: {type(exc).__name__}: {exc}"

    def _failed(self, exc: BaseException, lost: int) -> None:
        n = self.dropped = (self.dropped or 0) + lost
        self.raising = True
        if n == lost or n % 10000 < lost:
            log.warning("%s failed (%s: %s): %d records dropped so far, control goes on",
                        self.name, type(exc).__name__, exc, n)

    @property
    def fault(self) -> bool:
        """The latest write raised, or the sink reports a fault."""
        return self.raising or self.sink.fault is True

    @property
    def complete(self) -> bool:
        """Nothing was dropped here, closing did not fail and the sink says it is complete."""
        return self.dropped is None and self.close_error is None and bool(self.sink.complete)

    def stats(self) -> Optional[dict[str, Any]]:
        """The sink's counters (None: none, or they cannot be read)."""
        try:
            return self.sink.stats()
        except Exception:  # noqa: BLE001  pragma: no cover
            return None


def close_all(sinks: list[GuardedSink]) -> None:
    """Close every sink in order, also when closing one is interrupted (KeyboardInterrupt)."""
    if not sinks:
        return
    try:
        sinks[0].close()
    finally:
        close_all(sinks[1:])
