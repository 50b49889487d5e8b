"""Validation of a tree artifact against the exact solver.

:func:`validate_tree` samples X densely (seeded, uniform), solves P2 exactly at
every sample (in parallel, same executors as the builder), evaluates the tree's
constant sequence K_0 of the sample's leaf and reports how often the leaf is
flagged feasible and its first move is optimal, how often K_0 is feasible and
within the tolerance eps(x) = max(eps_a, eps_r V*(x)) of the optimum, error
quantiles and the worst points.

:func:`check_leaves` recomputes, for every leaf, the point set V_0 of
Procedure 1 and checks with the solver that the leaf's K_0 is feasible there
and meets the leaf's tolerance (what Algorithm 1 promises); not for compressed
trees, whose merged leaves were never checked as a whole.
"""
from __future__ import annotations

import concurrent.futures as cf
import math
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from runtime.tree import LEAF_BOUNDARY, LEAF_OK, TreeArtifact

from .algorithm import TOLERANCE_DEFAULTS
from .build_config import BuildConfig
from .errors import SolverError
from .points import grid_points
from .problem import Problem
from .solver import evaluate_sequence
from .space import PartitionSpace
from .workers import make_executor, solve_task


def solve_many(config: BuildConfig, X: np.ndarray, *, executor: cf.Executor | None = None,
               workers: int | None = None, chunk: int = 64) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(V, U, feasible) of the exact solver at the rows of X, in parallel."""
    ref = (config.problem_hash, config.problem_tables)
    ex, owned, w = make_executor(ref, executor, workers)
    try:
        P = X.shape[0]
        c = max(1, min(chunk, math.ceil(P / (4 * w))))
        futs = [ex.submit(solve_task, ref, X[i:i + c], None) for i in range(0, P, c)]
        res = [f.result() for f in futs]
    finally:
        if owned:
            ex.shutdown(wait=True, cancel_futures=True)
    if not res:
        return np.zeros(0), np.zeros((0, 0), np.int8), np.zeros(0, bool)
    return (np.concatenate([r[0] for r in res]), np.concatenate([r[1] for r in res]),
            np.concatenate([r[2] for r in res]))


def _tolerance_of(tree: TreeArtifact) -> tuple[float, float]:
    tol = {**TOLERANCE_DEFAULTS, **tree.settings.get("tolerance", {})}
    return float(tol["eps_a"]), float(tol["eps_r"])


def sequence_costs(problem: Problem, tree: TreeArtifact, X: np.ndarray,
                   leaves: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """J(K_0(leaf), x) and feasibility for every row (grouped by leaf)."""
    J = np.full(X.shape[0], np.inf)
    F = np.zeros(X.shape[0], dtype=bool)
    order = np.argsort(leaves, kind="stable")
    uniq, start = np.unique(leaves[order], return_index=True)
    bounds = list(start[1:]) + [len(order)]
    for leaf, a, b in zip(uniq, start, bounds):
        rows = order[a:b]
        seq = tree.leaf_sequence[leaf]
        if not np.all(np.isin(seq, tree.levels)):
            continue  # no move stored
        j, f = evaluate_sequence(problem, seq, X[rows])
        J[rows] = j
        F[rows] = f
    return J, F


@dataclass(frozen=True)
class ValidationPoints:
    """Seeded uniform samples of X and the exact solution of P2 at each (reusable across trees
    of the same problem and box, e.g. a tree and its compressed version)."""

    X: np.ndarray  #: (P, n) samples
    V: np.ndarray  #: (P,) optimal cost V*(x) (inf where infeasible)
    U: np.ndarray  #: (P, N) optimal sequence
    feasible: np.ndarray  #: (P,) P2 feasible at x
    seed: int


def validation_points(tree: TreeArtifact, config: BuildConfig, *, samples: int = 10000, seed: int = 0,
                      executor: cf.Executor | None = None,
                      workers: int | None = None) -> ValidationPoints:
    """``samples`` uniform points of the tree's box X (seeded) solved exactly."""
    rng = np.random.default_rng(seed)
    X = tree.box_lo + rng.random((int(samples), tree.n_dim)) * (tree.box_hi - tree.box_lo)
    V, U, feas = solve_many(config, X, executor=executor, workers=workers)
    return ValidationPoints(X, V, U, feas, int(seed))


