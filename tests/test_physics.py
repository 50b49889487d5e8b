"""Clutch physics: flows, the full 5th-order model against a Radau reference with
exact end-stop events, the 3rd-order MPC model (convergence, agreement with the
full model, consistency of the friction models), compiled vs plain Python.

The numbers measured here go into the README (see the printouts with ``-s``).
"""
from __future__ import annotations

import functools
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from plant_emulator import physics as ph
from plant_emulator.params import I_YMAX, I_YMIN, ClutchParams

PARAMS = ClutchParams()
PRM = PARAMS.as_array()
P0, PS = PARAMS.P_0, PARAMS.P_S
Y_LO, Y_HI = PARAMS.y_stop_min, PARAMS.y_stop_max
GRID = 1e-3  # comparison grid of the full-model trajectories [s]


def equilibrium(y: float) -> np.ndarray:
    """Full state at rest at y: p_A balances the load, p_B = P_0, z = 0."""
    return np.array([y, 0.0, P0 + ph.clutch_load(y, PRM) / PARAMS.A_A, P0, 0.0])


def first_second(segments: list[tuple[int, float]], total: float = 1.0) -> list[tuple[int, float]]:
    """The segments cut to the first ``total`` seconds."""
    out, t = [], 0.0
    for u, d in segments:
        d = min(d, round(total - t, 9))
        if d <= 1e-9:
            break
        out.append((u, d))
        t += d
    return out


F, H, V = ph.FILL, ph.HOLD, ph.VENT
#: Open-loop valve sequences of 1 s (u, duration): the first three stay inside the
#: stroke (8-16, 7.7-11.4 and 12-22.4 mm), the last starts at the lower stop, hits the
#: upper stop twice at about 0.2 m/s and is released from it twice.
SEQUENCES: dict[str, tuple[np.ndarray, list[tuple[int, float]]]] = {
    "pulses-mid": (equilibrium(0.008),
                   first_second(([(F, .02), (H, .03)] * 2 + [(V, .05), (H, .02)] * 2) * 4 + [(H, .04)])),
    "pulses-low": (equilibrium(0.008), first_second([(F, .02), (H, .03), (V, .05), (H, .02)] * 10)),
    "mixed": (equilibrium(0.012),
              first_second([(F, .03), (V, .04), (H, .03), (V, .04), (F, .02), (H, .04), (V, .03),
                            (F, .02), (H, .03), (V, .04)] * 4)),
    "end-stop": (np.array([Y_LO, 0.0, P0, P0, 0.0]),
                 [(F, .25), (H, .10), (V, .25), (H, .05), (F, .05), (V, .30)]),
}
INSIDE = ("pulses-mid", "pulses-low", "mixed")
#: Absolute tolerances of the Radau reference per component (y, v, p_A, p_B, z).
RADAU_ATOL = np.array([1e-11, 1e-9, 1e-4, 1e-4, 1e-12])


