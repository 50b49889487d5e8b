"""Procedure 1 of the paper: the point set V_0 of a hyper-rectangle X_0.

V_0 = the centre v_0, the 2^n vertices and the 2n facet centres of X_0, and the
vertices and facet centres of N_0 nested inner boxes X_0^j scaled about the
centre (``scales``, e.g. ``[0.5]``; N_0 = len(scales)).

Every box of the partition lives on an integer grid of 2^GRID_BITS cells per
axis of X (normalised coordinates t = i / 2^GRID_BITS). Points are computed in
integer grid coordinates (inner-box offsets rounded to the nearest cell), and
mapped to physical coordinates by one fixed formula, so a vertex shared by two
neighbouring boxes has bitwise identical grid and physical coordinates: the
grid row's bytes are the key of the point-solution cache.
"""
from __future__ import annotations

import itertools
from typing import Sequence

import numpy as np

from .errors import SolverError

GRID_BITS = 40
GRID_FULL = 1 << GRID_BITS  #: grid coordinate of the upper face of X


def validate_scales(scales: Sequence[float]) -> list[float]:
    """Inner-box scales as a list; each in (0, 1), strictly decreasing (nested boxes)."""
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


def grid_to_physical(g: np.ndarray, box_lo: np.ndarray, box_hi: np.ndarray) -> np.ndarray:
    """Physical coordinates of grid coordinates (any shape ending in n).

    x = lo + (hi - lo) * (i / 2^GRID_BITS), with the faces exactly lo and hi;
    monotone in i and deterministic, so equal grid rows give equal floats.
    """
    g = np.asarray(g, dtype=np.int64)
    lo = np.asarray(box_lo, dtype=np.float64)
    hi = np.asarray(box_hi, dtype=np.float64)
    t = g.astype(np.float64) / float(GRID_FULL)  # exact: i < 2^53
    x = lo + (hi - lo) * t
    x = np.where(g >= GRID_FULL, hi, x)
    return np.where(g <= 0, lo, x)


def physical_to_grid(x: np.ndarray, box_lo: np.ndarray, box_hi: np.ndarray) -> np.ndarray:
    """Nearest grid coordinates of physical points (clipped to X)."""
    lo = np.asarray(box_lo, dtype=np.float64)
    hi = np.asarray(box_hi, dtype=np.float64)
    t = (np.asarray(x, dtype=np.float64) - lo) / (hi - lo)
    return np.clip(np.rint(t * GRID_FULL), 0, GRID_FULL).astype(np.int64)


def procedure1(lo: Sequence[float], hi: Sequence[float], scales: Sequence[float] = (0.5,), *,
               X_lo: Sequence[float] | None = None, X_hi: Sequence[float] | None = None) -> np.ndarray:
    """V_0 of the box [lo, hi] in physical coordinates, shape (Q, n).

    The box is snapped to the grid of X = [X_lo, X_hi] (default: the box itself),
    so boxes of one partition produce bitwise identical shared points.
    """
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    X_lo = lo if X_lo is None else np.asarray(X_lo, dtype=np.float64)
    X_hi = hi if X_hi is None else np.asarray(X_hi, dtype=np.float64)
    if lo.shape != hi.shape or lo.ndim != 1 or np.any(lo >= hi):
        raise SolverError(f"box [{lo.tolist()}, {hi.tolist()}] is empty or malformed")
    if np.any(lo < X_lo) or np.any(hi > X_hi):
        raise SolverError("box is not inside X")
    g = grid_points(physical_to_grid(lo, X_lo, X_hi), physical_to_grid(hi, X_lo, X_hi),
                    validate_scales(scales))
    return grid_to_physical(g, X_lo, X_hi)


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
