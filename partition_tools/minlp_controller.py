"""The online ``minlp`` controller: the clutch problem as a mixed-integer NLP (CasADi + Bonmin).

Optional (``minlp`` extra: casadi with its bundled Bonmin). The same problem P2
as the tree: per sample k two binaries ``f_k`` (supply valve open) and ``d_k``
(exhaust valve open) with ``f_k + d_k <= 1`` (FILL, VENT, HOLD = both 0),
valve flow ``w_k = f_k w_fill(p_A,k) + d_k w_vent(p_A,k)`` (exact for binary
values; the relaxation is a duty-cycle mix of the two valves), the 3rd-order
model integrated over each sample Ts with ``substeps`` classical RK4 steps
(multiple shooting, scaled states), the cost (28) and the bounds
y_min <= y_k <= y_max, k = 1..N (and (6) if the problem has a delta). Model
and cost are the problem's own Python functions evaluated on CasADi symbols
(:mod:`partition_tools.symbolic_model`), not a second copy.

Solved by Bonmin's nonlinear branch and bound (``B-BB``, Ipopt at the nodes),
warm-started with the shifted previous solution (binaries and the states
rolled out from them). The NLP functions are generated as C and compiled once
into a cache (``compile = "cache"``); CasADi's virtual machine is several
times slower per node (measured 4-7x). Bonmin is a *local* MINLP method on
this non-convex problem (every node NLP is solved locally), so it may stop at
a worse sequence than the exact optimum; the controller re-evaluates every
returned sequence with the exact problem's
:func:`~partition_tools.solver.evaluate_sequence` (same model, same fold as
the exact solver) and reports both numbers.

The runtime finds it by the name ``minlp`` through the ``qempc.controllers``
entry-point group (``pyproject.toml``).
"""
from __future__ import annotations

import contextlib
import hashlib
import logging
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from plant_emulator.physics import FILL, HOLD, VENT
from runtime.controllers import NO_LEAF, Controller, ControllerContext, Decision
from runtime.errors import ControllerError

from .controller_support import (options_table, parameter_vector, problem_for_context, resolve_problem,
                                 shift_sequence)
from .problem import Problem
from .solver import evaluate_sequence
from .symbolic_model import SymbolicClutch, Valves, casadi_ops

log = logging.getLogger(__name__)

__all__ = ["MinlpController", "MinlpOptions", "MinlpResult"]

#: Bonmin's algorithms (``B-OA``, ``B-QG``, ``B-Hyb``, ``B-iFP``, ``B-Ecp`` assume convexity).
ALGORITHMS = ("B-BB", "B-OA", "B-QG", "B-Hyb", "B-iFP", "B-Ecp")


@dataclass(frozen=True)
class MinlpOptions:
    """The ``[controller.minlp]`` options (see :class:`MinlpController`)."""

    substeps: int = 20
    time_limit: float = 5.0
    node_limit: int = 2000
    algorithm: str = "B-BB"
    allowable_gap: float = 1e-6
    quiet: bool = True
    compile: str = "cache"
    cache_dir: str | None = None

    @classmethod
    def read(cls, values: Mapping[str, Any]) -> "MinlpOptions":
        """Validate option values (``ControllerError`` naming the key; unknown keys refused)."""
        t = options_table("minlp", {k: (str(v) if isinstance(v, os.PathLike) else v)
                                    for k, v in values.items() if v is not None})
        d = cls()
        opts = cls(substeps=t.integer("substeps", d.substeps, lo=1),
                   time_limit=t.number("time_limit", d.time_limit, lo=0.0, lo_open=True),
                   node_limit=t.integer("node_limit", d.node_limit, lo=1),
                   algorithm=t.string("algorithm", d.algorithm, choices=ALGORITHMS),
                   allowable_gap=t.number("allowable_gap", d.allowable_gap, lo=0.0, lo_open=True),
                   quiet=t.boolean("quiet", d.quiet),
                   compile=t.string("compile", d.compile, choices=("cache", "none")),
                   cache_dir=t.string("cache_dir") if t.has("cache_dir") else None)
        t.finish()
        return opts


