"""Velocity estimation: a Kalman filter (the velocity is not measured).

Two models, selected by ``[estimator] model``:

``pressure`` (default, model-aided)
    The force balance (17) with the *measured* chamber pressures and position
    as a known input, viscous friction in the dynamics, Coulomb friction as a
    stick/slip (Karnopp) input and a lumped disturbance acceleration d as a
    random walk that absorbs what the model leaves out (LuGre pre-sliding,
    micro-damping, parameter errors)::

        y' = v
        v' = -(D_v/M) v + (A_A (p_A - P_0) - A_B (p_B - P_0) - f_l(y) - F_f) / M + d
        d' = w,   E[w w] = q_d

    D_v/M = 200 1/s makes v settle within one sample; the model tells where
    the velocity is at the sample instant, which differencing positions
    (the mean velocity over the last interval) cannot.

``kinematic``
    Constant-acceleration model, position only: state [y, v, a], a a random walk.

Both are the same linear filter with state s = [y, v, d] and measurement y,
discretised exactly for Ts (matrix exponential with a first-order hold of the
input between the two samples, Van Loan for the process noise); the per-cycle
work is a few dozen float operations in plain Python (no numpy in the loop).

End stops (``[plant] y_stop_min/max``): a velocity pointing into a stop the
measured position rests on is set to zero.

Safe reset: :meth:`VelocityEstimator.invalidate` (called on a sensor timeout)
drops the state; the next :meth:`update` re-initialises from the measured
position with v = 0 and a large covariance. An innovation larger than
``reset_innovation`` also re-initialises (counted in :attr:`resets`).
"""
from __future__ import annotations

import math
from typing import Optional

import numpy as np

from .config import EstimatorSettings, ProblemConfig

__all__ = ["VelocityEstimator", "expm", "discretize", "PLANT_CONSTANTS"]

#: The ``[plant]`` constants the filter uses (read from the problem config, no fallback values).
PLANT_CONSTANTS = ("M", "A_A", "A_B", "P_0", "K_l", "L_l", "M_l", "D_v", "F_C", "y_stop_min", "y_stop_max")


def expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential (scaling and squaring of a Taylor series; init-time only)."""
    a = np.asarray(a, dtype=float)
    norm = np.linalg.norm(a, ord=np.inf)
    s = max(0, int(math.ceil(math.log2(norm))) + 1) if norm > 0.5 else 0
    b = a / (2.0 ** s)
    result = np.eye(a.shape[0])
    term = np.eye(a.shape[0])
    for k in range(1, 30):
        term = term @ b / k
        result = result + term
        if np.linalg.norm(term, ord=np.inf) < 1e-18 * max(1.0, np.linalg.norm(result, ord=np.inf)):
            break
    for _ in range(s):
        result = result @ result
    return result


def discretize(c: float, ts: float, q: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exact discretisation of y' = v, v' = -c v + a(t) + d, d' = w over ts.

    Returns ``(phi, g0, g1, qd)``: transition (3x3), effect of the input value
    at the start of the interval (3,), of the input *increment* over the interval
    with a linear ramp (3,), process noise covariance (3x3).
    """
    # augmented state [y, v, d, a, sa] with a' = sa, sa' = 0 (first-order hold)
    aug = np.zeros((5, 5))
    aug[0, 1] = 1.0
    aug[1, 1] = -c
    aug[1, 2] = 1.0
    aug[1, 3] = 1.0
    aug[3, 4] = 1.0
    e = expm(aug * ts)
    phi = e[:3, :3]
    g0 = e[:3, 3]
    g1 = e[:3, 4] / ts  # the increment da = sa * ts
    # Van Loan: process noise on d
    a3 = aug[:3, :3]
    gqg = np.zeros((3, 3))
    gqg[2, 2] = q
    vl = np.zeros((6, 6))
    vl[:3, :3] = -a3
    vl[:3, 3:] = gqg
    vl[3:, 3:] = a3.T
    ev = expm(vl * ts)
    phi_v = ev[3:, 3:].T
    qd = phi_v @ ev[:3, 3:]
    qd = 0.5 * (qd + qd.T)
    return phi, g0, g1, qd


