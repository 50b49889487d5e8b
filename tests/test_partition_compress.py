"""qempc-partition compress: merging sibling subtrees with the same first move and feasible flag.

The compressed tree must be indistinguishable for the runtime: the same first
move and feasible flag at dense random points inside and (clamped) outside the
box, on the split thresholds, and on recorded closed-loop states (lockstep
bench runs of both trees give the same commands, modes and trajectories).
"""
from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from partition_tools.build_config import BuildConfig
from partition_tools.cli import main
from partition_tools.compress import REPRESENTATIVE_RULE, compress, compress_tree, is_compressed
from partition_tools.errors import SolverError
from partition_tools.validate import FIRST_MOVE_KEYS, check_leaves, validate_tree, validation_points
from runtime.controllers import ExplicitController
from runtime.tree import (LEAF_ABOVE_TOLERANCE, LEAF_BOUNDARY, LEAF_INFEASIBLE, LEAF_NO_COMMON, LEAF_OK,
                          TreeArtifact)

from support import ROOT
DI_CONFIG = ROOT / "configs" / "double_integrator.toml"
SHIPPED = ROOT / "trees" / "clutch-paper.npz"   # the paper-budget tree, uncompressed

#: cycle-record columns that may differ between the two trees (region numbering, timing)
UNCOMPARED = {"leaf", "depth", "wall", "compute_us", "latency_ms", "period_ms", "deadline_miss"}


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def di(tmp_path_factory):
    """A small built tree (double integrator: feasible and infeasible leaves, no_move -128)."""
    out = tmp_path_factory.mktemp("compress") / "di.npz"
    assert main(["build", "--config", str(DI_CONFIG), "--out", str(out), "--workers", "2", "--no-progress",
                 "--set", "tolerance.eps_a=0.02", "--set", "builder.max_depth=10"]) == 0
    return TreeArtifact.load(out)


@pytest.fixture(scope="module")
def shipped():
    return TreeArtifact.load(SHIPPED)


@pytest.fixture(scope="module")
def shipped_small(shipped, tmp_path_factory):
    """The shipped tree compressed, written and read back."""
    out = tmp_path_factory.mktemp("compress") / "clutch-compressed.npz"
    compress_tree(shipped).save(out)
    return out


def _points(tree: TreeArtifact, n: int = 20000, seed: int = 0) -> np.ndarray:
    """n uniform points of X, n points of X widened by 10 % per side (clamped by the evaluator),
    and every split threshold of the tree substituted into random points (the ``<=`` ties)."""
    rng = np.random.default_rng(seed)
    lo, hi = tree.box_lo, tree.box_hi
    w = hi - lo
    inside = lo + rng.random((n, tree.n_dim)) * w
    outside = (lo - 0.1 * w) + rng.random((n, tree.n_dim)) * 1.2 * w
    internal = np.flatnonzero(tree.split_dim >= 0)
    ties = lo + rng.random((internal.size, tree.n_dim)) * w
    ties[np.arange(internal.size), tree.split_dim[internal]] = tree.split_value[internal]
    return np.concatenate([inside, outside, ties])


def _assert_same_for_runtime(a: TreeArtifact, b: TreeArtifact, X: np.ndarray) -> None:
    la, lb = a.evaluate_many(X), b.evaluate_many(X)
    assert np.array_equal(a.leaf_u[la], b.leaf_u[lb])
    assert np.array_equal(a.leaf_feasible[la], b.leaf_feasible[lb])
    assert np.array_equal(a.leaf_status[la] == LEAF_BOUNDARY, b.leaf_status[lb] == LEAF_BOUNDARY)


# --------------------------------------------------------------------------- the shipped tree
def test_shipped_tree_17004_to_8075(shipped):
    small, st = compress(shipped)
    assert (st.regions_before, st.regions_after) == (17004, 8075)
    assert small.n_leaves == 8075 < shipped.n_leaves
    assert small.n_nodes == 2 * small.n_leaves - 1 == st.nodes_after
    assert small.depth <= shipped.depth
    assert np.all(np.isin(small.leaf_u[small.leaf_feasible], small.levels))
    assert st.feasible_regions_after == int(small.leaf_feasible.sum()) == 3695


