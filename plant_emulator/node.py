"""The CAN plant node: the full clutch model behind the CAN contract.

:class:`PlantNode` integrates the full 5th-order model
(:func:`plant_emulator.physics.full_advance`, internal step ``dt``) and talks to
a controller over any python-can bus through the DBC codec
(:mod:`dbc.codec`: AliveCounter, CRC, scaling and quantization):

- receives ``ValveCommand`` frames; a valid command takes effect
  ``valve_delay`` s after it arrived (default ``ClutchParams.valve_delay``);
- publishes ``ClutchPosition``, ``ClutchPressure`` and ``PlantTruth`` at their
  DBC cycle times, with seeded Gaussian sensor noise, clamped to the DBC
  signal ranges (a saturating sensor);
- invalid commands (bad CRC, AliveCounter repeated / out of sequence /
  resynchronising (the codec's E2E profile 1 check, one receive cycle per
  ValveCommand cycle), wrong length, out of range)
  and missing ones (no valid command for ``command_timeout``) are counted per
  reason in :attr:`PlantNode.rejections` and logged rate-limited. Like a real
  actuator it keeps the last valid valve state for ``hold_time`` s after the
  last valid command, then closes both valves (applied valve 0 CLOSED, the
  HOLD flow) until a valid command arrives (and its delay has passed).
  Before the first valid command the valves are closed;
- a ValveCommand stream out of sequence (a REPEATED, WRONG_SEQUENCE or SYNC outcome:
  a second sender, a replay, a reset controller) closes both valves at once, and no
  command of that command cycle is obeyed, not even a valid one (it may be the
  attacker's): an injected command stream beside the controller's keeps the valves
  closed (``stats.sequence_failsafes``, ``stats.commands_distrusted``);
- with SecOC keys (``keys``, :mod:`dbc.secoc`) its sensor frames go out authenticated
  (CAN FD, freshness value, MAC) and a ValveCommand must be authentic: a classical
  frame, a wrong MAC or a stale freshness value is rejected and counted like any
  invalid command (``not_secured``, ``bad_mac``, ``stale_freshness``), i.e. treated as
  no command;
- survives whatever the bus does: a failing ``bus.recv`` (e.g. udp_multicast's
  "could not unpack received message") or ``bus.send`` is counted
  (``stats.rx_errors`` / ``stats.tx_errors``) and logged rate-limited;
- records the ground truth (a :class:`plant_emulator.recorder.Recorder`: ``truth.csv``,
  crash-safe and rotated) and every frame sent or received (a
  :class:`qempc.logfiles.BusLog`, or any ``can.Listener``);
- injects faults on its frames (:mod:`plant_emulator.faults`).

Settings are a :class:`plant_emulator.nodeconfig.NodeConfig`.

Time: ``node.t`` is the simulated time [s]; sample k is at ``k * sample_time``.
Frame timestamps (sent frames and the bus log) are simulated time. The node
never reads a wall clock itself; a clock (:mod:`plant_emulator.clock`) or a
harness drives it. The lockstep harness protocol::

    node = PlantNode(bus, params, config, recorder=rec, bus_log=logger)
    node.start()                      # publishes the frames of sample 0 (t = 0)
    for k in range(n):
        ...controller reads the frames and sends ValveCommand...
        node.poll_commands(timeout=1.0)   # applies the answer (arrival time = node.t)
        node.step_sample()            # simulates [t_k, t_k+1], publishes sample k+1

or ``LockstepClock().run(node, duration)`` / ``RealtimeClock().run(node, None)``.
The node does not own the bus, recorder or logger: the caller closes them
(use ``with`` blocks / ``contextlib.ExitStack``).
"""
from __future__ import annotations

import collections
import copy
import logging
import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Optional, Protocol, Sequence

import can
import numpy as np

import dbc
from dbc.codec import DecodedFrame, EncodeError, FrameDecoder, FrameEncoder, FrameError
from dbc.errors import CounterError
from dbc.secoc import KeyRing

from .errors import PlantConfigError
from .faults import TIME_EPS as _EPS
from .faults import FaultInjector
from .nodeconfig import PUBLISHED, STATE_NAMES, NodeConfig
from .params import ClutchParams
from .physics import HOLD, full_advance, valve_flow

