"""Partition coordinates that follow an operating tube: one axis measured from a curve.

A tree may partition not the parameter vector x itself but z = T(x), where one axis k is
replaced by its offset from a piecewise linear function of a linear combination of the others::

    s   = sum_j w_j x_j              (w_k = 0; left fold over j = 0..n-1 in index order)
    z_k = x_k - g(s),   z_j = x_j for j != k

``g`` is given by its values ``values[i]`` at the uniform knots ``t0 + i dt`` (i = 0..K-1)
and is constant beyond the first and last knot. Every implementation (this module, its
vectorised form and the C export) evaluates it with the same IEEE double operations::

    t = (s - t0) / dt;  i = clamp(floor(t), 0, K - 2);  f = clamp(t - i, 0, 1)
    g = values[i] + f * (values[i + 1] - values[i])

so a point lands in the same leaf everywhere. For the clutch, z_2 = p_A - p_eq(r - e): the
chamber pressure above the pressure that holds the piston at rest, zero along the tube
where the closed loop spends its time near the reference, whatever the reference.

The map is a bijection (x_k = z_k + g(s), s does not involve x_k). The partition box Z is
the box ``[lo_k - max(values), hi_k - min(values)]`` around the image of X; rounding may put
T(x) an ulp or two outside it, which the lookup sends to the leaf at that face (it descends
by the splits only). :meth:`AxisOffset.check_box` makes sure s, t and g stay finite over X.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from .errors import ArtifactError

__all__ = ["AxisOffset", "KIND"]

#: ``kind`` of the header entry ``coordinates``
KIND = "axis_offset"
#: most knots accepted (a header stays small)
MAX_KNOTS = 65536
#: most changes of direction of g over its knots (:meth:`AxisOffset.check_shape`; the clutch's
#: holding pressure has one: it rises with the spring and falls past the friction maximum)
MAX_TURNS = 2
#: largest step of g between two knots, as a fraction of the width of X on its axis (the
#: clutch's map: 0.021)
MAX_STEP = 0.25


class AxisOffset:
    """z = T(x): axis ``axis`` minus g(w . x) (module docstring), with its name and unit.

    ``weights`` (n,), ``values`` (K,) with K >= 2, ``dt`` > 0; every number finite.

    :raises ValueError: naming the first bad field.
    """

    def __init__(self, *, axis: int, weights: Sequence[float], t0: float, dt: float,
                 values: Sequence[float], name: str, unit: str, description: str = "") -> None:
        w = np.array(weights, dtype=np.float64)
        v = np.array(values, dtype=np.float64)
        if w.ndim != 1 or w.size < 2:
            raise ValueError(f"weights must be a vector of >= 2 numbers, got shape {w.shape}")
        if not (isinstance(axis, int) and 0 <= axis < w.size):
            raise ValueError(f"axis must be an integer in [0, {w.size - 1}], got {axis!r}")
        if not np.all(np.isfinite(w)) or w[axis] != 0.0 or not np.any(w != 0.0):
            raise ValueError(f"weights must be finite, 0 at the axis {axis} and not all 0, got {w.tolist()}")
        if v.ndim != 1 or not 2 <= v.size <= MAX_KNOTS or not np.all(np.isfinite(v)):
            raise ValueError(f"values must be 2..{MAX_KNOTS} finite numbers, got shape {v.shape}")
        with np.errstate(over="ignore"):
            steps_finite = bool(np.all(np.isfinite(np.diff(v))))
        if not steps_finite:
            raise ValueError("values: the differences of neighbouring values overflow")
        if not (math.isfinite(t0) and math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"t0 must be finite and dt finite and > 0, got t0={t0!r}, dt={dt!r}")
        if not (isinstance(name, str) and name and isinstance(unit, str)):
            raise ValueError(f"name must be a non-empty string and unit a string, got {name!r}, {unit!r}")
        self.axis = axis
        self.weights = w
        self.t0, self.dt = float(t0), float(dt)
        self.values = v
        self.name, self.unit, self.description = name, unit, str(description)
        self._terms = [(j, float(w[j])) for j in range(w.size) if w[j] != 0.0]
        self._v = v.tolist()
        self._last = v.size - 2

    @property
    def n_dim(self) -> int:
        return int(self.weights.size)

    # ------------------------------------------------------------------ the function g
    def offset(self, s: float) -> float:
        """g(s) for one float (the formula of the module docstring)."""
        t = (s - self.t0) / self.dt
        i = min(max(math.floor(t), 0), self._last)
        f = min(max(t - i, 0.0), 1.0)
        v = self._v
        return v[i] + f * (v[i + 1] - v[i])

    def offsets(self, s: np.ndarray) -> np.ndarray:
        """g(s) for an array (bitwise equal to :meth:`offset` per element)."""
        t = (np.asarray(s, dtype=np.float64) - self.t0) / self.dt
        i = np.clip(np.floor(t), 0, self._last).astype(np.int64)
        f = np.clip(t - i, 0.0, 1.0)
        return self.values[i] + f * (self.values[i + 1] - self.values[i])

    def argument(self, x: Sequence[float]) -> float:
        """s = w . x of one point (left fold in index order)."""
        s = 0.0
        for j, wj in self._terms:
            s = s + wj * x[j]
        return s

    def arguments(self, X: np.ndarray) -> np.ndarray:
        """s = w . x of the rows of X (P, n), bitwise equal to :meth:`argument` per row."""
        s = np.zeros(X.shape[0])
        for j, wj in self._terms:
            s = s + wj * X[:, j]
        return s

    # ------------------------------------------------------------------ the map
    def check_box(self, lo: Sequence[float], hi: Sequence[float]) -> None:
        """Check that s, t = (s - t0) / dt and the partition box stay finite over [lo, hi].

        :raises ValueError: if they do not, or the box has another dimension.
        """
        if len(lo) != self.n_dim or len(hi) != self.n_dim:
            raise ValueError(f"a {self.n_dim}-D map for a {len(lo)}-D box")
        s_lo, s_hi = self._argument_range(np.asarray(lo, float), np.asarray(hi, float))
        t = [(s - self.t0) / self.dt for s in (s_lo, s_hi)]
        z_lo, z_hi = self.image_box(lo, hi)
        if not (all(map(math.isfinite, [s_lo, s_hi] + t)) and np.all(np.isfinite(z_lo))
                and np.all(np.isfinite(z_hi)) and np.all(z_lo < z_hi)):
            raise ValueError(f"over the box the argument s in [{s_lo!r}, {s_hi!r}], t in {t} or the "
                             f"partition box is not finite")

    def check_shape(self, lo: Sequence[float], hi: Sequence[float]) -> None:
        """Check that g is a curve a tube can follow in the box [lo, hi] (refuses a forged map that
        a recomputed checksum would let through; a signature, :mod:`runtime.signing`, proves origin):

        - inside the box: g(s) within ``[lo_k, hi_k]`` for s over the box (the tube's centre
          lies in X);
        - monotone in pieces: at most :data:`MAX_TURNS` changes of direction over the knots (a
          sawtooth moves z_k across the splits and picks another leaf's move);
        - bounded slope: no knot step larger than :data:`MAX_STEP` of the axis width.

        :raises ValueError: naming the first property that fails.
        """
        width = float(hi[self.axis]) - float(lo[self.axis])
        s_lo, s_hi = self._argument_range(np.asarray(lo, float), np.asarray(hi, float))
        knots = self.t0 + np.arange(self.values.size) * self.dt
        g = np.concatenate([self.values[(knots >= s_lo) & (knots <= s_hi)], [self.offset(s_lo), self.offset(s_hi)]])
        if g.min() < float(lo[self.axis]) or g.max() > float(hi[self.axis]):
            raise ValueError(f"g ranges over [{float(g.min()):.6g}, {float(g.max()):.6g}] on the box, outside "
                             f"the axis {self.axis} range [{float(lo[self.axis]):.6g}, {float(hi[self.axis]):.6g}]")
        steps = np.diff(self.values)
        signs = np.sign(steps[steps != 0.0])
        turns = int(np.count_nonzero(signs[1:] != signs[:-1]))
        if turns > MAX_TURNS:
            raise ValueError(f"g changes direction {turns} times over its knots (at most {MAX_TURNS}: "
                             "monotone in pieces)")
        biggest = float(np.abs(steps).max())
        if biggest > MAX_STEP * width:
            raise ValueError(f"g steps by {biggest:.6g} between two knots, more than {MAX_STEP} of the "
                             f"axis width {width:.6g}")

    def _argument_range(self, lo: np.ndarray, hi: np.ndarray) -> tuple[float, float]:
        """[min, max] of s = w . x over the box [lo, hi] (left folds, so it bounds the rounded s)."""
        s_lo = s_hi = 0.0
        for j, wj in self._terms:
            a, b = wj * float(lo[j]), wj * float(hi[j])
            s_lo, s_hi = s_lo + min(a, b), s_hi + max(a, b)
        return s_lo, s_hi

    def forward(self, x: Sequence[float]) -> list[float]:
        """z = T(x) of one point (a new list of floats)."""
        x = [float(v) for v in x]  # numpy float32 would compute in float32
        z = list(x)
        z[self.axis] = x[self.axis] - self.offset(self.argument(x))
        return z

    def forward_many(self, X: np.ndarray) -> np.ndarray:
        """z = T(x) of the rows of X (P, n) (a new array)."""
        X = np.asarray(X, dtype=np.float64)
        Z = X.copy()
        Z[:, self.axis] = X[:, self.axis] - self.offsets(self.arguments(X))
        return Z

    def inverse_many(self, Z: np.ndarray) -> np.ndarray:
        """x = T^-1(z) of the rows of Z (P, n): x_k = z_k + g(s), s from the other axes."""
        Z = np.asarray(Z, dtype=np.float64)
        X = Z.copy()
        X[:, self.axis] = Z[:, self.axis] + self.offsets(self.arguments(Z))
        return X

    def image_box(self, lo: Sequence[float], hi: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """The partition box Z (contains T(x) for every x in [lo, hi])."""
        zlo, zhi = np.array(lo, dtype=np.float64), np.array(hi, dtype=np.float64)
        zlo[self.axis] = zlo[self.axis] - float(self.values.max())
        zhi[self.axis] = zhi[self.axis] - float(self.values.min())
        return zlo, zhi

    def preimage_box(self, zlo: Sequence[float], zhi: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """A box that contains T^-1 of the box [zlo, zhi] (g's range over the box's s range)."""
        zlo, zhi = np.array(zlo, dtype=np.float64), np.array(zhi, dtype=np.float64)
        s_lo, s_hi = self._argument_range(zlo, zhi)
        g = [self.offset(s_lo), self.offset(s_hi)]
        i = np.arange(self.values.size)
        knots = self.t0 + i * self.dt
        g.extend(self.values[(knots > s_lo) & (knots < s_hi)].tolist())
        zlo[self.axis] += min(g)
        zhi[self.axis] += max(g)
        return zlo, zhi

    # ------------------------------------------------------------------ header
    def header(self) -> dict[str, Any]:
        """The tree header entry ``coordinates`` (plain JSON)."""
        return {"kind": KIND, "axis": self.axis, "name": self.name, "unit": self.unit,
                "description": self.description, "weights": self.weights.tolist(), "t0": self.t0,
                "dt": self.dt, "values": self.values.tolist()}

    @classmethod
    def from_header(cls, entry: Any, n_dim: int, source: str) -> "AxisOffset":
        """The map of a header entry, strictly.

        :raises ArtifactError: naming what is wrong with the entry.
        """
        if not isinstance(entry, Mapping):
            raise ArtifactError(f"{source}: header field 'coordinates' must be a JSON object")
        keys = {"kind", "axis", "name", "unit", "description", "weights", "t0", "dt", "values"}
        if set(entry) != keys:
            raise ArtifactError(f"{source}: header field 'coordinates' must have the keys "
                                f"{sorted(keys)}, got {sorted(entry)}")
        if entry["kind"] != KIND:
            raise ArtifactError(f"{source}: coordinates kind {entry['kind']!r} is not {KIND!r}")
        for key in ("t0", "dt"):
            if isinstance(entry[key], bool) or not isinstance(entry[key], (int, float)):
                raise ArtifactError(f"{source}: coordinates {key} must be a number")
        for key in ("weights", "values"):
            if not isinstance(entry[key], list) or not all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) for v in entry[key]):
                raise ArtifactError(f"{source}: coordinates {key} must be a list of numbers")
        if len(entry["weights"]) != n_dim:
            raise ArtifactError(f"{source}: coordinates has {len(entry['weights'])} weights for a "
                                f"{n_dim}-D tree")
        if not isinstance(entry["axis"], int) or isinstance(entry["axis"], bool):
            raise ArtifactError(f"{source}: coordinates axis must be an integer")
        try:
            return cls(axis=entry["axis"], weights=entry["weights"], t0=float(entry["t0"]),
                       dt=float(entry["dt"]), values=entry["values"], name=entry["name"],
                       unit=entry["unit"], description=entry["description"])
        except (ValueError, OverflowError) as exc:
            raise ArtifactError(f"{source}: coordinates: {exc}") from exc

    def __eq__(self, other: object) -> bool:
        return isinstance(other, AxisOffset) and self.header() == other.header()

    def __repr__(self) -> str:
        return (f"AxisOffset(axis={self.axis}, name={self.name!r}, knots={self.values.size}, "
                f"{self.description or 'offset'})")
