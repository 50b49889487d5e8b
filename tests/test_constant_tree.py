"""The explicit controller with reference preview and its constant-reference tree (issue 20).

Where dr = r_N - r = 0 the preview problem is the problem without preview, so the 4-D tree
(trees/clutch.npz) decides there with all its levels, and the 5-D preview tree elsewhere
(``[controller.explicit] constant_tree``). Measured with it: explicit with preview against
exact with preview +1.3 % (geometric mean over clutch-typical, steps, random:1-12, seeds 0-4;
the 5-D tree alone +15.3 %); docs/preview.md.
"""
from __future__ import annotations

import numpy as np
import pytest

from runtime.artifact import load_tree
from runtime.config import RuntimeConfig, load_problem_config
from runtime.controllers import ControllerContext, ExplicitController
from runtime.errors import ArtifactError, ArtifactMismatch, ControllerError
from support import ROOT, SHIPPED_TREE

PREVIEW_CONFIG = ROOT / "configs" / "clutch-preview.toml"
PREVIEW_TREE = ROOT / "trees" / "clutch-preview.npz"


@pytest.fixture(scope="module")
def preview():
    problem = load_problem_config(PREVIEW_CONFIG)
    return problem, load_tree(PREVIEW_TREE, problem)


def _controller(preview, **options) -> ExplicitController:
    problem, tree = preview
    return ExplicitController.from_config(ControllerContext(problem=problem, options=options, tree=tree))


def test_dr_zero_is_decided_by_the_constant_tree_and_the_rest_by_the_preview_tree(preview):
    problem, tree = preview
    both = _controller(preview, constant_tree=str(SHIPPED_TREE))
    alone = ExplicitController(tree)
    flat = ExplicitController(load_tree(SHIPPED_TREE, load_problem_config(ROOT / "configs" / "clutch.toml")))
    rng = np.random.default_rng(3)
    X = tree.box_lo + rng.random((400, 5)) * (tree.box_hi - tree.box_lo)
    X[::2, 4] = 0.0
    for x in X.tolist():
        d = both.decide(x)
        if x[4] == 0.0:
            f = flat.decide(x[:4])
            assert d == f._replace(leaf=f.leaf + tree.n_leaves)
        else:
            assert d == alone.decide(x)
    assert both.describe()["constant_tree"]["regions"] == flat.tree.n_leaves


def test_the_constant_tree_must_be_the_problem_without_preview(preview):
    with pytest.raises(ArtifactMismatch, match="problem hash"):
        _controller(preview, constant_tree=str(PREVIEW_TREE))
    with pytest.raises(ArtifactError, match="no such file"):
        _controller(preview, constant_tree="no-such-tree.npz")
    with pytest.raises(ControllerError, match="only the option constant_tree"):
        _controller(preview, constant_tree=str(SHIPPED_TREE), depth=3)
    with pytest.raises(ControllerError, match="expected the path"):
        _controller(preview, constant_tree=3)
    problem = load_problem_config(ROOT / "configs" / "clutch.toml")
    tree = load_tree(SHIPPED_TREE, problem)
    with pytest.raises(ControllerError, match="only for a problem with reference preview"):
        ExplicitController.from_config(ControllerContext(problem=problem, tree=tree,
                                                         options={"constant_tree": str(SHIPPED_TREE)}))


def test_a_silenced_preview_runs_the_constant_reference_tree(tmp_path):
    """ClutchPreview dropped from 0.5 to 0.8 s: the fallback cycles (dr = 0) take their leaves
    from the constant-reference tree (index >= the preview tree's regions); 0 violations."""
    from dbc.codec import Fault
    from hil.recorder import load_run
    from hil.rig import RunOptions
    from hil.run import run_hil

    runtime = RuntimeConfig().replace(controller__options={"explicit": {"constant_tree": str(SHIPPED_TREE)}})
    res = run_hil(RunOptions(problem=PREVIEW_CONFIG, tree=PREVIEW_TREE, runtime=runtime, controller="explicit",
                             profile="steps", clock="lockstep", duration=1.2, out_dir=tmp_path, plot=False,
                             faults=({"kind": "drop", "message": "ClutchPreview", "start": 0.5, "stop": 0.8},)))
    cycles, _ = load_run(tmp_path)
    regions = load_tree(PREVIEW_TREE, load_problem_config(PREVIEW_CONFIG)).n_leaves
    flagged = (cycles["faults"].astype(int) & int(Fault.PREVIEW_FALLBACK)) != 0
    leaf = cycles["leaf"].astype(int)
    moving = cycles["r_N"] != cycles["r"]
    assert np.count_nonzero(flagged) == 29 and np.all(leaf[flagged & (leaf >= 0)] >= regions)
    assert moving.any() and np.all(leaf[moving & (leaf >= 0)] < regions)
    assert res.metrics["constraint_violations"] == 0
