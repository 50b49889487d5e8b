"""The work the builder and the validation hand to executors, and the executors.

Tasks are module-level functions receiving a *problem reference*
``(problem_hash, {"plant": ..., "problem": ...})`` (the raw tables, cheap to
send), so each worker process builds, compiles and caches its own
:class:`~partition_tools.problem.Problem` once. Nothing a task returns depends
on which worker ran it (the solvers are exact and deterministic).

* :func:`solve_task`: exact V*, U*, feasibility at a chunk of points;
* :func:`box_task`: steps 6-7 of Algorithm 1 for a list of boxes
  (:class:`BoxItem` in, :class:`BoxResult` out);
* :func:`make_executor`: the given executor, an in-process one
  (``workers=1``) or a ``forkserver`` process pool.
"""
from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
from typing import NamedTuple

import numpy as np

from .algorithm import candidate_sequences, compiled_screen, screen_tolerance
from .nip import PointSolutions
from .problem import Problem, read_problem_tables
from .problems import problem_from_tables
from .solver import evaluate_sequence, evaluate_sequences, procedure2, solve_points, warmup

__all__ = ["ProblemRef", "BoxItem", "BoxResult", "solve_task", "box_task", "init_worker",
           "InlineExecutor", "make_executor"]

#: (problem hash, {"plant": ..., "problem": ...}): how a task names its problem.
ProblemRef = tuple[str, dict]

_WORKER_PROBLEMS: dict[str, Problem] = {}


def worker_problem(ref: ProblemRef) -> Problem:
    """The problem of ``ref``, built and compiled once per process."""
    key, tables = ref
    p = _WORKER_PROBLEMS.get(key)
    if p is None:
        p = problem_from_tables(read_problem_tables(tables))
        warmup()
        compiled_screen()
        _WORKER_PROBLEMS[key] = p
    return p


def init_worker(ref: ProblemRef) -> None:
    """``ProcessPoolExecutor`` initializer: build the problem before the first task."""
    worker_problem(ref)


def solve_task(ref: ProblemRef, X: np.ndarray, warm: np.ndarray | None) -> PointSolutions:
    """Worker: exact V*, U*, feasibility (and nodes) at the rows of X."""
    return solve_points(worker_problem(ref), X, warm)


class BoxItem(NamedTuple):
    """One box for :func:`box_task`: its V_0, the exact solutions there and what to decide."""

    X: np.ndarray  #: (Q, n) physical points of V_0
    V: np.ndarray  #: (Q,) V*
    U: np.ndarray  #: (Q, N) U*
    warm: np.ndarray | None  #: a sequence to try first (the parent's K_0), or None
    tol: float  #: eps(X_0)
    splittable: bool  #: not at the tolerance limit (may be bisected)
    want_candidates: bool  #: return the lookahead candidates if the box will be split
    boundary: bool = False  #: a boundary box: the points are those of V_0 where P2 is feasible


class BoxResult(NamedTuple):
    """What :func:`box_task` found for one box.

    ``how``: ``"procedure2"``, ``"screen"``, ``"screened_out"`` or ``"candidate"``
    (see :func:`box_task`); ``K``/``feasible``/``J``: the sequence kept (None
    when screened out); ``nodes``: model steps; ``cand``/``cand_J``/``cand_F``:
    lookahead candidates and their costs / feasibility on V_0 (or None).
    """

    how: str
    K: np.ndarray | None
    feasible: bool | None
    J: np.ndarray | None
    nodes: int
    cand: np.ndarray | None
    cand_J: np.ndarray | None
    cand_F: np.ndarray | None


def _decide_box(p: Problem, item: BoxItem) -> tuple[str, np.ndarray | None, bool | None, np.ndarray | None, int]:
    """Screen, then Procedure 2 as needed: (how, K, feasible, J, nodes) of one box."""
    X, V, U, tol = item.X, item.V, item.U, item.tol
    found, Ks, nodes = screen_tolerance(p, X, V, tol, prefer=U[0])
    warms = [w for w in (Ks, item.warm) if w is not None]
    warms = np.array(warms, dtype=np.int8) if warms else None
    if not found and item.splittable:
        return "screened_out", None, None, None, nodes
    info: dict = {}
    if found:
        r = procedure2(p, X, V, U, warm=warms, info=info)
        how = "procedure2"
    else:
        r = procedure2(p, X, V, U, warm=warms, gap_limit=0.0, info=info)
        how = "candidate" if info.get("status") == "gap_limit" else "procedure2"
    nodes += int(info.get("nodes", 0))
    K, feasible, J = r.K, bool(r.feasible), r.J
    if found and not item.splittable and not (feasible and float(np.max(J - V)) <= tol):
        Js, Fs = evaluate_sequence(p, Ks, X)
        if Fs.all() and float(np.max(Js - V)) <= tol:
            K, feasible, J, how = Ks, True, Js, "screen"
    return how, K, feasible, J, nodes


def box_task(ref: ProblemRef, items: list[BoxItem]) -> list[BoxResult]:
    """Worker: steps 6-7 work for a list of boxes whose points are all feasible.

    The tolerance screen (:func:`~partition_tools.algorithm.screen_tolerance`) runs first:

    * splittable box, no sequence within ``tol``: Procedure 2 is skipped
      (``how = "screened_out"``), the box will be bisected;
    * otherwise Procedure 2 (exact, warm-started with the screen's sequence);
      at the size limit, if its K_0 misses ``tol`` while the screen's sequence
      meets it, the screen's sequence is used (``how = "screen"``);
    * at the size limit with no sequence within ``tol``: Procedure 2 with a gap
      limit of 0 returns the best candidate sequence feasible on V_0 (not
      necessarily the optimum of (13); ``how = "candidate"``), the leaf is
      above tolerance anyway.
    """
    p = worker_problem(ref)
    out = []
    for item in items:
        how, K, feasible, J, nodes = _decide_box(p, item)
        cand = cand_J = cand_F = None
        if item.want_candidates and item.splittable and (
                how == "screened_out" or not feasible or float(np.max(J - item.V)) > item.tol):
            cand = candidate_sequences(item.U, np.ones(len(item.V), dtype=bool), p.levels.tolist(),
                                       [K if feasible else None])
            if cand.shape[0]:
                cand_J, cand_F = evaluate_sequences(p, cand, item.X)
        out.append(BoxResult(how, K, feasible, J, nodes, cand, cand_J, cand_F))
    return out


class InlineExecutor(cf.Executor):
    """Runs every task immediately in the calling process (``workers=1``)."""

    def submit(self, fn, /, *args, **kwargs):
        fut: cf.Future = cf.Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # noqa: BLE001 - handed to the caller through the future
            fut.set_exception(exc)
        return fut


def make_executor(ref: ProblemRef, executor: cf.Executor | None,
                  workers: int | None) -> tuple[cf.Executor, bool, int]:
    """(executor, owned, number of workers) for a build or a validation.

    A given ``executor`` is used as is (not owned: the caller shuts it down);
    otherwise ``workers`` processes (None: all cores; 1: in this process).
    """
    if executor is not None:
        return executor, False, max(1, workers or os.cpu_count() or 1)
    w = workers or os.cpu_count() or 1
    if w == 1:
        return InlineExecutor(), True, 1
    ctx = multiprocessing.get_context("forkserver")
    pool = cf.ProcessPoolExecutor(max_workers=w, mp_context=ctx, initializer=init_worker, initargs=(ref,))
    return pool, True, w
