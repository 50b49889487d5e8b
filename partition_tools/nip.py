"""Exact global solver of the NIP P2 at a point (compiled, generic over problems).

One compiled depth-first branch and bound over U^B = (U^A)^N serves every
:class:`~partition_tools.problem.Problem`: the model and cost kernels (numba
functions with the fixed signatures of :mod:`partition_tools.problem`) reach
the compiled code as first-class function values (passed as addresses), so the
solver is compiled once (explicit signature, ``cache=True``, ``nogil=True``)
and shared by all instances. The building blocks it shares with Procedure 2
(the addresses, the cost fold, the depth-first bookkeeping) are in
:mod:`partition_tools.bnb`.

Exactness and determinism
-------------------------
* The cost of a sequence is the left fold ``l_s(s_0) + l_u(s_0,u_0) + l_s(s_1) +
  ... + l_N(s_N)`` computed in this order by every routine (rollout, tree,
  brute force). Every term is >= 0 and IEEE addition is monotone, so the
  partial fold at a node is an exact lower bound of the float cost of every
  leaf below it: pruning never loses the float optimum.
* The optimum is the minimum of (cost, sequence) in lexicographic order: among
  exactly equal float costs the lexicographically smallest sequence (in level
  order, i.e. ascending input values) wins. Pruning keeps ties that could still
  be lexicographically smaller, so the result does not depend on the warm start,
  the child order or the incumbent; only ``nodes`` does.
* A prefix whose output leaves [y_min, y_max] (k = 1..N), or violates (6) at
  k = N, or produces a non-finite cost is cut.

The search: the incumbent is the best feasible of (warm start, warm start
shifted by one step) when a warm start is given, else of the constant
sequences. The children of a node are all evaluated (one model step each,
skipped when already acc + l_u > incumbent) and visited in the order of
``partial cost + 2 (remaining stages) l_s(child)`` (ties: level order); a
child whose partial cost exceeds the incumbent is pruned.

``nodes`` counts model steps (node evaluations), incumbent rollouts included.
"""
from __future__ import annotations

import functools
import math
import os
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numba
import numpy as np
from numba import types as nt
from numpy.typing import ArrayLike

from .bnb import (BVEC, IMAT, IVEC, MAT, VEC, as_points, child, insert_ordered, jit_entry, lex_less,
                  kernel_addresses, next_child, rollout, unpack_kernels, visit)
from .errors import SolverError
from .problem import Problem

__all__ = ["PointSolutions", "solve_points", "evaluate_sequence", "enumerate_all",
           "evaluate_sequences", "ORDER_LOOKAHEAD"]

_INF = math.inf


# ---------------------------------------------------------------------------
# compiled search (the shared building blocks are in partition_tools.bnb)
# ---------------------------------------------------------------------------
#: Child order heuristic: partial cost + ORDER_LOOKAHEAD x (remaining stages) x l_s(child),
#: i.e. "the child's tracking error persists". Only the visiting order (speed) depends on it.
ORDER_LOOKAHEAD = 2.0


@numba.njit(cache=True, inline="always")
def _order_key(ls, theta, xt, c, s_child, remaining):
    if c == _INF or remaining == 0:
        return c
    return c + ORDER_LOOKAHEAD * remaining * ls(s_child, xt, theta)


