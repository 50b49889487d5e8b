"""Compiled building blocks shared by the exact searches (point solver and Procedure 2).

:mod:`partition_tools.nip` (branch and bound at one point) and
:mod:`partition_tools.procedure2` (one sequence for all points of a box) are
both depth-first searches over U^B = (U^A)^N that fold the cost in the same
order (see the exactness notes of :mod:`partition_tools.nip`). What they
share lives here, so both import it and neither imports the other's
internals:

* :func:`kernel_addresses` / :func:`unpack_kernels`: a problem's model and
  cost kernels reach compiled code as function addresses (one compiled
  solver for every problem, cacheable on disk);
* :func:`child` (one model step and its partial cost, constraints cut) and
  :func:`rollout` (cost and feasibility of a whole sequence), the one place
  where the fold is written;
* the depth-first bookkeeping: :func:`insert_ordered` (child order),
  :func:`next_child` (the next child to visit, backtracking) and
  :func:`visit` (prune / descend / new incumbent, with the lexicographic
  tie rule), and :func:`lex_less`;
* :func:`jit_entry` (compile an entry point with an explicit signature) and
  :func:`as_points` (validate a point array).

The compiled helpers are ``inline="always"``: they are inlined into the
explicitly typed entry points of the two searches.
"""
from __future__ import annotations

import functools
import math
import warnings
from collections.abc import Callable
from typing import Any

import numba
import numpy as np
from numpy.typing import ArrayLike
from llvmlite import ir as _llir
from numba import types as nt
from numba.core import cgutils as _cgutils
from numba.core.errors import NumbaExperimentalFeatureWarning
from numba.experimental.function_type import _get_jit_address, _get_wrapper_address
from numba.extending import intrinsic as _intrinsic

from .errors import SolverError
from .problem import KERNEL_SIGNATURES, Problem

# first-class function types are "experimental" in numba; we rely on them knowingly
warnings.filterwarnings("ignore", category=NumbaExperimentalFeatureWarning)

__all__ = ["KERNEL_TYPES", "VEC", "MAT", "IVEC", "IMAT", "BVEC", "kernel_addresses", "unpack_kernels",
           "child", "rollout", "lex_less", "insert_ordered", "next_child", "visit", "jit_entry",
           "as_points"]

#: numba types of the kernels (first-class functions), in ``Kernels`` order.
KERNEL_TYPES = tuple(nt.FunctionType(sig) for sig in KERNEL_SIGNATURES)
#: array types of the entry-point signatures
VEC = nt.float64[::1]
MAT = nt.float64[:, ::1]
IVEC = nt.int64[::1]
IMAT = nt.int64[:, ::1]
BVEC = nt.boolean[::1]

_INF = math.inf


# ---------------------------------------------------------------------------
# kernels as function addresses
# ---------------------------------------------------------------------------
# Passing numba dispatchers as arguments costs ~40 us each per call (address
# lookup in Python) and defeats the on-disk cache. Instead the entry points take
# an int64 array ``fa`` (7, 2) of [cfunc-wrapper address, jit address] per
# kernel (computed once per process by :func:`kernel_addresses`) and rebuild
# the first-class function values in compiled code. This relies on numba's
# FunctionType data model {c_addr, py_addr, jit_addr} (numba >= 0.59).
def _caster(fnty):
    @_intrinsic
    def cast(typingctx, c_addr, jit_addr):
        def codegen(context, builder, signature, args):
            sfunc = _cgutils.create_struct_proxy(fnty)(context, builder)
            vp = context.get_value_type(nt.voidptr)
            sfunc.c_addr = builder.inttoptr(args[0], vp)
            sfunc.py_addr = _llir.Constant(vp, None)
            sfunc.jit_addr = builder.inttoptr(args[1], vp)
            return sfunc._getvalue()
        return fnty(nt.int64, nt.int64), codegen
    return cast


(_as_init, _as_step, _as_stage_state, _as_stage_input, _as_terminal, _as_output,
 _as_reference) = (_caster(ft) for ft in KERNEL_TYPES)


@functools.cache
def _addresses_of(kernels) -> np.ndarray:
    rows = []
    for disp, sig in zip(kernels, KERNEL_SIGNATURES):
        rows.append((_get_wrapper_address(disp, sig), _get_jit_address(disp, sig)))
    return np.array(rows, dtype=np.int64)


def kernel_addresses(problem: Problem) -> np.ndarray:
    """(7, 2) int64 addresses of the problem's compiled kernels (this process only)."""
    return _addresses_of(problem.kernels)


@numba.njit(cache=True, inline="always")
def unpack_kernels(fa):
    """The kernels (init, step, l_s, l_u, l_N, output, reference) of an address array."""
    return (_as_init(fa[0, 0], fa[0, 1]), _as_step(fa[1, 0], fa[1, 1]),
            _as_stage_state(fa[2, 0], fa[2, 1]), _as_stage_input(fa[3, 0], fa[3, 1]),
            _as_terminal(fa[4, 0], fa[4, 1]), _as_output(fa[5, 0], fa[5, 1]),
            _as_reference(fa[6, 0], fa[6, 1]))


