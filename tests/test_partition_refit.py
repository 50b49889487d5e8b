"""``[builder] leaf_fit = "focus"``: tube leaves above tolerance refitted on their tube points."""
from __future__ import annotations


import numpy as np
import pytest

from partition_tools.algorithm import Settings
from partition_tools.build_config import BuildConfig
from partition_tools.errors import PartitionConfigError
from partition_tools.procedure2 import procedure2
from partition_tools.refit import refit_focus_leaves
from partition_tools.solver import evaluate_sequence, solve_points
from partition_tools.space import PartitionSpace
from partition_tools.validate import check_leaves, leaf_point_sets
from runtime.tree import LEAF_ABOVE_TOLERANCE, TreeArtifact

from support import ROOT
FOCUS = {"focus": "operating_tube", "focus_width": [0.001, 0.02, 30000.0]}


@pytest.fixture(scope="module")
def config() -> BuildConfig:
    return BuildConfig.from_toml(ROOT / "configs" / "clutch.toml")


@pytest.fixture(scope="module")
def full() -> TreeArtifact:
    return TreeArtifact.load(ROOT / "trees" / "clutch-full.npz")


def test_leaf_fit_defaults_to_the_paper_and_focus_needs_a_region():
    assert Settings.from_tables({}, {}, 4).leaf_fit == "all"
    assert Settings.from_tables({}, {**FOCUS, "leaf_fit": "focus"}, 4).leaf_fit == "focus"
    with pytest.raises(PartitionConfigError, match=r"\[builder\] leaf_fit: .*needs \[builder\] focus"):
        Settings.from_tables({}, {"leaf_fit": "focus"}, 4, "c.toml")
    with pytest.raises(PartitionConfigError, match=r"leaf_fit"):
        Settings.from_tables({}, {**FOCUS, "leaf_fit": "tube"}, 4, "c.toml")
    paper = BuildConfig.from_toml(ROOT / "configs" / "clutch-paper.toml").make_settings(4)
    assert paper.leaf_fit == "all"


def test_the_shipped_build_refitted_its_tube_leaves(full):
    refit = full.stats["refit"]
    assert full.settings["builder"]["leaf_fit"] == "focus"
    assert 0 < refit["changed"] <= refit["leaves"]


def _sample_refitted(full: TreeArtifact, config: BuildConfig, k: int = 12):
    """Leaves above tolerance in the tube whose sequence differs from Procedure 2's K_0."""
    p = config.make_problem()
    tube = p.regions["operating_tube"]
    w = tuple(FOCUS["focus_width"])
    space = PartitionSpace.of_tree(full)
    lo, hi = full.leaf_boxes()
    pts = leaf_point_sets(full)
    rng = np.random.default_rng(3)
    cands = [i for i in np.flatnonzero(full.leaf_status == LEAF_ABOVE_TOLERANCE).tolist()
             if tube(*space.problem_box(lo[i], hi[i]), w)]
    out = []
    for i in rng.permutation(cands).tolist():
        X = space.problem_points(pts[i])
        s = solve_points(p, X)
        k0 = procedure2(p, X, s.V, s.U).K
        # Procedure 2's optimum is one of the refit's candidates (a point optimum): the build's
        # K_0 may be another when the box was screened out as unable to meet the tolerance
        if not np.array_equal(k0, full.leaf_sequence[i]) and (s.U == k0).all(axis=1).any():
            out.append((i, X, s, k0, np.array([tube(x, x, w) for x in X])))
        if len(out) == k:
            break
    return p, out


@pytest.mark.slow
def test_a_refitted_leaf_is_feasible_everywhere_and_no_worse_in_the_tube(full, config):
    p, sample = _sample_refitted(full, config)
    assert len(sample) == 12
    for i, X, s, k0, inside in sample:
        J, F = evaluate_sequence(p, full.leaf_sequence[i], X)
        J0, F0 = evaluate_sequence(p, k0, X)
        assert F.all() and F0.all()  # the certificate: feasible at every point of V_0
        tube_err, tube_err0 = np.sum((J - s.V)[inside]), np.sum((J0 - s.V)[inside])
        assert tube_err < tube_err0  # better where the closed loop passes (no exact ties here)
        assert np.sum(J - s.V) >= np.sum(J0 - s.V) - 1e-12  # Procedure 2 stays the best over all of V_0
        assert full.leaf_eps[i] == pytest.approx(float(np.max(J - s.V)), rel=1e-12)
    report = check_leaves(full, config, [i for i, *_ in sample], workers=1)
    assert report["checked"] == 12
    assert report["infeasible_K0"] == report["above_tolerance"] == report["eps_mismatch"] == []


@pytest.mark.slow
def test_refitting_twice_changes_nothing(full, config):
    p, sample = _sample_refitted(full, config, k=3)
    idx = [i for i, *_ in sample]
    space = PartitionSpace.of_tree(full)
    lo, hi = full.leaf_boxes()
    boxes = [space.problem_box(lo[i], hi[i]) for i in idx]  # the region test sees x, not z
    tube = p.regions["operating_tube"]

    def only_sampled(a, b, w):
        """The tube, restricted to the sampled leaves' boxes (their V_0 points and themselves)."""
        inside = any(np.all(bl <= a) and np.all(b <= bh) for bl, bh in boxes)
        return inside and (not np.array_equal(a, b) or bool(tube(a, b, w)))

    again, stats = refit_focus_leaves(full, config, only_sampled, tuple(FOCUS["focus_width"]), workers=1)
    assert stats.leaves == 3 and stats.changed == 0
    assert np.array_equal(again.leaf_sequence, full.leaf_sequence)
    assert again.stats["refit"]["changed"] == 0


@pytest.mark.slow
def test_a_build_with_leaf_fit_focus_is_the_paper_build_refitted(config):
    """Same splits as leaf_fit = "all"; the records differ exactly by refit_focus_leaves."""
    from partition_tools.builder import build

    prob = {**config.problem, "box_lo": [-0.002, -0.02, 200000.0, 0.008],
            "box_hi": [0.002, 0.02, 500000.0, 0.012]}
    builder = {**config.builder, "max_depth": 7, "max_depth_tolerance": 5, "max_depth_boundary": 7,
               "focus_max_depth_tolerance": 7, "min_size": 0.0625}
    plain_cfg = config.replace(problem=prob, builder={**builder, "leaf_fit": "all"})
    focus_cfg = config.replace(problem=prob, builder={**builder, "leaf_fit": "focus"})
    plain = build(plain_cfg, workers=1, progress=False)
    focus = build(focus_cfg, workers=1, progress=False)
    assert np.array_equal(plain.split_value, focus.split_value)
    assert np.array_equal(plain.split_dim, focus.split_dim)
    region = plain_cfg.make_problem().regions["operating_tube"]
    expect, stats = refit_focus_leaves(plain, plain_cfg, region, tuple(FOCUS["focus_width"]), workers=1)
    assert stats.leaves > 0 and stats.changed > 0
    assert focus.stats["refit"]["changed"] == stats.changed
    for name in ("leaf_sequence", "leaf_u", "leaf_eps", "leaf_status", "leaf_feasible"):
        assert np.array_equal(getattr(focus, name), getattr(expect, name), equal_nan=name == "leaf_eps"), name
    moved = np.any(focus.leaf_sequence != plain.leaf_sequence, axis=1)
    assert np.all(plain.leaf_status[moved] == LEAF_ABOVE_TOLERANCE)
    assert np.array_equal(focus.leaf_feasible, plain.leaf_feasible)
    assert plain.settings_hash != focus.settings_hash  # the key is part of the recorded settings