@numba.njit(cache=True)
def _bnb_point(init, step, ls, lu, lt, out, ref, theta, xt, levels, N, ymin, ymax, delta,
               warm, S, CS, cc, key, order, pos, acc, seq, best_seq, cand, sb):
    """Branch and bound at one point. Returns (V*, feasible, nodes); best_seq holds U*.

    Work arrays (preallocated by the caller): S (N+1, ns), CS (N, L, ns),
    cc (N, L), key (N, L), order (N, L) int, pos (N,) int, acc (N+1,), seq/best_seq/cand (N,) int,
    sb (ns,). warm (N,) level indices or warm[0] < 0 for none.
    """
    L = levels.shape[0]
    nodes = 0
    best = _INF
    have = False
    r = ref(xt, theta)
    # ---- incumbent: warm start and shifted warm start, else the constant sequences
    # (measured: with a neighbour's warm start the constants cost more than they save)
    c0, n_cand = 0, L
    if warm[0] >= 0:
        c0, n_cand = L, L + 2
    for ci in range(c0, n_cand):
        if ci < L:
            for k in range(N):
                cand[k] = ci
        elif ci == L:
            for k in range(N):
                cand[k] = warm[k]
        else:
            for k in range(N - 1):
                cand[k] = warm[k + 1]
            cand[N - 1] = warm[N - 1]
        c, f = rollout(init, step, ls, lu, lt, out, ref, theta, xt, levels, cand, N,
                       ymin, ymax, delta, S[0], sb, False)
        nodes += N
        if f and (c < best or (c == best and lex_less(cand, best_seq, N))):
            best = c
            have = True
            for k in range(N):
                best_seq[k] = cand[k]
    # ---- depth-first search
    init(xt, theta, S[0])
    acc[0] = ls(S[0], xt, theta)
    k = 0
    # expand the root
    for j in range(L):
        cc[0, j], n = child(step, ls, lu, lt, out, theta, xt, S[0], levels[j], acc[0], N == 1,
                            ymin, ymax, delta, r, CS[0, j], best)
        nodes += n
        key[0, j] = _order_key(ls, theta, xt, cc[0, j], CS[0, j], N - 1)
        insert_ordered(key[0], order[0], j)
    pos[0] = 0
    while True:
        k, j = next_child(k, L, pos, order)
        if k < 0:
            break
        c = cc[k, j]
        descend, best, have = visit(c, k, j, N, best, have, seq, best_seq)
        if not descend:
            continue
        # descend
        kk = k + 1
        for i in range(S.shape[1]):
            S[kk, i] = CS[k, j, i]
        acc[kk] = c
        last = kk == N - 1
        for jj in range(L):
            cc[kk, jj], n = child(step, ls, lu, lt, out, theta, xt, S[kk], levels[jj], c, last,
                                  ymin, ymax, delta, r, CS[kk, jj], best)
            nodes += n
            key[kk, jj] = _order_key(ls, theta, xt, cc[kk, jj], CS[kk, jj], N - 1 - kk)
            insert_ordered(key[kk], order[kk], jj)
        pos[kk] = 0
        k = kk
    return best, have, nodes


def _solve_batch_py(fa, theta, X, levels, N, ns, ymin, ymax, delta, warm, V, U, feas, nodes):
    init, step, ls, lu, lt, out, ref = unpack_kernels(fa)
    P = X.shape[0]
    L = levels.shape[0]
    S = np.empty((N + 1, ns))
    CS = np.empty((N, L, ns))
    cc = np.empty((N, L))
    key = np.empty((N, L))
    order = np.empty((N, L), dtype=np.int64)
    pos = np.empty(N, dtype=np.int64)
    acc = np.empty(N + 1)
    seq = np.zeros(N, dtype=np.int64)
    best_seq = np.zeros(N, dtype=np.int64)
    cand = np.zeros(N, dtype=np.int64)
    sb = np.empty(ns)
    for p in range(P):
        v, f, n = _bnb_point(init, step, ls, lu, lt, out, ref, theta, X[p], levels, N, ymin, ymax,
                             delta, warm[p], S, CS, cc, key, order, pos, acc, seq, best_seq, cand, sb)
        V[p] = v
        feas[p] = f
        nodes[p] = n
        for k in range(N):
            U[p, k] = best_seq[k] if f else -1


def _enumerate_batch_py(fa, theta, X, levels, N, ns, ymin, ymax, delta, V, U, feas, nodes):
    """Brute force over all L^N sequences, DFS sharing prefixes (no pruning except
    infeasible prefixes, which cannot lead to feasible leaves). Same fold, same
    lexicographic tie-breaking (sequences visited in lexicographic order, strict <)."""
    init, step, ls, lu, lt, out, ref = unpack_kernels(fa)
    P = X.shape[0]
    L = levels.shape[0]
    S = np.empty((N + 1, ns))
    acc = np.empty(N + 1)
    seq = np.zeros(N, dtype=np.int64)
    best_seq = np.zeros(N, dtype=np.int64)
    for p in range(P):
        xt = X[p]
        r = ref(xt, theta)
        init(xt, theta, S[0])
        acc[0] = ls(S[0], xt, theta)
        best = _INF
        have = False
        n = 0
        k = 0
        seq[0] = -1
        while k >= 0:
            seq[k] += 1
            if seq[k] >= L:
                k -= 1
                continue
            c, _ = child(step, ls, lu, lt, out, theta, xt, S[k], levels[seq[k]], acc[k], k == N - 1,
                         ymin, ymax, delta, r, S[k + 1], _INF)
            n += 1
            if c == _INF:
                continue
            if k == N - 1:
                if c < best:
                    best = c
                    have = True
                    for i in range(N):
                        best_seq[i] = seq[i]
                continue
            acc[k + 1] = c
            k += 1
            seq[k] = -1
        V[p] = best
        feas[p] = have
        nodes[p] = n
        for i in range(N):
            U[p, i] = best_seq[i] if have else -1


