"""Procedures 2 and 3 of the paper (section 3): one constant sequence for a box.

Procedure 2 (eq. (13)) picks K_0 in U^B minimizing sum_i (J(K_0, v_i) - V*(v_i))
subject to G(K_0, v_i) <= 0 at every point v_i. It is solved exactly by a
branch and bound over U^B that simulates all P points in lockstep down one tree:

* a child is cut as soon as one point violates a constraint;
* lower bound of a node: ``sum_i max(A_i, V*_i)`` where A_i is the partial cost
  (left fold, as in :mod:`partition_tools.nip`) of point i; valid because
  J(K, v_i) >= A_i and, K being feasible at v_i, J(K, v_i) >= V*_i;
* incumbent: the best (all-points-feasible) of the candidate sequences (the
  point optima U*(v_i), the constant sequences, optional warm starts);
* points are evaluated in a move-to-front order (the point that last cut or
  pruned a child is tried first), so most pruned children cost one step;
* children are visited in the order of sum_i max(A_i + 2 (remaining stages)
  l_s,i(child), V*_i) (speed only).

The objective is ``F(K) = sum_i J(K, v_i)`` (left fold over i = 0..P-1); the
value of (13) is ``F - sum_i V*_i``. Exact float ties of F are broken towards
the lexicographically smallest sequence, as in the point solver, so the result
is deterministic and does not depend on the candidates.

Fast path: when the lexicographically largest of the point optima U*(v_i)
attains V*(v_i) exactly at every point (e.g. all points share one optimal
sequence) it is the exact answer (value 0; any other value-0 sequence is a
tie at every point and so lexicographically >= every U*(v_i)). This needs U
and V exactly as returned by :func:`~partition_tools.nip.solve_points`.
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numba
import numpy as np
from numba import types as nt
from numpy.typing import ArrayLike

from .bnb import (IMAT, IVEC, MAT, VEC, as_points, child, insert_ordered, jit_entry, kernel_addresses,
                  lex_less, next_child, rollout, unpack_kernels, visit)
from .errors import SolverError
from .nip import evaluate_sequence
from .problem import Problem

__all__ = ["Procedure2Result", "procedure2", "procedure3", "STATUS_OPTIMAL", "STATUS_INFEASIBLE",
           "STATUS_GAP_LIMIT"]

_INF = math.inf
#: Relative safety margin of the early-abort estimates (a sum of P non-negative
#: terms in another order differs from the fold by < P * 2^-53 relative).
_MARGIN = 1e-10

#: Child order heuristic (speed only), as ``nip.ORDER_LOOKAHEAD``: children are
#: visited by sum_i max(A_i + 2 (remaining stages) l_s,i, V*_i).
P2_ORDER_LOOKAHEAD = 2.0

STATUS_OPTIMAL = "optimal"
STATUS_INFEASIBLE = "infeasible"
STATUS_GAP_LIMIT = "gap_limit"
_STATUS = (STATUS_OPTIMAL, STATUS_INFEASIBLE, STATUS_GAP_LIMIT)


@numba.njit(cache=True, inline="always")
def _eval_child(step, ls, lu, lt, out, theta, X, Vs, sum_vs, perm, S_k, A_k, u, last,
                ymin, ymax, delta, R, CS_kj, CA_kj, best, remaining):
    """Child for input u at all points. Returns (bound, steps); bound inf: cut or pruned.

    Internal nodes: bound = fold_i max(A_i', Vs_i); leaves: F = fold_i J_i (index
    order). Points are stepped in ``perm`` order and the loop stops at the first
    infeasible point, or when the rounding-safe estimate (evaluated terms +
    Vs of the others) exceeds ``best``; that point is moved to the front of perm.
    """
    P = X.shape[0]
    est = sum_vs
    thr = best + _MARGIN * abs(best)
    for q in range(P):
        i = perm[q]
        c, _ = child(step, ls, lu, lt, out, theta, X[i], S_k[i], u, A_k[i], last,
                     ymin, ymax, delta, R[i], CS_kj[i], _INF)
        CA_kj[i] = c
        stop = c == _INF
        if not stop:
            est = est - Vs[i] + (c if last else max(c, Vs[i]))
            stop = est > thr
        if stop:
            for m in range(q, 0, -1):  # move to front
                perm[m] = perm[m - 1]
            perm[0] = i
            return _INF, q + 1, _INF
    b = 0.0
    key = 0.0
    for i in range(P):
        c = CA_kj[i]
        b = b + (c if last else max(c, Vs[i]))
        if P2_ORDER_LOOKAHEAD > 0.0 and not last:
            key = key + max(c + P2_ORDER_LOOKAHEAD * remaining * ls(CS_kj[i], X[i], theta), Vs[i])
    if P2_ORDER_LOOKAHEAD > 0.0 and not last:
        return b, P, key
    return b, P, b


def _p2_core_py(fa, theta, X, levels, N, ns, ymin, ymax, delta, Vs, cands, limit, K):
    """Returns (F, status, nodes); K (N,) receives the level indices of K_0.

    status 0: optimal; 1: infeasible; 2: a feasible candidate exists but every
    sequence has F > limit (K = best candidate, F its objective).
    """
    init, step, ls, lu, lt, out, ref = unpack_kernels(fa)
    P = X.shape[0]
    L = levels.shape[0]
    nodes = 0
    sum_vs = 0.0
    for i in range(P):
        sum_vs = sum_vs + Vs[i]
    R = np.empty(P)
    for i in range(P):
        R[i] = ref(X[i], theta)
    sa = np.empty(ns)
    sb = np.empty(ns)
    best = _INF
    have = False
    best_seq = np.zeros(N, dtype=np.int64)
    perm = np.arange(P)
    # ---- incumbent from the candidates (exact F; early abort only skips a candidate)
    cj = np.empty(P)
    for ci in range(cands.shape[0]):
        cand = cands[ci]
        est = sum_vs
        thr = best + _MARGIN * abs(best)
        ok = True
        for q in range(P):
            i = perm[q]
            c, f = rollout(init, step, ls, lu, lt, out, ref, theta, X[i], levels, cand, N,
                           ymin, ymax, delta, sa, sb, False)
            nodes += N
            cj[i] = c
            if f:
                est = est - Vs[i] + c
            if not f or est > thr:
                for m in range(q, 0, -1):
                    perm[m] = perm[m - 1]
                perm[0] = i
                ok = False
                break
        if not ok:
            continue
        f_sum = 0.0
        for i in range(P):  # exact F: the fold in index order
            f_sum = f_sum + cj[i]
        if f_sum < best or (f_sum == best and lex_less(cand, best_seq, N)):
            best = f_sum
            have = True
            for k in range(N):
                best_seq[k] = cand[k]
    # ---- optional limit: search only below `limit`
    inc_best = best
    inc_have = have
    inc_seq = best_seq.copy()
    limited = False
    if have and limit < best:
        best = limit
        have = False
        limited = True
    # ---- lockstep depth-first search
    S = np.empty((N + 1, P, ns))
    A = np.empty((N + 1, P))
    CS = np.empty((N, L, P, ns))
    CA = np.empty((N, L, P))
    cc = np.empty((N, L))
    key = np.empty((N, L))
    order = np.empty((N, L), dtype=np.int64)
    pos = np.empty(N, dtype=np.int64)
    seq = np.zeros(N, dtype=np.int64)
    for i in range(P):
        init(X[i], theta, S[0, i])
        A[0, i] = ls(S[0, i], X[i], theta)
    kk = 0
    while True:
        # expand the node at depth kk (states S[kk], partial costs A[kk])
        last = kk == N - 1
        for jj in range(L):
            b, n, kb = _eval_child(step, ls, lu, lt, out, theta, X, Vs, sum_vs, perm, S[kk],
                                   A[kk], levels[jj], last, ymin, ymax, delta, R, CS[kk, jj],
                                   CA[kk, jj], best, N - 1 - kk)
            nodes += n
            cc[kk, jj] = b
            key[kk, jj] = kb
            insert_ordered(key[kk], order[kk], jj)
        pos[kk] = 0
        k = kk
        descended = False
        while True:
            k, j = next_child(k, L, pos, order)
            if k < 0:
                break
            descend, best, have = visit(cc[k, j], k, j, N, best, have, seq, best_seq)
            if not descend:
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
    status = 0
    if not have:
        if limited and inc_have:
            best = inc_best
            for k in range(N):
                best_seq[k] = inc_seq[k]
            status = 2
        else:
            status = 1
    for k in range(N):
        K[k] = best_seq[k]
    return best, status, nodes


_SIG_P2 = nt.Tuple((nt.float64, nt.int64, nt.int64))(
    IMAT, VEC, MAT, IVEC, nt.int64, nt.int64, nt.float64, nt.float64, nt.float64, VEC, IMAT,
    nt.float64, IVEC)


@functools.cache
def compiled_procedure2():
    """Compile (or load from the on-disk cache) the Procedure 2 search, once per process."""
    return jit_entry(_p2_core_py, _SIG_P2)


class _P2Fields(NamedTuple):
    K: np.ndarray
    feasible: bool
    J: np.ndarray


class Procedure2Result(_P2Fields):
    """``(K, feasible, J)`` of Procedure 2, unpackable as a 3-tuple.

    K: (N,) int8 level values of K_0 (all ``problem.no_move`` when infeasible); feasible: bool;
    J: (P,) float64, J(K_0, v_i) (+inf when infeasible).
    Extra attributes: ``status`` (``"optimal"``, ``"infeasible"``, ``"gap_limit"``),
    ``gap`` (sum_i J_i - sum_i V_i, the value of (13); inf when infeasible),
    ``nodes`` (model steps spent).
    """

    status: str
    gap: float
    nodes: int

    def __new__(cls, K, feasible, J, status=STATUS_OPTIMAL, gap=math.inf, nodes=0):
        self = super().__new__(cls, K, feasible, J)
        self.status = status
        self.gap = gap
        self.nodes = nodes
        return self


def _candidate_rows(problem: Problem, U: ArrayLike | None, warm: ArrayLike | None, N: int) -> np.ndarray:
    rows = []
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
            rows.append(problem.level_index(W[valid]))
    rows.append(np.repeat(np.arange(problem.n_levels, dtype=np.int64)[:, None], N, axis=1))
    cands = np.concatenate(rows, axis=0)
    # distinct candidates, most frequent first, then first occurrence (deterministic)
    uniq, inverse, counts = np.unique(cands, axis=0, return_inverse=True, return_counts=True)
    first = np.full(uniq.shape[0], cands.shape[0])
    np.minimum.at(first, inverse.reshape(-1), np.arange(cands.shape[0]))
    rank = np.lexsort((first, -counts))
    return np.ascontiguousarray(uniq[rank], dtype=np.int64)


def _fast_path(problem: Problem, X: np.ndarray, V: np.ndarray,
               U: ArrayLike | None) -> tuple[np.ndarray, bool, np.ndarray] | None:
    """(K, True, J) when the lexicographically largest point optimum attains V* at every
    point (then it is the exact answer, see the module doc), else None."""
    if U is None:
        return None
    Ua = np.asarray(U)
    if Ua.shape != (X.shape[0], problem.horizon) or not np.isin(Ua, problem.levels).all():
        return None
    M = Ua[np.lexsort(Ua.T[::-1])[-1]].astype(np.int8)
    J, feas = evaluate_sequence(problem, M, X)
    if feas.all() and np.array_equal(J, V):
        return M, True, J
    return None


def procedure2(problem: Problem, X: ArrayLike, V: ArrayLike, U: ArrayLike | None = None,
               warm: ArrayLike | None = None, *, gap_limit: float | None = None,
               info: dict | None = None) -> Procedure2Result:
    """Procedure 2, eq. (13): the best single sequence K_0 for all points of a box.

    Parameters
    ----------
    X : (P, n) points v_i of the box (Procedure 1).
    V : (P,) V*(v_i) exactly as returned by :func:`~partition_tools.nip.solve_points`
        (a value above the true optimum would make the lower bound invalid;
        values are lowered by 1e-12 relative internally for rounding safety).
    U : optional (P, N) point optima (level values) from ``solve_points``;
        they are the incumbents and enable the fast path. Rows that are not all
        levels (``no_move``) are skipped. Strongly recommended.
    warm : optional (N,) or (S, N) further candidates (e.g. the parent box's K_0).
    gap_limit : optional float. If every sequence provably has a value of (13)
        above ``gap_limit`` while some candidate is feasible at all points, the
        search stops and returns that best candidate with ``status ==
        "gap_limit"`` (feasible True, its exact J). Since eps_0 >= value/P,
        passing ``gap_limit = P * eps_bar`` keeps Algorithm 1's decision exact
        (such a box fails Procedure 3 whichever sequence is used) and saves most
        of the search on boxes that will be split anyway.
    info : optional dict, filled with ``nodes``, ``gap`` and ``status``.

    Returns
    -------
    :class:`Procedure2Result` ``(K (N,) int8, feasible bool, J (P,) float64)``
    plus ``.status``, ``.gap``, ``.nodes``. Infeasible (no sequence feasible at
    every point, or some V_i = +inf): K all ``problem.no_move`` (0 for the
    clutch), J all +inf, status "infeasible".
    Otherwise J_i = J(K_0, v_i), bit-identical to ``evaluate_sequence``.

    :raises SolverError: if ``X``, ``V``, ``U`` or ``warm`` has a wrong shape, ``X`` is not
        finite, ``V`` is NaN or < 0, or ``gap_limit`` < 0.
    """
    X, V = _checked_inputs(problem, X, V, gap_limit)
    P, N = X.shape[0], problem.horizon
    if P == 0 or np.any(np.isinf(V)):
        return _infeasible(problem, P, info)
    sum_v = _left_fold_sum(V)
    fast = _fast_path(problem, X, V, U)
    if fast is not None:
        return _result(info, *fast, STATUS_OPTIMAL, 0.0, N * P)
    cands = _candidate_rows(problem, U, warm, N)
    Vs = np.ascontiguousarray(V - 1e-12 * V)  # rounding-safe lower bounds of J_i
    limit = math.inf if gap_limit is None else sum_v + float(gap_limit)
    K_idx = np.zeros(N, dtype=np.int64)
    best, status, nodes = compiled_procedure2()(kernel_addresses(problem), np.ascontiguousarray(problem.theta),
                                                X, problem.levels, N, problem.n_state, problem.y_min,
                                                problem.y_max, problem.delta, Vs, cands, limit, K_idx)
    if _STATUS[status] == STATUS_INFEASIBLE:
        return _infeasible(problem, P, info, nodes)
    K = problem.levels[K_idx].astype(np.int8)
    J, feas = evaluate_sequence(problem, K, X)
    if not feas.all():  # pragma: no cover - would be a solver bug
        raise AssertionError("procedure2: K_0 infeasible at some point")
    return _result(info, K, True, J, _STATUS[status], best - sum_v, nodes)


def _checked_inputs(problem: Problem, X: ArrayLike, V: ArrayLike,
                    gap_limit: float | None) -> tuple[np.ndarray, np.ndarray]:
    """The points and V* of :func:`procedure2` as arrays; ``SolverError`` on a wrong V or gap_limit."""
    X = as_points(problem, X)
    P = X.shape[0]
    V = np.asarray(V, dtype=np.float64).reshape(-1)
    if V.shape != (P,):
        raise SolverError(f"V must have shape ({P},), got {V.shape}")
    if np.any(np.isnan(V)) or np.any(V < 0):
        raise SolverError("V must be >= 0 (and not NaN): optimal costs from solve_points")
    if gap_limit is not None and not (gap_limit >= 0.0):
        raise SolverError(f"gap_limit must be >= 0 or None, got {gap_limit!r}")
    return X, V


def _left_fold_sum(V: np.ndarray) -> float:
    """The sum of V added left to right, the same fold as the compiled code."""
    sum_v = 0.0
    for v in V.tolist():
        sum_v = sum_v + v
    return sum_v


def _result(info: dict | None, K: np.ndarray, feasible: bool, J: np.ndarray, status: str, gap: float,
            nodes: int) -> Procedure2Result:
    """The :class:`Procedure2Result`, with ``info`` (if given) filled with nodes, gap and status."""
    if info is not None:
        info.update(nodes=int(nodes), gap=float(gap), status=status)
    return Procedure2Result(K, feasible, J, status, float(gap), int(nodes))


def _infeasible(problem: Problem, P: int, info: dict | None, nodes: int = 0) -> Procedure2Result:
    """The infeasible answer for P points: K all ``problem.no_move``, J all +inf."""
    return _result(info, np.full(problem.horizon, problem.no_move, dtype=np.int8), False, np.full(P, np.inf),
                   STATUS_INFEASIBLE, math.inf, nodes)


def procedure3(J: ArrayLike, V: ArrayLike) -> float:
    """Procedure 3, eq. (15): eps_0 = max_i (J_i - V_i); +inf if any J_i is +inf.

    :raises SolverError: if ``J`` and ``V`` are empty or differ in shape.
    """
    J = np.asarray(J, dtype=np.float64).reshape(-1)
    V = np.asarray(V, dtype=np.float64).reshape(-1)
    if J.shape != V.shape or J.size == 0:
        raise SolverError(f"J and V must be non-empty and of equal shape, got {J.shape} and {V.shape}")
    if np.any(np.isinf(J)):
        return math.inf
    return float(np.max(J - V))
