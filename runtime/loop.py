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
   implausible value fails the cycle safe, fault bit SENSOR_IMPLAUSIBLE); the
   reference's range and rate checks and its cap (:mod:`runtime.reference`: an
   implausible reference fails the cycle safe, a capped one, and a capped r_N,
   keeps control; both fault bit REFERENCE_IMPLAUSIBLE);
2. **build the state** (``_build_state``): velocity from the Kalman filter
   (or its extrapolation while coasting), and right after its update the cross-check of
   position against pressure through the design model (the ``model`` check of
   :mod:`runtime.plausibility`: a fault fails the cycle safe, SENSOR_IMPLAUSIBLE); with delay compensation
   (``[predictor]``, for a controller whose class ``predicts_delay``) the
   state (y, v, p_A) predicted over the valve delay with the command in
   flight (the last ``ValveCommand`` sent, :mod:`runtime.predictor`);
   x~ = [e, v, p_A, r] of that state with e saturated to +-e_sat (a problem with
   ``[problem] preview`` gets x~ = [e, v, p_A, r, dr], dr = r_N - r with r_N from the latest valid
   ``ClutchPreview`` or r when it is missing, stale, implausible or of another
   horizon: :class:`runtime.state.PreviewInput`, fault bit PREVIEW_FALLBACK, counted
   in ``preview_fallback_cycles``; a problem without preview ignores ``ClutchPreview``
   frames, they are not even decoded); the domain
   check (only for a controller with a ``domain``: the explicit controller);
3. **decide** (``_decide``): the decision pipeline, the one place of the valve
   decision (:class:`runtime.state.DecisionPipeline`, in this order: the
   controller's decision, the configured out-of-domain / infeasible actions,
   the settling cycles before control resumes, the constraint recovery outside
   [y_min, y_max] (:mod:`runtime.recovery`: VENT above y_max, FILL below
   y_min for an infeasible or off-domain decision, fault bit
   CONSTRAINT_RECOVERY)), or the failsafe valve without a usable state
   (compute time = steps 1-3);
4. **actuate** (``_actuate``): ``ValveCommand`` first (pre-encoded frames,
   retried with back-off on ``CanError``, :mod:`runtime.sender`), then both
   ``ControllerStatus`` pages (with SEND_ERROR when the valve command of the
   cycle needed a retry); reaction latency = valve frame sent minus the
   trigger frame's receive timestamp;
5. **record** (``_record``): bus log, statistics and the typed cycle row
   (:data:`runtime.cyclelog.CycleRow`) to the record sink (every log through one
   interface, :class:`qempc.logsinks.GuardedSink` over a :class:`qempc.logsinks.LogSink`): the *measured*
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

import logging
import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Optional

import can

import dbc
from dbc.codec import DecodedFrame, Fault, FrameDecoder, FrameEncoder, FrameError
from qempc.logsinks import FrameSink

from .config import ProblemConfig, RuntimeConfig, parameter_names
from .contract import POSITION, PRESSURE, PREVIEW, PREVIEW_MESSAGES, REFERENCE, TRAJECTORY_MESSAGE, Mode
from .errors import RuntimeConfigError
from .controllers import Controller, Decision
from .cyclelog import COLUMNS as _CYCLE_COLUMNS
from .cyclelog import CycleRow, row_type
from .estimator import VelocityEstimator
from .plausibility import PlausibilityCheck
from .predictor import DelayCompensation, create_compensation
from .reference import ReferenceSupervisor
from .schedule import ScheduleCounters, TriggeredLoop
from .sender import Sender
from .state import DecisionPipeline, FrameStore, PreviewInput, StateBuilder, TrajectoryInput
from .stats import RunningStats
from .watchdog import E2EWatch, MessageWatchdog, RejectionWatch

__all__ = ["ControlLoop", "LoopCounters", "FrameTap", "VelocitySource", "FROM_CONFIG"]

log = logging.getLogger(__name__)

#: where r_N stands in the record of a preview problem (right after r)
_R_N_AT = _CYCLE_COLUMNS.index("r") + 1

_NAN = math.nan
_TIMEOUT_BITS = int(Fault.POSITION_TIMEOUT | Fault.PRESSURE_TIMEOUT | Fault.REFERENCE_TIMEOUT)
_F_SEND = int(Fault.SEND_ERROR)
_F_MISS = int(Fault.DEADLINE_MISS)
_F_EST = int(Fault.ESTIMATOR_RESET)
_F_COUNTER = int(Fault.COUNTER_ERROR)
_F_LOG = int(Fault.LOG_WRITE_ERROR)
_F_PREVIEW = int(Fault.PREVIEW_FALLBACK)
_F_IMPLAUSIBLE = int(Fault.SENSOR_IMPLAUSIBLE)

