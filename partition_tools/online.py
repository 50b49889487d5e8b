"""Online (implicit) quantized NMPC controllers: ``exact`` and ``minlp``.

Both solve the problem P2 of the tree (cost (28), constraints (29), N = 10,
3rd-order model (25)-(27)) at every sample, through the runtime's
:class:`runtime.controllers.Controller` interface, so they run in the same
loop, over the same CAN contract and against the same plant as the explicit
controller. They live in ``partition_tools`` (they need numba / casadi) and are
loaded by the runtime only by name through its registry
(``exact`` -> ``partition_tools.online:ExactController``,
``minlp`` -> ``partition_tools.online:MinlpController``).

``exact`` (the paper's "exact quantized NMPC", blue line of Figure 2)
    :func:`partition_tools.solver.solve_points` (exact global branch and
    bound) at the current x~, warm-started with the previous optimal sequence
    shifted by one sample (``[u_1, ..., u_{N-1}, u_{N-1}]``). The warm start
    only speeds the search; the optimum (and its lexicographic tie-break) does
    not depend on it, so the decision is exactly ``solve_points(x~).U[0, 0]``.

``minlp`` (optional, ``minlp`` extra: casadi with its bundled Bonmin)
    The same problem as a mixed-integer NLP: per sample k two binaries
    ``f_k`` (supply valve open) and ``d_k`` (exhaust valve open) with
    ``f_k + d_k <= 1`` (FILL, VENT, HOLD = both 0), valve flow
    ``w_k = f_k w_fill(p_A,k) + d_k w_vent(p_A,k)`` (exact for binary values;
    the relaxation is a duty-cycle mix of the two valves), the 3rd-order model
    integrated over each sample Ts with ``substeps`` classical RK4 steps in
    CasADi symbolic form (multiple shooting, scaled states), the cost (28) and
    the bounds y_min <= y_k <= y_max, k = 1..N (and (6) if the problem has a
    delta). Solved by Bonmin's nonlinear branch and bound (``B-BB``, Ipopt at
    the nodes), warm-started with the shifted previous solution (binaries and
    the states rolled out from them). The NLP functions are generated as C and
    compiled once into a cache (``compile = "cache"``); CasADi's virtual
    machine is several times slower per node (measured 4-7x). Bonmin is a
    *local* MINLP method on this non-convex problem (every node NLP is solved
    locally), so it may stop at a worse sequence than the exact optimum; the
    controller re-evaluates every returned sequence with the exact problem's
    :func:`~partition_tools.solver.evaluate_sequence` (same model, same fold as
    the exact solver) and reports both numbers.

Model formulas written once for floats and CasADi symbols
---------------------------------------------------------
``plant_emulator.physics`` is numba code with Python ``if`` branches and
``math`` calls; a CasADi symbol can pass through neither (numba cannot type
it, ``if`` on a symbol is undefined), so those functions cannot be reused
for the symbolic model. The formulas (22)-(27) are therefore written once
more below in *backend-generic* form: every function takes an ``ops``
namespace (``sqrt``, ``exp``, ``fmin``, ``fmax``, ``if_else``) and works with
Python floats (:data:`FLOAT_OPS`) and CasADi SX/MX (:func:`casadi_ops`).
``tests/test_online.py`` checks the float instance against
``plant_emulator.physics`` (``valve_flow`` bit for bit, ``simplified_rhs`` and
the RK4 sample to 1e-12 relative), so the two copies cannot drift apart
silently.
The numba sample ``simplified_step`` additionally refines sub-steps whose
velocity crosses the friction band (an event-dependent branch); the symbolic
model uses plain RK4 with ``substeps`` sub-steps, so the MINLP's model differs
slightly from the exact one near velocity reversals (the exact re-evaluation
above measures the consequence).
"""
from __future__ import annotations

import contextlib
import logging
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np

