"""Clutch actuator physics: one implementation of every formula.

Both the full 5th-order model (16)-(24) and the simplified 3rd-order MPC model
(25)-(27) are built from the functions here. Everything takes the packed
parameter vector ``prm = ClutchParams.as_array()`` and is numba-compilable.

Valve states (the quantized input u): 1 = VENT, 2 = HOLD, 3 = FILL.
"""
from __future__ import annotations

import math

import numpy as np

from ._jit import njit
from .params import (I_AA, I_AB, I_BR, I_BVIN, I_BVOUT, I_CR, I_CVIN, I_CVOUT, I_DV, I_DZ,
                     I_FC, I_KL, I_KZ, I_LL, I_M, I_ML, I_P0, I_PS, I_R, I_RHO0, I_RLAM,
                     I_SIGF, I_SIGM, I_T0, I_VA0, I_VB0, I_YMAX, I_YMIN)

VENT, HOLD, FILL = 1, 2, 3
#: State indices of the full model.
Y, V, PA, PB, Z = 0, 1, 2, 3, 4


@njit
def psi(r: float, b: float, r_lam: float) -> float:
    """ISO 6358 flow function of pressure ratio r = p_down/p_up, critical ratio b.

    Linear (laminar) between r_lam and 1 so the flow is Lipschitz at r -> 1;
    0 for r >= 1.
    """
    if r <= b:
        return 1.0
    if r >= 1.0:
        return 0.0
    if r > r_lam:
        q = (r_lam - b) / (1.0 - b)
        return math.sqrt(1.0 - q * q) * (1.0 - r) / (1.0 - r_lam)
    q = (r - b) / (1.0 - b)
    return math.sqrt(1.0 - q * q)


@njit
def orifice_flow(p_src: float, p_ch: float, c: float, b: float, prm: np.ndarray) -> float:
    """Mass flow [kg/s] into a chamber at p_ch from a port at p_src (negative: out)."""
    if p_src >= p_ch:
        return prm[I_RHO0] * c * psi(p_ch / p_src, b, prm[I_RLAM]) * p_src
    return -prm[I_RHO0] * c * psi(p_src / p_ch, b, prm[I_RLAM]) * p_ch


@njit
def valve_flow(p_a: float, u: int, prm: np.ndarray) -> float:
    """w_v(p_A, u) of (22)-(24): flow into chamber A [kg/s] for valve state u."""
    if u == FILL:
        return orifice_flow(prm[I_PS], p_a, prm[I_CVIN], prm[I_BVIN], prm)
    if u == VENT:
        return orifice_flow(prm[I_P0], p_a, prm[I_CVOUT], prm[I_BVOUT], prm)
    return 0.0


@njit
def vent_flow_b(p_b: float, prm: np.ndarray) -> float:
    """w_r(p_B): flow into chamber B through its fixed vent restriction [kg/s]."""
    return orifice_flow(prm[I_P0], p_b, prm[I_CR], prm[I_BR], prm)


@njit
def clutch_load(y: float, prm: np.ndarray) -> float:
    """f_l(y) = K_l (1 - exp(-L_l y)) - M_l y [N]."""
    return prm[I_KL] * (1.0 - math.exp(-prm[I_LL] * y)) - prm[I_ML] * y


@njit
def chamber_a_pressure_rate(y: float, v: float, p_a: float, w: float, prm: np.ndarray) -> float:
    """(18)/(27): dp_A/dt [Pa/s] for position y, velocity v, inflow w."""
    vol = prm[I_VA0] + prm[I_AA] * y
    return (-prm[I_AA] * v * p_a + prm[I_R] * prm[I_T0] * w) / vol


@njit
def static_friction(v: float, prm: np.ndarray) -> float:
    """f_f*(v) = D_v v + F_C v / sqrt(v^2 + sigma^2) of the 3rd-order model [N]."""
    return prm[I_DV] * v + prm[I_FC] * v / math.sqrt(v * v + prm[I_SIGM] * prm[I_SIGM])


@njit
def full_rhs(x: np.ndarray, u: int, prm: np.ndarray, out: np.ndarray) -> None:
    """Right-hand side of (16)-(20) with end stops; x = [y, v, p_A, p_B, z].

    At an end stop with the net force pushing into it the piston is held:
    dy/dt = dv/dt = 0 while both pressures and z keep evolving.
    """
    y, v, p_a, p_b, z = x[0], x[1], x[2], x[3], x[4]
    p0 = prm[I_P0]
    vq = math.sqrt(v * v + prm[I_SIGF] * prm[I_SIGF])
    zdot = v - prm[I_KZ] / prm[I_FC] * vq * z
    f_f = prm[I_DV] * v + prm[I_KZ] * z + prm[I_DZ] * zdot
    force = prm[I_AA] * (p_a - p0) - prm[I_AB] * (p_b - p0) - f_f - clutch_load(y, prm)
    held = (y <= prm[I_YMIN] and v <= 0.0 and force <= 0.0) or (y >= prm[I_YMAX] and v >= 0.0 and force >= 0.0)
    if held:
        v = 0.0
        zdot = -prm[I_KZ] / prm[I_FC] * prm[I_SIGF] * z
        out[0] = 0.0
        out[1] = 0.0
    else:
        out[0] = v
        out[1] = force / prm[I_M]
    out[2] = chamber_a_pressure_rate(y, v, p_a, valve_flow(p_a, u, prm), prm)
    vol_b = prm[I_VB0] - prm[I_AB] * y
    out[3] = (prm[I_AB] * v * p_b + prm[I_R] * prm[I_T0] * vent_flow_b(p_b, prm)) / vol_b
    out[4] = zdot


