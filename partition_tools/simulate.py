"""Closed-loop simulation without CAN, for any problem: a steppable simulator and one result shape.

A :class:`Simulator` runs a problem's model in closed loop with any controller that has
the runtime's interface (:class:`runtime.controllers.Controller`: ``decide(x~) -> Decision``
with ``Decision.u`` the input level *value*): the explicit tree controller, the exact
quantized NMPC solved online, or any registered controller (:func:`make_controller`).
Every sampling period Ts (sample k, ``t_k = k Ts``) it

1. measures the plant in the design model's state coordinates (``Problem.state_names``) and
   adds the seeded measurement noise (``noise``: one standard deviation per state, SI);
2. builds the parameter vector x~_k from the measured state, ``t_k`` and the reference
   profile (:meth:`partition_tools.problem.Problem.parameters_at`: the problem's
   ``parameter_map`` hook or the naming rule);
3. takes the controller's input, a level value (a decision that is not a level, the
   "no move" of an infeasible state, is replaced by ``fallback``: default the previous
   input, at k = 0 the middle level ``levels[(L - 1) // 2]``), and holds it for Ts on the
   model: the design model (the problem's ``step`` kernel, ``model="design"``) or the
   problem's separate plant (``model="plant"``: the ``plant_model`` hook,
   :class:`partition_tools.problem.PlantModel`).

The loop is five lines, like do-mpc's simulator::

    sim = Simulator(problem, reference, s0=[0.3])
    xt = sim.reset()
    for _ in range(60):
        xt = sim.step(controller.decide(xt))
    result = sim.result()

:func:`simulate` is that loop; :func:`simulate_seeds` repeats it over noise seeds.

The record (:class:`SimulationResult`, one row per sample k = 0..n-1): ``t``, ``r``
(the sampled reference r(t_k)), ``y`` (the true output, output kernel of the true design
state), ``s`` (true design-model state), ``s_meas`` (as measured, with noise), ``xt``
(x~ the controller was given, from the measured state), ``u`` (the applied level value),
``cost`` (the stage cost of sample k), ``feasible`` / ``leaf`` (from the decision) and,
with a plant model, ``x_plant`` (its own state).

Metrics (:class:`Metrics`):

* ``cost``: the problem's closed-loop cost, the sum over k of its own stage cost
  ``l_s(s_0(x~_k)) + l_u(s_0(x~_k), u_k)`` (:meth:`Problem.stage_cost`, the compiled kernels
  the solver uses) at the *true* parameters x~_k (built from the true state and r(t_k)), where
  ``s_0 = init(x~_k)`` is the problem's own model state of that sample: the first stage of
  P2 at x~_k, charged against the sampled reference; no terminal term;
* ``violations``: samples k >= 1 (the initial state is given) whose true output lies outside
  ``[y_min, y_max]``; ``max_violation`` the largest distance outside (output units);
* ``switches``: samples k >= 1 with ``u_k != u_{k-1}``;
* ``infeasible`` (decisions flagged not feasible), ``fallbacks`` (decisions that were no
  level), ``rms_error`` / ``max_abs_error`` / ``final_abs_error`` of ``y - r``.

Over several noise seeds (:class:`SeedRuns`) every metric gets the mean and [min, max]
(:class:`Spread`).

Example: the double integrator from y = 0.5 m at rest to its reference 0 by the exact
NMPC, then the same loop with position noise over three seeds.

>>> from partition_tools.problems import double_integrator_problem
>>> problem = double_integrator_problem()
>>> controller = make_controller(problem, "exact")
>>> sim = Simulator(problem, Reference.constant(0.0), s0=[0.5, 0.0])
>>> xt = sim.reset()
>>> for _ in range(15):
...     xt = sim.step(controller.decide(xt))
>>> res = sim.result("exact")
>>> res.u.tolist()                          # brake, coast, a short push back, coast
[-1, -1, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 0, 0]
>>> [round(float(y), 2) for y in res.y[::3]]  # y at t = 0, 0.6, ..., 2.4 s
[0.5, 0.34, 0.12, -0.0, -0.02]
>>> m = res.metrics
>>> m.samples, m.violations, m.switches, round(m.cost, 3), round(m.final_abs_error, 3)
(15, 0, 5, 1.297, 0.02)
>>> import numpy as np                       # x~ = [e, v] with e = r - y, r = 0; init(x~) = s
>>> total = sum(problem.stage_cost(s, int(u), np.array([-s[0], s[1]])) for s, u in zip(res.s, res.u))
>>> bool(np.isclose(m.cost, total))
True
>>> def noisy():
...     return simulate_seeds(problem, controller, Reference.constant(0.0), 3.0, s0=[0.5, 0.0],
...                           noise={"y": 0.01}, seeds=range(3))
>>> runs = noisy()
>>> [r.metrics.cost for r in runs.runs] == [r.metrics.cost for r in noisy().runs]   # reproducible
True
>>> c = runs.metrics["cost"]                 # mean and [min, max] over the seeds
>>> c.min <= c.mean <= c.max, c.min < c.max
(True, True)
"""
from __future__ import annotations