def radau_reference(x0: np.ndarray, segments: list[tuple[int, float]], prm: np.ndarray,
                    grid: float = GRID) -> np.ndarray:
    """Full model by scipy Radau (rtol 1e-8) with exact end stops; states on the grid.

    Valve switch times are segment boundaries. In free flight the piston follows
    ``full_rhs(stops=False)`` until a terminal event at a stop: the impact stops it
    (y = stop, v = 0). While held, only (p_A, p_B, z) are integrated (``full_rhs``
    at y = stop, v = 0) until a terminal release event, the net force turning away
    from the stop. Row 0 is x0, row k the state at t = k grid.
    """
    from scipy.integrate import solve_ivp

    y_lo, y_hi = prm[I_YMIN], prm[I_YMAX]
    buf = np.empty(5)
    x = np.array(x0, dtype=float)
    rows = [x.copy()]
    t, released, pieces = 0.0, False, 0
    for u, dur in segments:
        t_end = t + dur
        t_out = t + grid * np.arange(1, round(dur / grid) + 1)
        t_out[-1] = t_end
        while t < t_end - 1e-12:
            pieces += 1
            assert pieces < 200, "event loop does not progress"
            force = ph.net_force(x[0], x[1], x[2], x[3], x[4], prm)
            stop, side = None, 0.0
            if not released and x[0] <= y_lo and x[1] <= 0.0 and force <= 0.0:
                stop, side = y_lo, -1.0
            elif not released and x[0] >= y_hi and x[1] >= 0.0 and force >= 0.0:
                stop, side = y_hi, 1.0
            released = False
            if stop is None:
                def fun(_t, s, u=u):
                    ph.full_rhs(s, u, prm, buf, False)
                    return buf.copy()

                def hit_lo(_t, s):
                    return s[0] - y_lo

                def hit_hi(_t, s):
                    return s[0] - y_hi

                hit_lo.terminal = hit_hi.terminal = True
                hit_lo.direction, hit_hi.direction = -1.0, 1.0
                events, s0, atol = [hit_lo, hit_hi], x, RADAU_ATOL
                def unpack(s):
                    return np.array(s, dtype=float)
            else:
                def fun(_t, s, u=u, stop=stop):
                    ph.full_rhs(np.array([stop, 0.0, s[0], s[1], s[2]]), u, prm, buf)
                    return buf[2:].copy()

                def leave(_t, s, stop=stop, side=side):
                    return side * ph.net_force(stop, 0.0, s[0], s[1], s[2], prm)

                leave.terminal, leave.direction = True, -1.0
                events, s0, atol = [leave], x[2:], RADAU_ATOL[2:]
                def unpack(s, stop=stop):
                    return np.array([stop, 0.0, *s])
            t_eval = t_out[t_out > t + 1e-12]
            sol = solve_ivp(fun, (t, t_end), s0, method="Radau", rtol=1e-8, atol=atol,
                            t_eval=t_eval, events=events)
            assert sol.status >= 0, sol.message
            rows.extend(unpack(s) for s in np.asarray(sol.y).T[:len(sol.t)])
            if sol.status == 1:  # an event ended this piece
                t = next(float(te[0]) for te in sol.t_events if len(te))
                x = unpack(next(ye[0] for ye in sol.y_events if len(ye)))
                if stop is None:  # impact: inelastic stop
                    x[0] = y_lo if x[0] < 0.5 * (y_lo + y_hi) else y_hi
                    x[1] = 0.0
                else:
                    released = True
            else:
                t, x = t_end, unpack(sol.y[:, -1])
    out = np.array(rows)
    assert out.shape[0] == round(sum(d for _, d in segments) / grid) + 1
    return out


def rk4_trajectory(x0: np.ndarray, segments: list[tuple[int, float]], prm: np.ndarray,
                   dt: float = ph.DT_FULL, grid: float = GRID) -> np.ndarray:
    """Full model by ``full_advance`` (fixed-step RK4, dt); states on the grid."""
    x = np.array(x0, dtype=float)
    rows = [x.copy()]
    for u, dur in segments:
        for _ in range(round(dur / grid)):
            ph.full_advance(x, u, grid, dt, prm)
            rows.append(x.copy())
    return np.array(rows)


@functools.lru_cache(maxsize=None)
def reference(name: str) -> np.ndarray:
    x0, segments = SEQUENCES[name]
    return radau_reference(x0, segments, PRM)


# ---------------------------------------------------------------- flows and load


def test_psi_is_continuous_and_bounded() -> None:
    b, r_lam = 0.5, PARAMS.r_laminar
    for r in (b, r_lam, 1.0):
        assert ph.psi(r - 1e-12, b, r_lam) == pytest.approx(ph.psi(r + 1e-12, b, r_lam), abs=1e-9)
    assert ph.psi(0.1, b, r_lam) == 1.0 and ph.psi(1.0, b, r_lam) == 0.0
    r = np.linspace(0.0, 1.2, 2001)
    values = np.array([ph.psi(q, b, r_lam) for q in r])
    assert np.all(np.diff(values) <= 0.0) and values.min() >= 0.0 and values.max() <= 1.0


