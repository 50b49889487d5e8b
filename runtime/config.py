"""Configuration of the runtime: the problem file and the runtime settings.

Two TOML files, read with the one strict reader :mod:`qempc.tomlconf`:

- the *problem* file (``configs/clutch.toml``): its raw ``[plant]`` and
  ``[problem]`` tables are hashed with :func:`runtime.hashing.problem_hash` and
  compared with the tree artifact; from ``[problem]`` the runtime takes the
  sampling time ``Ts``, the error saturation ``e_sat`` (eq. (30)), the input
  levels and the box X; from ``[plant]`` the few constants the velocity
  estimator needs (:meth:`ProblemConfig.plant_constant`: a missing one is a
  ``RuntimeConfigError`` naming it; there are no fallback values).
- the *runtime* file (``configs/runtime.toml``): controller, predictor (valve-delay
  compensation), failsafe, constraint recovery, sensor plausibility, loop, watchdog, estimator,
  send, real-time and log settings. Every key is optional (defaults below); unknown keys are
  errors so typos do not pass silently. Range pairs are checked for order: ``[loop]
  sync_wait < reaction_deadline``, ``[plausibility] p_min`` below what a ``ClutchPressure``
  frame can carry, and, with the problem file (:func:`check_runtime_with_problem`, run by
  the CLIs' ``load_configs``), ``p_min < P_0`` and ``p_min < P_S + p_margin``.

The ``[problem]`` table is validated by one set of readers, here because the
runtime reads the same file the offline tools build from (``partition_tools``
uses them for every problem): :func:`read_common_keys` (Ts, horizon, levels,
Q, R, P, y_min, y_max, delta), :func:`read_box` (box X), :func:`read_preview`
(``preview``: ``none``, the default, ``linear`` or ``step``: x~ = [e, v, p_A, r, dr] with
dr = r_N - r, r_N = r(t + L Ts), L = ``preview_samples``, so the box has 5 entries,
:func:`parameter_names`) and
:func:`read_e_sat` (the clutch's error saturation, required: every shipped clutch
config states it). The problem file's physical values are range-checked when it is read
(:func:`load_problem_config`): ``[problem] Ts`` in (0, 1] s (a ``Ts = 10`` typo
for 0.01 is refused) and equal to the DBC cycle time of the sensor messages
(:func:`check_ts`: ``Ts = 1.0`` is refused), ``e_sat`` > 0, and the ``[plant]`` constants the runtime
reads (:data:`PLANT_RANGES`: masses, areas, pressures positive, friction and
spring constants >= 0, ``y_stop_min < y_stop_max``, ``P_S > P_0``,
``0 <= valve_delay <= Ts``); a bad value is a ``RuntimeConfigError`` naming the key, never
a ``ZeroDivisionError`` later.

Default paths come from :mod:`qempc.paths`. Valve and mode names are those of
the DBC value tables (:mod:`runtime.contract`).
"""
from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np

import qempc.paths
from qempc.tomlconf import Table, read_toml

from .contract import POSITION, PRESSURE, valve_value
from .cyclelog import MEASURED_STATE_COLUMNS
from .errors import RuntimeConfigError
from .hashing import problem_hash

__all__ = [
    "ProblemConfig", "RuntimeConfig", "ControllerSettings", "PredictorSettings", "FailsafeSettings",
    "LoopSettings", "WatchdogSettings", "EstimatorSettings", "SendSettings", "RtSettings", "LogSettings",
    "RecoverySettings", "PlausibilitySettings", "ReferenceSettings", "PLANT_RANGES", "TS_MAX", "read_common_keys", "read_box", "read_e_sat",
    "read_preview", "read_preview_samples", "read_preview_samples_of", "read_preview_box", "TRAJECTORY",
    "preview_shape", "PREVIEW_MODES", "PREVIEW_NAME", "parameter_names",
    "load_problem_config", "load_runtime_config", "runtime_config_from_mapping",
    "default_runtime_config_path", "ACTIONS", "OUT_OF_DOMAIN_ACTIONS", "SENSOR_MESSAGES", "check_ts",
    "check_runtime_with_problem",
]


def _table(data: Any, name: str, source: str) -> Table:
    return Table(data, name, source, RuntimeConfigError)


# ---------------------------------------------------------------------------
# problem file ([plant] + [problem] of configs/clutch.toml)
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class ProblemConfig:
    """What the runtime needs from the problem file, plus its raw tables for the hash."""

    source: str
    plant: dict
    problem: dict
    Ts: float
    e_sat: float
    levels: tuple[int, ...]
    box_lo: tuple[float, ...]
    box_hi: tuple[float, ...]
    y_min: float
    y_max: float
    horizon: int = 10
    preview: str = "none"
    preview_samples: int = 10

    @property
    def has_preview(self) -> bool:
        """True when the problem's parameter vector carries the previewed change dr = r_N - r."""
        return self.preview != "none"

    @property
    def trajectory(self) -> bool:
        """True when x~ carries the whole previewed trajectory (``preview = "trajectory"``)."""
        return self.preview == TRAJECTORY

    @property
    def parameter_names(self) -> tuple[str, ...]:
        """The names of x~ (:func:`parameter_names` of the preview mode and horizon)."""
        return parameter_names(self.preview, self.horizon)

    @property
    def preview_horizon(self) -> float:
        """How far ahead the previewed reference r_N lies [s]: ``preview_samples * Ts`` (L Ts)."""
        return self.preview_samples * self.Ts

    def problem_hash(self) -> str:
        """:func:`runtime.hashing.problem_hash` of the raw tables."""
        return problem_hash(self.plant, self.problem)

    def plant_constant(self, name: str) -> float:
        """A numeric ``[plant]`` constant; ``RuntimeConfigError`` naming the key when missing or not a number."""
        return _table(self.plant, "plant", self.source).number(name)


