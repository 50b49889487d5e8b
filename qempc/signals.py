"""One way for every qempc process to stop on SIGINT/SIGTERM.

Every long-running command (``qempc-runtime run``, ``qempc-plant run/serve``,
``qempc-hil run/play``) stops the same way:

- the first SIGINT or SIGTERM requests a clean stop: ``on_first`` is called once
  (e.g. ``loop.stop`` or ``clock.stop``: it must be safe in a signal handler, such as
  setting a ``threading.Event``) and one line says so on stderr;
- a second one says "already stopping" once and **never raises**, so no signal can
  cut the shutdown (failsafe valve, closing the logs); later ones are only counted;
- on leaving the ``with`` block the previous handlers are restored.

Signal handlers can only be installed in the main thread; elsewhere
:func:`graceful_stop` installs nothing and its :class:`StopRequest` stays idle
(``installed`` False), so library code can use it unconditionally.

Usage::

    with graceful_stop(clock.stop, prog="qempc-plant",
                       stopping="stopping after the current sample") as stop:
        serve(...)
    if stop.requested:
        print(f"stopped by {stop.name}")

The action can also be bound later, when the thing to stop exists only after the
handlers had to be installed (:meth:`StopRequest.bind` runs it at once if a stop
was already requested)::

    with graceful_stop(prog="qempc-runtime") as stop:
        loop = build_loop(...)
        stop.bind(loop.stop)
        loop.run()
        stop.finish()        # the shutdown is over: later signals are silent

A console script that has printed its last line can call :func:`ignore_late_signals`
so that a late Ctrl-C cannot turn a clean end into a traceback during interpreter exit.
"""
from __future__ import annotations

import contextlib
import itertools
import os
import signal
import threading
from typing import Callable, Iterator, Optional, Sequence

__all__ = ["STOP_SIGNALS", "StopRequest", "graceful_stop", "ignore_late_signals"]

#: the signals that request a clean stop
STOP_SIGNALS: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM)


def _say(text: str) -> None:
    """One line on stderr, safe in a signal handler (``os.write``: no Python stream to re-enter)."""
    try:
        os.write(2, f"{text}\n".encode())
    except OSError:
        pass


class StopRequest:
    """What :func:`graceful_stop` hands out: the signals received and the action to run.

    :ivar signals: the signal numbers received, in order (appended by the handler)
    :ivar installed: whether the handlers are installed (False outside the main thread)
    """

    def __init__(self, on_first: Optional[Callable[[], None]], prog: str, stopping: str,
                 again: str) -> None:
        self.signals: list[int] = []
        self.installed = False
        self._on_first = on_first
        self._prefix = f"{prog}: " if prog else ""
        self._stopping = stopping
        self._again = again
        self._finished = False
        self._count = itertools.count()

    @property
    def requested(self) -> bool:
        """True once a stop signal came."""
        return bool(self.signals)

    @property
    def name(self) -> str:
        """The first signal's name (``"SIGINT"``), ``""`` if none came."""
        return signal.Signals(self.signals[0]).name if self.signals else ""

    def bind(self, on_first: Callable[[], None]) -> None:
        """Set the action of the first signal; run it now if a stop was already requested."""
        self._on_first = on_first
        if self.signals:
            on_first()

    def finish(self) -> None:
        """The shutdown is over: later signals are counted but print nothing."""
        self._finished = True

    def handle(self, signum: int, frame: object = None) -> None:  # noqa: ARG002
        """The signal handler (public so tests can call it without sending a signal)."""
        # next() is one C call: a handler nested in this one (a signal right after) gets another
        # number, so exactly one run is the first; only it runs the action (a handler run inside
        # the first one's Event.set() would deadlock on the event's lock)
        n = next(self._count)
        self.signals.append(signum)
        name = signal.Signals(signum).name
        if n == 0:
            if self._on_first is not None:
                self._on_first()
            if not self._finished:
                _say(f"{self._prefix}{name}: {self._stopping}")
        elif n == 1 and not self._finished:
            _say(f"{self._prefix}{name} again: already stopping" + (f"; {self._again}" if self._again else ""))


@contextlib.contextmanager
def graceful_stop(on_first: Optional[Callable[[], None]] = None, *, prog: str = "",
                  stopping: str = "stopping", again: str = "",
                  signals: Sequence[int] = STOP_SIGNALS) -> Iterator[StopRequest]:
    """Install the stop handlers for the ``with`` block; yield the :class:`StopRequest`.

    :param on_first: called once, from the handler of the first signal (must be signal-safe);
        may also be given later with :meth:`StopRequest.bind`
    :param prog: prefix of the stderr lines (``"qempc-plant"`` -> ``"qempc-plant: SIGINT: ..."``)
    :param stopping: what the first line says after the signal's name
    :param again: appended to the second signal's "already stopping" line
    :param signals: the signals to handle (SIGINT and SIGTERM)

    Outside the main thread nothing is installed (a no-op). The previous handlers are
    restored on exit, also when the block raises.
    """
    request = StopRequest(on_first, prog, stopping, again)
    previous: dict[int, object] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in signals:
            try:
                previous[sig] = signal.signal(sig, request.handle)
            except (ValueError, OSError):  # pragma: no cover - e.g. an embedded interpreter
                pass
        request.installed = bool(previous)
    try:
        yield request
    finally:
        for sig, old in previous.items():
            with contextlib.suppress(ValueError, OSError, TypeError):
                signal.signal(sig, old)


def ignore_late_signals(signals: Sequence[int] = STOP_SIGNALS) -> None:
    """Ignore the stop signals from now on (a console script whose last line is out).

    A no-op outside the main thread.
    """
    for sig in signals:
        with contextlib.suppress(ValueError, OSError):
            signal.signal(sig, signal.SIG_IGN)
