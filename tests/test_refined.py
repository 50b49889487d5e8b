"""The ``refined`` controller (partition_tools/refined_controller.py): the explicit tree's answer
checked against a few candidate sequences with the tree's own model and cost (28).

What a user relies on: the applied sequence is never predicted worse than the tree's own leaf
where that leaf is feasible, it meets P2's constraints at x~ whenever it claims to, and without
any feasible candidate the decision is the explicit controller's. Measured in closed loop
(docs/preview.md section 7): within 3 % of exact NMPC with preview on 13 of 14 profiles.
"""
from __future__ import annotations

import numpy as np
import pytest

from partition_tools.problems import load_problem
from partition_tools.refined_controller import RefinedController
from partition_tools.solver import evaluate_sequences
from runtime.artifact import load_tree
from runtime.config import load_problem_config
from runtime.controllers import ControllerContext, ExplicitController, controller_class
from runtime.errors import ControllerError
from support import ROOT, SHIPPED_TREE

PREVIEW_CONFIG = ROOT / "configs" / "clutch-preview.toml"
PREVIEW_TREE = ROOT / "trees" / "clutch-preview.npz"
CLUTCH_CONFIG = ROOT / "configs" / "clutch.toml"


@pytest.fixture(scope="module")
def preview():
    config = load_problem_config(PREVIEW_CONFIG)
    return config, load_tree(PREVIEW_TREE, config), load_problem(PREVIEW_CONFIG)


@pytest.fixture(scope="module")
def refined(preview):
    config, tree, _ = preview
    return RefinedController.from_config(ControllerContext(problem=config, tree=tree,
                                                           options={"constant_tree": str(SHIPPED_TREE)}))


def _states(tree, n: int, seed: int) -> np.ndarray:
    """States near the operating tube (a third with dr = 0, as most closed-loop cycles)."""
    rng = np.random.default_rng(seed)
    X = tree.box_lo + rng.random((n, 5)) * (tree.box_hi - tree.box_lo)
    X[:, 1] *= 0.2
    X[::3, 4] = 0.0
    return X


def _leaf_sequence(refined: RefinedController, x) -> np.ndarray:
    """The sequence of the leaf the explicit controller decides with (constant tree at dr = 0)."""
    tree = refined.explicit.constant_tree if x[4] == 0.0 else refined.explicit.tree
    leaf, _ = tree.evaluate(list(x[:tree.n_dim]))
    return tree.leaf_sequence[leaf].astype(np.int64)


def test_registered_by_name():
    assert controller_class("refined") is RefinedController


def test_never_predicted_worse_than_the_leaf_and_feasible_when_it_says_so(preview, refined):
    _, tree, problem = preview
    explicit = refined.explicit
    X = _states(tree, 300, 5)
    better = checked = fallback = 0
    for x in X:
        refined.reset()
        d = refined.decide(x)
        e = explicit.decide(x)
        assert (d.leaf, d.depth, d.clamped) == (e.leaf, e.depth, e.clamped)
        if refined.last_sequence is None:
            assert d == e                # no candidate feasible at x~: the tree's decision and flags
            fallback += 1
            continue
        assert d.feasible
        leaf_seq = _leaf_sequence(refined, x)
        J, feas = evaluate_sequences(problem, np.array([leaf_seq, refined.last_sequence]), x[None, :])
        assert feas[1, 0] and d.u == refined.last_sequence[0]
        assert J[1, 0] == refined.last_cost
        if feas[0, 0]:
            checked += 1
            assert J[1, 0] <= J[0, 0]
            better += J[1, 0] < J[0, 0]
    assert checked > 100 and better > 10    # the check is exercised and does change sequences
    assert fallback > 0                     # and so is the fallback


def test_the_leaf_is_the_explicit_controllers_and_dr_zero_uses_the_constant_tree(preview, refined):
    _, tree, _ = preview
    flat = refined.explicit.constant_tree
    x = [0.001, 0.0, 3.0e5, 0.008, 0.0]
    leaf, _ = flat.evaluate(x[:4])
    np.testing.assert_array_equal(refined.candidates(x)[0], flat.leaf_sequence[leaf])
    x[4] = 0.004
    leaf, _ = tree.evaluate(x)
    K = refined.candidates(x)
    np.testing.assert_array_equal(K[0], tree.leaf_sequence[leaf])
    assert len({tuple(k) for k in K.tolist()}) == len(K)          # no duplicates
    for u in (1, 2, 3):
        assert [u] * tree.horizon in K.tolist()


def test_the_shifted_previous_sequence_is_a_candidate(preview, refined):
    refined.reset()
    x = [0.002, 0.01, 3.2e5, 0.010, 0.0]
    refined.decide(x)
    chosen = refined.last_sequence.copy()
    shifted = np.concatenate([chosen[1:], chosen[-1:]])
    assert shifted.tolist() in refined.candidates(x).tolist()
    refined.reset()
    assert refined.last_sequence is None


def test_the_problem_must_be_the_trees(preview):
    config, tree, _ = preview
    with pytest.raises(ControllerError, match="is not the tree's"):
        RefinedController(ExplicitController(tree), load_problem(CLUTCH_CONFIG))
    with pytest.raises(ControllerError, match="needs a tree"):
        RefinedController.from_config(ControllerContext(problem=config))
    with pytest.raises(ControllerError, match="only the option constant_tree"):
        RefinedController.from_config(ControllerContext(problem=config, tree=tree, options={"depth": 3}))


def test_a_constant_reference_tree_alone_works(refined):
    """No preview (x~ of 4): candidates are the leaf, the shifted sequence and the constants."""
    config = load_problem_config(CLUTCH_CONFIG)
    c = RefinedController.from_config(ControllerContext(problem=config, tree=load_tree(SHIPPED_TREE, config)))
    x = [0.001, 0.0, 3.0e5, 0.008]
    assert len(c.candidates(x)) <= 4
    d = c.decide(x)
    assert d.feasible and d.u in (1, 2, 3)
    assert c.describe()["controller"] == "refined"


def test_the_descent_never_costs_more_and_ends_in_a_local_minimum(preview):
    """With passes, the applied sequence costs at most what the candidates alone give; after a
    descent that stopped early, no one-move change of it is cheaper and feasible."""
    config, tree, problem = preview
    ctx = ControllerContext(problem=config, tree=tree, options={"constant_tree": str(SHIPPED_TREE)})
    plain = RefinedController.from_config(ControllerContext(config, {**ctx.options, "passes": 0}, tree))
    deep = RefinedController.from_config(ControllerContext(config, {**ctx.options, "passes": 50}, tree))
    improved = 0
    for x in _states(tree, 120, 11):
        plain.reset(), deep.reset()
        plain.decide(x), deep.decide(x)
        if plain.last_sequence is None:
            continue
        assert deep.last_cost <= plain.last_cost
        improved += deep.last_cost < plain.last_cost
        seq = deep.last_sequence
        flips = np.array([np.where(np.arange(len(seq)) == k, u, seq) for k in range(len(seq))
                          for u in problem.levels if u != seq[k]])
        J, feas = evaluate_sequences(problem, flips, x[None, :])
        assert not np.any(feas[:, 0] & (J[:, 0] < deep.last_cost))
    assert improved > 10
    with pytest.raises(ControllerError, match="passes"):
        RefinedController.from_config(ControllerContext(config, {**ctx.options, "passes": -1}, tree))
    with pytest.raises(ControllerError, match="passes"):
        RefinedController.from_config(ControllerContext(config, {**ctx.options, "passes": 1.5}, tree))