@settings(max_examples=200, deadline=None)
@given(st.floats(P0, PS), st.floats(P0 * 0.5, P0 * 1.5))
def test_flow_directions(p_a: float, p_b: float) -> None:
    assert ph.valve_flow(p_a, ph.FILL, PRM) >= 0.0
    assert ph.valve_flow(p_a, ph.VENT, PRM) <= 0.0
    assert ph.valve_flow(p_a, ph.HOLD, PRM) == 0.0
    w_b = ph.vent_flow_b(p_b, PRM)
    assert w_b > 0.0 if p_b < P0 else w_b <= 0.0


def test_flow_normalisation_and_sheet_checks() -> None:
    w_max = ph.valve_flow(P0, ph.FILL, PRM)  # choked fill
    w_min = ph.valve_flow(PS, ph.VENT, PRM)  # choked exhaust from P_S
    assert w_max - w_min == pytest.approx(PARAMS.w_span, rel=1e-12)
    assert ph.vent_flow_b(P0, PRM) == 0.0
    assert abs(ph.vent_flow_b(P0 * (1 - 1e-9), PRM) - ph.vent_flow_b(P0 * (1 + 1e-9), PRM)) < 1e-9
    # full choked fill: about 72 bar/s at y = 0 and 24 bar/s at y = 24 mm
    assert ph.chamber_a_pressure_rate(0.0, 0.0, 3e5, w_max, PRM) / 1e5 == pytest.approx(72.0, abs=0.5)
    assert ph.chamber_a_pressure_rate(0.024, 0.0, 3e5, w_max, PRM) / 1e5 == pytest.approx(24.1, abs=0.2)
    # holding pressure about 3.9-4.1 bar abs for y in 5-24 mm
    hold = [P0 + ph.clutch_load(y, PRM) / PARAMS.A_A for y in np.linspace(0.005, 0.024, 50)]
    assert 3.85e5 < min(hold) and max(hold) < 4.1e5
    # the load slope turns negative beyond about 9.2 mm
    y_peak = math.log(PARAMS.K_l * PARAMS.L_l / PARAMS.M_l) / PARAMS.L_l
    assert y_peak == pytest.approx(9.2e-3, abs=0.05e-3)
    assert ph.clutch_load(y_peak - 1e-4, PRM) < ph.clutch_load(y_peak, PRM) > ph.clutch_load(y_peak + 1e-4, PRM)


# ---------------------------------------------------------------- full model vs Radau


@pytest.mark.parametrize("name", list(SEQUENCES))
def test_full_advance_matches_radau(name: str) -> None:
    """RK4 with dt = 1e-4 (event-aware impacts) vs Radau with exact stop events."""
    x0, segments = SEQUENCES[name]
    ref = reference(name)
    err = np.abs(rk4_trajectory(x0, segments, PRM) - ref).max(axis=0)
    print(f"\n{name}: max |dy| = {err[0] * 1e6:.2e} um, |dv| = {err[1]:.1e} m/s, "
          f"|dp_A| = {err[2]:.2e} Pa, |dp_B| = {err[3]:.2e} Pa, |dz| = {err[4]:.1e} m")
    assert err[0] <= 1e-6
    assert err[2] <= 100.0 and err[3] <= 100.0
    if name == "end-stop":
        at_stop = ref[:, 0] == Y_HI
        assert at_stop.sum() > 100  # held at the upper stop for > 0.1 s
        assert np.count_nonzero(np.diff(at_stop.astype(int)) == 1) == 2  # two impacts
        assert ref[-1, 0] < 0.01  # released and vented back down
    else:
        assert Y_LO < ref[:, 0].min() and ref[:, 0].max() < Y_HI


def test_held_at_the_stops() -> None:
    x = np.array([Y_HI, 0.0, 5e5, P0, 1e-5])
    ph.full_advance(x, ph.FILL, 0.1, ph.DT_FULL, PRM)
    assert x[0] == Y_HI and x[1] == 0.0
    assert x[2] > 6.5e5 and abs(x[4]) < 1e-5 * math.exp(-0.1 * PARAMS.K_z / PARAMS.F_C * PARAMS.sigma_full) * 1.01
    x = np.array([Y_LO, 0.0, P0, P0, 0.0])
    ph.full_advance(x, ph.VENT, 0.1, ph.DT_FULL, PRM)
    assert x.tolist() == [Y_LO, 0.0, P0, P0, 0.0]
    x = np.array([Y_HI, 0.0, 3.0e5, P0, 0.0])  # below the holding pressure (3.78 bar): released
    ph.full_advance(x, ph.HOLD, 0.05, ph.DT_FULL, PRM)
    assert x[0] < Y_HI - 1e-3


