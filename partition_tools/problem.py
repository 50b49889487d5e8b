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

The model and cost are numba-compiled *kernels* with fixed signatures
(:data:`SIG_INIT` ...); one generic compiled solver (:mod:`partition_tools.nip`)
takes them as first-class function arguments, so every instance shares the
same solver and its on-disk compilation cache. Problem constants are packed in
``theta`` (float64 vector) which every kernel receives.

Instances: :func:`clutch_problem` (paper section 4.2, cost (28)) and
:func:`double_integrator_problem` (a small 2-D instance whose explicit solution
can be checked by brute force). :func:`load_problem` dispatches on
``[problem] name`` of a TOML file with ``[plant]`` and ``[problem]`` tables.

Floating-point convention (shared by every routine of the solver): the cost of
a sequence is the left fold ``((l_s(s_0) + l_u(s_0,u_0)) + l_s(s_1)) + ... +
l_N(s_N)``, so partial sums are exact lower bounds of the full sum.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple

import numpy as np

from plant_emulator.params import ClutchParams, ParameterError
from plant_emulator.physics import FILL, HOLD, VENT, simplified_step, valve_flow

from .errors import ConfigError, SolverError

try:  # numba is required for partition_tools (the ``tools`` extra)
    import numba
    from numba import types as _nt
except ImportError:  # pragma: no cover
    numba = None
    _nt = None

__all__ = [
    "Problem", "Kernels", "clutch_problem", "double_integrator_problem", "load_problem",
    "problem_from_config", "SIG_INIT", "SIG_STEP", "SIG_STAGE_STATE", "SIG_STAGE_INPUT",
    "SIG_TERMINAL", "SIG_OUTPUT", "SIG_REFERENCE",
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

_SIGS = ("init", "step", "stage_state", "stage_input", "terminal", "output", "reference")


class Kernels(NamedTuple):
    """The compiled model/cost of a problem (numba dispatchers with the SIG_* signatures)."""

    init: Callable
    step: Callable
    stage_state: Callable
    stage_input: Callable
    terminal: Callable
    output: Callable
    reference: Callable


def compile_kernels(**pyfuncs: Callable) -> Kernels:
    """njit-compile plain numba-compatible functions with the kernel signatures (cached)."""
    if numba is None:  # pragma: no cover
        raise ImportError("partition_tools needs numba (install the 'tools' extra)")
    sigs = {"init": SIG_INIT, "step": SIG_STEP, "stage_state": SIG_STAGE_STATE,
            "stage_input": SIG_STAGE_INPUT, "terminal": SIG_TERMINAL, "output": SIG_OUTPUT,
            "reference": SIG_REFERENCE}
    missing = [name for name in _SIGS if name not in pyfuncs]
    if missing:
        raise TypeError(f"compile_kernels: missing kernel(s) {', '.join(missing)}")
    return Kernels(**{name: numba.njit(sigs[name], cache=True)(pyfuncs[name]) for name in _SIGS})


# ---------------------------------------------------------------------------
# the problem object
# ---------------------------------------------------------------------------
def _canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)


