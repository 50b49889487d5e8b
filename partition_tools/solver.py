"""The NIP solver API in one place (re-exports).

* :mod:`partition_tools.nip` -- exact branch and bound for P2 at points
  (:func:`solve_points`), brute force (:func:`enumerate_all`), sequence
  evaluation (:func:`evaluate_sequence`, :func:`evaluate_sequences`).
* :mod:`partition_tools.procedure2` -- Procedure 2 (eq. (13)) and Procedure 3 (eq. (15)).

All routines are generic over :class:`~partition_tools.problem.Problem`
(numba kernels), compiled once with ``cache=True`` and single-threaded; call
:func:`warmup` once per process (or before forking) to pay compilation /
cache loading up front.
"""
from __future__ import annotations

from .nip import PointSolutions, enumerate_all, evaluate_sequence, evaluate_sequences, solve_points, warmup
from .procedure2 import Procedure2Result, procedure2, procedure3

__all__ = ["PointSolutions", "solve_points", "evaluate_sequence", "evaluate_sequences",
           "enumerate_all", "Procedure2Result", "procedure2", "procedure3", "warmup"]
