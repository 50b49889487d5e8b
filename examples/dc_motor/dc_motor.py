"""A DC servo motor behind an H-bridge with three levels: a user-defined qempc problem.

Design model (armature inductance neglected, viscous friction in the time constant)::

    theta' = omega
    omega' = (omega_max u - omega) / tau,     u in {-1 (reverse), 0 (coast/brake), +1 (forward)}

which is linear for a held u, so ``step`` integrates it exactly over Ts. Parameter vector
x~ = [e, omega, r] with e = r - theta (the error, so "on target" is one plane for the k-d
tree whatever r is); model state s = [theta, omega]; output y = theta.

Cost ``sum_k [Q (theta_k - r)^2 + Qw omega_k^2 + R u_k^2] + P (theta_N - r)^2`` with the
constraint ``y_min <= theta_k <= y_max`` (k = 1..N), the end stops of the driven axis.

The plant the closed loop runs on (:func:`plant`, ``simulate --model plant``) adds what the
design model leaves out: the armature current (inductance ``L_a``, resistance ``R_a``) and a
Coulomb friction torque ``T_c``; state [theta, omega, i].

Point a config at this module with ``[problem] model = "dc_motor:problem"``; the TOML's
directory is searched for ``dc_motor.py`` (see ``README.md``).
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from partition_tools.problem import (PlantModel, Problem, ProblemTables, make_problem, module_kernels, read_box,
                                     read_common_keys)

NAME = "dc_motor"
PARAM_NAMES = ("e", "omega", "r")
PARAM_UNITS = ("rad", "rad/s", "rad")
STATE_NAMES = ("theta", "omega")
PLANT_STATE_NAMES = ("theta", "omega", "i")

# theta layout: [Ts, tau, omega_max, Q, Qw, R, P]
_TS, _TAU, _WMAX, _Q, _QW, _R, _P = range(7)


# -- the kernels (signatures: partition_tools.problem.SIG_*) ---------------------

def init(xt, theta, s):
    """s_0 = [theta, omega] = [r - e, omega]."""
    s[0] = xt[2] - xt[0]
    s[1] = xt[1]


def step(s, u, theta, s_out):
    """Exact solution over Ts with the level value u held."""
    ts, tau = theta[_TS], theta[_TAU]
    w_ss = theta[_WMAX] * float(u)
    a = math.exp(-ts / tau)
    dw = s[1] - w_ss
    s_out[0] = s[0] + w_ss * ts + dw * tau * (1.0 - a)
    s_out[1] = w_ss + dw * a


def stage_state(s, xt, theta):
    """Q (theta - r)^2 + Qw omega^2."""
    e = s[0] - xt[2]
    return theta[_Q] * e * e + theta[_QW] * s[1] * s[1]


def stage_input(s, u, xt, theta):
    """R u^2."""
    return theta[_R] * float(u) * float(u)


def terminal(s, xt, theta):
    """P (theta_N - r)^2."""
    e = s[0] - xt[2]
    return theta[_P] * e * e


def output(s, theta):
    """y = theta."""
    return s[0]


def reference(xt, theta):
    """r (used only by the optional terminal constraint ``delta``)."""
    return xt[2]


# -- closed-loop simulation hooks ----------------------------------------------------

def parameters(s: np.ndarray, t: float, ref) -> np.ndarray:
    """x~ = [r - theta, omega, r] from the measured state and the reference profile."""
    r = ref(t)
    return np.array([r - s[0], s[1], r])


def plant(prm: dict[str, Any]) -> PlantModel:
    """The motor with armature current and Coulomb friction (state [theta, omega, i])."""
    wmax, tau = prm["omega_max"], prm["tau"]
    la, ra, tc = prm["L_a"], prm["R_a"], prm["T_c"]
    # per unit: i = 1 is the stall current at full voltage, the back-EMF is omega / omega_max of
    # the supply; with i at its steady state (u - omega / omega_max) this is the design model
    k_e = 1.0 / wmax
    n_sub = max(1, int(math.ceil(prm["Ts"] / (0.1 * la / ra))))

    def initial(s0: np.ndarray) -> np.ndarray:
        return np.array([s0[0], s0[1], -s0[1] / wmax])      # the current of u = 0 at this speed

    def advance(x: np.ndarray, u: int, duration: float) -> np.ndarray:
        th, w, i = (float(v) for v in x)
        h = duration / n_sub
        friction = tc * wmax / tau      # Coulomb deceleration [rad/s^2]
        for _ in range(n_sub):          # semi-implicit Euler: the current, then the speed
            i += h * (float(u) - k_e * w - i) * ra / la
            drive = wmax * i / tau
            if w == 0.0 and abs(drive) <= friction:     # sticking
                w_new = 0.0
            else:
                w_new = w + h * (drive - math.copysign(friction, w if w != 0.0 else drive))
                if w != 0.0 and w_new * w < 0.0:        # friction stops the shaft, never reverses it
                    w_new = 0.0
            th += h * 0.5 * (w + w_new)
            w = w_new
        return np.array([th, w, i])

    def measure(x: np.ndarray) -> np.ndarray:
        return np.array([x[0], x[1]])

    return PlantModel(PLANT_STATE_NAMES, initial, advance, measure,
                      description="armature current (L_a, R_a) and Coulomb friction T_c")


# -- the factory named by [problem] model = "dc_motor:problem" --------------------

def problem(tables: ProblemTables) -> Problem:
    """The motor problem of the ``[plant]`` and ``[problem]`` tables (read strictly)."""
    pt = tables.plant_table()
    prm: dict[str, Any] = {
        "tau": pt.number("tau", lo=0.0, lo_open=True),              # mechanical time constant [s]
        "omega_max": pt.number("omega_max", lo=0.0, lo_open=True),  # no-load speed at full voltage [rad/s]
        "L_a": pt.number("L_a", lo=0.0, lo_open=True),              # armature inductance [H] (plant only)
        "R_a": pt.number("R_a", lo=0.0, lo_open=True),              # armature resistance [Ohm] (plant only)
        "T_c": pt.number("T_c", 0.0, lo=0.0, hi=1.0, hi_open=True),  # Coulomb friction, per unit of stall torque
    }
    pt.finish()
    t = tables.problem
    spec: dict[str, Any] = {"name": NAME}
    spec.update(read_common_keys(t))
    if spec["levels"] != [-1, 0, 1]:
        raise t.err("levels", f"the H-bridge has three levels: levels must be [-1, 0, 1], got {spec['levels']}")
    spec["Qw"] = t.number("Qw", 0.0, lo=0.0)
    lo, hi = read_box(t, PARAM_NAMES)
    spec["box_lo"] = lo.tolist()
    spec["box_hi"] = hi.tolist()
    theta = np.array([spec["Ts"], prm["tau"], prm["omega_max"], spec["Q"], spec["Qw"], spec["R"], spec["P"]],
                     dtype=np.float64)
    return make_problem(tables, spec, prm, param_names=PARAM_NAMES, param_units=PARAM_UNITS,
                        state_names=STATE_NAMES, theta=theta, kernels=module_kernels(__name__),
                        description="DC servo motor, 3-level H-bridge (examples/dc_motor)",
                        parameter_map=parameters, plant_model=plant({**prm, "Ts": spec["Ts"]}))
