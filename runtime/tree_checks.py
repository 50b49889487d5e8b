"""The checks of a tree artifact, one function per kind (:class:`runtime.tree.TreeArtifact` runs them).

Each check raises :class:`~runtime.errors.ArtifactError` with ``"<source>: <reason>"``
for the first problem it finds and returns nothing (or the value it checked).
What the format requires (array dtypes and shapes, header fields, schema and
versions) is given by :mod:`runtime.tree`; these functions only compare.
numpy, the standard library and :mod:`qempc` only.
"""
from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from .coordinates import AxisOffset
from .errors import ArtifactError

__all__ = ["MAX_HEADER_DEPTH", "check_nesting", "check_schema", "check_checksum", "checked_arrays",
           "check_required", "check_header_types", "check_shapes", "check_names", "check_box",
           "read_coordinates", "check_split_dims", "check_children", "check_leaf_nodes", "check_parents",
           "check_levels", "check_moves", "check_statuses", "check_splits_inside"]

#: Deepest nesting of lists/objects accepted in a header (the real ones nest 4 levels).
MAX_HEADER_DEPTH = 32


def _fail(source: str, msg: str) -> ArtifactError:
    return ArtifactError(f"{source}: {msg}")


# --------------------------------------------------------------------------- header
def check_nesting(obj: Any, source: str) -> None:
    """``obj`` nests lists/dicts at most :data:`MAX_HEADER_DEPTH` deep (iterative).

    :raises ArtifactError: if ``obj`` nests deeper.
    """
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
            raise _fail(source, f"header nests deeper than {MAX_HEADER_DEPTH} levels")
        stack.extend((c, depth + 1) for c in children)


def check_schema(header: Mapping[str, Any], source: str, schema: str, versions: Sequence[int]) -> None:
    """The header names ``schema`` and one of the readable ``versions``.

    :raises ArtifactError: for another schema or an unreadable version.
    """
    if header.get("schema") != schema:
        raise _fail(source, f"not a {schema} artifact (schema {header.get('schema')!r})")
    if header.get("schema_version") not in versions:
        raise _fail(source, f"schema version {header.get('schema_version')!r} not supported "
                            f"(this runtime reads versions {', '.join(map(str, versions))})")


def check_checksum(stored: np.ndarray, expected: str, source: str) -> None:
    """The stored checksum array (hex ASCII) equals ``expected``.

    :raises ArtifactError: if the checksums differ (a corrupt or modified file).
    """
    got = stored.tobytes().decode("ascii", errors="replace") if stored.dtype == np.uint8 else "?"
    if got != expected:
        raise _fail(source, f"checksum mismatch (stored {got[:16]}..., computed "
                            f"{expected[:16]}...): the file is corrupt or was modified")


def check_required(h: Mapping[str, Any], keys: Sequence[str], source: str) -> None:
    """Every field of ``keys`` is in the header.

    :raises ArtifactError: naming the first missing field.
    """
    for key in keys:
        if key not in h:
            raise _fail(source, f"header field {key!r} missing")


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _describe(v: Any) -> str:
    text = json.dumps(v) if isinstance(v, (str, int, float, bool, type(None))) else type(v).__name__
    return text if len(text) <= 40 else text[:37] + "..."


def _type_errors(h: Mapping[str, Any]) -> list[tuple[str, str, bool]]:
    """(field, expected, ok) of every typed header field, in the order they are checked."""
    def strings(v: Any) -> bool:
        return isinstance(v, list) and all(isinstance(x, str) for x in v)

    levels = h["levels"]
    return [("schema", "a string", isinstance(h["schema"], str)),
            ("schema_version", "an integer", _is_int(h["schema_version"])),
            ("param_names", "a list of strings", strings(h["param_names"])),
            ("param_units", "a list of strings", strings(h["param_units"])),
            ("levels", "a non-empty list of integers",
             isinstance(levels, list) and bool(levels) and all(_is_int(x) for x in levels)),
            ("no_move", "an integer", _is_int(h["no_move"])),
            ("horizon", "an integer >= 1", _is_int(h["horizon"]) and h["horizon"] >= 1),
            ("problem_hash", "a string (hex sha256)", isinstance(h["problem_hash"], str)),
            ("settings_hash", "a string (hex sha256)", isinstance(h["settings_hash"], str))]


def check_header_types(h: Mapping[str, Any], source: str) -> None:
    """Every header field has its type (the first wrong one is named).

    :raises ArtifactError: naming the first field of a wrong type.
    """
    checks = _type_errors(h) + [(key, "a JSON object", isinstance(h[key], dict))
                                for key in ("settings", "problem", "stats") if key in h]
    for key, expected, ok in checks:
        if not ok:
            raise _fail(source, f"header field {key!r}: expected {expected}, got {_describe(h[key])}")


