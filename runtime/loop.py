"""The sample-synchronous control loop (Ts from ``[problem] Ts``, 10 ms).

Schedule: **frame-triggered with a deadline watchdog.** A cycle starts when a
valid ``ClutchPosition`` frame arrives (the plant samples at its own clock;
reacting to its frame gives the lowest reaction latency and no phase drift
between two clocks). If no valid position frame arrives within
``trigger_grace x Ts`` after it was due (previous trigger + Ts), the watchdog
runs the cycle on that absolute deadline of the monotonic clock and then every
Ts (``deadline += Ts``, never a relative sleep) until frames return; such a
cycle sends the failsafe valve state when the position is stale (see
:mod:`runtime.watchdog`). Blocking happens only in ``bus.recv(timeout=...)``
with the timeout computed from the absolute deadline.

Receiving: the queue is drained (``bus.recv(timeout=0)`` until empty), every
frame decoded through the codec (CRC, AliveCounter, length, id, range); the
latest *valid* frame per message is kept, older queued ones are superseded;
rejections are counted per reason. If the trigger arrived before the same
sample's ``ClutchPressure`` frame, the loop waits at most ``[loop] sync_wait``.

One cycle (:meth:`ControlLoop.cycle`) is five named steps:

1. **read inputs** (``_read_inputs``): watchdog and rejection fault bits,
   LOG_WRITE_ERROR while a log is failing (:meth:`ControlLoop.log_fault`), the
   per-cycle E2E check of the codec (``FrameDecoder.check`` of position,
   pressure and reference: NO_NEW_DATA; a REPEATED / WRONG_SEQUENCE / SYNC
   outcome on the position or pressure stream fails the cycle safe, see
   :class:`runtime.watchdog.E2EWatch`), the latest position, pressures and
   reference and their physical plausibility (:mod:`runtime.plausibility`: an
   implausible value fails the cycle safe, fault bit SENSOR_IMPLAUSIBLE);
2. **build the state** (``_build_state``): velocity from the Kalman filter
   (or its extrapolation while coasting); with delay compensation
   (``[predictor]``, for a controller whose class ``predicts_delay``) the
   state (y, v, p_A) predicted over the valve delay with the command in
   flight (the last ``ValveCommand`` sent, :mod:`runtime.predictor`);
   x~ = [e, v, p_A, r] of that state with e saturated to +-e_sat; the domain
   check (only for a controller with a ``domain``: the explicit controller);
3. **decide** (``_decide``): the controller's decision, the configured
   out-of-domain / infeasible actions, the constraint recovery outside
   [y_min, y_max] (:mod:`runtime.recovery`: VENT above y_max, FILL below
   y_min for an infeasible or off-domain decision, fault bit
   CONSTRAINT_RECOVERY), failsafe and the settling
   cycles before control resumes (compute time = steps 1-3);
4. **actuate** (``_actuate``): ``ValveCommand`` first (pre-encoded frames,
   retried with back-off on ``CanError``, :mod:`runtime.sender`), then both
   ``ControllerStatus`` pages (with SEND_ERROR when the valve command of the
   cycle needed a retry); reaction latency = valve frame sent minus the
   trigger frame's receive timestamp;
5. **record** (``_record``): bus log, statistics and the typed cycle row
   (:data:`runtime.cyclelog.CycleRow`) to the record sink: the *measured*
   y, v, p_A (and e = r - y of them), the predicted state the controller saw
   in the ``*_pred`` columns.

Two optional hooks let a test bench observe and evaluate without being on the
control path: ``frame_tap`` sees every valid frame received, and
``velocity_source`` may replace the estimated velocity (see :class:`ControlLoop`).

Two ways to drive it: :meth:`ControlLoop.run` (blocking, real time, until
``duration`` / ``stop()`` / Ctrl-C / SIGTERM) and :meth:`ControlLoop.service`
(non-blocking, with the caller's time, for in-process lockstep simulation).
:meth:`ControlLoop.close` (also on every exit path of ``run``) sends the
failsafe valve and a final status with Mode STOPPED, then flushes and closes
the logs. Send errors, receive errors and error frames are counted; the loop
never dies of them.
"""
from __future__ import annotations

import contextlib
import itertools
import logging
import math
import signal
import threading
import time
from dataclasses import asdict, dataclass
from typing import Any, Callable, Iterator, Optional, Protocol, Sequence

import can

from dbc.codec import DecodedFrame, Fault, FrameDecoder, FrameEncoder, FrameError

