"""Physical plausibility of the sensor data (``[plausibility]`` of the runtime config).

The E2E check of the codec says a frame is intact and in sequence; it cannot
say that its *value* is one a clutch piston can have. Four checks run in the
"read inputs" step of every cycle on the measurements of that cycle; the
thresholds are documented in ``configs/runtime.toml`` and default to values
derived from the plant's range (``[plant]`` of the problem file), and a fifth, ``model``, cross-checks
the position against the pressures:

``stroke``
    the position outside the stroke ``[y_stop_min - stroke_margin,
    y_stop_max + stroke_margin]`` (default margin 1 mm: -1..31 mm for the
    0..30 mm stroke; the DBC range -10..50 mm is wider).
``rate``
    ``|y - y_ref| / dt > max_velocity`` (default 0.5 m/s, twice the fastest
    piston speed of the plant: full-supply FILL from the released stop reaches
    0.23 m/s, closed-loop runs 0.20 m/s), with ``y_ref`` the last in-stroke
    position sample that passed this check and ``dt`` the time since it (at
    least the number of sample steps the AliveCounter says times Ts). A sample
    that is reachable from the last rejected one is accepted too and becomes the
    reference (the reference was the outlier, e.g. a spike in the very first
    sample, or the piston really moved while frames were lost): one spike costs
    one rejection wherever it falls.
``pressure``
    p_A or p_B outside ``[p_min, P_S + p_margin]`` (default 0.5 bar .. 10 bar
    absolute: below half the ambient pressure or above the supply plus 0.5 bar
    is not a pneumatic chamber).
``stuck``
    the position unchanged *to the last bit* for ``stuck_cycles`` (default 2)
    consecutive samples while FILL or VENT was the command in flight for each of
    them and y is farther than ``stop_band`` (0.5 mm) from an end stop: with the
    valves open the piston moves and a live sensor's reading changes, so a frozen
    sensor reaches the failsafe valve 2 cycles after it froze. Measured with the
    default: 0 false alarms in 60 closed-loop runs (clutch-typical, steps, random 1
    and 2; explicit, exact, relay; noise seeds 0-4; costs bit-identical to runs with
    5). A sensor without noise at a piston held by static friction (1-2 cycles of
    pressure build-up) may need 3-5; a false alarm costs the failsafe valve for
    ``[failsafe] resume_cycles``. The
    fault is latched until the position changes.

``model`` (the cross-check of position against pressure through the design model)
    Two residuals of the design model (the model the runtime already has: the pressure-model
    Kalman filter of :mod:`runtime.estimator` and the delay compensation's predictor of
    :mod:`runtime.predictor`), each tested by a CUSUM ``S_k = max(0, S_{k-1} + (|r_k| - allowance) Ts)``,
    a fault when ``S_k`` exceeds its threshold:

    *force*: the filter explains the measured position by the force balance with the *measured*
    pressures, the load curve at the *measured* position and Karnopp friction; what it cannot
    explain goes into its disturbance acceleration d, ``r = M d`` [N]. A sensor frozen (or toggling
    its lowest bit) while the pressures move the piston, or drifting where the load curve is steep
    (below ~10 mm: 0.7 N per um at 2 mm), makes it grow towards the force beyond the friction band.
    Defaults ``model_allowance`` 400 N = 2 F_C, ``model_threshold`` 1 N s.

    *pressure* (``model_pressure``, off by default): the measured p_A against the design model's
    one-sample prediction from the
    previous sample (y, estimated v, p_A; the command in flight for the valve delay, then the one
    sent): the chamber's volume changes with the *true* piston speed, so a sensor that says the
    piston rests while it moves (frozen in the flat part of the load curve, 10-22 mm, where the
    force residual cannot see it) leaves 3-8 kPa per sample unexplained: with it a 1-bit toggle is
    caught 0.20 s after its onset (mean) at 4.7 mm position error instead of 0.28 s at up to 18 mm.
    It is off by default because it fails every source of pressures that do not follow the valves
    (the scripted sensor nodes of the tests, replayed logs), on for the plant and the HIL bench. Defaults
    ``model_pressure_allowance`` 6 kPa, ``model_pressure_threshold`` 30 Pa s (9 kPa in one sample).

    Measured without faults (suite clutch-typical, steps, random:1-12 and held-out random:25-36,
    noise seeds 0-4, explicit and relay; 280 runs, 0.1 million cycles): force residual at most 327 N,
    pressure residual at most 4.9 kPa, both CUSUMs stayed 0: no false alarm (``bench/plausibility.py``).
    A measurement farther than 2 mm from the filter's prediction (its ``reset_innovation``) re-initialises
    the filter and zeroes d: one such jump is the estimator's own reset, a second within ``model_latch``
    is a model fault, and so is one within ``model_latch`` of a ``rate`` rejection (the sensor jumped
    farther than a piston can move and stayed there: the silenced-sensor takeover of issue 22, a
    plausible value sent in place of the sensor's, fails safe in its first cycle and stays so). A fault is latched for ``model_latch`` (0.5 s; then the filter restarts). The check
    needs ``[estimator] model = "pressure"`` (off with ``kinematic``); the pressure residual needs a
    ``[predictor]`` and a controller with delay compensation (off with ``name = "none"`` and for the
    relay, which never loads the predictor). Limits: a frozen sensor at a resting piston reads right
    until it moves; a slow drift is observable only through the load curve's slope, so it shows once the
    piston comes below ~10 mm (1 mm/s drift: detected after 0.4-2.1 s, 0.4-2.1 mm off).

The first four run in the "read inputs" step, ``model`` right after the estimator's update in
"build the state" (same cycle). Each failed check is counted (:attr:`PlausibilityCheck.counts`, per check)
and gives the fault bit ``SENSOR_IMPLAUSIBLE`` (bit 10 of
``ControllerStatus.FaultBits``; an implausible value is not a timeout, so the
``POSITION_TIMEOUT`` / ``PRESSURE_TIMEOUT`` bits stay clear); the value is
treated as if the frame had not come: the loop sends the failsafe valve in
that same cycle and control resumes after ``[failsafe] resume_cycles``
plausible cycles. Which sensor failed is in :attr:`PlausibilityCheck.last_position`
/ :attr:`PlausibilityCheck.last_pressure` and the log warning.
"""
from __future__ import annotations

