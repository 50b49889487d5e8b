"""What the online controllers (``exact``, ``minlp``) share.

Both solve the problem P2 of the tree at every sample through the runtime's
:class:`runtime.controllers.Controller` interface. They find their problem the
same way (:func:`resolve_problem`, :func:`problem_for_context`), read their
``[controller.<name>]`` options with the strict reader (:func:`options_table`),
check the parameter vector (:func:`parameter_vector`) and warm-start with the
shifted previous sequence (:func:`shift_sequence`).
"""
from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from qempc import paths
from qempc.tomlconf import Table
from runtime.controllers import ControllerContext
from runtime.errors import ControllerError

from .errors import SolverError
from .problem import Problem
from .problems import load_problem, problem_of

__all__ = ["resolve_problem", "problem_for_context", "options_table", "shift_sequence", "parameter_vector"]


def resolve_problem(problem: Problem | str | os.PathLike | None) -> Problem:
    """A :class:`Problem` as given, loaded from a config file, or (None) the shipped clutch problem."""
    if isinstance(problem, Problem):
        return problem
    return load_problem(paths.config("clutch.toml") if problem is None else problem)


def problem_for_context(context: ControllerContext | None, options: Mapping[str, Any]) -> Problem:
    """The NIP problem for a runtime controller context.

    ``options["problem"]`` (a path) wins; otherwise the raw ``[plant]`` and
    ``[problem]`` tables of the runtime's ``ProblemConfig`` (the same tables the
    tree's problem hash covers); otherwise the shipped ``clutch.toml``.
    """
    path = options.get("problem")
    if path is not None:
        return load_problem(path)
    if context is not None and context.problem is not None:
        return problem_of(context.problem)
    return resolve_problem(None)


def options_table(name: str, options: Mapping[str, Any] | None) -> Table:
    """A strict reader of the ``[controller.<name>]`` options (errors: ``ControllerError``)."""
    return Table(dict(options or {}), f"controller.{name}", "<config>", error=ControllerError)


def shift_sequence(seq: np.ndarray | None) -> np.ndarray | None:
    """``[u_1, ..., u_{N-1}, u_{N-1}]`` (the receding-horizon warm start), None stays None."""
    if seq is None:
        return None
    seq = np.asarray(seq)
    return np.concatenate([seq[1:], seq[-1:]])


def parameter_vector(xt: Sequence[float], n: int = 4) -> np.ndarray:
    """x~ as a float64 (n,) array: [e, v, p_A, r] (n = 4), [e, v, p_A, r, dr] with preview
    (n = 5), or the problem's own n entries (SolverError otherwise).

    :raises SolverError: if ``xt`` does not have ``n`` values.
    """
    x = np.asarray(xt, dtype=np.float64).reshape(-1)
    if x.shape != (n,):
        names = {4: " [e, v, p_A, r]", 5: " [e, v, p_A, r, dr]"}.get(n, "")
        raise SolverError(f"xt: expected {n} values{names}, got shape {x.shape}")
    return x