@dataclass(frozen=True, eq=False)
class Problem:
    """A quantized NMPC problem P2 with a box X of parameters (see the module doc).

    Array attributes: ``levels`` (L,) int64 ascending, ``box_lo``/``box_hi`` (n,)
    float64, ``theta`` (n_theta,) float64. ``kernels`` are the compiled model
    and cost (:class:`Kernels`). Built by :func:`clutch_problem`,
    :func:`double_integrator_problem` or :func:`load_problem`.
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
        a level, else the smallest free int8 (``runtime.tree.no_move_value``)."""
        used = set(self.levels.tolist())
        if 0 not in used:
            return 0
        return next(v for v in range(-128, 128) if v not in used)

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
        """sha256 hex of :meth:`definition` (the resolved problem).

        Two configs that differ only in spelling (a default written out, ``10``
        vs ``10.0``, key order) give the same hash. Computed with
        ``runtime.tree.problem_hash`` on the resolved tables when available.
        """
        try:
            from runtime.tree import problem_hash
        except ImportError:  # pragma: no cover
            return hashlib.sha256(_canonical_json(self.definition()).encode()).hexdigest()
        return problem_hash(dict(self.plant), dict(self.spec))

    def source_hash(self) -> str:
        """``runtime.tree.problem_hash`` of the raw tables as read: equals
        ``runtime.tree.config_hashes(path)[0]`` of the config file (the artifact's
        ``problem_hash``)."""
        from runtime.tree import problem_hash

        return problem_hash(dict(self.raw.get("plant", {})), dict(self.raw.get("problem", {})))

    # -- helpers -------------------------------------------------------------
    def random_points(self, n: int, seed: int | np.random.Generator = 0) -> np.ndarray:
        """``n`` points uniform in X, shape (n, n_params), float64 C-contiguous."""
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        u = rng.random((int(n), self.n_params))
        return np.ascontiguousarray(self.box_lo + u * (self.box_hi - self.box_lo))

    def level_index(self, values: np.ndarray) -> np.ndarray:
        """Indices into ``levels`` of input values (same shape, int64); raises on unknown values."""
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
# config parsing helpers (errors name the file, table and key)
# ---------------------------------------------------------------------------
class _Table:
    def __init__(self, data: Mapping[str, Any], table: str, source: str):
        if not isinstance(data, Mapping):
            raise ConfigError(f"{source}: [{table}] must be a table")
        self.data = dict(data)
        self.table = table
        self.source = source
        self.used: set[str] = set()

    def err(self, key: str, msg: str) -> ConfigError:
        return ConfigError(f"{self.source}: [{self.table}] {key}: {msg}")

    def _get(self, key: str, default: Any):
        self.used.add(key)
        if key not in self.data:
            if default is _REQUIRED:
                raise ConfigError(f"{self.source}: [{self.table}] {key}: missing required key")
            return default
        return self.data[key]

    def number(self, key: str, default: Any = None, *, lo: float | None = None,
               strict_lo: bool = False, allow_inf: bool = False) -> float:
        value = self._get(key, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.err(key, f"must be a number, got {value!r}")
        value = float(value)
        if math.isnan(value) or (math.isinf(value) and not allow_inf):
            raise self.err(key, f"must be finite, got {value!r}")
        if lo is not None and (value <= lo if strict_lo else value < lo):
            raise self.err(key, f"must be {'>' if strict_lo else '>='} {lo}, got {value!r}")
        return value

    def integer(self, key: str, default: Any = None, *, lo: int = 1) -> int:
        value = self._get(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.err(key, f"must be an integer, got {value!r}")
        if value < lo:
            raise self.err(key, f"must be an integer >= {lo}, got {value!r}")
        return int(value)

    def string(self, key: str, default: Any = None) -> str:
        value = self._get(key, default)
        if not isinstance(value, str):
            raise self.err(key, f"must be a string, got {value!r}")
        return value

    def vector(self, key: str, length: int, default: Any = None) -> list[float]:
        value = self._get(key, default)
        if not isinstance(value, (list, tuple)) or len(value) != length:
            raise self.err(key, f"must be a list of {length} numbers, got {value!r}")
        out = []
        for i, item in enumerate(value):
            if isinstance(item, bool) or not isinstance(item, (int, float)) or not math.isfinite(item):
                raise self.err(key, f"entry {i} must be a finite number, got {item!r}")
            out.append(float(item))
        return out

    def int_list(self, key: str, default: Any = None) -> list[int]:
        value = self._get(key, default)
        if not isinstance(value, (list, tuple)) or len(value) == 0:
            raise self.err(key, f"must be a non-empty list of integers, got {value!r}")
        for item in value:
            if isinstance(item, bool) or not isinstance(item, int) or not -128 <= item <= 127:
                raise self.err(key, f"entries must be integers in [-128, 127], got {item!r}")
        if len(set(value)) != len(value):
            raise self.err(key, f"levels must be distinct, got {value!r}")
        return sorted(int(v) for v in value)

    def finish(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise ConfigError(f"{self.source}: [{self.table}] unknown key(s): {', '.join(unknown)}")


_REQUIRED = object()


def _box(t: _Table, n: int, names: tuple) -> tuple[np.ndarray, np.ndarray]:
    lo = np.array(t.vector("box_lo", n, _REQUIRED))
    hi = np.array(t.vector("box_hi", n, _REQUIRED))
    for i in range(n):
        if not lo[i] < hi[i]:
            raise t.err("box_hi", f"entry {i} ({names[i]}) must exceed box_lo ({hi[i]!r} <= {lo[i]!r})")
    return lo, hi


def load_toml(path: str | os.PathLike) -> dict:
    """The parsed TOML file; ConfigError (naming ``path``) if missing or invalid."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None


def _read_config(config: str | Path | Mapping[str, Any]) -> tuple[dict, str]:
    if isinstance(config, Mapping):
        return dict(config), "<config>"
    path = Path(config)
    return load_toml(path), str(path)


def _tables(data: Mapping[str, Any], source: str) -> tuple[Mapping, Mapping]:
    if "problem" not in data:
        raise ConfigError(f"{source}: missing table [problem]")
    plant = data.get("plant", {})
    if not isinstance(plant, Mapping):
        raise ConfigError(f"{source}: [plant] must be a table")
    return plant, data["problem"]


def _raw(plant_t: Mapping, prob_t: Mapping) -> dict:
    return {"plant": json.loads(json.dumps(dict(plant_t), default=str)),
            "problem": json.loads(json.dumps(dict(prob_t), default=str))}


def _common(t: _Table) -> dict:
    """Keys shared by every instance (validated, resolved)."""
    out: dict[str, Any] = {}
    out["Ts"] = t.number("Ts", _REQUIRED, lo=0.0, strict_lo=True)
    out["horizon"] = t.integer("horizon", _REQUIRED, lo=1)
    out["levels"] = t.int_list("levels", _REQUIRED)
    if len(out["levels"]) < 2:
        raise t.err("levels", "need at least 2 quantization levels")
    if len(out["levels"]) ** out["horizon"] > 2 ** 62:
        raise t.err("horizon", "L^N too large")
    for key in ("Q", "R", "P"):
        out[key] = t.number(key, _REQUIRED, lo=0.0)
    out["y_min"] = t.number("y_min", _REQUIRED)
    out["y_max"] = t.number("y_max", _REQUIRED)
    if not out["y_min"] < out["y_max"]:
        raise t.err("y_max", f"must exceed y_min ({out['y_max']!r} <= {out['y_min']!r})")
    delta = t.number("delta", math.inf, lo=0.0, allow_inf=True)
    out["delta"] = None if math.isinf(delta) else delta  # JSON-able: None = no constraint (6)
    return out


# ---------------------------------------------------------------------------
# the clutch instance (paper section 4.2)
# ---------------------------------------------------------------------------
# theta layout of the clutch kernels: [Ts, n_sub, Q, R, P, w_span, prm...]
_C_TS, _C_NSUB, _C_Q, _C_R, _C_P, _C_WSPAN, _C_PRM = range(7)
CLUTCH_PARAM_NAMES = ("e", "v", "p_A", "r")
CLUTCH_PARAM_UNITS = ("m", "m/s", "Pa", "m")
CLUTCH_STATE_NAMES = ("y", "v", "p_A")


def _clutch_init(xt, theta, s):
    s[0] = xt[3] - xt[0]  # y_0 = r - e
    s[1] = xt[1]
    s[2] = xt[2]


def _clutch_step(s, u, theta, s_out):
    y, v, p = simplified_step(s[0], s[1], s[2], u, theta[_C_TS], int(theta[_C_NSUB]), theta[_C_PRM:])
    s_out[0] = y
    s_out[1] = v
    s_out[2] = p


def _clutch_stage_state(s, xt, theta):
    r = xt[3]
    e = (s[0] - r) / r
    return theta[_C_Q] * e * e


def _clutch_stage_input(s, u, xt, theta):
    w = valve_flow(s[2], u, theta[_C_PRM:]) / theta[_C_WSPAN]
    return theta[_C_R] * w * w


def _clutch_terminal(s, xt, theta):
    r = xt[3]
    e = (s[0] - r) / r
    return theta[_C_P] * e * e


def _clutch_output(s, theta):
    return s[0]


def _clutch_reference(xt, theta):
    return xt[3]


@functools.cache
def _clutch_kernels() -> Kernels:
    return compile_kernels(init=_clutch_init, step=_clutch_step, stage_state=_clutch_stage_state,
                           stage_input=_clutch_stage_input, terminal=_clutch_terminal,
                           output=_clutch_output, reference=_clutch_reference)


#: The shipped clutch config (``configs/clutch.toml`` of the source tree).
DEFAULT_CLUTCH_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "clutch.toml"


def clutch_problem(config: str | Path | Mapping[str, Any] | None = None) -> Problem:
    """The clutch problem of paper section 4.2 from a config (path or parsed dict).

    Model: the 3rd-order model (25)-(27), ``plant_emulator.physics.simplified_step``
    with ``Ts`` and ``substeps`` of ``[problem]`` and the parameters of ``[plant]``
    (missing keys: defaults of ``ClutchParams``); ``config=None``: the shipped
    ``configs/clutch.toml``. x~ = [e, v, p_A, r], y_0 = r - e,
    model state s = [y, v, p_A]. Cost (28)::

        J = sum_{k=0}^{N-1} [Q((y_k - r)/r)^2 + R(w_v(p_A,k, u_k)/w_span)^2] + P((y_N - r)/r)^2

    with w_span = 2 rho_0 C_v P_S (``ClutchParams.w_span``). Constraints (29):
    y_min <= y_k <= y_max, k = 1..N, optional ``delta`` for (6).
    """
    data, source = _read_config(DEFAULT_CLUTCH_CONFIG if config is None else config)
    plant_t, prob_t = _tables(data, source)
    try:
        prm = ClutchParams.from_mapping(plant_t)
    except ParameterError as exc:
        raise ConfigError(f"{source}: [plant] {exc}") from None
    t = _Table(prob_t, "problem", source)
    name = t.string("name", "clutch")
    if name != "clutch":
        raise t.err("name", f"clutch_problem needs name = \"clutch\", got {name!r}")
    spec: dict[str, Any] = {"name": name}
    spec.update(_common(t))
    spec["substeps"] = t.integer("substeps", _REQUIRED, lo=1)
    spec["e_sat"] = t.number("e_sat", 0.005, lo=0.0, strict_lo=True)
    bad = sorted(set(spec["levels"]) - {VENT, HOLD, FILL})
    if bad:
        raise t.err("levels", f"clutch valve states are {VENT} VENT, {HOLD} HOLD, {FILL} FILL; got {bad}")
    lo, hi = _box(t, 4, CLUTCH_PARAM_NAMES)
    if lo[3] <= 0.0:
        raise t.err("box_lo", f"entry 3 (r) must be > 0 (cost (28) divides by r), got {lo[3]!r}")
    if lo[2] <= 0.0:
        raise t.err("box_lo", f"entry 2 (p_A) must be > 0 Pa, got {lo[2]!r}")
    if lo[0] < -spec["e_sat"] or hi[0] > spec["e_sat"]:
        raise t.err("box_lo" if lo[0] < -spec["e_sat"] else "box_hi",
                    f"entry 0 (e) must lie in [-e_sat, e_sat] = +-{spec['e_sat']}, eq. (30)")
    spec["box_lo"] = lo.tolist()
    spec["box_hi"] = hi.tolist()
    t.finish()
    theta = np.concatenate([[spec["Ts"], float(spec["substeps"]), spec["Q"], spec["R"], spec["P"],
                             prm.w_span], prm.as_array()]).astype(np.float64)
    plant = {f.name: getattr(prm, f.name) for f in dataclasses.fields(prm)}
    return Problem(
        name=name, plant=plant, spec=spec, horizon=spec["horizon"],
        levels=np.array(spec["levels"], dtype=np.int64), y_min=spec["y_min"], y_max=spec["y_max"],
        delta=math.inf if spec["delta"] is None else spec["delta"],
        param_names=CLUTCH_PARAM_NAMES, param_units=CLUTCH_PARAM_UNITS, box_lo=lo, box_hi=hi,
        state_names=CLUTCH_STATE_NAMES, Ts=spec["Ts"], theta=theta, kernels=_clutch_kernels(),
        description="electropneumatic clutch actuator, 3rd-order model (25)-(27), cost (28)",
        raw=_raw(plant_t, prob_t))


# ---------------------------------------------------------------------------
# the small instance: a quantized double integrator
# ---------------------------------------------------------------------------
# theta layout: [Ts, gain, Q, R, P, reference]
_D_TS, _D_GAIN, _D_Q, _D_R, _D_P, _D_REF = range(6)
DI_PARAM_NAMES = ("e", "v")
DI_PARAM_UNITS = ("m", "m/s")
DI_STATE_NAMES = ("y", "v")

#: A ready-made config of the small instance (same TOML layout as the clutch file).
DOUBLE_INTEGRATOR_CONFIG: dict = {
    "plant": {"gain": 1.0},
    "problem": {
        "name": "double_integrator", "Ts": 0.2, "horizon": 7, "levels": [-1, 0, 1],
        "Q": 1.0, "R": 0.1, "P": 2.0, "y_min": -1.0, "y_max": 1.0, "reference": 0.0,
        "box_lo": [-1.0, -1.0], "box_hi": [1.0, 1.0],
    },
}


def _di_init(xt, theta, s):
    s[0] = theta[_D_REF] - xt[0]  # y_0 = r - e
    s[1] = xt[1]


def _di_step(s, u, theta, s_out):
    ts = theta[_D_TS]
    a = theta[_D_GAIN] * u
    s_out[0] = s[0] + ts * s[1] + 0.5 * ts * ts * a
    s_out[1] = s[1] + ts * a


def _di_stage_state(s, xt, theta):
    e = s[0] - theta[_D_REF]
    return theta[_D_Q] * e * e


def _di_stage_input(s, u, xt, theta):
    return theta[_D_R] * float(u) * float(u)


def _di_terminal(s, xt, theta):
    e = s[0] - theta[_D_REF]
    return theta[_D_P] * e * e


def _di_output(s, theta):
    return s[0]


def _di_reference(xt, theta):
    return theta[_D_REF]


@functools.cache
def _di_kernels() -> Kernels:
    return compile_kernels(init=_di_init, step=_di_step, stage_state=_di_stage_state,
                           stage_input=_di_stage_input, terminal=_di_terminal,
                           output=_di_output, reference=_di_reference)


def double_integrator_problem(config: str | Path | Mapping[str, Any] | None = None) -> Problem:
    """A quantized double integrator, the brute-force-checkable small instance.

    Model (exact discretization): y+ = y + Ts v + Ts^2 g u / 2, v+ = v + Ts g u with
    g = ``[plant] gain``; x~ = [e, v], y_0 = r - e with the fixed ``reference`` r.
    Cost: sum_k [Q (y_k - r)^2 + R u_k^2] + P (y_N - r)^2; y_min <= y_k <= y_max
    (k = 1..N), optional ``delta`` (6). ``config=None``: :data:`DOUBLE_INTEGRATOR_CONFIG`.
    """
    data, source = _read_config(DOUBLE_INTEGRATOR_CONFIG if config is None else config)
    plant_t, prob_t = _tables(data, source)
    pt = _Table(plant_t, "plant", source)
    plant = {"gain": pt.number("gain", 1.0, lo=0.0, strict_lo=True)}
    pt.finish()
    t = _Table(prob_t, "problem", source)
    name = t.string("name", _REQUIRED)
    if name != "double_integrator":
        raise t.err("name", f"double_integrator_problem needs name = \"double_integrator\", got {name!r}")
    spec: dict[str, Any] = {"name": name}
    spec.update(_common(t))
    spec["reference"] = t.number("reference", 0.0)
    lo, hi = _box(t, 2, DI_PARAM_NAMES)
    spec["box_lo"] = lo.tolist()
    spec["box_hi"] = hi.tolist()
    t.finish()
    theta = np.array([spec["Ts"], plant["gain"], spec["Q"], spec["R"], spec["P"], spec["reference"]],
                     dtype=np.float64)
    return Problem(
        name=name, plant=plant, spec=spec, horizon=spec["horizon"],
        levels=np.array(spec["levels"], dtype=np.int64), y_min=spec["y_min"], y_max=spec["y_max"],
        delta=math.inf if spec["delta"] is None else spec["delta"],
        param_names=DI_PARAM_NAMES, param_units=DI_PARAM_UNITS, box_lo=lo, box_hi=hi,
        state_names=DI_STATE_NAMES, Ts=spec["Ts"], theta=theta, kernels=_di_kernels(),
        description="quantized double integrator (test instance)", raw=_raw(plant_t, prob_t))


#: Problem constructors by ``[problem] name``.
PROBLEMS: dict[str, Callable[..., Problem]] = {
    "clutch": clutch_problem,
    "double_integrator": double_integrator_problem,
}


def _constructor(config: Mapping[str, Any], source: str) -> Callable[..., Problem]:
    _, prob_t = _tables(config, source)
    if not isinstance(prob_t, Mapping):
        raise ConfigError(f"{source}: [problem] must be a table")
    name = prob_t.get("name")
    if name is None:
        raise ConfigError(f"{source}: [problem] name: missing required key "
                          f"(one of {', '.join(sorted(PROBLEMS))})")
    if name not in PROBLEMS:
        raise ConfigError(f"{source}: [problem] name: unknown problem {name!r} "
                          f"(known: {', '.join(sorted(PROBLEMS))})")
    return PROBLEMS[name]


def problem_from_config(config: Mapping[str, Any]) -> Problem:
    """Build the problem named by ``config["problem"]["name"]`` from a parsed config dict."""
    return _constructor(config, "<config>")(config)


def load_problem(path: str | Path) -> Problem:
    """Load the problem of a TOML file with ``[plant]`` and ``[problem]`` tables.

    Dispatches on ``[problem] name`` (``"clutch"``, ``"double_integrator"``).
    Other tables ([tolerance], [builder], ...) are ignored here. Errors raise
    :class:`~partition_tools.errors.ConfigError` naming the file, table and key.
    """
    data, source = _read_config(path)
    return _constructor(data, source)(path)
