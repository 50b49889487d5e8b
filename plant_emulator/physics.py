"""Clutch actuator physics: one implementation of every formula.

Both the full 5th-order model (16)-(24) and the simplified 3rd-order MPC model
(25)-(27) are built from the functions here. Everything takes the packed
parameter vector ``prm = ClutchParams.as_array()`` and is numba-compilable.
The integrators work on scalars and tuples (no per-step allocation).

Valve states (the quantized input u): ``VENT``, ``HOLD``, ``FILL`` (1, 2, 3), any
other value: both valves closed, like HOLD. The values are those of the CAN
contract (the choices of ``ValveCommand.ValveState`` in ``dbc/clutch.dbc``), read
once at import time as plain ints, which numba compiles in as constants.
"""
from __future__ import annotations

import math

import numpy as np

import dbc

from ._jit import njit
from .params import (I_AA, I_AB, I_BR, I_BVIN, I_BVOUT, I_CR, I_CVIN, I_CVOUT, I_DV, I_DZ,
                     I_FC, I_KL, I_KZ, I_LL, I_M, I_ML, I_P0, I_PS, I_R, I_RHO0, I_RLAM,
                     I_SIGF, I_SIGM, I_T0, I_VA0, I_VB0, I_YMAX, I_YMIN)


def _valve_values() -> tuple[int, int, int]:
    """(VENT, HOLD, FILL) from the DBC choices of ``ValveCommand.ValveState``."""
    choices = dbc.choices("ValveCommand", "ValveState")
    return int(choices["VENT"]), int(choices["HOLD"]), int(choices["FILL"])


VENT, HOLD, FILL = _valve_values()
#: State indices of the full model.
Y, V, PA, PB, Z = 0, 1, 2, 3, 4
#: Default fixed step of the full-model integrator [s] (validated against Radau in the tests).
DT_FULL = 1e-4


