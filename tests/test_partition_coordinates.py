"""``[builder] coordinates``: a partition built in z = [e, v, p_A - p_eq(r - e), r] keeps every
certificate of Algorithm 1, and the runtime finds the leaf of a state through the same map."""
from __future__ import annotations


import numpy as np
import pytest

from partition_tools.build_config import BuildConfig
from partition_tools.builder import Builder
from partition_tools.errors import PartitionConfigError
from partition_tools.problems import load_problem
from partition_tools.space import PartitionSpace
from partition_tools.validate import check_leaves, leaf_point_sets
from plant_emulator.params import ClutchParams
from plant_emulator.physics import holding_pressure
from runtime.controllers import ExplicitController
from runtime.tree import TreeArtifact

from support import ROOT
SMALL = {"max_depth": 7, "max_depth_tolerance": 6, "max_depth_boundary": 7, "focus_max_depth_tolerance": 7,
         "coordinates": "holding_pressure", "grid_knots": {"dp_A": [-50000.0, 0.0, 50000.0]}}


@pytest.fixture(scope="module")
def small_tree(tmp_path_factory) -> tuple[TreeArtifact, BuildConfig]:
    cfg = BuildConfig.from_toml(ROOT / "configs" / "clutch.toml")
    cfg = cfg.replace(builder={**cfg.builder, **SMALL})
    tree = Builder(cfg, workers=1, progress=False).run()
    path = tree.save(tmp_path_factory.mktemp("coords") / "t.npz")
    return TreeArtifact.load(path), cfg


def test_holding_pressure_coordinates_measure_p_A_from_the_holding_pressure():
    p = load_problem(ROOT / "configs" / "clutch.toml")
    c = p.coordinates["holding_pressure"]
    prm = ClutchParams().as_array()
    rng = np.random.default_rng(3)
    X = p.box_lo + rng.random((2000, 4)) * (p.box_hi - p.box_lo)
    X = X[X[:, 3] - X[:, 0] >= 0.0]  # y = r - e >= 0 (the piston's stroke)
    exact = X[:, 2] - np.array([holding_pressure(r - e, prm) for e, r in X[:, [0, 3]]])
    assert np.max(np.abs(c.forward_many(X)[:, 2] - exact)) < 300.0  # Pa: the piecewise linear curve
    knots = c.t0 + c.dt * np.arange(c.values.size)
    assert np.array_equal(c.values, [holding_pressure(y, prm) for y in knots])
    assert (c.axis, c.name, c.weights.tolist()) == (2, "dp_A", [-1.0, 0.0, 0.0, 1.0])


def test_an_unknown_coordinates_name_is_refused_naming_the_known_ones():
    cfg = BuildConfig.from_toml(ROOT / "configs" / "clutch.toml")
    cfg = cfg.replace(builder={**cfg.builder, "coordinates": "polar"})
    with pytest.raises(PartitionConfigError, match=r"coordinates: problem 'clutch' has no coordinates 'polar' "
                                          r"\(coordinates: holding_pressure\)"):
        Builder(cfg, workers=1, progress=False)
    with pytest.raises(PartitionConfigError, match=r"grid_knots: unknown axis 'p_A' \(axes: e, v, dp_A, r\)"):
        Builder(cfg.replace(builder={**cfg.builder, "coordinates": "holding_pressure",
                                     "grid_knots": {"p_A": [5e5]}}), workers=1, progress=False)


@pytest.mark.slow   # builds a tree
def test_the_build_splits_in_dp_A_on_its_knots(small_tree):
    tree, _ = small_tree
    c = tree.coordinates
    assert c is not None and tree.partition_names == ["e", "v", "dp_A", "r"]
    assert tree.param_names == ["e", "v", "p_A", "r"]
    dp = tree.split_value[tree.split_dim == 2]
    assert {0.0, -50000.0, 50000.0} <= set(dp.tolist())
    z_lo, z_hi = tree.partition_box
    assert z_lo[2] < -2e5 and z_hi[2] > 8e5  # dp_A spans the image of p_A in [P_0, P_S]


@pytest.mark.slow   # builds a tree
def test_every_certificate_is_reproduced_at_the_regenerated_points(small_tree):
    tree, cfg = small_tree
    feasible = np.flatnonzero(tree.leaf_feasible)
    assert feasible.size > 20
    report = check_leaves(tree, cfg, feasible, workers=1)
    assert report["checked"] == feasible.size
    assert report["infeasible_K0"] == [] and report["above_tolerance"] == [] and report["eps_mismatch"] == []


@pytest.mark.slow   # builds a tree
def test_the_runtime_finds_the_leaf_of_a_state_through_the_map(small_tree):
    tree, _ = small_tree
    space = PartitionSpace.of_tree(tree)
    pts = leaf_point_sets(tree)
    ctrl = ExplicitController(tree)
    lo, hi = tree.leaf_boxes()
    hits = 0
    for leaf, Z in enumerate(pts):
        centre = Z[:1]
        x = space.problem_points(centre)[0]
        if not np.array_equal(x, tree.coordinates.inverse_many(centre)[0]):
            continue  # the centre stands for a clamped state: no state of X maps to it
        if not np.all((tree.coordinates.forward_many(x[None])[0] > lo[leaf]) &
                      (tree.coordinates.forward_many(x[None])[0] < hi[leaf])):
            continue  # one ulp from a face after the round trip
        decision = ctrl.decide(x.tolist())
        assert decision.leaf == leaf and decision.u == tree.leaf_u[leaf]
        hits += 1
    assert hits > 0.5 * tree.n_leaves


@pytest.mark.slow   # builds a tree
def test_slices_are_drawn_and_sampled_in_the_partition_coordinates(small_tree, tmp_path):
    from partition_tools.plot import first_move_figure, slice_errors, slice_leaves

    tree, cfg = small_tree
    fixed = {"v": 0.0, "r": 0.012}
    idx, lo, hi, free = slice_leaves(tree, fixed)
    assert free == [0, 2] and idx.size > 0
    fig = first_move_figure(tree, fixed)
    assert fig.axes[0].get_ylabel() == "dp_A [bar]"
    err = slice_errors(tree, cfg, fixed, samples=120, seed=4)
    assert 0 < err.X.shape[0] <= 120
    assert np.all((err.X >= tree.box_lo) & (err.X <= tree.box_hi))   # states of X only
    np.testing.assert_allclose(tree.to_partition(err.X), err.Z, rtol=0, atol=1e-6)
    assert np.array_equal(err.leaves, tree.evaluate_many(err.X))
