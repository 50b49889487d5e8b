"""Algorithm 1 of the paper (steps 1-7): the decisions taken for one box.

The builder (:mod:`partition_tools.builder`) owns the partition, the point
cache and the parallel execution; this module holds the settings and the pure,
deterministic per-box logic so that the decision for a box depends only on the
box, its point set V_0 and the exact solutions there:

* step 3: V_0 by Procedure 1 (:mod:`partition_tools.points`);
* step 4/5: if P2 is infeasible at some point of V_0: at the size limit the box
  becomes an infeasible leaf (so does a box infeasible at *every* point of V_0
  once its sides are at most ``min_size_infeasible``, normalised: the paper
  would refine such boxes down to the minimum size), else it is split by
  **heuristic rule 1**. With ``boundary_leaves = "feasible_points"`` a box at the
  size limit with some feasible points becomes a *boundary leaf* instead when
  Procedure 2 on those points finds a common K_0 (:func:`decide_boundary`): the
  states of the box that the exact NMPC can control get a move checked there.
  Rule 1:
  infeasible centre -> bisection through the centre; only the centre feasible
  -> 2^n boxes through the centre (as successive binary splits); otherwise a
  hyperplane through a feasible point that best separates the feasible from
  the infeasible points (weighted Gini impurity, points on the plane counted
  on both sides);
* step 6: Procedure 2 (exact, :func:`partition_tools.solver.procedure2`); no
  common feasible K_0 -> **rule 3** bisection (or, at the size limit, a leaf
  marked ``LEAF_NO_COMMON``). Two exact short cuts avoid the search where its
  outcome is known: if every point of V_0 has the same optimum, that sequence
  is K_0 (:func:`common_optimum`); for a box that can still be split,
  :func:`screen_tolerance` first searches for *any* sequence feasible on V_0
  with J - V* <= eps(X_0) at every point; if there is none, K_0 would fail
  step 7 (or not exist) and the box is bisected as in step 7 without running
  Procedure 2. At the size limit the screen decides which sequence the leaf
  keeps (see :func:`partition_tools.workers.box_task`);
* step 7: Procedure 3 eps_0 against eps(X_0) = max(eps_a, eps_r min_{V_0} V*);
  eps_0 <= eps(X_0) -> leaf, else **Procedure 4** bisection (at the size limit:
  leaf marked ``LEAF_ABOVE_TOLERANCE``). With ``leaf_fit = "focus"`` the builder
  refits those leaves of the focus region after the build
  (:mod:`partition_tools.refit`: the feasible candidate with the least error at
  the points of V_0 inside the region).

Bisections go through the centre of the box on the build's integer grid
(:class:`~.points.Grid`: uniform, the paper, or piecewise linear through the
``grid_knots`` of ``[builder]``, so that splits fall on the knots first),
orthogonal to an axis chosen by the ``split_rule`` of ``[builder]``:

``longest``
    the longest side, normalised by the grid of X (by X itself on the uniform grid).
``error``
    the axis along which the point-wise error e_i = J(K_0, v_i) - V*(v_i)
    changes most between neighbouring points of V_0 (pairs of points that
    differ only in that coordinate; summed |e_a - e_b|), secondarily where
    the optimal sequences / feasibility change most.
``lookahead``
    the axis whose bisection gives the smallest predicted worst child error:
    for each half, the best of the candidate sequences (the point optima
    U*(v_i) and K_0) on the half's points of V_0, relative to the half's
    tolerance (a feasible candidate beats none).

Every rule only considers axes that can still be split (both halves at least
``min_size`` wide, in grid fractions per axis) and, with ``max_aspect``, skips an axis
whose side is already ``max_aspect`` times shorter than the longest splittable
side. A box whose depth is ``max_depth`` or that has no splittable axis is at
the size limit; error-driven splits stop earlier, at ``max_depth_tolerance``, so
the depth left over refines only the boundary of the feasible set.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence, Union

import numpy as np

from qempc.tomlconf import Table
from runtime.tree import LEAF_ABOVE_TOLERANCE, LEAF_BOUNDARY, LEAF_INFEASIBLE, LEAF_NO_COMMON, LEAF_OK

from .errors import PartitionConfigError
from .points import GRID_FULL, Grid, validate_scales
from .problem import Problem

SPLIT_RULES = ("error", "lookahead", "longest")
#: what a box at the size limit with some infeasible points of V_0 becomes: an infeasible
#: leaf (the paper), or a boundary leaf with K_0 from the feasible points (see decide_boundary)
BOUNDARY_LEAVES = ("infeasible", "feasible_points")
#: how a focus leaf above tolerance gets its sequence: Procedure 2 over all of V_0 (the paper),
#: or refitted on the points of V_0 in the focus region (:mod:`partition_tools.refit`)
LEAF_FITS = ("all", "focus")

#: Defaults of the [builder] table (the clutch config states every key but grid_knots).
BUILDER_DEFAULTS: dict[str, Any] = {
    "split_rule": "lookahead",
    "scales": [0.5],
    "min_size": 1.0 / 64.0,
    "max_depth": 17,
    "max_depth_tolerance": None,
    "max_aspect": 16.0,
    "min_size_infeasible": 0.25,
    "focus": None,
    "focus_width": None,
    "focus_max_depth_tolerance": None,
    "max_depth_boundary": None,
    "boundary_leaves": "infeasible",
    "leaf_fit": "all",
    "grid_knots": {},
    "coordinates": None,
}
TOLERANCE_DEFAULTS: dict[str, Any] = {"eps_a": 0.001, "eps_r": 0.02}


@dataclass(frozen=True)
class Settings:
    """Algorithm 1 settings from the ``[tolerance]`` and ``[builder]`` tables.

    >>> s = Settings.from_tables({"eps_a": 0.002}, {"max_depth": 8}, n_dim=4, source="demo.toml")
    >>> s.eps_a, s.eps_r, s.max_depth, s.max_depth_tolerance, s.scales  # the rest: defaults
    (0.002, 0.02, 8, 8, (0.5,))
    >>> Settings.from_tables({}, {"max_dept": 8}, n_dim=4, source="demo.toml")
    Traceback (most recent call last):
    ...
    partition_tools.errors.PartitionConfigError: demo.toml: [builder] unknown key(s): max_dept
    """

    eps_a: float = 0.001
    eps_r: float = 0.02
    split_rule: str = "lookahead"
    scales: tuple[float, ...] = (0.5,)
    min_size: tuple[float, ...] = ()  #: normalised minimum side per axis (filled by from_tables)
    max_depth: int = 17
    max_depth_tolerance: int = 17  #: depth beyond which only feasibility splits (rule 1) go on
    max_aspect: float = 16.0
    min_size_infeasible: float = 0.25  #: all of V_0 infeasible and every side <= this: infeasible leaf
    focus: str | None = None  #: a region of the problem (``Problem.regions``) with its own depth budget
    focus_width: tuple[float, ...] = ()  #: the region's size parameters (passed to its test)
    focus_max_depth_tolerance: int = 17  #: error-driven splits stop here inside the focus region
    max_depth_boundary: int = 17  #: feasibility splits (rule 1) stop here outside the focus region
    boundary_leaves: str = "infeasible"  #: one of :data:`BOUNDARY_LEAVES`
    leaf_fit: str = "all"  #: one of :data:`LEAF_FITS` (``focus``: :mod:`partition_tools.refit`)
    grid_knots: tuple[tuple[str, tuple[float, ...]], ...] = ()  #: (axis name, knots) pairs of a non-uniform :class:`~.points.Grid`
    coordinates: str | None = None  #: a map of ``Problem.coordinates`` (:mod:`partition_tools.space`)
    source: str = "<config>"  #: the file the tables came from (for messages)
    tolerance_table: dict[str, Any] = field(default_factory=dict)  #: raw [tolerance] table (hashed)
    builder_table: dict[str, Any] = field(default_factory=dict)  #: raw [builder] table (hashed)

    @classmethod
    def from_tables(cls, tolerance: Mapping[str, Any] | None, builder: Mapping[str, Any] | None,
                    n_dim: int, source: str = "<config>") -> "Settings":
        """Validate the raw tables.

        :raises PartitionConfigError: naming the file, table and key of a missing,
            unknown or invalid setting.
        """
        tol = dict(tolerance or {})
        bld = dict(builder or {})
        t = Table(tol, "tolerance", source, error=PartitionConfigError)
        eps_a = t.number("eps_a", TOLERANCE_DEFAULTS["eps_a"], lo=0.0)
        eps_r = t.number("eps_r", TOLERANCE_DEFAULTS["eps_r"], lo=0.0)
        t.finish()
        if eps_a <= 0.0 and eps_r <= 0.0:
            raise t.err("eps_a", "eps_a or eps_r must be > 0")
        b = Table(bld, "builder", source, error=PartitionConfigError)
        md = b.integer("max_depth", BUILDER_DEFAULTS["max_depth"], lo=1, hi=64)
        mt = b.raw("max_depth_tolerance", None)
        mt = md if mt is None else b.integer("max_depth_tolerance", lo=1)
        settings = cls(
            eps_a=eps_a, eps_r=eps_r,
            split_rule=b.string("split_rule", BUILDER_DEFAULTS["split_rule"], choices=SPLIT_RULES),
            scales=_scales(b), min_size=_min_size(b, n_dim), max_depth=md,
            max_depth_tolerance=min(mt, md),  # a smaller max_depth (--set builder.max_depth=8) caps both
            max_aspect=b.number("max_aspect", BUILDER_DEFAULTS["max_aspect"], lo=1.0),
            min_size_infeasible=b.number("min_size_infeasible", BUILDER_DEFAULTS["min_size_infeasible"],
                                         lo=0.0, hi=1.0),
            boundary_leaves=b.string("boundary_leaves", BUILDER_DEFAULTS["boundary_leaves"],
                                     choices=BOUNDARY_LEAVES),
            leaf_fit=b.string("leaf_fit", BUILDER_DEFAULTS["leaf_fit"], choices=LEAF_FITS),
            grid_knots=_grid_knots(b),
            coordinates=b.string("coordinates") if b.raw("coordinates", None) is not None else None,
            **_focus(b, md, min(mt, md)),
            source=source, tolerance_table=tol, builder_table=bld)
        if settings.leaf_fit == "focus" and settings.focus is None:
            raise b.err("leaf_fit", "\"focus\" needs [builder] focus (the name of a region of the problem)")
        b.finish()
        return settings

    def min_cells(self) -> np.ndarray:
        """Minimum box side per axis in grid cells."""
        return np.ceil(np.asarray(self.min_size) * GRID_FULL).astype(np.int64)

    def grid(self, box_lo: Sequence[float], box_hi: Sequence[float], names: Sequence[str]) -> Grid:
        """The grid of the box X with ``grid_knots``.

        :raises PartitionConfigError: naming ``[builder] grid_knots`` if the knots do not fit X.
        """
        try:
            return Grid.from_knots(box_lo, box_hi, names, dict(self.grid_knots))
        except ValueError as exc:
            raise PartitionConfigError(f"{self.source}: [builder] grid_knots: {exc}") from exc

    def tables(self) -> dict[str, dict[str, Any]]:
        """The raw ``[tolerance]`` and ``[builder]`` tables (what the artifact stores)."""
        return {"tolerance": dict(self.tolerance_table), "builder": dict(self.builder_table)}


def _focus(b: Table, max_depth: int, max_depth_tolerance: int) -> dict[str, Any]:
    """The region-dependent depth budget: ``focus``, ``focus_width``,
    ``focus_max_depth_tolerance`` and ``max_depth_boundary`` (all optional; like
    ``max_depth_tolerance``, a smaller ``max_depth`` caps the depths)."""
    boundary = b.raw("max_depth_boundary", None)
    boundary = max_depth if boundary is None else min(b.integer("max_depth_boundary", lo=1), max_depth)
    focus = b.raw("focus", None)
    if focus is None:
        for key in ("focus_width", "focus_max_depth_tolerance"):
            if b.raw(key, None) is not None:
                raise b.err(key, "needs [builder] focus (the name of a region of the problem)")
        return {"max_depth_boundary": boundary}
    depth = b.integer("focus_max_depth_tolerance", max_depth_tolerance, lo=1)
    if depth < b.integer("max_depth_tolerance", max_depth, lo=1) and depth < max_depth:
        raise b.err("focus_max_depth_tolerance", f"must be >= max_depth_tolerance, got {depth}")
    return {"focus": b.string("focus"), "focus_width": tuple(b.vector("focus_width")),
            "focus_max_depth_tolerance": max(min(depth, max_depth), max_depth_tolerance),
            "max_depth_boundary": boundary}


def _grid_knots(b: Table) -> tuple[tuple[str, tuple[float, ...]], ...]:
    """``[builder] grid_knots``: axis name -> knots of the grid from box_lo to box_hi
    (checked against the box by :meth:`Settings.grid`)."""
    table = b.table_value("grid_knots")
    sub = Table(table, "builder.grid_knots", b.source, error=PartitionConfigError)
    return tuple((str(name), tuple(sub.vector(name))) for name in table)


def _scales(b: Table) -> tuple[float, ...]:
    """``[builder] scales``: inner-box scales of Procedure 1, in (0, 1), decreasing."""
    values = b.vector("scales", None, BUILDER_DEFAULTS["scales"])
    try:
        return tuple(validate_scales(values))
    except ValueError as exc:
        raise b.err("scales", str(exc)) from exc


def _min_size(b: Table, n_dim: int) -> tuple[float, ...]:
    """``[builder] min_size``: one normalised size for every axis, or one per axis."""
    ms = b.raw("min_size", BUILDER_DEFAULTS["min_size"])
    if isinstance(ms, (list, tuple)):
        if len(ms) != n_dim:
            raise b.err("min_size", f"need {n_dim} entries (one per axis) or one number, got {len(ms)}")
        ms = tuple(b.vector("min_size", n_dim))
    else:
        ms = (b.number("min_size", BUILDER_DEFAULTS["min_size"], lo=0.0, lo_open=True),) * n_dim
    if any(v <= 0.0 or v > 0.5 for v in ms) or any(v * GRID_FULL < 16 for v in ms):
        raise b.err("min_size", f"normalised sizes must lie in [{16 / GRID_FULL:.3g}, 0.5], got {list(ms)}")
    return ms


# --------------------------------------------------------------------------- decisions
@dataclass(frozen=True)
class Leaf:
    """Box becomes a leaf."""

    status: int
    sequence: np.ndarray  #: (N,) int8 (zeros: no move)
    eps: float  #: eps_0 (NaN when no K_0)
    tolerance: float  #: eps(X_0) (NaN when V* is not finite on V_0)


@dataclass(frozen=True)
class SplitNode:
    """Binary split at grid coordinate ``value`` of axis ``dim``; a child None is a new open box."""

    dim: int
    value: int
    left: "Union[SplitNode, None]" = None
    right: "Union[SplitNode, None]" = None


Decision = Union[Leaf, SplitNode]


@dataclass
class BoxState:
    """What the decision for one box needs (grid box, V_0, exact solutions)."""

    ilo: np.ndarray
    ihi: np.ndarray
    depth: int
    G: np.ndarray  #: (Q, n) grid points of V_0 (row 0 = centre)
    V: np.ndarray  #: (Q,) V*
    U: np.ndarray  #: (Q, N) int8 U*
    feasible: np.ndarray  #: (Q,) bool
    K: np.ndarray | None = None  #: Procedure 2 K_0
    p2_feasible: bool | None = None
    J: np.ndarray | None = None  #: J(K_0, v_i)
    cand: np.ndarray | None = None  #: (S, N) candidate sequences (lookahead)
    cand_J: np.ndarray | None = None  #: (S, Q)
    cand_F: np.ndarray | None = None  #: (S, Q) bool
    no_move: int = 0  #: value marking "no move" in a sequence (not a level)
    focus: bool = False  #: the box meets the focus region (``[builder] focus``)


def tolerance(V: np.ndarray, s: Settings) -> float:
    """eps(X_0) = max(eps_a, eps_r * min_{V_0} V*)."""
    return max(s.eps_a, s.eps_r * float(np.min(V)))


def error_estimate(J: np.ndarray, V: np.ndarray) -> float:
    """Procedure 3, eq. (15): eps_0 = max_i (J(K_0, v_i) - V*(v_i))."""
    return float(np.max(np.asarray(J) - np.asarray(V)))


def common_optimum(U: np.ndarray, feasible: np.ndarray) -> np.ndarray | None:
    """The sequence if every point of V_0 has the same optimum, else None.

    Then K_0 = that sequence solves (13) exactly (every term J - V* is 0, the
    lower bound) and is what the exact Procedure 2 returns (U* is the
    lexicographically smallest optimum at each point).
    """
    if not np.all(feasible):
        return None
    if np.all(U == U[0]):
        return np.array(U[0], dtype=np.int8)
    return None


def _bisect_legal(st: BoxState, s: Settings) -> np.ndarray:
    """Axes along which the centre bisection keeps both halves >= min_size."""
    w = st.ihi - st.ilo
    half = w // 2
    mc = s.min_cells()
    return (half >= mc) & (w - half >= mc)


def at_size_limit(st: BoxState, s: Settings) -> bool:
    """Step 5's size test: maximum depth reached or no axis can be bisected."""
    return st.depth >= s.max_depth or not np.any(_bisect_legal(st, s))