# ---------------------------------------------------------------- 3rd-order model


def _horizon(y: float, v: float, p_a: float, us: np.ndarray, n_sub: int) -> np.ndarray:
    out = np.empty((len(us), 3))
    for k, u in enumerate(us):
        y, v, p_a = ph.simplified_step(y, v, p_a, int(u), 0.01, n_sub, PRM)
        out[k] = y, v, p_a
    return out


def test_simplified_step_converges_on_the_design_box() -> None:
    """20 vs 40 sub-steps per Ts over N = 10 steps from 1000 random states of the box."""
    rng = np.random.default_rng(20240601)
    n = 1000
    e = rng.uniform(-0.005, 0.005, n)
    r = rng.uniform(0.0001, 0.024, n)
    v = rng.uniform(-0.05, 0.15, n)
    p_a = rng.uniform(P0, PS, n)
    us = rng.integers(1, 4, size=(n, 10))
    dy, dp = np.empty(n), np.empty(n)
    for i in range(n):
        a = _horizon(r[i] - e[i], v[i], p_a[i], us[i], 20)
        b = _horizon(r[i] - e[i], v[i], p_a[i], us[i], 40)
        dy[i], dp[i] = np.abs(a - b).max(axis=0)[[0, 2]]
    q = [0.5, 0.95, 0.99, 1.0]
    print("\nhalving: dy [um] q50/q95/q99/max =", np.round(np.quantile(dy, q) * 1e6, 3),
          " dp_A [Pa] =", np.round(np.quantile(dp, q), 2))
    assert np.mean((dy < 1e-6) & (dp < 100.0)) >= 0.95
    assert dy.max() < 20e-6 and dp.max() < 2000.0


def _simplified_vs_full(name: str, prm: np.ndarray) -> np.ndarray:
    """|simplified - full| of (y, v, p_A) at every Ts along a sequence (same x0)."""
    x0, segments = SEQUENCES[name]
    x = x0.copy()
    s = (x0[0], x0[1], x0[2])
    diff = []
    for u, dur in segments:
        for _ in range(round(dur / 0.01)):
            ph.full_advance(x, u, 0.01, ph.DT_FULL, prm)
            s = ph.simplified_step(s[0], s[1], s[2], u, 0.01, 20, prm)
            diff.append(np.abs(np.array(s) - x[:3]))
    return np.array(diff)


@pytest.mark.parametrize("name", INSIDE)
def test_simplified_model_agrees_with_full_model(name: str) -> None:
    """Open loop over 1 s away from the stops: the 3rd-order model stays within 0.6 mm.

    Measured 0.36 / 0.48 / 0.42 mm (p_A within 4.7 kPa) for the three sequences. The
    gap is the model reduction, not numerics: LuGre presliding (z up to F_C/K_z =
    0.1 mm) and the static friction differ at each velocity reversal, and the
    chamber B back-pressure (up to 3.7 kPa, ~40 N) is absent from (26). With F_C
    lowered to 20 N and chamber B vented 100x better, the gap shrinks below 0.1 mm.
    """
    d = _simplified_vs_full(name, PRM)
    print(f"\n{name}: simplified vs full max |dy| = {d[:, 0].max() * 1e3:.3f} mm, "
          f"|dv| = {d[:, 1].max():.3f} m/s, |dp_A| = {d[:, 2].max():.0f} Pa")
    assert d[:, 0].max() < 0.6e-3
    assert d[:, 2].max() < 6e3
    reduced = PARAMS.replace(F_C=20.0, C_r=100 * PARAMS.C_r).as_array()
    d = _simplified_vs_full(name, reduced)
    print(f"{name}: (F_C = 20 N, C_r x 100) max |dy| = {d[:, 0].max() * 1e3:.3f} mm")
    assert d[:, 0].max() < 0.1e-3