@contextlib.contextmanager
def _quiet_stdout(enabled: bool = True) -> Iterator[None]:
    """Silence C-level stdout (Bonmin/Cbc print NLP0012I... lines whatever the log options)."""
    if not enabled:
        yield
        return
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

    :raises ControllerError: without casadi, for a problem other than the constant-reference
        clutch with levels VENT, HOLD, FILL, or for a bad option (named).
    :raises PartitionConfigError: if the problem file cannot be loaded.
    """

    name = "minlp"
    requires_tree = False

    #: bump when the symbolic formulation changes (part of the compiled-code cache key)
    FORMULATION = 3
    #: state scaling of the shooting variables: y [m] / SY etc.
    SY, SV, SP = 0.01, 0.1, 1.0e5

    def __init__(self, problem: Problem | str | os.PathLike | None = None, *, substeps: int = 20,
                 time_limit: float = 5.0, node_limit: int = 2000, algorithm: str = "B-BB",
                 allowable_gap: float = 1e-6, quiet: bool = True, compile: str = "cache",
                 cache_dir: str | os.PathLike | None = None) -> None:
        try:
            import casadi as ca
        except ImportError as exc:
            raise ControllerError(f"controller 'minlp' needs casadi (install the 'minlp' extra): {exc}") from exc
        problem = resolve_problem(problem)
        if problem.name != "clutch":
            raise ControllerError(f"controller 'minlp' models the clutch problem only, got {problem.name!r}")
        if problem.n_state != 3:
            raise ControllerError("controller 'minlp' models the constant-reference clutch problem only "
                                  f"(state [y, v, p_A]), got state {list(problem.state_names)} "
                                  f"(preview = {problem.spec.get('preview')!r})")
        if set(problem.levels.tolist()) != {VENT, HOLD, FILL}:
            raise ControllerError(f"controller 'minlp' needs levels {VENT, HOLD, FILL}, got {problem.levels}")
        o = MinlpOptions.read(dict(substeps=substeps, time_limit=time_limit, node_limit=node_limit,
                                   algorithm=algorithm, allowable_gap=allowable_gap, quiet=quiet,
                                   compile=compile, cache_dir=cache_dir))
        self.problem = problem
        self.options = o
        self.substeps, self.time_limit, self.node_limit = o.substeps, o.time_limit, o.node_limit
        self.algorithm, self.allowable_gap, self.quiet, self.compile = (o.algorithm, o.allowable_gap,
                                                                        o.quiet, o.compile)
        self.cache_dir = Path(o.cache_dir) if o.cache_dir is not None else Path(
            os.environ.get("QEMPC_CACHE", Path.home() / ".cache" / "qempc"))
        self.compiled_library: Path | None = None
        self._ca = ca
        self.model = SymbolicClutch(problem, casadi_ops(), substeps=self.substeps)
        self.prm = self.model.params
        self._N = problem.horizon
        self._build()
        self.last: MinlpResult | None = None
        self._prev: np.ndarray | None = None

    @classmethod
    def from_config(cls, context: ControllerContext) -> "MinlpController":
        """From ``[controller.minlp]`` (the options above, ``problem``: a config path)."""
        options = dict(context.options or {})
        path = options.pop("problem", None)
        opts = MinlpOptions.read(options)  # refuses unknown keys before casadi is imported
        return cls(problem_for_context(context, {"problem": path}), **asdict(opts))

    # -- the symbolic problem ---------------------------------------------------
    def _sample_function(self):
        """One sample in scaled units as a CasADi Function (SX inside): (s, f, d) -> (s+, l_u(s, u))."""
        ca, m = self._ca, self.model
        SY, SV, SP = self.SY, self.SV, self.SP
        s = ca.SX.sym("s", 3)
        valves = Valves(ca.SX.sym("bf"), ca.SX.sym("bd"))  # supply / exhaust valve open
        state = [s[0] * SY, s[1] * SV, s[2] * SP]
        y1, v1, p1 = m.sample(*state, valves)
        # l_u of the clutch depends on the state and the valves only (x~ unused: None)
        return ca.Function("clutch_sample", [s, valves.fill, valves.vent],
                           [ca.vertcat(y1 / SY, v1 / SV, p1 / SP), m.stage_input(state, valves, None)])

    def _nlp(self) -> tuple[dict, list, list, list, list]:
        """The NLP of multiple shooting: (nlp dict, lbg, ubg, lbx, ubx)."""
        ca, m, pb, N = self._ca, self.model, self.problem, self._N
        SY, SV, SP = self.SY, self.SV, self.SP
        xt = ca.MX.sym("xt", 4)
        B = ca.MX.sym("B", 2 * N)  # [f_0, d_0, f_1, d_1, ...]
        S = ca.MX.sym("S", 3 * N)  # scaled states s_1 .. s_N
        s0 = m.initial_state(xt)
        sk = ca.vertcat(s0[0] / SY, s0[1] / SV, s0[2] / SP)
        cost = 0
        g, lbg, ubg = [], [], []
        for k in range(N):
            nxt, l_u = self._step(sk, B[2 * k], B[2 * k + 1])
            cost = cost + m.stage_state([sk[0] * SY, sk[1] * SV, sk[2] * SP], xt) + l_u
            sn = S[3 * k:3 * k + 3]
            g.append(nxt - sn)
            lbg += [0.0, 0.0, 0.0]
            ubg += [0.0, 0.0, 0.0]
            sk = sn
        cost = cost + m.terminal([sk[0] * SY, sk[1] * SV, sk[2] * SP], xt)
        for k in range(N):
            g.append(B[2 * k] + B[2 * k + 1])
            lbg.append(0.0)
            ubg.append(1.0)
        if math.isfinite(pb.delta):
            g.append(sk[0] * SY - xt[3])
            lbg.append(-pb.delta)
            ubg.append(pb.delta)
        lbx = [0.0] * (2 * N)
        ubx = [1.0] * (2 * N)
        p0, ps = m.params.P_0, m.params.P_S
        for _ in range(N):
            lbx += [pb.y_min / SY, -ca.inf, 0.5 * p0 / SP]
            ubx += [pb.y_max / SY, ca.inf, 1.1 * ps / SP]
        nlp = {"x": ca.vertcat(B, S), "p": xt, "f": cost, "g": ca.vertcat(*g)}
        return nlp, lbg, ubg, lbx, ubx

    def _solver_options(self) -> dict:
        return {
            "discrete": [True] * (2 * self._N) + [False] * (3 * self._N),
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

    def _build(self) -> None:
        """The sample function, the NLP and the Bonmin solver (compiled from the cache if asked)."""
        ca = self._ca
        self._step = self._sample_function()
        nlp, lbg, ubg, lbx, ubx = self._nlp()
        opts = self._solver_options()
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
        self._cost_fn = ca.Function("qempc_minlp_cost", [nlp["x"], nlp["p"]], [nlp["f"]])
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)
        self._lbx, self._ubx = np.array(lbx), np.array(ubx)

    def cache_key(self) -> str:
        """sha256 of what the generated code depends on (problem, formulation, casadi version)."""
        text = "|".join([self.problem.hash(), str(self.substeps), str(self.FORMULATION),
                         self._ca.__version__, f"{self.SY},{self.SV},{self.SP}"])
        return hashlib.sha256(text.encode()).hexdigest()[:20]

    def _compiled(self, solver) -> Path | None:
        """The NLP functions as a shared library in the cache (compiled now if missing)."""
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
        s0 = self.model.initial_state(xt)
        st = np.array([s0[0] / self.SY, s0[1] / self.SV, s0[2] / self.SP])
        states = []
        for u in seq:
            nxt, _ = self._step(st, float(u == FILL), float(u == VENT))
            st = np.asarray(nxt).reshape(-1)
            states.append(st)
        guess = np.concatenate([self._encode(seq), np.concatenate(states)])
        return np.clip(guess, self._lbx, self._ubx)

    def model_cost(self, xt: Sequence[float], seq: Sequence[int]) -> float:
        """Cost (28) of a sequence on the symbolic model (RK4, ``substeps``), for checks.

        :raises SolverError: if ``xt`` does not have 4 values.
        """
        x = parameter_vector(xt)
        return float(self._cost_fn(self.initial_guess(x, np.asarray(seq)), x))

    # -- solving ------------------------------------------------------------------
    def _bonmin(self, x: np.ndarray, seq0: np.ndarray) -> tuple[np.ndarray | None, str, bool, bool, float]:
        """One Bonmin run: (decision vector or None, status, integral, solved, objective)."""
        N = self._N
        try:
            x0 = self.initial_guess(x, seq0)
            with _quiet_stdout(self.quiet):
                res = self._solver(x0=x0, lbx=self._lbx, ubx=self._ubx, lbg=self._lbg,
                                   ubg=self._ubg, p=x)
        except RuntimeError as exc:  # Bonmin/Ipopt failure
            return None, f"error: {exc}".splitlines()[-1][:200], False, False, math.inf
        stats = self._solver.stats()
        status = str(stats.get("return_status", "?"))
        z = np.asarray(res["x"]).reshape(-1)
        b = z[:2 * N]
        # an integral incumbent counts also when Bonmin stopped on a time/node limit
        solved = bool(stats.get("success", False))
        success = solved or bool(np.all(np.isfinite(b)) and np.max(np.abs(b - np.round(b))) < 1e-5
                                 and "INFEASIBLE" not in status.upper())
        return z, status, success, solved, float(res["f"])

    def solve(self, xt: Sequence[float], warm: Sequence[int] | None = None) -> MinlpResult:
        """Solve the MINLP at x~ (warm: initial guess sequence, default HOLD everywhere).

        :raises SolverError: if ``xt`` does not have 4 values.
        """
        x = parameter_vector(xt)
        N = self._N
        seq0 = np.full(N, HOLD) if warm is None else np.asarray(warm)
        t0 = time.perf_counter()
        z, status, success, solved, model_cost = self._bonmin(x, seq0)
        dt = time.perf_counter() - t0
        if z is None or not success or not np.all(np.isfinite(z)):
            return MinlpResult(np.zeros(N, dtype=np.int64), status, False, math.inf, math.inf, False, dt)
        seq = self._decode(z[:2 * N])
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
