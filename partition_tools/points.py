"""Procedure 1 of the paper: the point set V_0 of a hyper-rectangle X_0.

V_0 = the centre v_0, the 2^n vertices and the 2n facet centres of X_0, and the
vertices and facet centres of N_0 nested inner boxes X_0^j scaled about the
centre (``scales``, e.g. ``[0.5]``; N_0 = len(scales)).

Every box of the partition lives on an integer grid of 2^GRID_BITS cells per
axis of X (normalised coordinates t = i / 2^GRID_BITS). Points are computed in
integer grid coordinates (inner-box offsets rounded to the nearest cell), and
mapped to physical coordinates by one fixed formula (:class:`Grid`), so a vertex shared by two
neighbouring boxes has bitwise identical grid and physical coordinates: the
grid row's bytes are the key of the point-solution cache.
"""
from __future__ import annotations

import itertools
from typing import Mapping, Sequence

import numpy as np

from .errors import SolverError

GRID_BITS = 40
GRID_FULL = 1 << GRID_BITS  #: grid coordinate of the upper face of X
MAX_SEGMENTS = 4096  #: most knot intervals of one axis of a :class:`Grid`


def validate_scales(scales: Sequence[float]) -> list[float]:
    """Inner-box scales as a list; each in (0, 1), strictly decreasing (nested boxes).

    :raises SolverError: for a scale outside (0, 1) or scales that do not decrease.

    >>> validate_scales((0.5, 0.25))
    [0.5, 0.25]
    >>> validate_scales([0.5, 0.6])
    Traceback (most recent call last):
    ...
    partition_tools.errors.SolverError: inner box scales [0.5, 0.6] must be strictly decreasing (nested boxes)
    """
    out = [float(s) for s in scales]
    for s in out:
        if not 0.0 < s < 1.0:
            raise SolverError(f"inner box scale {s} must lie in (0, 1)")
    if any(b >= a for a, b in zip(out, out[1:])):
        raise SolverError(f"inner box scales {out} must be strictly decreasing (nested boxes)")
    return out


def grid_points(ilo: np.ndarray, ihi: np.ndarray, scales: Sequence[float] = (0.5,)) -> np.ndarray:
    """V_0 of the grid box [ilo, ihi] as integer grid coordinates, shape (Q, n), int64.

    Order: centre, then for the box itself and each inner box (decreasing
    scale): 2^n vertices (bit d of the vertex number selects the upper face
    of axis d), then 2n facet centres (axis 0 lower, axis 0 upper, axis 1 ...).
    Duplicates (possible for boxes a few cells wide) are dropped, first kept.

    :raises SolverError: for an empty grid box.
    """
    ilo = np.asarray(ilo, dtype=np.int64)
    ihi = np.asarray(ihi, dtype=np.int64)
    n = ilo.shape[0]
    width = ihi - ilo
    if np.any(width <= 0):
        raise SolverError(f"empty grid box [{ilo.tolist()}, {ihi.tolist()}]")
    c = ilo + width // 2
    rows = [c[None, :]]
    bits = (np.arange(2 ** n)[:, None] >> np.arange(n)[None, :]) & 1  # (2^n, n)
    for s in [1.0] + [float(v) for v in scales]:
        if s == 1.0:
            lo, hi = ilo, ihi
        else:
            # offset of the inner box faces from the centre, snapped to the grid
            off = np.floor(s * (width.astype(np.float64) / 2.0) + 0.5).astype(np.int64)
            lo, hi = c - off, c + off
        rows.append(np.where(bits == 1, hi[None, :], lo[None, :]))
        facets = np.repeat(c[None, :], 2 * n, axis=0)
        ax = np.arange(n)
        facets[2 * ax, ax] = lo
        facets[2 * ax + 1, ax] = hi
        rows.append(facets)
    pts = np.concatenate(rows, axis=0)
    _, first = np.unique(pts, axis=0, return_index=True)
    return pts[np.sort(first)]


def _knots_problem(k: np.ndarray) -> str:
    """What is wrong with one axis's knots ("" if nothing)."""
    if k.ndim != 1 or not 2 <= k.size <= MAX_SEGMENTS + 1:
        return f"need 2 to {MAX_SEGMENTS + 1} knots with the faces, got {np.size(k)}"
    if not np.all(np.isfinite(k)) or np.any(np.diff(k) <= 0.0):
        return f"knots must be finite and strictly increasing, got {k.tolist()}"
    return ""


