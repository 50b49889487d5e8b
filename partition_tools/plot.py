"""2-D slices of a tree partition (matplotlib, Agg backend): the first move and the error J - V*.

A slice fixes every parameter but two (``"v=0,r=0.012"`` for the clutch, SI
units as the tree stores them) and draws one of the two pictures an MPT3 user
looks at first:

* :func:`first_move_figure` (``qempc-partition plot --show first-move``): the
  leaves the slice cuts as rectangles with their edges, coloured by the first
  move u, a colour per valve state with a legend by name (VENT / HOLD / FILL,
  the DBC's names via :class:`runtime.contract.Valve`, for a tree with the
  clutch's levels; ``u=<value>`` otherwise); infeasible leaves grey and
  cross-hatched, leaves above tolerance hatched (//), boundary leaves dotted (..);
* :func:`error_figure` (``--show error``): seeded uniform samples of the slice
  (:func:`slice_errors`), the exact problem P2 solved at each with the
  partition tools' solver (:func:`partition_tools.solver.solve_points`), the
  error J(K_0, x) - V*(x) of the sample's leaf sequence K_0 coloured on a log10
  scale; samples in infeasible leaves, samples where K_0 violates a constraint
  and samples where P2 itself is infeasible are marked apart.

The axes are in display units (:data:`DISPLAY_UNITS`: m -> mm, m/s -> mm/s,
Pa -> bar; others as stored) and labelled with them; the tree stays in SI.
Slices are in the tree's partition coordinates (``tree.partition_names``: for a
tree built with ``[builder] coordinates = "holding_pressure"``, ``dp_A`` instead of
``p_A``), where its leaves are boxes.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Iterable, Mapping, Optional

import numpy as np

from runtime.contract import Valve
from runtime.tree import LEAF_ABOVE_TOLERANCE, LEAF_BOUNDARY, TreeArtifact

from .errors import PartitionToolsError

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from .build_config import BuildConfig

__all__ = ["parse_slice", "slice_leaves", "plot_slice", "first_move_figure", "SliceErrors", "slice_errors",
           "error_figure", "plot_error", "tree_config", "display_unit", "level_names", "DISPLAY_UNITS",
           "SHOW", "ERROR_FLOOR", "save_figure"]

#: SI unit of a parameter -> (display unit, factor): the axes of the slice plots.
DISPLAY_UNITS: dict[str, tuple[str, float]] = {"m": ("mm", 1e3), "m/s": ("mm/s", 1e3), "Pa": ("bar", 1e-5)}
#: The pictures of ``qempc-partition plot --show``.
SHOW = ("first-move", "error")
#: Errors J - V* below this (exact zeros included) are drawn at this value on the log scale.
ERROR_FLOOR = 1e-6

#: colours of the clutch valve states (others get a colormap)
_LEVEL_COLOURS = {int(Valve.VENT): "#4c72b0", int(Valve.HOLD): "#dddd88", int(Valve.FILL): "#c44e52"}



#: feasible leaves drawn apart: 0 within tolerance, 1 above tolerance (hatched //), 2 boundary (..)
_KINDS = {LEAF_ABOVE_TOLERANCE: 1, LEAF_BOUNDARY: 2}
_KIND_HATCH = {0: None, 1: "//", 2: ".."}
_KIND_LABEL = {0: "", 1: ", above tolerance", 2: ", boundary leaf"}

def display_unit(unit: str) -> tuple[str, float]:
    """(display unit, factor from SI) of a stored unit (unknown units: as stored, factor 1).

    >>> display_unit("Pa"), display_unit("K")
    (('bar', 1e-05), ('K', 1.0))
    """
    return DISPLAY_UNITS.get(unit, (unit, 1.0))


def level_names(levels: Iterable[int]) -> dict[int, str]:
    """Name of each input level: the DBC's valve names when the levels are the clutch's, else ``u=<value>``.

    >>> level_names([1, 2, 3]), level_names([0, 1])
    ({1: 'VENT', 2: 'HOLD', 3: 'FILL'}, {0: 'u=0', 1: 'u=1'})
    """
    levels = [int(u) for u in levels]
    valves = {int(v): v.name for v in Valve}
    if set(levels) == set(valves):
        return {u: valves[u] for u in levels}
    return {u: f"u={u}" for u in levels}


def parse_slice(text: str, names: list[str]) -> dict[str, float]:
    """``"v=0,r=0.012"`` -> {"v": 0.0, "r": 0.012}; names must exist, n-2 of them fixed.

    :raises PartitionToolsError: (``slice: ...``) for a part that is not
        NAME=VALUE, an unknown name, a value that is not a finite number or
        another number of fixed parameters than n - 2.

    >>> parse_slice("v=0, r=0.012", ["e", "v", "p_A", "r"])
    {'v': 0.0, 'r': 0.012}
    >>> parse_slice("v=fast, r=0", ["e", "v", "p_A", "r"])
    Traceback (most recent call last):
    ...
    partition_tools.errors.PartitionToolsError: slice: v='fast' is not a number
    """
    fixed: dict[str, float] = {}
    for part in [p.strip() for p in text.split(",") if p.strip()]:
        if "=" not in part:
            raise PartitionToolsError(f"slice: {part!r} is not NAME=VALUE")
        name, value = (s.strip() for s in part.split("=", 1))
        if name not in names:
            raise PartitionToolsError(f"slice: unknown parameter {name!r} (parameters: {', '.join(names)})")
        try:
            fixed[name] = float(value)
        except ValueError as exc:
            raise PartitionToolsError(f"slice: {name}={value!r} is not a number") from exc
        if not np.isfinite(fixed[name]):
            raise PartitionToolsError(f"slice: {name} must be finite")
    if len(fixed) != len(names) - 2:
        raise PartitionToolsError(f"slice: fix exactly {len(names) - 2} of {', '.join(names)} "
                                  f"(got {', '.join(fixed) or 'none'})")
    return fixed


def _check_fixed(tree: TreeArtifact, fixed: Mapping[str, float]) -> list[tuple[int, float]]:
    names = tree.partition_names
    z_lo, z_hi = tree.partition_box
    fix = [(names.index(n), float(v)) for n, v in fixed.items()]
    for i, v in fix:
        if not z_lo[i] <= v <= z_hi[i]:
            raise PartitionToolsError(f"slice: {names[i]}={v} lies outside the partition box "
                                      f"[{z_lo[i]}, {z_hi[i]}]")
    return fix


def slice_leaves(tree: TreeArtifact,
                 fixed: Mapping[str, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int]]:
    """Leaves cut by the slice: (leaf indices, lo (k, 2), hi (k, 2), free axis indices).

    :raises PartitionToolsError: if a fixed value lies outside the partition box.
    """
    names = tree.partition_names
    free = [i for i, n in enumerate(names) if n not in fixed]
    fix = _check_fixed(tree, fixed)
    lo, hi = tree.leaf_boxes()
    z_lo = tree.partition_box[0]
    mask = np.ones(tree.n_leaves, dtype=bool)
    for i, v in fix:  # the evaluator's convention: z <= split goes left
        mask &= ((lo[:, i] < v) | ((lo[:, i] == v) & (v == z_lo[i]))) & (v <= hi[:, i])
    idx = np.flatnonzero(mask)
    return idx, lo[idx][:, free], hi[idx][:, free], free


# --------------------------------------------------------------------------- shared drawing
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _axis_scales(tree: TreeArtifact, free) -> list[tuple[str, float]]:
    """(axis label, factor) of the two free axes."""
    out = []
    for i in free:
        unit, factor = display_unit(tree.partition_units[i])
        out.append((f"{tree.partition_names[i]} [{unit}]", factor))
    return out


def _fixed_text(tree: TreeArtifact, fixed: Mapping[str, float]) -> str:
    parts = []
    for n, v in fixed.items():
        unit, factor = display_unit(tree.partition_units[tree.partition_names.index(n)])
        parts.append(f"{n}={v * factor:g} {unit}")
    return ", ".join(parts)


def _frame(ax, tree: TreeArtifact, free) -> tuple[float, float]:
    """Limits and labels of the slice axes in display units; returns the two factors."""
    (xlabel, fx), (ylabel, fy) = _axis_scales(tree, free)
    a, b = free
    z_lo, z_hi = tree.partition_box
    ax.set_xlim(z_lo[a] * fx, z_hi[a] * fx)
    ax.set_ylim(z_lo[b] * fy, z_hi[b] * fy)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    return fx, fy


def _rectangles(lo: np.ndarray, hi: np.ndarray, fx: float, fy: float) -> list:
    from matplotlib.patches import Rectangle

    return [Rectangle((lo[k, 0] * fx, lo[k, 1] * fy), (hi[k, 0] - lo[k, 0]) * fx, (hi[k, 1] - lo[k, 1]) * fy)
            for k in range(lo.shape[0])]


def save_figure(plt, fig, out: str | os.PathLike, dpi: int) -> Path:
    """Write ``fig`` to ``out`` (parent folders made) and close it, also on an error."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.savefig(out, dpi=dpi)
    finally:
        plt.close(fig)
    return out