@njit(error_model="numpy")
def psi(r: float, b: float, r_lam: float) -> float:
    """ISO 6358 flow function of pressure ratio r = p_down/p_up, critical ratio b.

    Linear (laminar) between r_lam and 1 so the flow is Lipschitz at r -> 1;
    0 for r >= 1.

    >>> psi(0.3, 0.5, 0.995), psi(1.0, 0.5, 0.995)  # choked flow; no pressure drop
    (1.0, 0.0)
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


@njit(error_model="numpy")
def orifice_flow(p_src: float, p_ch: float, c: float, b: float, prm: np.ndarray) -> float:
    """Mass flow [kg/s] into a chamber at p_ch from a port at p_src (negative: out)."""
    if p_src >= p_ch:
        return prm[I_RHO0] * c * psi(p_ch / p_src, b, prm[I_RLAM]) * p_src
    return -prm[I_RHO0] * c * psi(p_src / p_ch, b, prm[I_RLAM]) * p_ch


@njit(error_model="numpy")
def valve_flow(p_a: float, u: int, prm: np.ndarray) -> float:
    """w_v(p_A, u) of (22)-(24): flow into chamber A [kg/s] for valve state u.

    >>> from plant_emulator.params import ClutchParams
    >>> prm = ClutchParams().as_array()
    >>> p_a = 3.0e5  # between ambient and supply pressure [Pa]
    >>> valve_flow(p_a, FILL, prm) > 0.0, valve_flow(p_a, VENT, prm) < 0.0, valve_flow(p_a, HOLD, prm)
    (True, True, 0.0)
    """
    if u == FILL:
        return orifice_flow(prm[I_PS], p_a, prm[I_CVIN], prm[I_BVIN], prm)
    if u == VENT:
        return orifice_flow(prm[I_P0], p_a, prm[I_CVOUT], prm[I_BVOUT], prm)
    return 0.0


@njit(error_model="numpy")
def vent_flow_b(p_b: float, prm: np.ndarray) -> float:
    """w_r(p_B): flow into chamber B through its fixed vent restriction [kg/s]."""
    return orifice_flow(prm[I_P0], p_b, prm[I_CR], prm[I_BR], prm)


@njit(error_model="numpy")
def clutch_load(y: float, prm: np.ndarray) -> float:
    """f_l(y) = K_l (1 - exp(-L_l y)) - M_l y [N]."""
    return prm[I_KL] * (1.0 - math.exp(-prm[I_LL] * y)) - prm[I_ML] * y


@njit(error_model="numpy")
def holding_pressure(y: float, prm: np.ndarray) -> float:
    """p_eq(y) = P_0 + f_l(y) / A_A [Pa]: the chamber pressure that holds the piston at rest at y
    against the clutch load (chamber B at ambient, no friction)."""
    return prm[I_P0] + clutch_load(y, prm) / prm[I_AA]


@njit(error_model="numpy")
def chamber_a_pressure_rate(y: float, v: float, p_a: float, w: float, prm: np.ndarray) -> float:
    """(18)/(27): dp_A/dt [Pa/s] for position y, velocity v, inflow w."""
    vol = prm[I_VA0] + prm[I_AA] * y
    return (-prm[I_AA] * v * p_a + prm[I_R] * prm[I_T0] * w) / vol


@njit(error_model="numpy")
def chamber_b_pressure_rate(y: float, v: float, p_b: float, prm: np.ndarray) -> float:
    """(19): dp_B/dt [Pa/s], chamber B venting through its fixed restriction."""
    vol = prm[I_VB0] - prm[I_AB] * y
    return (prm[I_AB] * v * p_b + prm[I_R] * prm[I_T0] * vent_flow_b(p_b, prm)) / vol


@njit(error_model="numpy")
def static_friction(v: float, prm: np.ndarray) -> float:
    """f_f*(v) = D_v v + F_C v / sqrt(v^2 + sigma^2) of the 3rd-order model [N]."""
    return prm[I_DV] * v + prm[I_FC] * v / math.sqrt(v * v + prm[I_SIGM] * prm[I_SIGM])


@njit(error_model="numpy")
def lugre(v: float, z: float, prm: np.ndarray):
    """LuGre friction (20)-(21) without Stribeck term: returns (f_f [N], zdot [m/s])."""
    vq = math.sqrt(v * v + prm[I_SIGF] * prm[I_SIGF])
    zdot = v - prm[I_KZ] / prm[I_FC] * vq * z
    return prm[I_DV] * v + prm[I_KZ] * z + prm[I_DZ] * zdot, zdot


@njit(error_model="numpy")
def net_force(y: float, v: float, p_a: float, p_b: float, z: float, prm: np.ndarray) -> float:
    """M dv/dt of (17) for a free piston [N]: A_A (p_A - P_0) - A_B (p_B - P_0) - f_f - f_l."""
    f_f, _ = lugre(v, z, prm)
    p0 = prm[I_P0]
    return prm[I_AA] * (p_a - p0) - prm[I_AB] * (p_b - p0) - f_f - clutch_load(y, prm)


@njit(error_model="numpy")
def _full_deriv(y: float, v: float, p_a: float, p_b: float, z: float, u: int,
                stops: bool, prm: np.ndarray):
    """(16)-(20) as a tuple; with ``stops`` the piston is held at an end stop it pushes into."""
    f_f, zdot = lugre(v, z, prm)
    p0 = prm[I_P0]
    force = prm[I_AA] * (p_a - p0) - prm[I_AB] * (p_b - p0) - f_f - clutch_load(y, prm)
    if stops and ((y <= prm[I_YMIN] and v <= 0.0 and force <= 0.0)
                  or (y >= prm[I_YMAX] and v >= 0.0 and force >= 0.0)):
        dy = 0.0
        dv = 0.0
        v = 0.0
        zdot = -prm[I_KZ] / prm[I_FC] * prm[I_SIGF] * z
    else:
        dy = v
        dv = force / prm[I_M]
    dpa = chamber_a_pressure_rate(y, v, p_a, valve_flow(p_a, u, prm), prm)
    return dy, dv, dpa, chamber_b_pressure_rate(y, v, p_b, prm), zdot


@njit(error_model="numpy")
def full_rhs(x: np.ndarray, u: int, prm: np.ndarray, out: np.ndarray, stops: bool = True) -> None:
    """Right-hand side of (16)-(20) with end stops; x = [y, v, p_A, p_B, z].

    At an end stop with the net force pushing into it (or zero) the piston is
    held: dy/dt = dv/dt = 0 while both pressures and z keep evolving (with
    v = 0). Release is continuous: at the switching surface (v = 0, force = 0)
    both vector fields agree. ``stops=False``: the free piston (no stops), as
    used between events by the Radau reference.
    """
    d = _full_deriv(x[0], x[1], x[2], x[3], x[4], u, stops, prm)
    for i in range(5):
        out[i] = d[i]


@njit(error_model="numpy")
def _full_rk4(y: float, v: float, p_a: float, p_b: float, z: float, u: int, h: float,
              stops: bool, prm: np.ndarray):
    """One classical RK4 step of h [s] of the full model (tuple in, tuple out)."""
    a1, b1, c1, d1, e1 = _full_deriv(y, v, p_a, p_b, z, u, stops, prm)
    g = 0.5 * h
    a2, b2, c2, d2, e2 = _full_deriv(y + g * a1, v + g * b1, p_a + g * c1, p_b + g * d1,
                                     z + g * e1, u, stops, prm)
    a3, b3, c3, d3, e3 = _full_deriv(y + g * a2, v + g * b2, p_a + g * c2, p_b + g * d2,
                                     z + g * e2, u, stops, prm)
    a4, b4, c4, d4, e4 = _full_deriv(y + h * a3, v + h * b3, p_a + h * c3, p_b + h * d3,
                                     z + h * e3, u, stops, prm)
    s = h / 6.0
    return (y + s * (a1 + 2.0 * a2 + 2.0 * a3 + a4), v + s * (b1 + 2.0 * b2 + 2.0 * b3 + b4),
            p_a + s * (c1 + 2.0 * c2 + 2.0 * c3 + c4), p_b + s * (d1 + 2.0 * d2 + 2.0 * d3 + d4),
            z + s * (e1 + 2.0 * e2 + 2.0 * e3 + e4))


@njit(error_model="numpy")
def _hermite_root(y0: float, v0: float, y1: float, v1: float, h: float, target: float) -> float:
    """Fraction theta in (0, 1] where the cubic Hermite interpolant of y over a step reaches target.

    Requires y0 and y1 on opposite sides of target; 60 bisections.
    """
    lo, hi = 0.0, 1.0
    s0 = y0 - target
    for _ in range(60):
        t = 0.5 * (lo + hi)
        t2 = t * t
        t3 = t2 * t
        yt = ((2.0 * t3 - 3.0 * t2 + 1.0) * y0 + (t3 - 2.0 * t2 + t) * h * v0
              + (3.0 * t2 - 2.0 * t3) * y1 + (t3 - t2) * h * v1)
        if (yt - target) * s0 > 0.0:
            lo = t
        else:
            hi = t
    return hi


@njit(error_model="numpy")
def _full_step_scalar(y: float, v: float, p_a: float, p_b: float, z: float, u: int, h: float,
                      prm: np.ndarray):
    """One event-aware RK4 step of the full model (see :func:`full_step`)."""
    y_lo = prm[I_YMIN]
    y_hi = prm[I_YMAX]
    at_stop = y <= y_lo or y >= y_hi
    n = _full_rk4(y, v, p_a, p_b, z, u, h, at_stop, prm)
    y1 = n[0]
    if not at_stop and (y1 < y_lo or y1 > y_hi):
        # impact inside the step: integrate freely up to it, stop the piston, go on held
        stop = y_lo if y1 < y_lo else y_hi
        theta = _hermite_root(y, v, y1, n[1], h, stop)
        _, _, p_a, p_b, z = _full_rk4(y, v, p_a, p_b, z, u, theta * h, False, prm)
        n = _full_rk4(stop, 0.0, p_a, p_b, z, u, (1.0 - theta) * h, True, prm)
    y1, v1 = n[0], n[1]
    if y1 <= y_lo:
        y1 = y_lo
        v1 = max(v1, 0.0)
    elif y1 >= y_hi:
        y1 = y_hi
        v1 = min(v1, 0.0)
    return y1, v1, n[2], n[3], n[4]


@njit(error_model="numpy")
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


@njit(error_model="numpy")
def full_step(x: np.ndarray, u: int, dt: float, prm: np.ndarray) -> None:
    """Advance the full model in place by one classical RK4 step of dt [s] with end stops.

    Event-aware at impacts: a step in which the piston reaches an end stop is
    split at the impact time (cubic Hermite root of the step), the piston is
    stopped inelastically (v = 0) and the rest of the step is integrated in the
    held mode. Release needs no event (the vector field is continuous there).
    """
    r = _full_step_scalar(x[0], x[1], x[2], x[3], x[4], u, dt, prm)
    for i in range(5):
        x[i] = r[i]


@njit(error_model="numpy")
def full_advance(x: np.ndarray, u: int, duration: float, dt: float, prm: np.ndarray) -> None:
    """Advance the full model in place by ``duration`` [s] with equal steps of at most dt."""
    n_steps = max(1, int(math.ceil(duration / dt - 1e-9)))
    h = duration / n_steps
    y, v, p_a, p_b, z = x[0], x[1], x[2], x[3], x[4]
    for _ in range(n_steps):
        y, v, p_a, p_b, z = _full_step_scalar(y, v, p_a, p_b, z, u, h, prm)
    x[0], x[1], x[2], x[3], x[4] = y, v, p_a, p_b, z


@njit(error_model="numpy")
def simplified_rhs(y: float, v: float, p_a: float, u: int, prm: np.ndarray):
    """Right-hand side of the 3rd-order model (25)-(27): (dy, dv, dp_A)."""
    force = prm[I_AA] * (p_a - prm[I_P0]) - static_friction(v, prm) - clutch_load(y, prm)
    dv = force / prm[I_M]
    dp = chamber_a_pressure_rate(y, v, p_a, valve_flow(p_a, u, prm), prm)
    return v, dv, dp


@njit(error_model="numpy")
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


@njit(error_model="numpy")
def crosses_friction_band(v0: float, v1: float, prm: np.ndarray) -> bool:
    """Whether a step from velocity v0 to v1 sweeps across the sharp friction band: |v| < 2 sigma
    somewhere on it and a change larger than sigma / 2 (where the F_C kink needs finer steps)."""
    lo = min(v0, v1)
    hi = max(v0, v1)
    band = 2.0 * prm[I_SIGM]
    return hi - lo > 0.5 * prm[I_SIGM] and hi > -band and lo < band


@njit(error_model="numpy")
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
    for _ in range(n_sub):
        y1, v1, p1 = _simplified_rk4(y, v, p_a, u, h, prm)
        if crosses_friction_band(v, v1, prm):
            hf = h / FRICTION_REFINE
            for _ in range(FRICTION_REFINE):
                y, v, p_a = _simplified_rk4(y, v, p_a, u, hf, prm)
        else:
            y, v, p_a = y1, v1, p1
    return y, v, p_a
