"""The quantized NMPC problem P1/P2 (paper section 2) as one object.

A :class:`Problem` states, for a discrete-time model with a quantized input:

* the model step ``s_{k+1} = f(s_k, u_k)`` and the initial state ``s_0(x~)``;
* the (scalar) output map ``y = C s`` and the reference ``r(x~)``;
* the quantization levels ``U^A`` (sorted ascending) and the horizon ``N``;
* the cost ``J = sum_{k=0}^{N-1} [l_s(s_k) + l_u(s_k, u_k)] + l_N(s_N)`` with
  every term non-negative (the state part ``l_s`` and the input part ``l_u`` of
  the stage cost are separate so the branch and bound can count ``l_s(s_k)``
  before choosing ``u_k``);
* the output constraints ``y_min <= y_k <= y_max`` for ``k = 1..N`` (4) and the
  optional terminal constraint (6) ``|y_N - r| <= delta`` (``delta = inf``: none);
* the parameter vector x~ (names, units) and its box ``X = [box_lo, box_hi]``.

Two optional hooks serve closed-loop simulation (:mod:`partition_tools.simulate`),
not the solver:

* :attr:`Problem.parameter_map`: how x~ is built from the (measured) model state,
  the time and the reference profile, ``parameter_map(s, t, reference) -> x~``
  (:data:`ParameterMap`). Without it :meth:`Problem.parameters_at` applies the
  naming rule: a parameter named like a model state takes that state's value,
  ``r`` the reference ``r(t)``, ``e`` the error ``r(t) - y`` (``y`` the output
  kernel). That covers the tank ([h, r]), the double integrator ([e, v]) and the
  clutch without preview ([e, v, p_A, r]).
* :attr:`Problem.plant_model`: a separate simulation plant (:class:`PlantModel`,
  e.g. the clutch's 5th-order model), stepped in its own state and measured in the
  design model's state coordinates; without it the design model (the kernels) is
  simulated.

The model and cost are numba-compiled *kernels* with fixed signatures
(:data:`SIG_INIT` ...); one generic compiled solver (:mod:`partition_tools.nip`)
takes them as first-class function arguments, so every instance shares the
same solver and its on-disk compilation cache. Problem constants are packed in
``theta`` (float64 vector) which every kernel receives.

This module is generic: the class, the kernel signatures and the reader of
the ``[plant]`` / ``[problem]`` tables (:func:`read_problem_tables`). The
``[problem]`` keys every problem has are validated by the runtime's readers
(:func:`runtime.config.read_common_keys`, :func:`runtime.config.read_box`: the
runtime reads the same table), part of this module's API for problem authors
(``examples/tank/tank.py``). The instances live in :mod:`partition_tools.problems`
(the clutch of paper section 4.2 and a small double integrator), which also
dispatches a config on its ``[problem] name``.

Floating-point convention (shared by every routine of the solver): the cost of
a sequence is the left fold ``((l_s(s_0) + l_u(s_0,u_0)) + l_s(s_1)) + ... +
l_N(s_N)``, so partial sums are exact lower bounds of the full sum.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from qempc.tomlconf import Table, read_toml
from runtime.config import read_box, read_common_keys
from runtime.hashing import problem_hash
from runtime.tree import no_move_value

from .errors import PartitionConfigError, SolverError

try:  # numba is required for partition_tools (the ``tools`` extra)
    import numba
    from numba import types as _nt
except ImportError:  # pragma: no cover
    numba = None
    _nt = None

__all__ = [
    "Problem", "Kernels", "ProblemTables", "compile_kernels", "module_kernels", "read_problem_tables",
    "read_common_keys", "read_box", "make_problem", "SIG_INIT", "SIG_STEP", "SIG_STAGE_STATE",
    "SIG_STAGE_INPUT", "SIG_TERMINAL", "SIG_OUTPUT", "SIG_REFERENCE", "KERNEL_SIGNATURES", "KERNEL_ARITY",
    "PlantModel", "ParameterMap",
]

# ---------------------------------------------------------------------------
# kernel signatures (explicit, so the generic solver compiles once and caches)
# ---------------------------------------------------------------------------
if _nt is not None:
    _V = _nt.float64[::1]
    #: init(xt, theta, s_out): initial model state s_0 from the parameter vector x~.
    SIG_INIT = _nt.void(_V, _V, _V)
    #: step(s, u, theta, s_out): s_out = f(s, u) (one sampling period).
    SIG_STEP = _nt.void(_V, _nt.int64, _V, _V)
    #: stage_state(s, xt, theta) -> l_s(s) >= 0 (state part of the stage cost).
    SIG_STAGE_STATE = _nt.float64(_V, _V, _V)
    #: stage_input(s, u, xt, theta) -> l_u(s, u) >= 0 (input part of the stage cost).
    SIG_STAGE_INPUT = _nt.float64(_V, _nt.int64, _V, _V)
    #: terminal(s, xt, theta) -> l_N(s) >= 0.
    SIG_TERMINAL = _nt.float64(_V, _V, _V)
    #: output(s, theta) -> y (scalar output).
    SIG_OUTPUT = _nt.float64(_V, _V)
    #: reference(xt, theta) -> r (for the terminal constraint (6)).
    SIG_REFERENCE = _nt.float64(_V, _V)
else:  # pragma: no cover
    SIG_INIT = SIG_STEP = SIG_STAGE_STATE = SIG_STAGE_INPUT = None
    SIG_TERMINAL = SIG_OUTPUT = SIG_REFERENCE = None

#: The kernel signatures in :class:`Kernels` order.
KERNEL_SIGNATURES = (SIG_INIT, SIG_STEP, SIG_STAGE_STATE, SIG_STAGE_INPUT, SIG_TERMINAL, SIG_OUTPUT,
                     SIG_REFERENCE)


class Kernels(NamedTuple):
    """The compiled model/cost of a problem (numba dispatchers with the SIG_* signatures).

    ``kernel.py_func`` is the plain Python function each was compiled from.
    """

    init: Callable
    step: Callable
    stage_state: Callable
    stage_input: Callable
    terminal: Callable
    output: Callable
    reference: Callable


def compile_kernels(**pyfuncs: Callable) -> Kernels:
    """njit-compile plain numba-compatible functions with the kernel signatures (cached).

    :raises ImportError: without numba.
    :raises TypeError: if a kernel of :class:`Kernels` is missing.
    :raises PartitionConfigError: if a kernel is not callable, has the wrong arity or does not
        compile (named).
    """
    if numba is None:  # pragma: no cover
        raise ImportError("partition_tools needs numba (install the 'tools' extra)")
    missing = [name for name in Kernels._fields if name not in pyfuncs]
    if missing:
        raise TypeError(f"compile_kernels: missing kernel(s) {', '.join(missing)}")
    return Kernels(*(_compile_kernel(name, pyfuncs[name], sig)
                     for name, sig in zip(Kernels._fields, KERNEL_SIGNATURES)))


#: Number of arguments of each kernel, in :class:`Kernels` order (see the SIG_* docs).
KERNEL_ARITY = {"init": 3, "step": 4, "stage_state": 3, "stage_input": 4, "terminal": 3, "output": 2,
                "reference": 2}


def _kernel_label(name: str, func: Any) -> str:
    qual = getattr(func, "__qualname__", None) or repr(func)
    return f"kernel {name!r} ({getattr(func, '__module__', '?')}.{qual})"


def _compile_kernel(name: str, func: Any, sig: Any) -> Callable:
    """njit one kernel; a wrong arity or a numba typing/compile error is a PartitionConfigError naming it."""
    label = _kernel_label(name, func)
    if not callable(func):
        raise PartitionConfigError(f"{label} is not callable")
    import inspect
    try:
        params = inspect.signature(func).parameters.values()
    except (TypeError, ValueError):
        params = None
    if params is not None:
        positional = [p for p in params if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
        if (len(positional) != KERNEL_ARITY[name]
                or any(p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD, p.KEYWORD_ONLY) for p in params)):
            raise PartitionConfigError(f"{label} must take exactly {KERNEL_ARITY[name]} positional arguments "
                              f"(signature {sig}), got {len(positional)}")
    try:
        return numba.njit(sig, cache=True)(func)
    except numba.core.errors.NumbaError as exc:
        lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
        lines = [line for line in lines if not line.startswith("Failed in nopython mode pipeline")]
        text = " ".join(lines)
        text = text if len(text) <= 400 else text[:397] + "..."
        raise PartitionConfigError(f"{label} does not compile with numba as {sig}: "
                          f"{type(exc).__name__}: {text}") from exc


@functools.cache
def module_kernels(module_name: str) -> Kernels:
    """The compiled kernels of a problem module: its functions named like the fields of
    :class:`Kernels` (``init``, ``step``, ...), compiled once per process.

    :raises PartitionConfigError: if the module lacks a kernel function or one does not compile
        (as :func:`compile_kernels`).
    :raises ImportError: without numba.
    """
    module = sys.modules[module_name]
    missing = [name for name in Kernels._fields if not hasattr(module, name)]
    if missing:
        raise PartitionConfigError(f"problem module {module_name!r} has no kernel function(s) {', '.join(missing)}")
    return compile_kernels(**{name: getattr(module, name) for name in Kernels._fields})



# ---------------------------------------------------------------------------
# closed-loop simulation hooks (partition_tools.simulate)
# ---------------------------------------------------------------------------
#: ``parameter_map(s, t, reference) -> x~``: the parameter vector (n_params,) the controller
#: gets at time ``t`` [s] from the model state ``s`` (the design model's state, in
#: ``state_names`` order, as measured) and the reference profile ``reference`` (a callable
#: ``r(t)`` [SI], so a previewing problem can read ``reference(t + L Ts)``).
ParameterMap = Callable[[np.ndarray, float, Callable[[float], float]], np.ndarray]


@dataclass(frozen=True)
class PlantModel:
    """A simulation plant separate from the design model (the hook :attr:`Problem.plant_model`).

    The closed-loop simulator (:mod:`partition_tools.simulate`) holds the plant's own state
    ``x`` (any length, named ``state_names``) and, every sampling period Ts, measures it in the
    design model's coordinates, builds x~, asks the controller and holds its input for Ts:

    * ``initial(s0) -> x``: the plant state for a design-model state ``s0`` (``Problem.state_names``
      order), e.g. the clutch's [y, v, p_A] -> [y, v, p_A, p_B, z];
    * ``advance(x, u, duration) -> x``: the plant state after holding the input level *value*
      ``u`` (an element of ``Problem.levels``, not its index) for ``duration`` [s] (may update
      ``x`` in place and return it; the simulator copies what it records);
    * ``measure(x) -> s``: the design-model state (``Problem.state_names`` order, SI) that a
      sensor would report, before measurement noise.

    Delays, valve dynamics or unmodelled states live inside ``x`` and ``advance``.
    A problem module passes one to :func:`make_problem` (``plant_model=...``).
    """

    state_names: tuple  #: names of the plant state x
    initial: Callable[[np.ndarray], np.ndarray]
    advance: Callable[[np.ndarray, int, float], np.ndarray]
    measure: Callable[[np.ndarray], np.ndarray]
    description: str = ""

# ---------------------------------------------------------------------------
# the problem object
# ---------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Problem:
    """A quantized NMPC problem P2 with a box X of parameters (see the module doc).

    Array attributes: ``levels`` (L,) int64 ascending, ``box_lo``/``box_hi`` (n,)
    float64, ``theta`` (n_theta,) float64. ``kernels`` are the compiled model
    and cost (:class:`Kernels`). Built by the constructors of
    :mod:`partition_tools.problems` (through :func:`make_problem`).
    """

    name: str
    plant: dict  #: resolved [plant] table (JSON-able, every value explicit)
    spec: dict  #: resolved [problem] table (JSON-able, every value explicit)
    horizon: int  #: N
    levels: np.ndarray  #: U^A, (L,) int64, ascending
    y_min: float  #: output lower bound, k = 1..N
    y_max: float  #: output upper bound, k = 1..N
    delta: float  #: terminal constraint (6) |y_N - r| <= delta; inf = none
    param_names: tuple  #: names of the entries of x~
    param_units: tuple  #: SI units of the entries of x~
    box_lo: np.ndarray  #: (n,) lower corner of X
    box_hi: np.ndarray  #: (n,) upper corner of X
    state_names: tuple  #: names of the model state s
    Ts: float  #: sampling time [s]
    theta: np.ndarray  #: packed constants passed to every kernel
    kernels: Kernels
    description: str = ""
    #: the raw ``[plant]`` / ``[problem]`` tables as read (for :meth:`source_hash`)
    raw: dict = dataclasses.field(default_factory=dict)
    #: named regions of X for a region-dependent depth budget (``[builder] focus``):
    #: ``name -> test(lo, hi, width) -> bool``, True when the box [lo, hi] (SI, (n,))
    #: meets the region; ``width`` is ``[builder] focus_width``
    regions: dict = dataclasses.field(default_factory=dict)
    #: named partition coordinates (``[builder] coordinates``, :mod:`partition_tools.space`):
    #: ``name -> runtime.coordinates.AxisOffset`` over the parameters x~
    coordinates: dict = dataclasses.field(default_factory=dict)
    #: closed-loop simulation: x~ from the model state, time and reference (:data:`ParameterMap`);
    #: None: the naming rule of :meth:`parameters_at`
    parameter_map: Callable | None = None
    #: closed-loop simulation: a separate plant (:class:`PlantModel`); None: only the design model
    plant_model: PlantModel | None = None

    # -- sizes ---------------------------------------------------------------
    @property
    def n_params(self) -> int:
        """Dimension n of x~."""
        return int(self.box_lo.shape[0])

    @property
    def n_state(self) -> int:
        """Dimension of the model state s."""
        return len(self.state_names)

    @property
    def n_levels(self) -> int:
        """L = |U^A|."""
        return int(self.levels.shape[0])

    @property
    def no_move(self) -> int:
        """The int8 filler of "no sequence" rows (infeasible points): 0 unless 0 is
        a level, else the smallest free int8 (:func:`runtime.tree.no_move_value`)."""
        return no_move_value(self.levels.tolist())

    @property
    def n_sequences(self) -> int:
        """L^N, the size of U^B."""
        return self.n_levels ** self.horizon

    # -- identity --------------------------------------------------------------
    def definition(self) -> dict:
        """``{"plant": {...}, "problem": {...}}`` with every value explicit (defaults
        filled in, numbers normalised): everything that defines P2, JSON-able."""
        return {"plant": dict(self.plant), "problem": dict(self.spec)}

    def hash(self) -> str:
        """:func:`runtime.hashing.problem_hash` of :meth:`definition` (the resolved problem).

        Two configs that differ only in spelling (a default written out, ``10``
        vs ``10.0``, key order) give the same hash.
        """
        return problem_hash(dict(self.plant), dict(self.spec))

    def source_hash(self) -> str:
        """:func:`runtime.hashing.problem_hash` of the raw tables as read: equals
        ``BuildConfig.from_toml(path).problem_hash`` of the config file (the artifact's
        ``problem_hash``)."""
        return problem_hash(dict(self.raw.get("plant", {})), dict(self.raw.get("problem", {})))

    # -- helpers -------------------------------------------------------------
    def stage_cost(self, s: np.ndarray, u: int, xt: np.ndarray) -> float:
        """The stage cost ``l_s(s) + l_u(s, u)`` at model state ``s`` (float64, C-contiguous),
        input ``u`` and parameters ``xt``, by the compiled kernels (the cost the solver uses)."""
        k = self.kernels
        return k.stage_state(s, xt, self.theta) + k.stage_input(s, u, xt, self.theta)

    def parameters_at(self, s: np.ndarray, t: float, reference: Callable[[float], float]) -> np.ndarray:
        """The parameter vector x~ (n_params,) float64 at model state ``s`` (``state_names`` order),
        time ``t`` [s] and reference profile ``reference`` (``r(t)``): :attr:`parameter_map` if the
        problem gives one, else by name: a parameter named like a model state takes its value,
        ``r`` is ``reference(t)``, ``e`` is ``reference(t) - y`` with ``y`` the output kernel at ``s``.

        :raises PartitionConfigError: without :attr:`parameter_map`, for a parameter the rule does
            not know (named), or when the hook returns the wrong number of values.
        """
        s = np.ascontiguousarray(s, dtype=np.float64)
        if self.parameter_map is not None:
            xt = np.ascontiguousarray(self.parameter_map(s, float(t), reference), dtype=np.float64).reshape(-1)
            if xt.shape != (self.n_params,):
                raise PartitionConfigError(f"problem {self.name!r}: parameter_map returned {xt.shape[0]} values, "
                                           f"expected {self.n_params} ({list(self.param_names)})")
            return xt
        r = float(reference(float(t)))
        xt = np.empty(self.n_params, dtype=np.float64)
        for i, name in enumerate(self.param_names):
            if name in self.state_names:
                xt[i] = s[self.state_names.index(name)]
            elif name == "r":
                xt[i] = r
            elif name == "e":
                xt[i] = r - self.kernels.output(s, self.theta)
            else:
                raise PartitionConfigError(
                    f"problem {self.name!r}: parameter {name!r} is neither a model state "
                    f"({list(self.state_names)}) nor r or e; give the problem a parameter_map "
                    "(make_problem(..., parameter_map=...), partition_tools.problem.ParameterMap)")
        return xt

    def random_points(self, n: int, seed: int | np.random.Generator = 0) -> np.ndarray:
        """``n`` points uniform in X, shape (n, n_params), float64 C-contiguous."""
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        u = rng.random((int(n), self.n_params))
        return np.ascontiguousarray(self.box_lo + u * (self.box_hi - self.box_lo))

    def level_index(self, values: np.ndarray) -> np.ndarray:
        """Indices into ``levels`` of input values (same shape, int64).

        :raises SolverError: for a value that is not a quantization level.
        """
        values = np.asarray(values)
        idx = np.searchsorted(self.levels, values)
        idx_c = np.clip(idx, 0, self.n_levels - 1)
        if values.size and not np.array_equal(self.levels[idx_c], values):
            bad = sorted(set(np.asarray(values).ravel().tolist()) - set(self.levels.tolist()))
            raise SolverError(f"input value(s) {bad} are not quantization levels {self.levels.tolist()}")
        return idx_c.astype(np.int64)

    def __repr__(self) -> str:
        return (f"Problem({self.name!r}, N={self.horizon}, levels={self.levels.tolist()}, "
                f"x~={list(self.param_names)}, hash={self.hash()[:12]})")


# ---------------------------------------------------------------------------
# reading [plant] and [problem] (once; errors name the file, table and key)
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class ProblemTables:
    """The ``[plant]`` and ``[problem]`` tables of one config, read once.

    ``problem`` is the strict reader of ``[problem]`` (a constructor asks it
    for every key it knows and then calls ``finish``), ``plant`` the raw
    ``[plant]`` table, ``raw`` both tables as plain JSON (for
    :meth:`Problem.source_hash`), ``source`` the file or ``"<config>"``.
    """

    plant: dict
    problem: Table
    raw: dict
    source: str

    def plant_table(self) -> Table:
        """A strict reader of ``[plant]`` (for problems that are not the clutch)."""
        return Table(self.plant, "plant", self.source, error=PartitionConfigError)


def _plain(table: Mapping[str, Any]) -> dict:
    return json.loads(json.dumps(dict(table), default=str))


def read_problem_tables(config: str | os.PathLike | Mapping[str, Any],
                        source: str | None = None) -> ProblemTables:
    """The tables of a config file (path) or parsed config (mapping; ``source`` names it).

    :raises PartitionConfigError: if the file cannot be read or parsed, ``[problem]`` is
        missing or ``[plant]`` is not a table.
    """
    if isinstance(config, Mapping):
        data, where = dict(config), source or "<config>"
    else:
        data, where = read_toml(config, "config", error=PartitionConfigError), source or str(config)
    if "problem" not in data:
        raise PartitionConfigError(f"{where}: missing table [problem]")
    plant = data.get("plant", {})
    if not isinstance(plant, Mapping):
        raise PartitionConfigError(f"{where}: [plant] must be a table")
    problem = Table(data["problem"], "problem", where, error=PartitionConfigError)
    return ProblemTables(plant=dict(plant), problem=problem,
                         raw={"plant": _plain(plant), "problem": _plain(problem.data)}, source=where)


def make_problem(tables: ProblemTables, spec: dict, plant: dict, *, param_names: tuple,
                 param_units: tuple, state_names: tuple, theta: np.ndarray, kernels: Kernels,
                 description: str, regions: dict | None = None,
                 coordinates: dict | None = None, parameter_map: ParameterMap | None = None,
                 plant_model: PlantModel | None = None) -> Problem:
    """The :class:`Problem` of a resolved ``spec`` (common keys, ``box_lo``/``box_hi`` lists).

    ``parameter_map`` and ``plant_model`` are the closed-loop simulation hooks (module doc).
    """
    tables.problem.finish()
    return Problem(
        name=spec["name"], plant=plant, spec=spec, horizon=spec["horizon"],
        levels=np.array(spec["levels"], dtype=np.int64), y_min=spec["y_min"], y_max=spec["y_max"],
        delta=math.inf if spec["delta"] is None else spec["delta"],
        param_names=param_names, param_units=param_units,
        box_lo=np.array(spec["box_lo"], dtype=np.float64), box_hi=np.array(spec["box_hi"], dtype=np.float64),
        state_names=state_names, Ts=spec["Ts"], theta=np.asarray(theta, dtype=np.float64),
        kernels=kernels, description=description, raw=tables.raw, regions=dict(regions or {}),
        coordinates=dict(coordinates or {}), parameter_map=parameter_map, plant_model=plant_model)