@pytest.mark.parametrize("which", ["di", "shipped"])
def test_same_first_move_and_feasible_flag_on_dense_points(which, request):
    tree = request.getfixturevalue(which)
    small = compress_tree(tree)
    assert small.n_leaves < tree.n_leaves
    assert small.depth <= tree.depth
    X = _points(tree)
    _assert_same_for_runtime(tree, small, X)
    # the runtime's scalar path: the controller's decision (u, feasible, clamped) at a subset
    ca, cb = ExplicitController(tree), ExplicitController(small)
    for x in X[::20]:
        da, db = ca.decide(x.tolist()), cb.decide(x.tolist())
        assert (da.u, da.feasible, da.clamped) == (db.u, db.feasible, db.clamped)
        assert db.depth <= da.depth


def test_every_leaf_of_the_original_lies_in_one_merged_leaf_with_its_pair(shipped):
    """Box containment: each original leaf's box sits inside the compressed leaf found at its
    centre, and that leaf has the original's first move and feasible flag."""
    small = compress_tree(shipped)
    lo, hi = shipped.leaf_boxes()
    slo, shi = small.leaf_boxes()
    c = 0.5 * (lo + hi)
    k = small.evaluate_many(c)
    assert np.all(slo[k] <= lo) and np.all(hi <= shi[k])
    assert np.array_equal(small.leaf_u[k], shipped.leaf_u)
    assert np.array_equal(small.leaf_feasible[k], shipped.leaf_feasible)