# ---------------------------------------------------------------------------
# the cost fold
# ---------------------------------------------------------------------------
@numba.njit(cache=True, inline="always")
def child(step, ls, lu, lt, out, theta, xt, s, u, acc, last, ymin, ymax, delta, r, s_out, best):
    """Evaluate one child: s_out = f(s, u); returns (partial cost, stepped).

    The cost is inf if the child is cut (constraint, non-finite) or if already
    acc + l_u(s, u) > best (then the model is not stepped: stepped = 0).
    """
    c = acc + lu(s, u, xt, theta)
    if c > best:
        return _INF, 0
    step(s, u, theta, s_out)
    y = out(s_out, theta)
    if not (y >= ymin and y <= ymax):
        return _INF, 1
    if last:
        if delta < _INF and not (abs(y - r) <= delta):
            return _INF, 1
        c = c + lt(s_out, xt, theta)
    else:
        c = c + ls(s_out, xt, theta)
    if not (c < _INF):  # inf or nan
        return _INF, 1
    return c, 1


@numba.njit(cache=True, inline="always")
def rollout(init, step, ls, lu, lt, out, ref, theta, xt, levels, seq, N, ymin, ymax, delta,
            sa, sb, full):
    """Cost and feasibility of the level-index sequence ``seq`` at xt.

    ``full``: keep integrating and summing after a violation (returns the whole
    cost with feasible False); otherwise stop at the first violation and return
    (inf, False). The cost is the same left fold as in the tree.
    """
    init(xt, theta, sa)
    r = ref(xt, theta)
    c = ls(sa, xt, theta)
    feasible = True
    for k in range(N):
        u = levels[seq[k]]
        c = c + lu(sa, u, xt, theta)
        step(sa, u, theta, sb)
        y = out(sb, theta)
        if not (y >= ymin and y <= ymax):
            feasible = False
        if k == N - 1:
            if delta < _INF and not (abs(y - r) <= delta):
                feasible = False
            c = c + lt(sb, xt, theta)
        else:
            c = c + ls(sb, xt, theta)
        if not feasible and not full:
            return _INF, False
        for i in range(sa.shape[0]):
            sa[i] = sb[i]
    if not (c < _INF):
        return c, False
    return c, feasible


# ---------------------------------------------------------------------------
# depth-first search bookkeeping
# ---------------------------------------------------------------------------
@numba.njit(cache=True, inline="always")
def lex_less(a, b, n):
    """a[:n] < b[:n] lexicographically."""
    for i in range(n):
        if a[i] != b[i]:
            return a[i] < b[i]
    return False


@numba.njit(cache=True, inline="always")
def _lex_greater(a, b, n):
    """a[:n] > b[:n] lexicographically."""
    for i in range(n):
        if a[i] != b[i]:
            return a[i] > b[i]
    return False


@numba.njit(cache=True, inline="always")
def insert_ordered(key_k, order_k, j):
    """Insert child j into order_k[:j] (sorted by key_k); stable: ties keep level order."""
    m = j
    while m > 0 and key_k[order_k[m - 1]] > key_k[j]:
        order_k[m] = order_k[m - 1]
        m -= 1
    order_k[m] = j


@numba.njit(cache=True, inline="always")
def next_child(k, L, pos, order):
    """The next child (k, j) to visit: level k or, when its L children are used up, a
    shallower one (backtracking). Advances pos[k]; k < 0: the search is over."""
    while k >= 0 and pos[k] >= L:
        k -= 1
    if k < 0:
        return k, -1
    j = order[k, pos[k]]
    pos[k] += 1
    return k, j


@numba.njit(cache=True, inline="always")
def visit(c, k, j, N, best, have, seq, best_seq):
    """Visit child j (partial cost or bound c) at depth k of a depth-first search.

    Sets seq[k] = j unless c is cut or above ``best``. At a leaf (k = N - 1) the
    incumbent is replaced when (c, seq) is lexicographically smaller.
    Returns (descend, best, have): descend is True for an internal node to expand.
    """
    if c == _INF or c > best:
        return False, best, have
    seq[k] = j
    if c == best and have and _lex_greater(seq, best_seq, k + 1):
        return False, best, have  # equal bound but every leaf below is lexicographically larger
    if k == N - 1:
        if c < best or not have or lex_less(seq, best_seq, N):
            for i in range(N):
                best_seq[i] = seq[i]
            return False, c, True
        return False, best, have
    return True, best, have


# ---------------------------------------------------------------------------
# Python side
# ---------------------------------------------------------------------------
def jit_entry(py: Callable, sig: Any) -> Callable:
    """njit(sig, cache=True, nogil=True) without numba's 'experimental feature' warnings."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumbaExperimentalFeatureWarning)
        return numba.njit(sig, cache=True, nogil=True)(py)


def as_points(problem: Problem, X: ArrayLike) -> np.ndarray:
    """X as a C-contiguous (P, n) float64 array of finite points (one (n,) point accepted).

    :raises SolverError: if ``X`` is not (P, n) or (n,), or not finite.
    """
    X = np.ascontiguousarray(np.asarray(X, dtype=np.float64))
    if X.ndim == 1 and X.shape[0] == problem.n_params:
        X = X[None, :]
    if X.ndim != 2 or X.shape[1] != problem.n_params:
        raise SolverError(f"X must have shape (P, {problem.n_params}), got {X.shape}")
    if not np.all(np.isfinite(X)):
        raise SolverError("X contains non-finite values")
    return X