__all__ = ["PlantNode", "NodeStats", "CLOSED", "COMMAND", "PUBLISHED"]

log = logging.getLogger(__name__)

COMMAND = "ValveCommand"
#: Applied valve value meaning "both valves closed after a command timeout" (PlantTruth.AppliedValve).
CLOSED = dbc.choices("PlantTruth", "AppliedValve")["CLOSED"]


class GroundTruthSink(Protocol):
    """Where the node writes ground-truth rows (:data:`plant_emulator.recorder.COLUMNS`)."""

    def write(self, row: Sequence[float]) -> None: ...


def _whole_multiple(long: float, short: float) -> Optional[int]:
    """``long / short`` if it is a whole number >= 1 (to 1e-6), else None."""
    ratio = long / short
    if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
        return None
    return int(round(ratio))


class _RateLimitedLog:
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


@dataclass
class NodeStats:
    """Counters of a node run (see :meth:`PlantNode.summary`)."""

    samples: int = 0
    """Samples simulated (``step_sample`` calls)."""
    frames_sent: collections.Counter = field(default_factory=collections.Counter)
    """Frames put on the bus, per message name."""
    frames_received: int = 0
    """Frames handled (any id, valid or not)."""
    ignored_frames: int = 0
    """Frames that are not ValveCommand (decoded or not)."""
    received: collections.Counter = field(default_factory=collections.Counter)
    """Frames handled per message name (``"unknown"``: an id outside the DBC), valid or not."""
    commands_valid: int = 0
    """ValveCommand frames accepted."""
    commands_lost: int = 0
    """ValveCommand frames missing by the AliveCounter jumps of accepted ones."""
    failsafe_entries: int = 0
    """Times both valves closed after ``hold_time`` without a valid command."""
    sequence_failsafes: int = 0
    """ValveCommand frames out of sequence (repeated, wrong sequence, resynchronising) that
    closed the valves at once."""
    commands_distrusted: int = 0
    """Valid ValveCommand frames not obeyed: in a command cycle with a sequence error."""
    tx_errors: int = 0
    """Frames ``bus.send`` failed to send."""
    rx_errors: int = 0
    """Calls of ``bus.recv`` that raised (the frame, if any, is lost)."""


