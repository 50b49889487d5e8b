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

Each cycle:

1. drains the receive queue (``bus.recv(timeout=0)`` until empty) decoding
   every frame through the codec (CRC, AliveCounter, length, id, range);
   the latest *valid* frame per message is kept, older queued ones are
   superseded; rejections are counted per reason;
2. if the trigger arrived before the same sample's ``ClutchPressure`` frame,
   waits at most ``[loop] sync_wait`` for it;
3. checks the watchdogs; builds x~ = [e, v, p_A, r] (velocity from the Kalman
   filter, e saturated to +-e_sat); asks the controller; applies the
   out-of-domain / infeasible actions (compute time = this step);
4. sends ``ValveCommand`` (frames pre-encoded by the codec for every valve
   state and AliveCounter, so no encoding on the critical path; retried with
   back-off on ``CanError``), then both ``ControllerStatus`` pages; reaction
   latency = time the valve frame was sent minus the trigger frame's receive
   timestamp;
5. after the sends: bus log, cycle record, statistics, GC slack work.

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
import signal
import threading
import time
from dataclasses import asdict, dataclass
from typing import Any, Callable, Optional

import can

from dbc.codec import Fault, FrameDecoder, FrameEncoder, FrameError

from .config import ProblemConfig, RuntimeConfig
from .controllers import Controller, Decision
from .cyclelog import CycleLog
from .estimator import VelocityEstimator
from .metrics import RunningStats
from .rt import GcGuard, apply_rt
from .state import FrameStore, Mode, StateBuilder, action_value, resolve
from .watchdog import MessageWatchdog, RejectionWatch

__all__ = ["ControlLoop", "LoopCounters", "POSITION", "PRESSURE", "REFERENCE", "TRUTH"]

log = logging.getLogger(__name__)

POSITION, PRESSURE, REFERENCE, TRUTH = "ClutchPosition", "ClutchPressure", "ClutchReference", "PlantTruth"
VALVE, STATUS = "ValveCommand", "ControllerStatus"
NO_LEAF_RAW = 16777215
_NAN = math.nan
_TIMEOUT_BITS = int(Fault.POSITION_TIMEOUT | Fault.PRESSURE_TIMEOUT | Fault.REFERENCE_TIMEOUT)
_F_SEND = int(Fault.SEND_ERROR)
_F_MISS = int(Fault.DEADLINE_MISS)
_F_EST = int(Fault.ESTIMATOR_RESET)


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

    def as_dict(self) -> dict:
        return asdict(self)