def _quantiles(a: np.ndarray) -> dict[str, float]:
    """q50/q90/q99/q99.9, max and mean of ``a`` (empty dict for no values)."""
    if a.size == 0:
        return {}
    out = {f"q{q:g}": float(np.percentile(a, q)) for q in (50, 90, 99, 99.9)}
    out["max"] = float(np.max(a))
    out["mean"] = float(np.mean(a))
    return out


def _worst_points(tree: TreeArtifact, X, leaves, V, U, J, err, eps_x, feas, ok_k, both,
                  worst: int) -> list[dict[str, Any]]:
    """K_0 infeasible where P2 is feasible first, then the largest err / eps(x)."""
    score = np.where(feas & ~ok_k, np.inf, np.where(both, err / eps_x, -np.inf))
    worst_idx = [int(i) for i in np.argsort(-score, kind="stable")[:worst] if score[i] > -np.inf]
    names = tree.param_names
    return [{
        "x": {n: float(v) for n, v in zip(names, X[i])}, "leaf": int(leaves[i]),
        "leaf_status": int(tree.leaf_status[leaves[i]]), "V_star": float(V[i]),
        "J_tree": (float(J[i]) if np.isfinite(J[i]) else None), "K0_feasible": bool(ok_k[i]),
        "error": (float(err[i]) if np.isfinite(err[i]) else None), "eps_x": float(eps_x[i]),
        "U_star": U[i].tolist(), "K0": tree.leaf_sequence[leaves[i]].tolist(),
    } for i in worst_idx]


def validate_tree(tree: TreeArtifact, config: BuildConfig, *, samples: int = 10000, seed: int = 0,
                  executor: cf.Executor | None = None, workers: int | None = None,
                  worst: int = 10, points: ValidationPoints | None = None) -> dict[str, Any]:
    """Dense seeded random validation of ``tree`` against the exact solver of ``config``.

    ``points`` (from :func:`validation_points`) reuses solved samples; ``samples`` and
    ``seed`` are then ignored.

    Two kinds of statistics (fractions are of the points where P2 is feasible):

    * first move and feasible flag only -- what the runtime uses, unchanged by
      :func:`partition_tools.compress.compress_tree`: ``leaf_feasible_fraction``
      (the point's leaf is flagged feasible), ``first_move_equal_fraction`` (flagged
      feasible and ``leaf_u`` = u*_0), ``points_in_infeasible_leaves_but_feasible``,
      ``points_in_feasible_leaves_but_P2_infeasible``;
    * the leaf's whole sequence K_0: ``feasible_fraction`` (flagged feasible and K_0
      feasible at x), ``within_tolerance_fraction`` (and within eps(x)),
      ``within_leaf_tolerance_fraction``, the error quantiles and the worst points. In a
      compressed tree a merged leaf's K_0 is a representative's (see
      :mod:`partition_tools.compress`), so validate the uncompressed tree for these.
    """
    t0 = time.perf_counter()
    problem = config.make_problem()
    tree.check_matches(problem_hash=config.problem_hash, box=(problem.box_lo, problem.box_hi),
                       levels=problem.levels.tolist(), horizon=problem.horizon)
    eps_a, eps_r = _tolerance_of(tree)
    if points is None:
        points = validation_points(tree, config, samples=samples, seed=seed, executor=executor,
                                   workers=workers)
    checks = _check_points(problem, tree, points, eps_a, eps_r)
    report = _report(tree, points, checks, eps_a, eps_r, worst)
    report["time_s"] = round(time.perf_counter() - t0, 3)
    return report