# --------------------------------------------------------------------------- first move
def first_move_figure(tree: TreeArtifact, fixed: Mapping[str, float], *,
                      title: Optional[str] = None) -> "Figure":
    """The first move over the slice (module docstring); returns the matplotlib Figure.

    :raises PartitionToolsError: if a fixed value lies outside the partition box.
    :raises ImportError: without matplotlib (the ``tools`` extra).
    """
    plt = _plt()
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Patch

    idx, lo, hi, free = slice_leaves(tree, fixed)
    cmap = plt.get_cmap("viridis", max(2, len(tree.levels)))
    colours = {int(u): _LEVEL_COLOURS.get(int(u), cmap(k)) for k, u in enumerate(tree.levels)}
    if set(colours) != set(_LEVEL_COLOURS):  # not the clutch's levels: one colormap for all
        colours = {int(u): cmap(k) for k, u in enumerate(tree.levels)}
    names = level_names(tree.levels)
    fig, ax = plt.subplots(figsize=(8.5, 6), layout="constrained")
    fx, fy = _frame(ax, tree, free)
    rects = _rectangles(lo, hi, fx, fy)
    groups: dict[tuple, list] = {}
    for k, leaf in enumerate(idx):
        feas = bool(tree.leaf_feasible[leaf])
        kind = _KINDS.get(int(tree.leaf_status[leaf]), 0)
        groups.setdefault((int(tree.leaf_u[leaf]) if feas else None, kind), []).append(rects[k])
    handles = []
    for (u, kind), group in sorted(groups.items(), key=lambda kv: (kv[0][0] is None, kv[0][0] or 0, kv[0][1])):
        face = "#bbbbbb" if u is None else colours[u]
        hatch = "xx" if u is None else _KIND_HATCH[kind]
        coll = PatchCollection(group, facecolor=face, edgecolor="k", linewidth=0.3, hatch=hatch)
        if hatch and hasattr(coll, "set_hatch_linewidth"):  # matplotlib >= 3.10: lighter hatching
            coll.set_hatch_linewidth(0.5)
        ax.add_collection(coll)
        label = "infeasible" if u is None else f"{names[u]}" + (f" (u={u})" if names[u] != f"u={u}" else "")
        if u is not None:
            label += _KIND_LABEL[kind]
        handles.append(Patch(facecolor=face, edgecolor="k", hatch=hatch,
                             label=f"{label}: {len(group)} region{'s' if len(group) != 1 else ''}"))
    fixed_txt = _fixed_text(tree, fixed)
    where = f"slice {fixed_txt}" if fixed_txt else "partition"
    ax.set_title(title or f"first move u over the {where}\n{len(idx)} of {tree.n_leaves} regions")
    ax.legend(handles=handles, title="first move", loc="upper left", bbox_to_anchor=(1.01, 1.0),
              fontsize="small", borderaxespad=0.0)
    return fig


