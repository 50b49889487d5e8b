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

This module imports only numpy, the standard library and :mod:`qempc`: it is the runtime's
side of the contract and is also used by the offline tools to write trees.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from qempc.tomlconf import read_toml

from .coordinates import AxisOffset
from .errors import ArtifactError, ArtifactMismatch, ConfigError
from .jsonsafe import jsonable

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


# --------------------------------------------------------------------------- hashes
def _canonical(obj: Any) -> Any:
    """Normalise a TOML-like value: every number becomes a float (-0.0 -> 0.0), keys strings."""
    if obj is None or isinstance(obj, (bool, np.bool_, str)):
        return bool(obj) if isinstance(obj, np.bool_) else obj
    if isinstance(obj, (int, float, np.integer, np.floating)):
        f = float(obj)
        return 0.0 if f == 0.0 else f
    if isinstance(obj, Mapping):
        return {str(k): _canonical(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [_canonical(v) for v in obj]
    return str(obj)  # TOML dates and times


def canonical_json(obj: Any) -> str:
    """Canonical JSON text: sorted keys, no whitespace, numbers as floats."""
    return json.dumps(_canonical(obj), sort_keys=True, separators=(",", ":"), ensure_ascii=True,
                      allow_nan=True)


def _sha(tag: str, obj: Any) -> str:
    return hashlib.sha256((tag + "\n" + canonical_json(obj)).encode("ascii")).hexdigest()


def problem_hash(plant: Mapping[str, Any] | None, problem: Mapping[str, Any]) -> str:
    """sha256 of the raw ``[plant]`` and ``[problem]`` TOML tables (canonical JSON).

    ``M = 10`` and ``M = 10.0`` hash alike; key order and comments do not matter.
    """
    return _sha("qempc-problem", {"plant": dict(plant or {}), "problem": dict(problem)})


def settings_hash(tolerance: Mapping[str, Any], builder: Mapping[str, Any]) -> str:
    """sha256 of the raw ``[tolerance]`` and ``[builder]`` TOML tables (canonical JSON)."""
    return _sha("qempc-settings", {"tolerance": dict(tolerance), "builder": dict(builder)})


def config_hashes(path: str | os.PathLike) -> tuple[str, str]:
    """(problem_hash, settings_hash) of a TOML config file (missing tables count as empty)."""
    cfg = read_toml(path, "config", error=ConfigError)
    return (problem_hash(cfg.get("plant", {}), cfg.get("problem", {})),
            settings_hash(cfg.get("tolerance", {}), cfg.get("builder", {})))


def _checksum(header_bytes: bytes, arrays: Mapping[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    h.update(b"qempc-tree-checksum\n")
    h.update(len(header_bytes).to_bytes(8, "little"))
    h.update(header_bytes)
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"\n{name}|{a.dtype.str}|{a.shape}\n".encode("ascii"))
        h.update(a.tobytes())
    return h.hexdigest()


# --------------------------------------------------------------------------- header checks
#: Deepest nesting of lists/objects accepted in a header (the real ones nest 4 levels).
MAX_HEADER_DEPTH = 32


def _leaf_edges(node_lo: np.ndarray, node_hi: np.ndarray, left: np.ndarray, split_dim: np.ndarray,
                box_lo: np.ndarray, box_hi: np.ndarray) -> list[tuple]:
    """Per leaf index: the bound checks of :meth:`TreeArtifact.evaluate` on the sides of its box
    that lie on the boundary of X."""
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


def _mapped_lookup(lo: list[float], hi: list[float], coords: AxisOffset, names: list[str], nodes: list):
    """``lookup(x) -> (leaf, clamped)`` of a tree with ``coordinates`` and these nodes: clamp x into
    X, z = T(x) (the formula of :mod:`runtime.coordinates`), descend. Generated Python source with
    X and the map's constants as literals (``repr`` of a float is exact), as ``dataclasses``
    generates ``__init__``: one straight line per axis, about as fast as a lookup without a map."""
    n = len(lo)
    xs = ", ".join(f"x{k}" for k in range(n))
    lines = ["def lookup(x, nodes=NODES, g=CURVE):",
             f"    if len(x) != {n}:",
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
    s = "0.0"
    for j in range(n):
        if coords.weights[j] != 0.0:
            s = f"({s} + ({float(coords.weights[j])!r}) * x{j})"
    last = coords.values.size - 2
    k = coords.axis
    z = ", ".join(f"x{j}" if j != k else f"x{j} - (g[i] + f * (g[i + 1] - g[i]))" for j in range(n))
    lines += [f"    t = ({s} - ({coords.t0!r})) / {coords.dt!r}",
              "    if t <= 0.0:",
              "        i, f = 0, max(t, 0.0)",
              f"    elif t >= {last}:",
              f"        i, f = {last}, min(t - {last}, 1.0)",
              "    else:",
              "        i = int(t)",
              "        f = t - i",
              f"    z = ({z},)",
              "    d, v, left, right = nodes[0]",
              "    while d >= 0:",
              "        d, v, left, right = nodes[left if z[d] <= v else right]",
              "    return left, clamped"]
    namespace: dict[str, Any] = {"NODES": nodes, "CURVE": coords.values.tolist()}
    exec(compile("\n".join(lines), "<qempc-tree mapped lookup>", "exec"), namespace)  # noqa: S102
    return namespace["lookup"]


def _node_boxes(split_dim, split_value, left, right, box_lo, box_hi) -> tuple[np.ndarray, np.ndarray]:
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


def _check_nesting(obj: Any, source: str) -> None:
    """ArtifactError if ``obj`` nests lists/dicts deeper than :data:`MAX_HEADER_DEPTH` (iterative)."""
    stack = [(obj, 0)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, Mapping):
            children = list(item.values())
        elif isinstance(item, (list, tuple)):
            children = list(item)
        else:
            continue
        if depth >= MAX_HEADER_DEPTH:
            raise ArtifactError(f"{source}: header nests deeper than {MAX_HEADER_DEPTH} levels")
        stack.extend((c, depth + 1) for c in children)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _describe(v: Any) -> str:
    text = json.dumps(v) if isinstance(v, (str, int, float, bool, type(None))) else type(v).__name__
    return text if len(text) <= 40 else text[:37] + "..."


def _check_header_types(h: Mapping[str, Any], source: str) -> None:
    """ArtifactError naming the first header field of the wrong type."""
    def bad(key: str, expected: str) -> None:
        raise ArtifactError(f"{source}: header field {key!r}: expected {expected}, got {_describe(h[key])}")

    if not isinstance(h["schema"], str):
        bad("schema", "a string")
    if not _is_int(h["schema_version"]):
        bad("schema_version", "an integer")
    for key in ("param_names", "param_units"):
        v = h[key]
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            bad(key, "a list of strings")
    v = h["levels"]
    if not isinstance(v, list) or not v or not all(_is_int(x) for x in v):
        bad("levels", "a non-empty list of integers")
    if not _is_int(h["no_move"]):
        bad("no_move", "an integer")
    if not _is_int(h["horizon"]) or h["horizon"] < 1:
        bad("horizon", "an integer >= 1")
    for key in ("problem_hash", "settings_hash"):
        if not isinstance(h[key], str):
            bad(key, "a string (hex sha256)")
    for key in ("settings", "problem", "stats"):
        if key in h and not isinstance(h[key], dict):
            bad(key, "a JSON object")


# --------------------------------------------------------------------------- artifact
class TreeArtifact:
    """A validated k-d tree partition with its leaf data, header and evaluator.

    Build one with :meth:`from_arrays` (validated like a loaded file) or
    :meth:`load`. Arrays are read-only attributes named as in the module docstring.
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
        _check_nesting(header, source)
        self.header: dict[str, Any] = json.loads(canonical_json_preserving(header))
        self._arrays: dict[str, np.ndarray] = {}
        for name, (dtype, _) in _ARRAYS.items():
            if name not in arrays:
                raise ArtifactError(f"{source}: missing array {name!r}")
            a = np.asarray(arrays[name])
            if a.dtype != dtype:
                raise ArtifactError(f"{source}: array {name!r} has dtype {a.dtype}, expected {dtype}")
            a = np.array(a, dtype=dtype, order="C", copy=True)
            a.setflags(write=False)
            self._arrays[name] = a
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
        in the ``coordinates`` (None: in x itself)."""
        leaf_status = np.asarray(leaf_status, dtype=np.int8)
        if leaf_feasible is None:
            leaf_feasible = status_feasible(leaf_status)
        leaf_sequence = np.asarray(leaf_sequence, dtype=np.int8)
        if leaf_sequence.ndim != 2:
            raise ArtifactError("<memory>: leaf_sequence must be 2-D (leaves x horizon)")
        arrays = {
            "split_dim": np.asarray(split_dim, dtype=np.int8),
            "split_value": np.asarray(split_value, dtype=np.float64),
            "left": np.asarray(left, dtype=np.int32),
            "right": np.asarray(right, dtype=np.int32),
            "box_lo": np.asarray(box_lo, dtype=np.float64),
            "box_hi": np.asarray(box_hi, dtype=np.float64),
            "leaf_u": np.asarray(leaf_u, dtype=np.int8),
            "leaf_sequence": leaf_sequence,
            "leaf_eps": np.asarray(leaf_eps, dtype=np.float64),
            "leaf_tolerance": np.asarray(leaf_tolerance, dtype=np.float64),
            "leaf_status": leaf_status,
            "leaf_feasible": np.asarray(leaf_feasible, dtype=np.bool_),
        }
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
    def _fail(self, msg: str) -> None:
        raise ArtifactError(f"{self._source}: {msg}")

    def _validate(self) -> None:
        h = self.header
        for key in _REQUIRED_HEADER:
            if key not in h:
                self._fail(f"header field {key!r} missing")
        _check_header_types(h, self._source)
        if h["schema"] != SCHEMA:
            self._fail(f"schema {h['schema']!r} is not {SCHEMA!r}")
        if h["schema_version"] not in READABLE_VERSIONS:
            self._fail(f"schema version {h['schema_version']!r} not supported (this runtime reads "
                       f"versions {', '.join(map(str, READABLE_VERSIONS))})")
        m = self.split_dim.shape[0] if self.split_dim.ndim == 1 else -1
        L = self.leaf_u.shape[0] if self.leaf_u.ndim == 1 else -1
        n = self.box_lo.shape[0] if self.box_lo.ndim == 1 else -1
        N = int(h["horizon"])
        expect = {"nodes": (m,), "leaves": (L,), "dims": (n,), "leaves x horizon": (L, N)}
        if m < 1 or L < 1 or n < 1 or N < 1:
            self._fail(f"bad shapes: split_dim {self.split_dim.shape}, leaf_u {self.leaf_u.shape}, "
                       f"box_lo {self.box_lo.shape}, horizon {N}")
        for name, (_, kind) in _ARRAYS.items():
            shape = self._arrays[name].shape
            if shape != expect[kind]:
                self._fail(f"array {name!r} has shape {shape}, expected {expect[kind]} ({kind})")
        if len(h["param_names"]) != n or len(h["param_units"]) != n:
            self._fail(f"header has {len(h['param_names'])} parameter names and "
                       f"{len(h['param_units'])} units for a {n}-D box")
        if not (np.all(np.isfinite(self.box_lo)) and np.all(np.isfinite(self.box_hi))
                and np.all(self.box_lo < self.box_hi)):
            self._fail(f"box X is empty or not finite: lo={self.box_lo.tolist()}, hi={self.box_hi.tolist()}")
        self.coordinates = self._read_coordinates(n)
        z_lo, z_hi = self.partition_box
        d = self.split_dim.astype(np.int64)
        internal = d >= 0
        leaf = ~internal
        idx = np.arange(m)
        if np.any(d < -1) or np.any(d >= n):
            self._fail(f"split_dim out of range [-1, {n - 1}] at node {int(np.argmax((d < -1) | (d >= n)))}")
        lft = self.left.astype(np.int64)
        rgt = self.right.astype(np.int64)
        bad = internal & ((lft <= idx) | (lft >= m) | (rgt <= idx) | (rgt >= m))
        if np.any(bad):
            i = int(np.argmax(bad))
            self._fail(f"node {i}: children ({lft[i]}, {rgt[i]}) must lie in ({i}, {m}) "
                       "(children after their parent, no cycles)")
        if not np.all(np.isfinite(self.split_value[internal])):
            self._fail("split_value is not finite at some internal node")
        if np.count_nonzero(leaf) != L:
            self._fail(f"{np.count_nonzero(leaf)} leaf nodes but {L} leaf records")
        leaf_ix = lft[leaf]
        if leaf_ix.size and (leaf_ix.min() < 0 or leaf_ix.max() >= L
                             or np.unique(leaf_ix).size != L):
            self._fail("leaf indices are out of range or not a one-to-one mapping of leaf records")
        if np.any(rgt[leaf] != -1):
            self._fail("leaf nodes must have right == -1")
        parents = np.bincount(np.concatenate([lft[internal], rgt[internal]]), minlength=m)
        if parents[0] != 0 or np.any(parents[1:] != 1):
            i = int(np.argmax(np.r_[parents[0] != 0, parents[1:] != 1]))
            self._fail(f"node {i} is referenced by {parents[i]} parents (must be a tree rooted at 0)")
        levels = [int(v) for v in h["levels"]]
        no_move = h["no_move"]
        if not levels or len(set(levels)) != len(levels) or any(not -128 <= v <= 127 for v in levels):
            self._fail(f"levels {levels} must be distinct int8 values")
        if no_move != no_move_value(levels):
            self._fail(f"no_move {no_move!r} is not {no_move_value(levels)} for levels {levels}")
        ok_seq = np.isin(self.leaf_sequence, np.array(levels + [no_move], dtype=np.int64))
        if not np.all(ok_seq):
            self._fail(f"leaf moves outside the levels {levels}")
        feas = self.leaf_feasible
        if not np.all(np.isin(self.leaf_sequence[feas], np.array(levels, dtype=np.int64))):
            self._fail("a feasible leaf has no control move")
        if np.any(self.leaf_u != self.leaf_sequence[:, 0]):
            self._fail("leaf_u differs from the first move of leaf_sequence")
        top = LEAF_BOUNDARY if self.header["schema_version"] >= 2 else LEAF_NO_COMMON
        if np.any((self.leaf_status < LEAF_OK) | (self.leaf_status > top)):
            self._fail(f"leaf_status outside 0..{top}")
        if np.any(feas != status_feasible(self.leaf_status)):
            self._fail("leaf_feasible disagrees with leaf_status")
        lo, hi = _node_boxes(self.split_dim, self.split_value, lft, rgt, z_lo, z_hi)
        self._node_box_bounds = (lo, hi)  # for _prepare
        at = np.flatnonzero(internal)
        v = self.split_value[at]
        outside = ~((lo[at, d[at]] < v) & (v < hi[at, d[at]]))
        if np.any(outside):
            i = int(at[np.argmax(outside)])
            self._fail(f"node {i}: split value {self.split_value[i]!r} of dimension {d[i]} is not strictly "
                       f"inside the node's box ({lo[i, d[i]]!r}, {hi[i, d[i]]!r})")

    def _read_coordinates(self, n: int) -> AxisOffset | None:
        """The header's ``coordinates`` (None without), checked against the version and X."""
        entry = self.header.get("coordinates")
        if entry is None:
            return None
        if self.header["schema_version"] < 3:
            self._fail(f"header field 'coordinates' needs schema version 3, the header says "
                       f"{self.header['schema_version']}")
        coords = AxisOffset.from_header(entry, n, self._source)
        others = [nm for k, nm in enumerate(self.header["param_names"]) if k != coords.axis]
        if coords.name in others:
            self._fail(f"coordinates name {coords.name!r} is also the name of another parameter")
        try:
            coords.check_box(self.box_lo, self.box_hi)
        except ValueError as exc:
            self._fail(f"coordinates: {exc}")
        return coords

    def _prepare(self) -> None:
        """Python-list copies for the scalar hot path; depths."""
        m = self.split_dim.shape[0]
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
        self._edges = (_leaf_edges(*self._node_box_bounds, self.left, self.split_dim, self.box_lo,
                                   self.box_hi) if self.coordinates is None else [])
        self._install_mapped_lookup()
        del self._node_box_bounds
        node_depth = np.zeros(m, dtype=np.int64)
        dim, lft, rgt = self._dim_l, self._left_l, self._right_l
        nd = [0] * m
        for i in range(m):  # children > parent: one forward pass
            if dim[i] >= 0:
                nd[lft[i]] = nd[rgt[i]] = nd[i] + 1
        node_depth[:] = nd
        self.node_depth = node_depth
        self.node_depth.setflags(write=False)
        leaf_nodes = np.flatnonzero(self.split_dim < 0)
        ld = np.empty(self.n_leaves, dtype=np.int64)
        ld[self.left[leaf_nodes]] = node_depth[leaf_nodes]
        self.leaf_depth = ld
        self.leaf_depth.setflags(write=False)
        self.leaf_node = np.empty(self.n_leaves, dtype=np.int64)
        self.leaf_node[self.left[leaf_nodes]] = leaf_nodes
        self.leaf_node.setflags(write=False)
        self.depth = int(node_depth.max())

    def _install_mapped_lookup(self) -> None:
        """With ``coordinates``, replace :meth:`evaluate` by the generated lookup (same contract)."""
        if self.coordinates is not None:
            self.evaluate = _mapped_lookup(self._lo_l, self._hi_l, self.coordinates, self.param_names,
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
        return _checksum(self._header_bytes(), self._arrays)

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
        replaces this method (:func:`_mapped_lookup`). Raises ValueError for NaN or a
        wrong length.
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
        """Clamp rows of X into the box; returns (clamped X, per-row clamped flag)."""
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self._n:
            raise ValueError(f"points must have shape (P, {self._n}), got {X.shape}")
        if np.isnan(X).any():
            raise ValueError("points contain NaN")
        Xc = np.clip(X, self.box_lo, self.box_hi)
        return Xc, np.any(Xc != X, axis=1)

    def evaluate_many(self, X) -> np.ndarray:
        """Leaf indices of the rows of X (P, n), clamped into X like :meth:`evaluate`."""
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
        lo, hi = _node_boxes(self.split_dim, self.split_value, self.left, self.right, *self.partition_box)
        return lo[self.leaf_node], hi[self.leaf_node]

    # ------------------------------------------------------------------ matching
    def check_matches(self, *, problem_hash: str | None = None, box: tuple[Sequence[float], Sequence[float]] | None = None,
                      levels: Iterable[int] | None = None, horizon: int | None = None,
                      settings_hash: str | None = None) -> None:
        """Raise :class:`ArtifactMismatch` naming every given field that differs."""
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

    # ------------------------------------------------------------------ summary
    def summary(self) -> dict[str, Any]:
        """Plain-JSON description (what ``qempc-partition inspect --json`` prints)."""
        st = self.leaf_status
        feas = self.leaf_feasible
        eps = self.leaf_eps[feas]
        edges = [0.0, 1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2, 2e-2, 5e-2, 0.1, math.inf]
        counts, _ = np.histogram(eps[np.isfinite(eps)], bins=np.array(edges))
        hist = [{"lo": edges[k], "hi": (edges[k + 1] if math.isfinite(edges[k + 1]) else None),
                 "count": int(counts[k])} for k in range(len(counts))]
        u_counts = {str(int(u)): int(np.count_nonzero(self.leaf_u[feas] == u)) for u in self.levels}
        return {
            "regions": self.n_leaves,
            "nodes": self.n_nodes,
            "depth": self.depth,
            "mean_leaf_depth": float(np.mean(self.leaf_depth)),
            "feasible_regions": int(np.count_nonzero(feas)),
            "infeasible_regions": int(np.count_nonzero(~feas)),
            "within_tolerance_regions": int(np.count_nonzero(st == LEAF_OK)),
            "above_tolerance_regions": int(np.count_nonzero(st == LEAF_ABOVE_TOLERANCE)),
            "no_common_sequence_regions": int(np.count_nonzero(st == LEAF_NO_COMMON)),
            "boundary_regions": int(np.count_nonzero(st == LEAF_BOUNDARY)),
            "regions_by_first_move": u_counts,
            "eps_histogram": hist,
            "eps_max": float(np.max(eps)) if eps.size else None,
            "param_names": self.param_names,
            "param_units": self.param_units,
            "box_lo": self.box_lo.tolist(),
            "box_hi": self.box_hi.tolist(),
            "coordinates": (None if self.coordinates is None else
                            {"axis": self.coordinates.axis, "name": self.coordinates.name,
                             "unit": self.coordinates.unit, "description": self.coordinates.description,
                             "knots": int(self.coordinates.values.size),
                             "partition_box": [v.tolist() for v in self.partition_box]}),
            "levels": self.levels,
            "horizon": self.horizon,
            "problem_hash": self.problem_hash,
            "settings_hash": self.settings_hash,
            "settings": self.settings,
            "build_time_s": self.stats.get("build_time_s"),
            "stats": self.stats,
            "checksum": self.checksum,
            "schema_version": self.header["schema_version"],
        }

    # ------------------------------------------------------------------ I/O
    def _header_bytes(self) -> bytes:
        return canonical_json_preserving(self.header).encode("utf-8")

    def save(self, path: str | os.PathLike) -> Path:
        """Write the artifact atomically (temporary file + rename); returns the path."""
        path = Path(path)
        header_bytes = self._header_bytes()
        payload = dict(self._arrays)
        payload["header"] = np.frombuffer(header_bytes, dtype=np.uint8)
        payload["checksum"] = np.frombuffer(_checksum(header_bytes, self._arrays).encode("ascii"),
                                            dtype=np.uint8)
        atomic_savez(path, payload)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "TreeArtifact":
        """Read and verify an artifact; raises :class:`ArtifactError` with the reason."""
        src = str(path)
        data = read_npz(path, required=tuple(_ARRAYS) + ("header", "checksum"))
        header_bytes = data.pop("header")
        if header_bytes.dtype != np.uint8 or header_bytes.ndim != 1:
            raise ArtifactError(f"{src}: 'header' must be a 1-D uint8 array")
        checksum = data.pop("checksum")
        header_bytes = header_bytes.tobytes()
        try:
            header = json.loads(header_bytes.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ArtifactError(f"{src}: header is not valid JSON ({exc})") from None
        except RecursionError:
            raise ArtifactError(f"{src}: header JSON nests too deeply (more than "
                                f"{MAX_HEADER_DEPTH} levels allowed)") from None
        if not isinstance(header, dict):
            raise ArtifactError(f"{src}: header is not a JSON object")
        if header.get("schema") != SCHEMA:
            raise ArtifactError(f"{src}: not a {SCHEMA} artifact (schema {header.get('schema')!r})")
        if header.get("schema_version") not in READABLE_VERSIONS:
            raise ArtifactError(f"{src}: schema version {header.get('schema_version')!r} not supported "
                                f"(this runtime reads versions {', '.join(map(str, READABLE_VERSIONS))})")
        expected = _checksum(header_bytes, data)
        got = checksum.tobytes().decode("ascii", errors="replace") if checksum.dtype == np.uint8 else "?"
        if got != expected:
            raise ArtifactError(f"{src}: checksum mismatch (stored {got[:16]}..., computed "
                                f"{expected[:16]}...): the file is corrupt or was modified")
        return cls(data, header, source=src)

    def __repr__(self) -> str:
        return (f"TreeArtifact({self._source!r}, regions={self.n_leaves}, depth={self.depth}, "
                f"dims={self.param_names})")


def canonical_json_preserving(obj: Any) -> str:
    """Deterministic JSON (sorted keys) that keeps ints as ints (for headers)."""
    return json.dumps(jsonable(obj, keep_nan=True), sort_keys=True, separators=(",", ":"), ensure_ascii=True,
                      allow_nan=True)


# --------------------------------------------------------------------------- npz helpers
def atomic_savez(path: Path, payload: Mapping[str, np.ndarray], compress: bool = True) -> None:
    """np.savez(_compressed) to ``path`` via a temporary file in the same directory + rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            (np.savez_compressed if compress else np.savez)(fh, **payload)
            fh.flush()
            os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the usual file mode
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def read_npz(path: str | os.PathLike, required: Sequence[str] = ()) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` (no pickle), with clear ArtifactErrors for bad files."""
    src = str(path)
    p = Path(path)
    if not p.exists():
        raise ArtifactError(f"{src}: no such file")
    if not p.is_file():
        raise ArtifactError(f"{src}: not a regular file")
    try:
        with open(p, "rb") as fh:
            magic = fh.read(4)
    except OSError as exc:
        raise ArtifactError(f"{src}: cannot read ({exc.strerror})") from None
    if magic != b"PK\x03\x04":
        raise ArtifactError(f"{src}: not an npz archive" + (" (empty file)" if not magic else ""))
    out: dict[str, np.ndarray] = {}
    try:
        with np.load(p, allow_pickle=False) as npz:
            for name in npz.files:
                out[name] = npz[name]
    except ValueError as exc:
        if "pickle" in str(exc).lower():
            raise ArtifactError(f"{src}: contains pickled objects (refused)") from None
        raise ArtifactError(f"{src}: truncated or corrupt npz archive ({exc})") from None
    except Exception as exc:  # zipfile.BadZipFile, zlib.error, EOFError, CRC errors
        raise ArtifactError(f"{src}: truncated or corrupt npz archive ({type(exc).__name__}: {exc})") from None
    missing = [k for k in required if k not in out]
    if missing:
        raise ArtifactError(f"{src}: missing array(s) {', '.join(missing)}")
    return out