from plant_emulator.params import ClutchParams
from plant_emulator.physics import FILL, HOLD, VENT
from runtime.controllers import NO_LEAF, Controller, ControllerContext, Decision
from runtime.errors import ControllerError

from .problem import DEFAULT_CLUTCH_CONFIG, Problem, load_problem, problem_from_config
from .solver import evaluate_sequence, solve_points

log = logging.getLogger(__name__)

__all__ = ["ExactController", "MinlpController", "MinlpResult", "FLOAT_OPS", "casadi_ops",
           "psi", "orifice_flow", "fill_flow", "vent_flow", "valve_flow_generic",
           "simplified_rhs_generic", "rk4_sample", "problem_for_context", "shift_sequence"]


# ---------------------------------------------------------------------------
# shared helpers
# ---------------------------------------------------------------------------
def problem_for_context(context: ControllerContext, options: Mapping[str, Any]) -> Problem:
    """The NIP problem for a runtime controller context.

    ``options["problem"]`` (a path) wins; otherwise the raw ``[plant]`` and
    ``[problem]`` tables of the runtime's ``ProblemConfig`` (the same tables the
    tree's problem hash covers); otherwise the shipped ``configs/clutch.toml``.
    """
    path = options.get("problem")
    if path is not None:
        return load_problem(path)
    pc = context.problem if context is not None else None
    if pc is not None and getattr(pc, "problem", None) is not None:
        return problem_from_config({"plant": dict(pc.plant), "problem": dict(pc.problem)})
    return load_problem(DEFAULT_CLUTCH_CONFIG)


def shift_sequence(seq: Optional[np.ndarray]) -> Optional[np.ndarray]:
    """``[u_1, ..., u_{N-1}, u_{N-1}]`` (the receding-horizon warm start), None stays None."""
    if seq is None:
        return None
    seq = np.asarray(seq)
    return np.concatenate([seq[1:], seq[-1:]])


def _xt(xt: Sequence[float]) -> np.ndarray:
    x = np.asarray(xt, dtype=np.float64).reshape(-1)
    if x.shape != (4,):
        raise ValueError(f"xt: expected 4 values [e, v, p_A, r], got shape {x.shape}")
    return x


# ---------------------------------------------------------------------------
# exact online NMPC
# ---------------------------------------------------------------------------
class ExactController(Controller):
    """Exact quantized NMPC solved online at every sample (see the module doc).

    ``decide`` returns ``Decision(u*, -1, nodes, False, feasible)``: ``depth``
    carries the branch-and-bound effort (model steps, ``PointSolutions.nodes``)
    since there is no tree. At an infeasible state ``u = 0`` ("no move") and
    ``feasible = False``: the runtime then applies its configured
    ``[controller] infeasible`` action, as for an infeasible tree leaf. The
    last optimal sequence and cost are kept in :attr:`last_sequence` /
    :attr:`last_cost`.
    """

    name = "exact"
    requires_tree = False

    def __init__(self, problem: Problem | str | Path | None = None, warm_start: bool = True) -> None:
        if problem is None:
            problem = load_problem(DEFAULT_CLUTCH_CONFIG)
        elif not isinstance(problem, Problem):
            problem = load_problem(problem)
        if problem.n_params != 4:
            raise ControllerError(f"controller 'exact': problem {problem.name!r} has "
                                  f"{problem.n_params} parameters, the runtime gives 4 ([e, v, p_A, r])")
        self.problem = problem
        self.warm_start = bool(warm_start)
        self.last_sequence: Optional[np.ndarray] = None
        self.last_cost = math.inf
        self.last_nodes = 0
        # compile / load the solver now, not in the first control cycle
        solve_points(problem, problem.random_points(1, 0))

    @classmethod
    def from_config(cls, context: ControllerContext) -> "ExactController":
        options = dict(context.options or {})
        unknown = sorted(set(options) - {"problem", "warm_start"})
        if unknown:
            raise ControllerError(f"[controller.exact] unknown key(s): {', '.join(unknown)} "
                                  "(known: problem, warm_start)")
        warm = options.get("warm_start", True)
        if not isinstance(warm, bool):
            raise ControllerError(f"[controller.exact] warm_start: expected true or false, got {warm!r}")
        return cls(problem_for_context(context, options), warm_start=warm)

    def reset(self) -> None:
        self.last_sequence = None
        self.last_cost = math.inf

    def warm(self) -> Optional[np.ndarray]:
        """The warm start the next decision uses (shifted previous optimum), or None."""
        return shift_sequence(self.last_sequence) if self.warm_start else None

    def solve(self, xt: Sequence[float]):
        """``solve_points`` at x~ with the shifted warm start; returns (V*, U* (N,), feasible, nodes)."""
        x = _xt(xt)
        warm = self.warm()
        sol = solve_points(self.problem, x[None, :], None if warm is None else warm[None, :])
        return float(sol.V[0]), sol.U[0].copy(), bool(sol.feasible[0]), int(sol.nodes[0])

    def decide(self, xt: Sequence[float]) -> Decision:
        v, seq, feasible, nodes = self.solve(xt)
        self.last_nodes = nodes
        if not feasible:
            self.last_sequence = None
            self.last_cost = math.inf
            return Decision(0, NO_LEAF, nodes, False, False)
        self.last_sequence = seq
        self.last_cost = v
        return Decision(int(seq[0]), NO_LEAF, nodes, False, True)

    def describe(self) -> dict:
        return {"controller": self.name, "problem_hash": self.problem.hash()[:16],
                "horizon": self.problem.horizon, "warm_start": self.warm_start}


