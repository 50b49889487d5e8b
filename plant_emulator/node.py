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
- invalid commands (bad CRC, repeated counter, wrong length, out of range)
  and missing ones (no valid command for ``command_timeout``) are counted per
  reason in :attr:`PlantNode.rejections` and logged rate-limited. Like a real
  actuator it keeps the last valid valve state for ``hold_time`` s after the
  last valid command, then closes both valves (applied valve 0 CLOSED, the
  HOLD flow) until a valid command arrives (and its delay has passed).
  Before the first valid command the valves are closed;
- records the ground truth (a :class:`plant_emulator.recorder.Recorder`) and
  every frame sent or received (any ``can.Listener``, e.g. ``can.Logger``);
- injects faults (:class:`InjectedFault`): stop publishing a message, corrupt
  its CRC, repeat its AliveCounter, send it with a wrong length, bias a signal,
  each in a time window.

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
import tomllib
from collections import deque
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Mapping, Optional

import can
import numpy as np

from .errors import PlantConfigError
from .params import ClutchParams
from .physics import HOLD, full_advance, valve_flow

if TYPE_CHECKING:  # pragma: no cover
    from .clock import Clock, ClockStats

log = logging.getLogger(__name__)

#: Applied valve value meaning "both valves closed after a command timeout" (PlantTruth.AppliedValve).
CLOSED = 0
#: Messages the node publishes by default.
PUBLISHED: tuple[str, ...] = ("ClutchPosition", "ClutchPressure", "PlantTruth")
COMMAND = "ValveCommand"
_EPS = 1e-9

#: Fault kinds of :class:`InjectedFault`.
FAULT_KINDS = ("drop", "corrupt_crc", "repeat_counter", "wrong_length", "bias")


# --------------------------------------------------------------------------- faults

@dataclass(frozen=True)
class InjectedFault:
    """One fault on one message during ``start <= t < stop`` (simulated seconds).

    kinds: ``drop`` (the frame is not sent and its AliveCounter does not
    advance: a sender that falls silent), ``corrupt_crc`` (the Crc byte is
    inverted), ``repeat_counter`` (fresh data sent with the previous
    AliveCounter, valid CRC), ``wrong_length`` (the last data byte is cut off),
    ``bias`` (``value`` in SI units added to ``signal`` before encoding).
    """

    kind: str
    message: str
    start: float = 0.0
    stop: float = math.inf
    signal: Optional[str] = None
    value: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise PlantConfigError(f"fault kind {self.kind!r}: must be one of {', '.join(FAULT_KINDS)}")
        import dbc
        try:
            msg = dbc.load_database().get_message_by_name(self.message)
        except KeyError:
            raise PlantConfigError(f"fault {self.kind}: unknown message {self.message!r}") from None
        if not (isinstance(self.start, (int, float)) and isinstance(self.stop, (int, float))
                and 0.0 <= self.start < self.stop):
            raise PlantConfigError(f"fault {self.kind} on {self.message}: need 0 <= start < stop, "
                                   f"got start={self.start!r}, stop={self.stop!r}")
        if self.kind == "bias":
            from dbc.codec import COUNTER_SIGNAL, CRC_SIGNAL

            names = [s.name for s in msg.signals if s.name not in (CRC_SIGNAL, COUNTER_SIGNAL)]
            if self.signal not in names:
                raise PlantConfigError(f"fault bias on {self.message}: signal must be one of "
                                       f"{', '.join(names)}, got {self.signal!r}")
            if (not isinstance(self.value, (int, float)) or isinstance(self.value, bool)
                    or not math.isfinite(self.value)):
                raise PlantConfigError(f"fault bias on {self.message}.{self.signal}: value must be finite")
        elif self.signal is not None:
            raise PlantConfigError(f"fault {self.kind}: 'signal' applies to bias faults only")

    def active(self, t: float) -> bool:
        return self.start - _EPS <= t < self.stop - _EPS

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], where: str = "fault") -> "InjectedFault":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise PlantConfigError(f"{where}: unknown key(s) {', '.join(unknown)} "
                                   f"(expected {', '.join(sorted(known))})")
        for key in ("kind", "message"):
            if not isinstance(values.get(key), str):
                raise PlantConfigError(f"{where}: {key!r} must be a string")
        try:
            return cls(**dict(values))
        except PlantConfigError as exc:
            raise PlantConfigError(f"{where}: {exc}") from None
        except TypeError as exc:
            raise PlantConfigError(f"{where}: {exc}") from None


