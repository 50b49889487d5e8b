"""Relay baseline: what an engineer writes without an MPC.

A three-level hysteresis relay (FILL / HOLD / VENT) on the velocity-lead error
``e_lead = e - t_lead * v`` of x~ = [e, v, p_A, r], the comparison baseline; it runs
through the same runtime loop, CAN contract and plant as the explicit controller.
From HOLD it fills when ``e_lead > band_on(r)`` and vents when ``e_lead < -band_on(r)``,
``band_on(r) = max(band_abs, band_rel * r)``, and returns to HOLD inside
``band_off = hysteresis * band_on``. FILL becomes HOLD at p_A >= ``p_fill_max``, VENT
becomes HOLD at p_A <= ``p_vent_min``, and a stroke guard vents once
``y + stroke_lead * v`` reaches the problem's ``y_max``.

Parameters (:class:`RelaySettings`, ``[controller.relay]``; defaults :data:`DEFAULTS`):
``band_abs`` [m], ``band_rel`` [-], ``hysteresis`` [-], ``t_lead`` [s], ``p_fill_max``
and ``p_vent_min`` [Pa abs], ``stroke_lead`` [s] (0: no guard). The relay gets the
measured state (no domain, no valve-delay prediction) and is stateful
(:meth:`RelayController.reset`). How the defaults were tuned: ``docs/relay.md``.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping, Sequence

import numpy as np

from .contract import Valve
from .controllers import Controller, ControllerContext, Decision
from .errors import RuntimeConfigError


def _optional_number(name: str, value: Any) -> float | None:
    """None, or a finite real number as float (``RuntimeConfigError`` naming ``name`` otherwise)."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise RuntimeConfigError(f"relay: {name} must be a finite number [m] or None, got {value!r}")
    return float(value)


#: Valve states (``ValveCommand.ValveState`` of the DBC), as plain ints for the decision.
VENT, HOLD, FILL = int(Valve.VENT), int(Valve.HOLD), int(Valve.FILL)