# ---------------------------------------------------------------------------
# backend-generic model formulas (floats and CasADi symbols)
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Ops:
    """The elementary operations the formulas need, for one numeric backend."""

    sqrt: Callable
    exp: Callable
    fmin: Callable
    fmax: Callable
    if_else: Callable  # if_else(cond, a, b)


FLOAT_OPS = Ops(sqrt=math.sqrt, exp=math.exp, fmin=min, fmax=max,
                if_else=lambda c, a, b: a if c else b)


def casadi_ops() -> Ops:
    """The CasADi instance of :class:`Ops` (imports casadi)."""
    import casadi as ca

    return Ops(sqrt=ca.sqrt, exp=ca.exp, fmin=ca.fmin, fmax=ca.fmax, if_else=ca.if_else)


def psi(r, b: float, r_lam: float, ops: Ops):
    """ISO 6358 flow function with the laminar band (as ``physics.psi``).

    The arguments of sqrt are clamped to the branch's own range so that the
    unselected branches of a symbolic ``if_else`` stay finite (and so do their
    derivatives); in the selected branch the clamps are inactive.
    """
    q_lam = (r_lam - b) / (1.0 - b)
    laminar = math.sqrt(1.0 - q_lam * q_lam) * (1.0 - r) / (1.0 - r_lam)
    q = (ops.fmin(ops.fmax(r, b), r_lam) - b) / (1.0 - b)
    sonic_sub = ops.sqrt(1.0 - q * q)
    return ops.if_else(r <= b, 1.0, ops.if_else(r >= 1.0, 0.0, ops.if_else(r > r_lam, laminar, sonic_sub)))


def orifice_flow(p_src, p_ch, c: float, b: float, prm: ClutchParams, ops: Ops):
    """Mass flow [kg/s] into a chamber at p_ch from a port at p_src (as ``physics.orifice_flow``)."""
    inflow = prm.rho_0 * c * psi(p_ch / p_src, b, prm.r_laminar, ops) * p_src
    outflow = -prm.rho_0 * c * psi(p_src / p_ch, b, prm.r_laminar, ops) * p_ch
    return ops.if_else(p_src >= p_ch, inflow, outflow)


