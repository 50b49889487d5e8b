"""The offline view of a tree artifact: what ``qempc-partition inspect --json`` prints.

:func:`tree_summary` describes a :class:`runtime.tree.TreeArtifact` in plain JSON values:
region counts by status and first move, depth, the eps histogram, the box, the
coordinates, levels, horizon, hashes, settings and build statistics.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from runtime.tree import LEAF_ABOVE_TOLERANCE, LEAF_BOUNDARY, LEAF_NO_COMMON, LEAF_OK, TreeArtifact

__all__ = ["tree_summary", "EPS_EDGES"]

#: Bin edges of the histogram of the feasible leaves' eps_0.
EPS_EDGES = (0.0, 1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2, 2e-2, 5e-2, 0.1, math.inf)


def _eps_histogram(eps: np.ndarray) -> list[dict[str, Any]]:
    """Counts of the finite ``eps`` per bin of :data:`EPS_EDGES` (``hi`` None: no upper end)."""
    edges = list(EPS_EDGES)
    counts, _ = np.histogram(eps[np.isfinite(eps)], bins=np.array(edges))
    return [{"lo": edges[k], "hi": (edges[k + 1] if math.isfinite(edges[k + 1]) else None),
             "count": int(counts[k])} for k in range(len(counts))]


def _regions(tree: TreeArtifact) -> dict[str, Any]:
    """Region counts: by feasibility, by status and by first move."""
    st, feas = tree.leaf_status, tree.leaf_feasible
    return {
        "regions": tree.n_leaves,
        "nodes": tree.n_nodes,
        "depth": tree.depth,
        "mean_leaf_depth": float(np.mean(tree.leaf_depth)),
        "feasible_regions": int(np.count_nonzero(feas)),
        "infeasible_regions": int(np.count_nonzero(~feas)),
        "within_tolerance_regions": int(np.count_nonzero(st == LEAF_OK)),
        "above_tolerance_regions": int(np.count_nonzero(st == LEAF_ABOVE_TOLERANCE)),
        "no_common_sequence_regions": int(np.count_nonzero(st == LEAF_NO_COMMON)),
        "boundary_regions": int(np.count_nonzero(st == LEAF_BOUNDARY)),
        "regions_by_first_move": {str(int(u)): int(np.count_nonzero(tree.leaf_u[feas] == u)) for u in tree.levels},
    }


def _coordinates(tree: TreeArtifact) -> dict[str, Any] | None:
    """The partition coordinates (None: the splits are in x)."""
    c = tree.coordinates
    if c is None:
        return None
    return {"axis": c.axis, "name": c.name, "unit": c.unit, "description": c.description,
            "knots": int(c.values.size), "partition_box": [v.tolist() for v in tree.partition_box]}


def tree_summary(tree: TreeArtifact) -> dict[str, Any]:
    """Plain-JSON description of ``tree`` (what ``qempc-partition inspect --json`` prints)."""
    eps = tree.leaf_eps[tree.leaf_feasible]
    return {
        **_regions(tree),
        "eps_histogram": _eps_histogram(eps),
        "eps_max": float(np.max(eps)) if eps.size else None,
        "param_names": tree.param_names,
        "param_units": tree.param_units,
        "box_lo": tree.box_lo.tolist(),
        "box_hi": tree.box_hi.tolist(),
        "coordinates": _coordinates(tree),
        "levels": tree.levels,
        "horizon": tree.horizon,
        "problem_hash": tree.problem_hash,
        "settings_hash": tree.settings_hash,
        "settings": tree.settings,
        "build_time_s": tree.stats.get("build_time_s"),
        "stats": tree.stats,
        "checksum": tree.checksum,
        "schema_version": tree.header["schema_version"],
    }