@njit
def apply_end_stops(x: np.ndarray, prm: np.ndarray) -> None:
    """Project the state back into the stroke: position clamped, velocity into the stop zeroed."""
    if x[0] <= prm[I_YMIN]:
        x[0] = prm[I_YMIN]
        if x[1] < 0.0:
            x[1] = 0.0
    elif x[0] >= prm[I_YMAX]:
        x[0] = prm[I_YMAX]
        if x[1] > 0.0:
            x[1] = 0.0


@njit
def full_step(x: np.ndarray, u: int, dt: float, prm: np.ndarray) -> None:
    """Advance the full model in place by one classical RK4 step of dt [s], then apply end stops."""
    n = x.shape[0]
    k1 = np.empty(n)
    k2 = np.empty(n)
    k3 = np.empty(n)
    k4 = np.empty(n)
    tmp = np.empty(n)
    full_rhs(x, u, prm, k1)
    for i in range(n):
        tmp[i] = x[i] + 0.5 * dt * k1[i]
    full_rhs(tmp, u, prm, k2)
    for i in range(n):
        tmp[i] = x[i] + 0.5 * dt * k2[i]
    full_rhs(tmp, u, prm, k3)
    for i in range(n):
        tmp[i] = x[i] + dt * k3[i]
    full_rhs(tmp, u, prm, k4)
    for i in range(n):
        x[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    apply_end_stops(x, prm)


@njit
def full_advance(x: np.ndarray, u: int, duration: float, dt: float, prm: np.ndarray) -> None:
    """Advance the full model in place by ``duration`` [s] with steps of at most dt."""
    n_steps = max(1, int(math.ceil(duration / dt - 1e-9)))
    h = duration / n_steps
    for _ in range(n_steps):
        full_step(x, u, h, prm)


@njit
def simplified_rhs(y: float, v: float, p_a: float, u: int, prm: np.ndarray):
    """Right-hand side of the 3rd-order model (25)-(27): (dy, dv, dp_A)."""
    force = prm[I_AA] * (p_a - prm[I_P0]) - static_friction(v, prm) - clutch_load(y, prm)
    dv = force / prm[I_M]
    dp = chamber_a_pressure_rate(y, v, p_a, valve_flow(p_a, u, prm), prm)
    return v, dv, dp


@njit
def _simplified_rk4(y: float, v: float, p_a: float, u: int, h: float, prm: np.ndarray):
    """One classical RK4 step of h [s] of the 3rd-order model."""
    a1, b1, c1 = simplified_rhs(y, v, p_a, u, prm)
    a2, b2, c2 = simplified_rhs(y + 0.5 * h * a1, v + 0.5 * h * b1, p_a + 0.5 * h * c1, u, prm)
    a3, b3, c3 = simplified_rhs(y + 0.5 * h * a2, v + 0.5 * h * b2, p_a + 0.5 * h * c2, u, prm)
    a4, b4, c4 = simplified_rhs(y + h * a3, v + h * b3, p_a + h * c3, u, prm)
    return (y + h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4),
            v + h / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4),
            p_a + h / 6.0 * (c1 + 2.0 * c2 + 2.0 * c3 + c4))


#: Sub-steps of a sub-step that crosses the friction band (event-aware refinement).
FRICTION_REFINE = 8


@njit
def simplified_step(y: float, v: float, p_a: float, u: int, ts: float, n_sub: int, prm: np.ndarray):
    """One sample (ts [s]) of the 3rd-order model (25)-(27); returns (y, v, p_A).

    Classical RK4 with n_sub sub-steps, event-aware at velocity zero
    crossings: a sub-step whose velocity sweeps across the sharp friction band
    (|v| < 2 sigma, change larger than sigma/2) is redone with FRICTION_REFINE
    finer steps. The F_C v/sqrt(v^2 + sigma^2) kink is where plain RK4
    converges slowly; resolving only those sub-steps makes the whole step
    converge at about RK4 cost (see tests/test_physics.py).
    """
    h = ts / n_sub
    band = 2.0 * prm[I_SIGM]
    for _ in range(n_sub):
        y1, v1, p1 = _simplified_rk4(y, v, p_a, u, h, prm)
        lo = min(v, v1)
        hi = max(v, v1)
        if hi - lo > 0.5 * prm[I_SIGM] and hi > -band and lo < band:
            hf = h / FRICTION_REFINE
            for _ in range(FRICTION_REFINE):
                y, v, p_a = _simplified_rk4(y, v, p_a, u, hf, prm)
        else:
            y, v, p_a = y1, v1, p1
    return y, v, p_a