def fill_flow(p_a, prm: ClutchParams, ops: Ops):
    """w_v(p_A, FILL), eq. (24) [kg/s]."""
    return orifice_flow(prm.P_S, p_a, prm.C_v_in, prm.B_v_in, prm, ops)


def vent_flow(p_a, prm: ClutchParams, ops: Ops):
    """w_v(p_A, VENT), eq. (22) [kg/s] (negative: out of chamber A)."""
    return orifice_flow(prm.P_0, p_a, prm.C_v_out, prm.B_v_out, prm, ops)


def valve_flow_generic(p_a, u: int, prm: ClutchParams, ops: Ops = FLOAT_OPS):
    """w_v(p_A, u) of (22)-(24) for an integer valve state u."""
    if u == FILL:
        return fill_flow(p_a, prm, ops)
    if u == VENT:
        return vent_flow(p_a, prm, ops)
    return 0.0 * p_a


def simplified_rhs_generic(y, v, p_a, w, prm: ClutchParams, ops: Ops):
    """(25)-(27) with the valve flow w [kg/s] as input: (dy, dv, dp_A)."""
    friction = prm.D_v * v + prm.F_C * v / ops.sqrt(v * v + prm.sigma_mpc * prm.sigma_mpc)
    load = prm.K_l * (1.0 - ops.exp(-prm.L_l * y)) - prm.M_l * y
    force = prm.A_A * (p_a - prm.P_0) - friction - load
    dv = force / prm.M
    vol = prm.V_A0 + prm.A_A * y
    dp = (-prm.A_A * v * p_a + prm.R * prm.T_0 * w) / vol
    return v, dv, dp


def rk4_sample(y, v, p_a, flow: Callable, ts: float, n_sub: int, prm: ClutchParams, ops: Ops):
    """One sample of the 3rd-order model by n_sub classical RK4 steps; ``flow(p_a)`` gives w."""
    h = ts / n_sub

    def f(y_, v_, p_):
        return simplified_rhs_generic(y_, v_, p_, flow(p_), prm, ops)

    for _ in range(n_sub):
        a1, b1, c1 = f(y, v, p_a)
        a2, b2, c2 = f(y + 0.5 * h * a1, v + 0.5 * h * b1, p_a + 0.5 * h * c1)
        a3, b3, c3 = f(y + 0.5 * h * a2, v + 0.5 * h * b2, p_a + 0.5 * h * c2)
        a4, b4, c4 = f(y + h * a3, v + h * b3, p_a + h * c3)
        y, v, p_a = (y + h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4),
                     v + h / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4),
                     p_a + h / 6.0 * (c1 + 2.0 * c2 + 2.0 * c3 + c4))
    return y, v, p_a


# ---------------------------------------------------------------------------
# online MINLP (CasADi + Bonmin)
# ---------------------------------------------------------------------------
@contextlib.contextmanager
def _quiet_stdout(enabled: bool = True):
    """Silence C-level stdout (Bonmin/Cbc print NLP0012I... lines whatever the log options)."""
    if not enabled:
        yield
        return
    import sys

    try:
        sys.stdout.flush()
        fd = 1
        saved = os.dup(fd)
    except (OSError, ValueError, AttributeError):  # no real stdout (e.g. captured)
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
        yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)


@dataclass
class MinlpResult:
    """One MINLP solve at x~.

    ``sequence``: (N,) valve states (0s when no integer solution), ``status``:
    Bonmin's return status, ``success``: Bonmin reported an integer solution,
    ``model_cost``: its objective on the CasADi model, ``cost``/``feasible``:
    the sequence re-evaluated on the exact problem (``evaluate_sequence``),
    ``solve_time``: wall time of the solve [s], ``limit_hit``: Bonmin stopped on its
    time/node limit and the result is its best integral incumbent.
    """

    sequence: np.ndarray
    status: str
    success: bool
    model_cost: float
    cost: float
    feasible: bool
    solve_time: float
    limit_hit: bool = False


