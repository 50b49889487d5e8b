"""Valve-delay compensation: the design model run ahead over the valve switching delay.

A command sent now acts ``valve_delay`` s later; until then the valves do what
the command in flight (the last ``ValveCommand`` sent) says. The runtime
therefore predicts the state ``valve_delay`` ahead with that command and looks
the controller up at the predicted state (issue 11, option "delay compensation
in the runtime", identical for every controller).

:class:`ClutchPredictor` is that prediction for the clutch: the 3rd-order design
model :func:`plant_emulator.physics.simplified_step` (the model the partition
tools design with, not a copy of it), which has no end stops of its own. The
runtime loads it by name from the entry-point group ``qempc.predictors``
(``clutch = "plant_emulator.predictor:ClutchPredictor"``), so it never imports
this package; the interface it relies on is ``from_plant_table``, ``predict``
and ``valve_delay``.

``[predictor] scheme = "ros4"`` selects the cheap integration of the same model
(:func:`ros4_step`, issue 23 item 2): a 4th-order Rosenbrock method (one exact
Jacobian and three model evaluations per step, the linear solve reduced to one
2x2 determinant), 2 steps of 2.5 ms, the first step that crosses the friction
band redone in 2 of 1.25 ms: 6 model evaluations per prediction without a
crossing, 12 at most (9.7 on average over recorded closed-loop states) instead
of 87 on average and 208 at most. The default stays ``rk4``, today's predictor,
bit for bit.

Without numba the physics runs as plain Python (:mod:`plant_emulator._jit`);
with numba it is compiled (or loaded from numba's cache) when the predictor is
built, not in the first control cycle.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, Optional

import numpy as np

from qempc.tomlconf import Table

from ._jit import njit
from .errors import ParameterError
from .params import ClutchParams
from .params import (I_AA, I_BVIN, I_BVOUT, I_CVIN, I_CVOUT, I_DV, I_FC, I_KL, I_LL, I_M, I_ML, I_P0,
                     I_PS, I_R, I_RHO0, I_RLAM, I_SIGM, I_T0, I_VA0)
from .physics import (FILL, FRICTION_REFINE, HOLD, VENT, crosses_friction_band, psi, simplified_rhs,
                      simplified_step)

__all__ = ["ClutchPredictor", "MAX_SUBSTEP", "SCHEMES", "ROS4_SUBSTEPS", "ros4_step"]

#: Longest RK4 sub-step of a prediction [s]: a 5 ms delay is integrated in 20 sub-steps
#: (the design model's own sub-step is Ts / substeps = 0.5 ms; a prediction is short, so finer).
MAX_SUBSTEP = 0.25e-3

#: Integration schemes of a prediction: ``rk4`` (today's: event-aware RK4, sub-steps of at most
#: ``max_substep``) and ``ros4`` (the cheap one: a 4th-order Rosenbrock method, :func:`ros4_step`).
SCHEMES = ("rk4", "ros4")

#: Default sub-steps of a ``ros4`` prediction (a 5 ms delay: 2 steps of 2.5 ms).
ROS4_SUBSTEPS = 2

#: Default sub-steps of the one ``ros4`` step per prediction that crosses the friction band.
ROS4_REFINE = 2


@njit(error_model="numpy")
def _psi_slope(r: float, b: float, r_lam: float) -> float:
    """d psi / d r of :func:`plant_emulator.physics.psi` (0 where psi is constant)."""
    if r <= b or r >= 1.0:
        return 0.0
    if r > r_lam:
        q = (r_lam - b) / (1.0 - b)
        return -math.sqrt(1.0 - q * q) / (1.0 - r_lam)
    q = (r - b) / (1.0 - b)
    return -q / ((1.0 - b) * math.sqrt(1.0 - q * q))


@njit(error_model="numpy")
def _flow_slope(p_a: float, u: int, prm: np.ndarray) -> float:
    """d w_v / d p_A [kg/(s Pa)] of :func:`plant_emulator.physics.valve_flow`."""
    if u == FILL:
        p_src, c, b = prm[I_PS], prm[I_CVIN], prm[I_BVIN]
    elif u == VENT:
        p_src, c, b = prm[I_P0], prm[I_CVOUT], prm[I_BVOUT]
    else:
        return 0.0
    k = prm[I_RHO0] * c
    if p_src >= p_a:  # w = k psi(p_a / p_src) p_src
        return k * _psi_slope(p_a / p_src, b, prm[I_RLAM])
    r = p_src / p_a  # w = -k psi(p_src / p_a) p_a
    return -k * (psi(r, b, prm[I_RLAM]) - r * _psi_slope(r, b, prm[I_RLAM]))


@njit(error_model="numpy")
def _jacobian(y: float, v: float, p_a: float, u: int, dp: float, prm: np.ndarray):
    """The non-trivial entries (j10, j11, j12, j20, j21, j22) of the 3rd-order model's Jacobian.

    Row 0 is (0, 1, 0) (dy/dt = v); ``dp`` is dp_A/dt at the point (the volume's y-derivative).
    """
    aa = prm[I_AA]
    inv_m = 1.0 / prm[I_M]
    sig2 = prm[I_SIGM] * prm[I_SIGM]
    s = math.sqrt(v * v + sig2)
    j10 = -(prm[I_KL] * prm[I_LL] * math.exp(-prm[I_LL] * y) - prm[I_ML]) * inv_m
    j11 = -(prm[I_DV] + prm[I_FC] * sig2 / (s * s * s)) * inv_m
    j12 = aa * inv_m
    inv_vol = 1.0 / (prm[I_VA0] + aa * y)
    j20 = -aa * dp * inv_vol
    j21 = -aa * p_a * inv_vol
    j22 = (-aa * v + prm[I_R] * prm[I_T0] * _flow_slope(p_a, u, prm)) * inv_vol
    return j10, j11, j12, j20, j21, j22


@njit(error_model="numpy")
def ros4_step(y: float, v: float, p_a: float, u: int, duration: float, n_sub: int, prm: np.ndarray,
              n_refine: int = 2):
    """``(y, v, p_A)`` after ``duration`` s of the 3rd-order model: ``n_sub`` steps of
    :func:`_ros4` (4th-order Rosenbrock), event-aware at the friction band.

    With ``n_refine >= 2``, the first step whose velocity sweeps across the friction band (the
    criterion of :func:`~plant_emulator.physics.simplified_step`: |v| < 2 sigma somewhere, change
    larger than sigma/2) is redone with ``n_refine`` equal sub-steps; at most one step per
    prediction, so the cost is bounded: at most ``n_sub + n_refine`` steps.
    """
    h = duration / n_sub
    refined = False
    for _ in range(n_sub):
        y1, v1, p1 = _ros4(y, v, p_a, u, h, prm)
        if n_refine > 1 and not refined and crosses_friction_band(v, v1, prm):
            refined = True
            hf = h / n_refine
            for _ in range(n_refine):
                y, v, p_a = _ros4(y, v, p_a, u, hf, prm)
        else:
            y, v, p_a = y1, v1, p1
    return y, v, p_a


@njit(error_model="numpy")
def _ros4(y: float, v: float, p_a: float, u: int, h: float, prm: np.ndarray):
    """One step h of a 4th-order Rosenbrock method (Shampine 1982, the parameters of
    Numerical Recipes' ``stiff``) of the 3rd-order model.

    Per step h (J the exact Jacobian at the step's start, W = I/(gamma h) - J, gamma = 1/2):
    W g1 = f(x0); W g2 = f(x0 + 2 g1) - 8 g1/h; W g3 = f(x0 + 48/25 g1 + 6/25 g2) + (372/25 g1 +
    12/5 g2)/h; W g4 = (the same f) - (112/125 g1 + 54/125 g2 + 2/5 g3)/h; x = x0 + 19/9 g1 +
    1/2 g2 + 25/108 g3 + 125/108 g4. Three evaluations of :func:`simplified_rhs` (the same
    right-hand side as :func:`~plant_emulator.physics.simplified_step`), one Jacobian and one
    2x2 determinant per step: J has the structure [[0, 1, 0], [j10, j11, j12], [j20, j21, j22]],
    so W is solved by eliminating the first component. A-stable (R(-inf) = 1/3): the stiff
    friction band (-(D_v + F_C/sigma)/M = -4200 1/s) stays stable at millisecond steps, where
    explicit RK4 (stable to h = 0.66 ms there) is not; the band's kink is a matter of accuracy,
    handled by :func:`ros4_step`.
    """
    g = 0.5 * h  # gamma h
    inv_h = 1.0 / h
    f0, f1, f2 = simplified_rhs(y, v, p_a, u, prm)
    j10, j11, j12, j20, j21, j22 = _jacobian(y, v, p_a, u, f2, prm)
    # g W = I - g J; with k0 = g (r0 + k1):  [a b; c d] [k1; k2] = g [r1 + g j10 r0; r2 + g j20 r0]
    a = 1.0 - g * j11 - g * g * j10
    b = -g * j12
    c = -g * j21 - g * g * j20
    d = 1.0 - g * j22
    q = g / (a * d - b * c)
    e1 = f1 + g * j10 * f0
    e2 = f2 + g * j20 * f0
    a11 = (d * e1 - b * e2) * q
    a12 = (a * e2 - c * e1) * q
    a10 = g * (f0 + a11)
    f0, f1, f2 = simplified_rhs(y + 2.0 * a10, v + 2.0 * a11, p_a + 2.0 * a12, u, prm)
    r0 = f0 - 8.0 * inv_h * a10
    r1 = f1 - 8.0 * inv_h * a11
    r2 = f2 - 8.0 * inv_h * a12
    e1 = r1 + g * j10 * r0
    e2 = r2 + g * j20 * r0
    b11 = (d * e1 - b * e2) * q
    b12 = (a * e2 - c * e1) * q
    b10 = g * (r0 + b11)
    f0, f1, f2 = simplified_rhs(y + 1.92 * a10 + 0.24 * b10, v + 1.92 * a11 + 0.24 * b11,
                                p_a + 1.92 * a12 + 0.24 * b12, u, prm)
    r0 = f0 + inv_h * (14.88 * a10 + 2.4 * b10)
    r1 = f1 + inv_h * (14.88 * a11 + 2.4 * b11)
    r2 = f2 + inv_h * (14.88 * a12 + 2.4 * b12)
    e1 = r1 + g * j10 * r0
    e2 = r2 + g * j20 * r0
    c11 = (d * e1 - b * e2) * q
    c12 = (a * e2 - c * e1) * q
    c10 = g * (r0 + c11)
    r0 = f0 - inv_h * (0.896 * a10 + 0.432 * b10 + 0.4 * c10)
    r1 = f1 - inv_h * (0.896 * a11 + 0.432 * b11 + 0.4 * c11)
    r2 = f2 - inv_h * (0.896 * a12 + 0.432 * b12 + 0.4 * c12)
    e1 = r1 + g * j10 * r0
    e2 = r2 + g * j20 * r0
    d11 = (d * e1 - b * e2) * q
    d12 = (a * e2 - c * e1) * q
    d10 = g * (r0 + d11)
    y = y + 19.0 / 9.0 * a10 + 0.5 * b10 + 25.0 / 108.0 * c10 + 125.0 / 108.0 * d10
    v = v + 19.0 / 9.0 * a11 + 0.5 * b11 + 25.0 / 108.0 * c11 + 125.0 / 108.0 * d11
    p_a = p_a + 19.0 / 9.0 * a12 + 0.5 * b12 + 25.0 / 108.0 * c12 + 125.0 / 108.0 * d12
    return y, v, p_a


class ClutchPredictor:
    """Predicts the clutch's design-model state ``(y, v, p_A)`` over a valve delay.

    :param params: the clutch parameters (``[plant]`` of the problem file).
    :param max_substep: longest sub-step [s] of ``rk4`` without ``substeps`` (default :data:`MAX_SUBSTEP`).
    :param scheme: ``"rk4"`` (default: today's event-aware RK4, :func:`simplified_step`) or
        ``"ros4"`` (:func:`ros4_step`, about 10x fewer model evaluations).
    :param substeps: sub-steps per prediction, whatever its duration (None: ``rk4`` from
        ``max_substep``, ``ros4`` :data:`ROS4_SUBSTEPS`).
    :param refine: ``ros4`` only: sub-steps of the one step that crosses the friction band
        (None: :data:`ROS4_REFINE`; 0 or 1: no refinement).
    :raises ParameterError: unless ``max_substep`` is a finite number > 0, ``scheme`` one of
        :data:`SCHEMES`, ``substeps`` None or an integer >= 1 and ``refine`` None or an integer
        >= 0 (and None for ``rk4``, whose refinement is fixed).
    """

    def __init__(self, params: ClutchParams, max_substep: float = MAX_SUBSTEP, scheme: str = "rk4",
                 substeps: Optional[int] = None, refine: Optional[int] = None) -> None:
        if not (isinstance(max_substep, (int, float)) and 0.0 < max_substep < math.inf):
            raise ParameterError(f"max_substep: must be a finite number > 0 s, got {max_substep!r}")
        if scheme not in SCHEMES:
            raise ParameterError(f"scheme: expected one of {', '.join(SCHEMES)}, got {scheme!r}")
        if substeps is not None and (isinstance(substeps, bool) or not isinstance(substeps, int)
                                     or substeps < 1):
            raise ParameterError(f"substeps: must be an integer >= 1, got {substeps!r}")
        if refine is not None and (isinstance(refine, bool) or not isinstance(refine, int) or refine < 0):
            raise ParameterError(f"refine: must be an integer >= 0, got {refine!r}")
        if refine is not None and scheme != "ros4":
            raise ParameterError(f"refine: only for scheme = 'ros4' (rk4 refines by {FRICTION_REFINE}), "
                                 f"got refine = {refine!r} with scheme = {scheme!r}")
        self.params = params
        self.max_substep = float(max_substep)
        self.scheme = scheme
        self.fixed_substeps = ROS4_SUBSTEPS if (scheme == "ros4" and substeps is None) else substeps
        self.refine = (ROS4_REFINE if refine is None else refine) if scheme == "ros4" else None
        self._prm = params.as_array()
        # compile (numba) or load the cached machine code now, not in the first control cycle
        if scheme == "ros4":
            ros4_step(params.y_stop_min, 0.0, params.P_0, HOLD, self.max_substep, 1, self._prm, self.refine)
        else:
            simplified_step(params.y_stop_min, 0.0, params.P_0, HOLD, self.max_substep, 1, self._prm)

    @classmethod
    def from_plant_table(cls, plant: Mapping[str, Any], source: str = "<problem>", *,
                         scheme: str = "rk4", substeps: Optional[int] = None,
                         refine: Optional[int] = None) -> "ClutchPredictor":
        """From the ``[plant]`` table of a problem file (missing keys: defaults).

        Validated as :meth:`ClutchParams.from_toml` validates the table: unknown
        keys, wrong types and physically invalid values raise
        :class:`~plant_emulator.errors.ParameterError` naming ``source``, the table and the key.
        ``scheme``, ``substeps``, ``refine``: as for the constructor (``[predictor]`` of the runtime config).
        """
        return cls(ClutchParams.from_table(Table(plant, "plant", source, error=ParameterError)),
                   scheme=scheme, substeps=substeps, refine=refine)

    @property
    def valve_delay(self) -> float:
        """The valve switching delay [s] (``[plant] valve_delay``): how far to predict."""
        return self.params.valve_delay

    def substeps(self, duration: float) -> int:
        """Sub-steps of a prediction over ``duration`` s: the fixed count, else each at most ``max_substep``."""
        if self.fixed_substeps is not None:
            return self.fixed_substeps
        return max(1, math.ceil(duration / self.max_substep - 1e-9))

    def predict(self, y: float, v: float, p_a: float, u: int,
                duration: float) -> tuple[float, float, float]:
        """``(y, v, p_A)`` after ``duration`` s with valve state ``u`` (VENT/HOLD/FILL).

        ``rk4``: exactly ``simplified_step(y, v, p_a, u, duration, substeps(duration), prm)``;
        ``ros4``: ``ros4_step(...)`` with the same arguments and ``refine``.
        ``duration <= 0`` (or NaN) returns the input unchanged.

        :raises ValueError: if ``duration`` is +inf.
        """
        if not duration > 0.0:
            return float(y), float(v), float(p_a)
        if duration == math.inf:
            raise ValueError("predict: duration must be finite")
        if self.scheme == "ros4":
            y1, v1, p1 = ros4_step(float(y), float(v), float(p_a), int(u), float(duration),
                                   self.substeps(duration), self._prm, self.refine)
        else:
            y1, v1, p1 = simplified_step(float(y), float(v), float(p_a), int(u), float(duration),
                                         self.substeps(duration), self._prm)
        return float(y1), float(v1), float(p1)

    def __repr__(self) -> str:
        if self.scheme == "rk4" and self.fixed_substeps is None:
            return f"ClutchPredictor(valve_delay={self.valve_delay}, max_substep={self.max_substep})"
        return (f"ClutchPredictor(valve_delay={self.valve_delay}, scheme={self.scheme!r}, "
                f"substeps={self.fixed_substeps}, refine={self.refine})")
