"""The explicit controller's artifact: a binary k-d tree over the box X.

Format (schema ``qempc-tree`` version 3; versions 1, which has no
:data:`LEAF_BOUNDARY`, and 2, which has no ``coordinates``, are read too; a tree is
written with the lowest version that holds it), one ``.npz`` written with
``np.savez_compressed`` and read with ``allow_pickle=False``:

=================  =============  ==================================================
array              dtype, shape   meaning
=================  =============  ==================================================
``header``         uint8 (H,)     UTF-8 JSON header (see below)
``checksum``       uint8 (64,)    hex sha256 over the header and every array
``split_dim``      int8 (M,)      split dimension of node i, ``-1`` for a leaf
``split_value``    float64 (M,)   threshold: ``z[d] <= value`` goes left, else right;
                                  strictly inside the node's box in dimension d
``left``           int32 (M,)     left child (> i); for a leaf: its leaf index
``right``          int32 (M,)     right child (> i); ``-1`` for a leaf
``box_lo/box_hi``  float64 (n,)   the box X of the parameter vector x the tree covers
``leaf_u``         int8 (L,)      first move u of K_0 (header ``no_move``: none)
``leaf_sequence``  int8 (L, N)    the whole constant sequence K_0
``leaf_eps``       float64 (L,)   error estimate eps_0 of Procedure 3 (NaN if none)
``leaf_tolerance`` float64 (L,)   tolerance eps(X_0) the leaf was checked against
``leaf_status``    int8 (L,)      :data:`LEAF_OK`, :data:`LEAF_ABOVE_TOLERANCE`,
                                  :data:`LEAF_INFEASIBLE`, :data:`LEAF_NO_COMMON`,
                                  :data:`LEAF_BOUNDARY`
``leaf_feasible``  bool (L,)      K_0 is feasible at every point of V_0 where P2 is
                                  feasible (status in :data:`FEASIBLE_STATUSES`)
=================  =============  ==================================================

The header holds ``schema``, ``schema_version``, ``param_names``,
``param_units``, ``levels``, ``no_move``, ``horizon``, ``problem_hash``, ``settings_hash``,
``settings`` (the raw ``[tolerance]`` and ``[builder]`` tables), ``problem``
(the problem definition), ``stats`` (build statistics) and, from version 3 and only
if the tree partitions other coordinates than x, ``coordinates``
(:meth:`runtime.coordinates.AxisOffset.header`).

Coordinates: the tree partitions z = T(x) over the partition box Z (:attr:`partition_box`):
z = x and Z = X without ``coordinates``, else one axis measured from a curve
(:mod:`runtime.coordinates`). The splits and the leaf boxes are in z. A point x is
clamped into X first, then mapped, then descends the tree.

A boundary leaf (status 4) is a box at the size limit that straddles the
boundary of the feasible set: P2 is infeasible at some points of V_0 and K_0
(Procedure 2 on the others) is feasible at every point where P2 is.
Leaves of an infeasible box (status 2 or 3) have ``leaf_feasible`` False;
their sequence is the optimal sequence at the box centre when that point is
feasible (a best-effort fallback, not a certified move) and otherwise filled
with the header's ``no_move`` value (0 unless 0 is a level). The runtime must
use ``leaf_feasible`` to decide.

The jobs around the format live beside it: the checks (:mod:`runtime.tree_checks`, one
function per kind), the node geometry and the generated lookup (:mod:`runtime.lookup`),
the hashes (:mod:`runtime.hashing`) and the file I/O (:mod:`runtime.tree_io`). The schema
and version are checked once, when a file is read (before its checksum, which a later
version may compute differently); a header built in memory (:meth:`TreeArtifact.from_arrays`)
carries this module's own. These modules import only numpy, the standard library and
:mod:`qempc`: they are the runtime's side of the contract and are also used by the offline
tools to write trees.
"""
from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .coordinates import AxisOffset
from .errors import ArtifactError, ArtifactMismatch
from .hashing import artifact_checksum, header_json
from .lookup import leaf_edges, mapped_lookup, node_boxes, node_depths
from .signing import SigningKey, TreeSignature, TrustedKeys
from .tree_checks import (check_box, check_checksum, check_children, check_header_types, check_leaf_nodes,
                          check_levels, check_moves, check_names, check_nesting, check_parents, check_required,
                          check_schema, check_shapes, check_split_dims, check_splits_inside, check_statuses,
                          checked_arrays, read_coordinates)
