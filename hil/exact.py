"""The exact solver at the states a run recorded (the reference of the comparison).

:class:`ExactReference` wraps the offline NIP solver (``partition_tools``):
:meth:`~ExactReference.first_moves` solves P2 at each recorded x~ (the exact
NMPC's first move u*_0 and optimal cost V*), and
:meth:`~ExactReference.open_loop_suboptimality` evaluates a tree's leaf
sequences at the same states (J(K_leaf, x~) - V*(x~)).
"""
from __future__ import annotations

import os
from typing import Mapping, Optional

import numpy as np

from partition_tools.problem import Problem
from partition_tools.solver import evaluate_sequence, solve_points
from runtime.tree import TreeArtifact

__all__ = ["ExactReference"]


class ExactReference:
    """P2 of a problem, solved point by point by ``partition_tools``."""

    def __init__(self, problem: Problem) -> None:
        self.problem = problem

    def first_moves(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u*_0 (P,), V* (P,)) of P2 at the rows of X, 0 / inf where infeasible.

        Solved point by point in record order with the previous optimum shifted as
        warm start (speed only: the optimum does not depend on it).
        """
        u0 = np.zeros(len(X), dtype=np.int64)
        V = np.full(len(X), np.inf)
        prev = None
        for i, x in enumerate(X):
            warm = None if prev is None else np.concatenate([prev[1:], prev[-1:]])[None, :]
            sol = solve_points(self.problem, x[None, :], warm)
            if sol.feasible[0]:
                prev = sol.U[0].copy()
                u0[i] = int(sol.U[0, 0])
                V[i] = float(sol.V[0])
            else:
                prev = None
        return u0, V

    def open_loop_suboptimality(self, tree_path: str | os.PathLike, cycles: Mapping[str, np.ndarray],
                                rows: np.ndarray, X: np.ndarray, V: np.ndarray) -> Optional[dict]:
        """J(K_leaf, x~_k) - V*(x~_k) of the recorded leaves' sequences (mean, p99, max; relative mean).

        Leaves beyond the tree's (an explicit controller's constant-reference tree,
        :class:`runtime.controllers.ExplicitController`) are not in ``samples``.

        :raises ArtifactError: if the tree cannot be read.
        :raises SolverError: if ``X`` does not fit the problem.
        """
        tree = TreeArtifact.load(tree_path)
        leaf = np.asarray(cycles["leaf"], dtype=float)[rows].astype(np.int64)
        J = np.full(len(rows), np.nan)
        for lf in np.unique(leaf[leaf >= 0]):
            sel = np.flatnonzero(leaf == lf)
            if lf >= tree.n_leaves or not tree.leaf_feasible[lf]:
                continue
            Jl, _ = evaluate_sequence(self.problem, tree.leaf_sequence[lf].astype(np.int64), X[sel])
            J[sel] = Jl
        ok = np.isfinite(J) & np.isfinite(V)
        if not np.any(ok):
            return None
        d = J[ok] - V[ok]
        rel = d / np.maximum(V[ok], 1e-12)
        return {"mean": float(np.mean(d)), "p99": float(np.percentile(d, 99)), "max": float(np.max(d)),
                "relative_mean": float(np.mean(rel)), "samples": int(ok.sum())}
