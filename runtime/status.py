"""A one-line status of the running controller, for ``qempc-runtime run`` (off with ``--quiet``).

:class:`StatusLine` sits between the control loop and its record sink (it
passes every cycle row on unchanged) and counts the valid frames the loop
receives (the loop's ``frame_tap``). At most every ``interval`` wall seconds
(default 1) it hands one line to ``write``::

    t=12.3 s  RUN  y=12.34 mm  r=12.00 mm  valve FILL | rx/s ClutchPosition 100, ClutchPressure 100,
    ClutchReference 100 | tx/s ValveCommand 100 | rejected bad_crc 3 | faults none

- the mode and the valve state by their DBC names, y and r in mm (``-`` when not known);
- frame rates per message over the last interval (received: valid frames by
  message; sent: the valve commands);
- rejected frames by reason (totals since start, from the decoder);
- the fault bits of the latest cycle by name.

Before the first valid ``ClutchPosition`` the line starts with
``waiting for ClutchPosition on <channel>``. The line is written by a
background thread from a queue of one, so a slow or blocked stderr never
delays a cycle (a line that finds the queue full is dropped).
"""
from __future__ import annotations

import collections
import math
import queue
import threading
import time
from typing import Any, Callable, Optional, Sequence

from dbc.codec import DecodedFrame, Fault

from .contract import POSITION, VALVE, Mode, Valve
from .cyclelog import COLUMNS

__all__ = ["StatusLine", "fault_names", "mode_name", "valve_name"]

_I = {name: i for i, name in enumerate(COLUMNS)}


def fault_names(bits: int) -> str:
    """The names of the set fault bits (``"none"`` for 0), as the DBC names them.

    >>> fault_names(0)
    'none'
    >>> fault_names(1 | 1 << 13)
    'POSITION_TIMEOUT, PREVIEW_FALLBACK'
    >>> fault_names(1 << 14 | 1 << 15)
    'AUTH_ERROR, REFERENCE_IMPLAUSIBLE'
    """
    bits = int(bits)
    return ", ".join(f.name for f in Fault if f.value & bits and f.name) or "none"


def mode_name(mode: int) -> str:
    """The DBC's name of a ``ControllerStatus.Mode`` value.

    >>> mode_name(1), mode_name(9)
    ('RUN', 'mode 9')
    """
    try:
        return Mode(int(mode)).name
    except ValueError:
        return f"mode {int(mode)}"


def valve_name(u: int) -> str:
    """The DBC's name of a valve state.

    >>> valve_name(3), valve_name(0)
    ('FILL', 'valve 0')
    """
    try:
        return Valve(int(u)).name
    except ValueError:
        return f"valve {int(u)}"


def _mm(value: float) -> str:
    return "-" if value != value else f"{1e3 * value:.2f} mm"