from .tree_io import decode_header, read_tree_file, write_tree_file

SCHEMA = "qempc-tree"
SCHEMA_VERSION = 3
#: versions this module reads (version 1 has no boundary leaves, version 2 no coordinates)
READABLE_VERSIONS = (1, 2, 3)
#: the version written for a tree without ``coordinates`` (readable by older runtimes)
PLAIN_VERSION = 2

LEAF_OK = 0  #: K_0 feasible on V_0 and eps_0 <= tolerance
LEAF_ABOVE_TOLERANCE = 1  #: K_0 feasible on V_0 but eps_0 > tolerance (minimum size / maximum depth reached)
LEAF_INFEASIBLE = 2  #: problem P2 infeasible at some point of V_0
LEAF_NO_COMMON = 3  #: P2 feasible at every point of V_0 but no common constant K_0 exists
LEAF_BOUNDARY = 4  #: P2 infeasible at some points of V_0; K_0 feasible at the others (size limit)
LEAF_STATUS_NAMES = {LEAF_OK: "ok", LEAF_ABOVE_TOLERANCE: "above_tolerance",
                     LEAF_INFEASIBLE: "infeasible", LEAF_NO_COMMON: "no_common_sequence",
                     LEAF_BOUNDARY: "boundary"}
#: statuses of leaves whose K_0 is a feasible move (``leaf_feasible``)
FEASIBLE_STATUSES = (LEAF_OK, LEAF_ABOVE_TOLERANCE, LEAF_BOUNDARY)


def status_feasible(status: np.ndarray) -> np.ndarray:
    """``leaf_feasible`` of leaves with these statuses (bool array of the same shape)."""
    return np.isin(np.asarray(status), FEASIBLE_STATUSES)

#: name -> (dtype, "nodes" | "leaves" | "dims" | "leaves x horizon")
_ARRAYS: dict[str, tuple[np.dtype, str]] = {
    "split_dim": (np.dtype(np.int8), "nodes"),
    "split_value": (np.dtype(np.float64), "nodes"),
    "left": (np.dtype(np.int32), "nodes"),
    "right": (np.dtype(np.int32), "nodes"),
    "box_lo": (np.dtype(np.float64), "dims"),
    "box_hi": (np.dtype(np.float64), "dims"),
    "leaf_u": (np.dtype(np.int8), "leaves"),
    "leaf_sequence": (np.dtype(np.int8), "leaves x horizon"),
    "leaf_eps": (np.dtype(np.float64), "leaves"),
    "leaf_tolerance": (np.dtype(np.float64), "leaves"),
    "leaf_status": (np.dtype(np.int8), "leaves"),
    "leaf_feasible": (np.dtype(np.bool_), "leaves"),
}
_REQUIRED_HEADER = ("schema", "schema_version", "param_names", "param_units", "levels", "no_move",
                    "horizon", "problem_hash", "settings_hash")


def no_move_value(levels: Iterable[int]) -> int:
    """The int8 value that marks "no move": 0 unless 0 is a level, else the smallest free value."""
    used = {int(v) for v in levels}
    if 0 not in used:
        return 0
    return next(v for v in range(-128, 128) if v not in used)