def at_boundary_limit(st: BoxState, s: Settings) -> bool:
    """Step 5 for rule-1 (feasibility) splits: the size limit, or ``max_depth_boundary``
    outside the focus region."""
    return at_size_limit(st, s) or (not st.focus and st.depth >= s.max_depth_boundary)


def at_tolerance_limit(st: BoxState, s: Settings) -> bool:
    """Step 7's limit: error-driven splits (Procedure 4, rule 3) stop at ``max_depth_tolerance``,
    so the remaining depth budget goes to feasibility splits (rule 1) at the boundary of X_f."""
    limit = s.focus_max_depth_tolerance if st.focus else s.max_depth_tolerance
    return st.depth >= limit or at_size_limit(st, s)


def _allowed_axes(st: BoxState, s: Settings) -> np.ndarray:
    legal = _bisect_legal(st, s)
    w = (st.ihi - st.ilo).astype(np.float64)
    longest = w[legal].max()
    return legal & (w * s.max_aspect >= longest)


def _longest(st: BoxState, allowed: np.ndarray) -> int:
    w = np.where(allowed, (st.ihi - st.ilo).astype(np.float64), -1.0)
    return int(np.argmax(w))  # ties: lowest axis


def axis_pairs(G: np.ndarray, d: int) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (a, b) of neighbouring points of V_0 that differ only in coordinate d."""
    others = [k for k in range(G.shape[1]) if k != d]
    order = np.lexsort(tuple(G[:, k] for k in [d] + others[::-1]))  # last key primary
    Gs = G[order]
    same = np.all(Gs[1:, others] == Gs[:-1, others], axis=1) if others else np.ones(len(Gs) - 1, bool)
    i = np.flatnonzero(same)
    return order[i], order[i + 1]


def _variation_scores(st: BoxState, use_error: bool) -> np.ndarray:
    """(n, 3) scores per axis: error variation, feasibility changes, sequence changes."""
    n = st.G.shape[1]
    out = np.zeros((n, 3))
    e = None
    if use_error and st.J is not None and st.p2_feasible:
        e = np.asarray(st.J) - np.asarray(st.V)
    elif use_error and st.cand_J is not None and st.cand_F is not None:
        ok = st.cand_F.all(axis=1)  # no K_0 (screened out): the best everywhere-feasible candidate
        if np.any(ok):
            gaps = np.where(ok, np.sum(st.cand_J - st.V[None, :], axis=1), np.inf)
            e = st.cand_J[int(np.argmin(gaps))] - st.V
    N = st.U.shape[1]
    for d in range(n):
        a, b = axis_pairs(st.G, d)
        if a.size == 0:
            continue
        if e is not None:
            out[d, 0] = float(np.sum(np.abs(e[a] - e[b])))
        out[d, 1] = float(np.count_nonzero(st.feasible[a] != st.feasible[b]))
        out[d, 2] = float(np.sum(st.U[a] != st.U[b])) / N
    return out


def _pick(scores: np.ndarray, allowed: np.ndarray, st: BoxState, maximize: bool = True) -> int:
    """Best allowed axis by lexicographic score columns; ties: longest side, then lowest axis."""
    w = (st.ihi - st.ilo).astype(np.float64)
    best, best_key = -1, None
    for d in np.flatnonzero(allowed):
        key = tuple((sc if maximize else -sc) for sc in scores[d]) + (w[d], -d)
        if best_key is None or key > best_key:
            best, best_key = int(d), key
    return best


def _lookahead_scores(st: BoxState, s: Settings, allowed: np.ndarray) -> np.ndarray | None:
    """(n, 2): predicted (worst, sum) child error / tolerance per axis (lower is better)."""
    if st.cand_J is None or st.cand_F is None or st.cand_J.shape[0] == 0:
        return None
    n = st.G.shape[1]
    out = np.full((n, 2), np.inf)
    V = st.V
    for d in np.flatnonzero(allowed):
        mid = st.ilo[d] + (st.ihi[d] - st.ilo[d]) // 2
        preds = []
        for mask in (st.G[:, d] <= mid, st.G[:, d] >= mid):
            Vh = V[mask]
            tol_h = tolerance(Vh, s)
            F = st.cand_F[:, mask].all(axis=1)
            if not np.any(F):
                preds.append(np.inf)
                continue
            err = np.max(st.cand_J[F][:, mask] - Vh[None, :], axis=1)
            preds.append(float(np.min(err)) / tol_h)
        out[d, 0] = max(preds)
        out[d, 1] = sum(min(p, 1e300) for p in preds)
    return out


def choose_bisection_axis(st: BoxState, s: Settings, reason: str) -> int:
    """Axis of a centre bisection; ``reason`` is "infeasible" (step 5), "no_common" (rule 3)
    or "error" (Procedure 4)."""
    allowed = _allowed_axes(st, s)
    if s.split_rule == "longest":
        return _longest(st, allowed)
    if s.split_rule == "lookahead" and reason != "infeasible":
        la = _lookahead_scores(st, s, allowed)
        if la is not None and np.isfinite(la[allowed, 0]).any():
            return _pick(la, allowed, st, maximize=False)
    sc = _variation_scores(st, use_error=(reason == "error"))
    if reason == "error":
        cols = sc[:, [0, 2, 1]]
    elif reason == "infeasible":
        cols = sc[:, [1, 2]]
    else:
        cols = sc[:, [2, 1]]
    if not np.any(cols[allowed] > 0):
        return _longest(st, allowed)
    return _pick(cols, allowed, st)


def _bisect(st: BoxState, s: Settings, reason: str) -> SplitNode:
    d = choose_bisection_axis(st, s, reason)
    return SplitNode(d, int(st.ilo[d] + (st.ihi[d] - st.ilo[d]) // 2))


def _centre_split(st: BoxState, s: Settings) -> SplitNode:
    """2^k boxes through the centre as successive binary splits (k <= depth budget)."""
    legal = _bisect_legal(st, s)
    w = (st.ihi - st.ilo).astype(np.float64)
    axes = sorted(np.flatnonzero(legal).tolist(), key=lambda d: (-w[d], d))
    axes = axes[:max(1, s.max_depth - st.depth)]
    c = st.ilo + (st.ihi - st.ilo) // 2

    def build(level: int) -> SplitNode | None:
        if level == len(axes):
            return None
        d = axes[level]
        return SplitNode(d, int(c[d]), build(level + 1), build(level + 1))

    return build(0)


def _gini(f: np.ndarray) -> float:
    if f.size == 0:
        return 0.0
    p = np.count_nonzero(f) / f.size
    return 2.0 * p * (1.0 - p)


def _rule1(st: BoxState, s: Settings) -> SplitNode:
    """Heuristic rule 1 (step 5) for a box with infeasible points, not at the size limit."""
    feas = st.feasible
    if not feas[0]:
        return _bisect(st, s, "infeasible")
    if np.count_nonzero(feas) == 1:
        return _centre_split(st, s)
    G = st.G
    mc = s.min_cells()
    parent = _gini(feas)
    best, best_key = None, None
    for d in range(G.shape[1]):
        lo, hi = int(st.ilo[d]), int(st.ihi[d])
        mid = lo + (hi - lo) // 2
        for c in np.unique(G[feas, d]).tolist():
            if c - lo < mc[d] or hi - c < mc[d]:
                continue
            left = feas[G[:, d] <= c]
            right = feas[G[:, d] >= c]
            imp = (left.size * _gini(left) + right.size * _gini(right)) / (left.size + right.size)
            key = (-imp, -abs(c - mid) / (hi - lo), -d)
            if best_key is None or key > best_key:
                best, best_key = SplitNode(d, int(c)), key
    if best is None or -best_key[0] >= parent:
        return _bisect(st, s, "infeasible")
    return best


def fallback_sequence(st: BoxState) -> np.ndarray:
    """Best-effort sequence of an infeasible leaf: U* at the centre, ``no_move`` if infeasible there."""
    if st.feasible[0]:
        return np.array(st.U[0], dtype=np.int8)
    return np.full(st.U.shape[1], st.no_move, dtype=np.int8)


#: :func:`decide_points`' answer for a boundary box: run Procedure 2 on its feasible points
BOUNDARY = "boundary"


def decide_points(st: BoxState, s: Settings) -> Decision | str | None:
    """Steps 4-5. None: every point is feasible, run Procedure 2 (step 6);
    :data:`BOUNDARY`: a box at the size limit with feasible and infeasible points
    (``boundary_leaves = "feasible_points"``), run Procedure 2 on the feasible ones
    and finish with :func:`decide_boundary`."""
    if np.all(st.feasible):
        return None
    all_infeasible = not np.any(st.feasible)
    small = np.all((st.ihi - st.ilo) <= s.min_size_infeasible * GRID_FULL)
    if at_boundary_limit(st, s) or (all_infeasible and small):
        if not all_infeasible and s.boundary_leaves == "feasible_points":
            return BOUNDARY
        return _infeasible_leaf(st, s)
    return _rule1(st, s)


def _infeasible_leaf(st: BoxState, s: Settings) -> Leaf:
    tol = tolerance(st.V[st.feasible], s) if np.any(st.feasible) else math.nan
    return Leaf(LEAF_INFEASIBLE, fallback_sequence(st), math.nan, tol)


def decide_boundary(st: BoxState, s: Settings) -> Leaf:
    """A boundary box at the size limit after Procedure 2 on the points of V_0 where P2 is
    feasible (``st.K``, ``st.p2_feasible``; ``st.J`` on those points): a boundary leaf
    keeping K_0, with eps_0 and eps(X_0) of those points, or an infeasible leaf if there
    is no common K_0."""
    if not st.p2_feasible:
        return _infeasible_leaf(st, s)
    V = st.V[st.feasible]
    return Leaf(LEAF_BOUNDARY, np.array(st.K, dtype=np.int8), error_estimate(st.J, V), tolerance(V, s))


def decide_screened_out(st: BoxState, s: Settings) -> Decision:
    """Step 7 when :func:`screen_tolerance` proved that no sequence meets the tolerance on
    V_0 (so Procedure 2's K_0 cannot either): Procedure 4 bisection, as after Procedure 2.
    Only used for boxes that are not at the size limit."""
    return _bisect(st, s, "error")


def decide_procedure2(st: BoxState, s: Settings) -> Decision:
    """Steps 6-7, after Procedure 2 (``st.K``, ``st.p2_feasible``, ``st.J`` set)."""
    tol = tolerance(st.V, s)
    limit = at_tolerance_limit(st, s)
    if not st.p2_feasible:
        if limit:
            return Leaf(LEAF_NO_COMMON, fallback_sequence(st), math.nan, tol)
        return _bisect(st, s, "no_common")
    eps0 = error_estimate(st.J, st.V)
    if eps0 <= tol:
        return Leaf(LEAF_OK, np.array(st.K, dtype=np.int8), eps0, tol)
    if limit:
        return Leaf(LEAF_ABOVE_TOLERANCE, np.array(st.K, dtype=np.int8), eps0, tol)
    return _bisect(st, s, "error")


def candidate_sequences(U: np.ndarray, feasible: np.ndarray, levels: Sequence[int],
                        extra: Sequence[np.ndarray | None] = ()) -> np.ndarray:
    """Distinct candidate sequences for the lookahead rule: U* of feasible points, plus
    the extra sequences (e.g. K_0) made of levels only; sorted (deterministic)."""
    rows = [np.asarray(U, dtype=np.int8)[np.asarray(feasible, dtype=bool)]]
    for e in extra:
        if e is not None and np.all(np.isin(np.asarray(e), np.asarray(levels))):
            rows.append(np.asarray(e, dtype=np.int8)[None, :])
    C = np.concatenate(rows, axis=0)
    if C.shape[0] == 0:
        return C
    return np.unique(C, axis=0)


# --------------------------------------------------------------------------- tolerance screening
def _screen_py(init, step, ls, lu, lt, out, ref, theta, X, levels, N, ns, ymin, ymax, delta,
               thr, pref, K):
    """Depth-first search for one sequence K with J(K, v_i) <= thr_i and G(K, v_i) <= 0 at
    every point (all points in lockstep). Partial costs (the solver's left fold of
    non-negative terms) are lower bounds of J, so a prefix is cut as soon as one point
    exceeds its threshold or violates a constraint. Points are checked in a
    move-to-front order; children in the order pref[k] first, then level order.
    Returns (found, steps); K receives level indices of the sequence found.
    """
    P = X.shape[0]
    L = levels.shape[0]
    S = np.empty((N + 1, P, ns))
    A = np.empty((N + 1, P))
    R = np.empty(P)
    perm = np.arange(P)
    steps = 0
    for i in range(P):
        R[i] = ref(X[i], theta)
        init(X[i], theta, S[0, i])
        A[0, i] = ls(S[0, i], X[i], theta)
        if not (A[0, i] <= thr[i]):
            return False, steps
    ch = np.full(N + 1, -1, dtype=np.int64)
    k = 0
    while k >= 0:
        ch[k] += 1
        if ch[k] >= L:
            k -= 1
            continue
        # child order: the preferred level first, then the others in level order
        c_ix = ch[k]
        p = pref[k]
        if c_ix == 0:
            j = p
        else:
            j = c_ix - 1
            if j >= p:
                j += 1
        u = levels[j]
        last = k == N - 1
        ok = True
        for q in range(P):
            i = perm[q]
            s = S[k, i]
            so = S[k + 1, i]
            c = A[k, i] + lu(s, u, X[i], theta)
            step(s, u, theta, so)
            steps += 1
            y = out(so, theta)
            if not (y >= ymin and y <= ymax):
                ok = False
            elif last:
                if delta < np.inf and not (abs(y - R[i]) <= delta):
                    ok = False
                else:
                    c = c + lt(so, X[i], theta)
            else:
                c = c + ls(so, X[i], theta)
            if ok and not (c <= thr[i]):
                ok = False
            if not ok:
                for m in range(q, 0, -1):
                    perm[m] = perm[m - 1]
                perm[0] = i
                break
            A[k + 1, i] = c
        if not ok:
            continue
        K[k] = j
        if last:
            return True, steps
        k += 1
        ch[k] = -1
    return False, steps


@functools.cache
def compiled_screen():
    """Compile (or load from the on-disk cache) the tolerance screen, once per process."""
    import numba
    from numba import types as nt

    from .bnb import IVEC, KERNEL_TYPES, MAT, VEC

    sig = nt.Tuple((nt.boolean, nt.int64))(*KERNEL_TYPES, VEC, MAT, IVEC, nt.int64, nt.int64, nt.float64,
                                            nt.float64, nt.float64, VEC, IVEC, IVEC)
    return numba.njit(sig, cache=True)(_screen_py)


#: relative slack of the screening thresholds (keeps the screen on the safe side of rounding)
SCREEN_SLACK = 1e-9


def screen_tolerance(problem: Problem, X: np.ndarray, V: np.ndarray, tol: float,
                     prefer: np.ndarray | None = None) -> tuple[bool, np.ndarray | None, int]:
    """Is there one sequence K with J(K, v_i) - V*(v_i) <= tol and G(K, v_i) <= 0 at every point?

    Exact (up to a relative slack of 1e-9 towards "yes"). "No" proves that
    Procedure 2's K_0, whatever it is, fails step 7 (eps_0 > tol) or does not
    exist, so the box must be split either way; Algorithm 1 can then skip
    Procedure 2 for it. Returns (found, K level values or None, model steps).
    """
    X = np.ascontiguousarray(X, dtype=np.float64)
    V = np.asarray(V, dtype=np.float64)
    N = problem.horizon
    levels = np.ascontiguousarray(problem.levels, dtype=np.int64)
    thr = V + tol
    thr = np.ascontiguousarray(thr + SCREEN_SLACK * np.abs(thr) + 1e-300)
    pref = np.zeros(N, dtype=np.int64)
    if prefer is not None and np.all(np.isin(prefer, levels)):
        pref = np.searchsorted(levels, np.asarray(prefer, dtype=np.int64)).astype(np.int64)
    K = np.zeros(N, dtype=np.int64)
    found, steps = compiled_screen()(*problem.kernels, np.ascontiguousarray(problem.theta, dtype=np.float64),
                                      X, levels, N, problem.n_state, problem.y_min, problem.y_max,
                                      float(problem.delta), thr, pref, K)
    return bool(found), (levels[K].astype(np.int8) if found else None), int(steps)