#: Largest accepted ``[problem] Ts`` [s] (the clutch samples at 10 ms; a second is already absurd).
TS_MAX = 1.0

#: Range of each ``[plant]`` constant the runtime reads (estimator, predictor, plausibility):
#: ``(lo, lo_open)``; checked when present (a missing one is named when it is read).
PLANT_RANGES: dict[str, tuple[float, bool]] = {
    "M": (0.0, True), "A_A": (0.0, True), "A_B": (0.0, True), "P_0": (0.0, True), "P_S": (0.0, True),
    "T_0": (0.0, True), "R": (0.0, True), "V_A0": (0.0, True), "V_B0": (0.0, True), "rho_0": (0.0, True),
    "K_l": (0.0, False), "L_l": (0.0, False), "M_l": (0.0, False), "D_v": (0.0, False),
    "F_C": (0.0, False), "C_v_in": (0.0, False), "C_v_out": (0.0, False), "C_r": (0.0, False),
    "valve_delay": (0.0, False),
}


#: The messages whose arrival runs the loop's cycles: ``[problem] Ts`` must be their DBC cycle time.
SENSOR_MESSAGES = (POSITION, PRESSURE)


def check_ts(t: Table, ts: float) -> None:
    """``[problem] Ts`` is the DBC cycle time (``GenMsgCycleTime``) of every sensor message
    (:data:`SENSOR_MESSAGES`): the loop runs a cycle per ``ClutchPosition`` frame and its deadline
    watchdog waits ``Ts`` (plus the grace) for the next one, so a Ts that is not the frames' period
    decides on a model of another sample time and, when the frames stop, sends the failsafe valve
    only after ``1.5 Ts`` (``Ts = 1.0``: 1.49 s late) instead of one cycle.

    :raises qempc.errors.ConfigError: (the table's error class) naming ``[problem] Ts``, the messages
        and their cycle time
    """
    import dbc

    periods = {name: dbc.cycle_time(name) for name in SENSOR_MESSAGES}
    bad = {name: period for name, period in periods.items() if not math.isclose(ts, period, rel_tol=1e-6)}
    if bad:
        said = ", ".join(f"{name} every {period:g} s" for name, period in periods.items())
        raise t.err("Ts", f"must be the cycle time of the sensor messages in the DBC ({said}), got {ts!r}")


def _check_plant(t: Table, ts: float) -> None:
    """Range checks of the ``[plant]`` constants (:data:`PLANT_RANGES`) and their relations."""
    for key, (lo, lo_open) in PLANT_RANGES.items():
        if t.has(key):
            t.number(key, lo=lo, lo_open=lo_open)
    if t.has("valve_delay"):
        t.number("valve_delay", lo=0.0, hi=ts)
    if t.has("y_stop_min") and t.has("y_stop_max"):
        lo, hi = t.number("y_stop_min"), t.number("y_stop_max")
        if not lo < hi:
            raise t.err("y_stop_min", f"must be < y_stop_max = {hi}, got {lo!r}")
    if t.has("P_0") and t.has("P_S") and not t.number("P_S") > t.number("P_0"):
        raise t.err("P_S", f"supply pressure must be above the ambient P_0 = {t.number('P_0')}, "
                           f"got {t.number('P_S')!r}")


def read_common_keys(t: Table, *, ts_max: float | None = None) -> dict[str, Any]:
    """The ``[problem]`` keys every problem has (validated, resolved, JSON-able): ``Ts`` in
    (0, ``ts_max``], ``horizon``, ``levels`` (sorted), ``Q``, ``R``, ``P``, ``y_min`` < ``y_max``,
    ``delta`` (None: no terminal constraint (6)).

    :raises qempc.errors.ConfigError: (the table's error class) naming the file, table and key
    """
    out: dict[str, Any] = {}
    out["Ts"] = t.number("Ts", lo=0.0, lo_open=True, hi=ts_max)
    out["horizon"] = t.integer("horizon", lo=1)
    out["levels"] = sorted(t.int_list("levels", nonempty=True, distinct=True, lo=-128, hi=127))
    if len(out["levels"]) < 2:
        raise t.err("levels", "need at least 2 quantization levels")
    if len(out["levels"]) ** out["horizon"] > 2 ** 62:
        raise t.err("horizon", "L^N too large")
    for key in ("Q", "R", "P"):
        out[key] = t.number(key, lo=0.0)
    out["y_min"] = t.number("y_min")
    out["y_max"] = t.number("y_max")
    if not out["y_min"] < out["y_max"]:
        raise t.err("y_max", f"must exceed y_min ({out['y_max']!r} <= {out['y_min']!r})")
    delta = t.number("delta", math.inf, lo=0.0, allow_inf=True)
    out["delta"] = None if math.isinf(delta) else delta  # JSON-able: None = no constraint (6)
    return out


