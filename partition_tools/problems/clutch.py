"""The clutch problem of paper section 4.2 (cost (28), constraints (29)).

Model: the 3rd-order model (25)-(27) of :mod:`plant_emulator.physics`
(``simplified_step``), x~ = [e, v, p_A, r], y_0 = r - e, model state
s = [y, v, p_A]. The kernels below are the problem's model and cost; the
online MINLP (:mod:`partition_tools.minlp_controller`) evaluates the same
Python functions on CasADi symbols.

Reference preview (``[problem] preview = "linear"`` or ``"step"``, issue 20; default
``"none"``, the paper's constant reference): x~ = [e, v, p_A, r, r_N] with r_N the
reference L = ``preview_samples`` samples ahead, the model state counts the samples,
s = [y, v, p_A, k]. Stage k of cost (28) is charged against
r_k = r + (r_N - r) phi_k (:func:`runtime.config.preview_shape`: ``linear`` moves from
r to r_N over the first L samples, ``step`` jumps at sample L), the terminal cost and
constraint (6) against r_N (phi_N = 1; the ``preview_*`` kernels). With r_N = r every
cost term is the constant-reference one.
"""
from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from plant_emulator.errors import ParameterError
from plant_emulator.params import I_KL as _I_KL, I_LL as _I_LL, I_ML as _I_ML, N_PARAMS, ClutchParams
from plant_emulator.nodeconfig import NodeConfig
from plant_emulator.physics import FILL, HOLD, VENT, full_advance, holding_pressure, simplified_step, valve_flow
from qempc import paths
from runtime.config import (TRAJECTORY, TS_MAX, parameter_names, preview_shape, read_common_keys, read_e_sat,
                            read_preview, read_preview_box, read_preview_samples_of)
from runtime.coordinates import AxisOffset

from ..errors import PartitionConfigError
from ..problem import (Kernels, PlantModel, Problem, ProblemTables, compile_kernels, make_problem,
                       module_kernels, read_problem_tables)

__all__ = ["NAME", "clutch_problem", "from_tables", "PARAM_NAMES", "PARAM_UNITS", "STATE_NAMES",
           "PREVIEW_PARAM_NAMES", "PREVIEW_PARAM_UNITS", "PREVIEW_STATE_NAMES", "preview_kernels"]

NAME = "clutch"
PARAM_NAMES = ("e", "v", "p_A", "r")
PARAM_UNITS = ("m", "m/s", "Pa", "m")
STATE_NAMES = ("y", "v", "p_A")

#: x~ and model state with reference preview (``[problem] preview``)
PREVIEW_PARAM_NAMES = parameter_names("linear")
PREVIEW_PARAM_UNITS = PARAM_UNITS + ("m",)
PREVIEW_STATE_NAMES = STATE_NAMES + ("k",)

# theta layout of the clutch kernels: [Ts, n_sub, Q, R, P, w_span, prm...]
_C_TS, _C_NSUB, _C_Q, _C_R, _C_P, _C_WSPAN, _C_PRM = range(7)
# theta layout of the preview kernels: [Ts, n_sub, Q, R, P, w_span, N, r_min, prm..., phi_0..phi_N]
_C_N, _C_RMIN, _P_PRM = 6, 7, 8
_P_PHI = _P_PRM + N_PARAMS


# -- the kernels (signatures: partition_tools.problem.SIG_*) ---------------------
def init(xt, theta, s):
    """s_0 = [y_0, v, p_A] with y_0 = r - e."""
    s[0] = xt[3] - xt[0]  # y_0 = r - e
    s[1] = xt[1]
    s[2] = xt[2]


def step(s, u, theta, s_out):
    """One sample of the 3rd-order model (25)-(27)."""
    y, v, p = simplified_step(s[0], s[1], s[2], u, theta[_C_TS], int(theta[_C_NSUB]), theta[_C_PRM:])
    s_out[0] = y
    s_out[1] = v
    s_out[2] = p


def stage_state(s, xt, theta):
    """Q ((y - r) / r)^2."""
    r = xt[3]
    e = (s[0] - r) / r
    return theta[_C_Q] * e * e


