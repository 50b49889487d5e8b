"""2-D slices of a tree partition (matplotlib, Agg backend).

A slice fixes every parameter but two (``"v=0,r=0.012"`` for the clutch) and
draws the leaves it cuts as rectangles with their edges, coloured by the first
move u; infeasible leaves are grey and cross-hatched, leaves above tolerance
are hatched.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping

import numpy as np

from plant_emulator.physics import FILL, HOLD, VENT
from runtime.tree import LEAF_ABOVE_TOLERANCE, TreeArtifact

from .errors import PartitionToolsError

#: colours of the clutch valve states (others get a colormap)
_LEVEL_COLOURS = {VENT: "#4c72b0", HOLD: "#dddd88", FILL: "#c44e52"}
_LEVEL_NAMES = {VENT: "VENT", HOLD: "HOLD", FILL: "FILL"}


def parse_slice(text: str, names: list[str]) -> dict[str, float]:
    """``"v=0,r=0.012"`` -> {"v": 0.0, "r": 0.012}; names must exist, n-2 of them fixed."""
    fixed: dict[str, float] = {}
    for part in [p.strip() for p in text.split(",") if p.strip()]:
        if "=" not in part:
            raise PartitionToolsError(f"slice: {part!r} is not NAME=VALUE")
        name, value = (s.strip() for s in part.split("=", 1))
        if name not in names:
            raise PartitionToolsError(f"slice: unknown parameter {name!r} (parameters: {', '.join(names)})")
        try:
            fixed[name] = float(value)
        except ValueError:
            raise PartitionToolsError(f"slice: {name}={value!r} is not a number") from None
        if not np.isfinite(fixed[name]):
            raise PartitionToolsError(f"slice: {name} must be finite")
    if len(fixed) != len(names) - 2:
        raise PartitionToolsError(f"slice: fix exactly {len(names) - 2} of {', '.join(names)} "
                                  f"(got {', '.join(fixed) or 'none'})")
    return fixed


def slice_leaves(tree: TreeArtifact, fixed: Mapping[str, float]):
    """Leaves cut by the slice: (leaf indices, lo (k, 2), hi (k, 2), free axis indices)."""
    names = tree.param_names
    free = [i for i, n in enumerate(names) if n not in fixed]
    fix = [(names.index(n), float(v)) for n, v in fixed.items()]
    for i, v in fix:
        if not tree.box_lo[i] <= v <= tree.box_hi[i]:
            raise PartitionToolsError(f"slice: {names[i]}={v} lies outside X "
                                      f"[{tree.box_lo[i]}, {tree.box_hi[i]}]")
    lo, hi = tree.leaf_boxes()
    mask = np.ones(tree.n_leaves, dtype=bool)
    for i, v in fix:  # the evaluator's convention: x <= split goes left
        mask &= ((lo[:, i] < v) | ((lo[:, i] == v) & (v == tree.box_lo[i]))) & (v <= hi[:, i])
    idx = np.flatnonzero(mask)
    return idx, lo[idx][:, free], hi[idx][:, free], free


def plot_slice(tree: TreeArtifact, fixed: Mapping[str, float], out: str | os.PathLike, *,
               title: str | None = None, dpi: int = 150) -> Path:
    """Draw the slice and save it (PNG/SVG/PDF by the suffix of ``out``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Patch, Rectangle

    idx, lo, hi, free = slice_leaves(tree, fixed)
    names, units = tree.param_names, tree.param_units
    cmap = plt.get_cmap("viridis", max(2, len(tree.levels)))
    colours = {u: _LEVEL_COLOURS.get(u, cmap(k)) for k, u in enumerate(tree.levels)}
    fig, ax = plt.subplots(figsize=(8, 6))
    groups: dict[tuple, list] = {}
    for k, leaf in enumerate(idx):
        feas = bool(tree.leaf_feasible[leaf])
        above = int(tree.leaf_status[leaf]) == LEAF_ABOVE_TOLERANCE
        key = (int(tree.leaf_u[leaf]) if feas else None, above)
        groups.setdefault(key, []).append(Rectangle((lo[k, 0], lo[k, 1]), hi[k, 0] - lo[k, 0],
                                                    hi[k, 1] - lo[k, 1]))
    handles = []
    for (u, above), rects in sorted(groups.items(), key=lambda kv: (kv[0][0] is None, kv[0][0] or 0, kv[0][1])):
        face = "#bbbbbb" if u is None else colours[u]
        hatch = "xx" if u is None else ("//" if above else None)
        ax.add_collection(PatchCollection(rects, facecolor=face, edgecolor="k", linewidth=0.3,
                                          hatch=hatch))
        label = ("infeasible" if u is None else f"u={u}" + (f" {_LEVEL_NAMES[u]}" if u in _LEVEL_NAMES
                                                            and set(tree.levels) == set(_LEVEL_NAMES) else "")
                 + (" (above tolerance)" if above else ""))
        handles.append(Patch(facecolor=face, edgecolor="k", hatch=hatch, label=f"{label}: {len(rects)}"))
    a, b = free
    ax.set_xlim(tree.box_lo[a], tree.box_hi[a])
    ax.set_ylim(tree.box_lo[b], tree.box_hi[b])
    ax.set_xlabel(f"{names[a]} [{units[a]}]")
    ax.set_ylabel(f"{names[b]} [{units[b]}]")
    fixed_txt = ", ".join(f"{n}={v:g} {units[names.index(n)]}" for n, v in fixed.items())
    where = f"slice {fixed_txt}" if fixed_txt else "partition"
    ax.set_title(title or f"{where}: {len(idx)} of {tree.n_leaves} regions")
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out