# --------------------------------------------------------------------------- arrays
def checked_arrays(arrays: Mapping[str, np.ndarray], dtypes: Mapping[str, np.dtype],
                   source: str) -> dict[str, np.ndarray]:
    """Read-only C-contiguous copies of the arrays named in ``dtypes``, each of its dtype.

    :raises ArtifactError: for a missing array or one of another dtype.
    """
    out: dict[str, np.ndarray] = {}
    for name, dtype in dtypes.items():
        if name not in arrays:
            raise _fail(source, f"missing array {name!r}")
        a = np.asarray(arrays[name])
        if a.dtype != dtype:
            raise _fail(source, f"array {name!r} has dtype {a.dtype}, expected {dtype}")
        a = np.array(a, dtype=dtype, order="C", copy=True)
        a.setflags(write=False)
        out[name] = a
    return out


def check_shapes(arrays: Mapping[str, np.ndarray], kinds: Mapping[str, str], horizon: int,
                 source: str) -> tuple[int, int, int]:
    """Every array has the shape of its kind (``nodes``, ``leaves``, ``dims``, ``leaves x horizon``);
    returns (nodes m, leaves L, dimension n).

    :raises ArtifactError: for an empty kind or an array of another shape.
    """
    def length(name: str) -> int:
        a = arrays[name]
        return a.shape[0] if a.ndim == 1 else -1

    m, L, n, N = length("split_dim"), length("leaf_u"), length("box_lo"), int(horizon)
    if m < 1 or L < 1 or n < 1 or N < 1:
        raise _fail(source, f"bad shapes: split_dim {arrays['split_dim'].shape}, leaf_u {arrays['leaf_u'].shape}, "
                            f"box_lo {arrays['box_lo'].shape}, horizon {N}")
    expect = {"nodes": (m,), "leaves": (L,), "dims": (n,), "leaves x horizon": (L, N)}
    for name, kind in kinds.items():
        shape = arrays[name].shape
        if shape != expect[kind]:
            raise _fail(source, f"array {name!r} has shape {shape}, expected {expect[kind]} ({kind})")
    return m, L, n


def check_names(h: Mapping[str, Any], n: int, source: str) -> None:
    """One parameter name and unit per dimension of the box.

    :raises ArtifactError: if the names or units do not match the dimension.
    """
    if len(h["param_names"]) != n or len(h["param_units"]) != n:
        raise _fail(source, f"header has {len(h['param_names'])} parameter names and "
                            f"{len(h['param_units'])} units for a {n}-D box")


def check_box(lo: np.ndarray, hi: np.ndarray, source: str) -> None:
    """The box X is finite and not empty.

    :raises ArtifactError: if the box is empty or not finite.
    """
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
        raise _fail(source, f"box X is empty or not finite: lo={lo.tolist()}, hi={hi.tolist()}")


def read_coordinates(h: Mapping[str, Any], lo: np.ndarray, hi: np.ndarray, source: str) -> AxisOffset | None:
    """The header's ``coordinates`` (None without), checked against the version and the box X.

    :raises ArtifactError: for coordinates before schema version 3, a name clash, or a map that
        :meth:`AxisOffset.from_header` refuses, that is not finite over the box or that fails
        :meth:`AxisOffset.check_shape` (outside the box, a sawtooth, too steep).
    """
    entry = h.get("coordinates")
    if entry is None:
        return None
    if h["schema_version"] < 3:
        raise _fail(source, f"header field 'coordinates' needs schema version 3, the header says "
                            f"{h['schema_version']}")
    coords = AxisOffset.from_header(entry, lo.shape[0], source)
    others = [nm for k, nm in enumerate(h["param_names"]) if k != coords.axis]
    if coords.name in others:
        raise _fail(source, f"coordinates name {coords.name!r} is also the name of another parameter")
    try:
        coords.check_box(lo, hi)
        coords.check_shape(lo, hi)
    except ValueError as exc:
        raise _fail(source, f"coordinates: {exc}") from exc
    return coords


# --------------------------------------------------------------------------- tree structure
def check_split_dims(d: np.ndarray, n: int, source: str) -> None:
    """Split dimensions in [-1, n - 1] (-1: a leaf).

    :raises ArtifactError: naming the first node out of range.
    """
    bad = (d < -1) | (d >= n)
    if np.any(bad):
        raise _fail(source, f"split_dim out of range [-1, {n - 1}] at node {int(np.argmax(bad))}")