class StatusLine:
    """Record sink wrapper writing the controller's status (module docstring).

    :param write: gets each line (the CLI prints it to stderr).
    :param sink: the record sink it passes rows to (a ``CycleLog``; None: none).
    :param channel: the bus, as named in the waiting line.
    :param interval: wall seconds between lines.
    :param clock: wall time source (tests inject one).
    :param threaded: write from a background thread (False: in the caller, for tests).
    :param ignore: messages not counted as received (on a bus that hands a node its own
        frames back, the runtime's own ValveCommand and ControllerStatus).
    """

    def __init__(self, write: Callable[[str], None], sink: Any = None, channel: str = "the bus",
                 interval: float = 1.0, clock: Callable[[], float] = time.monotonic,
                 threaded: bool = True, ignore: Sequence[str] = ()) -> None:
        self._write = write
        self.sink = sink
        self.channel = channel
        self.interval = float(interval)
        self.clock = clock
        self.loop: Any = None
        self.ignore = frozenset(ignore)
        self.lines = 0
        self._rx: collections.Counter = collections.Counter()
        self._rx_before: collections.Counter = collections.Counter()
        self._sent = 0
        self._sent_before = 0
        self._last = clock()
        self._seen_position = False
        self._queue: Optional[queue.Queue] = None
        self._thread: Optional[threading.Thread] = None
        if threaded:
            self._queue = queue.Queue(maxsize=1)
            self._thread = threading.Thread(target=self._writer, name="qempc-status", daemon=True)
            self._thread.start()

    # the loop's hooks ---------------------------------------------------------
    def attach(self, loop: Any) -> None:
        """Report on ``loop`` (a ``ControlLoop``: counters, decoder rejections); rates from now on."""
        self.loop = loop
        self._last = self.clock()

    def observe(self, frame: DecodedFrame) -> None:
        """``frame_tap``: count the valid frames by message."""
        if frame.name in self.ignore:
            return
        self._rx[frame.name] += 1
        if frame.name == POSITION:
            self._seen_position = True

    def write(self, row: Sequence[float]) -> None:
        """A cycle row: passed to the sink; a status line when ``interval`` has passed."""
        if self.sink is not None:
            self.sink.write(row)
        counters = getattr(self.loop, "counters", None)
        if counters is not None:      # valve commands sent: one per cycle, unless the send failed
            self._sent = counters.cycles - counters.send_failures
        elif row[_I["u"]]:
            self._sent += 1
        now = self.clock()
        if now - self._last >= self.interval:
            line = self.line(row, now - self._last)
            self._last = now
            self._rx_before = collections.Counter(self._rx)
            self._sent_before = self._sent
            self.lines += 1
            self._emit(line)

    def close(self) -> None:
        """Close the sink; stop the writer thread (after the last line is out)."""
        try:
            if self.sink is not None:
                self.sink.close()
        finally:
            if self._queue is not None and self._thread is not None:
                try:
                    self._queue.put(None, timeout=1.0)
                except queue.Full:
                    pass
                self._thread.join(1.0)
                self._queue = None

    # pass-through of the sink's counters (the loop reports them)
    @property
    def complete(self) -> bool:
        return bool(getattr(self.sink, "complete", True))

    def stats(self) -> Optional[dict]:
        stats = getattr(self.sink, "stats", None)
        return stats() if callable(stats) else None

    # the line -------------------------------------------------------------------
    def line(self, row: Sequence[float], seconds: float) -> str:
        """The status of ``row`` with frame rates over the last ``seconds``."""
        seconds = max(seconds, 1e-9)
        rx = ", ".join(f"{name} {(n - self._rx_before.get(name, 0)) / seconds:.0f}"
                       for name, n in sorted(self._rx.items())) or "none"
        tx = f"{VALVE} {(self._sent - self._sent_before) / seconds:.0f}"

        rejections = getattr(getattr(self.loop, "decoder", None), "rejections", {}) or {}
        rejected = ", ".join(f"{k} {n}" for k, n in sorted(rejections.items()) if n) or "none"
        t = row[_I["t"]]
        head = (f"t={t:.1f} s  " if t == t and math.isfinite(t) else "") + \
            f"{mode_name(row[_I['mode']])}  y={_mm(row[_I['y']])}  r={_mm(row[_I['r']])}  " \
            f"valve {valve_name(row[_I['u']])}"
        if not self._seen_position:
            head = f"waiting for {POSITION} on {self.channel} | {head}"
        return (f"{head} | rx/s {rx} | tx/s {tx} | rejected {rejected} | "
                f"faults {fault_names(int(row[_I['faults']]))}")

    def _emit(self, line: str) -> None:
        if self._queue is None:
            self._safe_write(line)
            return
        try:
            self._queue.put_nowait(line)
        except queue.Full:   # the previous line is not out yet: drop this one
            pass

    def _safe_write(self, line: str) -> None:
        try:
            self._write(line)
        except (OSError, ValueError, RuntimeError):   # a closed or broken stderr: no status
            pass

    def _writer(self) -> None:
        q = self._queue
        while q is not None:
            line = q.get()
            if line is None:
                return
            self._safe_write(line)
