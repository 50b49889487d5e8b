"""The online ``exact`` controller: the exact quantized NMPC solved at every sample.

The paper's "exact quantized NMPC" (blue line of Figure 2):
:func:`partition_tools.solver.solve_points` (exact global branch and bound) at
the current x~, warm-started with the previous optimal sequence shifted by one
sample (``[u_1, ..., u_{N-1}, u_{N-1}]``). The warm start only speeds the
search; the optimum (and its lexicographic tie-break) does not depend on it,
so the decision is exactly ``solve_points(x~).U[0, 0]``.

It runs in the runtime's loop through :class:`runtime.controllers.Controller`
(same CAN contract, same plant as the explicit controller). The runtime finds
it by the name ``exact`` through the ``qempc.controllers`` entry-point group
(``pyproject.toml``), so the runtime never names this package.
"""
from __future__ import annotations

import math
import os
from collections.abc import Sequence

import numpy as np

from runtime.controllers import NO_LEAF, Controller, ControllerContext, Decision
from runtime.errors import ControllerError

from .controller_support import (options_table, parameter_vector, problem_for_context, resolve_problem,
                                 shift_sequence)
from .problem import Problem
from .solver import solve_points

__all__ = ["ExactController", "RUNTIME_PARAMETERS"]

#: The parameter vectors the runtime gives a controller, by length: x~ without and with the
#: previewed reference r_N (``[problem] preview``, :func:`runtime.config.parameter_names`); with
#: ``preview = "trajectory"`` also [e, v, p_A, r, dr_1, ..., dr_N] (4 + N).
RUNTIME_PARAMETERS = {4: "[e, v, p_A, r]", 5: "[e, v, p_A, r, dr] with [problem] preview"}


class ExactController(Controller):
    """Exact quantized NMPC solved online at every sample (see the module doc).

    ``decide`` returns ``Decision(u*, -1, nodes, False, feasible)``: ``depth``
    carries the branch-and-bound effort (model steps, ``PointSolutions.nodes``)
    since there is no tree. At an infeasible state ``u = 0`` ("no move") and
    ``feasible = False``: the runtime then applies its configured
    ``[controller] infeasible`` action, as for an infeasible tree leaf. The
    last optimal sequence and cost are kept in :attr:`last_sequence` /
    :attr:`last_cost`.

    Any problem works (e.g. in :mod:`partition_tools.simulate`); :meth:`from_config`, the
    runtime's way in, also checks that x~ is what the runtime gives (:data:`RUNTIME_PARAMETERS`).

    :raises PartitionConfigError: if the problem file cannot be loaded.
    """

    name = "exact"
    requires_tree = False

    def __init__(self, problem: Problem | str | os.PathLike | None = None, warm_start: bool = True) -> None:
        problem = resolve_problem(problem)
        self.problem = problem
        self.warm_start = bool(warm_start)
        self.last_sequence: np.ndarray | None = None
        self.last_cost = math.inf
        self.last_nodes = 0
        # compile / load the solver now, not in the first control cycle
        solve_points(problem, problem.random_points(1, 0))

    @classmethod
    def from_config(cls, context: ControllerContext) -> "ExactController":
        """From ``[controller.exact]``: ``problem`` (a config path) and ``warm_start`` (bool).

        :raises ControllerError: a bad option, or a problem whose parameters are not what the
            runtime gives (:data:`RUNTIME_PARAMETERS`).
        """
        t = options_table(cls.name, context.options)
        path = t.raw("problem", None)
        warm = t.boolean("warm_start", True)
        t.finish()
        problem = problem_for_context(context, {"problem": path})
        if problem.n_params not in RUNTIME_PARAMETERS and not problem.spec.get("preview") == "trajectory":
            raise ControllerError(f"controller 'exact': problem {problem.name!r} has {problem.n_params} "
                                  f"parameters {list(problem.param_names)}; the runtime gives "
                                  + " or ".join(f"{n} ({v})" for n, v in RUNTIME_PARAMETERS.items()))
        return cls(problem, warm_start=warm)

    def reset(self) -> None:
        self.last_sequence = None
        self.last_cost = math.inf

    def warm(self) -> np.ndarray | None:
        """The warm start the next decision uses (shifted previous optimum), or None."""
        return shift_sequence(self.last_sequence) if self.warm_start else None

    def solve(self, xt: Sequence[float]) -> tuple[float, np.ndarray, bool, int]:
        """``solve_points`` at x~ with the shifted warm start; returns (V*, U* (N,), feasible, nodes).

        :raises SolverError: if ``xt`` does not have the problem's n values.
        """
        x = parameter_vector(xt, self.problem.n_params)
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
