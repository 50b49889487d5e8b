"""What every CAN plant node does but the physics: :class:`CanPlantNode`.

A plant node simulates a plant sample by sample and talks to a controller over any
python-can bus through a DBC codec (:mod:`dbc.codec`). This base class is all of it but
the plant; a subclass (:class:`plant_emulator.node.PlantNode`: the clutch,
:class:`plant_emulator.signal_node.SignalPlantNode`: any plant behind a contract table)
supplies the physics through four hooks:

- ``_integrate(duration)``: advance the plant state ``_x`` by ``duration`` s with
  :attr:`CanPlantNode.applied_level` acting;
- ``_measure()``: what the sensors see at ``t`` (once per publication, before noise);
- ``_signals(name, measured)``: the signals of one sensor message (SI, with noise);
- ``_truth_row()``: one ground-truth row at ``t`` (only called with a recorder);

and ``_command_level(frame, arrival)``: the level a valid command frame asks for (None:
rejected, the hook has counted it with :meth:`CanPlantNode._reject`).

The base class owns:

- the lockstep protocol (:meth:`~CanPlantNode.start`, :meth:`~CanPlantNode.poll_commands`,
  :meth:`~CanPlantNode.step_sample`, :meth:`~CanPlantNode.receive`,
  :meth:`~CanPlantNode.handle_message`, :meth:`~CanPlantNode.summary`); the schedule of
  samples, ground-truth rows (:class:`NodeSchedule`) and sensor messages;
- command reception: decoding with the codec's E2E check (one receive cycle per command
  cycle), rejections counted per reason, the command ``delay``, the ``hold_time`` after
  which the failsafe level acts, the ``command_timeout`` counted as ``timeout``, and the
  sequence failsafe (a command out of sequence applies the failsafe level at once, no
  command of that command cycle is obeyed);
- publication: fault injection (:class:`plant_emulator.faults.FaultInjector`), sending
  (a failing ``bus.send`` / ``bus.recv`` is counted and logged rate-limited, never raised),
  the bus log (every frame, stamped with simulated time).

Time is simulated: ``t`` [s], sample k at ``k * sample_time``; the node never reads a wall
clock (only :meth:`~CanPlantNode.poll_commands` waits up to a wall timeout for a frame).
"""
from __future__ import annotations

import abc
import collections
import copy
import logging
import math
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Optional, Protocol, Sequence

import can
import numpy as np
from cantools.database import Database

from dbc.codec import DecodedFrame, EncodeError, FrameDecoder, FrameEncoder, FrameError
from dbc.errors import CounterError

from .errors import PlantConfigError
from .faults import TIME_EPS as _EPS
from .faults import FaultInjector

__all__ = ["CanPlantNode", "NodeSchedule", "NodeStats", "GroundTruthSink"]


class GroundTruthSink(Protocol):
    """Where a node writes ground-truth rows (e.g. a :class:`plant_emulator.recorder.Recorder`)."""

    def write(self, row: Sequence[float]) -> None: ...


def whole_multiple(long: float, short: float) -> Optional[int]:
    """``long / short`` if it is a whole number >= 1 (to 1e-6), else None."""
    ratio = long / short
    if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
        return None
    return int(round(ratio))


class RateLimitedLog:
    """At most one warning per key per ``interval`` (simulated) seconds, with a suppressed count."""

    def __init__(self, logger: logging.Logger, interval: float) -> None:
        self.logger = logger
        self.interval = interval
        self._last: dict[str, float] = {}
        self._suppressed: collections.Counter[str] = collections.Counter()

    def warning(self, key: str, t: float, text: str) -> None:
        """Log ``text`` at simulated time ``t`` unless ``key`` was logged less than ``interval`` ago."""
        last = self._last.get(key)
        if last is not None and t - last < self.interval:
            self._suppressed[key] += 1
            return
        n = self._suppressed.pop(key, 0)
        self._last[key] = t
        self.logger.warning("t = %.3f s: %s%s", t, text, f" (+{n} similar suppressed)" if n else "")