def test_header_round_trip_and_runtime_check(shipped, shipped_small, capsys):
    small = TreeArtifact.load(shipped_small)
    again = compress_tree(shipped)
    assert small.checksum == again.checksum  # deterministic and save/load exact
    for name, arr in again.arrays().items():
        assert np.array_equal(arr, small.arrays()[name], equal_nan=arr.dtype.kind == "f"), name
    for key in ("problem_hash", "settings_hash", "levels", "horizon", "no_move", "param_names",
                "param_units", "problem", "settings"):
        assert small.header[key] == shipped.header[key], key
    assert np.array_equal(small.box_lo, shipped.box_lo) and np.array_equal(small.box_hi, shipped.box_hi)
    st = small.stats
    comp = st["compressed"]
    assert is_compressed(small) and not is_compressed(shipped)
    assert comp["from_checksum"] == comp["build_checksum"] == shipped.checksum
    assert (comp["regions_before"], comp["regions"]) == (17004, 8075)
    assert comp["depth"] == small.depth and comp["depth_before"] == shipped.depth
    assert comp["representative"] == REPRESENTATIVE_RULE
    assert st["regions"] == 8075 and st["nodes"] == small.n_nodes
    assert st["regions_ok"] == int((small.leaf_status == LEAF_OK).sum())
    assert st["build_time_s"] == shipped.stats["build_time_s"]  # the build's stats are kept
    from runtime.cli import main as runtime_main

    assert runtime_main(["check", "--tree", str(shipped_small)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["regions"] == 8075 and out["problem_hash"] == shipped.problem_hash


def test_compressing_again_changes_nothing(shipped):
    small = compress_tree(shipped)
    twice, st = compress(small)
    assert twice is small and st.merged == 0


def test_inspect_and_compress_cli(shipped_small, tmp_path, capsys):
    out = tmp_path / "c.npz"
    assert main(["compress", str(SHIPPED), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "17004 -> 8075 regions" in text
    assert TreeArtifact.load(out).checksum == TreeArtifact.load(shipped_small).checksum
    assert main(["compress", str(SHIPPED), "--out", str(tmp_path / "d.npz"), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["regions_after"] == 8075 and res["from_checksum"] == TreeArtifact.load(SHIPPED).checksum
    assert main(["inspect", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"compressed         from {res['from_checksum']} (17004 -> 8075 regions" in text
    assert main(["inspect", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["compressed"]["regions_before"] == 17004
    assert main(["inspect", str(SHIPPED)]) == 0
    assert "compressed         no" in capsys.readouterr().out
    assert main(["inspect", str(SHIPPED), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["compressed"] is None


def test_compress_refuses_to_overwrite_its_input(di, tmp_path, capsys):
    p = tmp_path / "di.npz"
    di.save(p)
    before = p.read_bytes()
    assert main(["compress", str(p), "--out", str(p)]) == 2
    assert "is the input tree" in capsys.readouterr().err
    assert p.read_bytes() == before
    assert main(["compress", str(tmp_path / "missing.npz"), "--out", str(tmp_path / "x.npz")]) == 2


# --------------------------------------------------------------------------- closed loop
def _bench(tree: Path, profile: str, out: Path, seed: int = 1) -> list[dict]:
    subprocess.run([sys.executable, "-m", "hil", "run", "--tree", str(tree), "--profile", profile,
                    "--clock", "lockstep", "--seed", str(seed), "--out", str(out), "--no-plot"],
                   cwd=ROOT, check=True, capture_output=True, timeout=600)
    with open(out / "cycles.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def _assert_same_closed_loop(shipped, small_path, profile, tmp_path):
    small = TreeArtifact.load(small_path)
    a = _bench(SHIPPED, profile, tmp_path / "full")
    b = _bench(small_path, profile, tmp_path / "small")
    assert len(a) == len(b) > 100
    for ra, rb in zip(a, b):  # commands, modes, faults and the whole trajectory bit for bit
        diff = {k for k in ra if ra[k] != rb[k]} - UNCOMPARED
        assert not diff, (ra["cycle"], diff)
    # and the recorded states (what the controller saw: the predicted state) evaluate alike
    X = np.array([[float(r[k]) for k in ("e_pred", "v_pred", "p_A_pred", "r")] for r in a])
    leaf = np.array([int(float(r["leaf"])) for r in a])
    asked = np.isfinite(X).all(axis=1) & (leaf >= 0)
    assert asked.sum() > 100
    assert np.array_equal(shipped.evaluate_many(X[asked]), leaf[asked])  # the recorded leaves
    _assert_same_for_runtime(shipped, small, X[asked])


@pytest.mark.slow
def test_closed_loop_clutch_typical_is_identical(shipped, shipped_small, tmp_path):
    _assert_same_closed_loop(shipped, shipped_small, "clutch-typical", tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("profile", ["steps", "random:1", "random:2", "random:3"])
def test_closed_loop_other_profiles_are_identical(profile, shipped, shipped_small, tmp_path):
    _assert_same_closed_loop(shipped, shipped_small, profile, tmp_path)


# --------------------------------------------------------------------------- validate
def _first_move_stats_identical(tree, samples):
    cfg = BuildConfig.from_mapping(tree.header["problem"], source="header")
    small = compress_tree(tree)
    pts = validation_points(tree, cfg, samples=samples, seed=3, workers=2)
    a = validate_tree(tree, cfg, points=pts)
    b = validate_tree(small, cfg, points=pts)
    assert {k: a[k] for k in FIRST_MOVE_KEYS} == {k: b[k] for k in FIRST_MOVE_KEYS}
    assert not a["compressed"] and b["compressed"] and b["compressed_from"] == tree.checksum
    # "K_0 feasible where P2 is feasible" is reported (the leaf's whole sequence)
    assert 0.0 < a["feasible_fraction"] <= a["leaf_feasible_fraction"] <= 1.0
    return a, b


def test_validate_first_move_statistics_survive_compression_di(di):
    a, _ = _first_move_stats_identical(di, 1500)
    assert a["first_move_equal_fraction"] > 0.5


@pytest.mark.slow
def test_validate_first_move_statistics_survive_compression_shipped(shipped):
    a, _ = _first_move_stats_identical(shipped, 1500)
    assert a["first_move_equal_fraction"] > 0.8


def test_validate_cli_marks_a_compressed_tree(di, tmp_path, capsys):
    p = tmp_path / "di-small.npz"
    compress_tree(di).save(p)
    assert main(["validate", str(p), "--samples", "200", "--workers", "1"]) == 0
    text = capsys.readouterr().out
    assert "compressed from" in text and "leaf feasible" in text and "K_0 feasible" in text


def test_check_leaves_refuses_a_compressed_tree(di):
    cfg = BuildConfig.from_mapping(di.header["problem"], source="header")
    with pytest.raises(SolverError, match="compressed"):
        check_leaves(compress_tree(di), cfg, leaves=[0], workers=1)


def test_compressed_tree_exports_to_c(di, tmp_path):
    from partition_tools.export_c import export_c

    h, c = export_c(compress_tree(di), tmp_path, prefix="small")
    assert "small_lookup" in Path(c).read_text()


# --------------------------------------------------------------------------- the merge rule
def _hand_tree(leaves):
    """A complete binary tree of depth 3 over [0, 8] x [0, 1] with 8 leaves split on x0 at
    1..7; ``leaves`` = [(u, status, eps)] * 8 (levels 1, 2, 3; no_move 0)."""
    # nodes in breadth-first order: internal 0..6, leaves 7..14
    split_dim = [0] * 7 + [-1] * 8
    split_value = [4.0, 2.0, 6.0, 1.0, 3.0, 5.0, 7.0] + [0.0] * 8
    left = [1, 3, 5, 7, 9, 11, 13] + list(range(8))
    right = [2, 4, 6, 8, 10, 12, 14] + [-1] * 8
    u = [lf[0] for lf in leaves]
    status = [lf[1] for lf in leaves]
    eps = [lf[2] for lf in leaves]
    seq = [[v] + [k % 3 + 1] * 3 if v else [0] * 4 for k, v in enumerate(u)]
    return TreeArtifact.from_arrays(
        split_dim=split_dim, split_value=split_value, left=left, right=right, box_lo=[0.0, 0.0],
        box_hi=[8.0, 1.0], leaf_u=u, leaf_sequence=seq, leaf_eps=eps,
        leaf_tolerance=[0.01] * 8, leaf_status=status, param_names=["a", "b"], param_units=["-", "-"],
        levels=[1, 2, 3], problem_hash="p" * 64, settings_hash="s" * 64, stats={"regions": 8})


OK, ABOVE, INF, NOC = LEAF_OK, LEAF_ABOVE_TOLERANCE, LEAF_INFEASIBLE, LEAF_NO_COMMON
NAN = float("nan")


def test_merge_rule_on_a_hand_made_tree():
    t = _hand_tree([
        (1, OK, 0.001), (1, ABOVE, 0.05),     # -> one leaf, the ABOVE one (worst status)
        (1, OK, 0.002), (1, OK, 0.003),       # -> one leaf (0.003); then with the pair to its left
        (2, OK, 0.0), (2, INF, NAN),          # feasible and infeasible: not merged
        (3, INF, NAN), (3, NOC, NAN),         # both infeasible, same move: merged, INFEASIBLE kept
    ])
    small, st = compress(t)
    assert st.regions_after == 4 and small.depth == 3  # leaves 4 and 5 stay at depth 3
    x = np.array([[0.5, 0.5], [3.5, 0.5], [4.5, 0.5], [5.5, 0.5], [7.5, 0.5]])
    k = small.evaluate_many(x)
    assert k[0] == k[1]  # leaves 0..3 are one region, whose record is leaf 1's (worst status)
    assert small.leaf_status[k[0]] == ABOVE and small.leaf_eps[k[0]] == 0.05
    assert small.leaf_sequence[k[0]].tolist() == t.leaf_sequence[1].tolist()
    assert small.leaf_feasible[k[2]] and not small.leaf_feasible[k[3]]
    assert small.leaf_status[k[4]] == INF and small.leaf_sequence[k[4]].tolist() == t.leaf_sequence[6].tolist()
    _assert_same_for_runtime(t, small, np.random.default_rng(0).random((2000, 2)) * [9, 1] - [0.5, 0])
    assert small.stats["regions"] == 4 and small.stats["regions_ok"] == 1


def test_merge_rule_largest_eps_then_leftmost_and_whole_tree_collapses():
    t = _hand_tree([(2, OK, 0.001)] * 3 + [(2, OK, 0.004)] + [(2, OK, 0.004)] + [(2, OK, 0.0)] * 3)
    small, st = compress(t)
    assert (small.n_leaves, small.n_nodes, small.depth) == (1, 1, 0)
    assert small.leaf_eps[0] == 0.004
    assert small.leaf_sequence[0].tolist() == t.leaf_sequence[3].tolist()  # leftmost of the tie
    assert small.evaluate([100.0, -3.0]) == (0, True)


def test_nothing_to_merge_keeps_the_tree_and_marks_it():
    t = _hand_tree([(1 + k % 3, OK, 0.0) for k in range(8)])
    small, st = compress(t)
    assert st.merged == 0 and small.n_leaves == 8
    assert np.array_equal(small.split_value, t.split_value) and is_compressed(small)


def test_checked_in_tree_is_untouched(tmp_path):
    """Compressing reads the shipped file only (its bytes stay the same)."""
    before = SHIPPED.read_bytes()
    shutil.copy(SHIPPED, tmp_path / "copy.npz")
    compress_tree(TreeArtifact.load(tmp_path / "copy.npz")).save(tmp_path / "out.npz")
    assert SHIPPED.read_bytes() == before


def test_the_shipped_tree_is_the_compressed_full_build():
    """trees/clutch.npz is `build --compress` of configs/clutch.toml; trees/clutch-full.npz the full
    tree it came from: same first move and feasible flag on 20 000 points in and around X."""
    full = TreeArtifact.load(ROOT / "trees" / "clutch-full.npz")
    shipped = TreeArtifact.load(ROOT / "trees" / "clutch.npz")
    assert shipped.stats["compressed"]["from_checksum"] == full.checksum
    assert shipped.n_leaves <= 10871 < full.n_leaves and shipped.depth <= 20
    assert shipped.problem_hash == full.problem_hash and shipped.settings_hash == full.settings_hash
    rng = np.random.default_rng(7)
    lo, hi = full.box_lo, full.box_hi
    X = lo - 0.05 * (hi - lo) + rng.random((20_000, lo.size)) * 1.1 * (hi - lo)
    _assert_same_for_runtime(full, shipped, X)
    assert np.count_nonzero(shipped.leaf_status == LEAF_BOUNDARY) > 0


def test_boundary_leaves_merge_only_with_boundary_leaves():
    """A v2 tree with every leaf status: the runtime's three leaf facts (move, feasible, boundary)
    survive compression everywhere, so the constraint recovery sees the same boundary flag."""
    from support import random_tree

    tree = random_tree(41, n_leaves=400, levels=(1, 2))   # two levels: many equal first moves
    small = compress_tree(tree)
    assert small.n_leaves < tree.n_leaves
    rng = np.random.default_rng(42)
    X = tree.box_lo + rng.random((20_000, tree.n_dim)) * (tree.box_hi - tree.box_lo)
    _assert_same_for_runtime(tree, small, X)
    ca, cb = ExplicitController(tree), ExplicitController(small)
    for x in X[::50]:
        da, db = ca.decide(x.tolist()), cb.decide(x.tolist())
        assert (da.u, da.feasible, da.boundary) == (db.u, db.feasible, db.boundary)