from .config import ProblemConfig, RuntimeConfig
from .contract import POSITION, PRESSURE, REFERENCE, Mode
from .controllers import Controller, Decision
from .cyclelog import CycleRow
from .estimator import VelocityEstimator
from .plausibility import PlausibilityCheck
from .predictor import DelayCompensation, create_compensation
from .recovery import Recovery
from .rt import GcGuard, apply_rt
from .sender import Sender
from .state import FrameStore, StateBuilder, action_value, resolve
from .stats import RunningStats
from .watchdog import E2EWatch, MessageWatchdog, RejectionWatch

__all__ = ["ControlLoop", "LoopCounters", "RecordSink", "FrameTap", "VelocitySource", "FROM_CONFIG"]

log = logging.getLogger(__name__)

_NAN = math.nan
_TIMEOUT_BITS = int(Fault.POSITION_TIMEOUT | Fault.PRESSURE_TIMEOUT | Fault.REFERENCE_TIMEOUT)
_F_SEND = int(Fault.SEND_ERROR)
_F_MISS = int(Fault.DEADLINE_MISS)
_F_EST = int(Fault.ESTIMATOR_RESET)
_F_COUNTER = int(Fault.COUNTER_ERROR)
_F_LOG = int(Fault.LOG_WRITE_ERROR)

#: ``frame_tap(frame)``: called with every valid frame the loop received, after storing it.
FrameTap = Callable[[DecodedFrame], None]
#: ``velocity_source()``: a velocity [m/s] replacing the estimate in a triggered cycle, or None.
VelocitySource = Callable[[], Optional[float]]
#: ``ControlLoop(predictor=FROM_CONFIG)`` (the default): the delay compensation of ``[predictor]``.
FROM_CONFIG: Any = object()


def _log_stamp(bus_log: Any) -> float:
    """The bus log's clock now (a :class:`runtime.logs.BusLog`); 0.0 for another listener."""
    stamp = getattr(bus_log, "stamp", None)
    return stamp() if stamp is not None else 0.0


class RecordSink(Protocol):
    """Where the cycle rows go (a :class:`~runtime.cyclelog.CycleLog`, or a recorder wrapping one)."""

    def write(self, row: Sequence[float]) -> None:
        """One cycle row (in the order of :data:`runtime.cyclelog.COLUMNS`)."""

    def close(self) -> None:
        """Flush and close (called by :meth:`ControlLoop.close`)."""


@dataclass
class LoopCounters:
    """Counters of a loop run (all since start)."""

    cycles: int = 0
    triggered_cycles: int = 0
    watchdog_cycles: int = 0
    coasting_cycles: int = 0
    deadline_misses: int = 0
    failsafe_cycles: int = 0
    frames_received: int = 0
    error_frames: int = 0
    recv_errors: int = 0
    send_errors: int = 0
    send_retries: int = 0
    send_failures: int = 0
    status_skipped: int = 0
    superseded_position_frames: int = 0
    lost_position_frames: int = 0
    sync_timeouts: int = 0
    estimator_resets: int = 0
    controller_errors: int = 0
    #: failsafe cycles for a REPEATED / WRONG_SEQUENCE / SYNC outcome on a sensor stream
    sequence_failsafe_cycles: int = 0
    #: failsafe cycles for an implausible position or pressure (per check: summary "plausibility")
    implausible_cycles: int = 0
    #: cycles the constraint recovery set the valve (VENT above y_max, FILL below y_min, no FILL)
    recovery_cycles: int = 0

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(slots=True)
class _Cycle:
    """What one cycle read, built, decided and sent (filled step by step; NaN where not available)."""

    now: float
    wall: float
    triggered: bool
    faults: int = 0
    steps: int = 0
    lost: int = 0
    usable: bool = False
    y: float = _NAN
    e: float = _NAN
    v: float = _NAN
    p_a: float = _NAN
    p_b: float = _NAN
    r: float = _NAN
    y_pred: float = _NAN
    e_pred: float = _NAN
    v_pred: float = _NAN
    p_a_pred: float = _NAN
    leaf: int = -1
    depth: int = 0
    clamped: int = 0
    feasible: int = 0
    u: int = 0
    mode: int = int(Mode.INIT)
    compute: float = 0.0
    latency: float = _NAN
    miss: int = 0


