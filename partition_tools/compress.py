"""Compression of a tree artifact: merge sibling subtrees the runtime cannot tell apart.

The runtime reads three things from a leaf: the first move ``leaf_u`` (the valve
command), ``leaf_feasible`` (RUN or INFEASIBLE mode, and the infeasible
action) and whether it is a boundary leaf (``leaf_status`` :data:`LEAF_BOUNDARY`:
the constraint recovery outside [y_min, y_max]). :func:`compress_tree` collapses
every subtree whose leaves all carry the same key ``(leaf_u, leaf_feasible,
boundary)`` into one leaf, bottom-up: two sibling leaves with equal keys become
one leaf, which may then merge with its own sibling, and so on until no merge
applies (the fixpoint of pairwise sibling merging is exactly "a subtree
collapses iff all of its leaves share the key"). Infeasible leaves therefore
merge only with infeasible leaves with the same stored move, feasible only with
feasible, boundary only with boundary.

Guarantee: for every point x (clamped into X like the evaluator does),
``compressed.leaf_u[compressed.evaluate(x)]``, ``leaf_feasible`` and the boundary
flag equal the uncompressed tree's, bit for bit: a merged leaf's box is the union of the
boxes it replaces, and the surviving split nodes keep their dimension,
threshold and order. Depth never increases; the box X, levels, horizon,
problem and settings hashes are unchanged (the tree still matches its config).

The merged leaf's record (``leaf_sequence``, ``leaf_eps``, ``leaf_tolerance``,
``leaf_status``) is copied from one *representative* of the merged leaves:
the one with the worst status (``above_tolerance`` before ``ok`` for feasible
leaves that are not boundary leaves, ``infeasible`` before ``no_common_sequence``
for infeasible ones; boundary leaves merge only among themselves),
among those the largest ``leaf_eps`` (NaN counts lowest), and on a tie the
leftmost (lowest original leaf index). So a merged leaf is ``ok`` only if all
its parts were, and its eps is the largest eps among the parts with that
status. The representative's sequence after the first move is *not* certified
on the merged box (only each part's own sequence was, on the part's V_0):
what a compressed tree certifies is the first move and the feasible flag.
:func:`partition_tools.validate.check_leaves` refuses compressed trees for
that reason; :func:`partition_tools.validate.validate_tree`'s first-move
statistics are unchanged by compression, its K_0 statistics (feasible
fraction, errors) describe the representative sequences.

Header: the build's ``stats`` are kept, ``regions`` / ``regions_ok`` / ``nodes``
are updated, and ``stats["compressed"]`` records the compression (the input's
checksum, region / node / depth counts before and after, the merge key and
the representative rule). Everything else in the header is unchanged.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from runtime.tree import (LEAF_ABOVE_TOLERANCE, LEAF_BOUNDARY, LEAF_INFEASIBLE, LEAF_NO_COMMON, LEAF_OK,
                          TreeArtifact)

__all__ = ["CompressionStats", "compress_tree", "compress", "is_compressed", "MERGE_KEY",
           "REPRESENTATIVE_RULE"]

#: What two leaves must share to be merged (recorded in the header).
MERGE_KEY = "leaf_u, leaf_feasible and leaf_status == boundary"
#: How the merged leaf's record is chosen (recorded in the header).
REPRESENTATIVE_RULE = "worst status, then largest leaf_eps, then lowest leaf index"

#: status -> rank; higher is worse (only compared among leaves with the same feasible flag)
_STATUS_RANK = {LEAF_OK: 0, LEAF_ABOVE_TOLERANCE: 1, LEAF_BOUNDARY: 2, LEAF_NO_COMMON: 0, LEAF_INFEASIBLE: 1}


@dataclass(frozen=True)
class CompressionStats:
    """Counts before and after :func:`compress`."""

    regions_before: int
    regions_after: int
    nodes_before: int
    nodes_after: int
    depth_before: int
    depth_after: int
    feasible_regions_before: int
    feasible_regions_after: int
    from_checksum: str
    checksum: str

    @property
    def merged(self) -> int:
        """Regions removed."""
        return self.regions_before - self.regions_after

    @property
    def ratio(self) -> float:
        """regions_after / regions_before."""
        return self.regions_after / self.regions_before

    def as_dict(self) -> dict[str, int | str]:
        """The counts and checksums as a plain dict (the tree's ``stats['compressed']``)."""
        return {"regions_before": self.regions_before, "regions_after": self.regions_after,
                "nodes_before": self.nodes_before, "nodes_after": self.nodes_after,
                "depth_before": self.depth_before, "depth_after": self.depth_after,
                "feasible_regions_before": self.feasible_regions_before,
                "feasible_regions_after": self.feasible_regions_after,
                "from_checksum": self.from_checksum, "checksum": self.checksum}


def is_compressed(tree: TreeArtifact) -> bool:
    """Whether the artifact was written by :func:`compress_tree`."""
    return isinstance(tree.stats.get("compressed"), dict)


def _rank(tree: TreeArtifact) -> tuple[list[int], list[float]]:
    """Per leaf: status rank and eps (NaN -> -inf) for choosing the representative."""
    rank = [_STATUS_RANK[int(s)] for s in tree.leaf_status.tolist()]
    eps = [(-np.inf if not np.isfinite(e) else float(e)) for e in tree.leaf_eps.tolist()]
    return rank, eps


#: (first move, feasible, boundary) common to every leaf below a node, or None
_Key = Optional[tuple[int, bool, bool]]


def _merge_keys(tree: TreeArtifact) -> tuple[list[_Key], list[int]]:
    """Bottom-up (children have larger indices than their parent): ``key[i]`` is the common
    (u, feasible, boundary) of every leaf below node i, or None; ``rep[i]`` its representative leaf."""
    m = tree.n_nodes
    dim = tree.split_dim.tolist()
    lft = tree.left.tolist()
    rgt = tree.right.tolist()
    u = tree.leaf_u.tolist()
    feas = tree.leaf_feasible.tolist()
    bnd = (tree.leaf_status == LEAF_BOUNDARY).tolist()
    rank, eps = _rank(tree)
    key: list[_Key] = [None] * m
    rep = [-1] * m
    for i in range(m - 1, -1, -1):
        if dim[i] < 0:
            leaf = lft[i]
            key[i] = (u[leaf], feas[leaf], bnd[leaf])
            rep[i] = leaf
            continue
        a, b = lft[i], rgt[i]
        if key[a] is not None and key[a] == key[b]:
            key[i] = key[a]
            ra, rb = rep[a], rep[b]
            # worst status, then largest eps, then the lower leaf index
            rep[i] = ra if (rank[ra], eps[ra], -ra) >= (rank[rb], eps[rb], -rb) else rb
    return key, rep


def _kept_nodes(tree: TreeArtifact, key: list[_Key]) -> tuple[list[int], list[bool]]:
    """Nodes reachable without passing a collapsed node (in their old order) and the collapse flags."""
    m = tree.n_nodes
    lft = tree.left.tolist()
    rgt = tree.right.tolist()
    keep = [False] * m
    collapsed = [False] * m
    stack = [0]
    while stack:
        i = stack.pop()
        keep[i] = True
        if key[i] is not None:
            collapsed[i] = True
        else:
            stack.append(lft[i])
            stack.append(rgt[i])
    return [i for i in range(m) if keep[i]], collapsed


def _renumber(tree: TreeArtifact, old_nodes: list[int], collapsed: list[bool],
              rep: list[int]) -> dict[str, np.ndarray]:
    """The arrays of the compressed tree; new leaves numbered in node order."""
    new_id = {old: k for k, old in enumerate(old_nodes)}
    M = len(old_nodes)
    split_dim = np.empty(M, np.int8)
    split_value = np.zeros(M, np.float64)
    left = np.empty(M, np.int32)
    right = np.empty(M, np.int32)
    leaf_src: list[int] = []
    dim, lft, rgt, sv = tree.split_dim, tree.left, tree.right, tree.split_value
    for k, old in enumerate(old_nodes):
        if collapsed[old]:
            split_dim[k] = -1
            left[k] = len(leaf_src)
            right[k] = -1
            leaf_src.append(rep[old])   # split_value stays 0 at a leaf (as built trees store)
        else:
            split_dim[k] = dim[old]
            split_value[k] = sv[old]
            left[k] = new_id[int(lft[old])]
            right[k] = new_id[int(rgt[old])]
    src = np.asarray(leaf_src, dtype=np.int64)
    return {"split_dim": split_dim, "split_value": split_value, "left": left, "right": right,
            "box_lo": tree.box_lo, "box_hi": tree.box_hi,
            "leaf_u": tree.leaf_u[src], "leaf_sequence": tree.leaf_sequence[src],
            "leaf_eps": tree.leaf_eps[src], "leaf_tolerance": tree.leaf_tolerance[src],
            "leaf_status": tree.leaf_status[src], "leaf_feasible": tree.leaf_feasible[src]}


def _depth(arrays: dict[str, np.ndarray]) -> int:
    """Depth of the tree given by the node arrays (children after their parent)."""
    split_dim, left, right = arrays["split_dim"], arrays["left"], arrays["right"]
    depth = [0] * split_dim.size
    for k in range(split_dim.size):
        if split_dim[k] >= 0:
            depth[int(left[k])] = depth[int(right[k])] = depth[k] + 1
    return max(depth)


def _compressed_stats(tree: TreeArtifact, arrays: dict[str, np.ndarray]) -> dict:
    """The header's ``stats`` of the compressed tree, with its ``compressed`` record."""
    old_stats = tree.stats
    prev = old_stats.get("compressed") if isinstance(old_stats.get("compressed"), dict) else None
    n_leaves = int(arrays["leaf_u"].size)
    n_nodes = int(arrays["split_dim"].size)
    n_feas = int(np.count_nonzero(arrays["leaf_feasible"]))
    stats = dict(old_stats)
    stats["regions"] = n_leaves
    stats["nodes"] = n_nodes
    stats["regions_ok"] = int(np.count_nonzero(arrays["leaf_status"] == LEAF_OK))
    stats["compressed"] = {
        "from_checksum": tree.checksum,
        # the checksum of the tree as built (differs from from_checksum only when a
        # compressed tree is compressed again)
        "build_checksum": prev["build_checksum"] if prev else tree.checksum,
        "merge_key": MERGE_KEY,
        "representative": REPRESENTATIVE_RULE,
        "regions_before": tree.n_leaves if not prev else prev["regions_before"],
        "nodes_before": tree.n_nodes if not prev else prev["nodes_before"],
        "depth_before": tree.depth if not prev else prev["depth_before"],
        "feasible_regions_before": (int(np.count_nonzero(tree.leaf_feasible)) if not prev
                                    else prev["feasible_regions_before"]),
        "regions": n_leaves,
        "nodes": n_nodes,
        "depth": _depth(arrays),
        "feasible_regions": n_feas,
        "infeasible_regions": n_leaves - n_feas,
    }
    return stats


def compress(tree: TreeArtifact) -> tuple[TreeArtifact, CompressionStats]:
    """The compressed artifact and its :class:`CompressionStats` (see the module docstring).

    Compressing a compressed tree returns it unchanged (idempotent).

    :raises runtime.errors.ArtifactError: if the merged arrays do not form a valid
        artifact (an internal error: the input passed the same checks).
    """
    key, rep = _merge_keys(tree)
    old_nodes, collapsed = _kept_nodes(tree, key)
    if len(old_nodes) == tree.n_nodes and is_compressed(tree):
        return tree, _stats(tree, tree, tree.checksum)  # nothing to merge: idempotent
    arrays = _renumber(tree, old_nodes, collapsed, rep)
    header = dict(tree.header)
    header["stats"] = _compressed_stats(tree, arrays)
    out = TreeArtifact(arrays, header)
    return out, _stats(tree, out, tree.checksum)


def _stats(before: TreeArtifact, after: TreeArtifact, from_checksum: str) -> CompressionStats:
    return CompressionStats(
        regions_before=before.n_leaves, regions_after=after.n_leaves, nodes_before=before.n_nodes,
        nodes_after=after.n_nodes, depth_before=before.depth, depth_after=after.depth,
        feasible_regions_before=int(np.count_nonzero(before.leaf_feasible)),
        feasible_regions_after=int(np.count_nonzero(after.leaf_feasible)),
        from_checksum=from_checksum, checksum=after.checksum)


def compress_tree(tree: TreeArtifact) -> TreeArtifact:
    """The compressed artifact (same first move, feasible flag and boundary flag everywhere; see :func:`compress`)."""
    return compress(tree)[0]