def test_lugre_steady_state_is_the_static_friction() -> None:
    """zdot = 0 gives K_z z = F_C v/|v|_q, so f_f = f_f*(v) with sigma = sigma_full."""
    prm = PARAMS.replace(sigma_mpc=PARAMS.sigma_full).as_array()
    for v in np.linspace(-0.2, 0.2, 81):
        z_ss = PARAMS.F_C * v / (PARAMS.K_z * math.hypot(v, PARAMS.sigma_full))
        f_f, zdot = ph.lugre(v, z_ss, PRM)
        assert zdot == pytest.approx(0.0, abs=1e-15)
        assert f_f == pytest.approx(ph.static_friction(v, prm), rel=1e-12, abs=1e-9)


def test_full_model_reduces_to_the_simplified_model() -> None:
    """(17)-(18) with p_B = P_0, z at steady state and sigma_full = sigma_mpc are (25)-(27)."""
    p = PARAMS.replace(sigma_full=PARAMS.sigma_mpc)
    prm = p.as_array()
    rng = np.random.default_rng(7)
    out = np.empty(5)
    for _ in range(300):
        y, v, p_a, u = rng.uniform(0.001, 0.029), rng.uniform(-0.2, 0.2), rng.uniform(P0, PS), int(rng.integers(1, 4))
        z_ss = p.F_C * v / (p.K_z * math.hypot(v, p.sigma_full))
        ph.full_rhs(np.array([y, v, p_a, P0, z_ss]), u, prm, out)
        dy, dv, dp = ph.simplified_rhs(y, v, p_a, u, prm)
        assert out[0] == dy
        assert out[1] == pytest.approx(dv, rel=1e-9, abs=1e-9)
        assert out[2] == pytest.approx(dp, rel=1e-12)
        assert out[4] == pytest.approx(0.0, abs=1e-12)


# ---------------------------------------------------------------- compiled vs plain Python

_SAME_CODE = """
import json, numpy as np
from plant_emulator import physics as ph, _jit
from plant_emulator.params import ClutchParams
prm = ClutchParams().as_array()
rows = []
x = np.array([0.0, 0.0, prm[3], prm[3], 0.0])
for u, d in [(3, .25), (2, .1), (1, .25), (2, .05), (3, .05), (1, .3)]:
    ph.full_advance(x, u, d, ph.DT_FULL, prm)
    rows.append(x.tolist())
rng = np.random.default_rng(3)
for _ in range(50):
    rows.append(list(ph.simplified_step(rng.uniform(-0.004, 0.028), rng.uniform(-0.05, 0.15),
                                        rng.uniform(prm[3], prm[4]), int(rng.integers(1, 4)), 0.01, 20, prm)))
RESULT = json.dumps({"jit": _jit.HAVE_NUMBA, "compiled": hasattr(ph.full_advance, "py_func"),
                     "rows": [[float(v).hex() for v in r] for r in rows]})
"""


def test_compiled_equals_plain_python() -> None:
    pytest.importorskip("numba")
    env = dict(os.environ, QEMPC_NO_JIT="1")
    proc = subprocess.run([sys.executable, "-c", _SAME_CODE + "print(RESULT)"], env=env,
                          capture_output=True, text=True, check=True, timeout=300)
    plain = json.loads(proc.stdout)
    namespace: dict = {}
    exec(_SAME_CODE, namespace)
    compiled = json.loads(namespace["RESULT"])
    assert compiled["jit"] and compiled["compiled"]
    assert not plain["jit"] and not plain["compiled"]
    assert plain["rows"] == compiled["rows"]  # bit for bit


def test_valve_values_are_the_dbc_choices() -> None:
    """VENT, HOLD, FILL come from the CAN contract and stay plain ints (numba constants)."""
    import dbc

    assert {"VENT": ph.VENT, "HOLD": ph.HOLD, "FILL": ph.FILL} == dbc.choices("ValveCommand", "ValveState")
    assert all(type(u) is int for u in (ph.VENT, ph.HOLD, ph.FILL))
    assert ph.valve_flow(P0, ph.FILL, PRM) > 0.0 > ph.valve_flow(2 * P0, ph.VENT, PRM)
    assert ph.valve_flow(2 * P0, ph.HOLD, PRM) == 0.0