def read_box(t: Table, names: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """``box_lo`` / ``box_hi`` of x~ (one entry per name), lo < hi entry by entry.

    :raises qempc.errors.ConfigError: (the table's error class) naming the key and the entry
    """
    n = len(names)
    lo = np.array(t.vector("box_lo", n))
    hi = np.array(t.vector("box_hi", n))
    for i in range(n):
        if not lo[i] < hi[i]:
            raise t.err("box_hi", f"entry {i} ({names[i]}) must exceed box_lo ({hi[i]!r} <= {lo[i]!r})")
    return lo, hi


#: ``[problem] preview``: ``none`` (the paper's constant reference over the horizon, the default),
#: ``linear`` (the reference moves linearly from r to the previewed r_N = r(t + L Ts) over the first
#: L samples, then stays) or ``step`` (r until sample L, r_N from there); L = ``preview_samples``
#: (default: the horizon N). x~ gets dr = r_N - r, the previewed change, as its last entry.
#: ``trajectory``: the reference at every stage, r_k = r(t + k Ts), k = 1..N (``ClutchTrajectory``);
#: x~ gets dr_k = r_k - r for each k (:func:`parameter_names`).
PREVIEW_MODES: tuple[str, ...] = ("none", "linear", "step", "trajectory")
#: the preview mode whose x~ carries the whole previewed trajectory
TRAJECTORY = "trajectory"

#: Name of the previewed change dr = r_N - r in x~ (the entry after r when ``preview`` is not ``none``).
PREVIEW_NAME = "dr"


def read_preview(t: Table) -> str:
    """``[problem] preview``: one of :data:`PREVIEW_MODES`, ``"none"`` when absent.

    :raises qempc.errors.ConfigError: (the table's error class) not one of :data:`PREVIEW_MODES`

    >>> from qempc.errors import ConfigError
    >>> read_preview(Table({}, "problem", "<doc>", ConfigError))
    'none'
    >>> read_preview(Table({"preview": "linear"}, "problem", "<doc>", ConfigError))
    'linear'
    """
    return t.string("preview", "none", choices=PREVIEW_MODES)


def read_preview_samples(t: Table, horizon: int) -> int:
    """``[problem] preview_samples`` L: how many samples ahead the previewed r_N lies, 1..N
    (default N = ``horizon``).

    :raises qempc.errors.ConfigError: (the table's error class) not an integer in 1..N

    >>> from qempc.errors import ConfigError
    >>> read_preview_samples(Table({}, "problem", "<doc>", ConfigError), 10)
    10
    >>> read_preview_samples(Table({"preview_samples": 3}, "problem", "<doc>", ConfigError), 10)
    3
    """
    return t.integer("preview_samples", horizon, lo=1, hi=horizon)


def preview_shape(preview: str, samples: int, horizon: int) -> tuple[float, ...]:
    """phi_0..phi_N of a preview mode: stage k tracks r_k = r + (r_N - r) phi_k.

    >>> preview_shape("linear", 4, 6)
    (0.0, 0.25, 0.5, 0.75, 1.0, 1.0, 1.0)
    >>> preview_shape("step", 2, 4)
    (0.0, 0.0, 1.0, 1.0, 1.0)
    >>> preview_shape("none", 3, 3)
    (0.0, 0.0, 0.0, 0.0)
    """
    if preview == "linear":
        return tuple(min(k, samples) / samples for k in range(horizon + 1))
    if preview == "step":
        return tuple(float(k >= samples) for k in range(horizon + 1))
    return (0.0,) * (horizon + 1)


def parameter_names(preview: str, horizon: int = 0) -> tuple[str, ...]:
    """The names of x~ for a preview mode: ``(e, v, p_A, r)``, plus ``dr`` (r_N - r) with a linear
    or step preview, plus ``dr_1 .. dr_N`` (r_k - r) with ``trajectory`` (``horizon`` N).

    >>> parameter_names("linear")
    ('e', 'v', 'p_A', 'r', 'dr')
    >>> parameter_names("trajectory", 3)[4:]
    ('dr_1', 'dr_2', 'dr_3')
    """
    if preview == TRAJECTORY:
        return MEASURED_STATE_COLUMNS + tuple(f"{PREVIEW_NAME}_{k}" for k in range(1, horizon + 1))
    return MEASURED_STATE_COLUMNS + ((PREVIEW_NAME,) if preview != "none" else ())


def read_preview_box(t: Table, preview: str, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """The box X of x~: :func:`read_box` of :func:`parameter_names`; with ``trajectory`` the box
    has 5 entries, the last the range of every dr_k, and is returned with N of them.

    :raises qempc.errors.ConfigError: (the table's error class) as :func:`read_box`
    """
    if preview != TRAJECTORY:
        return read_box(t, parameter_names(preview))
    lo, hi = read_box(t, parameter_names("linear"))
    return np.concatenate([lo[:4], np.full(horizon, lo[4])]), np.concatenate([hi[:4], np.full(horizon, hi[4])])


def read_preview_samples_of(t: Table, preview: str, horizon: int) -> int:
    """:func:`read_preview_samples`; with ``trajectory`` the preview is the whole horizon (L = N).

    :raises qempc.errors.ConfigError: (the table's error class) as :func:`read_preview_samples`, or
        ``preview_samples`` other than N with ``trajectory``
    """
    samples = read_preview_samples(t, horizon)
    if preview == TRAJECTORY and samples != horizon:
        raise t.err("preview_samples", f"preview = \"trajectory\" previews every stage of the horizon "
                                       f"(N = {horizon}); leave preview_samples out, got {samples}")
    return samples


def read_e_sat(t: Table) -> float:
    """``[problem] e_sat`` [m], the saturation of the error e, eq. (30): required, > 0.

    :raises qempc.errors.ConfigError: (the table's error class) missing or not > 0
    """
    return t.number("e_sat", lo=0.0, lo_open=True)


def load_problem_config(path: str | os.PathLike | None = None) -> ProblemConfig:
    """Read the problem file (default ``qempc.paths.config("clutch.toml")``); ``[plant]`` and
    ``[problem]`` are required.

    :raises RuntimeConfigError: the file, a table or a key is missing or out of range (named)
    """
    path = qempc.paths.config("clutch.toml") if path is None else path
    source = str(path)
    data = read_toml(path, "problem config", error=RuntimeConfigError)
    for name in ("plant", "problem"):
        if not isinstance(data.get(name), dict):
            raise RuntimeConfigError(f"{source}: missing [{name}] table")
    t = _table(data["problem"], "problem", source)
    spec = read_common_keys(t, ts_max=TS_MAX)
    check_ts(t, spec["Ts"])
    _check_plant(_table(data["plant"], "plant", source), spec["Ts"])
    e_sat = read_e_sat(t)
    preview = read_preview(t)
    samples = read_preview_samples_of(t, preview, spec["horizon"])
    box_lo, box_hi = read_preview_box(t, preview, spec["horizon"])
    return ProblemConfig(source=source, plant=dict(data["plant"]), problem=dict(data["problem"]), Ts=spec["Ts"],
                         e_sat=e_sat, levels=tuple(spec["levels"]), box_lo=tuple(box_lo.tolist()),
                         box_hi=tuple(box_hi.tolist()), y_min=spec["y_min"], y_max=spec["y_max"],
                         horizon=spec["horizon"], preview=preview, preview_samples=samples)


# ---------------------------------------------------------------------------
# runtime file (configs/runtime.toml)
# ---------------------------------------------------------------------------
#: Actions for infeasible leaves: a valve name, or ``LEAF`` (apply the leaf's first move anyway).
ACTIONS = ("HOLD", "VENT", "FILL", "LEAF")
#: Actions of a controller *with a domain* (the explicit controller: its tree's box) for a state
#: outside that domain by more than ``domain_margin``: ``CLAMP`` (the controller's own move at the
#: state clamped into the domain; ``LEAF`` is accepted as an older name of it) or a valve name.
OUT_OF_DOMAIN_ACTIONS = ("CLAMP", "HOLD", "VENT", "FILL")


@dataclass(frozen=True)
class ControllerSettings:
    """``[controller]``: which controller, and what to do off the nominal path.

    ``name``: a name of the controller registry
    (:func:`runtime.controllers.known_controllers`: the entry points of the group
    ``qempc.controllers``) or ``"module:Class"``.

    The domain rules apply only to a controller that *has* a domain
    (:attr:`runtime.controllers.Controller.domain`: the explicit controller's is
    its tree's box X; the online controllers ``exact``, ``minlp`` and the
    ``relay`` have none and always get their own move, Mode RUN):

    - ``domain_margin``: a state outside the domain by at most this fraction of
      the box width (per dimension) is clamped into it and controlled normally
      (Mode RUN, flagged ``clamped``, no fault bit). (e is saturated to +-e_sat
      before, so it never leaves the box.)
    - ``out_of_domain``: further out than the margin. ``CLAMP`` (default): the
      same as inside the margin - the leaf of the state clamped into the box -
      with Mode RUN and ``clamped``, but the fault bit OUT_OF_DOMAIN is set so
      the condition is visible on the bus. ``HOLD`` | ``VENT`` | ``FILL``: that
      valve state instead, Mode OUT_OF_DOMAIN and the fault bit. ``LEAF`` is
      read as ``CLAMP``. (Measured, issue 11: CLAMP is far better than HOLD on
      the ``random`` and ``steps`` profiles, where the piston's velocity leaves
      the box in large downward steps.)

    ``infeasible``: action for a decision without a feasible move (an
    infeasible tree leaf, or an online solver without a solution): ``HOLD`` |
    ``VENT`` | ``FILL`` | ``LEAF`` (the leaf's move anyway). Outside [y_min,
    y_max] the constraint recovery (:class:`RecoverySettings`) overrides both
    actions (VENT above y_max, FILL below y_min).
    ``options``: per-controller sub-tables ``[controller.<name>]`` (e.g.
    ``[controller.relay]``); the selected controller gets its own table.
    """

    name: str = "explicit"
    out_of_domain: str = "CLAMP"
    infeasible: str = "HOLD"
    domain_margin: float = 0.05
    options: dict = field(default_factory=dict)


@dataclass(frozen=True)
class PredictorSettings:
    """``[predictor]``: valve-delay compensation in the "build the state" step.

    A command sent now acts ``delay`` s later; until then the valves do what the
    command in flight (the last ``ValveCommand`` sent) says. With a predictor the
    loop predicts the state ``(y, v, p_A)`` over ``delay`` with that command and
    gives the controller x~ at the predicted state (for every controller whose
    class says ``predicts_delay``; the relay has its own lead and does not).

    ``name``: an entry point of the group ``qempc.predictors`` (``clutch``: the
    clutch's 3rd-order design model, built from the problem file's ``[plant]``
    table), ``"module:Class"``, or ``"none"`` (no compensation).
    ``delay``: seconds to predict over, 0 <= delay <= Ts (None, the default: the
    predictor's ``valve_delay``, i.e. ``[plant] valve_delay`` of the problem file).
    ``scheme`` / ``substeps`` / ``refine``: the integration of the prediction, passed to the
    predictor's ``from_plant_table`` as keyword arguments only when set (None, the default: the
    predictor's own, for ``clutch`` today's event-aware RK4 with 0.25 ms sub-steps; ``scheme =
    "ros4"``: the cheap 4th-order Rosenbrock integration of the same model, ``substeps`` steps
    per prediction, the one crossing the friction band redone in ``refine``).
    """

    name: str = "clutch"
    delay: Optional[float] = None
    scheme: Optional[str] = None
    substeps: Optional[int] = None
    refine: Optional[int] = None

    def options(self) -> dict:
        """The keyword arguments for the predictor's ``from_plant_table`` (only the keys set)."""
        pairs = (("scheme", self.scheme), ("substeps", self.substeps), ("refine", self.refine))
        return {key: val for key, val in pairs if val is not None}

    @property
    def enabled(self) -> bool:
        """False for ``name = "none"``."""
        return self.name.lower() != "none"


@dataclass(frozen=True)
class FailsafeSettings:
    """``[failsafe]``: ``valve`` sent on any watchdog failure; ``resume_cycles``:
    consecutive healthy cycles (estimator settling) before control resumes."""

    valve: str = "HOLD"
    resume_cycles: int = 2


@dataclass(frozen=True)
class RecoverySettings:
    """``[recovery]``: drive a state outside the constraint set back into it (:mod:`runtime.recovery`).

    When the controller's decision is infeasible (an infeasible tree leaf, an online solver
    without a solution) or the state is out of its domain, and the *measured* y is above
    ``[problem] y_max + margin``: VENT; below ``y_min - margin``: FILL; otherwise the configured
    ``[controller] infeasible`` action. FILL is never sent while y > y_max (any decision).
    ``margin`` [m] keeps sensor noise at a bound from switching the recovery (default
    3e-5 m = 6 x the 5 um position noise); ``enabled = false`` turns the rule off.
    """

    enabled: bool = True
    margin: float = 3.0e-5


@dataclass(frozen=True)
class PlausibilitySettings:
    """``[plausibility]``: physical plausibility of the sensor data (:mod:`runtime.plausibility`).

    A position outside the stroke ``[y_stop_min - stroke_margin, y_stop_max + stroke_margin]``
    (``[plant]`` of the problem file), a position step faster than ``max_velocity`` [m/s], a
    pressure outside ``[p_min, P_S + p_margin]`` [Pa abs], or a position unchanged to the last bit
    for ``stuck_cycles`` consecutive samples while FILL or VENT was commanded and y is farther than
    ``stop_band`` [m] from an end stop, is a fault: failsafe valve, the sensor's timeout fault bit.
    ``model_check``: the cross-check of position against pressure through the design model (the
    pressure-model Kalman filter's disturbance force M |d|, a CUSUM with allowance
    ``model_allowance`` [N] and threshold ``model_threshold`` [N s], and the measured p_A against
    the design model's one-sample prediction (``model_pressure``, off by default), a CUSUM with
    ``model_pressure_allowance`` [Pa] and ``model_pressure_threshold`` [Pa s]; latched ``model_latch`` [s]).
    """

    enabled: bool = True
    stroke_margin: float = 1.0e-3
    max_velocity: float = 0.5
    p_min: float = 5.0e4
    p_margin: float = 5.0e4
    stuck_cycles: int = 2
    stop_band: float = 5.0e-4
    model_check: bool = True
    model_allowance: float = 400.0
    model_threshold: float = 1.0
    model_pressure: bool = False
    model_pressure_allowance: float = 6000.0
    model_pressure_threshold: float = 30.0
    model_latch: float = 0.5


@dataclass(frozen=True)
class ReferenceSettings:
    """``[reference]``: supervision and cap of ``ClutchReference`` (:mod:`runtime.reference`).

    Plausibility (``enabled``): a reference outside the stroke ``[y_stop_min - stroke_margin,
    y_stop_max + stroke_margin]`` (or NaN), or a *step* (a change faster than ``max_rate`` [m/s])
    less than ``min_step_interval`` [s] after the previous step, is implausible: failsafe valve,
    fault bit REFERENCE_IMPLAUSIBLE, until the reference has been free of steps that long
    (``min_step_interval = 0`` turns the rate check off). The cap (``cap``): r (and the preview's
    r_N) is limited to the controller's domain (r component) and ``[y_min, y_max - y_max_margin]``
    of ``[problem]``; a capped cycle keeps control and sets REFERENCE_IMPLAUSIBLE.
    """

    enabled: bool = True
    stroke_margin: float = 0.0
    max_rate: float = 0.5
    min_step_interval: float = 0.05
    cap: bool = True
    y_max_margin: float = 1.0e-3


@dataclass(frozen=True)
class LoopSettings:
    """``[loop]``: frame-triggered schedule with a deadline watchdog.

    Each cycle is triggered by the arrival of a valid ``trigger`` frame
    (``ClutchPosition``). When none arrives within ``trigger_grace`` x Ts
    after it was due (last trigger + Ts), the watchdog runs the cycle itself
    on absolute deadlines of the monotonic clock (last trigger + Ts + grace,
    then every Ts). ``sync_wait``: after the trigger, wait at most this long
    [s] for the same sample's ``ClutchPressure`` frame if it has not arrived
    yet (0: never wait). ``reaction_deadline``: a valve command sent later than
    this [s] after its trigger frame was received counts as a deadline miss.
    ``slow_bench``: a test bench whose plant runs slower than real time (a lockstep plant in
    an emulated VM): ``trigger_grace`` may then exceed 0.95 (a grace of a cycle or more lets
    a missing trigger frame pass unnoticed, so the loop warns at start); never on a vehicle.
    """

    trigger: str = "ClutchPosition"
    trigger_grace: float = 0.5
    sync_wait: float = 0.0005
    reaction_deadline: float = 0.005
    status: bool = True
    slow_bench: bool = False


@dataclass(frozen=True)
class WatchdogSettings:
    """``[watchdog]``: per message, how many consecutive frames may be missing
    (``n``); a message is stale when its latest valid frame is older than
    ``(n + trigger_grace) x cycle_time`` (cycle time from the DBC). Position 0:
    the first missing position frame means failsafe at that cycle's deadline;
    with n > 0 the loop coasts on the estimator's extrapolation meanwhile.
    ``ClutchPreview`` (only for a problem with ``[problem] preview``; default 1: a
    TCU need not send in phase with the plant's sensors): a stale preview is no
    failsafe, the cycle uses r_N = r (fault bit PREVIEW_FALLBACK); 0 falls back in
    the first cycle without a new preview frame. ``ClutchTrajectory`` the same for a problem
    with ``preview = "trajectory"`` (r_k = r at every instant)."""

    timeouts: dict = field(default_factory=lambda: {"ClutchPosition": 0, "ClutchPressure": 1,
                                                    "ClutchReference": 2, "ClutchPreview": 1,
                                                    "ClutchTrajectory": 1})


@dataclass(frozen=True)
class EstimatorSettings:
    """``[estimator]``: the velocity Kalman filter (see :mod:`runtime.estimator`).

    ``model``: ``pressure`` (model-aided: measured p_A and y give the force,
    the filter estimates y, v and a lumped disturbance acceleration) or
    ``kinematic`` (constant-acceleration model with random-walk acceleration,
    position only). ``position_noise``: std of the position measurement [m];
    ``disturbance_noise``: random-walk intensity of the disturbance /
    acceleration state [m/s^2 per sqrt(s)]; ``friction_smoothing``: stick band
    [m/s] of the Karnopp friction of the pressure model (below it the piston is
    taken as sticking while the net force is below F_C).
    """

    model: str = "pressure"
    position_noise: float = 5.0e-6
    disturbance_noise: float = 100.0
    friction_smoothing: float = 0.03
    initial_velocity_std: float = 0.05
    initial_disturbance_std: float = 50.0


@dataclass(frozen=True)
class SendSettings:
    """``[send]``: a failing ``bus.send`` is retried ``retries`` times after
    ``backoff`` [s] (doubled each retry, never past the reaction deadline);
    the status frame is then skipped for up to ``max_skip_cycles`` cycles
    (doubling while failures persist) so the valve command keeps priority."""

    retries: int = 2
    backoff: float = 0.0002
    timeout: float = 0.0
    max_skip_cycles: int = 16


@dataclass(frozen=True)
class RtSettings:
    """``[rt]``: optional real-time settings (:mod:`runtime.rt`).

    ``enabled``: apply the OS settings at all (they need privileges);
    ``priority``: SCHED_FIFO priority (0: keep the normal scheduler); ``cpus``:
    CPU affinity (empty: keep); ``mlockall``: lock current and future pages.
    ``gc`` (applies whenever the loop runs, also without ``enabled``):
    ``freeze`` (gc.freeze() + disable in the loop, collection of the young
    generations in slack time), ``disable`` or ``keep``."""

    enabled: bool = False
    priority: int = 80
    cpus: tuple[int, ...] = ()
    mlockall: bool = True
    gc: str = "freeze"


@dataclass(frozen=True)
class LogSettings:
    """``[log]``: size-based rotation of every log file (the cycle record, the bus log;
    ``max_bytes`` per file, ``backups`` rotated files kept) and their commit interval in
    cycles (``flush_every``: the bus log commits every ``flush_every`` x Ts seconds)."""

    max_bytes: int = 50_000_000
    backups: int = 20
    flush_every: int = 100


@dataclass(frozen=True)
class RuntimeConfig:
    """All runtime settings (``configs/runtime.toml``)."""

    source: str = "<defaults>"
    controller: ControllerSettings = field(default_factory=ControllerSettings)
    predictor: PredictorSettings = field(default_factory=PredictorSettings)
    failsafe: FailsafeSettings = field(default_factory=FailsafeSettings)
    recovery: RecoverySettings = field(default_factory=RecoverySettings)
    plausibility: PlausibilitySettings = field(default_factory=PlausibilitySettings)
    reference: ReferenceSettings = field(default_factory=ReferenceSettings)
    loop: LoopSettings = field(default_factory=LoopSettings)
    watchdog: WatchdogSettings = field(default_factory=WatchdogSettings)
    estimator: EstimatorSettings = field(default_factory=EstimatorSettings)
    send: SendSettings = field(default_factory=SendSettings)
    rt: RtSettings = field(default_factory=RtSettings)
    log: LogSettings = field(default_factory=LogSettings)

    def replace(self, **sections: Any) -> "RuntimeConfig":
        """A copy with whole sections, or ``section__key=value`` fields, replaced."""
        direct = {k: v for k, v in sections.items() if "__" not in k}
        cfg = dataclasses.replace(self, **direct)
        for key, value in sections.items():
            if "__" in key:
                sec, name = key.split("__", 1)
                cfg = dataclasses.replace(cfg, **{sec: dataclasses.replace(getattr(cfg, sec), **{name: value})})
        return cfg

    @property
    def failsafe_valve(self) -> int:
        """The value of ``[failsafe] valve``."""
        return valve_value(self.failsafe.valve, "[failsafe] valve")


_SECTIONS = ("controller", "predictor", "failsafe", "recovery", "plausibility", "reference", "loop", "watchdog", "estimator", "send", "rt", "log")


def _controller(t: Table, d: ControllerSettings) -> ControllerSettings:
    return ControllerSettings(
        name=t.string("name", d.name),
        out_of_domain=_out_of_domain(t, d.out_of_domain),
        infeasible=t.string("infeasible", d.infeasible, choices=ACTIONS, upper=True),
        domain_margin=t.number("domain_margin", d.domain_margin, lo=0.0, hi=1.0),
        options={key: t.table_value(key) for key in list(t.data) if isinstance(t.data[key], Mapping)},
    )


def _out_of_domain(t: Table, default: str) -> str:
    value = t.string("out_of_domain", default, upper=True)
    value = "CLAMP" if value == "LEAF" else value
    if value not in OUT_OF_DOMAIN_ACTIONS:
        raise t.err("out_of_domain", f"expected one of {', '.join(OUT_OF_DOMAIN_ACTIONS)}, got {value!r}")
    return value


def _predictor(t: Table, d: PredictorSettings) -> PredictorSettings:
    name = t.string("name", d.name)
    if name.lower() == "none":
        name = "none"
    delay = t.number("delay", lo=0.0) if t.has("delay") else d.delay
    scheme = t.string("scheme").lower() if t.has("scheme") else d.scheme
    substeps = t.integer("substeps", lo=1) if t.has("substeps") else d.substeps
    refine = t.integer("refine", lo=0) if t.has("refine") else d.refine
    return PredictorSettings(name=name, delay=delay, scheme=scheme, substeps=substeps, refine=refine)


def _failsafe(t: Table, d: FailsafeSettings) -> FailsafeSettings:
    return FailsafeSettings(
        valve=t.string("valve", d.valve, choices=("HOLD", "VENT", "FILL"), upper=True),
        resume_cycles=t.integer("resume_cycles", d.resume_cycles, lo=0, hi=1000),
    )


def _recovery(t: Table, d: RecoverySettings) -> RecoverySettings:
    return RecoverySettings(enabled=t.boolean("enabled", d.enabled),
                            margin=t.number("margin", d.margin, lo=0.0, hi=0.005))


def _pressure_max() -> float:
    """The largest pressure the ``ClutchPressure`` frame can carry [Pa] (DBC range of ``PressureA``)."""
    import dbc

    return float(dbc.message(PRESSURE).get_signal_by_name("PressureA").maximum)


def _plausibility(t: Table, d: PlausibilitySettings) -> PlausibilitySettings:
    return PlausibilitySettings(
        enabled=t.boolean("enabled", d.enabled),
        stroke_margin=t.number("stroke_margin", d.stroke_margin, lo=0.0, hi=0.01),
        max_velocity=t.number("max_velocity", d.max_velocity, lo=0.0, lo_open=True, hi=100.0),
        # [p_min, P_S + p_margin] is the plausible range: p_min below what a frame can carry
        # (the order against P_0 and P_S: check_runtime_with_problem)
        p_min=t.number("p_min", d.p_min, lo=0.0, hi=_pressure_max(), hi_open=True),
        p_margin=t.number("p_margin", d.p_margin, lo=0.0),
        stuck_cycles=t.integer("stuck_cycles", d.stuck_cycles, lo=2, hi=1000),
        stop_band=t.number("stop_band", d.stop_band, lo=0.0, hi=0.01),
        model_check=t.boolean("model_check", d.model_check),
        model_allowance=t.number("model_allowance", d.model_allowance, lo=0.0, hi=1.0e6),
        model_threshold=t.number("model_threshold", d.model_threshold, lo=0.0, lo_open=True, hi=1.0e6),
        model_pressure=t.boolean("model_pressure", d.model_pressure),
        model_pressure_allowance=t.number("model_pressure_allowance", d.model_pressure_allowance, lo=0.0, hi=1.0e7),
        model_pressure_threshold=t.number("model_pressure_threshold", d.model_pressure_threshold, lo=0.0,
                                          lo_open=True, hi=1.0e7),
        model_latch=t.number("model_latch", d.model_latch, lo=0.0, hi=60.0),
    )


def _reference(t: Table, d: ReferenceSettings) -> ReferenceSettings:
    return ReferenceSettings(
        enabled=t.boolean("enabled", d.enabled),
        stroke_margin=t.number("stroke_margin", d.stroke_margin, lo=0.0, hi=0.01),
        max_rate=t.number("max_rate", d.max_rate, lo=0.0, lo_open=True, hi=100.0),
        min_step_interval=t.number("min_step_interval", d.min_step_interval, lo=0.0, hi=10.0),
        cap=t.boolean("cap", d.cap),
        y_max_margin=t.number("y_max_margin", d.y_max_margin, lo=0.0, hi=0.01),
    )


def _loop(t: Table, d: LoopSettings) -> LoopSettings:
    slow_bench = t.boolean("slow_bench", d.slow_bench)
    out = LoopSettings(
        trigger=t.string("trigger", d.trigger, choices=("ClutchPosition",)),
        trigger_grace=t.number("trigger_grace", d.trigger_grace, lo=0.05, hi=None if slow_bench else 0.95),
        sync_wait=t.number("sync_wait", d.sync_wait, lo=0.0, hi=0.005),
        reaction_deadline=t.number("reaction_deadline", d.reaction_deadline, lo=0.0, lo_open=True),
        status=t.boolean("status", d.status),
        slow_bench=slow_bench,
    )
    if not out.sync_wait < out.reaction_deadline:   # every cycle that waits would miss its deadline
        raise t.err("sync_wait", f"must be < reaction_deadline = {out.reaction_deadline!r}, got {out.sync_wait!r}")
    return out


def _watchdog(t: Table, d: WatchdogSettings) -> WatchdogSettings:
    timeouts = dict(d.timeouts)
    for name in list(t.data):
        if name not in timeouts:
            raise RuntimeConfigError(f"{t.source}: [watchdog] {name}: unknown message "
                              f"(known: {', '.join(sorted(timeouts))})")
        timeouts[name] = t.integer(name, timeouts[name], lo=0, hi=1000)
    return WatchdogSettings(timeouts=timeouts)


def _estimator(t: Table, d: EstimatorSettings) -> EstimatorSettings:
    def positive(key: str) -> float:
        return t.number(key, getattr(d, key), lo=0.0, lo_open=True)

    return EstimatorSettings(
        model=t.string("model", d.model, choices=("pressure", "kinematic")),
        position_noise=positive("position_noise"),
        disturbance_noise=positive("disturbance_noise"),
        friction_smoothing=positive("friction_smoothing"),
        initial_velocity_std=positive("initial_velocity_std"),
        initial_disturbance_std=positive("initial_disturbance_std"),
    )


def _send(t: Table, d: SendSettings) -> SendSettings:
    return SendSettings(
        retries=t.integer("retries", d.retries, lo=0, hi=10),
        backoff=t.number("backoff", d.backoff, lo=0.0, hi=0.01),
        timeout=t.number("timeout", d.timeout, lo=0.0, hi=0.01),
        max_skip_cycles=t.integer("max_skip_cycles", d.max_skip_cycles, lo=0, hi=10000),
    )


def _rt(t: Table, d: RtSettings) -> RtSettings:
    return RtSettings(
        enabled=t.boolean("enabled", d.enabled),
        priority=t.integer("priority", d.priority, lo=0, hi=99),
        cpus=tuple(t.int_list("cpus", list(d.cpus))),
        mlockall=t.boolean("mlockall", d.mlockall),
        gc=t.string("gc", d.gc, choices=("freeze", "disable", "keep")),
    )


def _log(t: Table, d: LogSettings) -> LogSettings:
    return LogSettings(
        max_bytes=t.integer("max_bytes", d.max_bytes, lo=4096),
        backups=t.integer("backups", d.backups, lo=0, hi=100000),
        flush_every=t.integer("flush_every", d.flush_every, lo=1),
    )


_READERS = {"controller": _controller, "predictor": _predictor, "failsafe": _failsafe, "recovery": _recovery,
            "plausibility": _plausibility, "reference": _reference, "loop": _loop, "watchdog": _watchdog,
            "estimator": _estimator, "send": _send, "rt": _rt, "log": _log}


def runtime_config_from_mapping(data: Mapping[str, Any], source: str = "<mapping>") -> RuntimeConfig:
    """Validate a parsed runtime TOML document (see the dataclasses for the keys).

    :raises RuntimeConfigError: for an unknown table or key or an invalid value (named).
    """
    unknown = sorted(set(data) - set(_SECTIONS))
    if unknown:
        raise RuntimeConfigError(f"{source}: unknown table(s): {', '.join(unknown)} (known: {', '.join(_SECTIONS)})")
    defaults = RuntimeConfig()
    sections: dict[str, Any] = {}
    for name in _SECTIONS:
        t = _table(data.get(name), name, source)
        sections[name] = _READERS[name](t, getattr(defaults, name))
        t.finish()
    return RuntimeConfig(source=source, **sections)


def check_runtime_with_problem(runtime: RuntimeConfig, problem: ProblemConfig) -> None:
    """The runtime settings that bound a quantity of the problem file, in order with it: the
    plausible pressure range ``[p_min, P_S + p_margin]`` of ``[plausibility]`` holds the ambient
    pressure ``[plant] P_0`` (a vented chamber) and the supply ``P_S``: a ``p_min`` at or above
    ``P_0`` makes every vented sample implausible, above ``P_S`` every sample (the loop would
    send the failsafe valve for ever). Only with the plausibility check enabled.

    :raises RuntimeConfigError: naming ``[plausibility] p_min``, the runtime file and the bound
    """
    s = runtime.plausibility
    if not s.enabled:
        return
    p_0 = problem.plant_constant("P_0") if "P_0" in problem.plant else None
    p_s = problem.plant_constant("P_S") if "P_S" in problem.plant else None
    where = f"{runtime.source}: [plausibility] p_min"
    if p_s is not None and not s.p_min < p_s + s.p_margin:
        raise RuntimeConfigError(f"{where}: must be below the pressure maximum P_S + p_margin = "
                                 f"{p_s + s.p_margin!r} Pa ([plant] P_S of {problem.source}), got {s.p_min!r}")
    if p_0 is not None and not s.p_min < p_0:
        raise RuntimeConfigError(f"{where}: must be below the ambient pressure [plant] P_0 = {p_0!r} Pa of "
                                 f"{problem.source} (a vented chamber would read implausible), got {s.p_min!r}")


def default_runtime_config_path() -> Optional[Path]:
    """``qempc.paths.config("runtime.toml")`` if that file exists, else None (built-in defaults)."""
    path = qempc.paths.config("runtime.toml")
    return path if path.is_file() else None


def load_runtime_config(path: str | os.PathLike | None = None) -> RuntimeConfig:
    """Read the runtime file; ``None`` gives the built-in defaults.

    :raises RuntimeConfigError: if the file cannot be read or parsed, or as
        :func:`runtime_config_from_mapping`.
    """
    if path is None:
        return RuntimeConfig()
    return runtime_config_from_mapping(read_toml(path, "runtime config", error=RuntimeConfigError), str(path))
