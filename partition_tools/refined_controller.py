"""The ``refined`` controller: the explicit tree's answer checked against a few candidate sequences.

A tree leaf holds one constant control sequence for a whole box, certified at the box's
sample points (Algorithm 1). At the actual state x~ another sequence may cost less: the leaf
of a neighbouring reference, the sequence chosen one sample ago, or a constant valve state.
Each cycle this controller evaluates a handful of such *candidates* with the design model and
cost (28) of the tree's own problem (:func:`partition_tools.solver.evaluate_sequences`: the
kernels the tree was built and certified with) and applies the first move of the cheapest
candidate that meets the constraints at x~ (the cost of the problem's own preview, which may
say more than the trees' parameters: a trajectory): a tree lookup refined by partial enumeration
(Pannocchia, Rawlings and Wright, "Fast, large-scale model predictive control by partial
enumeration", Automatica 43, 2007), at a fixed cost of a few model roll-outs per sample.

The candidates (duplicates removed):

- the explicit controller's leaf sequence at x~ (with ``constant_tree``, the constant-reference
  tree's where dr = 0);
- the previous sample's chosen sequence shifted by one sample (the receding-horizon warm start);
- the constant sequences, one per level of U^A;
- with reference preview (x~ = [e, v, p_A, r, dr]): the preview tree's leaves at dr / 2 and
  3 dr / 2, and, with ``constant_tree``, the constant-reference tree's leaves with the reference
  moved by 0, dr / 2 and dr (e and r both moved: x~ = [e + a dr, v, p_A, r + a dr]);
- with a trajectory preview (``preview = "trajectory"``, x~ = [e, v, p_A, r, dr_1..dr_N]): the trees
  are those of its reduction to a linear preview over L samples (looked up at
  [e, v, p_A, r, dr_L]), and the candidates also hold the *delayed starts*: the
  constant-reference tree's leaf at r for j samples, then its leaf at the reference moved to
  r_N, j = 1..N-1 (the trajectory says when a change comes; the linear form cannot).

Then up to ``passes`` (default 3) steps of local descent: of the sequences that differ from the
best one in a single move (N (|U^A| - 1) = 20 for the clutch), the cheapest feasible one replaces
it while it costs less. At most 9 + 3 x 20 roll-outs per sample (9 more with a trajectory).

Leaves that are not feasible are left out. If no candidate meets the constraints at x~, the
decision is the explicit controller's (with its feasibility flag, so the loop's ``[controller]
infeasible`` action applies as for the tree alone). The decision reports the explicit leaf
(``LeafIndex``) and depth; ``feasible`` is True when the applied sequence met the constraints
of P2 at x~ itself.

It needs the partition tools at run time (the model kernels) and is not in the C core
(``ecu``): there the controller is the tree lookup. The runtime finds it by the name
``refined`` through the ``qempc.controllers`` entry-point group (``pyproject.toml``).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Optional

import numpy as np

from runtime.artifact import reduced_problem_hash
from runtime.config import TRAJECTORY
from runtime.controllers import Controller, ControllerContext, Decision, ExplicitController
from runtime.errors import ArtifactMismatch, ControllerError
from runtime.tree import TreeArtifact

from .controller_support import parameter_vector, problem_for_context, shift_sequence
from .problem import Problem
from .solver import evaluate_sequences

__all__ = ["RefinedController", "PREVIEW_SCALES", "REFERENCE_MOVES", "DEFAULT_PASSES"]

#: the preview tree is also looked up at dr times each of these (with preview only)
PREVIEW_SCALES = (0.5, 1.5)
#: the constant-reference tree is looked up with the reference moved by dr times each of these
REFERENCE_MOVES = (0.0, 0.5, 1.0)
#: steps of local descent after the candidates (``[controller.refined] passes``)
DEFAULT_PASSES = 3


class RefinedController(Controller):
    """The explicit tree lookup refined by a cost check of a few candidate sequences (module doc).

    :param explicit: the explicit controller whose trees give the leaf candidates.
    :param problem: the tree's problem (its hash must be the tree's).
    :raises ControllerError: if the problem is not the tree's.
    """

    name = "refined"
    requires_tree = True

    def __init__(self, explicit: ExplicitController, problem: Problem, passes: int = DEFAULT_PASSES) -> None:
        tree = explicit.tree
        #: the problem previews the whole trajectory; the trees are its reduction (x~ of 5)
        self.trajectory = problem.spec.get("preview") == TRAJECTORY
        expected = problem.source_hash()
        if self.trajectory:
            try:
                expected = reduced_problem_hash(dict(problem.raw.get("plant", {})),
                                                dict(problem.raw.get("problem", {})), tree, problem.name)
            except ArtifactMismatch as exc:
                raise ControllerError(f"controller 'refined': {exc}") from exc
        if expected != tree.problem_hash:
            raise ControllerError(f"controller 'refined': the problem {problem.name!r} (hash "
                                  f"{expected[:16]}) is not the tree's ({tree.problem_hash[:16]})")
        self.explicit = explicit
        self.problem = problem
        self.preview = tree.n_dim == 5 and (problem.n_params == 5 or self.trajectory)
        #: with a trajectory: the stage L whose dr_L is the trees' dr
        self._ahead = int(tree.header["problem"]["problem"]["preview_samples"]) if self.trajectory else 0
        self.last_sequence: Optional[np.ndarray] = None
        self.last_cost = math.inf
        self._constants = [np.full(problem.horizon, u, dtype=np.int64) for u in problem.levels]
        if int(passes) < 0:
            raise ControllerError(f"[controller.refined] passes: must be >= 0, got {passes!r}")
        #: steps of local descent after the candidates (:meth:`improve`)
        self.passes = int(passes)
        # every (stage, level) pair: the one-move changes of a sequence
        n, levels = problem.horizon, problem.levels
        self._flip_rows = np.arange(n * len(levels))
        self._flip_cols = np.repeat(np.arange(n), len(levels))
        self._flips = np.tile(levels.astype(np.int64), n)
        # compile the evaluation now, not in the first control cycle
        evaluate_sequences(problem, np.array(self._constants), problem.random_points(1, 0))

    @property
    def domain(self) -> Optional[tuple[tuple[float, ...], tuple[float, ...]]]:
        """The tree's box X (as the explicit controller's); None with a trajectory (x~ of 4 + N: the
        lookups clamp the reduced state into the box)."""
        return None if self.trajectory else self.explicit.domain

    def reduce(self, xt: Sequence[float]) -> list[float]:
        """The trees' x~ = [e, v, p_A, r, dr_L] of a trajectory x~ (x~ itself otherwise)."""
        x = [float(v) for v in xt]
        return x[:4] + [x[3 + self._ahead]] if self.trajectory else x

    def reset(self) -> None:
        self.last_sequence = None
        self.last_cost = math.inf

    def candidates(self, xt: Sequence[float]) -> np.ndarray:
        """The candidate sequences at x~ (rows, level values; the explicit leaf's first)."""
        full = [float(v) for v in xt]
        x = self.reduce(full)
        rows = [_leaf(self.explicit.tree, x)]
        if self.explicit.constant_tree is not None and x[4] == 0.0:
            rows[0] = _leaf(self.explicit.constant_tree, x[:4])
        if self.preview:
            dr = x[4]
            rows += [_leaf(self.explicit.tree, x[:4] + [dr * a]) for a in PREVIEW_SCALES]
            if self.explicit.constant_tree is not None:
                rows += [_leaf(self.explicit.constant_tree, [x[0] + a * dr, x[1], x[2], x[3] + a * dr])
                         for a in REFERENCE_MOVES]
        rows.append(shift_sequence(self.last_sequence))
        rows += self._constants
        if self.trajectory:
            rows += self._delayed(full)
        first = rows[0]
        rest = {tuple(r.tolist()) for r in rows[1:] if r is not None} - ({tuple(first.tolist())} if first is not None
                                                                         else set())
        out = ([first] if first is not None else []) + [np.array(r, dtype=np.int64) for r in sorted(rest)]
        return np.array(out, dtype=np.int64)

    def _delayed(self, x: list[float]) -> list[Optional[np.ndarray]]:
        """With a trajectory that ends elsewhere (dr_N != 0): the constant-reference tree's leaf at r
        for j samples, then its leaf at the reference moved to r_N, for j = 1..N-1 (the change
        starts later; the trajectory says when it comes)."""
        flat, n = self.explicit.constant_tree, self.problem.horizon
        dr = x[3 + n]
        if flat is None or dr == 0.0:
            return []
        now, moved = _leaf(flat, x[:4]), _leaf(flat, [x[0] + dr, x[1], x[2], x[3] + dr])
        if now is None or moved is None:
            return []
        return [np.concatenate([now[:j], moved[:n - j]]) for j in range(1, n)]

    def decide(self, xt: Sequence[float]) -> Decision:
        """The first move of the cheapest candidate feasible at x~ (the explicit decision if none)."""
        d = self.explicit.decide(self.reduce(xt))
        x = parameter_vector(xt, self.problem.n_params)
        K = self.candidates(x)
        J, feasible = evaluate_sequences(self.problem, K, x[None, :])
        cost = np.where(feasible[:, 0], J[:, 0], np.inf)
        best = int(np.argmin(cost))
        if not math.isfinite(cost[best]):
            self.last_sequence = None
            self.last_cost = math.inf
            return d
        seq, value = self.improve(K[best], float(cost[best]), x)
        self.last_sequence = seq
        self.last_cost = value
        return Decision(int(seq[0]), d.leaf, d.depth, d.clamped, True, False)

    def improve(self, seq: np.ndarray, value: float, x: np.ndarray) -> tuple[np.ndarray, float]:
        """Up to :attr:`passes` steps of local descent: of the N (|U^A| - 1) sequences that differ
        from ``seq`` in one move, the cheapest feasible one at x~ replaces it while it costs less."""
        for _ in range(self.passes):
            K = np.repeat(seq[None, :], self._flips.shape[0], axis=0)
            K[self._flip_rows, self._flip_cols] = self._flips
            K = K[K[self._flip_rows, self._flip_cols] != seq[self._flip_cols]]
            J, feasible = evaluate_sequences(self.problem, K, x[None, :])
            cost = np.where(feasible[:, 0], J[:, 0], np.inf)
            i = int(np.argmin(cost))
            if not cost[i] < value:
                break
            seq, value = K[i], float(cost[i])
        return seq, value

    @classmethod
    def from_config(cls, context: ControllerContext) -> "RefinedController":
        """From ``[controller.refined]``: the explicit controller's option ``constant_tree``.

        :raises ControllerError: without a tree, or as :meth:`ExplicitController.from_config`.
        """
        if context.tree is None:
            raise ControllerError("controller 'refined' needs a tree artifact (--tree)")
        options = dict(context.options)
        passes = options.pop("passes", DEFAULT_PASSES)
        if isinstance(passes, bool) or not isinstance(passes, int):
            raise ControllerError(f"[controller.refined] passes: expected an integer >= 0, got {passes!r}")
        explicit = ExplicitController.from_config(ControllerContext(context.problem, options, context.tree,
                                                                    context.tree_path, context.trusted))
        return cls(explicit, problem_for_context(context, {}), passes)

    def describe(self) -> dict:
        """The explicit controller's description, and the candidate rules."""
        out = self.explicit.describe()
        out.update(controller=self.name, candidates={"preview_scales": list(PREVIEW_SCALES) if self.preview else [],
                                                     "reference_moves": list(REFERENCE_MOVES)
                                                     if self.preview and self.explicit.constant_tree else [],
                                                     "shifted": True, "constant_levels": list(self.problem.levels)})
        return out


def _leaf(tree: TreeArtifact, x: list[float]) -> Optional[np.ndarray]:
    """The leaf sequence of ``tree`` at x (clamped into its box), None for an infeasible leaf."""
    leaf, _ = tree.evaluate(x)
    if not bool(tree.leaf_feasible[leaf]):
        return None
    return tree.leaf_sequence[leaf].astype(np.int64)