class ControlLoop:
    """The runtime's control loop on one python-can bus.

    :param bus: any python-can bus (not owned: the caller shuts it down).
    :param controller: a :class:`~runtime.controllers.Controller`.
    :param problem: the problem config (Ts, e_sat, box, [plant] constants).
    :param config: runtime settings (default: built-in defaults).
    :param cycle_log: optional :class:`RecordSink` getting every :class:`~runtime.cyclelog.CycleRow`,
        e.g. a :class:`~runtime.cyclelog.CycleLog` (owned: closed by :meth:`close`).
    :param bus_log: optional ``can.Listener`` such as ``can.Logger("bus.blf")``
        getting every frame received and sent (owned: stopped by :meth:`close`).
    :param clock: monotonic time source of :meth:`run` [s].
    :param deadline_check: count reaction latencies above ``[loop] reaction_deadline``
        as deadline misses (False for lockstep simulation, whose wall-clock
        timing is not real time; latencies are still measured).
    :param frame_tap: optional observer hook, called with every valid decoded
        frame the loop receives right after it is stored (a test bench joins
        messages the loop does not use to the cycle record this way); it must
        not block and has no effect on the control.
    :param velocity_source: optional evaluation hook, called in every triggered
        cycle after the estimator update: a number replaces the estimated
        velocity in x~ (to measure what estimation costs), None keeps the
        estimate. The estimator runs either way.
    :param predictor: the valve-delay compensation: :data:`FROM_CONFIG` (default:
        ``[predictor]`` of ``config``, loaded through :func:`runtime.predictor.create_compensation`),
        a :class:`runtime.predictor.DelayCompensation`, or None (none). It is applied only when
        the controller's class ``predicts_delay``.
    """

    #: the signals :meth:`run` received (its own handlers: ``handle_signals=True``)
    stop_signals: Sequence[int] = ()

    def __init__(self, bus: can.BusABC, controller: Controller, problem: ProblemConfig,
                 config: Optional[RuntimeConfig] = None, *, cycle_log: Optional[RecordSink] = None,
                 bus_log: Optional[can.Listener] = None, clock: Callable[[], float] = time.monotonic,
                 encoder: Optional[FrameEncoder] = None, decoder: Optional[FrameDecoder] = None,
                 deadline_check: bool = True, frame_tap: Optional[FrameTap] = None,
                 velocity_source: Optional[VelocitySource] = None, predictor: Any = FROM_CONFIG) -> None:
        self.bus = bus
        self.controller = controller
        self.problem = problem
        self.config = cfg = config if config is not None else RuntimeConfig()
        self.cycle_log = cycle_log
        self.bus_log = bus_log
        self.clock = clock
        self.encoder = encoder if encoder is not None else FrameEncoder()
        self.decoder = decoder if decoder is not None else FrameDecoder()
        self.frame_tap = frame_tap
        self.velocity_source = velocity_source
        self.deadline_check = bool(deadline_check)
        self.ts = problem.Ts
        self.grace = cfg.loop.trigger_grace * self.ts
        self.sync_wait = cfg.loop.sync_wait
        self.reaction_deadline = cfg.loop.reaction_deadline

        self.counters = LoopCounters()
        self.failsafe_valve = cfg.failsafe_valve
        self._build_supervision(cfg, problem, controller, predictor)

        self.compute_us = RunningStats()
        self.latency_ms = RunningStats()
        self.jitter_ms = RunningStats()
        self.mode = int(Mode.INIT)
        self.faults = 0
        self.last_u = self.failsafe_valve
        #: the valve command in flight: the last ValveCommand actually sent (the plant's valves
        #: are assumed in the failsafe state before the first one)
        self.u_in_flight = self.failsafe_valve
        if self.compensation is not None:
            self.compensation.warm_up(0.5 * (problem.y_min + problem.y_max), problem.box_lo[2],
                                      self.u_in_flight)
        self.last_decision: Optional[Decision] = None
        self.ever_ran = False
        self.closed = False
        self.started = False
        self._stop = threading.Event()

        self._reset_bookkeeping()


    def _build_supervision(self, cfg: RuntimeConfig, problem: ProblemConfig, controller: Controller,
                           predictor: Any) -> None:
        """The parts of the loop around the controller: sender, state, compensation, watchdogs."""
        self.sender = Sender(self.bus, self.encoder, cfg.send, self.counters, self.failsafe_valve,
                             cfg.loop.status, log_tx=self._log_tx)
        self.store = FrameStore()
        self.estimator = VelocityEstimator(cfg.estimator, problem)
        #: the controller's domain (None: online / box-free controllers are never out of domain)
        self.domain = controller.domain
        self.builder = StateBuilder(problem.e_sat, self.domain, cfg.controller.domain_margin)
        if predictor is FROM_CONFIG:
            predictor = create_compensation(cfg.predictor, problem) if controller.predicts_delay else None
        #: the delay compensation applied (None: the controller gets the measured state)
        self.compensation: Optional[DelayCompensation] = predictor if controller.predicts_delay else None
        self.watchdog = MessageWatchdog(cfg.watchdog.timeouts, cfg.loop.trigger_grace, self.decoder)
        self.rejects = RejectionWatch(self.decoder)
        #: the per-cycle E2E check (NO_NEW_DATA) and the sequence errors of the sensor streams
        self.e2e = E2EWatch(self.decoder)
        self.plausibility = PlausibilityCheck(cfg.plausibility, problem)
        self.recovery = Recovery(cfg.recovery, problem)
        self.hold = action_value("HOLD")
        self.ood_action = action_value(cfg.controller.out_of_domain)
        self.infeasible_action = action_value(cfg.controller.infeasible)
        self.resume_cycles = cfg.failsafe.resume_cycles
        self.coast_allowed = cfg.watchdog.timeouts.get(POSITION, 0) > 0

    def _reset_bookkeeping(self) -> None:
        """Schedule, trigger, failsafe and log bookkeeping of a new loop."""
        # schedule and trigger bookkeeping
        self._t0: Optional[float] = None
        self._deadline: Optional[float] = None
        self._last_cycle_t: Optional[float] = None
        self._pos_new = False
        self._pos_steps = 0
        self._pos_lost = 0
        self._pos_stamp = _NAN
        self._pos_rx = _NAN
        self._pres_since_pos = False
        self._rx_buffer: list[tuple[float, can.Message]] = []   # (log stamp, frame) of the cycle
        #: records a failing log sink dropped (by "cycle log" / "bus log"); errors closing a log
        self.log_dropped: dict[str, int] = {}
        self._log_raising: set[str] = set()    # sinks whose latest call raised ("cycle log", "bus log")
        self.log_close_errors: list[str] = []
        # failsafe / resume bookkeeping
        self._resume = self.resume_cycles
        self._in_failsafe = True
        self._coast_steps = 0
        self._est_resets_seen = 0
        #: garbage-collector guard of the loop ([rt] gc; applies also without [rt] enabled)
        self.gc = GcGuard(self.config.rt.gc)
        self.rt_report = None

    # ------------------------------------------------------------------ receive
    def _handle(self, msg: can.Message, now: float) -> bool:
        """Decode one received frame into the store; True if it is a new valid trigger frame."""
        self.counters.frames_received += 1
        if self.bus_log is not None:
            self._rx_buffer.append((_log_stamp(self.bus_log), msg))
        if msg.is_error_frame:
            self.counters.error_frames += 1
            return False
        try:
            frame = self.decoder.decode(msg)
        except FrameError:
            return False
        self.store.put(frame, now)
        if self.frame_tap is not None:
            self.frame_tap(frame)
        name = frame.name
        if name == POSITION:
            if self._pos_new:
                self.counters.superseded_position_frames += 1
            self._pos_new = True
            self._pos_steps += 1 + frame.lost
            self._pos_lost += frame.lost
            self.counters.lost_position_frames += frame.lost
            self._pos_stamp = msg.timestamp
            self._pos_rx = now
            self._pres_since_pos = False
            return True
        if name == PRESSURE:
            self._pres_since_pos = True
        return False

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
                return triggered or self._pos_new
            triggered |= self._handle(msg, now)

    def _log_tx(self, msg: can.Message) -> None:
        if self.bus_log is not None:
            msg.is_rx = False
            self._rx_buffer.append((_log_stamp(self.bus_log), msg))

    def _flush_bus_log(self) -> None:
        """The frames of the cycle to the bus log, in the order they were received and sent.

        A :class:`runtime.logs.BusLog` gets each frame with the time the loop handled it
        (one clock for rx and tx); any other listener gets the frame as it is. A log that
        fails never reaches the control: the frames are dropped and counted.
        """
        buf = self._rx_buffer
        if self.bus_log is None or not buf:
            return
        bus_log = self.bus_log
        stamped = getattr(bus_log, "log", None)
        try:
            if stamped is not None:
                for stamp, m in buf:
                    stamped(m, stamp)
            else:
                for _, m in buf:
                    bus_log.on_message_received(m)
        except Exception as exc:  # noqa: BLE001 - logging must never stop control
            self._log_failure("bus log", exc, len(buf))
        else:
            self._log_raising.discard("bus log")
        buf.clear()

    def _log_failure(self, what: str, exc: BaseException, lost: int) -> None:
        """A log sink raised: count the records lost, warn on the first of an episode."""
        n = self.log_dropped[what] = self.log_dropped.get(what, 0) + lost
        self._log_raising.add(what)
        if n == lost or n % 10000 < lost:
            log.warning("%s failed (%s: %s): %d records dropped so far, control goes on",
                        what, type(exc).__name__, exc, n)

    def log_fault(self) -> bool:
        """A log is failing at the moment: its latest call raised (the records are counted in
        :attr:`log_dropped`) or the sink itself reports ``fault`` (a
        :class:`runtime.cyclelog.CycleLog` / :class:`runtime.logs.BusLog` dropping records).
        Gives the fault bit LOG_WRITE_ERROR of every cycle while it lasts; a failure in the
        record step of a cycle shows from the next cycle's status on."""
        if self._log_raising:
            return True
        return any(getattr(sink, "fault", False) is True for sink in (self.cycle_log, self.bus_log)
                   if sink is not None)

    # ------------------------------------------------------------------ the cycle
    def cycle(self, now: float, triggered: bool) -> CycleRow:
        """Run one control cycle at loop time ``now`` (frames already drained); returns its record row.

        The steps: read the inputs, build the state, decide, actuate, record.
        """
        c = _Cycle(now=now, wall=time.time(), triggered=triggered)
        t_start = time.perf_counter()
        if self._t0 is None:
            self._t0 = now
        self._read_inputs(c)
        state = self._build_state(c)
        self._decide(c, state)
        c.compute = time.perf_counter() - t_start
        self._actuate(c)
        return self._record(c)

    def _read_inputs(self, c: _Cycle) -> None:
        """Fault bits (watchdogs, rejections, send failures) and the latest measurements."""
        c.faults = self.watchdog.check(self.store, c.now) | self.rejects.check()
        broken = self.e2e.check()      # once per cycle, after draining (NO_NEW_DATA)
        if self.sender.take_failure():
            c.faults |= _F_SEND
        if self.log_fault():
            c.faults |= _F_LOG
        c.steps, c.lost = self._pos_steps, self._pos_lost
        self._pos_new = False
        self._pos_steps = self._pos_lost = 0
        c.usable = not (c.faults & _TIMEOUT_BITS) and (c.triggered or self.coast_allowed)
        if broken:     # a sensor stream out of sequence (replay, second sender): failsafe now
            c.faults |= _F_COUNTER
            c.usable = False
            self.counters.sequence_failsafe_cycles += 1
            if POSITION in broken:
                self.plausibility.forget_position()
        if c.usable:
            frames = self.store.frames
            p = frames[PRESSURE].signals
            c.p_a, c.p_b = p["PressureA"], p["PressureB"]
            c.r = frames[REFERENCE].signals["Reference"]
            if c.triggered:
                c.y = frames[POSITION].signals["Position"]
            bits = self.plausibility.check(c.y if c.triggered else None, c.now, c.steps, self.u_in_flight,
                                           c.p_a, c.p_b)
            if bits:
                c.faults |= bits
                c.usable = False
                self.counters.implausible_cycles += 1

    def _build_state(self, c: _Cycle) -> Optional[tuple[list[float], bool]]:
        """(x~, out of domain) from the measurements and the velocity estimate; None: no state."""
        if not c.usable:
            return None
        est = self.estimator
        if c.triggered:
            if not est.valid:
                c.faults |= _F_EST
            c.v = est.update(c.y, c.p_a, c.p_b, c.steps)
            if self.velocity_source is not None:
                v = self.velocity_source()
                if v is not None:
                    c.v = v
            if est.resets != self._est_resets_seen:
                self._est_resets_seen = self.counters.estimator_resets = est.resets
                c.faults |= _F_EST
                self._resume = max(self._resume, self.resume_cycles)
                self._in_failsafe = True   # the controller is reset when control resumes
            self._coast_steps = 0
        elif est.valid:
            self._coast_steps += 1
            c.y, c.v = est.extrapolate(self._coast_steps)
            self.counters.coasting_cycles += 1
        else:
            return None
        if math.isnan(c.y):
            return None
        comp = self.compensation
        if comp is None:
            xt, ood = self.builder.build(c.y, c.v, c.p_a, c.r)
            c.e = xt[0]
            return xt, ood
        c.e = self.builder.build(c.y, c.v, c.p_a, c.r)[0][0]    # measured (for the record)
        c.y_pred, c.v_pred, c.p_a_pred = comp.predict(c.y, c.v, c.p_a, self.u_in_flight)
        xt, ood = self.builder.build(c.y_pred, c.v_pred, c.p_a_pred, c.r)
        c.e_pred = xt[0]
        return xt, ood

    def _decide(self, c: _Cycle, state: Optional[tuple[list[float], bool]]) -> None:
        """Valve command and mode: the controller's move, or the failsafe valve."""
        if state is None:
            self._failsafe(c)
            return
        xt, ood = state
        d, u, mode, faults, ok = self._ask_controller(xt, ood)
        self.last_decision = d
        c.faults |= faults
        c.leaf, c.depth, c.clamped, c.feasible = d.leaf, d.depth, int(d.clamped), int(d.feasible)
        if self._resume > 0:   # settling after a failsafe period: the move is not applied yet
            self._resume -= 1
            u = self.failsafe_valve
            mode = Mode.FAILSAFE if self.ever_ran else Mode.INIT
        else:
            self._in_failsafe = False
            self.ever_ran = True
        if ok:   # the constraint recovery outside [y_min, y_max]: on the measured y only, so it
            # applies in the settling cycles too (not after a controller error)
            y_measured = c.y if c.triggered else math.nan   # coasting: y is an extrapolation
            boundary = getattr(d, "boundary", False)   # a plug-in's decision may not have the field
            u, mode, bits = self.recovery.apply(y_measured, u, mode, 0, ood or not d.feasible or boundary)
            c.faults |= bits
            self.counters.recovery_cycles = self.recovery.cycles
        c.u, c.mode = u, mode

    def _ask_controller(self, xt: list[float], ood: bool) -> tuple[Decision, int, int, int, bool]:
        """(decision, valve command, mode, fault bits, ok); a failing controller gives the failsafe
        valve (ok False)."""
        try:
            if self._in_failsafe and self._resume == self.resume_cycles:
                self.controller.reset()
            d = self.controller.decide(xt)
            u, mode, faults = resolve(d, ood, self.ood_action, self.infeasible_action, self.hold)
            return d, u, mode, faults, True
        except Exception as exc:  # a controller bug must not stop the valve commands
            n = self.counters.controller_errors = self.counters.controller_errors + 1
            if n == 1 or n % 1000 == 0:
                log.error("controller %s failed (%d so far): %r; failsafe valve", self.controller.name, n, exc)
            self._in_failsafe = True   # settle, and reset the controller, as after any failsafe period
            self._resume = self.resume_cycles + 1   # (+1: _decide counts this cycle down already)
            return (Decision(self.failsafe_valve, -1, 0, False, False), self.failsafe_valve, Mode.FAILSAFE, 0,
                    False)

    def _failsafe(self, c: _Cycle) -> None:
        """No usable state: failsafe valve, estimator dropped, control resumes after settling."""
        c.u = self.failsafe_valve
        c.mode = Mode.FAILSAFE if self.ever_ran else Mode.INIT
        if not self._in_failsafe:
            log.warning("failsafe: valves %s (faults 0x%04X)", self.failsafe_valve, c.faults)
        self._in_failsafe = True
        self._resume = self.resume_cycles
        self.estimator.invalidate()
        self._coast_steps = 0

    def _actuate(self, c: _Cycle) -> None:
        """Send the valve command (reaction latency, deadline miss), then the status pages."""
        sent = self.sender.send_valve(c.u)
        if sent is not None:
            self.u_in_flight = int(c.u)
        if self.sender.take_failure():   # the valve command needed a retry or failed: say so now
            c.faults |= _F_SEND
        if c.triggered and sent is not None:
            c.latency = sent - self._pos_stamp
        if c.triggered and self.deadline_check and (sent is None or c.latency > self.reaction_deadline):
            c.miss = 1
            self.counters.deadline_misses += 1
            c.faults |= _F_MISS
        c.mode = int(c.mode)
        if c.mode == Mode.FAILSAFE:
            self.counters.failsafe_cycles += 1
        self.sender.send_status(c.mode, c.faults, c.leaf, c.compute)
        self.mode, self.faults, self.last_u = c.mode, c.faults, int(c.u)

    def _record(self, c: _Cycle) -> CycleRow:
        """After the sends: bus log, statistics, the cycle row (to the record sink)."""
        self._flush_bus_log()
        period = (c.now - self._last_cycle_t) if self._last_cycle_t is not None else _NAN
        self._last_cycle_t = c.now
        n = self.counters
        n.cycles += 1
        if c.triggered:
            n.triggered_cycles += 1
            self.latency_ms.add(1e3 * c.latency)
        else:
            n.watchdog_cycles += 1
        self.compute_us.add(1e6 * c.compute)
        if period == period:
            self.jitter_ms.add(1e3 * abs(period - self.ts))
        row = CycleRow(n.cycles - 1, c.now - self._t0, c.wall, 1 if c.triggered else 0,
                       c.y, c.e, c.v, c.p_a, c.p_b, c.r, c.leaf, c.depth, int(c.u), c.clamped, c.feasible,
                       c.mode, c.faults, 1e6 * c.compute, 1e3 * c.latency,
                       1e3 * period if period == period else _NAN, c.miss, c.lost,
                       c.y_pred, c.e_pred, c.v_pred, c.p_a_pred)
        if self.cycle_log is not None:
            try:
                self.cycle_log.write(row)
            except Exception as exc:  # noqa: BLE001 - logging must never stop control
                self._log_failure("cycle log", exc, 1)
            else:
                self._log_raising.discard("cycle log")
        return row

    # ------------------------------------------------------------------ schedule
    def start(self, now: Optional[float] = None) -> None:
        """Arm the deadline watchdog (idempotent)."""
        if self.started:
            return
        self.started = True
        now = self.clock() if now is None else now
        self._deadline = now + self.ts + self.grace
        log.info("control loop started: %s, Ts = %.1f ms, failsafe %d, delay compensation %s, domain %s",
                 self.controller.describe(), 1e3 * self.ts, self.failsafe_valve,
                 "off" if self.compensation is None else self.compensation.describe(),
                 "none" if self.domain is None else "the controller's box")

    def _triggered_cycle(self, now: float) -> CycleRow:
        row = self.cycle(now, True)
        self._deadline = self._pos_rx + self.ts + self.grace
        return row

    def _watchdog_cycle(self, now: float) -> CycleRow:
        row = self.cycle(now, False)
        self._deadline += self.ts
        if self._deadline <= now:
            self._deadline = now + self.ts
        return row

    def _wait_for_sample(self, now: float, wait: float) -> bool:
        """Block up to ``wait`` wall seconds for the sample's position and pressure frames."""
        triggered = False
        end = time.perf_counter() + wait
        while not (self._pos_new and self._pres_since_pos):
            remaining = end - time.perf_counter()
            if remaining <= 0.0:
                break
            msg = self._recv(remaining)
            if msg is not None:
                triggered |= self._handle(msg, now)
        return triggered | self.drain(now)

    def service(self, now: float, wait: float = 0.0) -> Optional[CycleRow]:
        """Step at the caller's time ``now``: drain; run the cycle if a trigger came
        or the watchdog deadline passed. Returns the row or None.

        ``wait`` > 0 (lockstep over a real bus, whose delivery is asynchronous):
        block up to ``wait`` wall seconds for the sample's position *and*
        pressure frames before deciding; 0 never blocks (in-process virtual bus).
        """
        if self.closed:
            return None
        if not self.started:
            self.start(now)
        triggered = self.drain(now)
        if wait > 0.0 and not (self._pos_new and self._pres_since_pos):
            triggered |= self._wait_for_sample(now, wait)
        if triggered:
            return self._triggered_cycle(now)
        if now >= self._deadline - 1e-12:
            return self._watchdog_cycle(now)
        return None

    def stop(self) -> None:
        """Ask :meth:`run` to return after the current cycle (thread and signal safe)."""
        self._stop.set()

    def _sync_pressure(self, now: float) -> float:
        """Wait at most ``sync_wait`` for the trigger sample's pressure frame."""
        if self._pres_since_pos or self.sync_wait <= 0.0:
            return now
        end = now + self.sync_wait
        while not self._pres_since_pos:
            remaining = end - self.clock()
            if remaining <= 0.0:
                self.counters.sync_timeouts += 1
                break
            msg = self._recv(remaining)
            if msg is not None:
                self._handle(msg, self.clock())
        return self.clock()

    @contextlib.contextmanager
    def _stop_on_signals(self, enabled: bool) -> Iterator[None]:
        """SIGINT/SIGTERM stop the loop after the current cycle; repeated ones change nothing (the
        shutdown, :meth:`close`, runs to its end: failsafe valve, final status, logs closed)."""
        previous: dict = {}
        if enabled and threading.current_thread() is threading.main_thread():
            count = itertools.count()
            self.stop_signals = signals_seen = []

            def handler(signum, frame):  # noqa: ARG001
                signals_seen.append(signum)
                # never raise: a repeated signal must not cut the shutdown (closing the logs). Set
                # the event in the first run only (next() is one C call, so a handler nested in this
                # one gets another number): a handler run inside the first one's Event.set() would
                # deadlock
                if next(count) == 0:
                    self._stop.set()

            for sig in (signal.SIGINT, signal.SIGTERM):
                try:
                    previous[sig] = signal.signal(sig, handler)
                except (ValueError, OSError):  # pragma: no cover
                    pass
        try:
            yield
        finally:
            for sig, old in previous.items():
                try:
                    signal.signal(sig, old)
                except (ValueError, OSError):  # pragma: no cover
                    pass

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
                self._triggered_cycle(self._sync_pressure(now))
            elif now >= self._deadline:
                self.drain(now)
                if self._pos_new:  # arrived right at the deadline
                    self._triggered_cycle(self._sync_pressure(now))
                else:
                    self._watchdog_cycle(now)
            else:
                continue
            self.gc.idle()

    def run(self, duration: Optional[float] = None, max_cycles: Optional[int] = None,
            handle_signals: bool = True) -> LoopCounters:
        """Run in real time until ``duration`` [s], ``max_cycles``, :meth:`stop`,
        Ctrl-C or SIGTERM; always ends through :meth:`close`."""
        with self._stop_on_signals(handle_signals):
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
        """Failsafe valve, final status (STOPPED), flush and close the logs (idempotent, never raises
        for a log: a log that cannot be closed is reported in :attr:`log_dropped` and the log's own
        counters, see :meth:`log_stats`)."""
        if self.closed:
            return
        self.closed = True
        try:
            try:
                self.sender.send_valve(self.failsafe_valve)
                self.sender.send_status(int(Mode.STOPPED), self.faults, -1, 0.0, final=True)
            except Exception as exc:  # never let shutdown fail before the logs are closed
                log.error("final failsafe/status not sent: %s", exc)
            self.mode = int(Mode.STOPPED)
        finally:
            try:
                self._flush_bus_log()
            finally:
                try:
                    self._close_sink("cycle log", self.cycle_log, "close")
                finally:
                    self._close_sink("bus log", self.bus_log, "stop")

    def _close_sink(self, what: str, sink: Any, method: str) -> None:
        if sink is None:
            return
        try:
            getattr(sink, method)()
        except Exception as exc:  # noqa: BLE001 - reported, the other log is closed too
            self._log_failure(what, exc, 0)
            self.log_close_errors.append(f"{what}: {type(exc).__name__}: {exc}")

    def log_stats(self) -> dict[str, Any]:
        """The logs' counters (``stats()`` of a :class:`runtime.cyclelog.CycleLog` /
        :class:`runtime.logs.BusLog`), records dropped by a failing sink, close errors."""
        out: dict[str, Any] = {}
        for what, sink in (("cycle_log", self.cycle_log), ("bus_log", self.bus_log)):
            stats = getattr(sink, "stats", None)
            if callable(stats):
                try:
                    out[what] = stats()
                except Exception:  # noqa: BLE001  pragma: no cover
                    pass
        out["dropped_by_loop"] = dict(self.log_dropped)
        out["close_errors"] = list(self.log_close_errors)
        return out

    def logs_complete(self) -> bool:
        """Every record given to the logs is on disk (and they are closed, if :meth:`close` ran)."""
        if self.log_dropped or self.log_close_errors:
            return False
        return all(getattr(sink, "complete", True) for sink in (self.cycle_log, self.bus_log)
                   if sink is not None)

    def __enter__(self) -> "ControlLoop":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def summary(self) -> dict[str, Any]:
        """Counters, rejections and timing percentiles (JSON-able)."""
        return {
            "counters": self.counters.as_dict(),
            "rejections": dict(self.decoder.rejections),
            "timeouts": dict(self.watchdog.timeouts),
            "estimator_resets": self.estimator.resets,
            "compute_time_us": self.compute_us.summary(),
            "reaction_latency_ms": self.latency_ms.summary(),
            "period_jitter_ms": self.jitter_ms.summary(),
            "mode": int(self.mode),
            "delay_compensation": None if self.compensation is None else self.compensation.describe(),
            "domain": None if self.domain is None else [list(self.domain[0]), list(self.domain[1])],
            "rt": self.rt_report.as_dict() if self.rt_report is not None else None,
            "e2e": self.e2e.summary(),
            "plausibility": self.plausibility.summary(),
            "recovery": self.recovery.summary(),
            "logs": self.log_stats(),
        }