#: ``frame_tap(frame)``: called with every valid frame the loop received, after storing it.
FrameTap = Callable[[DecodedFrame], None]
#: ``velocity_source()``: a velocity [m/s] replacing the estimate in a triggered cycle, or None.
VelocitySource = Callable[[], Optional[float]]
#: ``ControlLoop(predictor=FROM_CONFIG)`` (the default): the delay compensation of ``[predictor]``.
FROM_CONFIG: Any = object()


@dataclass
class LoopCounters(ScheduleCounters):
    """Counters of a loop run (all since start): :class:`runtime.schedule.ScheduleCounters` and the clutch's."""

    coasting_cycles: int = 0
    superseded_position_frames: int = 0
    lost_position_frames: int = 0
    estimator_resets: int = 0
    #: cycles of a problem with preview that used r_N = r (no usable ClutchPreview)
    preview_fallback_cycles: int = 0
    #: failsafe cycles for an implausible reference (range or rate, :mod:`runtime.reference`)
    reference_implausible_cycles: int = 0
    #: cycles whose reference (or previewed r_N) was capped to the controller's domain and y_max
    reference_capped_cycles: int = 0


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
    r_n: tuple[float, ...] = ()     # (r_N,); a trajectory preview: (r_1, ..., r_N); () without one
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


