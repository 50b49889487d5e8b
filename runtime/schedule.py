"""The schedule of a sample-synchronous control loop, shared by every loop of the runtime.

Schedule: **frame-triggered with a deadline watchdog.** A cycle starts when a valid frame of
the *trigger* message arrives (the plant samples at its own clock; reacting to its frame gives
the lowest reaction latency and no phase drift between two clocks). If no valid trigger frame
arrives within ``trigger_grace x Ts`` after it was due (previous trigger + Ts), the watchdog
runs the cycle on that absolute deadline of the monotonic clock and then every Ts
(``deadline += Ts``, never a relative sleep) until frames return. Blocking happens only in
``bus.recv(timeout=...)`` with the timeout computed from the absolute deadline. If the trigger
arrived before the same sample's other sensor frames (the clutch's pressure), the loop waits at
most ``[loop] sync_wait`` for them.

:class:`TriggeredLoop` holds that schedule, the receive side (``drain``), the logs (every one
through :class:`qempc.logsinks.GuardedSink`) and the shutdown (failsafe command, final status,
logs closed); a subclass supplies what a cycle does: :meth:`TriggeredLoop._handle` (store one
received frame, say whether it is a new trigger) and :meth:`TriggeredLoop.cycle`. The clutch's
:class:`runtime.loop.ControlLoop` and the contract-driven :class:`runtime.signal_loop.SignalLoop`
are the two. Two ways to drive either: :meth:`TriggeredLoop.run` (blocking, real time, until
``duration`` / ``stop()`` / Ctrl-C / SIGTERM) and :meth:`TriggeredLoop.service` (non-blocking,
with the caller's time, for in-process lockstep simulation).
"""
from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from dataclasses import asdict, dataclass
from typing import Any, Optional, Sequence

import can

from qempc.logsinks import FrameSink, GuardedSink, close_all, frame_sink, record_sink
from qempc.signals import graceful_stop

from .rt import GcGuard, apply_rt

__all__ = ["TriggeredLoop", "ScheduleCounters"]

log = logging.getLogger(__name__)


@dataclass
class ScheduleCounters:
    """The counters every loop keeps (all since start); a loop's own counters extend them."""

    cycles: int = 0
    triggered_cycles: int = 0
    watchdog_cycles: int = 0
    deadline_misses: int = 0
    failsafe_cycles: int = 0
    frames_received: int = 0
    error_frames: int = 0
    recv_errors: int = 0
    send_errors: int = 0
    send_retries: int = 0
    send_failures: int = 0
    status_skipped: int = 0
    sync_timeouts: int = 0
    controller_errors: int = 0
    #: failsafe cycles for a REPEATED / WRONG_SEQUENCE / SYNC outcome on an input stream
    sequence_failsafe_cycles: int = 0
    #: failsafe cycles for an implausible input value
    implausible_cycles: int = 0
    #: cycles the constraint recovery set the command (outside [y_min, y_max])
    recovery_cycles: int = 0

    def as_dict(self) -> dict:
        return asdict(self)