class ControlLoop:
    """The runtime's control loop on one python-can bus.

    :param bus: any python-can bus (not owned: the caller shuts it down).
    :param controller: a :class:`~runtime.controllers.Controller`.
    :param problem: the problem config (Ts, e_sat, box, [plant] constants).
    :param config: runtime settings (default: built-in defaults).
    :param cycle_log: optional :class:`~runtime.cyclelog.CycleLog` (owned: closed by :meth:`close`).
    :param bus_log: optional ``can.Listener`` such as ``can.Logger("bus.blf")``
        getting every frame received and sent (owned: stopped by :meth:`close`).
    :param clock: monotonic time source of :meth:`run` [s].
    :param velocity_from_truth: TEST ONLY: control with PlantTruth.Velocity of the
        sample instead of the estimate (to measure what estimation costs in HIL).
    :param deadline_check: count reaction latencies above ``[loop] reaction_deadline``
        as deadline misses (False for lockstep simulation, whose wall-clock
        timing is not real time; latencies are still measured).
    """

    def __init__(self, bus: can.BusABC, controller: Controller, problem: ProblemConfig,
                 config: Optional[RuntimeConfig] = None, *, cycle_log: Optional[CycleLog] = None,
                 bus_log: Optional[can.Listener] = None, clock: Callable[[], float] = time.monotonic,
                 encoder: Optional[FrameEncoder] = None, decoder: Optional[FrameDecoder] = None,
                 velocity_from_truth: bool = False, deadline_check: bool = True) -> None:
        self.bus = bus
        self.controller = controller
        self.problem = problem
        self.config = config if config is not None else RuntimeConfig()
        cfg = self.config
        self.cycle_log = cycle_log
        self.bus_log = bus_log
        self.clock = clock
        self.encoder = encoder if encoder is not None else FrameEncoder()
        self.decoder = decoder if decoder is not None else FrameDecoder()
        self.ts = problem.Ts
        self.grace = cfg.loop.trigger_grace * self.ts
        self.sync_wait = cfg.loop.sync_wait
        self.reaction_deadline = cfg.loop.reaction_deadline
        self.status_enabled = cfg.loop.status

        # ValveCommand frames pre-encoded by the codec for every (state, AliveCounter) pair:
        # the latency-critical send then needs no encoding (the loop owns this counter)
        from .config import valve_levels

        self._valve_frames: dict[tuple[int, int], bytes] = {}
        for u in sorted(set(valve_levels().values())):
            for ctr in range(16):
                m = self.encoder.encode(VALVE, {"ValveState": u}, counter=ctr)
                self._valve_frames[(u, ctr)] = bytes(m.data)
                self._valve_id, self._valve_dlc = m.arbitration_id, m.dlc
        self._valve_ctr = 0

        self.store = FrameStore()
        self.estimator = VelocityEstimator(cfg.estimator, problem)
        box = controller.box or (problem.box_lo, problem.box_hi)
        self.builder = StateBuilder(problem.e_sat, box, cfg.controller.domain_margin)
        self.watchdog = MessageWatchdog(cfg.watchdog.timeouts, cfg.loop.trigger_grace, self.decoder)
        self.rejects = RejectionWatch(self.decoder)
        self.failsafe_valve = cfg.failsafe_valve
        self.hold = action_value("HOLD")
        self.ood_action = action_value(cfg.controller.out_of_domain)
        self.infeasible_action = action_value(cfg.controller.infeasible)
        self.resume_cycles = cfg.failsafe.resume_cycles
        self.coast_allowed = cfg.watchdog.timeouts.get(POSITION, 0) > 0
        self.velocity_from_truth = bool(velocity_from_truth)
        self.deadline_check = bool(deadline_check)

        self.counters = LoopCounters()
        self.compute_us = RunningStats()
        self.latency_ms = RunningStats()
        self.jitter_ms = RunningStats()
        self.mode = int(Mode.INIT)
        self.faults = 0
        self.last_u = self.failsafe_valve
        self.last_decision = None
        self.ever_ran = False
        self.closed = False
        self.started = False
        self._stop = threading.Event()

        # per-cycle bookkeeping
        self._t0: Optional[float] = None
        self._deadline: Optional[float] = None
        self._last_cycle_t: Optional[float] = None
        self._pos_new = False
        self._pos_steps = 0
        self._pos_lost = 0
        self._pos_stamp = _NAN
        self._pos_rx = _NAN
        self._pres_since_pos = False
        self._truth_slot = None
        self._pending_row: Optional[list] = None
        self._rx_buffer: list[can.Message] = []
        self._resume = self.resume_cycles
        self._in_failsafe = True
        self._send_failed = False
        self._status_skip = 0
        self._status_backoff = 0
        self._coast_steps = 0
        self._est_resets_seen = 0
        self._send_timeout = cfg.send.timeout if cfg.send.timeout > 0 else 0.0
        #: garbage-collector guard of the loop ([rt] gc; applies also without [rt] enabled)
        self.gc = GcGuard(cfg.rt.gc)
        self.rt_report = None

    # ------------------------------------------------------------------ receive
    def _handle(self, msg: can.Message, now: float) -> bool:
        """Decode one received frame into the store; True if it is a new valid trigger frame."""
        self.counters.frames_received += 1
        if self.bus_log is not None:
            self._rx_buffer.append(msg)
        if msg.is_error_frame:
            self.counters.error_frames += 1
            return False
        try:
            frame = self.decoder.decode(msg)
        except FrameError:
            return False
        name = frame.name
        self.store.put(frame, now)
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
            self._truth_slot = None
            if self._pending_row is not None:
                self._write_row(self._pending_row)
                self._pending_row = None
            return True
        if name == PRESSURE:
            self._pres_since_pos = True
        elif name == TRUTH:
            if self._pending_row is not None:
                self._fill_truth(self._pending_row, frame)
                self._write_row(self._pending_row)
                self._pending_row = None
            else:
                self._truth_slot = frame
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

    # ------------------------------------------------------------------ send
    def _send(self, msg: can.Message, critical: bool) -> Optional[float]:
        """Send with retries (critical) or once; returns the wall time sent, None if it failed."""
        attempts = 1 + (self.config.send.retries if critical else 0)
        delay = self.config.send.backoff
        for i in range(attempts):
            try:
                self.bus.send(msg, timeout=self._send_timeout)
                return time.time()
            except (can.CanError, OSError) as exc:
                self.counters.send_errors += 1
                self._send_failed = True
                if self.counters.send_errors == 1 or self.counters.send_errors % 1000 == 0:
                    log.warning("send error (%d so far): %s", self.counters.send_errors, exc)
                if i + 1 < attempts:
                    self.counters.send_retries += 1
                    if delay > 0:
                        time.sleep(delay)
                    delay *= 2.0
        self.counters.send_failures += 1
        return None

    def _valve_message(self, u: int) -> can.Message:
        """The next ValveCommand frame (pre-encoded by the codec, AliveCounter advanced)."""
        data = self._valve_frames.get((u, self._valve_ctr))
        if data is None:  # pragma: no cover - u comes from the levels / configured actions
            log.error("ValveCommand %r is not a valve state; sending the failsafe state", u)
            data = self._valve_frames[(self.failsafe_valve, self._valve_ctr)]
        self._valve_ctr = (self._valve_ctr + 1) & 0x0F
        return can.Message(arbitration_id=self._valve_id, is_extended_id=False, dlc=self._valve_dlc,
                           data=data, check=False)

    def _send_status(self, mode: int, faults: int, leaf: int, compute: float, final: bool = False) -> None:
        if not self.status_enabled:
            return
        if self._status_skip > 0 and not final:
            self._status_skip -= 1
            self.counters.status_skipped += 1
            return
        try:
            frames = self.encoder.encode_pages(STATUS, {
                "Mode": int(mode), "FaultBits": int(faults) & 0xFFFF,
                "LeafIndex": NO_LEAF_RAW if leaf < 0 else min(int(leaf), NO_LEAF_RAW - 1),
                "ComputeTime": min(max(compute, 0.0), 0.065535),
                "DeadlineMisses": min(self.counters.deadline_misses, 65535)})
        except Exception as exc:  # pragma: no cover - values are clamped to the DBC ranges
            log.error("ControllerStatus not encoded: %s", exc)
            return
        for frame in frames:
            sent = self._send(frame, critical=final)
            if sent is None:
                self._status_backoff = min(max(1, 2 * self._status_backoff), self.config.send.max_skip_cycles)
                self._status_skip = self._status_backoff
                return
            frame.timestamp = sent
            self._log_tx(frame)
        self._status_backoff = 0

    def _log_tx(self, msg: can.Message) -> None:
        if self.bus_log is not None:
            msg.is_rx = False
            self._rx_buffer.append(msg)

    # ------------------------------------------------------------------ the cycle
    def _fill_truth(self, row: list, frame) -> None:
        s = frame.signals
        row[22] = float(s.get("Velocity", _NAN))
        row[23] = float(s.get("AppliedValve", -1))

    def _write_row(self, row: list) -> None:
        if self.cycle_log is not None:
            self.cycle_log.write(row)

    def cycle(self, now: float, triggered: bool) -> list:
        """Run one control cycle at loop time ``now`` (frames already drained); returns its record row."""
        if self._pending_row is not None:  # the previous row (its truth frame never came)
            self._write_row(self._pending_row)
            self._pending_row = None
        perf = time.perf_counter
        wall = time.time()
        t_start = perf()
        if self._t0 is None:
            self._t0 = now
        c = self.counters
        store = self.store
        faults = self.watchdog.check(store, now) | self.rejects.check()
        if self._send_failed:
            faults |= _F_SEND
            self._send_failed = False
        steps, lost = self._pos_steps, self._pos_lost
        self._pos_new = False
        self._pos_steps = self._pos_lost = 0

        y = e = v = p_a = p_b = r = _NAN
        leaf, depth, clamped, feasible = -1, 0, 0, 0
        healthy = not (faults & _TIMEOUT_BITS)
        if healthy and (triggered or self.coast_allowed):
            frames = store.frames
            p = frames[PRESSURE].signals
            p_a, p_b = p["PressureA"], p["PressureB"]
            r = frames[REFERENCE].signals["Reference"]
            est = self.estimator
            if triggered:
                y = frames[POSITION].signals["Position"]
                if not est.valid:
                    faults |= _F_EST
                v = est.update(y, p_a, p_b, steps)
                if self.velocity_from_truth and TRUTH in frames:
                    v = frames[TRUTH].signals["Velocity"]
                if est.resets != self._est_resets_seen:
                    self._est_resets_seen = c.estimator_resets = est.resets
                    faults |= _F_EST
                    self._resume = max(self._resume, self.resume_cycles)
                self._coast_steps = 0
            elif est.valid:
                self._coast_steps += 1
                y, v = est.extrapolate(self._coast_steps)
                c.coasting_cycles += 1
            else:
                healthy = False
        if healthy and not math.isnan(y):
            xt, ood = self.builder.build(y, v, p_a, r)
            e = xt[0]
            try:
                if self._in_failsafe and self._resume == self.resume_cycles:
                    self.controller.reset()
                d = self.controller.decide(xt)
                u, mode, f = resolve(d, ood, self.ood_action, self.infeasible_action, self.hold)
            except Exception as exc:  # a controller bug must not stop the valve commands
                c.controller_errors += 1
                if c.controller_errors == 1 or c.controller_errors % 1000 == 0:
                    log.error("controller %s failed (%d so far): %r; failsafe valve", self.controller.name,
                              c.controller_errors, exc)
                d = Decision(self.failsafe_valve, -1, 0, False, False)
                u, mode, f = self.failsafe_valve, Mode.FAILSAFE, 0
                self._resume = max(self._resume, 1)
            self.last_decision = d
            faults |= f
            leaf, depth, clamped, feasible = d.leaf, d.depth, int(d.clamped), int(d.feasible)
            if self._resume > 0:
                self._resume -= 1
                u = self.failsafe_valve
                mode = Mode.FAILSAFE if self.ever_ran else Mode.INIT
            else:
                self._in_failsafe = False
                self.ever_ran = True
        else:
            u = self.failsafe_valve
            mode = Mode.FAILSAFE if self.ever_ran else Mode.INIT
            if not self._in_failsafe:
                log.warning("failsafe: valves %s (faults 0x%04X)", self.failsafe_valve, faults)
            self._in_failsafe = True
            self._resume = self.resume_cycles
            self.estimator.invalidate()
            self._coast_steps = 0
        compute = perf() - t_start

        # --- send: the valve command first
        valve_msg = self._valve_message(int(u))
        sent = self._send(valve_msg, critical=True)
        latency = (sent - self._pos_stamp) if (triggered and sent is not None) else _NAN
        miss = 0
        if triggered and self.deadline_check and (sent is None or latency > self.reaction_deadline):
            miss = 1
            c.deadline_misses += 1
            faults |= _F_MISS
        mode = int(mode)
        if mode == Mode.FAILSAFE:
            c.failsafe_cycles += 1
        if sent is not None:
            valve_msg.timestamp = sent
            self._log_tx(valve_msg)
        self._send_status(mode, faults, leaf, compute)
        self.mode, self.faults, self.last_u = mode, faults, int(u)

        # --- after the sends: logs and statistics
        if self.bus_log is not None and self._rx_buffer:
            for m in self._rx_buffer:
                self.bus_log.on_message_received(m)
            self._rx_buffer.clear()
        period = (now - self._last_cycle_t) if self._last_cycle_t is not None else _NAN
        self._last_cycle_t = now
        c.cycles += 1
        if triggered:
            c.triggered_cycles += 1
            self.latency_ms.add(1e3 * latency)
        else:
            c.watchdog_cycles += 1
        self.compute_us.add(1e6 * compute)
        if period == period:
            self.jitter_ms.add(1e3 * abs(period - self.ts))
        row = [c.cycles - 1, now - self._t0, wall, 1 if triggered else 0,
               y, e, v, p_a, p_b, r, leaf, depth, int(u), clamped, feasible, mode, faults,
               1e6 * compute, 1e3 * latency, 1e3 * period if period == period else _NAN, miss,
               lost, _NAN, -1]
        if triggered and self._truth_slot is None and TRUTH in store.frames:
            self._pending_row = row   # this sample's PlantTruth frame has not arrived yet
        else:
            if triggered and self._truth_slot is not None:
                self._fill_truth(row, self._truth_slot)
                self._truth_slot = None
            self._write_row(row)
        return row

    # ------------------------------------------------------------------ drivers
    def start(self, now: Optional[float] = None) -> None:
        """Apply the real-time settings and arm the deadline watchdog (idempotent)."""
        if self.started:
            return
        self.started = True
        now = self.clock() if now is None else now
        self._deadline = now + self.ts + self.grace
        log.info("control loop started: %s, Ts = %.1f ms, failsafe %d", self.controller.describe(),
                 1e3 * self.ts, self.failsafe_valve)

    def service(self, now: float, wait: float = 0.0) -> Optional[list]:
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
            end = time.perf_counter() + wait
            while not (self._pos_new and self._pres_since_pos):
                remaining = end - time.perf_counter()
                if remaining <= 0.0:
                    break
                msg = self._recv(remaining)
                if msg is not None:
                    triggered |= self._handle(msg, now)
            triggered |= self.drain(now)
        if triggered:
            row = self.cycle(now, True)
            self._deadline = self._pos_rx + self.ts + self.grace
            return row
        if now >= self._deadline - 1e-12:
            row = self.cycle(now, False)
            self._deadline += self.ts
            if self._deadline <= now:
                self._deadline = now + self.ts
            return row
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

    def run(self, duration: Optional[float] = None, max_cycles: Optional[int] = None,
            handle_signals: bool = True) -> LoopCounters:
        """Run in real time until ``duration`` [s], ``max_cycles``, :meth:`stop`,
        Ctrl-C or SIGTERM; always ends through :meth:`close`."""
        clock = self.clock
        previous: dict = {}
        if handle_signals and threading.current_thread() is threading.main_thread():
            hits: list[int] = []

            def handler(signum, frame):  # noqa: ARG001
                hits.append(signum)
                self._stop.set()
                if len(hits) > 1:
                    raise KeyboardInterrupt

            for sig in (signal.SIGINT, signal.SIGTERM):
                try:
                    previous[sig] = signal.signal(sig, handler)
                except (ValueError, OSError):  # pragma: no cover
                    pass
        try:
            self.rt_report = apply_rt(self.config.rt)
            with self.gc:
                t_start = clock()
                self.start(t_start)
                end = math.inf if duration is None else t_start + duration
                while not self._stop.is_set():
                    now = clock()
                    if now >= end or (max_cycles is not None and self.counters.cycles >= max_cycles):
                        break
                    timeout = min(self._deadline, end) - now
                    msg = self._recv(timeout) if timeout > 0 else None
                    if self._stop.is_set():
                        break
                    now = clock()
                    if msg is not None:
                        if not self._handle(msg, now):
                            continue
                        self.drain(now)
                        now = self._sync_pressure(now)
                        self.cycle(now, True)
                        self._deadline = self._pos_rx + self.ts + self.grace
                        self.gc.idle()
                    elif now >= self._deadline:
                        self.drain(now)
                        if self._pos_new:  # arrived right at the deadline
                            now = self._sync_pressure(now)
                            self.cycle(now, True)
                            self._deadline = self._pos_rx + self.ts + self.grace
                        else:
                            self.cycle(now, False)
                            self._deadline += self.ts
                            if self._deadline <= now:
                                self._deadline = now + self.ts
                        self.gc.idle()
        except KeyboardInterrupt:
            log.info("interrupted")
        finally:
            self.close()
            for sig, old in previous.items():
                try:
                    signal.signal(sig, old)
                except (ValueError, OSError):  # pragma: no cover
                    pass
        return self.counters

    # ------------------------------------------------------------------ shutdown
    def close(self) -> None:
        """Failsafe valve, final status (STOPPED), flush and close the logs (idempotent)."""
        if self.closed:
            return
        self.closed = True
        try:
            try:
                msg = self._valve_message(int(self.failsafe_valve))
                sent = self._send(msg, critical=True)
                if sent is not None:
                    msg.timestamp = sent
                    self._log_tx(msg)
                self._send_status(int(Mode.STOPPED), self.faults, -1, 0.0, final=True)
            except Exception as exc:  # never let shutdown fail before the logs are closed
                log.error("final failsafe/status not sent: %s", exc)
            self.mode = int(Mode.STOPPED)
        finally:
            try:
                if self._pending_row is not None:
                    self._write_row(self._pending_row)
                    self._pending_row = None
                if self.bus_log is not None:
                    for m in self._rx_buffer:
                        self.bus_log.on_message_received(m)
                    self._rx_buffer.clear()
            finally:
                try:
                    if self.cycle_log is not None:
                        self.cycle_log.close()
                finally:
                    if self.bus_log is not None:
                        self.bus_log.stop()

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
            "rt": self.rt_report.as_dict() if self.rt_report is not None else None,
        }