def _knots_resolution_problem(k: np.ndarray) -> str:
    """Why knots ``k`` (faces included, valid by :func:`_knots_problem`) cannot carry the grid:
    the number of intervals must be a power of two, so that bisections of the grid fall on
    the knots, and each interval must hold its 2^GRID_BITS / m cells apart in float64."""
    m = k.size - 1
    if m & (m - 1):
        return (f"{m - 1} knots give {m} intervals; use 2^j - 1 knots (1, 3, 7, 15, ...) so that "
                f"the bisections fall on them")
    cell = np.diff(k) * m / float(GRID_FULL)
    ulp = np.spacing(np.maximum(np.abs(k[:-1]), np.abs(k[1:])))
    narrow = np.flatnonzero(cell < 4.0 * ulp)
    if narrow.size:
        j = int(narrow[0])
        return (f"the interval [{float(k[j])!r}, {float(k[j + 1])!r}] is too narrow: its grid cells are below "
                f"4 ulp in float64")
    return ""


class Grid:
    """The integer grid of X: grid coordinate i in [0, 2^GRID_BITS] of axis d -> physical x_d.

    Axis d is piecewise linear through its knots ``k_0 = lo_d < k_1 < ... < k_m = hi_d``,
    knot j at t = j / m of the grid (t = i / 2^GRID_BITS); two knots (m = 1) give the
    uniform grid x = lo + (hi - lo) t. With m a power of two (:meth:`from_knots` requires
    it), bisections of the grid therefore split at knots first: knots closer together where the closed loop lives give narrower boxes there
    at the same depth (``[builder] grid_knots``). The formula is fixed and monotone in i,
    the faces are exactly lo and hi and the knots exactly k_j, so equal grid rows give
    bitwise equal floats.

    :raises ValueError: naming the axis whose knots are not 2 to ``MAX_SEGMENTS + 1``
        finite, strictly increasing values.

    >>> import numpy as np
    >>> grid = Grid.uniform([0.0, -1.0], [1.0, 1.0])
    >>> grid.to_physical(np.array([[0, GRID_FULL // 2], [GRID_FULL, GRID_FULL]])).tolist()
    [[0.0, 0.0], [1.0, 1.0]]
    >>> grid.to_grid(np.array([0.5, 0.0])).tolist() == [GRID_FULL // 2, GRID_FULL // 2]
    True
    >>> knotted = Grid.from_knots([0.0], [1.0], ["y"], {"y": [0.1]})  # half the cells below 0.1
    >>> knotted.axis_to_physical(np.array([GRID_FULL // 4, GRID_FULL // 2]), 0).tolist()
    [0.05, 0.1]
    """

    def __init__(self, knots: Sequence[Sequence[float]]) -> None:
        self.knots = tuple(np.array(k, dtype=np.float64) for k in knots)
        for d, k in enumerate(self.knots):
            problem = _knots_problem(k)
            if problem:
                raise ValueError(f"axis {d}: {problem}")

    @classmethod
    def uniform(cls, box_lo: Sequence[float], box_hi: Sequence[float]) -> "Grid":
        """The uniform grid of the box [box_lo, box_hi]."""
        return cls([[a, b] for a, b in zip(np.asarray(box_lo, float), np.asarray(box_hi, float))])

    @classmethod
    def from_knots(cls, box_lo: Sequence[float], box_hi: Sequence[float], names: Sequence[str],
                   knots: Mapping[str, Sequence[float]] | None) -> "Grid":
        """The grid of X with interior ``knots`` (axis name -> increasing values strictly between
        lo and hi) on some axes, uniform on the others.

        :raises ValueError: naming the axis when a name is unknown, its knots do not lie
            inside (lo, hi) in increasing order, are not 2^j - 1 or are too close in float64.

        >>> Grid.from_knots([0.0], [1.0], ["y"], {"y": [0.1, 0.2]})
        Traceback (most recent call last):
        ...
        ValueError: y: 2 knots give 3 intervals; use 2^j - 1 knots (1, 3, 7, 15, ...) so that the bisections fall on them
        """
        lo, hi = np.asarray(box_lo, float), np.asarray(box_hi, float)
        axes = [np.array([a, b]) for a, b in zip(lo, hi)]
        for name, values in (knots or {}).items():
            if name not in names:
                raise ValueError(f"unknown axis {name!r} (axes: {', '.join(names)})")
            d = list(names).index(name)
            inner = np.array(values, dtype=np.float64)
            if inner.ndim != 1 or not np.all((inner > lo[d]) & (inner < hi[d])):
                raise ValueError(f"{name}: knots must lie strictly between box_lo {float(lo[d])!r} and "
                                 f"box_hi {float(hi[d])!r}, got {inner.tolist()}")
            full = np.concatenate([[lo[d]], inner, [hi[d]]])
            problem = _knots_problem(full) or _knots_resolution_problem(full)
            if problem:
                raise ValueError(f"{name}: {problem}")
            axes[d] = full
        return cls(axes)

    @property
    def n_dim(self) -> int:
        """The number of axes."""
        return len(self.knots)

    def axis_to_physical(self, g: np.ndarray, d: int) -> np.ndarray:
        """Physical values of grid coordinates ``g`` (any shape) of axis ``d``."""
        g = np.asarray(g, dtype=np.int64)
        k = self.knots[d]
        m = k.size - 1
        seg = np.clip((g * m) // GRID_FULL, 0, m - 1)  # exact integers: g m < 2^53
        frac = (g * m - seg * GRID_FULL).astype(np.float64) / float(GRID_FULL)
        x = k[seg] + (k[seg + 1] - k[seg]) * frac
        x = np.where(g >= GRID_FULL, k[-1], x)
        return np.where(g <= 0, k[0], x)

    def to_physical(self, g: np.ndarray) -> np.ndarray:
        """Physical coordinates of grid coordinates (any shape ending in n)."""
        g = np.asarray(g, dtype=np.int64)
        return np.stack([self.axis_to_physical(g[..., d], d) for d in range(self.n_dim)], axis=-1)

    def dims_to_physical(self, g: np.ndarray, dims: np.ndarray) -> np.ndarray:
        """Physical values of 1-D grid coordinates ``g``, entry j on axis ``dims[j]``."""
        g = np.asarray(g, dtype=np.int64)
        dims = np.asarray(dims, dtype=np.int64)
        out = np.empty(g.shape, dtype=np.float64)
        for d in np.unique(dims).tolist():
            sel = dims == d
            out[sel] = self.axis_to_physical(g[sel], d)
        return out

    def to_grid(self, x: np.ndarray) -> np.ndarray:
        """Nearest grid coordinates of physical points (any shape ending in n; clipped to X)."""
        x = np.asarray(x, dtype=np.float64)
        out = np.empty(x.shape, dtype=np.int64)
        for d, k in enumerate(self.knots):
            m = k.size - 1
            xd = x[..., d]
            seg = np.clip(np.searchsorted(k, xd, side="right") - 1, 0, m - 1)
            t = (seg + (xd - k[seg]) / (k[seg + 1] - k[seg])) / m
            out[..., d] = np.clip(np.rint(t * GRID_FULL), 0, GRID_FULL).astype(np.int64)
        return out


def procedure1(lo: Sequence[float], hi: Sequence[float], scales: Sequence[float] = (0.5,), *,
               X_lo: Sequence[float] | None = None, X_hi: Sequence[float] | None = None) -> np.ndarray:
    """V_0 of the box [lo, hi] in physical coordinates, shape (Q, n).

    The box is snapped to the grid of X = [X_lo, X_hi] (default: the box itself),
    so boxes of one partition produce bitwise identical shared points.

    :raises SolverError: for an empty or malformed box, a box not inside X or
        invalid ``scales``.

    >>> V = procedure1([0.0, 0.0], [1.0, 1.0], scales=[0.5])
    >>> V.shape  # centre, then 4 vertices and 4 facet centres of the box and of the inner box
    (17, 2)
    >>> V[:3].tolist()
    [[0.5, 0.5], [0.0, 0.0], [1.0, 0.0]]
    """
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    X_lo = lo if X_lo is None else np.asarray(X_lo, dtype=np.float64)
    X_hi = hi if X_hi is None else np.asarray(X_hi, dtype=np.float64)
    if lo.shape != hi.shape or lo.ndim != 1 or np.any(lo >= hi):
        raise SolverError(f"box [{lo.tolist()}, {hi.tolist()}] is empty or malformed")
    if np.any(lo < X_lo) or np.any(hi > X_hi):
        raise SolverError("box is not inside X")
    grid = Grid.uniform(X_lo, X_hi)
    g = grid_points(grid.to_grid(lo), grid.to_grid(hi), validate_scales(scales))
    return grid.to_physical(g)


def point_keys(g: np.ndarray) -> list[bytes]:
    """Cache keys (bytes of the little-endian int64 grid rows)."""
    g = np.ascontiguousarray(g, dtype="<i8")
    return [row.tobytes() for row in g]


def box_points(lo: Sequence[float], hi: Sequence[float]) -> np.ndarray:
    """Centre, 2^n vertices and 2n facet centres of the box [lo, hi], shape (1 + 2^n + 2n, n).

    The Procedure-1 point set (no inner boxes) at the box's own coordinates, not snapped
    to a grid of X as :func:`procedure1` does; for tests and benchmarks.
    """
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    c = 0.5 * (lo + hi)
    pts = [c]
    pts += [np.where(np.array(v) == 1, hi, lo) for v in itertools.product((0, 1), repeat=lo.size)]
    for i in range(lo.size):
        for s in (lo[i], hi[i]):
            q = c.copy()
            q[i] = s
            pts.append(q)
    return np.array(pts)
