"""Supervision and cap of the position reference (``[reference]`` of the runtime config).

``ClutchReference`` has a timeout (``[watchdog]``) and E2E (the codec) like the sensor frames;
this module adds what the sensors have beyond that, and a cap:

``range`` (plausibility)
    r outside the stroke ``[y_stop_min - stroke_margin, y_stop_max + stroke_margin]`` of
    ``[plant]`` (default 0..30 mm), or NaN, is not a position the clutch can have.
``rate`` (plausibility)
    A reference may *step*: the suite's ``steps`` profile jumps up to 14 mm in one sample, and
    a TCU switching gears does the same. So the rate check does not reject fast changes; it
    rejects fast changes that come too often. A change faster than ``max_rate`` (default
    0.5 m/s, twice the piston's fastest speed: a ramp the piston could follow is never a step) is a
    step; a step less than ``min_step_interval`` (default 0.05 s, 5 cycles; the suite's
    profiles step at most every 0.25 s, and the piston needs 0.1-0.2 s to follow one) after the
    previous step is implausible, and the reference stays implausible until it has been free of
    steps for ``min_step_interval`` (a reference alternating between two streams, e.g. a second
    sender on the bus, never becomes plausible). ``min_step_interval = 0`` turns it off.

An implausible reference is treated as the sensors' implausible values are: the failsafe valve
in that cycle, control resumes after ``[failsafe] resume_cycles`` plausible cycles.

``cap``
    A plausible reference is limited to ``[r_lo, r_hi]``: the controller's domain (r component,
    the tree's box; none for exact, minlp and relay) intersected with ``[y_min, y_max -
    y_max_margin]`` of ``[problem]``. Without it a reference above the tree's box was clamped
    only in the r coordinate while e = r - y kept asking for more: holding r = 28 mm the piston
    sat 1.5 s above y_max = 25 mm (max 28.7 mm). The margin (default 1 mm) is measured: holding
    24.0 mm the explicit controller peaks at 23.7-24.3 mm (noise seeds 0-4), 24.5 mm gives 0.4-0.7 s
    above y_max. The previewed r_N (a problem with preview) is capped the same way.

A capped or implausible reference sets the fault bit ``REFERENCE_IMPLAUSIBLE`` (bit 15 of
``ControllerStatus.FaultBits``) and is counted (:meth:`ReferenceSupervisor.summary`, the loop's
``counters.reference_capped_cycles`` / ``reference_implausible_cycles``).
"""
from __future__ import annotations

import collections
import logging
import math
from typing import Optional, Sequence

from dbc.codec import Fault

from .config import ProblemConfig, ReferenceSettings
from .errors import RuntimeConfigError

__all__ = ["ReferenceSupervisor", "REFERENCE_CHECKS", "cap_range"]

log = logging.getLogger(__name__)

#: Names of the outcomes counted (keys of :attr:`ReferenceSupervisor.counts`).
REFERENCE_CHECKS = ("range", "rate", "capped", "capped_preview")
_F_REF = int(Fault.REFERENCE_IMPLAUSIBLE)


def cap_range(settings: ReferenceSettings, problem: ProblemConfig,
              domain: Optional[tuple[Sequence[float], Sequence[float]]]) -> tuple[float, float]:
    """``(r_lo, r_hi)`` [m]: ``[y_min, y_max - y_max_margin]`` within the domain's r range (index 3).

    :raises RuntimeConfigError: the margin leaves no range
    """
    lo, hi = problem.y_min, problem.y_max - settings.y_max_margin
    if domain is not None:
        lo, hi = max(lo, float(domain[0][3])), min(hi, float(domain[1][3]))
    if not lo <= hi:
        raise RuntimeConfigError(f"[reference] y_max_margin = {settings.y_max_margin!r} leaves no reference range "
                         f"([{lo!r}, {hi!r}])")
    return lo, hi


class ReferenceSupervisor:
    """The range and rate checks and the cap of the module docstring.

    :param settings: ``[reference]``.
    :param problem: the problem config (``[plant] y_stop_min/max``, ``[problem] y_min/y_max``, Ts).
    :param domain: the controller's domain (None: no domain, only the constraints cap r).
    """

    def __init__(self, settings: ReferenceSettings, problem: ProblemConfig,
                 domain: Optional[tuple[Sequence[float], Sequence[float]]]) -> None:
        self.settings = s = settings
        self.ts = float(problem.Ts)
        stop_lo, stop_hi = problem.plant_constant("y_stop_min"), problem.plant_constant("y_stop_max")
        #: plausible reference range [m]
        self.plausible = (stop_lo - s.stroke_margin, stop_hi + s.stroke_margin)
        #: the cap [m] (None: no cap)
        self.cap: Optional[tuple[float, float]] = cap_range(s, problem, domain) if s.cap else None
        self.counts: collections.Counter[str] = collections.Counter({k: 0 for k in REFERENCE_CHECKS})
        #: the outcome of the latest :meth:`check` (None: plausible and not capped)
        self.last: Optional[str] = None
        self._r_ref: Optional[float] = None
        self._t_ref = 0.0
        self._t_step = -math.inf
        self._bad = False

    def check(self, r: float, now: float) -> tuple[float, int, bool]:
        """``(r used, fault bits, plausible)`` for the reference ``r`` [m] of the cycle at ``now`` [s]."""
        fail = self._implausible(r, now) if self.settings.enabled else None
        if fail is not None:
            self._count(fail, r)
            return r, _F_REF, False
        capped = self.limit(r)
        if capped != r:
            self._count("capped", r)
            return capped, _F_REF, True
        self.last = None
        return r, 0, True

    def limit(self, r: float) -> float:
        """``r`` [m] clamped into the cap (unchanged without one)."""
        if self.cap is None:
            return r
        lo, hi = self.cap
        return lo if r < lo else hi if r > hi else r

    def preview(self, r_n: float) -> tuple[float, int]:
        """``(r_N used, fault bits)``: the previewed reference capped as r."""
        capped = self.limit(r_n)
        if capped != r_n:
            self._count("capped_preview", r_n)
            return capped, _F_REF
        return r_n, 0

    def _implausible(self, r: float, now: float) -> Optional[str]:
        lo, hi = self.plausible
        if not lo <= r <= hi:            # also NaN
            return "range"
        if self.settings.min_step_interval <= 0.0:
            return None
        r_ref, t_ref = self._r_ref, self._t_ref
        self._r_ref, self._t_ref = r, now
        if r_ref is None:
            return None
        recent = now - self._t_step < self.settings.min_step_interval - 1e-9
        if abs(r - r_ref) > self.settings.max_rate * max(now - t_ref, self.ts):   # a step
            self._t_step = now
            self._bad = self._bad or recent
        elif not recent:
            self._bad = False
        return "rate" if self._bad else None

    def _count(self, name: str, r: float) -> None:
        self.last = name
        n = self.counts[name] = self.counts[name] + 1
        if n == 1 or n % 1000 == 0:
            what = "capped" if name.startswith("capped") else f"implausible ({name} check): failsafe"
            log.warning("reference %.3f mm %s (%d so far)", 1e3 * r, what, n)

    def summary(self) -> dict:
        """Counts per outcome and the cap [m] (JSON-able)."""
        return {**{k: int(v) for k, v in self.counts.items()},
                "cap_m": None if self.cap is None else list(self.cap)}