class TriggeredLoop:
    """Schedule, receive side, logs and shutdown of a loop (see the module docstring).

    A subclass sets, before :meth:`_init_schedule`: ``bus``, ``clock``, ``config`` (a
    :class:`runtime.config.RuntimeConfig`: ``[loop]``, ``[rt]``), ``ts``, ``counters`` (a
    :class:`ScheduleCounters`), ``sender`` (``send_command``,
    ``send_status``), ``failsafe_valve`` and ``faults``; and implements :meth:`_handle`,
    :meth:`cycle` and :meth:`_describe_start`.
    """

    #: the signals :meth:`run` received (its own handlers: ``handle_signals=True``)
    stop_signals: Sequence[int] = ()
    #: Mode sent in the final status (the runtime's STOPPED)
    stopped_mode: int = 5

    def _init_schedule(self, cycle_log: Optional[Any], bus_log: Optional[FrameSink | can.Listener]) -> None:
        cfg = self.config
        self.grace = cfg.loop.trigger_grace * self.ts
        if cfg.loop.slow_bench:
            log.warning("[loop] slow_bench: trigger_grace = %g Ts; a missing trigger frame goes unnoticed "
                        "for that long (a bench slower than real time, never a vehicle)", cfg.loop.trigger_grace)
        self.sync_wait = cfg.loop.sync_wait
        self.closed = False
        self.started = False
        self._stop = threading.Event()
        self._attach_sinks(cycle_log, bus_log)
        self._deadline: Optional[float] = None
        #: a new trigger frame arrived since the last cycle, its receive time, and whether the
        #: sample's other sensor frames have arrived since it
        self._trigger_new = False
        self._trigger_rx = math.nan
        self._synced = False
        self._rx_buffer: list[tuple[float, can.Message]] = []   # (log stamp, frame) of the cycle
        #: garbage-collector guard of the loop ([rt] gc; applies also without [rt] enabled)
        self.gc = GcGuard(cfg.rt.gc)
        self.rt_report = None

    # ------------------------------------------------------------------ what a loop supplies
    def _handle(self, msg: can.Message, now: float) -> bool:  # pragma: no cover - abstract
        """Decode one received frame into the store; True if it is a new valid trigger frame."""
        raise NotImplementedError

    def cycle(self, now: float, triggered: bool) -> Any:  # pragma: no cover - abstract
        """Run one control cycle at loop time ``now`` (frames already drained); its record row."""
        raise NotImplementedError

    def _describe_start(self) -> str:  # pragma: no cover - abstract
        """One line for the log when the loop starts."""
        raise NotImplementedError

    # ------------------------------------------------------------------ logs
    def _attach_sinks(self, cycle_log: Optional[Any], bus_log: Optional[FrameSink | can.Listener]) -> None:
        """The loop's logs as guarded sinks (``sinks``: the cycle log, then the bus log)."""
        self._cycle_sink = GuardedSink("cycle log", record_sink(cycle_log)) if cycle_log is not None else None
        self._frames: Optional[FrameSink] = frame_sink(bus_log) if bus_log is not None else None
        self._bus_sink = GuardedSink("bus log", self._frames) if self._frames is not None else None
        #: the logs, as the loop talks to them (write, close, fault, stats)
        self.sinks: list[GuardedSink] = [s for s in (self._cycle_sink, self._bus_sink) if s is not None]

    def _log_rx(self, msg: can.Message) -> None:
        if self._frames is not None:
            self._rx_buffer.append((self._frames.stamp(), msg))

    def _log_tx(self, msg: can.Message) -> None:
        if self._frames is not None:
            msg.is_rx = False
            self._rx_buffer.append((self._frames.stamp(), msg))

    def _flush_bus_log(self) -> None:
        """The frames of the cycle to the bus log, in the order they were received and sent
        (a sink that fails never reaches the control: the frames are dropped and counted)."""
        buf = self._rx_buffer
        if self._bus_sink is None or not buf:
            return
        self._bus_sink.write_all(buf, len(buf))
        buf.clear()

    def _write_row(self, row: Any) -> None:
        if self._cycle_sink is not None:
            self._cycle_sink.write_all((row,), 1)

    @property
    def log_dropped(self) -> dict[str, int]:
        """Records the loop lost to raising sinks, by sink (``"cycle log"``, ``"bus log"``)."""
        return {s.name: s.dropped for s in self.sinks if s.dropped is not None}

    @property
    def log_close_errors(self) -> list[str]:
        """What closing the sinks raised (``"bus log: OSError: ..."``)."""
        return [s.close_error for s in self.sinks if s.close_error is not None]

    def log_fault(self) -> bool:
        """A log is failing at the moment: its latest call raised (the records are counted in
        :attr:`log_dropped`) or the sink itself reports ``fault`` (a
        :class:`qempc.logfiles.CsvLog` / :class:`qempc.logfiles.BusLog` dropping records).
        Gives the fault bit LOG_WRITE_ERROR of every cycle while it lasts; a failure in the
        record step of a cycle shows from the next cycle's status on."""
        return any(sink.fault for sink in self.sinks)

    def log_stats(self) -> dict[str, Any]:
        """The logs' counters (``stats()`` of each sink, e.g. a :class:`runtime.cyclelog.CycleLog` /
        :class:`qempc.logfiles.BusLog`), records dropped by a failing sink, close errors."""
        out: dict[str, Any] = {}
        for sink in self.sinks:
            stats = sink.stats()
            if stats is not None:
                out[sink.key] = stats
        out["dropped_by_loop"] = self.log_dropped
        out["close_errors"] = self.log_close_errors
        return out

    def logs_complete(self) -> bool:
        """Every record given to the logs is on disk (and they are closed, if :meth:`close` ran)."""
        return all(sink.complete for sink in self.sinks)

    # ------------------------------------------------------------------ receive
    def _recv(self, timeout: float) -> Optional[can.Message]:
        try:
            return self.bus.recv(timeout=timeout)
        except (can.CanError, OSError) as exc:
            self.counters.recv_errors += 1
            if self.counters.recv_errors == 1 or self.counters.recv_errors % 1000 == 0:
                log.warning("receive error (%d so far): %s", self.counters.recv_errors, exc)
            if timeout > 0:
                time.sleep(min(timeout, 0.001))
            return None

    def drain(self, now: float) -> bool:
        """Handle every frame waiting (``recv(timeout=0)``); True if a new trigger frame came."""
        triggered = False
        recv = self._recv
        while True:
            msg = recv(0.0)
            if msg is None:
                return triggered or self._trigger_new
            triggered |= self._handle(msg, now)

    # ------------------------------------------------------------------ schedule
    def start(self, now: Optional[float] = None) -> None:
        """Arm the deadline watchdog (idempotent)."""
        if self.started:
            return
        self.started = True
        now = self.clock() if now is None else now
        self._deadline = now + self.ts + self.grace
        log.info("control loop started: %s", self._describe_start())

    def _triggered_cycle(self, now: float) -> Any:
        row = self.cycle(now, True)
        self._deadline = self._trigger_rx + self.ts + self.grace
        return row

    def _watchdog_cycle(self, now: float) -> Any:
        row = self.cycle(now, False)
        self._deadline += self.ts
        if self._deadline <= now:
            self._deadline = now + self.ts
        return row

    def _wait_for_sample(self, now: float, wait: float) -> bool:
        """Block up to ``wait`` wall seconds for the sample's trigger and sensor frames."""
        triggered = False
        end = time.perf_counter() + wait
        while not (self._trigger_new and self._synced):
            remaining = end - time.perf_counter()
            if remaining <= 0.0:
                break
            msg = self._recv(remaining)
            if msg is not None:
                triggered |= self._handle(msg, now)
        return triggered | self.drain(now)

    def service(self, now: float, wait: float = 0.0) -> Optional[Any]:
        """Step at the caller's time ``now``: drain; run the cycle if a trigger came
        or the watchdog deadline passed. Returns the row or None.

        ``wait`` > 0 (lockstep over a real bus, whose delivery is asynchronous):
        block up to ``wait`` wall seconds for the sample's trigger *and* sensor
        frames before deciding; 0 never blocks (in-process virtual bus).
        """
        if self.closed:
            return None
        if not self.started:
            self.start(now)
        triggered = self.drain(now)
        if wait > 0.0 and not (self._trigger_new and self._synced):
            triggered |= self._wait_for_sample(now, wait)
        if triggered:
            return self._triggered_cycle(now)
        if now >= self._deadline - 1e-12:
            return self._watchdog_cycle(now)
        return None

    def stop(self) -> None:
        """Ask :meth:`run` to return after the current cycle (thread and signal safe)."""
        self._stop.set()

    def _sync_sample(self, now: float) -> float:
        """Wait at most ``sync_wait`` for the trigger sample's other sensor frames."""
        if self._synced or self.sync_wait <= 0.0:
            return now
        end = now + self.sync_wait
        while not self._synced:
            remaining = end - self.clock()
            if remaining <= 0.0:
                self.counters.sync_timeouts += 1
                break
            msg = self._recv(remaining)
            if msg is not None:
                self._handle(msg, self.clock())
        return self.clock()

    def _stop_on_signals(self, enabled: bool, stack: contextlib.ExitStack) -> None:
        """SIGINT/SIGTERM stop the loop after the current cycle (:func:`qempc.signals.graceful_stop`:
        a repeated one changes nothing, the shutdown, :meth:`close`, runs to its end)."""
        if enabled:
            stop = stack.enter_context(graceful_stop(self._stop.set, prog="control loop",
                                                     stopping="stopping after the current cycle"))
            self.stop_signals = stop.signals

    def _run_until(self, end: float, max_cycles: Optional[int]) -> None:
        """The real-time schedule: a cycle per trigger frame, watchdog cycles on absolute deadlines."""
        clock = self.clock
        while not self._stop.is_set():
            now = clock()
            if now >= end or (max_cycles is not None and self.counters.cycles >= max_cycles):
                return
            timeout = min(self._deadline, end) - now
            msg = self._recv(timeout) if timeout > 0 else None
            if self._stop.is_set():
                return
            now = clock()
            if msg is not None:
                if not self._handle(msg, now):
                    continue
                self.drain(now)
                self._triggered_cycle(self._sync_sample(now))
            elif now >= self._deadline:
                self.drain(now)
                if self._trigger_new:  # arrived right at the deadline
                    self._triggered_cycle(self._sync_sample(now))
                else:
                    self._watchdog_cycle(now)
            else:
                continue
            self.gc.idle()

    def run(self, duration: Optional[float] = None, max_cycles: Optional[int] = None,
            handle_signals: bool = True) -> Any:
        """Run in real time until ``duration`` [s], ``max_cycles``, :meth:`stop`,
        Ctrl-C or SIGTERM; always ends through :meth:`close`. Returns the counters."""
        with contextlib.ExitStack() as stack:
            self._stop_on_signals(handle_signals, stack)
            try:
                self.rt_report = apply_rt(self.config.rt)
                with self.gc:
                    t_start = self.clock()
                    self.start(t_start)
                    self._run_until(math.inf if duration is None else t_start + duration, max_cycles)
            except KeyboardInterrupt:
                log.info("interrupted")
            finally:
                self.close()
        return self.counters

    # ------------------------------------------------------------------ shutdown
    def close(self) -> None:
        """Failsafe command, final status (STOPPED), flush and close the logs (idempotent, never
        raises for a log: a log that cannot be closed is reported in :attr:`log_dropped` and the
        log's own counters, see :meth:`log_stats`)."""
        if self.closed:
            return
        self.closed = True
        try:
            try:
                self.sender.send_command(self.failsafe_valve)
                self.sender.send_status(self.stopped_mode, self.faults, -1, 0.0, final=True)
            except Exception as exc:  # never let shutdown fail before the logs are closed
                log.error("final failsafe/status not sent: %s", exc)
            self.mode = self.stopped_mode
        finally:
            try:
                self._flush_bus_log()
            finally:
                close_all(self.sinks)

    def __enter__(self) -> "TriggeredLoop":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