def _evaluate_batch_py(fa, theta, X, levels, seqs, N, ns, ymin, ymax, delta, J, feas):
    """J[s, p], feas[s, p] of every sequence s (rows of seqs) at every point p (full cost)."""
    init, step, ls, lu, lt, out, ref = unpack_kernels(fa)
    sa = np.empty(ns)
    sb = np.empty(ns)
    for s in range(seqs.shape[0]):
        for p in range(X.shape[0]):
            c, f = rollout(init, step, ls, lu, lt, out, ref, theta, X[p], levels, seqs[s], N,
                           ymin, ymax, delta, sa, sb, True)
            J[s, p] = c
            feas[s, p] = f


_SIG_SOLVE = nt.void(IMAT, VEC, MAT, IVEC, nt.int64, nt.int64, nt.float64, nt.float64, nt.float64,
                     IMAT, VEC, IMAT, BVEC, IVEC)
_SIG_ENUM = nt.void(IMAT, VEC, MAT, IVEC, nt.int64, nt.int64, nt.float64, nt.float64, nt.float64,
                    VEC, IMAT, BVEC, IVEC)
_SIG_EVAL = nt.void(IMAT, VEC, MAT, IVEC, IMAT, nt.int64, nt.int64, nt.float64, nt.float64, nt.float64,
                    MAT, nt.boolean[:, ::1])


@functools.cache
def compiled_entry(name: str):
    """Compile (or load from the on-disk cache) the entry point ``"solve"``, ``"enumerate"``
    or ``"evaluate"``, once per process."""
    py, sig = {"solve": (_solve_batch_py, _SIG_SOLVE), "enumerate": (_enumerate_batch_py, _SIG_ENUM),
               "evaluate": (_evaluate_batch_py, _SIG_EVAL)}[name]
    return jit_entry(py, sig)


# ---------------------------------------------------------------------------
# public API
# ---------------------------------------------------------------------------
class PointSolutions(NamedTuple):
    """Solutions of P2 at P points.

    V: (P,) float64 optimal cost V*, +inf where infeasible.
    U: (P, N) int8 optimal input sequence (level *values*, e.g. 1/2/3); rows of
       ``problem.no_move`` (0 for the clutch) where infeasible.
    feasible: (P,) bool.
    nodes: (P,) int64 model steps spent (incumbent rollouts included).
    """

    V: np.ndarray
    U: np.ndarray
    feasible: np.ndarray
    nodes: np.ndarray


def _sequences(problem: Problem, K: ArrayLike, name: str) -> np.ndarray:
    K = np.asarray(K)
    N = problem.horizon
    if K.ndim == 1:
        K = K[None, :]
    if K.ndim != 2 or K.shape[1] != N:
        raise SolverError(f"{name} must have shape (N,) or (S, N) with N = {N}, got {K.shape}")
    return np.ascontiguousarray(problem.level_index(K))


def _to_values(problem: Problem, U_idx: np.ndarray, feasible: np.ndarray) -> np.ndarray:
    U = problem.levels[np.clip(U_idx, 0, None)].astype(np.int8)
    U[~feasible] = problem.no_move
    return U


def _resolve_threads(threads: int | None, P: int) -> int:
    if threads is None or threads == 0:
        threads = os.cpu_count() or 1
    if not isinstance(threads, (int, np.integer)) or threads < 0:
        raise SolverError(f"threads must be a non-negative integer or None, got {threads!r}")
    return max(1, min(int(threads), P))


def _run_points(problem: Problem, entry: str, X: np.ndarray, warm_idx: np.ndarray | None,
                threads: int | None) -> PointSolutions:
    """Run a per-point entry point on X, split over threads (interleaved for balance)."""
    P, N = X.shape[0], problem.horizon
    V = np.empty(P)
    U = np.full((P, N), -1, dtype=np.int64)
    feas = np.zeros(P, dtype=np.bool_)
    nodes = np.zeros(P, dtype=np.int64)
    if P:
        fn = compiled_entry(entry)
        head = (kernel_addresses(problem), np.ascontiguousarray(problem.theta, dtype=np.float64))
        tail = (problem.levels, N, problem.n_state, problem.y_min, problem.y_max, problem.delta)

        def run(idx):
            Xs = np.ascontiguousarray(X[idx])
            n = Xs.shape[0]
            Vs, Us = np.empty(n), np.empty((n, N), dtype=np.int64)
            fs, ns = np.empty(n, dtype=np.bool_), np.empty(n, dtype=np.int64)
            if warm_idx is None:
                fn(*head, Xs, *tail, Vs, Us, fs, ns)
            else:
                fn(*head, Xs, *tail, np.ascontiguousarray(warm_idx[idx]), Vs, Us, fs, ns)
            V[idx], U[idx], feas[idx], nodes[idx] = Vs, Us, fs, ns

        T = _resolve_threads(threads, P)
        if T == 1:
            run(slice(None))
        else:
            with ThreadPoolExecutor(max_workers=T) as pool:
                for f in [pool.submit(run, slice(t, None, T)) for t in range(T)]:
                    f.result()
    return PointSolutions(V, _to_values(problem, U, feas), feas, nodes)