@dataclass(frozen=True)
class _PointChecks:
    """Per validation point: its leaf, the cost J of the leaf's K_0 there and the masks of the report."""

    leaves: np.ndarray
    J: np.ndarray
    KF: np.ndarray           # K_0 feasible at x
    leaf_feas: np.ndarray    # the leaf is flagged feasible
    ok_k: np.ndarray         # the tree offers a sequence and it is feasible at x
    eps_x: np.ndarray        # the tolerance eps(x)
    both: np.ndarray         # P2 feasible and ok_k
    err: np.ndarray          # J - V* where both, else +inf
    within: np.ndarray       # within eps(x)
    within_leaf: np.ndarray  # within the leaf's tolerance


def _check_points(problem: Problem, tree: TreeArtifact, points: ValidationPoints, eps_a: float,
                  eps_r: float) -> _PointChecks:
    """The tree's leaf and K_0 at every validation point compared with the exact optimum."""
    X, V, feas = points.X, points.V, points.feasible
    leaves = tree.evaluate_many(X)
    J, KF = sequence_costs(problem, tree, X, leaves)
    leaf_feas = tree.leaf_feasible[leaves]
    ok_k = leaf_feas & KF  # the tree offers a sequence and it is feasible at x
    eps_x = np.maximum(eps_a, eps_r * np.where(feas, V, 0.0))
    both = feas & ok_k
    err = np.full(X.shape[0], np.inf)
    err[both] = J[both] - V[both]
    within = feas & ok_k & (err <= eps_x)
    within_leaf = feas & ok_k & (err <= tree.leaf_tolerance[leaves])
    return _PointChecks(leaves, J, KF, leaf_feas, ok_k, eps_x, both, err, within, within_leaf)


def _report(tree: TreeArtifact, points: ValidationPoints, c: _PointChecks, eps_a: float, eps_r: float,
            worst: int) -> dict[str, Any]:
    """The report of :func:`validate_tree` (without ``time_s``) from the checked points."""
    X, V, U, feas = points.X, points.V, points.U, points.feasible
    samples, seed = X.shape[0], points.seed
    leaves, leaf_feas, ok_k, both = c.leaves, c.leaf_feas, c.ok_k, c.both
    nf = int(np.count_nonzero(feas))
    e = c.err[both]
    rel = e / np.maximum(V[both], 1e-300)

    def frac(mask):
        return (float(np.count_nonzero(mask)) / nf) if nf else None

    worst_points = _worst_points(tree, X, leaves, V, U, c.J, c.err, c.eps_x, feas, ok_k, both, worst)
    # the first move the runtime applies, in a leaf flagged feasible, equals P2's
    first_move_same = feas & leaf_feas & (tree.leaf_u[leaves] == U[:, 0])
    compressed = tree.stats.get("compressed")
    return {
        "samples": int(samples),
        "seed": int(seed),
        "compressed": isinstance(compressed, dict),
        "compressed_from": compressed.get("from_checksum") if isinstance(compressed, dict) else None,
        "feasible_points": nf,
        "infeasible_points": int(samples) - nf,
        # first move / feasible flag
        "leaf_feasible_fraction": frac(feas & leaf_feas),
        "first_move_equal_fraction": frac(first_move_same),
        "points_in_infeasible_leaves_but_feasible": int(np.count_nonzero(feas & ~leaf_feas)),
        "points_in_feasible_leaves_but_P2_infeasible": int(np.count_nonzero(~feas & leaf_feas)),
        # the whole sequence K_0
        "feasible_fraction": frac(feas & ok_k),
        "within_tolerance_fraction": frac(c.within),
        "within_leaf_tolerance_fraction": frac(c.within_leaf),
        "points_in_feasible_leaves_K0_infeasible": int(np.count_nonzero(feas & leaf_feas & ~c.KF)),
        "error_quantiles": _quantiles(e),
        "relative_error_quantiles": _quantiles(rel),
        "tolerance": {"eps_a": eps_a, "eps_r": eps_r},
        "worst_points": worst_points,
    }


