"""Procedures 2 and 3 of the paper (section 3): one constant sequence for a box.

Procedure 2 (eq. (13)) picks K_0 in U^B minimizing sum_i (J(K_0, v_i) - V*(v_i))
subject to G(K_0, v_i) <= 0 at every point v_i. It is solved exactly by a
branch and bound over U^B that simulates all P points in lockstep down one tree:

* a child is cut as soon as one point violates a constraint;
* lower bound of a node: ``sum_i max(A_i, V*_i)`` where A_i is the partial cost
  (left fold, as in :mod:`partition_tools.nip`) of point i; valid because
  J(K, v_i) >= A_i and, K being feasible at v_i, J(K, v_i) >= V*_i;
* incumbent: the best (all-points-feasible) of the given candidate sequences
  (the point optima U*(v_i), the constant sequences, a warm start).

The objective is ``F(K) = sum_i J(K, v_i)`` (left fold over i = 0..P-1; the
reported gap is F - sum_i V*_i); exact float ties are broken towards the
lexicographically smallest sequence, as in the point solver, so the result is
deterministic and independent of the candidates.
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numba
import numpy as np
from numba import types as nt

from .errors import SolverError
from .nip import _FN, _IM, _IV, _M, _V, _child, _lex_greater, _lex_less, _points, _rollout
from .problem import Problem

__all__ = ["Procedure2Result", "procedure2", "procedure3"]

_INF = math.inf
#: Relative safety margin of the early-abort estimate (sum of P non-negative terms
#: in another order differs from the fold by < P * 2^-53 relative).
_MARGIN = 1e-10


@numba.njit(cache=True, inline="always")
def _eval_child(step, ls, lu, lt, out, theta, X, levels, Vs, suffix, S_k, A_k, u, last,
                ymin, ymax, delta, R, CS_kj, CA_kj, best):
    """All points' child for input u. Returns its bound (inf: cut or pruned), steps used.

    Internal nodes: bound = fold_i max(A_i', Vs_i); leaves: F = fold_i J_i.
    Stops early when a point is infeasible, or when the (rounding-safe)
    estimate fold_{<=i} + sum_{>i} Vs exceeds ``best``.
    """
    P = X.shape[0]
    b = 0.0
    thr = best + _MARGIN * abs(best)
    for i in range(P):
        c = _child(step, ls, lu, lt, out, theta, X[i], S_k[i], u, A_k[i], last,
                   ymin, ymax, delta, R[i], CS_kj[i])
        CA_kj[i] = c
        if c == _INF:
            return _INF, i + 1
        if last:
            b = b + c
        else:
            b = b + max(c, Vs[i])
        if b + suffix[i + 1] > thr:
            return _INF, i + 1
    return b, P


def _p2_core_py(init, step, ls, lu, lt, out, ref, theta, X, levels, N, ns, ymin, ymax, delta,
                Vs, cands, K):
    """Returns (F*, feasible, nodes); K (N,) receives the level indices of K_0."""
    P = X.shape[0]
    L = levels.shape[0]
    nodes = 0
    suffix = np.zeros(P + 1)  # suffix[i] = sum_{i' >= i} Vs (estimate only)
    for i in range(P - 1, -1, -1):
        suffix[i] = suffix[i + 1] + Vs[i]
    R = np.empty(P)
    for i in range(P):
        R[i] = ref(X[i], theta)
    sa = np.empty(ns)
    sb = np.empty(ns)
    best = _INF
    have = False
    best_seq = np.zeros(N, dtype=np.int64)
    # ---- incumbent from the candidates (exact F; early abort only skips a candidate)
    for ci in range(cands.shape[0]):
        cand = cands[ci]
        f_sum = 0.0
        ok = True
        thr = best + _MARGIN * abs(best)
        for i in range(P):
            c, f = _rollout(init, step, ls, lu, lt, out, ref, theta, X[i], levels, cand, N,
                            ymin, ymax, delta, sa, sb, False)
            nodes += N
            if not f:
                ok = False
                break
            f_sum = f_sum + c
            if f_sum + suffix[i + 1] > thr:
                ok = False
                break
        if ok and (f_sum < best or (f_sum == best and _lex_less(cand, best_seq, N))):
            best = f_sum
            have = True
            for k in range(N):
                best_seq[k] = cand[k]
    # ---- lockstep depth-first search
    S = np.empty((N + 1, P, ns))
    A = np.empty((N + 1, P))
    CS = np.empty((N, L, P, ns))
    CA = np.empty((N, L, P))
    cc = np.empty((N, L))
    order = np.empty((N, L), dtype=np.int64)
    pos = np.empty(N, dtype=np.int64)
    seq = np.zeros(N, dtype=np.int64)
    for i in range(P):
        init(X[i], theta, S[0, i])
        A[0, i] = ls(S[0, i], X[i], theta)
    kk = 0
    while True:
        # expand node at depth kk (state S[kk], partial costs A[kk])
        last = kk == N - 1
        for jj in range(L):
            b, n = _eval_child(step, ls, lu, lt, out, theta, X, levels, Vs, suffix, S[kk], A[kk],
                               levels[jj], last, ymin, ymax, delta, R, CS[kk, jj], CA[kk, jj], best)
            nodes += n
            cc[kk, jj] = b
            m = jj
            while m > 0 and cc[kk, order[kk, m - 1]] > b:
                order[kk, m] = order[kk, m - 1]
                m -= 1
            order[kk, m] = jj
        pos[kk] = 0
        k = kk
        descended = False
        while k >= 0:
            if pos[k] >= L:
                k -= 1
                continue
            j = order[k, pos[k]]
            pos[k] += 1
            c = cc[k, j]
            if c == _INF or c > best:
                pos[k] = L
                continue
            seq[k] = j
            if c == best and have and _lex_greater(seq, best_seq, k + 1):
                continue
            if k == N - 1:
                if c < best or not have or _lex_less(seq, best_seq, N):
                    best = c
                    have = True
                    for i in range(N):
                        best_seq[i] = seq[i]
                continue
            kk = k + 1
            for i in range(P):
                A[kk, i] = CA[k, j, i]
                for q in range(ns):
                    S[kk, i, q] = CS[k, j, i, q]
            descended = True
            break
        if not descended:
            break
    for k in range(N):
        K[k] = best_seq[k]
    return best, have, nodes


_SIG_P2 = nt.Tuple((nt.float64, nt.boolean, nt.int64))(
    *_FN, _V, _M, _IV, nt.int64, nt.int64, nt.float64, nt.float64, nt.float64, _V, _IM, _IV)


@functools.cache
def _compiled_p2():
    return numba.njit(_SIG_P2, cache=True)(_p2_core_py)


class Procedure2Result(NamedTuple):
    """K: (N,) int8 level values of K_0 (0 where infeasible); feasible: bool;
    J: (P,) float64 J(K_0, v_i) (+inf where infeasible)."""

    K: np.ndarray
    feasible: bool
    J: np.ndarray


def procedure2(problem: Problem, X, V, U=None, warm=None, info: dict | None = None) -> Procedure2Result:
    """Procedure 2, eq. (13): the best single sequence K_0 for all points of a box.

    Parameters
    ----------
    X : (P, n) points v_i of the box (Procedure 1).
    V : (P,) V*(v_i) as returned by :func:`~partition_tools.nip.solve_points`
        (must not exceed the true optimum; used in the lower bound).
    U : optional (P, N) point-optimal sequences (level values; rows that are not
        all levels, e.g. infeasible rows of 0, are skipped) -> incumbents.
        Pass ``solve_points(...).U``: it makes the search much faster.
    warm : optional (N,) or (S, N) further candidate sequences (e.g. the parent
        box's K_0).
    info : optional dict, filled with ``nodes`` (model steps) and ``gap``
        (F - sum V*, the optimal value of (13)).

    Returns
    -------
    Procedure2Result(K (N,) int8, feasible bool, J (P,) float64). Infeasible
    (no sequence is feasible at every point, or some V_i = +inf): K all 0,
    J all +inf. Otherwise J_i = J(K_0, v_i) bit-identical to ``evaluate_sequence``.
    """
    X = _points(problem, X)
    P, N = X.shape[0], problem.horizon
    V = np.asarray(V, dtype=np.float64).reshape(-1)
    if V.shape != (P,):
        raise SolverError(f"V must have shape ({P},), got {V.shape}")
    if np.any(np.isnan(V)):
        raise SolverError("V contains NaN")
    infeasible = Procedure2Result(np.zeros(N, dtype=np.int8), False, np.full(P, np.inf))
    if info is not None:
        info.update(nodes=0, gap=math.inf)
    if P == 0 or np.any(np.isinf(V)):
        return infeasible
    cand_rows = [np.repeat(np.arange(problem.n_levels, dtype=np.int64)[:, None], N, axis=1)]
    for extra, name in ((U, "U"), (warm, "warm")):
        if extra is None:
            continue
        W = np.asarray(extra)
        if W.ndim == 1:
            W = W[None, :]
        if W.ndim != 2 or W.shape[1] != N:
            raise SolverError(f"{name} must have shape (S, {N}), got {W.shape}")
        valid = np.isin(W, problem.levels).all(axis=1)
        if valid.any():
            cand_rows.insert(0, problem.level_index(W[valid]))
    cands = np.concatenate(cand_rows, axis=0)
    # distinct candidates, most frequent first (the box's dominant point optimum)
    uniq, inverse, counts = np.unique(cands, axis=0, return_inverse=True, return_counts=True)
    first = np.full(uniq.shape[0], cands.shape[0])
    np.minimum.at(first, inverse.reshape(-1), np.arange(cands.shape[0]))
    rank = np.lexsort((first, -counts))
    cands = np.ascontiguousarray(uniq[rank], dtype=np.int64)
    Vs = np.ascontiguousarray(V - 1e-12 * np.abs(V))  # rounding-safe lower bounds of J_i
    K_idx = np.zeros(N, dtype=np.int64)
    kern = problem.kernels
    best, have, nodes = _compiled_p2()(*kern, np.ascontiguousarray(problem.theta), X, problem.levels,
                                       N, problem.n_state, problem.y_min, problem.y_max,
                                       problem.delta, Vs, cands, K_idx)
    if info is not None:
        info["nodes"] = int(nodes)
    if not have:
        return infeasible
    from .nip import evaluate_sequence

    K = problem.levels[K_idx].astype(np.int8)
    J, feas = evaluate_sequence(problem, K, X)
    if not feas.all():  # pragma: no cover - would be a solver bug
        raise AssertionError("procedure2: K_0 infeasible at some point")
    if info is not None:
        info["gap"] = float(best - math.fsum(V))
    return Procedure2Result(K, True, J)


def procedure3(J, V) -> float:
    """Procedure 3, eq. (15): eps_0 = max_i (J_i - V_i); +inf if any J_i is +inf."""
    J = np.asarray(J, dtype=np.float64).reshape(-1)
    V = np.asarray(V, dtype=np.float64).reshape(-1)
    if J.shape != V.shape or J.size == 0:
        raise SolverError(f"J and V must be non-empty and of equal shape, got {J.shape} and {V.shape}")
    if np.any(np.isinf(J)):
        return math.inf
    return float(np.max(J - V))