class ControlLoop(TriggeredLoop):
    """The runtime's control loop on one python-can bus.

    :param bus: any python-can bus (not owned: the caller shuts it down).
    :param controller: a :class:`~runtime.controllers.Controller`.
    :param problem: the problem config (Ts, e_sat, box, [plant] constants).
    :param config: runtime settings (default: built-in defaults).
    :param cycle_log: optional sink getting every :class:`~runtime.cyclelog.CycleRow`: a
        :class:`qempc.logsinks.LogSink` such as a :class:`~runtime.cyclelog.CycleLog`, or any
        object with ``write(row)`` and ``close()`` (owned: closed by :meth:`close`).
    :param bus_log: optional sink getting every frame received and sent: a
        :class:`qempc.logsinks.FrameSink` such as a :class:`qempc.logfiles.BusLog` (stamped from
        its clock when the loop handled the frame), or any ``can.Listener`` such as
        ``can.Logger("bus.blf")`` (the frames as they are; owned: stopped by :meth:`close`).

    The loop talks to its logs only through :class:`qempc.logsinks.GuardedSink` (``sinks``):
    a sink that raises or reports a fault never stops the control (fault bit LOG_WRITE_ERROR,
    :meth:`log_fault`; counters in :meth:`log_stats`).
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

    stopped_mode = int(Mode.STOPPED)

    def __init__(self, bus: can.BusABC, controller: Controller, problem: ProblemConfig,
                 config: Optional[RuntimeConfig] = None, *, cycle_log: Optional[Any] = None,
                 bus_log: Optional[FrameSink | can.Listener] = None, clock: Callable[[], float] = time.monotonic,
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
        self._init_schedule(cycle_log, bus_log)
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
        self._check_domain(problem)
        self.builder = StateBuilder(problem.e_sat, self.domain, cfg.controller.domain_margin)
        if predictor is FROM_CONFIG:
            predictor = create_compensation(cfg.predictor, problem) if controller.predicts_delay else None
        #: the delay compensation applied (None: the controller gets the measured state)
        self.compensation: Optional[DelayCompensation] = predictor if controller.predicts_delay else None
        timeouts = cfg.watchdog.timeouts
        self.watchdog = MessageWatchdog({k: n for k, n in timeouts.items() if k not in PREVIEW_MESSAGES},
                                        cfg.loop.trigger_grace, self.decoder)
        self.rejects = RejectionWatch(self.decoder)
        #: r_N (or r_1..r_N) of a problem with preview (None: the problem has none; the preview
        #: messages it does not use are ignored)
        self.preview: Optional[PreviewInput] = None
        used: tuple[str, ...] = ()
        e2e_names: tuple[str, ...] = (POSITION, PRESSURE, REFERENCE)
        if problem.trajectory:
            self.preview = TrajectoryInput(problem.Ts, problem.horizon, timeouts.get(TRAJECTORY_MESSAGE, 1),
                                           cfg.loop.trigger_grace)
            used = (TRAJECTORY_MESSAGE,)
        elif problem.has_preview:
            self.preview = PreviewInput(problem.preview_horizon, timeouts.get(PREVIEW, 1), cfg.loop.trigger_grace)
            used = (PREVIEW,)
        self._ignored_ids: frozenset[int] = frozenset(dbc.message(m).frame_id for m in PREVIEW_MESSAGES
                                                      if m not in used)
        e2e_names += used
        #: the record's row type (r_N, or r_1..r_N, after r with preview)
        self._row = row_type(problem.has_preview, problem.horizon if problem.trajectory else 0)
        self._n_ahead = problem.horizon if problem.trajectory else 1
        #: the per-cycle E2E check (NO_NEW_DATA) and the sequence errors of the input streams (sensors and reference)
        self.e2e = E2EWatch(self.decoder, e2e_names)
        self.plausibility = PlausibilityCheck(cfg.plausibility, problem, cfg.estimator.model == "pressure",
                                              self._model_predictor(cfg, problem))
        #: range and rate checks and the cap of ClutchReference (and of r_N)
        self.reference = ReferenceSupervisor(cfg.reference, problem, self.domain)
        #: the valve decision, in order: decide -> resolve -> settle -> recover
        self.decision = DecisionPipeline(controller, cfg, problem)
        self.recovery = self.decision.recovery
        self.coast_allowed = cfg.watchdog.timeouts.get(POSITION, 0) > 0

    def _model_predictor(self, cfg: RuntimeConfig, problem: ProblemConfig) -> Optional[DelayCompensation]:
        """The design model for the pressure residual of the model check: an instance of ``[predictor]``
        of its own (a compensation given to the loop is not called by it) for a loop with delay
        compensation; None when the check or ``model_pressure`` is off, ``[predictor] name = "none"`` or the controller has no
        compensation (the relay never loads the predictor: the force residual only)."""
        p = cfg.plausibility
        if self.compensation is None or not (p.enabled and p.model_check and p.model_pressure
                                             and cfg.estimator.model == "pressure"):
            return None
        return create_compensation(cfg.predictor, problem)

    def _check_domain(self, problem: ProblemConfig) -> None:
        """The controller's domain has one entry per parameter of x~ (4, 5 with preview)."""
        names = problem.parameter_names
        if self.domain is not None and len(self.domain[0]) != len(names):
            raise RuntimeConfigError(f"{problem.source}: [problem] preview = {problem.preview!r} gives x~ = "
                                     f"[{', '.join(names)}], but the controller's domain has "
                                     f"{len(self.domain[0])} entries")

    def _reset_bookkeeping(self) -> None:
        """Trigger, coasting and estimator bookkeeping of a new loop (the schedule's is
        :class:`runtime.schedule.TriggeredLoop`'s)."""
        self._t0: Optional[float] = None
        self._last_cycle_t: Optional[float] = None
        self._pos_steps = 0
        self._pos_lost = 0
        self._pos_stamp = _NAN
        self._coast_steps = 0
        self._est_resets_seen = 0

    def _describe_start(self) -> str:
        return ("%s, Ts = %.1f ms, failsafe %d, delay compensation %s, domain %s"
                % (self.controller.describe(), 1e3 * self.ts, self.failsafe_valve,
                   "off" if self.compensation is None else self.compensation.describe(),
                   "none" if self.domain is None else "the controller's box"))

    # ------------------------------------------------------------------ receive
    def _handle(self, msg: can.Message, now: float) -> bool:
        """Decode one received frame into the store; True if it is a new valid trigger frame."""
        self.counters.frames_received += 1
        self._log_rx(msg)
        if msg.is_error_frame:
            self.counters.error_frames += 1
            return False
        if msg.arbitration_id in self._ignored_ids:   # ClutchPreview without a preview problem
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
            if self._trigger_new:
                self.counters.superseded_position_frames += 1
            self._trigger_new = True
            self._pos_steps += 1 + frame.lost
            self._pos_lost += frame.lost
            self.counters.lost_position_frames += frame.lost
            self._pos_stamp = msg.timestamp
            self._trigger_rx = now
            self._synced = False
            return True
        if name == PRESSURE:
            self._synced = True
        return False

    @property
    def last_decision(self) -> Optional[Decision]:
        """The controller's latest decision (None before the first)."""
        return self.decision.last_decision

    @property
    def ever_ran(self) -> bool:
        """A controller move was ever applied."""
        return self.decision.ever_ran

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
        self._trigger_new = False
        self._pos_steps = self._pos_lost = 0
        c.usable = not (c.faults & _TIMEOUT_BITS) and (c.triggered or self.coast_allowed)
        if broken:     # an input stream (sensor, reference) out of sequence (replay, second sender): failsafe now
            c.faults |= _F_COUNTER
            c.usable = False
            self.counters.sequence_failsafe_cycles += 1
            if POSITION in broken:
                self.plausibility.forget_position()
        if c.usable:
            frames = self.store.frames
            p = frames[PRESSURE].signals
            c.p_a, c.p_b = p["PressureA"], p["PressureB"]
            self._read_reference(c, frames[REFERENCE].signals["Reference"])
            if c.triggered:
                c.y = frames[POSITION].signals["Position"]
            bits = self.plausibility.check(c.y if c.triggered else None, c.now, c.steps, self.u_in_flight,
                                           c.p_a, c.p_b)
            if bits:
                c.faults |= bits
                c.usable = False
                self.counters.implausible_cycles += 1

    def _read_reference(self, c: _Cycle, r: float) -> None:
        """r (and r_N) of the cycle, supervised and capped (:mod:`runtime.reference`): an implausible
        reference fails the cycle safe, a capped one keeps control; both set REFERENCE_IMPLAUSIBLE."""
        c.r, bits, plausible = self.reference.check(r, c.now)
        capped = bool(bits) and plausible
        if not plausible:
            c.usable = False
            self.counters.reference_implausible_cycles += 1
        elif self.preview is not None:
            self._read_preview(c)
            capped_n = [self.reference.preview(r_k) for r_k in c.r_n]    # each instant capped as r
            c.r_n = tuple(v for v, _ in capped_n)
            preview_bits = 0
            for _, b in capped_n:
                preview_bits |= b
            bits |= preview_bits
            capped = capped or bool(preview_bits)
        c.faults |= bits
        if capped:
            self.counters.reference_capped_cycles += 1

    def _read_preview(self, c: _Cycle) -> None:
        """(r_N,) or (r_1..r_N) of the cycle: the latest usable preview frame, or r (fault bit, counted)."""
        value, fell_back = self.preview.value(self.store, c.now, c.r)
        c.r_n = value if isinstance(value, tuple) else (value,)
        if fell_back:
            c.faults |= _F_PREVIEW
            self.counters.preview_fallback_cycles += 1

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
            jump = est.resets != self._est_resets_seen
            if jump:
                self._est_resets_seen = self.counters.estimator_resets = est.resets
                c.faults |= _F_EST
                self.decision.settle_again()   # the controller is reset when control resumes
            if self.plausibility.model(est.disturbance, c.now, jump, c.y, est.velocity, c.p_a, c.steps,
                                       self.u_in_flight) is not None:   # position vs pressure
                c.faults |= _F_IMPLAUSIBLE
                c.usable = False
                self.counters.implausible_cycles += 1
                return None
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
        r_n = None if self.preview is None else c.r_n
        if comp is None:
            xt, ood = self.builder.build(c.y, c.v, c.p_a, c.r, r_n)
            c.e = xt[0]
            return xt, ood
        c.e = self.builder.build(c.y, c.v, c.p_a, c.r)[0][0]    # measured (for the record)
        c.y_pred, c.v_pred, c.p_a_pred = comp.predict(c.y, c.v, c.p_a, self.u_in_flight)
        xt, ood = self.builder.build(c.y_pred, c.v_pred, c.p_a_pred, c.r, r_n)
        c.e_pred = xt[0]
        return xt, ood

    def _decide(self, c: _Cycle, state: Optional[tuple[list[float], bool]]) -> None:
        """Valve command and mode: the decision pipeline (:class:`runtime.state.DecisionPipeline`:
        decide -> resolve -> settle -> recover), or the failsafe valve without a usable state."""
        if state is None:
            self._failsafe(c)
            return
        xt, ood = state
        y_measured = c.y if c.triggered else math.nan   # coasting: y is an extrapolation
        d, c.u, c.mode, faults = self.decision.decide(xt, ood, y_measured)
        c.faults |= faults
        c.leaf, c.depth, c.clamped, c.feasible = d.leaf, d.depth, int(d.clamped), int(d.feasible)
        self.counters.controller_errors = self.decision.controller_errors
        self.counters.recovery_cycles = self.recovery.cycles

    def _failsafe(self, c: _Cycle) -> None:
        """No usable state: failsafe valve, estimator dropped, control resumes after settling."""
        c.u, c.mode, starts = self.decision.fail_safe()
        if starts:
            log.warning("failsafe: valves %s (faults 0x%04X)", self.failsafe_valve, c.faults)
        self.estimator.invalidate()
        self._coast_steps = 0

    def _actuate(self, c: _Cycle) -> None:
        """Send the valve command (reaction latency, deadline miss), then the status pages."""
        sent = self.sender.send_command(c.u)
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
        if self.preview is not None:     # the record of a preview problem has r_N (r_1..r_N) after r
            ahead = c.r_n or (_NAN,) * self._n_ahead
            row = self._row(*row[:_R_N_AT], *ahead, *row[_R_N_AT:])
        self._write_row(row)
        return row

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
            "model_residual": self.plausibility.residual_summary(),
            "reference": self.reference.summary(),
            "recovery": self.recovery.summary(),
            "preview": None if self.preview is None else self.preview.summary(),
            "logs": self.log_stats(),
        }