import csv
import logging
import math
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Optional

import numpy as np

from qempc.tomlconf import read_text
from runtime.config import ProblemConfig
from runtime.controllers import (Controller, ControllerContext, Decision, ExplicitController, controller_class,
                                 known_controllers)
from runtime.errors import ControllerError
from runtime.tree import TreeArtifact

from .errors import PartitionToolsError
from .exact_controller import ExactController
from .problem import PlantModel, Problem

__all__ = ["SimulationError", "Reference", "Simulator", "Metrics", "SimulationResult", "Spread", "SeedRuns",
           "simulate", "simulate_seeds", "make_controller", "check_tree",
           "controller_names", "write_records", "MODELS", "sample_cost", "record_metrics", "initial_state"]

log = logging.getLogger(__name__)

#: The models :class:`Simulator` can run: the problem's kernels, or its ``plant_model`` hook.
MODELS = ("design", "plant")


class SimulationError(PartitionToolsError, ValueError):
    """Bad arguments to a closed-loop simulation (reference, initial state, noise, model, controller)."""


# ---------------------------------------------------------------------------
# reference profiles
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Reference:
    """A reference r(t): breakpoints ``(t, r)`` joined by straight lines; two breakpoints at the
    same time are a step (r is right-continuous); before the first breakpoint the first value,
    after the last the last value. SI units (the output's).

    >>> Reference.steps([(0.0, 0.4), (30.0, 0.6)])(29.9), Reference.steps([(0.0, 0.4), (30.0, 0.6)])(30.0)
    (0.4, 0.6)
    >>> Reference.ramps([(0.0, 0.0), (10.0, 1.0)])(2.5)
    0.25
    >>> Reference.parse("step:0=0.4,30=0.6,60=0.35").values
    (0.4, 0.4, 0.6, 0.6, 0.35)
    >>> Reference.parse("const:0.5")(1e6)
    0.5
    """

    times: tuple
    values: tuple
    name: str = "reference"

    def __post_init__(self) -> None:
        if not self.times or len(self.times) != len(self.values):
            raise SimulationError(f"reference {self.name!r}: needs at least one (t, r) breakpoint")
        t, r = np.asarray(self.times, dtype=float), np.asarray(self.values, dtype=float)
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(r))):
            raise SimulationError(f"reference {self.name!r}: times and values must be finite numbers")
        if np.any(np.diff(t) < 0):
            i = int(np.flatnonzero(np.diff(t) < 0)[0]) + 1
            raise SimulationError(f"reference {self.name!r}: time {t[i]} s goes back (previous {t[i - 1]} s)")

    @classmethod
    def constant(cls, r: float) -> "Reference":
        """r(t) = r."""
        return cls((0.0,), (float(r),), f"const:{float(r):g}")

    @classmethod
    def ramps(cls, points: Iterable[Sequence[float]], name: str = "ramp") -> "Reference":
        """Straight lines through the breakpoints ``(t, r)`` (a repeated time is a step)."""
        pts = [(float(t), float(r)) for t, r in points]
        return cls(tuple(t for t, _ in pts), tuple(r for _, r in pts), name)

    @classmethod
    def steps(cls, points: Iterable[Sequence[float]], name: str = "step") -> "Reference":
        """Piecewise constant: r = r_i from t_i until the next breakpoint's time."""
        times: list[float] = []
        values: list[float] = []
        for t, r in points:
            if times:
                times.append(float(t))
                values.append(values[-1])
            times.append(float(t))
            values.append(float(r))
        return cls(tuple(times), tuple(values), name)

    @classmethod
    def from_csv(cls, path: str | os.PathLike) -> "Reference":
        """A CSV file with a header row naming columns ``t`` and ``r``, one breakpoint per row
        (straight lines between rows; a repeated t is a step; ``#`` lines are comments).

        :raises SimulationError: a missing file, column or a value that is not a number.
        """
        p = Path(path)
        text = read_text(p, "reference file", SimulationError)   # size limit, UTF-8 or one error
        lines = [line for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")]
        rows = list(csv.DictReader(lines))
        if not rows or not {"t", "r"} <= {k.strip() for k in rows[0] if k}:
            raise SimulationError(f"reference file {p}: needs a header row with columns t and r and at least one row")
        pts = []
        for i, row in enumerate(rows, start=2):
            row = {k.strip(): v for k, v in row.items() if k}
            try:
                pts.append((float(row["t"]), float(row["r"])))
            except (TypeError, ValueError):
                raise SimulationError(f"reference file {p}: row {i}: t and r must be numbers, got "
                                      f"{row.get('t')!r}, {row.get('r')!r}") from None
        return cls.ramps(pts, p.stem)

    @classmethod
    def parse(cls, text: str) -> "Reference":
        """The command line's form: ``const:R``, ``step:T0=R0,T1=R1,...``, ``ramp:T0=R0,T1=R1,...``
        (times in s, values SI) or the path of a CSV file (:meth:`from_csv`).

        :raises SimulationError: for a malformed form (the message shows the expected one).
        """
        kind, sep, body = text.partition(":")
        if sep and kind in ("const", "step", "ramp"):
            try:
                if kind == "const":
                    return cls.constant(float(body))
                pts = [tuple(float(v) for v in item.split("=", 1)) for item in body.split(",") if item.strip()]
                if not pts or any(len(p) != 2 for p in pts):
                    raise ValueError
            except ValueError:
                raise SimulationError(f"profile {text!r}: expected const:R, step:T0=R0,T1=R1,... or "
                                      "ramp:T0=R0,T1=R1,... (times in s, values in SI units)") from None
            return (cls.steps if kind == "step" else cls.ramps)(pts, text)
        if Path(text).suffix.lower() == ".csv" or Path(text).exists():
            return cls.from_csv(text)
        raise SimulationError(f"profile {text!r}: not const:R, step:..., ramp:... nor an existing CSV file")

    def __call__(self, t: float) -> float:
        """r(t)."""
        ts = self.times
        if t < ts[0]:
            return float(self.values[0])
        j = int(np.searchsorted(ts, t, side="right")) - 1
        if j >= len(ts) - 1:
            return float(self.values[-1])
        t0, t1, r0, r1 = ts[j], ts[j + 1], self.values[j], self.values[j + 1]
        return float(r0 + (r1 - r0) * (t - t0) / (t1 - t0))

    value = __call__


# ---------------------------------------------------------------------------
# results
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Metrics:
    """The metrics of one closed-loop run (module doc for the definitions)."""

    samples: int
    cost: float  #: closed-loop sum of the problem's stage cost
    cost_per_sample: float
    violations: int  #: samples k >= 1 with the true output outside [y_min, y_max]
    max_violation: float  #: largest distance outside [y_min, y_max] (0: none)
    switches: int  #: input changes u_k != u_{k-1}
    infeasible: int  #: decisions flagged not feasible
    fallbacks: int  #: decisions that were no level (``fallback`` applied)
    rms_error: float  #: RMS of y - r
    max_abs_error: float
    final_abs_error: float  #: |y - r| at the last sample

    def as_dict(self) -> dict[str, float]:
        """The metrics as a plain dict (JSON-able)."""
        return asdict(self)


@dataclass(frozen=True)
class SimulationResult:
    """One closed-loop run: the record (one row per sample, module doc) and its :class:`Metrics`."""

    problem: str
    controller: str
    seed: int
    model: str  #: "design" or "plant"
    Ts: float
    state_names: tuple
    param_names: tuple
    plant_names: tuple  #: names of ``x_plant`` (empty for the design model)
    t: np.ndarray  #: (n,) [s]
    r: np.ndarray  #: (n,) sampled reference
    y: np.ndarray  #: (n,) true output
    s: np.ndarray  #: (n, n_state) true design-model state
    s_meas: np.ndarray  #: (n, n_state) measured state (with noise)
    xt: np.ndarray  #: (n, n_params) x~ given to the controller
    u: np.ndarray  #: (n,) applied level value
    cost: np.ndarray  #: (n,) stage cost of each sample
    feasible: np.ndarray  #: (n,) bool, the decision's flag
    leaf: np.ndarray  #: (n,) int, the decision's leaf (-1: none)
    x_plant: np.ndarray  #: (n, n_plant) plant state (shape (n, 0) for the design model)
    metrics: Metrics

    def columns(self) -> dict[str, np.ndarray]:
        """The record as named columns (the CSV's): ``k, t, r, y, u, cost, feasible, leaf``, then
        ``s_<state>``, ``m_<state>`` (measured), ``x_<parameter>`` and ``p_<plant state>``."""
        out: dict[str, np.ndarray] = {"k": np.arange(self.t.size), "t": self.t, "r": self.r, "y": self.y,
                                      "u": self.u, "cost": self.cost, "feasible": self.feasible.astype(int),
                                      "leaf": self.leaf}
        for prefix, names, arr in (("s", self.state_names, self.s), ("m", self.state_names, self.s_meas),
                                   ("x", self.param_names, self.xt), ("p", self.plant_names, self.x_plant)):
            for i, name in enumerate(names):
                out[f"{prefix}_{name}"] = arr[:, i]
        return out


@dataclass(frozen=True)
class Spread:
    """Mean and [min, max] of one metric over the noise seeds."""

    mean: float
    min: float
    max: float

    def as_dict(self) -> dict[str, float]:
        return {"mean": self.mean, "min": self.min, "max": self.max}


@dataclass(frozen=True)
class SeedRuns:
    """The runs of one controller over several noise seeds and each metric's :class:`Spread`."""

    runs: list
    metrics: dict = field(default_factory=dict)  #: metric name -> Spread

    @classmethod
    def of(cls, runs: Sequence[SimulationResult]) -> "SeedRuns":
        """Aggregate runs (at least one)."""
        if not runs:
            raise SimulationError("no runs to aggregate (give at least one seed)")
        spread = {}
        for f in fields(Metrics):
            v = np.array([getattr(r.metrics, f.name) for r in runs], dtype=float)
            spread[f.name] = Spread(float(np.mean(v)), float(np.min(v)), float(np.max(v)))
        return cls(list(runs), spread)

    def as_dict(self) -> dict[str, Any]:
        """``{"seeds", "mean", "min", "max", "per_seed"}`` (JSON-able)."""
        return {"seeds": [r.seed for r in self.runs],
                "mean": {k: s.mean for k, s in self.metrics.items()},
                "min": {k: s.min for k, s in self.metrics.items()},
                "max": {k: s.max for k, s in self.metrics.items()},
                "per_seed": [{"seed": r.seed, **r.metrics.as_dict()} for r in self.runs]}


# ---------------------------------------------------------------------------
# the simulator
# ---------------------------------------------------------------------------
def _design_plant(problem: Problem) -> PlantModel:
    """The design model (the ``step`` kernel over one Ts) as a :class:`PlantModel`."""
    step, theta = problem.kernels.step, problem.theta

    def advance(x: np.ndarray, u: int, duration: float) -> np.ndarray:
        out = np.empty_like(x)
        step(x, int(u), theta, out)
        return out

    return PlantModel(state_names=(), initial=lambda s0: np.array(s0, dtype=np.float64), advance=advance,
                      measure=lambda x: x, description="design model")


def _noise_vector(problem: Problem, noise: Any) -> np.ndarray:
    if noise is None:
        return np.zeros(problem.n_state)
    if isinstance(noise, Mapping):
        bad = sorted(set(noise) - set(problem.state_names))
        if bad:
            raise SimulationError(f"noise: {bad} are not states of {problem.name!r} ({list(problem.state_names)})")
        std = np.array([float(noise.get(n, 0.0)) for n in problem.state_names])
    else:
        std = np.broadcast_to(np.asarray(noise, dtype=float), (problem.n_state,)).copy() \
            if np.ndim(noise) == 0 or np.size(noise) == problem.n_state else None
        if std is None:
            raise SimulationError(f"noise: expected {problem.n_state} standard deviations "
                                  f"({list(problem.state_names)}), got {np.size(noise)}")
    if not np.all(np.isfinite(std)) or np.any(std < 0):
        raise SimulationError(f"noise: standard deviations must be finite and >= 0, got {std.tolist()}")
    return std


class Simulator:
    """A steppable closed loop of a problem's model (module doc).

    :param problem: the problem (model, cost, levels, constraints, the simulation hooks).
    :param reference: r(t), a :class:`Reference` or any callable of t [s].
    :param s0: initial design-model state (``state_names`` order, SI); default ``init`` of the
        centre of the box X (which may not be consistent with ``reference``: give it).
    :param model: ``"design"`` (the kernels) or ``"plant"`` (``problem.plant_model``), or a
        :class:`~partition_tools.problem.PlantModel`.
    :param noise: measurement noise, standard deviation per design-model state (a sequence, a
        scalar for all, or ``{name: std}``); None: none.
    :param seed: seed of the noise (``numpy.random.default_rng``).
    :param fallback: level applied when a decision is no level; None: the previous input.
    :raises SimulationError: for a bad ``s0``, ``model``, ``noise`` or ``fallback``.
    """

    def __init__(self, problem: Problem, reference: Callable[[float], float], *, s0: Sequence[float] | None = None,
                 model: str | PlantModel = "design", noise: Any = None, seed: int = 0,
                 fallback: int | None = None) -> None:
        self.problem = problem
        self.reference = reference
        if isinstance(model, PlantModel):
            self.plant, self.model = model, "plant"
        elif model == "design":
            self.plant, self.model = _design_plant(problem), "design"
        elif model == "plant":
            if problem.plant_model is None:
                raise SimulationError(f"problem {problem.name!r} has no plant model (Problem.plant_model); "
                                      "simulate the design model")
            self.plant, self.model = problem.plant_model, "plant"
        else:
            raise SimulationError(f"model must be one of {', '.join(MODELS)} or a PlantModel, got {model!r}")
        if s0 is None:
            s0 = self._init(0.5 * (problem.box_lo + problem.box_hi))
        s0 = np.asarray(s0, dtype=np.float64).reshape(-1)
        if s0.shape != (problem.n_state,) or not np.all(np.isfinite(s0)):
            raise SimulationError(f"s0: expected {problem.n_state} finite values ({list(problem.state_names)}), "
                                  f"got {s0.tolist()}")
        self.s0 = s0
        self.noise = _noise_vector(problem, noise)
        self.seed = int(seed)
        levels = problem.levels.tolist()
        if fallback is not None and int(fallback) not in levels:
            raise SimulationError(f"fallback {fallback!r} is not a level {levels}")
        self.fallback = None if fallback is None else int(fallback)
        self.reset()

    # -- the loop ---------------------------------------------------------------
    def reset(self) -> np.ndarray:
        """Back to t = 0 at ``s0`` with a fresh noise generator; returns x~_0 (measured)."""
        self._rng = np.random.default_rng(self.seed)
        self._x = np.array(self.plant.initial(self.s0.copy()), dtype=np.float64)
        self.k = 0
        self._u_prev: Optional[int] = None
        self._rows: list[tuple] = []
        self._measure()
        return self._xt.copy()

    @property
    def t(self) -> float:
        """Time of the current sample [s]."""
        return self.k * self.problem.Ts

    def _init(self, xt: np.ndarray) -> np.ndarray:
        return initial_state(self.problem, xt)

    def _measure(self) -> None:
        p = self.problem
        self._s_true = np.ascontiguousarray(self.plant.measure(self._x), dtype=np.float64).copy()
        noise = self._rng.standard_normal(p.n_state) * self.noise if np.any(self.noise) else 0.0
        self._s_meas = self._s_true + noise
        self._xt = p.parameters_at(self._s_meas, self.t, self.reference)

    def step(self, decision: Decision | int) -> np.ndarray:
        """Apply a decision (or a level value) for one Ts; record the sample; returns the next x~.

        :raises SimulationError: if ``decision`` is not a Decision or an integer.
        """
        p = self.problem
        try:
            u = int(decision.u if isinstance(decision, Decision) else decision)
        except (TypeError, ValueError):
            raise SimulationError(f"step: expected a runtime Decision or a level value, got {decision!r}") from None
        feasible = bool(decision.feasible) if isinstance(decision, Decision) else True
        leaf = int(decision.leaf) if isinstance(decision, Decision) else -1
        levels = p.levels.tolist()
        fell_back = u not in levels
        if fell_back:
            u = self.fallback if self.fallback is not None else (
                self._u_prev if self._u_prev is not None else levels[(len(levels) - 1) // 2])
        t, r = self.t, float(self.reference(self.t))
        y, cost = sample_cost(p, self._s_true, t, self.reference, u)
        self._rows.append((t, r, y, self._s_true, self._s_meas, self._xt, u, cost, feasible, leaf,
                           self._x.copy(), fell_back))
        self._x = np.array(self.plant.advance(self._x, u, p.Ts), dtype=np.float64)
        self._u_prev = u
        self.k += 1
        self._measure()
        return self._xt.copy()

    # -- the record ---------------------------------------------------------------
    def result(self, controller: str = "") -> SimulationResult:
        """The record so far and its :class:`Metrics`."""
        p = self.problem
        rows = self._rows
        n = len(rows)

        def col(i: int, dtype: Any = float) -> np.ndarray:
            return np.array([row[i] for row in rows], dtype=dtype)

        def mat(i: int, width: int) -> np.ndarray:
            return np.array([row[i] for row in rows], dtype=float).reshape(n, width)

        t, r, y, u, cost = col(0), col(1), col(2), col(6, np.int64), col(7)
        feasible, leaf, fell_back = col(8, bool), col(9, np.int64), col(11, bool)
        plant_names = tuple(self.plant.state_names) if self.model == "plant" else ()
        x_plant = mat(10, len(plant_names)) if plant_names else np.zeros((n, 0))
        metrics = record_metrics(p, r, y, u, cost, feasible, fell_back)
        return SimulationResult(
            problem=p.name, controller=controller, seed=self.seed, model=self.model, Ts=p.Ts,
            state_names=tuple(p.state_names), param_names=tuple(p.param_names), plant_names=plant_names,
            t=t, r=r, y=y, s=mat(3, p.n_state), s_meas=mat(4, p.n_state), xt=mat(5, p.n_params), u=u, cost=cost,
            feasible=feasible, leaf=leaf, x_plant=x_plant, metrics=metrics)


def sample_cost(problem: Problem, s_true: np.ndarray, t: float, reference: Callable[[float], float],
                u: int) -> tuple[float, float]:
    """(y, stage cost) of one sample: the problem's output and cost of its true design state."""
    p = problem
    xt_true = p.parameters_at(s_true, t, reference)
    return float(p.kernels.output(s_true, p.theta)), p.stage_cost(initial_state(p, xt_true), u, xt_true)


def initial_state(problem: Problem, xt: np.ndarray) -> np.ndarray:
    """The design model's initial state s_0 of the parameter vector ``xt`` (the ``init`` kernel)."""
    s = np.empty(problem.n_state, dtype=np.float64)
    problem.kernels.init(np.ascontiguousarray(xt, dtype=np.float64), problem.theta, s)
    return s


def record_metrics(problem: Problem, r: np.ndarray, y: np.ndarray, u: np.ndarray, cost: np.ndarray,
                   feasible: np.ndarray, fell_back: np.ndarray) -> Metrics:
    """The :class:`Metrics` of a closed-loop record (one entry per sample), wherever it was run
    (this simulator, or the HIL over CAN)."""
    p = problem
    n = len(y)
    err = y - r
    later = y[1:]
    outside = np.maximum(np.maximum(p.y_min - later, later - p.y_max), 0.0) if n > 1 else np.zeros(0)
    return Metrics(
        samples=n, cost=float(np.sum(cost)), cost_per_sample=float(np.mean(cost)) if n else math.nan,
        violations=int(np.count_nonzero(outside > 0)), max_violation=float(np.max(outside, initial=0.0)),
        switches=int(np.count_nonzero(np.diff(u))), infeasible=int(np.count_nonzero(~feasible)),
        fallbacks=int(np.count_nonzero(fell_back)),
        rms_error=float(np.sqrt(np.mean(err ** 2))) if n else math.nan,
        max_abs_error=float(np.max(np.abs(err), initial=0.0)),
        final_abs_error=float(abs(err[-1])) if n else math.nan)


def _samples(problem: Problem, duration: float) -> int:
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise SimulationError(f"duration must be a positive number of seconds, got {duration!r}")
    return max(1, int(round(duration / problem.Ts)))


def simulate(problem: Problem, controller: Controller, reference: Callable[[float], float], duration: float, *,
             s0: Sequence[float] | None = None, model: str | PlantModel = "design", noise: Any = None,
             seed: int = 0, fallback: int | None = None, name: str | None = None) -> SimulationResult:
    """One closed-loop run of ``round(duration / Ts)`` samples (the :class:`Simulator` loop); the
    controller is reset first. ``name`` labels the result (default the controller's ``name``).

    :raises SimulationError: for bad arguments (:class:`Simulator`, ``duration``).
    """
    n = _samples(problem, duration)
    sim = Simulator(problem, reference, s0=s0, model=model, noise=noise, seed=seed, fallback=fallback)
    controller.reset()
    xt = sim.reset()
    for _ in range(n):
        xt = sim.step(controller.decide(xt))
    result = sim.result(name or getattr(controller, "name", type(controller).__name__))
    log.debug("%s on %s, seed %d: cost %.6g, %d violations, %d switches", result.controller, problem.name, seed,
              result.metrics.cost, result.metrics.violations, result.metrics.switches)
    return result


def simulate_seeds(problem: Problem, controller: Controller, reference: Callable[[float], float], duration: float,
                   *, seeds: Iterable[int] = range(5), **kwargs: Any) -> SeedRuns:
    """:func:`simulate` once per noise seed (keyword arguments as there); the runs and their spread.

    :raises SimulationError: for bad arguments or no seeds.
    """
    return SeedRuns.of([simulate(problem, controller, reference, duration, seed=int(s), **kwargs) for s in seeds])


# ---------------------------------------------------------------------------
# controllers
# ---------------------------------------------------------------------------
def check_tree(problem: Problem, tree: TreeArtifact | str | os.PathLike) -> TreeArtifact:
    """The tree (loaded from a path if needed) after checking it belongs to ``problem``: problem
    hash of the raw ``[plant]``/``[problem]`` tables, box X, levels, horizon.

    :raises runtime.errors.ArtifactError: the file cannot be read or fails the artifact's checks.
    :raises runtime.errors.ArtifactMismatch: the tree is of another problem (what differs).
    """
    tree = tree if isinstance(tree, TreeArtifact) else TreeArtifact.load(tree)
    tree.check_matches(problem_hash=problem.source_hash(), box=(problem.box_lo, problem.box_hi),
                       levels=problem.levels.tolist(), horizon=problem.horizon)
    return tree


def _problem_config(problem: Problem) -> ProblemConfig:
    """The runtime's view of the problem (raw tables for the hash, the common keys) for a registered
    controller's context; ``e_sat`` is the clutch's key, +inf where a problem has none."""
    spec = problem.spec
    return ProblemConfig(source=f"problem {problem.name!r}", plant=dict(problem.raw.get("plant", {})),
                         problem=dict(problem.raw.get("problem", {})), Ts=problem.Ts,
                         e_sat=float(spec.get("e_sat", math.inf)), levels=tuple(problem.levels.tolist()),
                         box_lo=tuple(problem.box_lo.tolist()), box_hi=tuple(problem.box_hi.tolist()),
                         y_min=problem.y_min, y_max=problem.y_max, horizon=problem.horizon,
                         preview=spec.get("preview", "none"),
                         preview_samples=int(spec.get("preview_samples", problem.horizon)))


def controller_names() -> list[str]:
    """The names :func:`make_controller` accepts (besides ``"module:Class"``)."""
    return sorted({"explicit", "exact", *known_controllers()})


def make_controller(problem: Problem, name: str = "explicit", *, tree: TreeArtifact | str | os.PathLike | None = None,
                    options: Mapping[str, Any] | None = None) -> Controller:
    """A controller for ``problem`` by name.

    ``"explicit"``: the tree controller of ``tree`` (checked with :func:`check_tree`);
    ``"exact"``: the exact NMPC (:class:`~partition_tools.exact_controller.ExactController`, options ``warm_start``);
    any other registered name or ``"module:Class"`` through :mod:`runtime.registry`
    (:func:`runtime.controllers.controller_class`), built by its ``from_config`` with the
    problem's tables, ``options`` and the checked tree if given.

    :raises ControllerError: unknown name, a tree missing for a controller that needs one, bad options.
    :raises runtime.errors.ArtifactError: the tree cannot be read or is of another problem.
    """
    options = dict(options or {})
    checked = None if tree is None else check_tree(problem, tree)
    if name == "exact":
        bad = sorted(set(options) - {"warm_start"})
        if bad:
            raise ControllerError(f"controller 'exact': unknown option(s) {bad} (known: warm_start)")
        return ExactController(problem, **options)
    if name == "explicit":
        if checked is None:
            raise ControllerError("controller 'explicit' needs a tree artifact (--tree)")
        if options:
            raise ControllerError(f"controller 'explicit' takes no options, got {sorted(options)}")
        return ExplicitController(checked)
    cls = controller_class(name)
    if cls.requires_tree and checked is None:
        raise ControllerError(f"controller {name!r} needs a tree artifact (--tree)")
    ctx = ControllerContext(problem=_problem_config(problem), options=options, tree=checked,
                            tree_path=None if tree is None or isinstance(tree, TreeArtifact) else str(tree))
    controller = cls.from_config(ctx)
    if not isinstance(controller, Controller):
        raise ControllerError(f"controller {name!r}: from_config returned {type(controller).__name__}")
    return controller


# ---------------------------------------------------------------------------
# files
# ---------------------------------------------------------------------------
def write_records(results: Iterable[SimulationResult], path: str | os.PathLike) -> Path:
    """One CSV of every run: columns ``controller, seed`` and :meth:`SimulationResult.columns`."""
    results = list(results)
    path = Path(path)
    header: list[str] = ["controller", "seed"]
    cols = [r.columns() for r in results]
    for c in cols:
        header += [k for k in c if k not in header]
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for res, c in zip(results, cols):
            for i in range(res.t.size):
                w.writerow([res.controller, res.seed] + [_cell(c[k][i]) if k in c else "" for k in header[2:]])
    return path


def _cell(v: Any) -> Any:
    if isinstance(v, (np.floating, float)):
        return repr(float(v))
    if isinstance(v, (np.integer, np.bool_)):
        return int(v)
    return v


# ---------------------------------------------------------------------------
# several controllers (the command line's comparison)
# ---------------------------------------------------------------------------
def simulate_controllers(problem: Problem, controllers: Mapping[str, Controller], reference: Callable[[float], float],
                         duration: float, *, seeds: Iterable[int] = (0,), **kwargs: Any) -> dict[str, SeedRuns]:
    """:func:`simulate_seeds` of every controller (name -> controller) on the same seeds.

    :raises SimulationError: for bad arguments (:func:`simulate`).
    """
    seeds = [int(s) for s in seeds]
    return {name: SeedRuns.of([simulate(problem, c, reference, duration, seed=s, name=name, **kwargs)
                               for s in seeds]) for name, c in controllers.items()}


def cost_ratios(runs: Mapping[str, SeedRuns], baseline: str = "exact") -> dict[str, dict[str, float]]:
    """Per controller but ``baseline``: its closed-loop cost over the baseline's on the same seed,
    ``{"mean", "min", "max", "of_means"}`` (empty without the baseline)."""
    if baseline not in runs:
        return {}
    base = {r.seed: r.metrics.cost for r in runs[baseline].runs}
    out = {}
    for name, sr in runs.items():
        if name == baseline:
            continue
        q = np.array([r.metrics.cost / base[r.seed] for r in sr.runs if base.get(r.seed)], dtype=float)
        if q.size:
            out[name] = {"mean": float(np.mean(q)), "min": float(np.min(q)), "max": float(np.max(q)),
                         "of_means": sr.metrics["cost"].mean / runs[baseline].metrics["cost"].mean}
    return out


def simulation_report(problem: Problem, runs: Mapping[str, SeedRuns], **context: Any) -> dict[str, Any]:
    """The JSON of a comparison: ``problem``, ``context`` (profile, duration, noise, ...), per controller
    :meth:`SeedRuns.as_dict` and ``cost_ratio_vs_exact`` (:func:`cost_ratios`)."""
    return {"problem": problem.name, "problem_hash": problem.source_hash(), "Ts": problem.Ts,
            "levels": problem.levels.tolist(), "y_min": problem.y_min, "y_max": problem.y_max,
            "state_names": list(problem.state_names), "param_names": list(problem.param_names),
            **context, "controllers": {name: sr.as_dict() for name, sr in runs.items()},
            "cost_ratio_vs_exact": cost_ratios(runs)}
