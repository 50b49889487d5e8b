"""The derivative of a measured signal: the steady-state Kalman filter of a constant-velocity model.

A contract table's parameter ``{ derivative = "Msg.Sig", noise = s_m, acceleration = s_a }``
is estimated by an alpha-beta filter whose gains are those of the steady-state Kalman filter
for white acceleration noise of standard deviation ``s_a`` [unit/s^2] and measurement noise
``s_m`` [unit] at the sample time T (Kalata's tracking index lambda = s_a T^2 / s_m)::

    predict:  x = x + v dt                       (dt = T x samples since the last update)
    update:   x = x + alpha (z - x),  v = v + beta / dt (z - x_predicted)

``noise = 0`` gives alpha = beta = 1: the difference quotient. The first measurement (and the
first after :meth:`DerivativeFilter.reset`) sets x and v = 0.

>>> f = DerivativeFilter(0.01, noise=0.0, acceleration=1.0)
>>> [round(f.update(z), 6) for z in (0.0, 0.01, 0.02)]
[0.0, 1.0, 1.0]
>>> g = DerivativeFilter(0.01, noise=0.002, acceleration=100.0)
>>> round(g.alpha, 3), round(g.beta, 3)
(0.945, 1.172)
"""
from __future__ import annotations

import math

__all__ = ["DerivativeFilter", "gains"]


def gains(ts: float, noise: float, acceleration: float) -> tuple[float, float]:
    """(alpha, beta) of the steady-state Kalman filter (Kalata 1984) for sample time ``ts``."""
    if noise <= 0.0:
        return 1.0, 1.0
    lam = acceleration * ts * ts / noise
    r = (4.0 + lam - math.sqrt(8.0 * lam + lam * lam)) / 4.0
    alpha = 1.0 - r * r
    beta = 2.0 * (2.0 - alpha) - 4.0 * math.sqrt(1.0 - alpha)
    return alpha, beta


class DerivativeFilter:
    """Position and rate of one signal, updated once per received sample (see the module docstring)."""

    def __init__(self, ts: float, *, noise: float, acceleration: float) -> None:
        self.ts = float(ts)
        self.alpha, self.beta = gains(self.ts, noise, acceleration)
        self.x = math.nan
        self.v = math.nan

    @property
    def valid(self) -> bool:
        return self.x == self.x

    def reset(self) -> None:
        """Forget the state (a stale or implausible signal): the next update starts again."""
        self.x = self.v = math.nan

    def update(self, z: float, steps: int = 1) -> float:
        """The rate after the measurement ``z``, ``steps`` samples after the previous one."""
        if not self.valid:
            self.x, self.v = float(z), 0.0
            return self.v
        dt = self.ts * max(1, int(steps))
        x_pred = self.x + self.v * dt
        residual = z - x_pred
        self.x = x_pred + self.alpha * residual
        self.v = self.v + self.beta / dt * residual
        return self.v
