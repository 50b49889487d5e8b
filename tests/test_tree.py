"""runtime.tree (with tree_checks, lookup, hashing, tree_io): artifact format, hashes, verification
and the evaluator."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from runtime.errors import ArtifactError, ArtifactMismatch
from runtime.hashing import artifact_checksum, canonical_json, problem_hash, settings_hash
from runtime.tree import LEAF_BOUNDARY, LEAF_OK, SCHEMA_VERSION, TreeArtifact, no_move_value

from support import ROOT, FILL, HOLD, VENT, random_tree, write_tiny_tree


def reference_leaf(tree: TreeArtifact, x) -> int:
    """Point location by the leaf boxes (half-open towards the upper side)."""
    lo, hi = tree.leaf_boxes()
    x = np.clip(np.asarray(x, float), tree.box_lo, tree.box_hi)
    inside = np.all(((x > lo) | ((x == lo) & (lo == tree.box_lo))) & (x <= hi), axis=1)
    assert np.count_nonzero(inside) == 1
    return int(np.flatnonzero(inside)[0])


# --------------------------------------------------------------------------- hashes
def test_problem_hash_is_canonical():
    a = problem_hash({"M": 10, "x": [1, 2.0]}, {"N": 10, "name": "clutch", "z": -0.0})
    b = problem_hash({"x": [1.0, 2], "M": 10.0}, {"name": "clutch", "z": 0.0, "N": 10.0})
    assert a == b and len(a) == 64
    assert problem_hash({"M": 10.0}, {}) != problem_hash({"M": 10.000001}, {})
    assert problem_hash({"M": 1.0}, {}) != settings_hash({"M": 1.0}, {})
    assert canonical_json({"b": 1, "a": [True, "x"]}) == '{"a":[true,"x"],"b":1.0}'


# --------------------------------------------------------------------------- evaluator
def test_evaluate_matches_leaf_boxes_and_evaluate_many():
    tree = random_tree(1)
    rng = np.random.default_rng(2)
    X = tree.box_lo + rng.random((500, 3)) * (tree.box_hi - tree.box_lo)
    # include points exactly on split planes
    internal = np.flatnonzero(tree.split_dim >= 0)[:50]
    for k, i in enumerate(internal):
        X[k, tree.split_dim[i]] = tree.split_value[i]
    leaves = tree.evaluate_many(X)
    for x, leaf in zip(X, leaves):
        got, clamped = tree.evaluate(x)
        assert got == leaf == reference_leaf(tree, x)
        assert clamped is False
    assert tree.n_leaves == 60 and tree.n_nodes == 119
    assert tree.depth == int(tree.leaf_depth.max())
    assert tree.leaf_depth.min() >= 1


def test_evaluate_clamps_points_outside_and_rejects_nan():
    tree = random_tree(3)
    leaf, clamped = tree.evaluate([5.0, -10.0, 15.0])
    assert clamped is True
    assert leaf == tree.evaluate([1.0, -2.0, 15.0])[0]
    assert tree.evaluate_many([[5.0, -10.0, 15.0]])[0] == leaf
    with pytest.raises(ValueError, match="NaN"):
        tree.evaluate([0.5, float("nan"), 15.0])
    for k in range(3):  # NaN in any coordinate, wherever the other coordinates lead
        for x in ([0.0, -2.0, 10.0], [1.0, 2.0, 20.0], [0.5, 0.1, 12.0]):
            bad = list(x)
            bad[k] = float("nan")
            with pytest.raises(ValueError, match=f"coordinate {k} .*NaN"):
                tree.evaluate(bad)
    inf = float("inf")
    assert tree.evaluate([inf, -inf, 15.0]) == (tree.evaluate([1.0, -2.0, 15.0])[0], True)
    with pytest.raises(ValueError, match="coordinates"):
        tree.evaluate([0.5, 0.0])


def test_points_outside_x_get_the_leaf_of_their_clamped_point_from_any_sequence():
    tree = random_tree(8, n_leaves=150)
    rng = np.random.default_rng(9)
    width = tree.box_hi - tree.box_lo
    X = tree.box_lo - 2 * width + rng.random((2000, 3)) * 5 * width
    Xc = np.clip(X, tree.box_lo, tree.box_hi)
    outside = np.any(Xc != X, axis=1)
    assert 0.5 < outside.mean() < 1.0
    expect = [(reference_leaf(tree, xc), bool(o)) for xc, o in zip(Xc, outside)]
    assert [tree.evaluate(x) for x in X] == expect  # numpy rows
    assert [tree.evaluate(x.tolist()) for x in X] == expect  # lists of floats
    assert [tree.evaluate(tuple(x)) for x in X] == expect
    # float32 values would compare in float32 against a float split: each is converted first
    internal = np.flatnonzero(tree.split_dim >= 0)
    X32 = np.tile(((tree.box_lo + tree.box_hi) / 2).astype(np.float32), (internal.size, 1))
    X32[np.arange(internal.size), tree.split_dim[internal]] = tree.split_value[internal]  # rounded
    expect32 = [tree.evaluate(x.astype(np.float64).tolist()) for x in X32]
    assert [tree.evaluate(list(x)) for x in X32] == expect32 == [tree.evaluate(x) for x in X32]
    assert np.array_equal(tree.evaluate_many(X), [leaf for leaf, _ in expect])


def test_evaluate_uses_at_most_depth_comparisons():
    tree = random_tree(4, n_leaves=200)
    # count comparisons by walking the lists like evaluate does
    rng = np.random.default_rng(5)
    for x in tree.box_lo + rng.random((200, 3)) * (tree.box_hi - tree.box_lo):
        i, count = 0, 0
        while tree.split_dim[i] >= 0:
            i = tree.left[i] if x[tree.split_dim[i]] <= tree.split_value[i] else tree.right[i]
            count += 1
        assert count <= tree.depth
        assert tree.left[i] == tree.evaluate(x)[0]
        assert count == tree.leaf_depth[tree.left[i]]


# --------------------------------------------------------------------------- save / load
def test_save_load_roundtrip_evaluates_identically(tmp_path):
    tree = random_tree(6)
    path = tree.save(tmp_path / "t.npz")
    back = TreeArtifact.load(path)
    for name, arr in tree.arrays().items():
        np.testing.assert_array_equal(arr, back.arrays()[name])
        assert arr.dtype == back.arrays()[name].dtype
    assert back.checksum == tree.checksum
    assert back.header == tree.header
    X = np.random.default_rng(7).uniform(-3, 21, size=(300, 3))
    np.testing.assert_array_equal(back.evaluate_many(X), tree.evaluate_many(X))
    assert [back.evaluate(x) for x in X[:50]] == [tree.evaluate(x) for x in X[:50]]
    assert back.n_leaves == 60
    # no pickle anywhere: the archive loads with allow_pickle=False and has only plain dtypes
    with np.load(path, allow_pickle=False) as npz:
        assert all(npz[k].dtype != object for k in npz.files)


def test_load_refuses_missing_and_non_npz(tmp_path):
    with pytest.raises(ArtifactError, match="no such file"):
        TreeArtifact.load(tmp_path / "nope.npz")
    (tmp_path / "x.npz").write_text("hello")
    with pytest.raises(ArtifactError, match="not an npz"):
        TreeArtifact.load(tmp_path / "x.npz")
    (tmp_path / "e.npz").write_bytes(b"")
    with pytest.raises(ArtifactError, match="not an npz"):
        TreeArtifact.load(tmp_path / "e.npz")


def test_load_refuses_truncated(tmp_path):
    path = random_tree(8).save(tmp_path / "t.npz")
    data = path.read_bytes()
    for cut in (len(data) // 3, len(data) - 30):
        (tmp_path / "cut.npz").write_bytes(data[:cut])
        with pytest.raises(ArtifactError, match="truncated or corrupt"):
            TreeArtifact.load(tmp_path / "cut.npz")


def _rewrite(path: Path, out: Path, **changes):
    with np.load(path, allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    arrays.update(changes)
    np.savez_compressed(out, **arrays)
    return out


def test_load_refuses_checksum_mismatch(tmp_path):
    path = random_tree(9).save(tmp_path / "t.npz")
    with np.load(path, allow_pickle=False) as npz:
        vals = npz["split_value"].copy()
    vals[0] += 1e-9
    bad = _rewrite(path, tmp_path / "bad.npz", split_value=vals)
    with pytest.raises(ArtifactError, match="checksum mismatch"):
        TreeArtifact.load(bad)


def _with_header(path: Path, out: Path, mutate) -> Path:
    """Rewrite the header (and a matching checksum) to test the structural checks."""
    with np.load(path, allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    header = json.loads(arrays.pop("header").tobytes())
    arrays.pop("checksum")
    extra = mutate(header, arrays) or {}
    arrays.update(extra)
    hb = json.dumps(header, sort_keys=True).encode()
    arrays["header"] = np.frombuffer(hb, np.uint8)
    body = {k: v for k, v in arrays.items() if k != "header"}
    arrays["checksum"] = np.frombuffer(artifact_checksum(hb, body).encode(), np.uint8)
    np.savez_compressed(out, **arrays)
    return out


def test_load_refuses_wrong_schema_and_bad_structure(tmp_path):
    path = random_tree(10).save(tmp_path / "t.npz")

    def version(h, a):
        h["schema_version"] = SCHEMA_VERSION + 1
    with pytest.raises(ArtifactError, match="schema version"):
        TreeArtifact.load(_with_header(path, tmp_path / "v.npz", version))

    def shapes(h, a):
        return {"leaf_eps": a["leaf_eps"][:-1]}
    with pytest.raises(ArtifactError, match="shape"):
        TreeArtifact.load(_with_header(path, tmp_path / "s.npz", shapes))

    def cycle(h, a):
        left = a["left"].copy()
        i = int(np.flatnonzero(a["split_dim"] >= 0)[3])
        left[i] = 0  # points back to the root
        return {"left": left}
    with pytest.raises(ArtifactError, match="children"):
        TreeArtifact.load(_with_header(path, tmp_path / "c.npz", cycle))

    def dangling(h, a):
        right = a["right"].copy()
        right[0] = len(right) + 5
        return {"right": right}
    with pytest.raises(ArtifactError, match="children"):
        TreeArtifact.load(_with_header(path, tmp_path / "d.npz", dangling))

    def split_outside(h, a):
        value = a["split_value"].copy()
        child = int(a["left"][0])  # an internal node below the root's left half
        assert a["split_dim"][child] >= 0
        value[child] = 1e9  # beyond the box of its node: its right half would be empty
        return {"split_value": value}
    with pytest.raises(ArtifactError, match="strictly inside"):
        TreeArtifact.load(_with_header(path, tmp_path / "o.npz", split_outside))

    def missing(h, a):
        a.pop("leaf_u")
    with pytest.raises(ArtifactError, match="missing"):
        TreeArtifact.load(_with_header(path, tmp_path / "m.npz", missing))


def test_version_1_trees_load_but_may_not_hold_boundary_leaves(tmp_path):
    tree = random_tree(12)
    assert np.any(tree.leaf_status == LEAF_BOUNDARY) and tree.header["schema_version"] == 2
    assert np.all(tree.leaf_feasible[tree.leaf_status == LEAF_BOUNDARY])
    path = tree.save(tmp_path / "t.npz")

    def v1(h, a):
        h["schema_version"] = 1
    with pytest.raises(ArtifactError, match=r"leaf_status outside 0\.\.3"):
        TreeArtifact.load(_with_header(path, tmp_path / "v1.npz", v1))

    def v1_without_boundary(h, a):
        h["schema_version"] = 1
        st = a["leaf_status"].copy()
        st[st == LEAF_BOUNDARY] = LEAF_OK
        return {"leaf_status": st}
    old = TreeArtifact.load(_with_header(path, tmp_path / "v1ok.npz", v1_without_boundary))
    np.testing.assert_array_equal(old.leaf_feasible, tree.leaf_feasible)


def test_check_matches_names_what_differs(tmp_path):
    tree = random_tree(11)
    tree.check_matches(problem_hash="p" * 64, box=(tree.box_lo, tree.box_hi), levels=[1, 2, 3], horizon=4)
    with pytest.raises(ArtifactMismatch, match="problem hash"):
        tree.check_matches(problem_hash="q" * 64)
    with pytest.raises(ArtifactMismatch, match="box X"):
        tree.check_matches(box=(tree.box_lo, tree.box_hi + 1))
    with pytest.raises(ArtifactMismatch, match="levels"):
        tree.check_matches(levels=[1, 3])
    with pytest.raises(ArtifactMismatch, match="horizon"):
        tree.check_matches(horizon=10)
    assert issubclass(ArtifactMismatch, ArtifactError)


def test_levels_containing_zero_use_another_no_move():
    tree = random_tree(12, levels=(-1, 0, 1))
    assert tree.no_move == no_move_value([-1, 0, 1]) != 0
    assert set(np.unique(tree.leaf_u[tree.leaf_feasible])) <= {-1, 0, 1}


def test_runtime_tree_imports_only_numpy_stdlib_and_qempc():
    import ast
    import sys

    for mod in ("tree.py", "tree_checks.py", "lookup.py", "hashing.py", "tree_io.py", "coordinates.py",
                "jsonsafe.py"):
        src = (ROOT / "runtime" / mod).read_text()
        for node in ast.walk(ast.parse(src)):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""] if node.level == 0 else []
            for name in names:
                top = name.split(".")[0]
                assert top in ("numpy", "qempc") or top in sys.stdlib_module_names, f"{mod} imports {name}"


# ------------------------------------------------------------------------ bad headers (issue 9)
def _with_raw_header(path: Path, out: Path, header_bytes: bytes) -> Path:
    """Replace the header by raw bytes with a valid checksum (a well-formed file with a bad header)."""
    with np.load(path, allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    arrays.pop("header")
    arrays.pop("checksum")
    arrays["checksum"] = np.frombuffer(artifact_checksum(header_bytes, arrays).encode(), np.uint8)
    arrays["header"] = np.frombuffer(header_bytes, np.uint8)
    np.savez_compressed(out, **arrays)
    return out


@pytest.mark.parametrize("field, value, expected", [
    ("horizon", "ten", "an integer >= 1"),
    ("horizon", 0, "an integer >= 1"),
    ("horizon", True, "an integer >= 1"),
    ("levels", "abc", "a non-empty list of integers"),
    ("levels", [1, "2", 3], "a non-empty list of integers"),
    ("param_names", 5, "a list of strings"),
    ("param_units", [1, 2, 3], "a list of strings"),
    ("no_move", None, "an integer"),
    ("problem_hash", 7, "a string"),
    ("schema_version", "1", None),
    ("stats", [1], "a JSON object"),
])
def test_wrongly_typed_header_fields_are_an_artifact_error_naming_the_field(tmp_path, field, value, expected):
    path = random_tree(12).save(tmp_path / "t.npz")

    def mutate(h, a):
        h[field] = value
    bad = _with_header(path, tmp_path / "bad.npz", mutate)      # checksum valid
    with pytest.raises(ArtifactError) as info:
        TreeArtifact.load(bad)
    msg = str(info.value)
    if expected is None:                                       # refused by the schema version check
        assert "schema version" in msg
    else:
        assert f"header field {field!r}" in msg and expected in msg
    assert "\n" not in msg


def test_deeply_nested_header_json_is_an_artifact_error(tmp_path):
    path = random_tree(13).save(tmp_path / "t.npz")
    with np.load(path, allow_pickle=False) as npz:
        header = json.loads(npz["header"].tobytes())
    text = json.dumps(header, sort_keys=True)
    for depth in (100, 200_000):         # deeper than allowed; deeper than Python's recursion limit
        deep = text[:-1] + ', "zz": ' + "[" * depth + "]" * depth + "}"
        bad = _with_raw_header(path, tmp_path / f"deep{depth}.npz", deep.encode())
        with pytest.raises(ArtifactError, match="nests"):
            TreeArtifact.load(bad)
    with pytest.raises(ArtifactError, match="nests"):
        nested: list = []
        for _ in range(50):
            nested = [nested]
        TreeArtifact(random_tree(13).arrays(), {**random_tree(13).header, "stats": {"x": nested}})


def test_tiny_tree_is_a_valid_artifact(tmp_path):
    path = write_tiny_tree(tmp_path / "tiny.npz")
    tree = TreeArtifact.load(path)
    assert tree.n_leaves == 6
    # FILL for a large positive error at rest, VENT for a large negative one, HOLD near zero
    assert tree.leaf_u[tree.evaluate([0.004, 0.0, 3e5, 0.01])[0]] == FILL
    assert tree.leaf_u[tree.evaluate([-0.004, 0.0, 3e5, 0.01])[0]] == VENT
    assert tree.leaf_u[tree.evaluate([0.0, 0.0, 3e5, 0.01])[0]] == HOLD
    assert not tree.leaf_feasible[tree.evaluate([0.0, 0.0, 3e5, 0.024])[0]]
