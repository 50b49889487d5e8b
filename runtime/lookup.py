"""Geometry and lookup helpers of a tree artifact (:class:`runtime.tree.TreeArtifact`).

:func:`node_boxes` (the box of every node), :func:`node_depths`, :func:`leaf_edges`
(the bound checks of the plain lookup on the boundary of X) and :func:`mapped_lookup`:
the lookup of a tree with ``coordinates``, generated as Python source with the
constants as literals (as ``dataclasses`` generates ``__init__``) and compiled
with ``exec``. numpy and the standard library only.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from .coordinates import AxisOffset

__all__ = ["Node", "node_boxes", "node_depths", "leaf_edges", "mapped_lookup"]

#: (split_dim, split_value, left, right) of one node
Node = tuple[int, float, int, int]


def node_boxes(split_dim: np.ndarray, split_value: np.ndarray, left: np.ndarray, right: np.ndarray,
               box_lo: Sequence[float], box_hi: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Bounds (lo, hi) of every node's box, shape (m, n); children must follow their parent."""
    dim = [int(v) for v in np.asarray(split_dim).tolist()]
    val = np.asarray(split_value, dtype=np.float64).tolist()
    lft = [int(v) for v in np.asarray(left).tolist()]
    rgt = [int(v) for v in np.asarray(right).tolist()]
    lo = [list(map(float, box_lo))] + [None] * (len(dim) - 1)
    hi = [list(map(float, box_hi))] + [None] * (len(dim) - 1)
    for i, d in enumerate(dim):
        if d >= 0:
            a, b = lft[i], rgt[i]
            lo[a], hi[a] = lo[i], hi[i][:d] + [val[i]] + hi[i][d + 1:]
            lo[b], hi[b] = lo[i][:d] + [val[i]] + lo[i][d + 1:], hi[i]
    return np.array(lo, dtype=np.float64), np.array(hi, dtype=np.float64)


def node_depths(dim: list[int], left: list[int], right: list[int]) -> np.ndarray:
    """Depth of every node (root 0), int64; children must follow their parent."""
    nd = [0] * len(dim)
    for i in range(len(dim)):  # children > parent: one forward pass
        if dim[i] >= 0:
            nd[left[i]] = nd[right[i]] = nd[i] + 1
    return np.array(nd, dtype=np.int64)


def leaf_edges(node_lo: np.ndarray, node_hi: np.ndarray, left: np.ndarray, split_dim: np.ndarray,
               box_lo: np.ndarray, box_hi: np.ndarray) -> list[tuple]:
    """Per leaf index: the bound checks ``(k, a, b)`` of :meth:`TreeArtifact.evaluate` on the sides
    of its box that lie on the boundary of X (a, b: the bound or -+inf)."""
    leaf_nodes = np.flatnonzero(np.asarray(split_dim) < 0)
    edges: list[tuple] = [()] * leaf_nodes.size
    at_lo = node_lo[leaf_nodes] <= box_lo
    at_hi = node_hi[leaf_nodes] >= box_hi
    lo_l, hi_l = box_lo.tolist(), box_hi.tolist()
    for j, node in enumerate(leaf_nodes.tolist()):
        edges[int(left[node])] = tuple(
            (k, lo_l[k] if at_lo[j, k] else -math.inf, hi_l[k] if at_hi[j, k] else math.inf)
            for k in range(len(lo_l)) if at_lo[j, k] or at_hi[j, k])
    return edges


def _clamp_lines(lo: list[float], hi: list[float], names: list[str]) -> list[str]:
    """Source lines: the length check, the floats x0.. and the clamp into X (NaN refused)."""
    n = len(lo)
    xs = ", ".join(f"x{k}" for k in range(n))
    lines = [f"    if len(x) != {n}:",
             f"        raise ValueError(f'point has {{len(x)}} coordinates, the tree is {n}-D')",
             f"    {xs}{',' if n == 1 else ''} = map(float, x)",
             "    clamped = False"]
    for k in range(n):
        a, b = lo[k], hi[k]
        lines += [f"    if not {a!r} <= x{k} <= {b!r}:",
                  f"        if x{k} != x{k}:",
                  f"            raise ValueError({f'coordinate {k} ({names[k]}) is NaN'!r})",
                  f"        x{k} = {a!r} if x{k} < {a!r} else {b!r}",
                  "        clamped = True"]
    return lines


def _map_lines(coords: AxisOffset, n: int) -> list[str]:
    """Source lines: z = T(x) (the formula of :mod:`runtime.coordinates`) as the tuple ``z``."""
    s = "0.0"
    for j in range(n):
        if coords.weights[j] != 0.0:
            s = f"({s} + ({float(coords.weights[j])!r}) * x{j})"
    last = coords.values.size - 2
    k = coords.axis
    z = ", ".join(f"x{j}" if j != k else f"x{j} - (g[i] + f * (g[i + 1] - g[i]))" for j in range(n))
    return [f"    t = ({s} - ({coords.t0!r})) / {coords.dt!r}",
            "    if t <= 0.0:",
            "        i, f = 0, max(t, 0.0)",
            f"    elif t >= {last}:",
            f"        i, f = {last}, min(t - {last}, 1.0)",
            "    else:",
            "        i = int(t)",
            "        f = t - i",
            f"    z = ({z},)"]


def mapped_lookup(lo: list[float], hi: list[float], coords: AxisOffset, names: list[str],
                  nodes: list[Node]) -> Callable[[Sequence[float]], tuple[int, bool]]:
    """``lookup(x) -> (leaf, clamped)`` of a tree with ``coordinates`` and these nodes: clamp x into
    X, z = T(x), descend. Generated Python source with X and the map's constants as literals
    (``repr`` of a float is exact): one straight line per axis, about as fast as a lookup without
    a map."""
    lines = (["def lookup(x, nodes=NODES, g=CURVE):"] + _clamp_lines(lo, hi, names) + _map_lines(coords, len(lo))
             + ["    d, v, left, right = nodes[0]",
                "    while d >= 0:",
                "        d, v, left, right = nodes[left if z[d] <= v else right]",
                "    return left, clamped"])
    namespace: dict[str, Any] = {"NODES": nodes, "CURVE": coords.values.tolist()}
    exec(compile("\n".join(lines), "<qempc-tree mapped lookup>", "exec"), namespace)  # noqa: S102
    return namespace["lookup"]