class FaultInjector:
    """Encodes frames through the codec with the active :class:`InjectedFault` s applied.

    ``applied[(kind, message)]`` counts the frames each fault changed (or dropped).
    """

    def __init__(self, faults: Iterable[InjectedFault] = ()) -> None:
        import dbc
        from dbc.codec import CRC_SIGNAL

        self.faults = tuple(faults)
        self.applied: collections.Counter[tuple[str, str]] = collections.Counter()
        self._db = dbc.load_database()
        self._crc_signal = CRC_SIGNAL
        self._last_counter: dict[str, int] = {}
        self._track_counter = {f.message for f in self.faults if f.kind == "repeat_counter"}

    def encode(self, encoder, name: str, signals: Mapping[str, float], t: float,
               clamp=None) -> Optional[can.Message]:
        """``encoder.encode(name, signals)`` with the faults active at t; None: dropped.

        ``clamp(name, signal, value)``, if given, is applied after any bias (a
        saturating sensor).
        """
        from dbc.codec import COUNTER_SIGNAL

        active = [f for f in self.faults if f.message == name and f.active(t)]
        kinds = {f.kind for f in active}
        if "drop" in kinds:
            self.applied[("drop", name)] += 1
            return None
        values = dict(signals)
        for f in active:
            if f.kind == "bias":
                values[f.signal] = values[f.signal] + f.value
                self.applied[("bias", name)] += 1
        if clamp is not None:
            values = {s: clamp(name, s, v) for s, v in values.items()}
        counter = None
        if "repeat_counter" in kinds and name in self._last_counter:
            counter = self._last_counter[name]
            self.applied[("repeat_counter", name)] += 1
        msg = encoder.encode(name, values, counter=counter)
        m = self._db.get_message_by_name(name)
        if name in self._track_counter:
            self._last_counter[name] = int(m.decode(bytes(msg.data), decode_choices=False,
                                                    scaling=False)[COUNTER_SIGNAL])
        if "corrupt_crc" in kinds:
            data = bytearray(msg.data)
            data[m.get_signal_by_name(self._crc_signal).start // 8] ^= 0xFF
            msg.data = data
            self.applied[("corrupt_crc", name)] += 1
        if "wrong_length" in kinds:
            msg.data = bytearray(msg.data[:-1])
            msg.dlc = len(msg.data)
            self.applied[("wrong_length", name)] += 1
        return msg


# --------------------------------------------------------------------------- config

@dataclass(frozen=True)
class NodeConfig:
    """Settings of the plant node (``[node]`` of ``configs/plant.toml``); SI units.

    :param dt: internal integration step of the full model [s].
    :param sample_time: base period [s]; None: the shortest cycle time of the
        published messages (10 ms). Every cycle time must be a multiple of it.
    :param record_period: ground-truth row period [s], divides sample_time; None: sample_time.
    :param seed: seed of the sensor noise (None: not reproducible).
    :param position_noise: standard deviation of the position sensor noise [m].
    :param pressure_noise: standard deviation of the pressure sensor noise [Pa].
    :param valve_delay: command-to-valve delay [s]; None: ``ClutchParams.valve_delay``.
    :param hold_time: after the last valid command the last valve state is kept
        this long, then both valves close [s]; must exceed the valve delay.
    :param command_timeout: a command is missing (counted as ``timeout``) when
        no valid one arrived for this long [s]; None: 2.5 ValveCommand cycles.
    :param publish: messages to publish (subset of :data:`PUBLISHED`).
    :param log_interval: at most one warning per reason per this many simulated seconds.
    :param answer_timeout: lockstep clock: wall seconds to wait for each answer.
    :param late_tolerance: realtime clock: lateness counted as overrun [s]; None: Ts/10.
    :param initial: initial state ``{"y", "v", "p_A", "p_B", "z"}``; missing
        entries: released clutch at rest at ambient pressure.
    :param faults: injected faults on the published frames.
    """

    dt: float = 1e-4
    sample_time: Optional[float] = None
    record_period: Optional[float] = 1e-3
    seed: Optional[int] = 0
    position_noise: float = 5e-6
    pressure_noise: float = 200.0
    valve_delay: Optional[float] = None
    hold_time: float = 0.05
    command_timeout: Optional[float] = None
    publish: tuple[str, ...] = PUBLISHED
    log_interval: float = 1.0
    answer_timeout: float = 1.0
    late_tolerance: Optional[float] = None
    initial: Mapping[str, float] = field(default_factory=dict)
    faults: tuple[InjectedFault, ...] = ()

    def __post_init__(self) -> None:
        def number(name: str, optional: bool = False, positive: bool = True) -> None:
            value = getattr(self, name)
            if value is None and optional:
                return
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
                raise PlantConfigError(f"{name}: must be a finite number, got {value!r}")
            if (value <= 0.0) if positive else (value < 0.0):
                raise PlantConfigError(f"{name}: must be {'>' if positive else '>='} 0, got {value!r}")
            object.__setattr__(self, name, float(value))

        number("dt")
        number("sample_time", optional=True)
        number("record_period", optional=True)
        number("position_noise", positive=False)
        number("pressure_noise", positive=False)
        number("valve_delay", optional=True, positive=False)
        number("hold_time")
        number("command_timeout", optional=True)
        number("log_interval", positive=False)
        number("answer_timeout", positive=False)
        number("late_tolerance", optional=True, positive=False)
        if self.seed is not None and (not isinstance(self.seed, int) or isinstance(self.seed, bool)
                                      or self.seed < 0):
            raise PlantConfigError(f"seed: must be an integer >= 0 or absent, got {self.seed!r}")
        publish = tuple(self.publish) if not isinstance(self.publish, str) else (self.publish,)
        bad = [m for m in publish if m not in PUBLISHED]
        if bad or len(set(publish)) != len(publish):
            raise PlantConfigError(f"publish: messages must be distinct names of {', '.join(PUBLISHED)}, "
                                   f"got {list(publish)!r}")
        object.__setattr__(self, "publish", publish)
        unknown = sorted(set(self.initial) - {"y", "v", "p_A", "p_B", "z"})
        if unknown:
            raise PlantConfigError(f"initial: unknown state(s) {', '.join(unknown)} (expected y, v, p_A, p_B, z)")
        for key, value in self.initial.items():
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
                raise PlantConfigError(f"initial.{key}: must be a finite number, got {value!r}")
        object.__setattr__(self, "initial", dict(self.initial))
        faults = tuple(f if isinstance(f, InjectedFault) else InjectedFault.from_mapping(f, f"faults[{i}]")
                       for i, f in enumerate(self.faults))
        object.__setattr__(self, "faults", faults)

    def replace(self, **changes: Any) -> "NodeConfig":
        import dataclasses
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], where: str = "[node]") -> "NodeConfig":
        """From a mapping of field names (``faults``: list of tables); unknown keys raise."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise PlantConfigError(f"{where}: unknown setting(s) {', '.join(unknown)}")
        values = dict(values)
        if "faults" in values:
            if not isinstance(values["faults"], (list, tuple)):
                raise PlantConfigError(f"{where}: faults must be a list of tables")
            faults = []
            for i, f in enumerate(values["faults"]):
                if isinstance(f, Mapping):
                    f = InjectedFault.from_mapping(f, f"{where} faults[{i}]")
                elif not isinstance(f, InjectedFault):
                    raise PlantConfigError(f"{where} faults[{i}]: must be a table")
                faults.append(f)
            values["faults"] = tuple(faults)
        if "initial" in values and not isinstance(values["initial"], Mapping):
            raise PlantConfigError(f"{where}: initial must be a table")
        try:
            return cls(**values)
        except PlantConfigError as exc:
            raise PlantConfigError(f"{where}: {exc}") from None

    @classmethod
    def from_toml(cls, path: str | Path, table: str = "node") -> "NodeConfig":
        """Load ``[node]`` (with ``[node.initial]`` and ``[[node.faults]]``) of a TOML file."""
        try:
            with open(path, "rb") as fh:
                data = tomllib.load(fh)
        except FileNotFoundError:
            raise PlantConfigError(f"{path}: config file not found") from None
        except OSError as exc:
            raise PlantConfigError(f"{path}: cannot read config: {exc}") from None
        except tomllib.TOMLDecodeError as exc:
            raise PlantConfigError(f"{path}: invalid TOML: {exc}") from None
        section = data.get(table, {})
        if not isinstance(section, dict):
            raise PlantConfigError(f"{path}: [{table}] must be a table")
        return cls.from_mapping(section, where=f"{path} [{table}]")


# --------------------------------------------------------------------------- node

class _RateLimitedLog:
    """At most one warning per key per ``interval`` (simulated) seconds, with a suppressed count."""

    def __init__(self, logger: logging.Logger, interval: float) -> None:
        self.logger = logger
        self.interval = interval
        self._last: dict[str, float] = {}
        self._suppressed: collections.Counter[str] = collections.Counter()

    def warning(self, key: str, t: float, text: str) -> None:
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
    frames_sent: collections.Counter = field(default_factory=collections.Counter)
    frames_received: int = 0
    commands_valid: int = 0
    commands_lost: int = 0
    ignored_frames: int = 0
    failsafe_entries: int = 0
    tx_errors: int = 0


class PlantNode:
    """The clutch actuator on a CAN bus (see the module docstring for the protocol).

    :param bus: any python-can bus (not owned: the caller shuts it down).
    :param params: clutch parameters (default: :class:`ClutchParams` defaults).
    :param config: node settings (default: :class:`NodeConfig` defaults).
    :param recorder: optional object with ``write(row)`` getting ground-truth
        rows (:data:`plant_emulator.recorder.COLUMNS`), e.g. a ``Recorder``.
    :param bus_log: optional ``can.Listener`` (e.g. ``can.Logger("bus.blf")``)
        getting every frame sent (``is_rx=False``) and received (``is_rx=True``),
        stamped with simulated time (received: the arrival time used) and
        without channel (one bus per log).
    :param encoder, decoder: :mod:`dbc.codec` instances (default: new ones).

    Attributes: ``t`` simulated time [s], ``k`` sample index, ``x`` state
    ``[y, v, p_A, p_B, z]`` (read only), ``sample_time``, ``valve_delay``,
    ``commanded_valve`` (last valid command, 0 before any), ``applied_valve``
    (0 CLOSED, 1 VENT, 2 HOLD, 3 FILL), ``rejections`` (Counter: bad_crc,
    counter, bad_length, out_of_range, bad_frame_type, timeout), ``stats``
    (:class:`NodeStats`), ``faults`` (:class:`FaultInjector`).
    """

    def __init__(self, bus: can.BusABC, params: Optional[ClutchParams] = None,
                 config: Optional[NodeConfig] = None, *, recorder=None,
                 bus_log: Optional[can.Listener] = None, encoder=None, decoder=None) -> None:
        import dbc
        from dbc.codec import FrameDecoder, FrameEncoder

        self.bus = bus
        self.params = params if params is not None else ClutchParams()
        self.config = config if config is not None else NodeConfig()
        self.recorder = recorder
        self.bus_log = bus_log
        self.encoder = encoder if encoder is not None else FrameEncoder()
        self.decoder = decoder if decoder is not None else FrameDecoder()
        self._prm = self.params.as_array()
        cfg = self.config
        db = dbc.load_database()

        cycles = {name: dbc.cycle_time(name) for name in cfg.publish}
        ts = (cfg.sample_time if cfg.sample_time is not None
              else min(cycles.values(), default=dbc.cycle_time(COMMAND)))
        self.sample_time = ts
        self._period_ticks: dict[str, int] = {}
        for name, cycle in cycles.items():
            ratio = cycle / ts
            if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
                raise PlantConfigError(f"sample_time: {ts} s does not divide the {name} cycle time {cycle} s")
            self._period_ticks[name] = int(round(ratio))
        rp = cfg.record_period if cfg.record_period is not None else ts
        n_rec = ts / rp
        if abs(n_rec - round(n_rec)) > 1e-6 or round(n_rec) < 1:
            raise PlantConfigError(f"record_period: {rp} s must divide sample_time {ts} s")
        self._n_record = int(round(n_rec))
        if cfg.dt > ts:
            raise PlantConfigError(f"dt: {cfg.dt} s exceeds sample_time {ts} s")
        self.valve_delay = self.params.valve_delay if cfg.valve_delay is None else cfg.valve_delay
        if not cfg.hold_time > self.valve_delay:
            raise PlantConfigError(f"hold_time: {cfg.hold_time} s must exceed the valve delay {self.valve_delay} s")
        self.command_timeout = (2.5 * dbc.cycle_time(COMMAND) if cfg.command_timeout is None
                                else cfg.command_timeout)

        cmd = db.get_message_by_name(COMMAND)
        self._command_id = cmd.frame_id
        self._ranges = {}
        for name in cfg.publish:
            for sig in db.get_message_by_name(name).signals:
                self._ranges[(name, sig.name)] = (sig.minimum, sig.maximum)

        init = {"y": self.params.y_stop_min, "v": 0.0, "p_A": self.params.P_0,
                "p_B": self.params.P_0, "z": 0.0, **cfg.initial}
        self._x = np.array([init["y"], init["v"], init["p_A"], init["p_B"], init["z"]], dtype=np.float64)
        # load/compile the numba physics now, not in the first (realtime) sample
        full_advance(self._x.copy(), HOLD, cfg.dt, cfg.dt, self._prm)
        valve_flow(self._x[2], HOLD, self._prm)
        self._rng = np.random.default_rng(cfg.seed)
        self.faults = FaultInjector(cfg.faults)
        self._warn = _RateLimitedLog(log, cfg.log_interval)

        self.t = 0.0
        self.k = 0
        self.started = False
        self.commanded_valve = 0
        self.applied_valve = CLOSED
        self._pending: deque[tuple[float, int]] = deque()   # (effect time, valve)
        self._last_valid: Optional[float] = None             # arrival time of the last valid command
        self._failsafe = False
        self._missing = False
        self.rejections: collections.Counter[str] = collections.Counter()
        self.stats = NodeStats()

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
        """Publish the frames of sample 0 and record the initial row (once)."""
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
        self._record()
        self.stats.samples += 1
        return self._publish()

    def receive(self, timeout: float = 0.0) -> Optional[can.Message]:
        """One frame from the bus (``bus.recv(timeout)``), not yet handled."""
        return self.bus.recv(timeout=timeout)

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
            msg = self.bus.recv(timeout=wait)
            if msg is None:
                if n_cmd or wait <= 0.0:
                    return n_cmd
                continue
            if msg.arbitration_id == self._command_id and not msg.is_extended_id:
                n_cmd += 1
            self.handle_message(msg)

    def handle_message(self, msg: can.Message, arrival_time: Optional[float] = None):
        """Decode one received frame and apply it if it is a valid ValveCommand.

        ``arrival_time`` [s, simulated] defaults to ``t`` (never earlier than
        ``t``). Returns the :class:`dbc.codec.DecodedFrame` (None: rejected).
        Other messages are ignored; rejected ValveCommand frames are counted.
        """
        from dbc.codec import FrameError

        arrival = self.t if arrival_time is None else max(self.t, arrival_time)
        self.stats.frames_received += 1
        if self.bus_log is not None:
            logged = copy.copy(msg)
            logged.timestamp = arrival
            logged.is_rx = True
            logged.channel = None   # one bus per log; backend channel names break some formats
            self.bus_log.on_message_received(logged)
        is_command = msg.arbitration_id == self._command_id and not msg.is_extended_id
        try:
            frame = self.decoder.decode(msg)
        except FrameError as exc:
            if is_command:
                self.rejections[exc.reason] += 1
                self._warn.warning(exc.reason, arrival, f"invalid ValveCommand rejected: {exc}")
            else:
                self.stats.ignored_frames += 1
            return None
        if frame.name != COMMAND:
            self.stats.ignored_frames += 1
            return frame
        valve = int(frame.signals["ValveState"])
        self.stats.commands_valid += 1
        self.stats.commands_lost += frame.lost
        if self._failsafe:
            log.info("t = %.3f s: valid ValveCommand again, valves follow after %.1f ms",
                     arrival, 1e3 * self.valve_delay)
        self.commanded_valve = valve
        self._last_valid = arrival
        self._failsafe = False
        self._missing = False
        self._pending.append((arrival + self.valve_delay, valve))
        return frame

    def run(self, clock: "Clock", duration: Optional[float] = None, on_sample=None) -> "ClockStats":
        """``clock.run(self, duration, on_sample)``: standalone loop (see :mod:`plant_emulator.clock`)."""
        return clock.run(self, duration, on_sample)

    def summary(self) -> dict:
        """Counters of the run so far, JSON-serialisable."""
        s = self.stats
        return {
            "t": self.t, "samples": s.samples,
            "frames_sent": dict(s.frames_sent), "frames_received": s.frames_received,
            "commands_valid": s.commands_valid, "commands_lost": s.commands_lost,
            "rejections": dict(self.rejections), "ignored_frames": s.ignored_frames,
            "failsafe_entries": s.failsafe_entries, "tx_errors": s.tx_errors,
            "faults_applied": {f"{k}:{m}": n for (k, m), n in self.faults.applied.items()},
        }

    # ------------------------------------------------------------------ internals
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

    def _clamp(self, name: str, signal: str, value: float) -> float:
        lo, hi = self._ranges[(name, signal)]
        if lo is not None and value < lo:
            return lo
        if hi is not None and value > hi:
            return hi
        return value

    def _signals(self, name: str) -> dict[str, float]:
        x, cfg, rng = self._x, self.config, self._rng
        if name == "ClutchPosition":
            return {"Position": x[0] + (rng.normal(0.0, cfg.position_noise) if cfg.position_noise else 0.0)}
        if name == "ClutchPressure":
            noise = rng.normal(0.0, cfg.pressure_noise, 2) if cfg.pressure_noise else (0.0, 0.0)
            return {"PressureA": x[2] + noise[0], "PressureB": x[3] + noise[1]}
        return {"Velocity": x[1], "FrictionState": x[4], "AppliedValve": self.applied_valve}

    def _publish(self) -> list[can.Message]:
        from dbc.codec import EncodeError

        sent = []
        for name in self.config.publish:
            if self.k % self._period_ticks[name]:
                continue
            try:
                msg = self.faults.encode(self.encoder, name, self._signals(name), self.t, clamp=self._clamp)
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
