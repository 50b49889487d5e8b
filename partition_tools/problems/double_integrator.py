"""A quantized double integrator: the small instance whose solution brute force can check.

Model (exact discretization): y+ = y + Ts v + Ts^2 g u / 2, v+ = v + Ts g u with
g = ``[plant] gain``; x~ = [e, v], y_0 = r - e with the fixed ``reference`` r.
Cost: sum_k [Q (y_k - r)^2 + R u_k^2] + P (y_N - r)^2; y_min <= y_k <= y_max
(k = 1..N), optional ``delta`` (6).
"""
from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..problem import (Problem, ProblemTables, make_problem, module_kernels, read_box, read_common_keys,
                       read_problem_tables)

__all__ = ["NAME", "DOUBLE_INTEGRATOR_CONFIG", "double_integrator_problem", "from_tables"]

NAME = "double_integrator"
PARAM_NAMES = ("e", "v")
PARAM_UNITS = ("m", "m/s")
STATE_NAMES = ("y", "v")

# theta layout: [Ts, gain, Q, R, P, reference]
_D_TS, _D_GAIN, _D_Q, _D_R, _D_P, _D_REF = range(6)

#: A ready-made config of the small instance (same TOML layout as the clutch file).
DOUBLE_INTEGRATOR_CONFIG: dict = {
    "plant": {"gain": 1.0},
    "problem": {
        "name": "double_integrator", "Ts": 0.2, "horizon": 7, "levels": [-1, 0, 1],
        "Q": 1.0, "R": 0.1, "P": 2.0, "y_min": -1.0, "y_max": 1.0, "reference": 0.0,
        "box_lo": [-1.0, -1.0], "box_hi": [1.0, 1.0],
    },
}


# -- the kernels (signatures: partition_tools.problem.SIG_*) ---------------------

def init(xt, theta, s):
    """s_0 = [r - e, v]."""
    s[0] = theta[_D_REF] - xt[0]  # y_0 = r - e
    s[1] = xt[1]


def step(s, u, theta, s_out):
    """Exact discretization of y'' = g u over Ts."""
    ts = theta[_D_TS]
    a = theta[_D_GAIN] * u
    s_out[0] = s[0] + ts * s[1] + 0.5 * ts * ts * a
    s_out[1] = s[1] + ts * a


def stage_state(s, xt, theta):
    """Q (y - r)^2."""
    e = s[0] - theta[_D_REF]
    return theta[_D_Q] * e * e


def stage_input(s, u, xt, theta):
    """R u^2."""
    return theta[_D_R] * float(u) * float(u)


def terminal(s, xt, theta):
    """P (y_N - r)^2."""
    e = s[0] - theta[_D_REF]
    return theta[_D_P] * e * e


def output(s, theta):
    """y."""
    return s[0]


def reference(xt, theta):
    """The fixed reference r."""
    return theta[_D_REF]


def from_tables(tables: ProblemTables) -> Problem:
    """The double integrator of already read tables (see :func:`double_integrator_problem`).

    :raises PartitionConfigError: for a bad ``[plant]`` or ``[problem]`` key (named), e.g. a name
        other than ``double_integrator``.
    """
    pt = tables.plant_table()
    plant = {"gain": pt.number("gain", 1.0, lo=0.0, lo_open=True)}
    pt.finish()
    t = tables.problem
    name = t.string("name")
    if name != NAME:
        raise t.err("name", f"double_integrator_problem needs name = \"double_integrator\", got {name!r}")
    spec: dict[str, Any] = {"name": name}
    spec.update(read_common_keys(t))
    spec["reference"] = t.number("reference", 0.0)
    lo, hi = read_box(t, PARAM_NAMES)
    spec["box_lo"] = lo.tolist()
    spec["box_hi"] = hi.tolist()
    theta = np.array([spec["Ts"], plant["gain"], spec["Q"], spec["R"], spec["P"], spec["reference"]],
                     dtype=np.float64)
    return make_problem(tables, spec, plant, param_names=PARAM_NAMES, param_units=PARAM_UNITS,
                        state_names=STATE_NAMES, theta=theta, kernels=module_kernels(__name__),
                        description="quantized double integrator (test instance)")


def double_integrator_problem(config: str | os.PathLike | Mapping[str, Any] | None = None) -> Problem:
    """The small instance from a config (path or parsed dict); ``None``: :data:`DOUBLE_INTEGRATOR_CONFIG`.

    :raises PartitionConfigError: for a config that cannot be read or a bad key (named).
    """
    return from_tables(read_problem_tables(DOUBLE_INTEGRATOR_CONFIG if config is None else config))