class PlantNode:
    """The clutch actuator on a CAN bus (see the module docstring for the protocol).

    :param bus: any python-can bus (not owned: the caller shuts it down).
    :param params: clutch parameters (default: :class:`ClutchParams` defaults).
    :param config: node settings (default: :class:`NodeConfig` defaults).
    :param recorder: optional object with ``write(row)`` getting ground-truth
        rows (:data:`plant_emulator.recorder.COLUMNS`), e.g. a ``Recorder``.
    :param bus_log: optional ``can.Listener`` (a :class:`qempc.logfiles.BusLog`, ``can.Logger(...)``)
        getting every frame sent (``is_rx=False``) and received (``is_rx=True``),
        stamped with simulated time (received: the arrival time used) and
        without channel (one bus per log).
    :param encoder, decoder: :mod:`dbc.codec` instances (default: new ones, with ``keys``).
    :param keys: SecOC keys of the session (None: classical frames, no authentication);
        used by the default encoder and decoder.

    Attributes: ``t`` simulated time [s], ``k`` sample index, ``x`` state
    ``[y, v, p_A, p_B, z]`` (read only), ``sample_time``, ``valve_delay``,
    ``commanded_valve`` (last valid command, 0 before any), ``applied_valve``
    (0 CLOSED, 1 VENT, 2 HOLD, 3 FILL), ``rejections`` (Counter: bad_crc,
    counter (repeated), wrong_sequence, sync, bad_length, out_of_range, bad_frame_type, timeout), ``stats``
    (:class:`NodeStats`), ``faults`` (:class:`FaultInjector`).

    :raises PlantConfigError: if ``sample_time``, ``record_period``, ``dt`` or ``hold_time`` do not
        fit the frame cycle times, each other or the valve delay.
    """

    def __init__(self, bus: can.BusABC, params: Optional[ClutchParams] = None,
                 config: Optional[NodeConfig] = None, *, recorder: Optional[GroundTruthSink] = None,
                 bus_log: Optional[can.Listener] = None, encoder: Optional[FrameEncoder] = None,
                 decoder: Optional[FrameDecoder] = None, keys: Optional[KeyRing] = None) -> None:
        self.bus = bus
        self.params = params if params is not None else ClutchParams()
        self.config = config if config is not None else NodeConfig()
        self.recorder = recorder
        self.bus_log = bus_log
        self.encoder = encoder if encoder is not None else FrameEncoder(keys=keys)
        self.decoder = decoder if decoder is not None else FrameDecoder(keys=keys)
        self._prm = self.params.as_array()
        self._set_schedule(self.config)
        self._set_contract(self.config)
        self._x = self._initial_state(self.config)
        # load/compile the numba physics now, not in the first (realtime) sample
        full_advance(self._x.copy(), HOLD, self.config.dt, self.config.dt, self._prm)
        valve_flow(self._x[2], HOLD, self._prm)
        self._rng = np.random.default_rng(self.config.seed)
        self.faults = FaultInjector(self.config.faults, saturate=True)   # sensors saturate at the DBC range
        self._warn = _RateLimitedLog(log, self.config.log_interval)

        self.t = 0.0
        self.k = 0
        self.started = False
        self.commanded_valve = 0
        self.applied_valve = CLOSED
        self._pending: deque[tuple[float, int]] = deque()   # (effect time, valve)
        self._last_valid: Optional[float] = None             # arrival time of the last valid command
        self._failsafe = False
        self._missing = False
        self._sequence_error = False                         # in this command cycle
        self.rejections: collections.Counter[str] = collections.Counter()
        self.stats = NodeStats()

    def _set_schedule(self, cfg: NodeConfig) -> None:
        """Sample time, publication periods, record rows per sample, valve delay and timeouts."""
        cycles = {name: dbc.cycle_time(name) for name in cfg.publish}
        ts = cfg.sample_period()
        self.sample_time = ts
        self._period_ticks: dict[str, int] = {}
        for name, cycle in cycles.items():
            ticks = _whole_multiple(cycle, ts)
            if ticks is None:
                raise PlantConfigError(f"sample_time: {ts} s does not divide the {name} cycle time {cycle} s")
            self._period_ticks[name] = ticks
        rp = cfg.record_period if cfg.record_period is not None else ts
        n_record = _whole_multiple(ts, rp)
        if n_record is None:
            raise PlantConfigError(f"record_period: {rp} s must divide sample_time {ts} s")
        self._n_record = n_record
        if cfg.dt > ts:
            raise PlantConfigError(f"dt: {cfg.dt} s exceeds sample_time {ts} s")
        self.valve_delay = self.params.valve_delay if cfg.valve_delay is None else cfg.valve_delay
        if not cfg.hold_time > self.valve_delay:
            raise PlantConfigError(f"hold_time: {cfg.hold_time} s must exceed the valve delay {self.valve_delay} s")
        self.command_timeout = (2.5 * dbc.cycle_time(COMMAND) if cfg.command_timeout is None
                                else cfg.command_timeout)
        self._command_ticks = max(1, round(dbc.cycle_time(COMMAND) / ts))

    def _set_contract(self, cfg: NodeConfig) -> None:
        """The ValveCommand frame id and the names of the DBC's frame ids."""
        db = dbc.load_database()
        self._command_id = db.get_message_by_name(COMMAND).frame_id
        self._names_by_id = {m.frame_id: m.name for m in db.messages}

    def _initial_state(self, cfg: NodeConfig) -> np.ndarray:
        """``[y, v, p_A, p_B, z]``: released clutch at rest at ambient pressure, overridden by ``initial``."""
        init = {"y": self.params.y_stop_min, "v": 0.0, "p_A": self.params.P_0,
                "p_B": self.params.P_0, "z": 0.0, **cfg.initial}
        return np.array([init[name] for name in STATE_NAMES], dtype=np.float64)

    # ------------------------------------------------------------------ state
    @property
    def x(self) -> np.ndarray:
        """State ``[y, v, p_A, p_B, z]`` at ``t`` (a copy)."""
        return self._x.copy()

    @property
    def time_since_valid_command(self) -> float:
        """Seconds since the last valid command arrived (inf before the first)."""
        return math.inf if self._last_valid is None else self.t - self._last_valid

    def _physics_valve(self) -> int:
        return HOLD if self.applied_valve == CLOSED else self.applied_valve

    # ------------------------------------------------------------------ public API
    def start(self) -> list[can.Message]:
        """Publish the frames of sample 0 and record the initial row (once).

        :raises RuntimeError: if called a second time.
        """
        if self.started:
            raise RuntimeError("PlantNode.start() called twice")
        self.started = True
        self._record()
        return self._publish()

    def step_sample(self) -> list[can.Message]:
        """Simulate one sample time with the applied valve (and any valve switches
        falling due inside it), record, then publish the frames due at the new
        sample; returns the frames sent."""
        if not self.started:
            self.start()
        ts, rp = self.sample_time, self.sample_time / self._n_record
        t_k = self.k * ts
        for j in range(1, self._n_record + 1):
            t_end = (self.k + 1) * ts if j == self._n_record else t_k + j * rp
            self._advance_to(t_end)
            if j < self._n_record:
                self._record()
        self.k += 1
        self.t = self.k * ts
        self._update_valve(self.t)
        self._check_missing()
        if self.k % self._command_ticks == 0:
            self.decoder.check(COMMAND)     # E2E: a command cycle without any frame widens the counter window
            self._sequence_error = False    # a new command cycle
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
            log.debug("bus.recv failed", exc_info=True)
            return None

    def poll_commands(self, timeout: float = 0.0) -> int:
        """Handle every frame waiting on the bus, at arrival time ``t``.

        If none of them is a ValveCommand, wait up to ``timeout`` wall seconds
        for one (then drain what else is waiting). Returns the number of
        ValveCommand frames handled, valid or not (0: none arrived).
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
        """Decode one received frame and apply it if it is a valid ValveCommand.

        ``arrival_time`` [s, simulated] defaults to ``t`` (never earlier than
        ``t``). Returns the :class:`dbc.codec.DecodedFrame` (None: rejected).
        Other messages are ignored; rejected ValveCommand frames are counted.
        """
        arrival = self.t if arrival_time is None else max(self.t, arrival_time)
        self.stats.frames_received += 1
        self.stats.received[self._message_name(msg)] += 1
        if self.bus_log is not None:
            logged = copy.copy(msg)
            logged.timestamp = arrival
            logged.is_rx = True
            logged.channel = None   # one bus per log; backend channel names break some formats
            self.bus_log.on_message_received(logged)
        is_command = self._is_command(msg)
        try:
            frame = self.decoder.decode(msg)
        except FrameError as exc:
            if is_command:
                self.rejections[exc.reason] += 1
                self._warn.warning(exc.reason, arrival, f"invalid ValveCommand rejected: {exc}")
                if isinstance(exc, CounterError):
                    self._close_on_sequence_error(arrival)
            else:
                self.stats.ignored_frames += 1
            return None
        if frame.name != COMMAND:
            self.stats.ignored_frames += 1
            return frame
        valve = int(frame.signals["ValveState"])
        self.stats.commands_valid += 1
        self.stats.commands_lost += frame.lost
        if self._sequence_error:      # another command of this cycle was out of sequence
            self.stats.commands_distrusted += 1
            return frame
        if self._failsafe:
            log.info("t = %.3f s: valid ValveCommand again, valves follow after %.1f ms",
                     arrival, 1e3 * self.valve_delay)
        self.commanded_valve = valve
        self._last_valid = arrival
        self._failsafe = False
        self._missing = False
        self._pending.append((arrival + self.valve_delay, valve))
        return frame

    def _close_on_sequence_error(self, t: float) -> None:
        """A ValveCommand out of sequence: close both valves now, obey no command of this cycle."""
        self._sequence_error = True
        self.stats.sequence_failsafes += 1
        self._pending.clear()
        self.applied_valve = CLOSED
        if not self._failsafe:
            self._failsafe = True
            self.stats.failsafe_entries += 1
            self._warn.warning("sequence", t, "ValveCommand stream out of sequence (a second sender?): "
                                              "both valves closed")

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

    # ------------------------------------------------------------------ internals
    def _message_name(self, msg: can.Message) -> str:
        """The DBC name of a frame's id (``"unknown"`` for other ids and extended frames)."""
        name = None if msg.is_extended_id else self._names_by_id.get(msg.arbitration_id)
        return name or "unknown"

    def _is_command(self, msg: can.Message) -> bool:
        return msg.arbitration_id == self._command_id and not msg.is_extended_id

    def _update_valve(self, t: float) -> None:
        """Apply the valve switches due at or before t (effects, then the hold-time close)."""
        while self._pending and self._pending[0][0] <= t + _EPS:
            self.applied_valve = self._pending.popleft()[1]
        if (self._last_valid is not None and not self._failsafe
                and t >= self._last_valid + self.config.hold_time - _EPS):
            self._failsafe = True
            self._pending.clear()
            self.applied_valve = CLOSED
            self.stats.failsafe_entries += 1
            self._warn.warning("failsafe", t, f"no valid ValveCommand for {self.config.hold_time * 1e3:.0f} ms: "
                                              "both valves closed")

    def _next_switch(self) -> float:
        t_next = math.inf
        if self._pending:
            t_next = self._pending[0][0]
        if self._last_valid is not None and not self._failsafe:
            t_next = min(t_next, self._last_valid + self.config.hold_time)
        return t_next

    def _advance_to(self, t_end: float) -> None:
        dt = self.config.dt
        while True:
            self._update_valve(self.t)
            if self.t >= t_end - _EPS:
                return
            t_next = min(t_end, max(self._next_switch(), self.t))
            if t_next - self.t > _EPS:
                full_advance(self._x, self._physics_valve(), t_next - self.t, dt, self._prm)
            self.t = t_next

    def _check_missing(self) -> None:
        ref = 0.0 if self._last_valid is None else self._last_valid
        if not self._missing and self.t - ref > self.command_timeout + _EPS:
            self._missing = True
            self.rejections["timeout"] += 1
            self._warn.warning("timeout", self.t,
                               f"no valid ValveCommand for {self.command_timeout * 1e3:.0f} ms (missing)")

    def _record(self) -> None:
        if self.recorder is None:
            return
        x = self._x
        w = valve_flow(x[2], self._physics_valve(), self._prm)
        self.recorder.write((self.t, x[0], x[1], x[2], x[3], x[4],
                             self.commanded_valve, self.applied_valve, w))

    def _signals(self, name: str) -> dict[str, float]:
        x, cfg, rng = self._x, self.config, self._rng
        if name == "ClutchPosition":
            return {"Position": x[0] + (rng.normal(0.0, cfg.position_noise) if cfg.position_noise else 0.0)}
        if name == "ClutchPressure":
            noise = rng.normal(0.0, cfg.pressure_noise, 2) if cfg.pressure_noise else (0.0, 0.0)
            return {"PressureA": x[2] + noise[0], "PressureB": x[3] + noise[1]}
        return {"Velocity": x[1], "FrictionState": x[4], "AppliedValve": self.applied_valve}

    def _publish(self) -> list[can.Message]:
        sent = []
        for name in self.config.publish:
            if self.k % self._period_ticks[name]:
                continue
            try:
                msg = self.faults.encode(self.encoder, name, self._signals(name), self.t)
            except EncodeError as exc:  # pragma: no cover - values are clamped to the DBC ranges
                self._warn.warning("encode", self.t, f"{name} not sent: {exc}")
                continue
            if msg is None:
                continue
            msg.timestamp = self.t
            msg.is_rx = False
            try:
                self.bus.send(msg)
            except can.CanError as exc:
                self.stats.tx_errors += 1
                self._warn.warning("tx", self.t, f"{name} not sent: {exc}")
                continue
            self.stats.frames_sent[name] += 1
            if self.bus_log is not None:
                self.bus_log.on_message_received(msg)
            sent.append(msg)
        return sent