@dataclass(frozen=True)
class NodeSchedule:
    """The sample time, each published message's period in samples and the ground-truth rows
    per sample (:meth:`fit`)."""

    sample_time: float
    period_ticks: Mapping[str, int]
    n_record: int

    @classmethod
    def fit(cls, sample_time: float, cycles: Mapping[str, float],
            record_period: Optional[float] = None) -> "NodeSchedule":
        """The schedule of messages with these cycle times [s] (publication order) at ``sample_time``,
        one ground-truth row per ``record_period`` (None: per sample).

        :raises PlantConfigError: if ``sample_time`` does not divide a cycle time or
            ``record_period`` does not divide ``sample_time``.
        """
        ts = sample_time
        ticks: dict[str, int] = {}
        for name, cycle in cycles.items():
            n = whole_multiple(cycle, ts)
            if n is None:
                raise PlantConfigError(f"sample_time: {ts} s does not divide the {name} cycle time {cycle} s")
            ticks[name] = n
        rp = ts if record_period is None else record_period
        n_record = whole_multiple(ts, rp)
        if n_record is None:
            raise PlantConfigError(f"record_period: {rp} s must divide sample_time {ts} s")
        return cls(ts, ticks, n_record)


@dataclass
class NodeStats:
    """Counters of a node run (see :meth:`CanPlantNode.summary`)."""

    samples: int = 0
    """Samples simulated (``step_sample`` calls)."""
    frames_sent: collections.Counter = field(default_factory=collections.Counter)
    """Frames put on the bus, per message name."""
    frames_received: int = 0
    """Frames handled (any id, valid or not)."""
    ignored_frames: int = 0
    """Frames that are not the command message (ValveCommand for the clutch), decoded or not."""
    received: collections.Counter = field(default_factory=collections.Counter)
    """Frames handled per message name (``"unknown"``: an id outside the DBC), valid or not."""
    commands_valid: int = 0
    """Command frames accepted."""
    commands_lost: int = 0
    """Command frames missing by the AliveCounter jumps of accepted ones."""
    failsafe_entries: int = 0
    """Times the failsafe level (the clutch: both valves closed) began: after ``hold_time``
    without a valid command, or on a command out of sequence."""
    sequence_failsafes: int = 0
    """Command frames out of sequence (repeated, wrong sequence, resynchronising) that
    applied the failsafe level at once."""
    commands_distrusted: int = 0
    """Valid command frames not obeyed: in a command cycle with a sequence error."""
    tx_errors: int = 0
    """Frames ``bus.send`` failed to send."""
    rx_errors: int = 0
    """Calls of ``bus.recv`` that raised (the frame, if any, is lost)."""


