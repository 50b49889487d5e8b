"""A water tank with an on/off inlet pump: a user-defined qempc problem (no package change).

Plant (Torricelli outflow through an orifice)::

    A h' = q_pump u - a sqrt(2 g h),   u in {0 (pump off), 1 (pump on)}

integrated over one sampling period Ts with ``substeps`` explicit RK4 steps
(h is clipped at 0 inside the square root). Parameter vector x~ = [h, r]
(current level, reference level); model state s = [h]; output y = h.

Cost ``sum_k [Q (h_k - r)^2 + R u_k^2] + P (h_N - r)^2``; constraint
``y_min <= h_k <= y_max`` (k = 1..N).

Point a config at this module with ``[problem] model = "tank:problem"``; the
TOML's directory is searched for ``tank.py`` (see ``README.md``).
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from partition_tools.problem import Problem, ProblemTables, make_problem, module_kernels, read_box, read_common_keys

NAME = "tank"
PARAM_NAMES = ("h", "r")
PARAM_UNITS = ("m", "m")
STATE_NAMES = ("h",)

# theta layout: [Ts, A, a, q_pump, g, Q, R, P, substeps]
_TS, _AREA, _ORIF, _QP, _G, _Q, _R, _P, _NSUB = range(9)


# -- the kernels (signatures: partition_tools.problem.SIG_*) ---------------------

def _rate(h, u, theta):
    """dh/dt at level h with pump command u."""
    hp = h if h > 0.0 else 0.0
    return (theta[_QP] * u - theta[_ORIF] * math.sqrt(2.0 * theta[_G] * hp)) / theta[_AREA]


def init(xt, theta, s):
    """s_0 = [h]."""
    s[0] = xt[0]


def step(s, u, theta, s_out):
    """RK4 over Ts in ``substeps`` steps (pump command held)."""
    n = int(theta[_NSUB])
    dt = theta[_TS] / n
    uf = float(u)
    h = s[0]
    for _ in range(n):
        hp = h if h > 0.0 else 0.0
        k1 = (theta[_QP] * uf - theta[_ORIF] * math.sqrt(2.0 * theta[_G] * hp)) / theta[_AREA]
        h2 = h + 0.5 * dt * k1
        h2 = h2 if h2 > 0.0 else 0.0
        k2 = (theta[_QP] * uf - theta[_ORIF] * math.sqrt(2.0 * theta[_G] * h2)) / theta[_AREA]
        h3 = h + 0.5 * dt * k2
        h3 = h3 if h3 > 0.0 else 0.0
        k3 = (theta[_QP] * uf - theta[_ORIF] * math.sqrt(2.0 * theta[_G] * h3)) / theta[_AREA]
        h4 = h + dt * k3
        h4 = h4 if h4 > 0.0 else 0.0
        k4 = (theta[_QP] * uf - theta[_ORIF] * math.sqrt(2.0 * theta[_G] * h4)) / theta[_AREA]
        h = h + dt * (k1 + 2.0 * k2 + 2.0 * k3 + k4) / 6.0
    s_out[0] = h


def stage_state(s, xt, theta):
    """Q (h - r)^2."""
    e = s[0] - xt[1]
    return theta[_Q] * e * e


def stage_input(s, u, xt, theta):
    """R u^2."""
    return theta[_R] * float(u) * float(u)


def terminal(s, xt, theta):
    """P (h_N - r)^2."""
    e = s[0] - xt[1]
    return theta[_P] * e * e


def output(s, theta):
    """y = h."""
    return s[0]


def reference(xt, theta):
    """r (used only by the optional terminal constraint ``delta``)."""
    return xt[1]


# -- the factory named by [problem] model = "tank:problem" -------------------------

def problem(tables: ProblemTables) -> Problem:
    """The tank problem of the ``[plant]`` and ``[problem]`` tables (read strictly)."""
    pt = tables.plant_table()
    plant: dict[str, Any] = {
        "A": pt.number("A", lo=0.0, lo_open=True),  # tank cross-section [m^2]
        "a": pt.number("a", lo=0.0, lo_open=True),  # orifice area [m^2]
        "q_pump": pt.number("q_pump", lo=0.0, lo_open=True),  # pump flow when on [m^3/s]
        "g": pt.number("g", 9.81, lo=0.0, lo_open=True),
        "substeps": pt.integer("substeps", 10, lo=1),
    }
    pt.finish()
    t = tables.problem
    spec: dict[str, Any] = {"name": NAME}
    spec.update(read_common_keys(t))
    if spec["levels"] != [0, 1]:
        raise t.err("levels", f"the tank pump is on/off: levels must be [0, 1], got {spec['levels']}")
    if spec["y_min"] < 0.0:
        raise t.err("y_min", "a level cannot be negative")
    lo, hi = read_box(t, PARAM_NAMES)
    spec["box_lo"] = lo.tolist()
    spec["box_hi"] = hi.tolist()
    theta = np.array([spec["Ts"], plant["A"], plant["a"], plant["q_pump"], plant["g"],
                      spec["Q"], spec["R"], spec["P"], float(plant["substeps"])], dtype=np.float64)
    return make_problem(tables, spec, plant, param_names=PARAM_NAMES, param_units=PARAM_UNITS,
                        state_names=STATE_NAMES, theta=theta, kernels=module_kernels(__name__),
                        description="water tank, on/off inlet pump, orifice outflow (examples/tank)")