def plot_slice(tree: TreeArtifact, fixed: Mapping[str, float], out: str | os.PathLike, *,
               title: str | None = None, dpi: int = 150) -> Path:
    """Draw the first move over the slice and save it (PNG/SVG/PDF by the suffix of ``out``).

    :raises PartitionToolsError: if a fixed value lies outside the partition box.
    :raises ImportError: without matplotlib (the ``tools`` extra).
    :raises OSError: if ``out`` cannot be written.
    """
    fig = first_move_figure(tree, fixed, title=title)
    return save_figure(_plt(), fig, out, dpi)


# --------------------------------------------------------------------------- error J - V*
@dataclass(frozen=True)
class SliceErrors:
    """The exact solution at seeded samples of a slice and the tree's error there."""

    X: np.ndarray            #: (P, n) samples (SI), the parameters of P2
    Z: np.ndarray            #: (P, n) the same samples in the tree's partition coordinates
    leaves: np.ndarray       #: (P,) leaf of each sample
    V: np.ndarray            #: (P,) V*(x), inf where P2 is infeasible
    J: np.ndarray            #: (P,) J(K_0(leaf), x), inf where K_0 is infeasible or missing
    p2_feasible: np.ndarray  #: (P,) P2 feasible at x
    k0_feasible: np.ndarray  #: (P,) the leaf's K_0 feasible at x
    leaf_feasible: np.ndarray  #: (P,) the leaf is flagged feasible
    seed: int

    @property
    def valid(self) -> np.ndarray:
        """Samples with an error: P2 and K_0 feasible in a leaf flagged feasible."""
        return self.p2_feasible & self.k0_feasible & self.leaf_feasible

    @property
    def error(self) -> np.ndarray:
        """J - V* where :attr:`valid` (NaN elsewhere)."""
        err = np.full(self.X.shape[0], np.nan)
        ok = self.valid
        err[ok] = self.J[ok] - self.V[ok]
        return err