def _warm_indices(problem: Problem, warm: ArrayLike | None, P: int) -> np.ndarray:
    N = problem.horizon
    warm_idx = np.full((P, N), -1, dtype=np.int64)
    if warm is not None:
        W = np.asarray(warm)
        if W.ndim == 1:
            W = np.broadcast_to(W, (P, W.shape[0]))
        if W.shape != (P, N):
            raise SolverError(f"warm must have shape ({P}, {N}) or ({N},), got {W.shape}")
        valid = np.isin(W, problem.levels).all(axis=1)
        if valid.any():
            warm_idx[valid] = problem.level_index(W[valid])
    return warm_idx


def solve_points(problem: Problem, X: ArrayLike, warm: ArrayLike | None = None, *,
                 threads: int | None = 1) -> PointSolutions:
    """Global optimum of P2 at each point (exact branch and bound).

    Parameters
    ----------
    X : (P, n) float array of parameter vectors x~ (a single (n,) point is accepted).
    warm : None, or (P, N) int array of warm-start sequences (level values, e.g. a
        neighbour's optimal sequence); rows that are not entirely levels (e.g.
        the ``no_move`` rows of infeasible points) mean "no warm start". A single (N,)
        row is broadcast to every point. The warm start only changes ``nodes``
        and the run time, never the result.
    threads : points are split over this many threads (the compiled code
        releases the GIL); ``None`` or 0: ``os.cpu_count()``. Default 1.

    Returns
    -------
    PointSolutions(V (P,), U (P, N) int8, feasible (P,) bool, nodes (P,) int64).
    Infeasible points: V = +inf, feasible False, U row all ``problem.no_move``.

    :raises SolverError: if ``X`` is not (P, n) or not finite, ``warm`` has the
        wrong shape or ``threads`` is not a non-negative integer or None.
    """
    X = as_points(problem, X)
    return _run_points(problem, "solve", X, _warm_indices(problem, warm, X.shape[0]), threads)


def enumerate_all(problem: Problem, X: ArrayLike, *, threads: int | None = 1) -> PointSolutions:
    """Brute-force reference: every one of the L^N sequences at every point.

    Same outputs and conventions as :func:`solve_points` (a DFS over the full
    tree that shares prefixes; only prefixes that already violate a constraint
    are not extended, which cannot hide a feasible sequence). ``nodes`` is the
    number of model steps (88573 for an all-feasible 3^10 tree).

    :raises SolverError: as :func:`solve_points`.
    """
    X = as_points(problem, X)
    return _run_points(problem, "enumerate", X, None, threads)


def evaluate_sequences(problem: Problem, K: ArrayLike, X: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Cost and feasibility of S sequences at P points.

    K: (S, N) or (N,) level values; X: (P, n). Returns (J (S, P) float64,
    feasible (S, P) bool). J is the full cost (28) of the sequence even where it
    is infeasible (check ``feasible``); it is computed with exactly the fold used
    by the solver, so ``J == V*`` bit for bit for the optimal sequence.

    :raises SolverError: if ``X`` is not (P, n) or not finite or ``K`` not (S, N) / (N,).
    """
    X = as_points(problem, X)
    seqs = _sequences(problem, K, "K")
    J = np.empty((seqs.shape[0], X.shape[0]))
    feas = np.empty((seqs.shape[0], X.shape[0]), dtype=np.bool_)
    if X.shape[0] and seqs.shape[0]:
        compiled_entry("evaluate")(kernel_addresses(problem), np.ascontiguousarray(problem.theta),
                              X, problem.levels, seqs,
                              problem.horizon, problem.n_state, problem.y_min, problem.y_max,
                              problem.delta, J, feas)
    return J, feas


def evaluate_sequence(problem: Problem, K: ArrayLike, X: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Cost J(K, x~) and feasibility G(K, x~) <= 0 of one sequence at P points.

    K: (N,) level values; X: (P, n). Returns (J (P,) float64, feasible (P,) bool).
    J is the full cost even where the sequence is infeasible (it is NOT +inf
    there; use ``feasible``). Bit-identical to the solver's V* for U*.

    :raises SolverError: if ``K`` is not (N,) or ``X`` is not (P, n) or not finite.
    """
    K = np.asarray(K)
    if K.ndim != 1:
        raise SolverError(f"K must have shape (N,) = ({problem.horizon},), got {K.shape}")
    J, feas = evaluate_sequences(problem, K, X)
    return J[0], feas[0]