class VelocityEstimator:
    """Kalman filter for position/velocity from position (and pressure) measurements.

    :param settings: ``[estimator]`` settings.
    :param problem: the problem config (``Ts`` and the ``[plant]`` constants of
        :data:`PLANT_CONSTANTS`; a missing one raises ``RuntimeConfigError`` naming it).
    """

    def __init__(self, settings: EstimatorSettings, problem: ProblemConfig) -> None:
        self.settings = settings
        self.model = settings.model
        self.ts = problem.Ts
        pv = {k: problem.plant_constant(k) for k in PLANT_CONSTANTS}
        self._m = pv["M"]
        self._aa = pv["A_A"]
        self._ab = pv["A_B"]
        self._p0 = pv["P_0"]
        self._kl = pv["K_l"]
        self._ll = pv["L_l"]
        self._ml = pv["M_l"]
        self._fc = pv["F_C"]
        self._vs = settings.friction_smoothing
        self._y_lo = pv["y_stop_min"]
        self._y_hi = pv["y_stop_max"]
        self._stop_tol = 3.0 * settings.position_noise
        c = pv["D_v"] / pv["M"] if self.model == "pressure" else 0.0
        q = settings.disturbance_noise ** 2
        phi, g0, g1, qd = discretize(c, self.ts, q)
        self._f01, self._f02 = float(phi[0, 1]), float(phi[0, 2])
        self._f11, self._f12 = float(phi[1, 1]), float(phi[1, 2])
        self._g00, self._g01 = float(g0[0]), float(g0[1])
        self._g10, self._g11 = float(g1[0]), float(g1[1])
        self._q6 = (float(qd[0, 0]), float(qd[0, 1]), float(qd[0, 2]), float(qd[1, 1]),
                    float(qd[1, 2]), float(qd[2, 2]))
        self._pressure = self.model == "pressure"
        self._inv_m = 1.0 / self._m
        self._r = settings.position_noise ** 2
        self.reset_innovation = max(200.0 * settings.position_noise, 2e-3)
        self.valid = False
        self.resets = 0
        self._x = (0.0, 0.0, 0.0)
        self._p = (0.0,) * 6
        self._a_prev = 0.0
        self._fnet_prev = 0.0
        #: innovation of the last update [m]
        self.innovation = 0.0

    # ------------------------------------------------------------------
    @property
    def position(self) -> float:
        return self._x[0]

    @property
    def velocity(self) -> float:
        """Velocity estimate [m/s] (0.0 while not initialised)."""
        return self._x[1]

    @property
    def disturbance(self) -> float:
        """Disturbance acceleration (pressure model) or acceleration (kinematic) [m/s^2]."""
        return self._x[2]

    def invalidate(self) -> None:
        """Forget the state (sensor timeout); the next update re-initialises."""
        self.valid = False

    def _net_force(self, y: float, p_a: float, p_b: float) -> float:
        load = self._kl * (1.0 - math.exp(-self._ll * y)) - self._ml * y
        return self._aa * (p_a - self._p0) - self._ab * (p_b - self._p0) - load

    def _init(self, y: float, fnet: float) -> None:
        s = self.settings
        self._x = (y, 0.0, 0.0)
        # covariance as its 6 unique entries (p00, p01, p02, p11, p12, p22)
        self._p = (self._r, 0.0, 0.0, s.initial_velocity_std ** 2, 0.0, s.initial_disturbance_std ** 2)
        self._fnet_prev = fnet
        self.valid = True
        self.innovation = 0.0

    def _friction(self, v: float, fnet: float) -> float:
        """Karnopp stick/slip friction force for velocity v and net driving force fnet."""
        fc = self._fc
        if abs(v) < self._vs:
            if abs(fnet) <= fc:
                return fnet
            return fc if fnet > 0.0 else -fc
        return fc if v > 0.0 else -fc

    def update(self, y: float, p_a: float = 0.0, p_b: float = 0.0, steps: int = 1) -> float:
        """One sample: predict ``steps`` sampling periods (1 + lost frames), update with y.

        ``p_a``/``p_b``: measured chamber pressures [Pa] of the same sample
        (ignored by the kinematic model). Returns the velocity estimate [m/s].
        """
        pressure = self._pressure
        if pressure:
            fnet = (self._aa * (p_a - self._p0) - self._ab * (p_b - self._p0)
                    - (self._kl * (1.0 - math.exp(-self._ll * y)) - self._ml * y))
        else:
            fnet = 0.0
        if not self.valid:
            self._init(y, fnet)
            return 0.0
        x0, x1, x2 = self._x
        f01, f02, f11, f12 = self._f01, self._f02, self._f11, self._f12
        y_lo, y_hi, tol = self._y_lo, self._y_hi, self._stop_tol
        for i in range(steps if steps > 1 else 1):
            if not pressure:
                x0, x1 = x0 + f01 * x1 + f02 * x2, f11 * x1 + f12 * x2
            elif (x0 >= y_hi - tol and fnet >= 0.0 and x1 >= 0.0) or \
                    (x0 <= y_lo + tol and fnet <= 0.0 and x1 <= 0.0):
                x1 = 0.0  # held at an end stop (the force pushes into it): no motion
            else:
                fprev = self._fnet_prev if i == 0 else fnet
                inv_m = self._inv_m
                a0 = (fprev - self._friction(x1, fprev)) * inv_m
                da = (fnet - self._friction(x1, fnet)) * inv_m - a0
                x0, x1 = (x0 + f01 * x1 + f02 * x2 + self._g00 * a0 + self._g10 * da,
                          f11 * x1 + f12 * x2 + self._g01 * a0 + self._g11 * da)
                if x0 > y_hi:  # the stops bound the stroke (as in the plant)
                    x0, x1 = y_hi, min(x1, 0.0)
                elif x0 < y_lo:
                    x0, x1 = y_lo, max(x1, 0.0)
        self._fnet_prev = fnet
        innov = y - x0
        if innov > self.reset_innovation or innov < -self.reset_innovation:
            self.resets += 1
            self._init(y, fnet)
            return 0.0
        return self._kalman_update(y, innov, x0, x1, x2, steps)

    def _kalman_update(self, y: float, innov: float, x0: float, x1: float, x2: float, steps: int) -> float:
        """P predicted over ``steps`` periods, then the update of the predicted x with ``innov``; returns v."""
        p00, p01, p02, p11, p12, p22 = self._p
        f01, f02, f11, f12 = self._f01, self._f02, self._f11, self._f12
        q00, q01, q02, q11, q12, q22 = self._q6
        for _ in range(steps if steps > 1 else 1):
            # P = F P F' + Q with F = [[1, f01, f02], [0, f11, f12], [0, 0, 1]] (symmetric, 6 entries)
            a01 = p01 + f01 * p11 + f02 * p12
            a02 = p02 + f01 * p12 + f02 * p22
            a11 = f11 * p11 + f12 * p12
            a12 = f11 * p12 + f12 * p22
            p00, p01, p02, p11, p12, p22 = (
                p00 + f01 * p01 + f02 * p02 + f01 * a01 + f02 * a02 + q00,
                f11 * a01 + f12 * a02 + q01,
                a02 + q02,
                f11 * a11 + f12 * a12 + q11,
                a12 + q12,
                p22 + q22)
        s = 1.0 / (p00 + self._r)
        k0, k1, k2 = p00 * s, p01 * s, p02 * s
        x0 += k0 * innov
        x1 += k1 * innov
        x2 += k2 * innov
        # mechanical end stops: the piston cannot move into a stop it rests on
        if x1 > 0.0 and y >= self._y_hi - self._stop_tol:
            x1 = 0.0
        elif x1 < 0.0 and y <= self._y_lo + self._stop_tol:
            x1 = 0.0
        # P = (I - K H) P, H = [1, 0, 0]
        self._p = (p00 - k0 * p00, p01 - k0 * p01, p02 - k0 * p02,
                   p11 - k1 * p01, p12 - k1 * p02, p22 - k2 * p02)
        self._x = (x0, x1, x2)
        self.innovation = innov
        return x1

    def extrapolate(self, steps: int = 1) -> tuple[float, float]:
        """(y, v) expected ``steps`` samples after the last update (velocity held; state unchanged)."""
        return self._x[0] + steps * self.ts * self._x[1], self._x[1]

    def snapshot(self) -> Optional[tuple[float, float, float]]:
        """(y, v, d) estimate, or None when not initialised."""
        return tuple(self._x) if self.valid else None