def tree_config(tree: TreeArtifact, config: str | os.PathLike | None = None) -> "BuildConfig":
    """The :class:`~partition_tools.build_config.BuildConfig` of the tree's problem: ``config``
    (a TOML file) if given, else the definition stored in the tree's header.

    :raises partition_tools.errors.PartitionConfigError: if ``config`` is missing or invalid.
    :raises PartitionToolsError: if there is no ``config`` and the header has no
        problem definition.
    """
    from .build_config import BuildConfig

    if config is not None:
        return BuildConfig.from_toml(config)
    tables = tree.header.get("problem") or {}
    if "problem" not in tables:
        raise PartitionToolsError("the tree header has no problem definition; pass --config")
    return BuildConfig.from_mapping(tables, source="tree header")


def slice_errors(tree: TreeArtifact, config: "BuildConfig", fixed: Mapping[str, float], *,
                 samples: int = 2000, seed: int = 0, threads: int | None = 1) -> SliceErrors:
    """``samples`` seeded uniform points of the slice (in the partition coordinates; with
    ``coordinates``, those whose parameters lie outside X are dropped), P2 solved exactly at
    each (:func:`partition_tools.solver.solve_points`) and the tree's K_0 evaluated there.

    :raises partition_tools.errors.PartitionConfigError: if the config's problem is invalid.
    :raises runtime.errors.ArtifactMismatch: if the tree was built for another
        problem (hash, box, levels, horizon).
    :raises PartitionToolsError: if a fixed value lies outside the partition box.
    """
    from .solver import solve_points
    from .validate import sequence_costs

    problem = config.make_problem()
    tree.check_matches(problem_hash=config.problem_hash, box=(problem.box_lo, problem.box_hi),
                       levels=problem.levels.tolist(), horizon=problem.horizon)
    fix = _check_fixed(tree, fixed)
    free = [i for i, n in enumerate(tree.partition_names) if n not in fixed]
    rng = np.random.default_rng(seed)
    z_lo, z_hi = tree.partition_box
    Z = np.empty((int(samples), tree.n_dim))
    for i, v in fix:
        Z[:, i] = v
    for i in free:
        Z[:, i] = z_lo[i] + rng.random(int(samples)) * (z_hi[i] - z_lo[i])
    if tree.coordinates is None:
        X = Z.copy()
    else:
        X = tree.coordinates.inverse_many(Z)
        keep = np.all((X >= tree.box_lo) & (X <= tree.box_hi), axis=1)
        X, Z = X[keep], Z[keep]
    sol = solve_points(problem, X, threads=threads)
    leaves = tree.evaluate_many(X)
    J, KF = sequence_costs(problem, tree, X, leaves)
    return SliceErrors(X=X, Z=Z, leaves=leaves, V=np.asarray(sol.V, dtype=float), J=J,
                       p2_feasible=np.asarray(sol.feasible, dtype=bool), k0_feasible=KF,
                       leaf_feasible=tree.leaf_feasible[leaves].astype(bool), seed=int(seed))


def _tolerance(tree: TreeArtifact) -> Optional[float]:
    tol = tree.settings.get("tolerance") or {}
    return float(tol["eps_a"]) if "eps_a" in tol else None