#: keys of :func:`validate_tree`'s report that depend only on ``leaf_u`` and ``leaf_feasible``
#: (identical for a tree and its compressed version on the same points)
FIRST_MOVE_KEYS = ("samples", "seed", "feasible_points", "infeasible_points", "leaf_feasible_fraction",
                   "first_move_equal_fraction", "points_in_infeasible_leaves_but_feasible",
                   "points_in_feasible_leaves_but_P2_infeasible")


def leaf_point_sets(tree: TreeArtifact) -> list[np.ndarray]:
    """V_0 of every leaf in the partition coordinates z, regenerated on the build's grid and
    ``scales`` (bitwise as in the build); P2 is solved at ``PartitionSpace.of_tree(tree)
    .problem_points`` of them."""
    space = PartitionSpace.of_tree(tree)
    grid, scales = space.grid, space.settings.scales
    lo, hi = tree.leaf_boxes()
    return [grid.to_physical(grid_points(a, b, scales)) for a, b in zip(grid.to_grid(lo), grid.to_grid(hi))]


def check_leaves(tree: TreeArtifact, config: BuildConfig, leaves: Iterable[int] | None = None, *,
                 executor: cf.Executor | None = None,
                 workers: int | None = None) -> dict[str, Any]:
    """Re-check leaves on their V_0 with the solver.

    Returns counts and the indices of failures: ``infeasible_K0`` (a feasible
    leaf whose K_0 violates a constraint at a point of V_0; for a boundary leaf,
    at a point where P2 is feasible), ``above_tolerance``
    (a LEAF_OK leaf with max (J - V*) > tolerance on V_0, or its recorded eps or
    tolerance not reproduced), and the number of leaves checked.
    """
    if isinstance(tree.stats.get("compressed"), dict):
        raise SolverError(f"{tree!r} is compressed: a merged leaf's sequence is a representative's, "
                          "not checked on the merged box; check the uncompressed tree")
    problem = config.make_problem()
    idx = range(tree.n_leaves) if leaves is None else leaves
    idx = [int(i) for i in idx if tree.leaf_feasible[int(i)]]
    if not idx:
        return {"checked": 0, "infeasible_K0": [], "above_tolerance": [], "eps_mismatch": []}
    space = PartitionSpace.of_tree(tree)
    zs = leaf_point_sets(tree)
    pts = {i: space.problem_points(zs[i]) for i in idx}  # only the leaves checked
    allX = np.concatenate([pts[i] for i in idx])
    V, _, F = solve_many(config, allX, executor=executor, workers=workers)
    eps_a, eps_r = _tolerance_of(tree)
    bad_feas, bad_tol, bad_eps = [], [], []
    pos = 0
    for i in idx:
        X = pts[i]
        v, f = V[pos:pos + len(X)], F[pos:pos + len(X)]
        pos += len(X)
        J, KF = evaluate_sequence(problem, tree.leaf_sequence[i], X)
        if tree.leaf_status[i] == LEAF_BOUNDARY:  # K_0 is promised where P2 is feasible
            J, KF, v, f = J[f], KF[f], v[f], f[f]
        if not (f.size and KF.all() and f.all()):
            bad_feas.append(i)
            continue
        eps0 = float(np.max(J - v))
        tol = max(eps_a, eps_r * float(np.min(v)))
        if tree.leaf_status[i] == LEAF_OK and not eps0 <= tol:
            bad_tol.append(i)
        if not (math.isclose(eps0, tree.leaf_eps[i], rel_tol=1e-9, abs_tol=1e-12)
                and math.isclose(tol, tree.leaf_tolerance[i], rel_tol=1e-12)):
            bad_eps.append(i)
    return {"checked": len(idx), "infeasible_K0": bad_feas, "above_tolerance": bad_tol,
            "eps_mismatch": bad_eps}
