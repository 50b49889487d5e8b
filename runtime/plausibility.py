"""Physical plausibility of the sensor data (``[plausibility]`` of the runtime config).

The E2E check of the codec says a frame is intact and in sequence; it cannot
say that its *value* is one a clutch piston can have. Four checks run in the
"read inputs" step of every cycle on the measurements of that cycle; the
thresholds are documented in ``configs/runtime.toml`` and default to values
derived from the plant's range (``[plant]`` of the problem file):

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

Each failed check is counted (:attr:`PlausibilityCheck.counts`, per check)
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
from typing import Optional

from dbc.codec import Fault

from .config import PlausibilitySettings, ProblemConfig
from .contract import Valve

__all__ = ["PlausibilityCheck", "CHECKS"]

log = logging.getLogger(__name__)

#: The names of the checks (keys of :attr:`PlausibilityCheck.counts`).
CHECKS = ("stroke", "rate", "pressure", "stuck")
#: The fault bit of a failed check (either stream).
_F_IMPLAUSIBLE = int(Fault.SENSOR_IMPLAUSIBLE)
_MOVING = frozenset((int(Valve.FILL), int(Valve.VENT)))


class PlausibilityCheck:
    """The four checks of the module docstring on one measurement stream.

    :param settings: ``[plausibility]``.
    :param problem: the problem config (``[plant] y_stop_min``, ``y_stop_max``, ``P_S`` and ``Ts``).
    """

    def __init__(self, settings: PlausibilitySettings, problem: ProblemConfig) -> None:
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
                return "rate"
            # two samples agree with each other, not with the reference: the reference was the outlier
        self._y_ref, self._t_ref, self._steps = y, now, 0
        self._cand, self._cand_steps = None, 0
        return "stuck" if self._stuck else None

    def _reachable(self, y: float, y0: float, t0: float, steps: int, now: float) -> bool:
        """Whether y is within ``max_velocity`` of y0, ``steps`` samples (or now - t0 s) after it."""
        dt = max(steps * self.ts, now - t0)
        return steps <= 0 or abs(y - y0) <= self.v_max * dt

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