class MinlpController(Controller):
    """Online MINLP with CasADi + Bonmin (see the module doc). Options (``[controller.minlp]``):

    ``substeps`` (RK4 sub-steps per sample of the symbolic model, default 20 as
    the exact model: fewer are unstable in the friction band, |lambda h| =
    F_C/(sigma M) Ts/substeps must stay below RK4's 2.78), ``time_limit``
    (Bonmin wall-time limit per solve [s], default 5), ``node_limit``
    (branch-and-bound nodes, default 2000), ``algorithm`` (``B-BB`` default;
    ``B-OA``/``B-QG``/``B-Hyb``/``B-iFP`` assume convexity), ``allowable_gap``
    (absolute gap, default 1e-6), ``compile`` (``cache``: the NLP functions are
    generated as C, compiled once with the system C compiler into
    ``cache_dir`` and reused by every later process - the first build takes
    minutes, then each node NLP is 4-7x faster than in CasADi's virtual machine;
    ``none``: no compilation), ``cache_dir`` (default ``$QEMPC_CACHE`` or
    ``~/.cache/qempc``), ``problem`` (problem file, default: the runtime's
    problem tables), ``quiet`` (silence Bonmin's stdout, default true).

    Formulation: multiple shooting in scaled units (y [cm], v [0.1 m/s],
    p_A [bar]): decision vector ``[f_0, d_0, ..., f_{N-1}, d_{N-1}, s_1, ..., s_N]``
    with the state variables bounded by y_min <= y_k <= y_max (29) and the
    shooting equalities ``s_{k+1} = F(s_k, f_k, d_k)``; with single shooting
    the Hessian of the composed model is dense and its generated code enormous.

    ``decide`` returns the first move of the Bonmin solution; ``depth`` is the
    solve time in microseconds (there is no tree); ``feasible`` is the exact
    re-evaluation's feasibility. An integral incumbent is accepted also when
    Bonmin stops on a limit (``limit_hit``). Without an integer solution the
    decision is ``u = 0``, infeasible (the runtime's ``infeasible`` action applies).
    """

    name = "minlp"
    requires_tree = False

    _OPTIONS = ("substeps", "time_limit", "node_limit", "algorithm", "allowable_gap", "problem", "quiet",
                "compile", "cache_dir")
    #: bump when the symbolic formulation changes (part of the compiled-code cache key)
    FORMULATION = 2
    #: state scaling of the shooting variables: y [m] / SY etc.
    SY, SV, SP = 0.01, 0.1, 1.0e5

    def __init__(self, problem: Problem | str | Path | None = None, *, substeps: int = 20,
                 time_limit: float = 5.0, node_limit: int = 2000, algorithm: str = "B-BB",
                 allowable_gap: float = 1e-6, quiet: bool = True, compile: str = "cache",
                 cache_dir: str | Path | None = None) -> None:
        try:
            import casadi as ca
        except ImportError as exc:
            raise ControllerError(f"controller 'minlp' needs casadi (install the 'minlp' extra): {exc}") from None
        if problem is None:
            problem = load_problem(DEFAULT_CLUTCH_CONFIG)
        elif not isinstance(problem, Problem):
            problem = load_problem(problem)
        if problem.name != "clutch":
            raise ControllerError(f"controller 'minlp' models the clutch problem only, got {problem.name!r}")
        if set(problem.levels.tolist()) != {VENT, HOLD, FILL}:
            raise ControllerError(f"controller 'minlp' needs levels {VENT, HOLD, FILL}, got {problem.levels}")
        if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
            raise ControllerError(f"[controller.minlp] substeps: expected an integer >= 1, got {substeps!r}")
        for key, value in (("time_limit", time_limit), ("allowable_gap", allowable_gap)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
                raise ControllerError(f"[controller.minlp] {key}: expected a number > 0, got {value!r}")
        if isinstance(node_limit, bool) or not isinstance(node_limit, int) or node_limit < 1:
            raise ControllerError(f"[controller.minlp] node_limit: expected an integer >= 1, got {node_limit!r}")
        if algorithm not in ("B-BB", "B-OA", "B-QG", "B-Hyb", "B-iFP", "B-Ecp"):
            raise ControllerError(f"[controller.minlp] algorithm: unknown Bonmin algorithm {algorithm!r}")
        if compile not in ("cache", "none"):
            raise ControllerError(f"[controller.minlp] compile: expected 'cache' or 'none', got {compile!r}")
        self.problem = problem
        self.prm = ClutchParams.from_mapping(problem.plant)
        self.substeps = substeps
        self.time_limit = float(time_limit)
        self.node_limit = node_limit
        self.algorithm = algorithm
        self.allowable_gap = float(allowable_gap)
        self.quiet = bool(quiet)
        self.compile = compile
        self.cache_dir = Path(cache_dir) if cache_dir is not None else Path(
            os.environ.get("QEMPC_CACHE", Path.home() / ".cache" / "qempc"))
        self.compiled_library: Optional[Path] = None
        self._ca = ca
        self._build()
        self.last: Optional[MinlpResult] = None
        self._prev: Optional[np.ndarray] = None

    @classmethod
    def from_config(cls, context: ControllerContext) -> "MinlpController":
        options = dict(context.options or {})
        unknown = sorted(set(options) - set(cls._OPTIONS))
        if unknown:
            raise ControllerError(f"[controller.minlp] unknown key(s): {', '.join(unknown)} "
                                  f"(known: {', '.join(cls._OPTIONS)})")
        problem = problem_for_context(context, options)
        options.pop("problem", None)
        return cls(problem, **options)

    # -- the symbolic problem ---------------------------------------------------
    def _build(self) -> None:
        ca = self._ca
        ops = casadi_ops()
        prm = self.prm
        pb = self.problem
        N = pb.horizon
        spec = pb.spec
        Q, R, P = float(spec["Q"]), float(spec["R"]), float(spec["P"])
        wspan = prm.w_span
        SY, SV, SP = self.SY, self.SV, self.SP

        # one sample in scaled units as a CasADi Function (SX inside)
        s = ca.SX.sym("s", 3)
        bf = ca.SX.sym("bf")  # supply valve open
        bd = ca.SX.sym("bd")  # exhaust valve open

        def flow(p_):
            return bf * fill_flow(p_, prm, ops) + bd * vent_flow(p_, prm, ops)

        y1, v1, p1 = rk4_sample(s[0] * SY, s[1] * SV, s[2] * SP, flow, pb.Ts, self.substeps, prm, ops)
        step = ca.Function("clutch_sample", [s, bf, bd],
                           [ca.vertcat(y1 / SY, v1 / SV, p1 / SP), flow(s[2] * SP)])
        self._step = step

        xt = ca.MX.sym("xt", 4)
        B = ca.MX.sym("B", 2 * N)  # [f_0, d_0, f_1, d_1, ...]
        S = ca.MX.sym("S", 3 * N)  # scaled states s_1 .. s_N
        r = xt[3]
        sk = ca.vertcat((r - xt[0]) / SY, xt[1] / SV, xt[2] / SP)
        cost = 0
        g, lbg, ubg = [], [], []
        for k in range(N):
            e = (sk[0] * SY - r) / r
            nxt, w = step(sk, B[2 * k], B[2 * k + 1])
            cost = cost + Q * e * e + R * (w / wspan) ** 2
            sn = S[3 * k:3 * k + 3]
            g.append(nxt - sn)
            lbg += [0.0, 0.0, 0.0]
            ubg += [0.0, 0.0, 0.0]
            sk = sn
        e = (sk[0] * SY - r) / r
        cost = cost + P * e * e
        for k in range(N):
            g.append(B[2 * k] + B[2 * k + 1])
            lbg.append(0.0)
            ubg.append(1.0)
        if math.isfinite(pb.delta):
            g.append(sk[0] * SY - r)
            lbg.append(-pb.delta)
            ubg.append(pb.delta)
        lbx = [0.0] * (2 * N)
        ubx = [1.0] * (2 * N)
        for _ in range(N):
            lbx += [pb.y_min / SY, -ca.inf, 0.5 * prm.P_0 / SP]
            ubx += [pb.y_max / SY, ca.inf, 1.1 * prm.P_S / SP]
        x = ca.vertcat(B, S)
        nlp = {"x": x, "p": xt, "f": cost, "g": ca.vertcat(*g)}
        opts = {
            "discrete": [True] * (2 * N) + [False] * (3 * N),
            "print_time": False,
            "bonmin.algorithm": self.algorithm,
            "bonmin.time_limit": self.time_limit,
            "bonmin.node_limit": self.node_limit,
            "bonmin.allowable_gap": self.allowable_gap,
            "bonmin.print_level": 0,
            "bonmin.sb": "yes",
            "bonmin.max_iter": 200,
            "bonmin.bb_log_level": 0,
            "bonmin.nlp_log_level": 0,
        }
        solver = ca.nlpsol("qempc_minlp", "bonmin", nlp, opts)
        if self.compile == "cache":
            lib = self._compiled(solver)
            if lib is not None:
                # a compiled oracle has no symbolic derivatives to detect the nonlinear structure
                solver = ca.nlpsol("qempc_minlp", "bonmin", str(lib),
                                   {**opts, "pass_nonlinear_variables": False,
                                    "pass_nonlinear_constraints": False})
                self.compiled_library = lib
        self._solver = solver
        self._cost_fn = ca.Function("qempc_minlp_cost", [x, xt], [cost])
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)
        self._lbx, self._ubx = np.array(lbx), np.array(ubx)
        self._N = N

    def cache_key(self) -> str:
        """sha256 of what the generated code depends on (problem, formulation, casadi version)."""
        import hashlib

        text = "|".join([self.problem.hash(), str(self.substeps), str(self.FORMULATION),
                         self._ca.__version__, f"{self.SY},{self.SV},{self.SP}"])
        return hashlib.sha256(text.encode()).hexdigest()[:20]

    def _compiled(self, solver) -> Optional[Path]:
        """The NLP functions as a shared library in the cache (compiled now if missing)."""
        import shutil
        import subprocess
        import tempfile

        lib = self.cache_dir / f"minlp-{self.cache_key()}.so"
        if lib.exists():
            return lib
        cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
        if cc is None:
            log.warning("minlp: no C compiler found; solving with CasADi's virtual machine (slow)")
            return None
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        log.warning("minlp: compiling the NLP functions once into %s (takes minutes)", lib)
        with tempfile.TemporaryDirectory(dir=self.cache_dir) as tmp:
            src = Path(tmp) / "minlp_nlp.c"
            cwd = os.getcwd()
            try:
                os.chdir(tmp)
                solver.generate_dependencies(src.name)
            finally:
                os.chdir(cwd)
            out = Path(tmp) / lib.name
            t0 = time.perf_counter()
            proc = subprocess.run([cc, "-O1", "-fPIC", "-shared", str(src), "-o", str(out), "-lm"],
                                  capture_output=True, text=True)
            if proc.returncode != 0:
                log.warning("minlp: compilation failed (%s); using CasADi's virtual machine",
                            proc.stderr.strip().splitlines()[-1:] or proc.returncode)
                return None
            os.replace(out, lib)
            log.warning("minlp: compiled in %.0f s", time.perf_counter() - t0)
        return lib

    @staticmethod
    def _encode(seq: np.ndarray) -> np.ndarray:
        seq = np.asarray(seq)
        z = np.zeros(2 * len(seq))
        z[0::2] = seq == FILL
        z[1::2] = seq == VENT
        return z

    @staticmethod
    def _decode(z: np.ndarray) -> np.ndarray:
        f = np.round(z[0::2]) > 0.5
        d = np.round(z[1::2]) > 0.5
        seq = np.full(len(f), HOLD, dtype=np.int64)
        seq[f] = FILL
        seq[d & ~f] = VENT
        return seq

    def initial_guess(self, xt: np.ndarray, seq: np.ndarray) -> np.ndarray:
        """Decision vector of a sequence: its binaries and the rolled-out scaled states."""
        st = np.array([(xt[3] - xt[0]) / self.SY, xt[1] / self.SV, xt[2] / self.SP])
        states = []
        for u in seq:
            nxt, _ = self._step(st, float(u == FILL), float(u == VENT))
            st = np.asarray(nxt).reshape(-1)
            states.append(st)
        guess = np.concatenate([self._encode(seq), np.concatenate(states)])
        return np.clip(guess, self._lbx, self._ubx)

    def model_cost(self, xt: Sequence[float], seq: Sequence[int]) -> float:
        """Cost (28) of a sequence on the symbolic model (RK4, ``substeps``), for checks."""
        x = _xt(xt)
        return float(self._cost_fn(self.initial_guess(x, np.asarray(seq)), x))

    # -- solving ------------------------------------------------------------------
    def solve(self, xt: Sequence[float], warm: Optional[Sequence[int]] = None) -> MinlpResult:
        """Solve the MINLP at x~ (warm: initial guess sequence, default HOLD everywhere)."""
        x = _xt(xt)
        N = self._N
        seq0 = np.full(N, HOLD) if warm is None else np.asarray(warm)
        t0 = time.perf_counter()
        try:
            x0 = self.initial_guess(x, seq0)
            with _quiet_stdout(self.quiet):
                res = self._solver(x0=x0, lbx=self._lbx, ubx=self._ubx, lbg=self._lbg,
                                   ubg=self._ubg, p=x)
            stats = self._solver.stats()
            status = str(stats.get("return_status", "?"))
            z = np.asarray(res["x"]).reshape(-1)
            b = z[:2 * N]
            # an integral incumbent counts also when Bonmin stopped on a time/node limit
            solved = bool(stats.get("success", False))
            success = solved or bool(
                np.all(np.isfinite(b)) and np.max(np.abs(b - np.round(b))) < 1e-5
                and "INFEASIBLE" not in status.upper())
            model_cost = float(res["f"])
        except RuntimeError as exc:  # Bonmin/Ipopt failure
            status, success, solved, z = f"error: {exc}".splitlines()[-1][:200], False, False, None
            model_cost = math.inf
        dt = time.perf_counter() - t0
        if z is None or not success or not np.all(np.isfinite(z)):
            return MinlpResult(np.zeros(N, dtype=np.int64), status, False, math.inf, math.inf, False, dt)
        seq = self._decode(b)
        J, feas = evaluate_sequence(self.problem, seq, x[None, :])
        return MinlpResult(seq, status, True, model_cost, float(J[0]), bool(feas[0]), dt, not solved)

    def reset(self) -> None:
        self._prev = None
        self.last = None

    def decide(self, xt: Sequence[float]) -> Decision:
        res = self.solve(xt, shift_sequence(self._prev))
        self.last = res
        us = min(int(round(res.solve_time * 1e6)), 2 ** 31 - 1)
        if not res.success:
            self._prev = None
            return Decision(0, NO_LEAF, us, False, False)
        self._prev = res.sequence
        return Decision(int(res.sequence[0]), NO_LEAF, us, False, res.feasible)

    def describe(self) -> dict:
        return {"controller": self.name, "solver": "bonmin", "algorithm": self.algorithm,
                "substeps": self.substeps, "time_limit": self.time_limit,
                "node_limit": self.node_limit, "horizon": self._N}