def check_children(internal: np.ndarray, left: np.ndarray, right: np.ndarray, split_value: np.ndarray,
                   source: str) -> None:
    """Children of an internal node come after it and exist; its split value is finite.

    :raises ArtifactError: for children out of order or range, or a non-finite split value.
    """
    m = left.shape[0]
    idx = np.arange(m)
    bad = internal & ((left <= idx) | (left >= m) | (right <= idx) | (right >= m))
    if np.any(bad):
        i = int(np.argmax(bad))
        raise _fail(source, f"node {i}: children ({left[i]}, {right[i]}) must lie in ({i}, {m}) "
                            "(children after their parent, no cycles)")
    if not np.all(np.isfinite(split_value[internal])):
        raise _fail(source, "split_value is not finite at some internal node")


def check_leaf_nodes(leaf: np.ndarray, left: np.ndarray, right: np.ndarray, n_leaves: int, source: str) -> None:
    """One leaf node per leaf record, mapped one to one (``left``), with ``right == -1``.

    :raises ArtifactError: if leaf nodes and leaf records do not map one to one.
    """
    if np.count_nonzero(leaf) != n_leaves:
        raise _fail(source, f"{np.count_nonzero(leaf)} leaf nodes but {n_leaves} leaf records")
    leaf_ix = left[leaf]
    if leaf_ix.size and (leaf_ix.min() < 0 or leaf_ix.max() >= n_leaves
                         or np.unique(leaf_ix).size != n_leaves):
        raise _fail(source, "leaf indices are out of range or not a one-to-one mapping of leaf records")
    if np.any(right[leaf] != -1):
        raise _fail(source, "leaf nodes must have right == -1")


def check_parents(internal: np.ndarray, left: np.ndarray, right: np.ndarray, source: str) -> None:
    """Every node but the root has exactly one parent, the root none.

    :raises ArtifactError: naming a node with another number of parents.
    """
    parents = np.bincount(np.concatenate([left[internal], right[internal]]), minlength=left.shape[0])
    if parents[0] != 0 or np.any(parents[1:] != 1):
        i = int(np.argmax(np.r_[parents[0] != 0, parents[1:] != 1]))
        raise _fail(source, f"node {i} is referenced by {parents[i]} parents (must be a tree rooted at 0)")


def check_splits_inside(split_dim: np.ndarray, split_value: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                        source: str) -> None:
    """Every split lies strictly inside its node's box (``lo``, ``hi``: the node boxes).

    :raises ArtifactError: naming the first split outside its node's box.
    """
    d = split_dim.astype(np.int64)
    at = np.flatnonzero(d >= 0)
    v = split_value[at]
    outside = ~((lo[at, d[at]] < v) & (v < hi[at, d[at]]))
    if np.any(outside):
        i = int(at[np.argmax(outside)])
        raise _fail(source, f"node {i}: split value {split_value[i]!r} of dimension {d[i]} is not strictly "
                            f"inside the node's box ({lo[i, d[i]]!r}, {hi[i, d[i]]!r})")


# --------------------------------------------------------------------------- leaf records
def check_levels(levels: list[int], no_move: Any, expected_no_move: int, source: str) -> None:
    """Distinct int8 levels and the ``no_move`` value that goes with them.

    :raises ArtifactError: for levels that are not distinct int8 values or a wrong ``no_move``.
    """
    if not levels or len(set(levels)) != len(levels) or any(not -128 <= v <= 127 for v in levels):
        raise _fail(source, f"levels {levels} must be distinct int8 values")
    if no_move != expected_no_move:
        raise _fail(source, f"no_move {no_move!r} is not {expected_no_move} for levels {levels}")


def check_moves(sequence: np.ndarray, leaf_u: np.ndarray, feasible: np.ndarray, levels: list[int],
                no_move: int, source: str) -> None:
    """Leaf moves are levels (or ``no_move``), feasible leaves have moves, ``leaf_u`` is the first.

    :raises ArtifactError: for moves outside the levels, a feasible leaf without a move, or a ``leaf_u``
        that is not the first move.
    """
    if not np.all(np.isin(sequence, np.array(levels + [no_move], dtype=np.int64))):
        raise _fail(source, f"leaf moves outside the levels {levels}")
    if not np.all(np.isin(sequence[feasible], np.array(levels, dtype=np.int64))):
        raise _fail(source, "a feasible leaf has no control move")
    if np.any(leaf_u != sequence[:, 0]):
        raise _fail(source, "leaf_u differs from the first move of leaf_sequence")


def check_statuses(status: np.ndarray, feasible: np.ndarray, top: int, expected_feasible: np.ndarray,
                   source: str) -> None:
    """Statuses in 0..``top`` and ``leaf_feasible`` as they imply (``expected_feasible``).

    :raises ArtifactError: for a status out of range or a ``leaf_feasible`` that disagrees.
    """
    if np.any((status < 0) | (status > top)):
        raise _fail(source, f"leaf_status outside 0..{top}")
    if np.any(feasible != expected_feasible):
        raise _fail(source, "leaf_feasible disagrees with leaf_status")
