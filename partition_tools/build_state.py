"""The state of a partition build: the nodes of the tree so far and the point cache.

Both are tables of named numpy columns that grow by one row at a time
(:class:`Columns`): a node or a solved point is a row. The column names are
the array names of the checkpoint file (:mod:`partition_tools.checkpoint`).

* :class:`Nodes`: box (grid coordinates), kind (open / internal / leaf),
  depth, split, children, warm start, and for leaves status, sequence,
  eps_0 and tolerance;
* :class:`PointCache`: V*, U*, feasibility of every point solved so far,
  keyed by the bytes of its grid coordinates (a point shared by neighbouring
  boxes is solved once).
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np

from runtime.tree import status_feasible

from .algorithm import Leaf
from .points import point_keys

if TYPE_CHECKING:
    from numpy.typing import ArrayLike, DTypeLike

#: A column's fill value (what unwritten rows hold).
Fill = int | float | bool

__all__ = ["Columns", "Nodes", "PointCache", "OPEN", "INTERNAL", "LEAF"]

#: Node kinds.
OPEN, INTERNAL, LEAF = 0, 1, 2


class _Growing:
    """A growing 2-D/1-D numpy array (amortised append)."""

    def __init__(self, width: int | None, dtype: DTypeLike, fill: Fill = 0) -> None:
        self.width, self.dtype, self.fill = width, np.dtype(dtype), fill
        shape = (64,) if width is None else (64, width)
        self.a = np.full(shape, fill, dtype=self.dtype)
        self.n = 0

    def append(self, row: ArrayLike) -> int:
        if self.n == self.a.shape[0]:
            shape = (2 * self.n,) + self.a.shape[1:]
            b = np.full(shape, self.fill, dtype=self.dtype)
            b[: self.n] = self.a
            self.a = b
        self.a[self.n] = row
        self.n += 1
        return self.n - 1

    def view(self) -> np.ndarray:
        return self.a[: self.n]

    def load(self, arr: np.ndarray) -> None:
        arr = np.asarray(arr, dtype=self.dtype)
        cap = max(64, 1 << int(math.ceil(math.log2(max(1, arr.shape[0])))))
        shape = (cap,) + self.a.shape[1:]
        self.a = np.full(shape, self.fill, dtype=self.dtype)
        self.a[: arr.shape[0]] = arr
        self.n = arr.shape[0]


class Columns:
    """Named columns of equal length; ``table[name]`` is a writable view of the rows so far.

    ``schema``: name -> (row width or None for scalars, dtype, fill value).
    """

    def __init__(self, schema: Mapping[str, tuple[int | None, DTypeLike, Fill]]) -> None:
        self._cols = {name: _Growing(w, dt, fill) for name, (w, dt, fill) in schema.items()}

    def __getitem__(self, name: str) -> np.ndarray:
        return self._cols[name].view()

    def __len__(self) -> int:
        return next(iter(self._cols.values())).n

    def append(self, **row: ArrayLike) -> int:
        """Add one row (every column named); returns its index.

        :raises KeyError: unless ``row`` names exactly the columns.
        """
        if set(row) != set(self._cols):
            raise KeyError(f"row needs exactly the columns {sorted(self._cols)}, got {sorted(row)}")
        for name, col in self._cols.items():
            i = col.append(row[name])
        return i

    def arrays(self) -> dict[str, np.ndarray]:
        """Every column (rows so far), by name."""
        return {name: col.view() for name, col in self._cols.items()}

    def load(self, arrays: Mapping[str, np.ndarray]) -> None:
        """Replace the contents by ``arrays`` (KeyError if one is missing)."""
        for name, col in self._cols.items():
            col.load(arrays[name])


class Nodes(Columns):
    """The tree under construction; node 0 is the root box."""

    def __init__(self, n: int, N: int, no_move: int) -> None:
        super().__init__({
            "node_lo": (n, np.int64, 0), "node_hi": (n, np.int64, 0), "node_kind": (None, np.int8, 0),
            "node_depth": (None, np.int16, 0), "node_dim": (None, np.int8, -1),
            "node_val": (None, np.int64, 0), "node_left": (None, np.int32, -1),
            "node_right": (None, np.int32, -1), "node_warm": (N, np.int8, no_move),
            "leaf_status": (None, np.int8, -1), "leaf_seq": (N, np.int8, no_move),
            "leaf_eps": (None, np.float64, np.nan), "leaf_tol": (None, np.float64, np.nan),
        })
        self.N, self.no_move = N, no_move

    def add(self, lo: np.ndarray, hi: np.ndarray, depth: int, warm: np.ndarray) -> int:
        """A new open box [lo, hi] (grid coordinates); returns its node id."""
        return self.append(node_lo=lo, node_hi=hi, node_kind=OPEN, node_depth=depth, node_dim=-1,
                           node_val=0, node_left=-1, node_right=-1, node_warm=warm, leaf_status=-1,
                           leaf_seq=np.full(self.N, self.no_move, np.int8), leaf_eps=np.nan,
                           leaf_tol=np.nan)

    def make_leaf(self, b: int, leaf: Leaf) -> None:
        """Node b becomes a leaf."""
        self["node_kind"][b] = LEAF
        self["leaf_status"][b] = leaf.status
        self["leaf_seq"][b] = leaf.sequence
        self["leaf_eps"][b] = leaf.eps
        self["leaf_tol"][b] = leaf.tolerance

    def split(self, b: int, dim: int, value: int, warm: np.ndarray) -> tuple[int, int]:
        """Node b becomes internal, split at grid ``value`` of axis ``dim``; returns the children."""
        lo, hi = self["node_lo"][b].copy(), self["node_hi"][b].copy()
        self["node_kind"][b] = INTERNAL
        self["node_dim"][b] = dim
        self["node_val"][b] = value
        depth = int(self["node_depth"][b]) + 1
        l_hi = hi.copy()
        l_hi[dim] = value
        r_lo = lo.copy()
        r_lo[dim] = value
        left = self.add(lo, l_hi, depth, warm)
        right = self.add(r_lo, hi, depth, warm)
        self["node_left"][b], self["node_right"][b] = left, right
        return left, right

    def leaf_counts(self) -> tuple[int, int, int]:
        """(leaves, feasible leaves, infeasible leaves)."""
        st = self["leaf_status"]
        leaf = self["node_kind"] == LEAF
        feas = leaf & status_feasible(st)
        return int(np.count_nonzero(leaf)), int(np.count_nonzero(feas)), int(np.count_nonzero(leaf & ~feas))


class PointCache(Columns):
    """Exact solutions of P2 at every grid point solved so far."""

    def __init__(self, n: int, N: int) -> None:
        super().__init__({"cache_G": (n, np.int64, 0), "cache_V": (None, np.float64, 0),
                          "cache_U": (N, np.int8, 0), "cache_F": (None, np.bool_, False)})
        self.index: dict[bytes, int] = {}

    def __contains__(self, key: bytes) -> bool:
        return key in self.index

    def add(self, keys: Sequence[bytes], G: np.ndarray, V: np.ndarray, U: np.ndarray,
            F: np.ndarray) -> None:
        """Store the solutions of new points (rows of G, keys from :func:`point_keys`)."""
        for j, k in enumerate(keys):
            self.index[k] = self.append(cache_G=G[j], cache_V=V[j], cache_U=U[j], cache_F=F[j])

    def rows(self, keys: Sequence[bytes]) -> np.ndarray:
        """Row indices of cached points."""
        return np.fromiter((self.index[k] for k in keys), dtype=np.int64, count=len(keys))

    def load(self, arrays: Mapping[str, np.ndarray]) -> None:
        super().load(arrays)
        self.index = {k: i for i, k in enumerate(point_keys(self["cache_G"]))}