# --------------------------------------------------------------------------- artifact
class TreeArtifact:
    """A validated k-d tree partition with its leaf data, header and evaluator.

    Build one with :meth:`from_arrays` (validated like a loaded file) or
    :meth:`load`. Arrays are read-only attributes named as in the module docstring.

    :raises ArtifactError: for a header or arrays that fail a check of :mod:`runtime.tree_checks`.
    """

    split_dim: np.ndarray
    split_value: np.ndarray
    left: np.ndarray
    right: np.ndarray
    box_lo: np.ndarray
    box_hi: np.ndarray
    leaf_u: np.ndarray
    leaf_sequence: np.ndarray
    leaf_eps: np.ndarray
    leaf_tolerance: np.ndarray
    leaf_status: np.ndarray
    leaf_feasible: np.ndarray

    def __init__(self, arrays: Mapping[str, np.ndarray], header: Mapping[str, Any], *,
                 source: str = "<memory>") -> None:
        self._source = source
        #: the file's signature (None: unsigned or built in memory) and the verified signer
        self.signature: TreeSignature | None = None
        self.signed_by: str | None = None
        check_nesting(header, source)
        self.header: dict[str, Any] = json.loads(header_json(header))
        self._arrays = checked_arrays(arrays, {name: dtype for name, (dtype, _) in _ARRAYS.items()}, source)
        for name, a in self._arrays.items():
            setattr(self, name, a)
        self._validate()
        self._prepare()

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_arrays(cls, *, split_dim, split_value, left, right, box_lo, box_hi, leaf_u,
                    leaf_sequence, leaf_eps, leaf_tolerance, leaf_status,
                    param_names: Sequence[str], param_units: Sequence[str], levels: Sequence[int],
                    problem_hash: str, settings_hash: str, settings: Mapping[str, Any] | None = None,
                    problem: Mapping[str, Any] | None = None, stats: Mapping[str, Any] | None = None,
                    leaf_feasible=None, coordinates: AxisOffset | None = None) -> "TreeArtifact":
        """Assemble (and validate) an artifact from arrays of any integer/float dtype; the splits
        in the ``coordinates`` (None: in x itself).

        :raises ArtifactError: if ``leaf_sequence`` is not 2-D or the result fails a check.
        """
        leaf_status = np.asarray(leaf_status, dtype=np.int8)
        if leaf_feasible is None:
            leaf_feasible = status_feasible(leaf_status)
        leaf_sequence = np.asarray(leaf_sequence, dtype=np.int8)
        if leaf_sequence.ndim != 2:
            raise ArtifactError("<memory>: leaf_sequence must be 2-D (leaves x horizon)")
        given = {"split_dim": split_dim, "split_value": split_value, "left": left, "right": right,
                 "box_lo": box_lo, "box_hi": box_hi, "leaf_u": leaf_u, "leaf_sequence": leaf_sequence,
                 "leaf_eps": leaf_eps, "leaf_tolerance": leaf_tolerance, "leaf_status": leaf_status,
                 "leaf_feasible": leaf_feasible}
        arrays = {name: np.asarray(given[name], dtype=dtype) for name, (dtype, _) in _ARRAYS.items()}
        header = {
            "schema": SCHEMA,
            "schema_version": SCHEMA_VERSION if coordinates is not None else PLAIN_VERSION,
            "param_names": list(param_names),
            "param_units": list(param_units),
            "levels": [int(v) for v in levels],
            "no_move": no_move_value(levels),
            "horizon": int(leaf_sequence.shape[1]),
            "problem_hash": str(problem_hash),
            "settings_hash": str(settings_hash),
            "settings": dict(settings or {}),
            "problem": dict(problem or {}),
            "stats": dict(stats or {}),
        }
        if coordinates is not None:
            header["coordinates"] = coordinates.header()
        return cls(arrays, header)

    # ------------------------------------------------------------------ validation
    def _validate(self) -> None:
        """Every check of :mod:`runtime.tree_checks` but the file's schema and checksum."""
        h, src = self.header, self._source
        check_required(h, _REQUIRED_HEADER, src)
        check_header_types(h, src)
        _, n_leaves, n = check_shapes(self._arrays, {name: kind for name, (_, kind) in _ARRAYS.items()},
                                      h["horizon"], src)
        check_names(h, n, src)
        check_box(self.box_lo, self.box_hi, src)
        self.coordinates = read_coordinates(h, self.box_lo, self.box_hi, src)
        self._check_nodes(n, n_leaves)
        self._check_leaves()
        self._node_box_bounds = node_boxes(self.split_dim, self.split_value, self.left, self.right,
                                           *self.partition_box)  # for _prepare
        check_splits_inside(self.split_dim, self.split_value, *self._node_box_bounds, src)

    def _check_nodes(self, n: int, n_leaves: int) -> None:
        """The arrays form a binary tree rooted at node 0 over the n-D box, one leaf node per record."""
        d = self.split_dim.astype(np.int64)
        internal = d >= 0
        lft, rgt = self.left.astype(np.int64), self.right.astype(np.int64)
        check_split_dims(d, n, self._source)
        check_children(internal, lft, rgt, self.split_value, self._source)
        check_leaf_nodes(~internal, lft, rgt, n_leaves, self._source)
        check_parents(internal, lft, rgt, self._source)

    def _check_leaves(self) -> None:
        """Levels, moves and statuses of the leaf records agree with the header and each other."""
        levels = [int(v) for v in self.header["levels"]]
        no_move = self.header["no_move"]
        check_levels(levels, no_move, no_move_value(levels), self._source)
        check_moves(self.leaf_sequence, self.leaf_u, self.leaf_feasible, levels, no_move, self._source)
        top = LEAF_BOUNDARY if self.header["schema_version"] >= 2 else LEAF_NO_COMMON
        check_statuses(self.leaf_status, self.leaf_feasible, top, status_feasible(self.leaf_status),
                       self._source)

    def _prepare(self) -> None:
        """Python-list copies for the scalar hot path; depths."""
        self._dim_l = [int(v) for v in self.split_dim.tolist()]
        self._val_l = [float(v) for v in self.split_value.tolist()]
        self._left_l = [int(v) for v in self.left.tolist()]
        self._right_l = [int(v) for v in self.right.tolist()]
        self._lo_l = [float(v) for v in self.box_lo.tolist()]
        self._hi_l = [float(v) for v in self.box_hi.tolist()]
        self._n = len(self._lo_l)
        #: (split_dim, split_value, left, right) per node: one index per level in :meth:`evaluate`
        self._nodes = list(zip(self._dim_l, self._val_l, self._left_l, self._right_l))
        #: per leaf, (k, a, b) for each coordinate k where its box meets the boundary of X:
        #: x is outside X iff not a <= x[k] <= b for one of them (a, b: the bound or -+inf)
        self._edges = (leaf_edges(*self._node_box_bounds, self.left, self.split_dim, self.box_lo,
                                  self.box_hi) if self.coordinates is None else [])
        self._install_mapped_lookup()
        del self._node_box_bounds
        self.node_depth = node_depths(self._dim_l, self._left_l, self._right_l)
        self.node_depth.setflags(write=False)
        leaf_nodes = np.flatnonzero(self.split_dim < 0)
        self.leaf_depth = np.empty(self.n_leaves, dtype=np.int64)
        self.leaf_depth[self.left[leaf_nodes]] = self.node_depth[leaf_nodes]
        self.leaf_depth.setflags(write=False)
        self.leaf_node = np.empty(self.n_leaves, dtype=np.int64)
        self.leaf_node[self.left[leaf_nodes]] = leaf_nodes
        self.leaf_node.setflags(write=False)
        self.depth = int(self.node_depth.max())

    def _install_mapped_lookup(self) -> None:
        """With ``coordinates``, replace :meth:`evaluate` by the generated lookup (same contract)."""
        if self.coordinates is not None:
            self.evaluate = mapped_lookup(self._lo_l, self._hi_l, self.coordinates, self.param_names,
                                          self._nodes)

    def __getstate__(self) -> dict[str, Any]:
        """Pickle without the generated lookup (it is made again on unpickling)."""
        state = self.__dict__.copy()
        state.pop("evaluate", None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._install_mapped_lookup()

    # ------------------------------------------------------------------ properties
    @property
    def n_nodes(self) -> int:
        return int(self.split_dim.shape[0])

    @property
    def n_leaves(self) -> int:
        return int(self.leaf_u.shape[0])

    @property
    def n_dim(self) -> int:
        return self._n

    @property
    def horizon(self) -> int:
        return int(self.header["horizon"])

    @property
    def levels(self) -> list[int]:
        return list(self.header["levels"])

    @property
    def no_move(self) -> int:
        """Value of ``leaf_u`` / ``leaf_sequence`` meaning "no move available"."""
        return int(self.header["no_move"])

    @property
    def param_names(self) -> list[str]:
        return list(self.header["param_names"])

    @property
    def param_units(self) -> list[str]:
        return list(self.header["param_units"])

    @property
    def partition_box(self) -> tuple[np.ndarray, np.ndarray]:
        """The box Z the splits partition: X without ``coordinates``, else the box around T(X)."""
        if self.coordinates is None:
            return self.box_lo.copy(), self.box_hi.copy()
        return self.coordinates.image_box(self.box_lo, self.box_hi)

    def _in_partition(self, values: list[str], mapped: str | None) -> list[str]:
        """``values`` (one per parameter) with the mapped axis's entry replaced by ``mapped``."""
        if self.coordinates is not None:
            values[self.coordinates.axis] = mapped
        return values

    @property
    def partition_names(self) -> list[str]:
        """Names of the coordinates z of the splits (the parameter names without ``coordinates``)."""
        return self._in_partition(self.param_names, self.coordinates and self.coordinates.name)

    @property
    def partition_units(self) -> list[str]:
        """Units of the coordinates z of the splits."""
        return self._in_partition(self.param_units, self.coordinates and self.coordinates.unit)

    def to_partition(self, X) -> np.ndarray:
        """The partition coordinates z of the rows of X (P, n) (a copy without ``coordinates``)."""
        X = np.asarray(X, dtype=np.float64)
        return X.copy() if self.coordinates is None else self.coordinates.forward_many(X)

    @property
    def problem_hash(self) -> str:
        return str(self.header["problem_hash"])

    @property
    def settings_hash(self) -> str:
        return str(self.header["settings_hash"])

    @property
    def settings(self) -> dict[str, Any]:
        return dict(self.header.get("settings", {}))

    @property
    def stats(self) -> dict[str, Any]:
        return dict(self.header.get("stats", {}))

    @property
    def checksum(self) -> str:
        """The artifact checksum of this tree as :meth:`save` writes it (what a signature signs)."""
        return artifact_checksum(self._header_bytes(), self._arrays)

    def arrays(self) -> dict[str, np.ndarray]:
        """The stored arrays (read-only views) by name."""
        return dict(self._arrays)

    # ------------------------------------------------------------------ evaluation
    def evaluate(self, x: Sequence[float]) -> tuple[int, bool]:
        """Leaf index of the point x and whether x lies outside X (is clamped into it).

        At most :attr:`depth` comparisons; ``z[d] <= split_value`` goes left.
        Without ``coordinates`` (z = x), every split lies strictly inside its node's
        box (checked at load), so a point outside X descends to the leaf of its
        clamped point without being clamped, and only the sides of the leaf's box on
        the boundary of X need a check for "outside". With ``coordinates``, x is
        clamped into X and mapped to z first, by a function generated at load that
        replaces this method (:func:`runtime.lookup.mapped_lookup`).

        :raises ValueError: for NaN or a wrong length.
        """
        if len(x) != self._n:
            raise ValueError(f"point has {len(x)} coordinates, the tree is {self._n}-D")
        x = list(map(float, x))  # floats: numpy float32 would compare in float32
        nodes = self._nodes
        d, v, left, right = nodes[0]
        while d >= 0:
            d, v, left, right = nodes[left if x[d] <= v else right]
        for k, a, b in self._edges[left]:
            if not a <= x[k] <= b:
                if any(c != c for c in x):
                    k = next(i for i, c in enumerate(x) if c != c)
                    raise ValueError(f"coordinate {k} ({self.header['param_names'][k]}) is NaN")
                return left, True
        return left, False

    def clamp_many(self, X) -> tuple[np.ndarray, np.ndarray]:
        """Clamp rows of X into the box; returns (clamped X, per-row clamped flag).

        :raises ValueError: if X is not (P, n) or contains NaN.
        """
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self._n:
            raise ValueError(f"points must have shape (P, {self._n}), got {X.shape}")
        if np.isnan(X).any():
            raise ValueError("points contain NaN")
        Xc = np.clip(X, self.box_lo, self.box_hi)
        return Xc, np.any(Xc != X, axis=1)

    def evaluate_many(self, X) -> np.ndarray:
        """Leaf indices of the rows of X (P, n), clamped into X like :meth:`evaluate`.

        :raises ValueError: if X is not (P, n) or contains NaN.
        """
        Xc, _ = self.clamp_many(X)
        if self.coordinates is not None:
            Xc = self.coordinates.forward_many(Xc)
        P = Xc.shape[0]
        node = np.zeros(P, dtype=np.int64)
        rows = np.arange(P)
        active = self.split_dim[node] >= 0
        while np.any(active):
            a = rows[active]
            nd = node[a]
            d = self.split_dim[nd].astype(np.int64)
            go_left = Xc[a, d] <= self.split_value[nd]
            node[a] = np.where(go_left, self.left[nd], self.right[nd])
            active[a] = self.split_dim[node[a]] >= 0
        return self.left[node].astype(np.int64)

    def leaf_boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds (lo, hi) of every leaf's box in the partition coordinates z, arrays of shape (L, n)."""
        lo, hi = node_boxes(self.split_dim, self.split_value, self.left, self.right, *self.partition_box)
        return lo[self.leaf_node], hi[self.leaf_node]

    # ------------------------------------------------------------------ matching
    def check_matches(self, *, problem_hash: str | None = None, box: tuple[Sequence[float], Sequence[float]] | None = None,
                      levels: Iterable[int] | None = None, horizon: int | None = None,
                      settings_hash: str | None = None) -> None:
        """Check the tree against the given fields (None: not checked).

        :raises ArtifactMismatch: naming every given field that differs.
        """
        diffs = []
        if problem_hash is not None and problem_hash != self.problem_hash:
            diffs.append(f"problem hash {self.problem_hash[:12]}... != configured {problem_hash[:12]}... "
                         "([plant]/[problem] changed since the tree was built)")
        if settings_hash is not None and settings_hash != self.settings_hash:
            diffs.append(f"settings hash {self.settings_hash[:12]}... != configured {settings_hash[:12]}...")
        if box is not None:
            lo = np.asarray(box[0], dtype=np.float64)
            hi = np.asarray(box[1], dtype=np.float64)
            if lo.shape != self.box_lo.shape or hi.shape != self.box_hi.shape or \
                    not (np.array_equal(lo, self.box_lo) and np.array_equal(hi, self.box_hi)):
                diffs.append(f"box X [{self.box_lo.tolist()}, {self.box_hi.tolist()}] != configured "
                             f"[{lo.tolist()}, {hi.tolist()}]")
        if levels is not None and [int(v) for v in levels] != self.levels:
            diffs.append(f"levels {self.levels} != configured {[int(v) for v in levels]}")
        if horizon is not None and int(horizon) != self.horizon:
            diffs.append(f"horizon {self.horizon} != configured {int(horizon)}")
        if diffs:
            raise ArtifactMismatch(f"{self._source}: tree does not match the configuration: " + "; ".join(diffs))

    # ------------------------------------------------------------------ I/O
    def _header_bytes(self) -> bytes:
        return header_json(self.header).encode("utf-8")

    def save(self, path: str | os.PathLike, signature: TreeSignature | None = None) -> Path:
        """Write the artifact atomically (temporary file + rename), with ``signature`` (made over
        :attr:`checksum`, :meth:`runtime.signing.SigningKey.sign`) if given; returns the path."""
        return write_tree_file(path, self._header_bytes(), self._arrays,
                               None if signature is None else signature.to_array())

    def sign(self, key: SigningKey, path: str | os.PathLike) -> Path:
        """Write this tree to ``path`` signed with ``key``; returns the path."""
        self.signature = key.sign(self.checksum)
        return self.save(path, self.signature)

    @classmethod
    def load(cls, path: str | os.PathLike, trusted: TrustedKeys | None = None) -> "TreeArtifact":
        """Read and verify an artifact; with ``trusted`` keys, only one signed by one of them.

        :attr:`signature` is the file's :class:`~runtime.signing.TreeSignature` (None: unsigned),
        :attr:`signed_by` the key id that was verified (None without ``trusted``).

        :raises SignatureError: with ``trusted``: an unsigned tree, an untrusted signer or a
            signature that does not verify; a malformed ``signature`` array in any case.
        :raises ArtifactError: with the reason, for a file that cannot be read, has a bad header,
            schema or checksum, or fails a check of :mod:`runtime.tree_checks`.
        """
        src = str(path)
        data, header_bytes, stored, sig_array = read_tree_file(path, tuple(_ARRAYS))
        header = decode_header(header_bytes, src)
        check_schema(header, src, SCHEMA, READABLE_VERSIONS)
        checksum = artifact_checksum(header_bytes, data)
        check_checksum(stored, checksum, src)
        signature = None if sig_array is None else TreeSignature.from_array(sig_array, src)
        signed_by = None if trusted is None else trusted.verify(signature, checksum, src)
        tree = cls(data, header, source=src)
        tree.signature, tree.signed_by = signature, signed_by
        return tree

    def __repr__(self) -> str:
        return (f"TreeArtifact({self._source!r}, regions={self.n_leaves}, depth={self.depth}, "
                f"dims={self.param_names})")