def error_figure(tree: TreeArtifact, fixed: Mapping[str, float], errors: SliceErrors, *,
                 title: Optional[str] = None) -> "Figure":
    """The error J - V* at the samples of the slice (module docstring); returns the matplotlib Figure.

    :raises PartitionToolsError: if a fixed value lies outside the partition box.
    :raises ImportError: without matplotlib (the ``tools`` extra).
    """
    plt = _plt()
    from matplotlib.collections import PatchCollection
    from matplotlib.colors import LogNorm

    idx, lo, hi, free = slice_leaves(tree, fixed)
    a, b = free
    fig, ax = plt.subplots(figsize=(9, 6), layout="constrained")
    fx, fy = _frame(ax, tree, free)
    ax.add_collection(PatchCollection(_rectangles(lo, hi, fx, fy), facecolor="none", edgecolor="0.75",
                                      linewidth=0.3, zorder=1))
    X, err = errors.Z, errors.error
    ok = errors.valid
    shown = np.maximum(err[ok], ERROR_FLOOR)
    vmax = max(float(shown.max()) if shown.size else 1.0, 10 * ERROR_FLOOR)
    sc = ax.scatter(X[ok, a] * fx, X[ok, b] * fy, c=shown, s=14, cmap="viridis",
                    norm=LogNorm(vmin=ERROR_FLOOR, vmax=vmax), linewidths=0, zorder=2,
                    label=f"J - V* (colour): {int(np.count_nonzero(ok))}")
    cbar = fig.colorbar(sc, ax=ax, extend="min", pad=0.02)
    cbar.set_label(f"error J - V*  (log scale; < {ERROR_FLOOR:g} and 0 at the arrow)")
    eps_a = _tolerance(tree)
    if eps_a is not None and ERROR_FLOOR < eps_a < vmax:
        cbar.ax.axhline(eps_a, color="w", lw=1.5)
        cbar.ax.axhline(eps_a, color="k", lw=0.8, ls="--")
        cbar.ax.text(-0.3, eps_a, "$\\varepsilon_a$", transform=cbar.ax.get_yaxis_transform(),
                     ha="right", va="center", fontsize="small")
    marks = (
        (~errors.leaf_feasible, dict(marker="x", color="k", s=22, linewidths=0.9), "in an infeasible leaf"),
        (errors.leaf_feasible & errors.p2_feasible & ~errors.k0_feasible,
         dict(marker="^", facecolor="none", edgecolor="r", s=26, linewidths=0.9), "K_0 violates a constraint"),
        (errors.leaf_feasible & ~errors.p2_feasible, dict(marker="+", color="tab:orange", s=26, linewidths=0.9),
         "P2 infeasible (feasible leaf)"),
    )
    for mask, style, label in marks:
        n = int(np.count_nonzero(mask))
        if n:
            ax.scatter(X[mask, a] * fx, X[mask, b] * fy, zorder=3, label=f"{label}: {n}", **style)
    fixed_txt = _fixed_text(tree, fixed)
    where = f"slice {fixed_txt}" if fixed_txt else "partition"
    e = err[ok]
    stats = (f"max {e.max():.3g}, median {np.median(e):.3g}, J = V* at {np.mean(e == 0):.0%}"
             if e.size else "no sample with an error")
    ax.set_title(title or f"error J - V* at {X.shape[0]} samples (seed {errors.seed}) of the {where}\n{stats}")
    ax.legend(loc="upper left", bbox_to_anchor=(0.0, -0.1), ncol=2, fontsize="small", borderaxespad=0.0,
              frameon=False)
    return fig


def plot_error(tree: TreeArtifact, fixed: Mapping[str, float], errors: SliceErrors, out: str | os.PathLike, *,
               title: str | None = None, dpi: int = 150) -> Path:
    """Draw the error J - V* over the slice and save it (PNG/SVG/PDF by the suffix of ``out``).

    :raises PartitionToolsError: if a fixed value lies outside the partition box.
    :raises ImportError: without matplotlib (the ``tools`` extra).
    :raises OSError: if ``out`` cannot be written.
    """
    fig = error_figure(tree, fixed, errors, title=title)
    return save_figure(_plt(), fig, out, dpi)
