"""Hashes of the tree artifact: the problem and settings hashes, and the file checksum.

:func:`problem_hash` and :func:`settings_hash` are sha256 of canonical JSON
(:func:`canonical_json`: sorted keys, every number a float) of raw TOML tables, so
``M = 10`` and ``M = 10.0`` hash alike. :func:`artifact_checksum` covers a tree
file's header bytes and every array; :func:`header_json` is the deterministic text
of a header (ints stay ints). numpy, the standard library and :mod:`qempc` only.
"""
from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from typing import Any

import numpy as np

from .jsonsafe import jsonable

__all__ = ["canonical_json", "problem_hash", "settings_hash", "artifact_checksum", "header_json"]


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


def artifact_checksum(header_bytes: bytes, arrays: Mapping[str, np.ndarray]) -> str:
    """Hex sha256 over a tree file's header bytes and every array (name, dtype, shape, data)."""
    h = hashlib.sha256()
    h.update(b"qempc-tree-checksum\n")
    h.update(len(header_bytes).to_bytes(8, "little"))
    h.update(header_bytes)
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"\n{name}|{a.dtype.str}|{a.shape}\n".encode("ascii"))
        h.update(a.tobytes())
    return h.hexdigest()


def header_json(obj: Any) -> str:
    """Deterministic JSON (sorted keys) that keeps ints as ints (for headers)."""
    return json.dumps(jsonable(obj, keep_nan=True), sort_keys=True, separators=(",", ":"), ensure_ascii=True,
                      allow_nan=True)