def stage_input(s, u, xt, theta):
    """R (w_v(p_A, u) / w_span)^2."""
    w = valve_flow(s[2], u, theta[_C_PRM:]) / theta[_C_WSPAN]
    return theta[_C_R] * w * w


def terminal(s, xt, theta):
    """P ((y_N - r) / r)^2."""
    r = xt[3]
    e = (s[0] - r) / r
    return theta[_C_P] * e * e


def output(s, theta):
    """y."""
    return s[0]


def reference(xt, theta):
    """r (the last entry of x~)."""
    return xt[3]


# -- the preview kernels (preview = "linear" | "step"; s = [y, v, p_A, k]) --------
def preview_init(xt, theta, s):
    """s_0 = [r - e, v, p_A, 0] (the last entry counts the samples)."""
    s[0] = xt[3] - xt[0]
    s[1] = xt[1]
    s[2] = xt[2]
    s[3] = 0.0


def preview_step(s, u, theta, s_out):
    """One sample of the 3rd-order model (25)-(27); k + 1."""
    y, v, p = simplified_step(s[0], s[1], s[2], u, theta[_C_TS], int(theta[_C_NSUB]), theta[_P_PRM:])
    s_out[0] = y
    s_out[1] = v
    s_out[2] = p
    s_out[3] = s[3] + 1.0


def preview_stage_state(s, xt, theta):
    """Q ((y_k - r_k) / r_k)^2, r_k = r + (r_N - r) phi_k (phi: :func:`runtime.config.preview_shape`)."""
    r = max(xt[3] + xt[4] * theta[_P_PHI + int(s[3])], theta[_C_RMIN])
    e = (s[0] - r) / r
    return theta[_C_Q] * e * e


def preview_stage_input(s, u, xt, theta):
    """R (w_v(p_A, u) / w_span)^2."""
    w = valve_flow(s[2], u, theta[_P_PRM:]) / theta[_C_WSPAN]
    return theta[_C_R] * w * w


def preview_terminal(s, xt, theta):
    """P ((y_N - r_N) / r_N)^2 with r_N the reference of stage N (phi_N)."""
    r = max(xt[3] + xt[4] * theta[_P_PHI + int(theta[_C_N])], theta[_C_RMIN])
    e = (s[0] - r) / r
    return theta[_C_P] * e * e


def preview_reference(xt, theta):
    """The reference of stage N, for the terminal constraint (6)."""
    return max(xt[3] + xt[4] * theta[_P_PHI + int(theta[_C_N])], theta[_C_RMIN])


@functools.cache
def preview_kernels() -> Kernels:
    """The compiled ``preview_*`` kernels (with :func:`output`), once per process."""
    return compile_kernels(init=preview_init, step=preview_step, stage_state=preview_stage_state,
                           stage_input=preview_stage_input, terminal=preview_terminal, output=output,
                           reference=preview_reference)


# -- the trajectory kernels (preview = "trajectory"; x~ = [e, v, p_A, r, dr_1..dr_N]) --
def trajectory_stage_state(s, xt, theta):
    """Q ((y_k - r_k) / r_k)^2, r_k = r + dr_k (r_0 = r)."""
    k = int(s[3])
    r = xt[3]
    if k >= 1:
        r += xt[3 + k]
    r = max(r, theta[_C_RMIN])
    e = (s[0] - r) / r
    return theta[_C_Q] * e * e


def trajectory_terminal(s, xt, theta):
    """P ((y_N - r_N) / r_N)^2, r_N = r + dr_N."""
    r = max(xt[3] + xt[3 + int(theta[_C_N])], theta[_C_RMIN])
    e = (s[0] - r) / r
    return theta[_C_P] * e * e


def trajectory_reference(xt, theta):
    """r_N = r + dr_N, for the terminal constraint (6)."""
    return max(xt[3] + xt[3 + int(theta[_C_N])], theta[_C_RMIN])


@functools.cache
def trajectory_kernels() -> Kernels:
    """The compiled trajectory kernels (model and input cost those of the preview kernels)."""
    return compile_kernels(init=preview_init, step=preview_step, stage_state=trajectory_stage_state,
                           stage_input=preview_stage_input, terminal=trajectory_terminal, output=output,
                           reference=trajectory_reference)


