"""The space a partition is built in: the tree's coordinates z, their box Z and grid, and the
map back to the problem's parameters x (``[builder] coordinates``).

Without ``coordinates`` z = x and Z = X. With them (a map of ``Problem.coordinates``, e.g.
the clutch's ``"holding_pressure"``: z_2 = p_A - p_eq(r - e), :mod:`runtime.coordinates`),
the builder bisects the box Z around the image of X on the grid of Z (``grid_knots`` name
the axes of z) and solves P2 at ``x = clip(T^-1(z), X)``: a point of Z outside the image
of X stands for the nearest state of X, which is what the runtime does with a state
outside X (it clamps before it maps).
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from runtime.coordinates import AxisOffset

from .algorithm import Settings
from .errors import PartitionConfigError
from .points import Grid

if TYPE_CHECKING:
    from runtime.tree import TreeArtifact

    from .problem import Problem

__all__ = ["PartitionSpace"]


class PartitionSpace:
    """Z, its grid and the map z -> x of one build (module docstring).

    ``box_lo``/``box_hi``: the problem's X (n,); ``coordinates``: the map or None;
    ``names``: the problem's parameter names.

    :raises PartitionConfigError: naming ``[builder] coordinates`` if the map does not fit
        X, or ``[builder] grid_knots`` if the knots do not fit Z.
    """

    def __init__(self, box_lo: Sequence[float], box_hi: Sequence[float], names: Sequence[str],
                 coordinates: AxisOffset | None, settings: Settings) -> None:
        self.x_lo = np.array(box_lo, dtype=np.float64)
        self.x_hi = np.array(box_hi, dtype=np.float64)
        self.coordinates = coordinates
        self.settings = settings
        self.names = list(names)
        if coordinates is None:
            self.z_lo, self.z_hi = self.x_lo.copy(), self.x_hi.copy()
        else:
            try:
                coordinates.check_box(self.x_lo, self.x_hi)
            except ValueError as exc:
                raise PartitionConfigError(f"{settings.source}: [builder] coordinates: {exc}") from exc
            self.z_lo, self.z_hi = coordinates.image_box(self.x_lo, self.x_hi)
            self.names[coordinates.axis] = coordinates.name
        self.grid: Grid = settings.grid(self.z_lo, self.z_hi, self.names)

    @classmethod
    def of_problem(cls, problem: "Problem", settings: Settings) -> "PartitionSpace":
        """The space of a build: ``[builder] coordinates`` names one of ``problem.coordinates``.

        :raises PartitionConfigError: if the problem has no such coordinates, and as the constructor.
        """
        coords = None
        if settings.coordinates is not None:
            if settings.coordinates not in problem.coordinates:
                known = ", ".join(sorted(problem.coordinates)) or "none"
                raise PartitionConfigError(f"{settings.source}: [builder] coordinates: problem {problem.name!r} "
                                  f"has no coordinates {settings.coordinates!r} (coordinates: {known})")
            coords = problem.coordinates[settings.coordinates]
        return cls(problem.box_lo, problem.box_hi, problem.param_names, coords, settings)

    @classmethod
    def of_tree(cls, tree: "TreeArtifact") -> "PartitionSpace":
        """The space a tree was built in (its settings, X and coordinates).

        :raises PartitionConfigError: if the settings stored in the tree are invalid.
        """
        settings = Settings.from_tables(tree.settings.get("tolerance"), tree.settings.get("builder"),
                                        tree.n_dim, "the tree's settings")
        return cls(tree.box_lo, tree.box_hi, tree.param_names, tree.coordinates, settings)

    def problem_points(self, Z: np.ndarray) -> np.ndarray:
        """The parameters x = clip(T^-1(z), X) at which P2 is solved for the rows of Z (P, n)."""
        Z = np.asarray(Z, dtype=np.float64)
        if self.coordinates is None:
            return Z.copy()
        return np.clip(self.coordinates.inverse_many(Z), self.x_lo, self.x_hi)

    def problem_box(self, z_lo: np.ndarray, z_hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A box of x containing :meth:`problem_points` of every point of the box [z_lo, z_hi]."""
        if self.coordinates is None:
            return np.asarray(z_lo, dtype=np.float64), np.asarray(z_hi, dtype=np.float64)
        lo, hi = self.coordinates.preimage_box(z_lo, z_hi)
        return np.clip(lo, self.x_lo, self.x_hi), np.clip(hi, self.x_lo, self.x_hi)
