"""Leaf sequences fitted where the closed loop lives (``[builder] leaf_fit = "focus"``).

Procedure 2 (eq. (13)) gives a box the sequence K_0 with the smallest summed
error ``sum_i (J(K_0, v_i) - V*(v_i))`` over all points v_i of V_0. A box that
is still above tolerance at the depth limit straddles states that want
different moves, and the sum is then dominated by its worst points: typically
corners far from the operating tube, e.g. at v = -0.05 m/s where only FILL
brakes the piston, while the closed loop passes through the box near the
tube's centre, where that FILL is 3x suboptimal and starts a limit cycle.

With ``leaf_fit = "focus"`` every leaf above tolerance (:data:`LEAF_ABOVE_TOLERANCE`)
whose box meets the focus region (``[builder] focus``) gets, among the
candidates (K_0 and the point optima U*(v_i) of V_0), those feasible at *every*
point of V_0, the one with the smallest summed error over the points of V_0
inside the focus region; ties go to the smaller summed error over all points,
then to the lexicographically smaller sequence. Feasibility at V_0 is checked
exactly as for K_0, so the certificate the runtime relies on (``leaf_feasible``)
is unchanged. eps_0 (Procedure 3) is recomputed for the sequence kept, and the
leaf becomes :data:`LEAF_OK` if that meets its tolerance. Leaves within
tolerance, infeasible and boundary leaves are never touched. ``leaf_fit =
"all"`` (the default) is the paper's Procedure 2 alone.
"""
from __future__ import annotations

import concurrent.futures as cf
import logging
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from runtime.tree import LEAF_ABOVE_TOLERANCE, LEAF_OK, TreeArtifact

from .build_config import BuildConfig
from .problem import Problem
from .solver import evaluate_sequences
from .space import PartitionSpace
from .validate import leaf_point_sets, solve_many

__all__ = ["RefitStats", "refit_focus_leaves"]

log = logging.getLogger(__name__)

#: ``region(lo, hi, width) -> bool``, the problem's region test (``Problem.regions``)
RegionTest = Callable[[np.ndarray, np.ndarray, Sequence[float]], bool]
#: ``solved(Z (P, n)) -> (V (P,), U (P, N), feasible (P,))``: exact solutions of P2 at points of
#: V_0 (partition coordinates)
Solutions = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class RefitStats:
    """What :func:`refit_focus_leaves` did: leaves considered, changed, made OK, seconds."""

    leaves: int
    changed: int
    now_ok: int
    time_s: float

    def as_dict(self) -> dict[str, float]:
        """The stats as a plain dict (``time_s`` rounded to ms), for the tree's header."""
        return {"leaves": self.leaves, "changed": self.changed, "now_ok": self.now_ok,
                "time_s": round(self.time_s, 3)}


def _best_sequence(problem: Problem, X: np.ndarray, V: np.ndarray, U: np.ndarray, K0: np.ndarray,
                   inside: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sequence, its J at X) of the candidate rule above (an exact tie of both sums goes to the
    lexicographically smaller sequence, which need not be K0)."""
    cands = np.unique(np.concatenate([U, K0[None, :]]).astype(np.int8), axis=0)  # sorted rows
    Js, feasible = evaluate_sequences(problem, cands, X)
    best, best_J, best_key = K0, None, None
    for c, J, f in zip(cands, Js, feasible):
        if not f.all():
            continue
        err = J - V
        key = (float(np.sum(err[inside])), float(np.sum(err)))
        if best_key is None or key < best_key:
            best, best_J, best_key = c, J, key
    return best, best_J


def refit_focus_leaves(tree: TreeArtifact, config: BuildConfig, region: RegionTest, width: Sequence[float], *,
                       solved: Solutions | None = None, executor: cf.Executor | None = None,
                       workers: int | None = None) -> tuple[TreeArtifact, RefitStats]:
    """The tree with its focus leaves above tolerance refitted (module docstring), and stats.

    ``tree``: an uncompressed tree built from ``config``; ``region``/``width``: the focus
    region test and its size parameters. V_0 is regenerated on the build's grid (in the
    partition coordinates z); ``solved(Z) -> (V, U, feasible)`` gives the exact solutions
    there (the builder passes its point cache); default: solve again with the exact solver
    in parallel (:func:`~.validate.solve_many` with ``executor``/``workers``).

    :raises partition_tools.errors.PartitionConfigError: if the settings stored in the tree or the
        config's problem are invalid.
    """
    t0 = time.perf_counter()
    space = PartitionSpace.of_tree(tree)
    lo, hi = tree.leaf_boxes()
    idx = [i for i in np.flatnonzero(tree.leaf_status == LEAF_ABOVE_TOLERANCE).tolist()
           if region(*space.problem_box(lo[i], hi[i]), width)]
    seq = tree.leaf_sequence.copy()
    eps = tree.leaf_eps.copy()
    status = tree.leaf_status.copy()
    changed = now_ok = 0
    if idx:
        pts = leaf_point_sets(tree)
        allZ = np.concatenate([pts[i] for i in idx])
        if solved is None:
            V, U, F = solve_many(config, space.problem_points(allZ), executor=executor, workers=workers)
        else:
            V, U, F = solved(allZ)
        problem = config.make_problem()
        pos = 0
        for i in idx:
            X = space.problem_points(pts[i])
            v, u, f = V[pos:pos + len(X)], U[pos:pos + len(X)], F[pos:pos + len(X)]
            pos += len(X)
            inside = np.array([bool(region(x, x, width)) for x in X])
            if not (f.all() and inside.any()):
                continue
            K, J = _best_sequence(problem, X, v, u, seq[i], inside)
            if J is None or np.array_equal(K, seq[i]):
                continue
            seq[i] = K
            eps[i] = float(np.max(J - v))
            changed += 1
            if eps[i] <= tree.leaf_tolerance[i]:
                status[i] = LEAF_OK
                now_ok += 1
    stats = RefitStats(len(idx), changed, now_ok, time.perf_counter() - t0)
    log.info("leaf_fit focus: %d of %d focus leaves above tolerance refitted (%d now within "
             "tolerance) in %.1f s", changed, len(idx), now_ok, stats.time_s)
    arrays = tree.arrays()
    arrays.update(leaf_sequence=seq, leaf_u=seq[:, 0].copy(), leaf_eps=eps, leaf_status=status)
    header = dict(tree.header)
    header["stats"] = {**tree.stats, "refit": stats.as_dict(),
                       "regions_ok": int(np.count_nonzero(status == LEAF_OK))}
    return TreeArtifact(arrays, header), stats