@dataclass(frozen=True)
class RelaySettings:
    """Relay parameters (SI). Built from the ``[controller.relay]`` config table."""

    band_abs: float = 6.0e-4  #: minimum half-width of the deadband [m]
    band_rel: float = 0.06  #: deadband as a fraction of the reference [-]
    hysteresis: float = 0.6  #: band_off / band_on, in [0, 1) [-]
    t_lead: float = 0.010  #: velocity lead time [s]
    p_fill_max: float = 8.5e5  #: no FILL at or above this chamber-A pressure [Pa abs]
    p_vent_min: float = 1.1e5  #: no VENT at or below this chamber-A pressure [Pa abs]
    stroke_lead: float = 0.03  #: VENT once y + stroke_lead * v reaches y_max [s] (0: no guard)
    #: with a previewed reference r_N (x~ of 5 entries): track r moved this far along the
    #: preview, r + dr min(1, preview_lead / H), H = L Ts [s] (0: the preview is ignored)
    preview_lead: float = 0.02   # the best of 0-0.04 s over 14 profiles at H = 40 ms (docs/preview.md)
    #: with a trajectory preview (x~ of 4 + N entries): 0 tracks the trajectory itself at
    #: ``preview_lead`` ahead, r(t + preview_lead); > 0 tracks the point ``preview_lead`` ahead on
    #: the line from r to r(t + preview_span), as with a linear preview of H = preview_span [s]
    preview_span: float = 0.04   # with lead 0.02 the best of 9 (lead, span) pairs over 14 profiles (docs/preview.md)

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise RuntimeConfigError(f"[controller.relay] {f.name}: must be a finite number, got {value!r}")
            object.__setattr__(self, f.name, float(value))
        if self.band_abs <= 0.0:
            raise RuntimeConfigError(f"[controller.relay] band_abs: must be > 0 m, got {self.band_abs!r}")
        if self.band_rel < 0.0:
            raise RuntimeConfigError(f"[controller.relay] band_rel: must be >= 0, got {self.band_rel!r}")
        if not 0.0 <= self.hysteresis < 1.0:
            raise RuntimeConfigError(f"[controller.relay] hysteresis: must be in [0, 1), got {self.hysteresis!r}")
        if self.t_lead < 0.0:
            raise RuntimeConfigError(f"[controller.relay] t_lead: must be >= 0 s, got {self.t_lead!r}")
        if self.stroke_lead < 0.0:
            raise RuntimeConfigError(f"[controller.relay] stroke_lead: must be >= 0 s, got {self.stroke_lead!r}")
        if self.preview_lead < 0.0:
            raise RuntimeConfigError(f"[controller.relay] preview_lead: must be >= 0 s, got {self.preview_lead!r}")
        if self.preview_span < 0.0:
            raise RuntimeConfigError(f"[controller.relay] preview_span: must be >= 0 s, got {self.preview_span!r}")
        if not self.p_vent_min < self.p_fill_max:
            raise RuntimeConfigError("[controller.relay] p_vent_min: must be below p_fill_max "
                              f"({self.p_vent_min!r} >= {self.p_fill_max!r})")

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any] | None) -> "RelaySettings":
        """From a config table.

        :raises RuntimeConfigError: for an unknown key or an invalid value (named).
        """
        values = dict(values or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise RuntimeConfigError(f"[controller.relay] unknown key(s): {', '.join(unknown)} "
                              f"(known: {', '.join(sorted(known))})")
        return cls(**values)

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


DEFAULTS = RelaySettings()


class RelayController(Controller):
    """Hysteresis relay with velocity lead and pressure-hold band (see the module doc).

    ``decide(xt)`` with ``xt = [e, v, p_A, r]`` returns a ``Decision`` with
    ``leaf = -1``, ``depth = 0``, ``clamped = False``, ``feasible = True``
    (the relay has no partition and no optimisation problem). With a previewed
    reference, ``xt = [e, v, p_A, r, dr]`` (dr = r_N - r, r_N = r(t + L Ts), ``[problem] preview``),
    the relay tracks the lead reference of :meth:`lead_reference` instead of r
    (``preview_horizon`` = N Ts needed); a 4-entry x~ is decided exactly as before.

    :raises RuntimeConfigError: for a bad ``y_max``, ``e_sat``, ``preview_horizon`` or setting.
    """

    name = "relay"
    #: the relay has its own lead compensation (``t_lead``) and was tuned on the measured state:
    #: the loop's valve-delay prediction is not applied to it (with it the relay degrades,
    #: issue 11: 8.4 -> 19.9 on clutch-typical). It has no domain either (base default None).
    predicts_delay = False

    def __init__(self, settings: RelaySettings | Mapping[str, Any] | None = None, *,
                 y_max: float | None = None, e_sat: float | None = None,
                 preview_horizon: float | None = None, **kwargs: Any) -> None:
        #: the upper output constraint the stroke guard keeps to [m] (None: no guard)
        self.y_max: float | None = _optional_number("y_max", y_max)
        #: the loop's saturation of e [m]: at e >= e_sat the position is unknown (None: never saturated)
        self.e_sat: float | None = _optional_number("e_sat", e_sat)
        #: N Ts: how far ahead a previewed r_N lies [s] (None: a 5-entry x~ is refused)
        self.preview_horizon: float | None = _optional_number("preview_horizon", preview_horizon)
        if self.preview_horizon is not None and self.preview_horizon <= 0.0:
            raise RuntimeConfigError(f"relay: preview_horizon must be > 0 s, got {preview_horizon!r}")
        if settings is None or isinstance(settings, Mapping):
            merged = dict(settings or {})
            merged.update(kwargs)
            settings = RelaySettings.from_mapping(merged)
        elif kwargs:
            settings = RelaySettings.from_mapping({**settings.as_dict(), **kwargs})
        self.settings: RelaySettings = settings
        self._state = HOLD

    @classmethod
    def from_config(cls, context: ControllerContext) -> "RelayController":
        """From ``[controller.relay]``, with the stroke guard at the problem's ``y_max`` (and ``e_sat``)
        and the problem's preview horizon N Ts."""
        problem = context.problem
        return cls(dict(context.options), y_max=None if problem is None else problem.y_max,
                   e_sat=None if problem is None else problem.e_sat,
                   preview_horizon=getattr(problem, "preview_horizon", None))

    def reset(self) -> None:
        """Forget the hysteresis state (next decision starts from HOLD)."""
        self._state = HOLD

    @property
    def state(self) -> int:
        """The last valve state decided (the hysteresis memory)."""
        return self._state

    def bands(self, r: float) -> tuple[float, float]:
        """(band_on, band_off) [m] at reference r."""
        s = self.settings
        on = max(s.band_abs, s.band_rel * abs(r))
        return on, s.hysteresis * on

    def lead_error(self, e: float, v: float) -> float:
        """e_lead = e - t_lead * v [m]."""
        return e - self.settings.t_lead * v

    def lead_reference(self, r: float, dr: float) -> float:
        """r_lead = r + dr min(1, preview_lead / H) [m] (dr = r_N - r, H the preview horizon L Ts):
        the previewed reference ``preview_lead`` ahead on the line from r to r_N (r itself for a
        non-finite dr).

        :raises ValueError: without ``preview_horizon``.
        """
        if self.preview_horizon is None:
            raise ValueError("relay: a previewed reference r_N needs preview_horizon (N Ts)")
        if not math.isfinite(dr):
            return r
        return r + dr * min(1.0, self.settings.preview_lead / self.preview_horizon)

    def trajectory_reference(self, r: float, dr: Sequence[float]) -> float:
        """r_lead from a trajectory preview dr_k = r(t + k Ts) - r, k = 1..N (Ts = H / N): the
        trajectory interpolated at ``preview_lead``, or with ``preview_span`` > 0 the point
        ``preview_lead`` ahead on the line from r to r(t + preview_span) (r for a non-finite dr).

        :raises ValueError: without ``preview_horizon``.
        """
        if self.preview_horizon is None:
            raise ValueError("relay: a previewed trajectory needs preview_horizon (N Ts)")
        path = [0.0] + [float(d) for d in dr]
        if not all(math.isfinite(d) for d in path):
            return r
        ts = self.preview_horizon / len(dr)

        def at(tau: float) -> float:
            k = min(tau / ts, float(len(dr)))
            i = min(int(k), len(dr) - 1)
            return path[i] + (path[i + 1] - path[i]) * (k - i)

        s = self.settings
        if s.preview_span > 0.0:
            return r + at(s.preview_span) * min(1.0, s.preview_lead / s.preview_span)
        return r + at(s.preview_lead)

    def switch(self, e_lead: float, p_a: float, r: float) -> int:
        """The relay law on (e_lead, p_A, r): updates and returns the valve state."""
        on, off = self.bands(r)
        prev = self._state
        if e_lead > on:
            u = FILL
        elif e_lead < -on:
            u = VENT
        elif prev == FILL and e_lead > off:
            u = FILL  # hysteresis: keep filling down to band_off
        elif prev == VENT and e_lead < -off:
            u = VENT
        else:
            u = HOLD
        s = self.settings
        if u == FILL and p_a >= s.p_fill_max:
            u = HOLD
        elif u == VENT and p_a <= s.p_vent_min:
            u = HOLD
        self._state = u
        return u

    def decide(self, xt: np.ndarray) -> Decision:
        """The relay law on x~ = [e, v, p_A, r] or, with preview, [e, v, p_A, r, dr] or
        [e, v, p_A, r, dr_1..dr_N] (HOLD, not feasible, for a non-finite state; a non-finite dr: the
        constant reference r).

        :raises ValueError: if ``xt`` has fewer than 4 entries, or more without ``preview_horizon``.
        """
        xt = np.asarray(xt, dtype=float)
        if xt.ndim != 1 or xt.shape[0] < 4:
            raise ValueError(f"xt: expected shape (4,) = [e, v, p_A, r], (5,) = [e, v, p_A, r, dr] or "
                             f"(4 + N,) = [e, v, p_A, r, dr_1..dr_N], got {xt.shape}")
        e, v, p_a, r = (float(c) for c in xt[:4])
        if not (math.isfinite(e) and math.isfinite(v) and math.isfinite(p_a) and math.isfinite(r)):
            # a non-finite state never selects a flow: close both valves
            self._state = HOLD
            return self._decision(HOLD, feasible=False)
        e_ref, r_ref = e, r
        if xt.shape[0] > 4:   # track the lead reference: e_ref = r_lead - y
            r_ref = (self.lead_reference(r, float(xt[4])) if xt.shape[0] == 5
                     else self.trajectory_reference(r, xt[4:]))
            e_ref = e + (r_ref - r)
        u = self.stroke_guard(self.switch(self.lead_error(e_ref, v), p_a, r_ref), e, v, p_a, r)
        return self._decision(u, feasible=True)

    def stroke_guard(self, u: int, e: float, v: float, p_a: float, r: float) -> int:
        """VENT instead of ``u`` once ``y + stroke_lead * v`` (y = r - e) reaches :attr:`y_max`
        (HOLD at ``p_vent_min``). Not at ``e >= e_sat``: the loop saturates e there, so y is only
        known to lie below r - e_sat. The VENT becomes the relay's state, so the hysteresis
        then vents on down to ``band_off`` like after any VENT."""
        s = self.settings
        if self.y_max is None or s.stroke_lead == 0.0 or (self.e_sat is not None and e >= self.e_sat):
            return u
        if (r - e) + s.stroke_lead * v < self.y_max:
            return u
        u = VENT if p_a > s.p_vent_min else HOLD
        self._state = u
        return u

    @staticmethod
    def _decision(u: int, feasible: bool) -> Decision:
        return Decision(u=u, leaf=-1, depth=0, clamped=False, feasible=feasible)