import collections
import logging
import math
from typing import TYPE_CHECKING, Optional

from dbc.codec import Fault

from .config import PlausibilitySettings, ProblemConfig
from .contract import Valve

if TYPE_CHECKING:
    from .predictor import DelayCompensation

__all__ = ["PlausibilityCheck", "CHECKS"]

log = logging.getLogger(__name__)

#: The names of the checks (keys of :attr:`PlausibilityCheck.counts`).
CHECKS = ("stroke", "rate", "pressure", "stuck", "model")
#: The fault bit of a failed check (either stream).
_F_IMPLAUSIBLE = int(Fault.SENSOR_IMPLAUSIBLE)
_MOVING = frozenset((int(Valve.FILL), int(Valve.VENT)))


class PlausibilityCheck:
    """The five checks of the module docstring on the measurement streams (``model`` after the
    estimator's update: :meth:`model`).

    :param settings: ``[plausibility]``.
    :param problem: the problem config (``[plant] y_stop_min``, ``y_stop_max``, ``P_S``, ``M`` and ``Ts``).
    :param pressure_model: the loop's estimator is the pressure model (the model cross-check needs it).
    :param predictor: the design model's one-sample prediction of p_A (a
        :class:`runtime.predictor.DelayCompensation`: its predictor and valve delay); None: no
        pressure residual.
    """

    def __init__(self, settings: PlausibilitySettings, problem: ProblemConfig, pressure_model: bool = True,
                 predictor: Optional["DelayCompensation"] = None) -> None:
        self.settings = s = settings
        self.enabled = bool(s.enabled)
        self.ts = float(problem.Ts)
        stop_lo, stop_hi = problem.plant_constant("y_stop_min"), problem.plant_constant("y_stop_max")
        self.stops = (stop_lo, stop_hi)
        #: accepted position range [m]
        self.y_range = (stop_lo - s.stroke_margin, stop_hi + s.stroke_margin)
        #: accepted pressure range [Pa abs]
        self.p_range = (s.p_min, problem.plant_constant("P_S") + s.p_margin)
        self.v_max = s.max_velocity
        self.stuck_cycles = s.stuck_cycles
        self.stop_band = s.stop_band
        #: failed checks since start, per check name
        self.counts: collections.Counter[str] = collections.Counter({name: 0 for name in CHECKS})
        #: the check that failed in the latest call of each stream (None: plausible)
        self.last_position: Optional[str] = None
        self.last_pressure: Optional[str] = None
        self._y_ref: Optional[float] = None
        self._t_ref = 0.0
        self._steps = 0
        #: the last sample the rate check rejected, its time and the sample steps since it
        self._cand: Optional[tuple[float, float]] = None
        self._cand_steps = 0
        self._y_last: Optional[float] = None
        self._same = 0
        self._stuck = False
        self.mass = problem.plant_constant("M")
        #: the model cross-check is on (it also needs the pressure model: :meth:`model`)
        self.model_check = self.enabled and bool(s.model_check) and pressure_model
        #: CUSUM of the residual force [N s], and the loop time until which a model fault is latched
        self.cusum = 0.0
        self.residual_peak = 0.0
        self.cusum_peak = 0.0
        self._predictor = predictor if self.model_check and s.model_pressure else None
        #: CUSUM of the pressure residual [Pa s], its peak, the largest |residual| [Pa]
        self.cusum_p = 0.0
        self.cusum_p_peak = 0.0
        self.pressure_peak = 0.0
        #: (y, v, p_A, command in flight, loop time) of the previous checked sample
        self._prev: Optional[tuple[float, float, float, int, float]] = None
        self._latched_until = -math.inf
        self._last_jump = -math.inf
        #: loop time of the latest ``rate`` rejection of a position sample
        self._last_rate = -math.inf

    def position(self, y: float, now: float, steps: int, u_in_flight: int) -> Optional[str]:
        """Check one new position sample [m] at loop time ``now`` [s], ``steps`` sample periods
        after the previous one, with ``u_in_flight`` the valve command acting until it;
        returns the name of the failed check or None."""
        if not self.enabled:
            return None
        fail = self._position(y, now, max(int(steps), 1), u_in_flight)
        self.last_position = fail
        if fail is not None:
            self._count(fail, f"position {1e3 * y:.3f} mm")
        return fail

    def _position(self, y: float, now: float, steps: int, u: int) -> Optional[str]:
        lo, hi = self.y_range
        if not (lo <= y <= hi):          # also NaN
            self._steps += steps
            self._cand_steps += steps
            self._y_last, self._same = None, 0
            return "stroke"
        # stuck: unchanged to the last bit while the valves say the piston must move
        if y == self._y_last:
            if u in _MOVING and self.stops[0] + self.stop_band < y < self.stops[1] - self.stop_band:
                self._same += 1
            else:
                self._same = 0
            if self._same >= self.stuck_cycles:
                self._stuck = True
        else:
            self._same, self._stuck = 0, False
        self._y_last = y
        # rate against the last in-stroke sample that passed it (a spike is not the reference)
        y_ref, self._steps = self._y_ref, self._steps + steps
        if y_ref is not None and not self._reachable(y, y_ref, self._t_ref, self._steps, now):
            cand, self._cand_steps = self._cand, self._cand_steps + steps
            if cand is None or not self._reachable(y, cand[0], cand[1], self._cand_steps, now):
                self._cand, self._cand_steps = (y, now), 0
                self._last_rate = now
                return "rate"
            # two samples agree with each other, not with the reference: the reference was the outlier
        self._y_ref, self._t_ref, self._steps = y, now, 0
        self._cand, self._cand_steps = None, 0
        return "stuck" if self._stuck else None

    def _reachable(self, y: float, y0: float, t0: float, steps: int, now: float) -> bool:
        """Whether y is within ``max_velocity`` of y0, ``steps`` samples (or now - t0 s) after it."""
        dt = max(steps * self.ts, now - t0)
        return steps <= 0 or abs(y - y0) <= self.v_max * dt

    def model(self, disturbance: float, now: float, jump: bool = False, y: float = math.nan, v: float = math.nan,
              p_a: float = math.nan, steps: int = 1, u_in_flight: int = 0) -> Optional[str]:
        """The model cross-check after the estimator's update at loop time ``now`` [s], with its
        disturbance acceleration ``disturbance`` [m/s^2] (pressure model); ``jump``: that update
        re-initialised the filter (the measurement was farther from the model's one-step prediction
        than its ``reset_innovation``, 2 mm): the second within ``model_latch`` is a fault. ``y``, ``v``,
        ``p_a``: the sample [m, m/s, Pa] (v the estimate), ``steps`` sample periods after the previous
        one, ``u_in_flight`` the command acting now: the pressure residual. ``"model"`` or None."""
        if not self.model_check:
            return None
        if now < self._latched_until:
            fail: Optional[str] = "model"
        elif jump and min(now - self._last_jump, now - self._last_rate) < self.settings.model_latch:
            self._latched_until = now + self.settings.model_latch
            self._last_jump = now
            self.cusum = 0.0
            fail = "model"
        else:
            if jump:
                self._last_jump = now
            force = self.mass * abs(disturbance)
            if force > self.residual_peak:
                self.residual_peak = force
            s = self.cusum + (force - self.settings.model_allowance) * self.ts
            self.cusum = s if s > 0.0 else 0.0
            if self.cusum > self.cusum_peak:
                self.cusum_peak = self.cusum
            dp = abs(self._pressure_residual(y, v, p_a, steps, u_in_flight, now))
            if dp > self.pressure_peak:
                self.pressure_peak = dp
            s = self.cusum_p + (dp - self.settings.model_pressure_allowance) * self.ts
            self.cusum_p = s if s > 0.0 else 0.0
            if self.cusum_p > self.cusum_p_peak:
                self.cusum_p_peak = self.cusum_p
            fail = None
            if self.cusum > self.settings.model_threshold or self.cusum_p > self.settings.model_pressure_threshold:
                self.cusum_p = 0.0
                self._latched_until = now + self.settings.model_latch
                self.cusum = 0.0
                fail = "model"
        self.last_position = fail
        if fail is not None:
            self._count(fail, f"position against pressure (residual CUSUM over {self.settings.model_threshold:g} N s)")
        return fail

    def _pressure_residual(self, y: float, v: float, p_a: float, steps: int, u: int, now: float) -> float:
        """Measured p_A [Pa] minus the design model's prediction from the previous sample (its y, v,
        p_A; the command in flight then for the valve delay, ``u`` after it); 0.0 without one."""
        prev, self._prev = self._prev, (y, v, p_a, u, now)
        comp = self._predictor
        if comp is None or prev is None or steps != 1 or abs(now - prev[4] - self.ts) > 0.5 * self.ts:
            return 0.0
        y0, v0, p0, u0, _ = prev
        predict, delay = comp.predictor.predict, comp.delay
        y1, v1, p1 = predict(y0, v0, p0, u0, delay)
        p2 = predict(y1, v1, p1, u, self.ts - delay)[2]
        return p_a - p2 if math.isfinite(p2) else 0.0

    def pressure(self, p_a: float, p_b: float) -> Optional[str]:
        """Check the chamber pressures [Pa abs] of this cycle; the failed check's name or None."""
        if not self.enabled:
            return None
        lo, hi = self.p_range
        fail = None if (lo <= p_a <= hi and lo <= p_b <= hi) else "pressure"
        self.last_pressure = fail
        if fail is not None:
            self._count(fail, f"pressures {p_a:.0f} / {p_b:.0f} Pa")
        return fail

    def check(self, y: Optional[float], now: float, steps: int, u_in_flight: int,
              p_a: float, p_b: float) -> int:
        """Both streams of one cycle (``y`` None: no new position sample); the fault bits
        (``SENSOR_IMPLAUSIBLE`` if any check failed, else 0)."""
        bits = 0
        if y is not None and self.position(y, now, steps, u_in_flight) is not None:
            bits = _F_IMPLAUSIBLE
        if self.pressure(p_a, p_b) is not None:
            bits = _F_IMPLAUSIBLE
        return bits

    def forget_position(self) -> None:
        """The position stream was interrupted (the loop calls it on a sequence error): drop the stuck history
        (the rate reference is kept, its ``dt`` grows with the time since it)."""
        self._y_last, self._same = None, 0

    def _count(self, name: str, what: str) -> None:
        n = self.counts[name] = self.counts[name] + 1
        if n == 1 or n % 1000 == 0:
            log.warning("implausible %s (%s check, %d so far): failsafe", what, name, n)

    def summary(self) -> dict[str, int]:
        """Failed checks per name (JSON-able)."""
        return dict(self.counts)

    def residual_summary(self) -> dict[str, float]:
        """The model cross-check: the largest residual force [N] and CUSUM [N s] seen, the CUSUM now."""
        return {"residual_peak_N": float(self.residual_peak), "cusum_peak_Ns": float(self.cusum_peak),
                "cusum_Ns": float(self.cusum), "pressure_residual": self._predictor is not None,
                "pressure_residual_peak_Pa": float(self.pressure_peak),
                "pressure_cusum_peak_Pas": float(self.cusum_p_peak)}