def _plant(tables: ProblemTables) -> ClutchParams:
    try:
        return ClutchParams.from_table(tables.plant_table())
    except ParameterError as exc:  # names the file and [plant] already
        raise PartitionConfigError(str(exc)) from exc


def _clutch_box(t, e_sat: float, names: tuple = PARAM_NAMES,
                horizon: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """box_lo / box_hi of x~ (``names``) with the clutch's own conditions (r > 0 and, with
    preview, r_N > 0; p_A > 0, |e| <= e_sat); a trajectory preview's box has 5 entries, the last
    for every dr_k (:func:`runtime.config.read_preview_box`)."""
    trajectory = len(names) > 5
    given = 5 if trajectory else len(names)
    for key in ("box_lo", "box_hi"):  # with preview: say why there are 5 entries
        value = t.data.get(key)
        if len(names) > 4 and isinstance(value, (list, tuple)) and len(value) != given:
            what = ("the last for every dr_k = r(t + k Ts) - r" if trajectory else "dr = r_N - r")
            raise t.err(key, f"expected {given} entries, [e, v, p_A, r, dr] (preview = "
                             f"{t.data.get('preview')!r} adds {what}), got {len(value)}")
    lo, hi = read_preview_box(t, TRAJECTORY if trajectory else t.data.get("preview", "none"), horizon)
    if lo[3] <= 0.0:
        raise t.err("box_lo", f"entry 3 (r) must be > 0 (cost (28) divides by r), got {lo[3]!r}")
    if lo[2] <= 0.0:
        raise t.err("box_lo", f"entry 2 (p_A) must be > 0 Pa, got {lo[2]!r}")
    if lo[0] < -e_sat or hi[0] > e_sat:
        raise t.err("box_lo" if lo[0] < -e_sat else "box_hi",
                    f"entry 0 (e) must lie in [-e_sat, e_sat] = +-{e_sat}, eq. (30)")
    return lo, hi


def _holding_pressure_range(y_lo: float, y_hi: float, prm: np.ndarray) -> tuple[float, float]:
    """min and max of p_eq(y) over [y_lo, y_hi] (f_l has one maximum, at ln(K_l L_l / M_l) / L_l)."""
    ys = [y_lo, y_hi]
    k_l, l_l, m_l = prm[_I_KL], prm[_I_LL], prm[_I_ML]
    if m_l > 0.0 and k_l * l_l > m_l:
        y_star = float(np.log(k_l * l_l / m_l) / l_l)
        if y_lo < y_star < y_hi:
            ys.append(y_star)
    values = [holding_pressure(y, prm) for y in ys]
    return min(values), max(values)


def operating_tube(prm: np.ndarray, lo: np.ndarray, hi: np.ndarray, width: tuple) -> bool:
    """Whether the box [lo, hi] of x~ = [e, v, p_A, r] (or [e, v, p_A, r, r_N]) meets the operating tube
    |e| <= width[0], |v| <= width[1], |p_A - p_eq(r - e)| <= width[2], where the closed loop
    spends its time near the reference (p_eq: :func:`plant_emulator.physics.holding_pressure`).
    Entries past r (r_N) are not constrained."""
    w_e, w_v, w_p = (float(w) for w in width)
    if lo[0] > w_e or hi[0] < -w_e or lo[1] > w_v or hi[1] < -w_v:
        return False
    p_min, p_max = _holding_pressure_range(lo[3] - hi[0], hi[3] - lo[0], prm)
    return lo[2] <= p_max + w_p and hi[2] >= p_min - w_p


#: knot intervals of the holding-pressure curve of :func:`holding_pressure_coordinates`
HOLDING_KNOTS = 256


def holding_pressure_coordinates(prm: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> AxisOffset:
    """Partition coordinates [e, v, dp_A, r(, r_N)] with dp_A = p_A - p_eq(r - e): the chamber pressure
    above the one that holds the piston at rest (:func:`plant_emulator.physics.holding_pressure`),
    p_eq piecewise linear through :data:`HOLDING_KNOTS` uniform intervals of y = r - e from 0 to
    the largest y of the box X [lo, hi] (constant beyond). The operating tube is dp_A near 0.
    Parameters past r (r_N) keep their values (weight 0)."""
    y_hi = float(hi[3] - lo[0])
    weights = [-1.0, 0.0, 0.0, 1.0] + [0.0] * (len(lo) - 4)
    dt = y_hi / HOLDING_KNOTS
    values = [holding_pressure(i * dt, prm) for i in range(HOLDING_KNOTS + 1)]
    return AxisOffset(axis=2, weights=weights, t0=0.0, dt=dt, values=values, name="dp_A",
                      unit="Pa", description="p_A - p_eq(r - e)")


# -- the closed-loop simulation hooks (partition_tools.simulate) -------------------
#: internal step of the 5th-order model [s], the plant emulator's (``NodeConfig.dt``)
FULL_DT = NodeConfig.dt
#: the 5th-order plant state of :func:`plant_model`
PLANT_STATE_NAMES = ("y", "v", "p_A", "p_B", "z", "valve")


def _plant_initial(p_0: float, s0: np.ndarray) -> np.ndarray:
    """[y, v, p_A] -> [y, v, p_A, p_B = P_0, z = 0, valve HOLD]."""
    return np.array([s0[0], s0[1], s0[2], p_0, 0.0, float(HOLD)])


def _plant_advance(prm: np.ndarray, delay: float, x: np.ndarray, u: int, duration: float) -> np.ndarray:
    """The full model (16)-(24) over ``duration``; a new valve state acts ``delay`` after the command."""
    d = min(delay, duration)
    if d > 0.0:
        full_advance(x, int(x[5]), d, FULL_DT, prm)
    if duration > d:
        full_advance(x, int(u), duration - d, FULL_DT, prm)
    x[5] = float(u)
    return x


def _measure(preview: bool, x: np.ndarray) -> np.ndarray:
    """The design-model state the sensors give: [y, v, p_A] (with preview the stage counter 0 appended)."""
    return np.append(x[:3], 0.0) if preview else x[:3].copy()


def _preview_parameters(samples: int, ts: float, trajectory: bool, s: np.ndarray, t: float,
                        reference) -> np.ndarray:
    """x~ = [e, v, p_A, r, dr] with dr = r(t + L Ts) - r(t) (the ``ClutchPreview`` frame's); with a
    trajectory preview [e, v, p_A, r, dr_1, ..., dr_N], dr_k = r(t + k Ts) - r(t) (``ClutchTrajectory``)."""
    r = reference(t)
    ahead = range(1, samples + 1) if trajectory else (samples,)
    return np.array([r - s[0], s[1], s[2], r] + [reference(t + k * ts) - r for k in ahead])


def plant_model(prm: ClutchParams, preview: bool) -> PlantModel:
    """The 5th-order model with the valve delay, as the plant emulator runs it, for the simulator."""
    return PlantModel(PLANT_STATE_NAMES, functools.partial(_plant_initial, prm.P_0),
                      functools.partial(_plant_advance, prm.as_array(), prm.valve_delay),
                      functools.partial(_measure, preview),
                      description="full model (16)-(24) with the valve delay (plant_emulator.physics)")


def _theta(spec: dict, prm: ClutchParams) -> np.ndarray:
    """The kernels' constants (layouts: ``_C_*``; with preview N and the smallest reference of X
    before ``prm``, the shape after)."""
    head = [spec["Ts"], float(spec["substeps"]), spec["Q"], spec["R"], spec["P"], prm.w_span]
    if "preview" not in spec:
        return np.concatenate([head, prm.as_array()]).astype(np.float64)
    shape = preview_shape(spec["preview"], spec["preview_samples"], spec["horizon"])
    extra = [float(spec["horizon"]), float(spec["box_lo"][3])]
    return np.concatenate([head, extra, prm.as_array(), shape]).astype(np.float64)


def from_tables(tables: ProblemTables) -> Problem:
    """The clutch problem of already read tables (see :func:`clutch_problem`).

    :raises PartitionConfigError: for a bad ``[plant]`` or ``[problem]`` key (named), e.g. a name
        other than ``clutch`` or levels other than the valve states.
    """
    prm = _plant(tables)
    t = tables.problem
    name = t.string("name", NAME)
    if name != NAME:
        raise t.err("name", f"clutch_problem needs name = \"clutch\", got {name!r}")
    spec: dict[str, Any] = {"name": name}
    spec.update(read_common_keys(t, ts_max=TS_MAX))
    spec["substeps"] = t.integer("substeps", lo=1)
    spec["e_sat"] = read_e_sat(t)
    preview = read_preview(t)
    if preview != "none":  # absent / "none": the spec (and the problem hash) stay the paper's
        spec["preview"] = preview
        spec["preview_samples"] = read_preview_samples_of(t, preview, spec["horizon"])
    bad = sorted(set(spec["levels"]) - {VENT, HOLD, FILL})
    if bad:
        raise t.err("levels", f"clutch valve states are {VENT} VENT, {HOLD} HOLD, {FILL} FILL; got {bad}")
    names = parameter_names(preview, spec["horizon"])
    lo, hi = _clutch_box(t, spec["e_sat"], names, spec["horizon"])
    spec["box_lo"] = lo.tolist()
    spec["box_hi"] = hi.tolist()
    plant = {f.name: getattr(prm, f.name) for f in dataclasses.fields(prm)}
    with_preview = preview != "none"
    trajectory = preview == TRAJECTORY
    kernels = (trajectory_kernels() if trajectory else preview_kernels() if with_preview
               else module_kernels(__name__))
    what = ("" if not with_preview else f", the reference previewed at each of the {spec['horizon']} stages"
            if trajectory else f", {preview} reference preview to r_N at {spec.get('preview_samples')} samples")
    return make_problem(tables, spec, plant, param_names=names,
                        param_units=PARAM_UNITS + ("m",) * (len(names) - 4),
                        state_names=PREVIEW_STATE_NAMES if with_preview else STATE_NAMES,
                        theta=_theta(spec, prm), kernels=kernels,
                        description="electropneumatic clutch actuator, 3rd-order model (25)-(27), "
                                    "cost (28)" + what,
                        regions={"operating_tube": functools.partial(operating_tube, prm.as_array())},
                        plant_model=plant_model(prm, with_preview),
                        parameter_map=(functools.partial(_preview_parameters, spec["preview_samples"], spec["Ts"],
                                                         trajectory) if with_preview else None),
                        coordinates={"holding_pressure": holding_pressure_coordinates(prm.as_array(), lo, hi)})


def clutch_problem(config: str | os.PathLike | Mapping[str, Any] | None = None) -> Problem:
    """The clutch problem of paper section 4.2 from a config (path or parsed dict).

    Model: the 3rd-order model (25)-(27), ``plant_emulator.physics.simplified_step``
    with ``Ts`` and ``substeps`` of ``[problem]`` and the parameters of ``[plant]``
    (missing keys: defaults of ``ClutchParams``); ``config=None``: the shipped
    ``clutch.toml`` (``qempc.paths.config``). x~ = [e, v, p_A, r], y_0 = r - e,
    model state s = [y, v, p_A]. Cost (28)::

        J = sum_{k=0}^{N-1} [Q((y_k - r)/r)^2 + R(w_v(p_A,k, u_k)/w_span)^2] + P((y_N - r)/r)^2

    with w_span = 2 rho_0 C_v P_S (``ClutchParams.w_span``). Constraints (29):
    y_min <= y_k <= y_max, k = 1..N, optional ``delta`` for (6).

    ``[problem]`` is read as the runtime reads it (:mod:`runtime.config`): the common
    keys with ``Ts`` <= ``TS_MAX``, ``e_sat`` required (eq. (30)), then ``substeps``,
    ``preview`` (:func:`runtime.config.read_preview`) and the box X with r > 0, p_A > 0 and
    |e| <= e_sat. With ``preview`` (``linear`` or ``step``, ``preview_samples`` L)
    x~ = [e, v, p_A, r, r_N] (box of 5 entries, r_N > 0) and the stage cost is charged against
    the previewed reference r_k (the module doc).

    :raises PartitionConfigError: for a config that cannot be read or a bad ``[plant]`` or
        ``[problem]`` key (named).
    """
    return from_tables(read_problem_tables(paths.config("clutch.toml") if config is None else config))
