"""runtime.coordinates and trees that partition z = T(x): one formula everywhere, strict files."""
from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from runtime.errors import ArtifactError
from runtime.tree import PLAIN_VERSION, SCHEMA_VERSION, TreeArtifact
from support import offset_map, random_tree


def points(tree, n: int = 3000, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    span = tree.box_hi - tree.box_lo
    return tree.box_lo - 0.1 * span + rng.random((n, tree.n_dim)) * 1.2 * span  # some outside X


def test_g_is_piecewise_linear_through_the_knots_and_constant_beyond():
    c = offset_map()
    knots = c.t0 + c.dt * np.arange(9)
    assert [c.offset(float(t)) for t in knots] == c.values.tolist()
    assert c.offset(-3.0) == c.values[0] and c.offset(7.0) == c.values[-1]
    mid = 0.5 * (knots[3] + knots[4])
    assert c.offset(float(mid)) == pytest.approx(0.5 * (c.values[3] + c.values[4]), rel=1e-15)
    s = np.linspace(-1.0, 2.0, 4001)
    assert np.array_equal(c.offsets(s), [c.offset(float(v)) for v in s])  # bitwise, vector = scalar


def test_forward_and_inverse_are_one_map_in_scalar_and_vector_form():
    c = offset_map()
    X = points(random_tree(3))
    Z = c.forward_many(X)
    assert np.array_equal(Z, [c.forward(list(x)) for x in X])
    assert np.array_equal(Z[:, :2], X[:, :2])
    np.testing.assert_allclose(c.inverse_many(Z), X, rtol=0, atol=1e-13)
    lo, hi = c.image_box([0.0, -2.0, 10.0], [1.0, 2.0, 20.0])
    inside = np.all((X >= [0.0, -2.0, 10.0]) & (X <= [1.0, 2.0, 20.0]), axis=1)
    assert np.all((Z[inside] >= lo) & (Z[inside] <= hi))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=3, max_size=3), st.lists(st.floats(0.0, 1.0), min_size=3,
                                                                       max_size=3))
def test_preimage_box_contains_the_inverse_of_every_point_of_the_box(a, b):
    c = offset_map(5)
    zlo0, zhi0 = c.image_box([0.0, -2.0, 10.0], [1.0, 2.0, 20.0])
    u, w = np.minimum(a, b), np.maximum(a, b)
    zlo, zhi = zlo0 + u * (zhi0 - zlo0), zlo0 + w * (zhi0 - zlo0)
    xlo, xhi = c.preimage_box(zlo, zhi)
    Z = zlo + np.random.default_rng(0).random((500, 3)) * (zhi - zlo)
    Z = np.vstack([Z, zlo, zhi])
    X = c.inverse_many(Z)
    assert np.all(X >= xlo) and np.all(X <= xhi)


def test_a_tree_with_coordinates_descends_in_z_after_clamping_x():
    c = offset_map()
    tree = random_tree(7, n_leaves=400, coordinates=c)
    assert tree.coordinates == c and tree.header["schema_version"] == SCHEMA_VERSION
    assert tree.partition_names == ["a", "b", "dc"] and tree.param_names == ["a", "b", "c"]
    X = points(tree)
    Xc = np.clip(X, tree.box_lo, tree.box_hi)
    Z = c.forward_many(Xc)
    zlo, zhi = tree.partition_box
    # the leaf is the one whose box (in z) holds T(clamp(x)), whatever x is
    leaves = tree.evaluate_many(X)
    lo, hi = tree.leaf_boxes()
    assert np.all((lo[leaves] <= Z) & (Z <= hi[leaves]))
    scalar = [tree.evaluate(x) for x in X]
    assert [s[0] for s in scalar] == leaves.tolist()
    assert [s[1] for s in scalar] == np.any(Xc != X, axis=1).tolist()
    assert np.all((Z >= zlo) & (Z <= zhi))
    plain = random_tree(7, n_leaves=400)
    assert plain.header["schema_version"] == PLAIN_VERSION and plain.coordinates is None
    with pytest.raises(ValueError, match="NaN"):
        tree.evaluate([0.5, float("nan"), 12.0])


