"""A tree artifact verified against the problem configuration.

:func:`load_tree` loads an artifact (:meth:`runtime.tree.TreeArtifact.load`:
schema, checksum, shapes) and refuses one of another problem with an
``ArtifactMismatch`` that says, key by key, what differs.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from .errors import ArtifactMismatch
from .hashing import problem_hash
from .signing import TrustedKeys
from .tree import TreeArtifact

__all__ = ["load_tree"]


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b or a == b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return float(a) == float(b) or (math.isnan(float(a)) and math.isnan(float(b)))
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def _table_diff(built: Any, configured: dict, table: str, limit: int = 8) -> list[str]:
    """Human-readable differences of one table (tree header vs configuration)."""
    if not isinstance(built, dict):
        return []
    out = []
    for key in sorted(set(built) | set(configured)):
        if key not in configured:
            out.append(f"[{table}] {key}: tree has {built[key]!r}, the config has no such key")
        elif key not in built:
            out.append(f"[{table}] {key}: config has {configured[key]!r}, the tree has no such key")
        elif not _same(built[key], configured[key]):
            out.append(f"[{table}] {key}: tree {built[key]!r} != config {configured[key]!r}")
    if len(out) > limit:
        out = out[:limit] + [f"... and {len(out) - limit} more"]
    return out


def reduced_problem_hash(plant: dict, table: dict, tree: TreeArtifact, source: str) -> str:
    """The problem hash a trajectory problem's tree must have: ``table`` (its ``[problem]``) with
    the tree's ``preview`` (linear or step) and ``preview_samples``.

    :raises ArtifactMismatch: a tree without a linear or step preview.
    """
    definition = tree.header.get("problem") or {}
    tree_table = definition.get("problem") if isinstance(definition, dict) else None
    shape = tree_table.get("preview") if isinstance(tree_table, dict) else None
    if shape not in ("linear", "step"):
        raise ArtifactMismatch(f"{source} previews the trajectory; its tree is the tree of the same problem "
                               f"with preview = \"linear\" or \"step\" (x~ = [e, v, p_A, r, dr]), this tree "
                               f"has preview = {shape!r}")
    reduced = dict(table)
    reduced["preview"] = shape
    reduced["preview_samples"] = tree_table.get("preview_samples")
    return problem_hash(plant, reduced)


def _reduction(path: str | Path, tree: TreeArtifact, problem: Any) -> tuple[str, tuple]:
    """(problem hash, box) a trajectory problem's tree must have (:func:`reduced_problem_hash`; the
    box's first 5 entries)."""
    expected = reduced_problem_hash(problem.plant, problem.problem, tree, f"{path}: {problem.source}")
    return expected, (problem.box_lo[:5], problem.box_hi[:5])


def load_tree(path: str | Path, problem: Any, trusted: TrustedKeys | None = None) -> TreeArtifact:
    """Load a tree artifact and verify it belongs to ``problem`` (a ``ProblemConfig``).

    Checks (through ``TreeArtifact.load`` / ``check_matches``): schema,
    checksum, shapes, with ``trusted`` keys the signature; problem hash of the raw
    ``[plant]`` + ``[problem]`` tables, box X, levels and horizon.

    A problem with a trajectory preview (``preview = "trajectory"``, x~ of 4 + N) takes the tree of
    its reduction to a linear or step preview: the same tables with the tree's ``preview`` and
    ``preview_samples`` L (x~ = [e, v, p_A, r, dr_L]; :func:`_reduction`).

    :raises ArtifactMismatch: if the tree belongs to another problem; the message says what
        differs (key by key when the tree header records its problem definition).
    :raises SignatureError: with ``trusted``: unsigned, untrusted signer or forged.
    :raises ArtifactError: if the file cannot be read or fails a check (:meth:`TreeArtifact.load`).
    """
    tree = TreeArtifact.load(path, trusted)
    expected, box = problem.problem_hash(), (problem.box_lo, problem.box_hi)
    if getattr(problem, "trajectory", False):
        expected, box = _reduction(path, tree, problem)
    horizon = problem.problem.get("horizon")
    try:
        tree.check_matches(problem_hash=expected, box=box, levels=problem.levels,
                           horizon=int(horizon) if isinstance(horizon, int) else None)
    except ArtifactMismatch as exc:
        details = []
        definition = tree.header.get("problem") or {}
        if isinstance(definition, dict):
            details += _table_diff(definition.get("plant"), problem.plant, "plant")
            details += _table_diff(definition.get("problem"), problem.problem, "problem")
        msg = f"{path}: tree does not match {problem.source}: {exc}"
        if details:
            msg += "; differences: " + "; ".join(details)
        raise ArtifactMismatch(msg) from exc
    return tree
