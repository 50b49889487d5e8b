"""The NIP solver API in one place (re-exports, and :func:`warmup`).

* :mod:`partition_tools.nip` -- exact branch and bound for P2 at points
  (:func:`solve_points`), brute force (:func:`enumerate_all`), sequence
  evaluation (:func:`evaluate_sequence`, :func:`evaluate_sequences`).
* :mod:`partition_tools.procedure2` -- Procedure 2 (eq. (13)) and Procedure 3 (eq. (15)).
* :mod:`partition_tools.bnb` -- the compiled building blocks both share.

All routines are generic over :class:`~partition_tools.problem.Problem`
(numba kernels), compiled once with ``cache=True`` and single-threaded; call
:func:`warmup` once per process (or before forking) to pay compilation /
cache loading up front.
"""
from __future__ import annotations

from .nip import (PointSolutions, compiled_entry, enumerate_all, evaluate_sequence, evaluate_sequences,
                  solve_points)
from .problem import Problem
from .procedure2 import Procedure2Result, compiled_procedure2, procedure2, procedure3

__all__ = ["PointSolutions", "solve_points", "evaluate_sequence", "evaluate_sequences",
           "enumerate_all", "Procedure2Result", "procedure2", "procedure3", "warmup"]


def warmup(problem: Problem | None = None) -> None:
    """Compile (or load from cache) every entry point now, e.g. before forking workers.

    With a ``problem``, also solve one point of it (compiles its kernels).
    """
    for name in ("solve", "enumerate", "evaluate"):
        compiled_entry(name)
    compiled_procedure2()
    if problem is not None:
        solve_points(problem, problem.random_points(1, 0))