def test_coordinates_survive_save_and_load_and_are_covered_by_the_checksum(tmp_path):
    tree = random_tree(8, coordinates=offset_map())
    path = tree.save(tmp_path / "t.npz")
    back = TreeArtifact.load(path)
    assert back.coordinates == tree.coordinates and back.checksum == tree.checksum
    X = points(tree, 500)
    assert np.array_equal(back.evaluate_many(X), tree.evaluate_many(X))
    with np.load(path) as npz:
        data = {k: npz[k] for k in npz.files}
    header = json.loads(data["header"].tobytes())
    header["coordinates"]["values"][3] += 1.0
    data["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    np.savez(tmp_path / "bad.npz", **data)
    with pytest.raises(ArtifactError, match="checksum mismatch"):
        TreeArtifact.load(tmp_path / "bad.npz")


@pytest.mark.parametrize("change, message", [
    (lambda h: h.update(schema_version=2), "needs schema version 3"),
    (lambda h: h["coordinates"].update(kind="shear"), "kind 'shear'"),
    (lambda h: h["coordinates"].update(axis=0), "0 at the axis 0"),
    (lambda h: h["coordinates"].update(axis=3), r"axis must be an integer in \[0, 2\]"),
    (lambda h: h["coordinates"].update(weights=[1.0, 0.0]), "2 weights for a 3-D tree"),
    (lambda h: h["coordinates"].update(dt=0.0), "dt finite and > 0"),
    (lambda h: h["coordinates"].update(values=[1.0]), "values must be 2"),
    (lambda h: h["coordinates"].update(values=[1.0, "x"]), "list of numbers"),
    (lambda h: h["coordinates"].update(t0=float("inf")), "t0 must be finite"),
    (lambda h: h["coordinates"].pop("unit"), "must have the keys"),
    (lambda h: h.update(coordinates=[1, 2]), "must be a JSON object"),
    (lambda h: h["coordinates"].update(weights=[10 ** 400, 0.5, 0.0]), "coordinates: int too large"),
    (lambda h: h["coordinates"].update(weights=[1e308, -1e308, 0.0]), r"argument s in \[-inf"),
    (lambda h: h["coordinates"].update(dt=5e-324), "t in"),
    (lambda h: h["coordinates"].update(values=[-1e308, 1e308, 0.0]), "differences of neighbouring values"),
    (lambda h: h["coordinates"].update(name="a"), "'a' is also the name of another parameter"),
])
def test_bad_coordinates_in_a_header_are_refused_with_the_reason(change, message):
    tree = random_tree(9, coordinates=offset_map())
    header = json.loads(json.dumps(tree.header))
    change(header)
    with pytest.raises(ArtifactError, match=message):
        TreeArtifact(tree.arrays(), header)


def test_a_tree_with_coordinates_pickles_and_copies_with_its_lookup():
    import copy
    import pickle

    tree = random_tree(11, n_leaves=200, coordinates=offset_map(11))
    X = points(tree, 300)
    expect = [tree.evaluate(x) for x in X]
    for other in (pickle.loads(pickle.dumps(tree)), copy.deepcopy(tree)):
        assert [other.evaluate(x) for x in X] == expect
        assert np.array_equal(other.evaluate_many(X), tree.evaluate_many(X))


def test_forward_computes_in_double_for_float32_input():
    c = offset_map()
    x = np.array([0.3, 0.7, 13.6], dtype=np.float32)
    assert c.forward(x) == c.forward([float(v) for v in x]) == c.forward_many(x[None].astype(float))[0].tolist()


def test_a_split_outside_the_partition_box_is_refused():
    tree = random_tree(10, n_leaves=30, coordinates=offset_map())
    arrays = tree.arrays()
    vals = arrays["split_value"].copy()
    root_dim = int(arrays["split_dim"][0])
    vals[0] = tree.partition_box[1][root_dim] + 1.0
    arrays["split_value"] = vals
    with pytest.raises(ArtifactError, match="not strictly inside"):
        TreeArtifact(arrays, tree.header)