class CanPlantNode(abc.ABC):
    """A plant on a CAN bus without its physics (the module docstring lists the hooks).

    :param bus: any python-can bus (not owned: the caller shuts it down).
    :param db: the DBC of the node's frames.
    :param command: the name of the command message (in ``db``).
    :param schedule: sample time, publication periods, ground-truth rows per sample.
    :param command_cycle: the command message's cycle time [s]: the E2E receive cycle and
        the default ``command_timeout``.
    :param delay: command-to-actuator delay [s].
    :param hold_time: the last valid level acts this long after the last valid command [s];
        must exceed ``delay``.
    :param command_timeout: no valid command for this long counts as ``timeout`` [s]; None:
        2.5 command cycles.
    :param failsafe_level: the level acting before the first valid command, after
        ``hold_time`` and on a sequence error.
    :param encoder, decoder: the codec of ``db``.
    :param faults: the fault injector of the published frames.
    :param seed: seed of ``_rng`` (the sensor noise; None: not reproducible).
    :param log_interval: at most one warning per reason per this many simulated seconds
        (to the logger of the subclass's module).
    :param recorder: optional ``write(row)`` sink of ground-truth rows (``_truth_row``).
    :param bus_log: optional ``can.Listener`` getting every frame sent (``is_rx=False``) and
        received (``is_rx=True``), stamped with simulated time, without channel.

    Attributes: ``t`` simulated time [s], ``k`` sample index, ``x`` plant state (a copy),
    ``sample_time``, ``delay``, ``hold_time``, ``command_timeout``, ``commanded_level``
    (the last valid command's level, None before the first), ``applied_level`` (the level
    acting), ``rejections`` (Counter per reason), ``stats`` (:class:`NodeStats`),
    ``faults`` (:class:`FaultInjector`).

    :raises PlantConfigError: if ``hold_time`` does not exceed ``delay``.
    """

    #: What the warnings call the delay, the failsafe level and a level that follows
    #: (``{level}`` is the level's value).
    DELAY_NAME = "delay"
    FAILSAFE_TEXT = "failsafe level {level}"
    FOLLOW_TEXT = "level {level} follows"

    _x: np.ndarray

    def __init__(self, bus: can.BusABC, db: Database, command: str, *, schedule: NodeSchedule,
                 command_cycle: float, delay: float, hold_time: float, command_timeout: Optional[float],
                 failsafe_level: int, encoder: FrameEncoder, decoder: FrameDecoder,
                 faults: FaultInjector, seed: Optional[int], log_interval: float,
                 recorder: Optional[GroundTruthSink] = None,
                 bus_log: Optional[can.Listener] = None) -> None:
        self.bus = bus
        self.recorder = recorder
        self.bus_log = bus_log
        self.encoder = encoder
        self.decoder = decoder
        self.faults = faults
        self.sample_time = schedule.sample_time
        self._period_ticks = dict(schedule.period_ticks)
        self._n_record = schedule.n_record
        self._set_command(db, command, command_cycle, delay, hold_time, command_timeout)
        self._failsafe_level = failsafe_level
        self._rng = np.random.default_rng(seed)
        self._log = logging.getLogger(type(self).__module__)
        self._warn = RateLimitedLog(self._log, log_interval)

        self.t = 0.0
        self.k = 0
        self.started = False
        self.commanded_level: Optional[int] = None
        self.applied_level = failsafe_level
        self._pending: deque[tuple[float, int]] = deque()   # (effect time, level)
        self._last_valid: Optional[float] = None             # arrival time of the last valid command
        self._failsafe = False
        self._missing = False
        self._sequence_error = False                         # in this command cycle
        self.rejections: collections.Counter[str] = collections.Counter()
        self.stats = NodeStats()

    def _set_command(self, db: Database, command: str, cycle: float, delay: float, hold_time: float,
                     command_timeout: Optional[float]) -> None:
        """The command message, its id, the names of the DBC's ids, delay, hold time and timeout."""
        self._command = command
        self._command_id = db.get_message_by_name(command).frame_id
        self._names_by_id = {m.frame_id: m.name for m in db.messages}
        self.delay = delay
        self.hold_time = hold_time
        if not hold_time > delay:
            raise PlantConfigError(f"hold_time: {hold_time} s must exceed the {self.DELAY_NAME} {delay} s")
        self.command_timeout = 2.5 * cycle if command_timeout is None else command_timeout
        self._command_ticks = max(1, round(cycle / self.sample_time))

    # ------------------------------------------------------------------ physics hooks
    @abc.abstractmethod
    def _integrate(self, duration: float) -> None:
        """Advance ``_x`` by ``duration`` s with ``applied_level`` acting."""

    @abc.abstractmethod
    def _measure(self) -> object:
        """What the sensors see at ``t`` (before noise), handed to :meth:`_signals`."""

    @abc.abstractmethod
    def _signals(self, name: str, measured: object) -> dict[str, float]:
        """The signals of the sensor message ``name`` (SI, noise added)."""

    @abc.abstractmethod
    def _truth_row(self) -> Sequence[float]:
        """The ground-truth row at ``t``."""

    @abc.abstractmethod
    def _command_level(self, frame: DecodedFrame, arrival: float) -> Optional[int]:
        """The level a valid command frame asks for; None: rejected (counted with :meth:`_reject`)."""

    # ------------------------------------------------------------------ state
    @property
    def x(self) -> np.ndarray:
        """The plant state at ``t`` (a copy)."""
        return self._x.copy()

    @property
    def time_since_valid_command(self) -> float:
        """Seconds since the last valid command arrived (inf before the first)."""
        return math.inf if self._last_valid is None else self.t - self._last_valid

    # ------------------------------------------------------------------ public API
    def start(self) -> list[can.Message]:
        """Publish the frames of sample 0 and record the initial row (once).

        :raises RuntimeError: if called a second time.
        """
        if self.started:
            raise RuntimeError(f"{type(self).__name__}.start() called twice")
        self.started = True
        self._record()
        return self._publish()

    def step_sample(self) -> list[can.Message]:
        """Simulate one sample time with the applied level (and any switches falling due
        inside it), record, then publish the frames due at the new sample; returns the
        frames sent."""
        if not self.started:
            self.start()
        ts, rp = self.sample_time, self.sample_time / self._n_record
        t_k = self.k * ts
        for j in range(1, self._n_record + 1):
            self._advance_to((self.k + 1) * ts if j == self._n_record else t_k + j * rp)
            if j < self._n_record:
                self._record()
        self.k += 1
        self.t = self.k * ts
        self._update_level(self.t)
        self._check_missing()
        if self.k % self._command_ticks == 0:
            self.decoder.check(self._command)   # E2E: a command cycle without any frame widens the window
            self._sequence_error = False        # a new command cycle
        self._record()
        self.stats.samples += 1
        return self._publish()

    def receive(self, timeout: float = 0.0) -> Optional[can.Message]:
        """One frame from the bus (``bus.recv(timeout)``), not yet handled; None: none arrived.

        A failing ``bus.recv`` (a garbled datagram, a ``can.CanError``, a backend
        error) must not end a run: it is counted in ``stats.rx_errors``, logged
        rate-limited and reads as "no frame".
        """
        try:
            return self.bus.recv(timeout=timeout)
        except Exception as exc:  # noqa: BLE001 - whatever the backend raises, the plant goes on
            self.stats.rx_errors += 1
            self._warn.warning("rx", self.t, f"receiving failed: {type(exc).__name__}: {exc}")
            self._log.debug("bus.recv failed", exc_info=True)
            return None

    def poll_commands(self, timeout: float = 0.0) -> int:
        """Handle every frame waiting on the bus, at arrival time ``t``.

        If none of them is a command, wait up to ``timeout`` wall seconds for one (then
        drain what else is waiting). Returns the number of command frames handled, valid
        or not (0: none arrived).
        """
        deadline = time.perf_counter() + timeout
        n_cmd = 0
        while True:
            wait = 0.0 if n_cmd else max(0.0, deadline - time.perf_counter())
            msg = self.receive(timeout=wait)
            if msg is None:
                if n_cmd or wait <= 0.0:
                    return n_cmd
                continue
            if self._is_command(msg):
                n_cmd += 1
            self.handle_message(msg)

    def handle_message(self, msg: can.Message,
                       arrival_time: Optional[float] = None) -> Optional[DecodedFrame]:
        """Decode one received frame and apply it if it is a valid command.

        ``arrival_time`` [s, simulated] defaults to ``t`` (never earlier than ``t``).
        Returns the :class:`dbc.codec.DecodedFrame` (None: rejected). Other messages are
        ignored; rejected commands are counted.
        """
        arrival = self.t if arrival_time is None else max(self.t, arrival_time)
        self._note_received(msg, arrival)
        is_command = self._is_command(msg)
        try:
            frame = self.decoder.decode(msg)
        except FrameError as exc:
            if not is_command:
                self.stats.ignored_frames += 1
                return None
            self._reject(exc.reason, arrival, str(exc))
            if isinstance(exc, CounterError):
                self._close_on_sequence_error(arrival)
            return None
        if frame.name != self._command:
            self.stats.ignored_frames += 1
            return frame
        level = self._command_level(frame, arrival)
        if level is None:
            return None
        self.stats.commands_valid += 1
        self.stats.commands_lost += frame.lost
        if self._sequence_error:      # another command of this cycle was out of sequence
            self.stats.commands_distrusted += 1
        else:
            self._accept(level, arrival)
        return frame

    def summary(self) -> dict:
        """Counters of the run so far, JSON-serialisable."""
        s = self.stats
        return {
            "t": self.t, "samples": s.samples,
            "frames_sent": dict(s.frames_sent), "frames_received": s.frames_received,
            "frames_received_by_message": dict(s.received),
            "commands_valid": s.commands_valid, "commands_lost": s.commands_lost,
            "commands_distrusted": s.commands_distrusted, "sequence_failsafes": s.sequence_failsafes,
            "rejections": dict(self.rejections), "ignored_frames": s.ignored_frames,
            "failsafe_entries": s.failsafe_entries, "tx_errors": s.tx_errors, "rx_errors": s.rx_errors,
            "faults_applied": {f"{k}:{m}": n for (k, m), n in self.faults.applied.items()},
        }

    # ------------------------------------------------------------------ commands
    def _message_name(self, msg: can.Message) -> str:
        """The DBC name of a frame's id (``"unknown"`` for other ids and extended frames)."""
        name = None if msg.is_extended_id else self._names_by_id.get(msg.arbitration_id)
        return name or "unknown"

    def _is_command(self, msg: can.Message) -> bool:
        return msg.arbitration_id == self._command_id and not msg.is_extended_id

    def _note_received(self, msg: can.Message, arrival: float) -> None:
        """Count a received frame and hand it to the bus log, stamped with its arrival time."""
        self.stats.frames_received += 1
        self.stats.received[self._message_name(msg)] += 1
        if self.bus_log is None:
            return
        logged = copy.copy(msg)
        logged.timestamp, logged.is_rx, logged.channel = arrival, True, None   # one bus per log
        self.bus_log.on_message_received(logged)

    def _reject(self, reason: str, t: float, text: str) -> None:
        """Count an invalid command frame under ``reason`` and log it rate-limited."""
        self.rejections[reason] += 1
        self._warn.warning(reason, t, f"invalid {self._command} rejected: {text}")

    def _accept(self, level: int, arrival: float) -> None:
        """A valid, trusted command: its level acts ``delay`` s after its arrival."""
        if self._failsafe:
            self._log.info("t = %.3f s: valid %s again, %s after %.1f ms", arrival, self._command,
                           self.FOLLOW_TEXT.format(level=level), 1e3 * self.delay)
        self.commanded_level = level
        self._last_valid = arrival
        self._failsafe = False
        self._missing = False
        self._pending.append((arrival + self.delay, level))

    def _enter_failsafe(self) -> str:
        """Apply the failsafe level now, dropping the pending switches; what the warning says."""
        self._pending.clear()
        self.applied_level = self._failsafe_level
        return self.FAILSAFE_TEXT.format(level=self.applied_level)

    def _close_on_sequence_error(self, t: float) -> None:
        """A command out of sequence: close the command path for this cycle (the failsafe level now,
        the clutch: both valves closed; no command of this cycle obeyed)."""
        self._sequence_error = True
        self.stats.sequence_failsafes += 1
        text = self._enter_failsafe()
        if not self._failsafe:
            self._failsafe = True
            self.stats.failsafe_entries += 1
            self._warn.warning("sequence", t, f"{self._command} stream out of sequence "
                                              f"(a second sender?): {text}")

    def _update_level(self, t: float) -> None:
        """Apply the level switches due at or before t (effects, then the hold-time failsafe)."""
        while self._pending and self._pending[0][0] <= t + _EPS:
            self.applied_level = self._pending.popleft()[1]
        if (self._last_valid is not None and not self._failsafe
                and t >= self._last_valid + self.hold_time - _EPS):
            self._failsafe = True
            text = self._enter_failsafe()
            self.stats.failsafe_entries += 1
            self._warn.warning("failsafe", t, f"no valid {self._command} for {self.hold_time * 1e3:.0f} ms: {text}")

    def _check_missing(self) -> None:
        ref = 0.0 if self._last_valid is None else self._last_valid
        if not self._missing and self.t - ref > self.command_timeout + _EPS:
            self._missing = True
            self.rejections["timeout"] += 1
            self._warn.warning("timeout", self.t, f"no valid {self._command} for "
                                                  f"{self.command_timeout * 1e3:.0f} ms (missing)")

    # ------------------------------------------------------------------ simulation and frames
    def _next_switch(self) -> float:
        t_next = self._pending[0][0] if self._pending else math.inf
        if self._last_valid is not None and not self._failsafe:
            t_next = min(t_next, self._last_valid + self.hold_time)
        return t_next

    def _advance_to(self, t_end: float) -> None:
        """Run the plant to ``t_end``, splitting at every level switch."""
        while True:
            self._update_level(self.t)
            if self.t >= t_end - _EPS:
                return
            t_next = min(t_end, max(self._next_switch(), self.t))
            if t_next - self.t > _EPS:
                self._integrate(t_next - self.t)
            self.t = t_next

    def _record(self) -> None:
        if self.recorder is not None:
            self.recorder.write(self._truth_row())

    def _publish(self) -> list[can.Message]:
        """Send the sensor messages due at sample ``k``; returns the frames sent."""
        due = [name for name, ticks in self._period_ticks.items() if self.k % ticks == 0]
        if not due:
            return []
        measured = self._measure()
        sent = []
        for name in due:
            try:
                msg = self.faults.encode(self.encoder, name, self._signals(name, measured), self.t)
            except EncodeError as exc:  # a value the clamp to the DBC range cannot mend (NaN)
                self._warn.warning("encode", self.t, f"{name} not sent: {exc}")
                continue
            if msg is not None and self._send(name, msg):
                sent.append(msg)
        return sent

    def _send(self, name: str, msg: can.Message) -> bool:
        """Put one frame on the bus (stamped with ``t``); False: the bus refused it (counted)."""
        msg.timestamp = self.t
        msg.is_rx = False
        try:
            self.bus.send(msg)
        except can.CanError as exc:
            self.stats.tx_errors += 1
            self._warn.warning("tx", self.t, f"{name} not sent: {exc}")
            return False
        self.stats.frames_sent[name] += 1
        if self.bus_log is not None:
            self.bus_log.on_message_received(msg)
        return True
