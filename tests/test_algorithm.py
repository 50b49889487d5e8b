"""Procedure 1, Algorithm 1 and the builder: correctness against the exact solver / brute force,
determinism (workers, wave size), checkpoint + resume."""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from partition_tools.algorithm import (BOUNDARY, BoxState, Leaf, Settings, SplitNode, decide_boundary,
                                       decide_points, decide_procedure2, screen_tolerance, tolerance)
from partition_tools.build_config import BuildConfig
from partition_tools.builder import Builder, build
from partition_tools.summary import tree_summary
from partition_tools.errors import BuildError, PartitionConfigError
from partition_tools.points import GRID_FULL, Grid, grid_points, point_keys, procedure1
from partition_tools.validate import check_leaves, leaf_point_sets
from runtime.tree import (LEAF_ABOVE_TOLERANCE, LEAF_BOUNDARY, LEAF_INFEASIBLE, LEAF_NO_COMMON, LEAF_OK,
                          TreeArtifact)

from support import ROOT
DI_CONFIG = ROOT / "configs" / "double_integrator.toml"
CLUTCH_CONFIG = ROOT / "configs" / "clutch.toml"


def di_config(**builder) -> BuildConfig:
    cfg = BuildConfig.from_toml(DI_CONFIG)
    return cfg.replace(builder={**cfg.builder, **builder}) if builder else cfg


def clutch_small(**builder) -> BuildConfig:
    """The clutch on a small box at the stroke's end (y = r - e up to 29 mm > y_max): a
    coarse, quick build with a feasibility boundary."""
    cfg = BuildConfig.from_toml(CLUTCH_CONFIG)
    prob = {**cfg.problem, "box_lo": [-0.005, -0.02, 300000.0, 0.020],
            "box_hi": [0.005, 0.05, 600000.0, 0.024]}
    base = {k: v for k, v in cfg.builder.items() if not k.startswith(("focus", "boundary", "leaf_fit"))}
    return cfg.replace(problem=prob, tolerance={"eps_a": 0.05, "eps_r": 0.2},
                       builder={**base, "max_depth": 6, "max_depth_tolerance": 4, "max_depth_boundary": 6,
                                "min_size": 0.0625, **builder})


@pytest.fixture(scope="module")
def di_tree() -> TreeArtifact:
    return build(di_config(), workers=1, progress=False)


# --------------------------------------------------------------------------- Procedure 1
def test_procedure1_point_set():
    lo, hi = np.array([0.0, -1.0, 2.0]), np.array([1.0, 1.0, 3.0])
    V0 = procedure1(lo, hi, scales=[0.5])
    n = 3
    assert V0.shape == (2 * (2 ** n + 2 * n) + 1, n)  # centre + 2 x (vertices + facet centres)
    np.testing.assert_array_equal(V0[0], (lo + hi) / 2)
    corners = {tuple(c) for c in itertools.product(*zip(lo, hi))}
    assert corners <= {tuple(r) for r in V0}
    inner = (lo + hi) / 2 + 0.25 * (hi - lo) * np.array([-1, -1, -1])
    assert any(np.allclose(r, inner) for r in V0)
    assert procedure1(lo, hi, scales=[]).shape == (1 + 2 ** n + 2 * n, n)
    assert procedure1(lo, hi, scales=[0.6, 0.3]).shape == (3 * (2 ** n + 2 * n) + 1, n)
    with pytest.raises(ValueError):
        procedure1(lo, hi, scales=[0.3, 0.6])  # not nested


X_LO, X_HI = np.array([-0.005, -0.05, 101300.0, 0.0001]), np.array([0.005, 0.15, 950000.0, 0.024])
KNOTTED = Grid.from_knots(X_LO, X_HI, ("e", "v", "p_A", "r"),
                          {"e": [-0.0025, -0.0012, -0.0005, 0.0, 0.0005, 0.0012, 0.0025],
                           "p_A": [250000.0, 400000.0, 600000.0]})


@pytest.mark.parametrize("grid", [Grid.uniform(X_LO, X_HI), KNOTTED], ids=["uniform", "knots"])
def test_shared_points_of_neighbouring_boxes_are_bitwise_identical(grid):
    rng = np.random.default_rng(0)
    for _ in range(20):
        w = GRID_FULL >> int(rng.integers(2, 8))
        ilo = rng.integers(0, GRID_FULL // w - 1, 4) * w
        ihi = ilo + w
        d = int(rng.integers(4))
        jlo, jhi = ilo.copy(), ihi.copy()
        jlo[d], jhi[d] = ihi[d], ihi[d] + w  # the neighbour across face d
        a, b = grid_points(ilo, ihi), grid_points(jlo, jhi)
        shared = set(point_keys(a)) & set(point_keys(b))
        assert len(shared) >= 2 ** 3  # the vertices of the shared face at least
        pa = {k: x for k, x in zip(point_keys(a), grid.to_physical(a))}
        pb = {k: x for k, x in zip(point_keys(b), grid.to_physical(b))}
        for k in shared:
            assert pa[k].tobytes() == pb[k].tobytes()
    # faces map exactly onto X and back, every grid row round-trips
    g = np.array([[0, GRID_FULL, GRID_FULL // 3, 1]])
    x = grid.to_physical(g)
    assert x[0, 0] == X_LO[0] and x[0, 1] == X_HI[1]
    np.testing.assert_array_equal(grid.to_grid(x), g)
    G = rng.integers(0, GRID_FULL + 1, (5000, 4))
    near = np.array([j * GRID_FULL // 8 + o for j in range(9) for o in range(-50, 51)
                     if 0 <= j * GRID_FULL // 8 + o <= GRID_FULL])   # the cells around knots and faces
    G = np.concatenate([G, np.repeat(near[:, None], 4, axis=1)])
    np.testing.assert_array_equal(grid.to_grid(grid.to_physical(G)), G)
    assert np.all(np.diff(grid.to_physical(np.sort(G, axis=0)), axis=0) > 0)   # strictly monotone


def test_the_uniform_grid_is_the_affine_map_and_knots_place_the_bisections():
    rng = np.random.default_rng(1)
    G = rng.integers(0, GRID_FULL + 1, (1000, 4))
    affine = X_LO + (X_HI - X_LO) * (G.astype(float) / GRID_FULL)
    np.testing.assert_array_equal(Grid.uniform(X_LO, X_HI).to_physical(G), affine)
    # e has 8 knot intervals, p_A 4: the bisections of the grid are the knots, exactly
    eighths = np.arange(9) * (GRID_FULL // 8)
    assert KNOTTED.axis_to_physical(eighths, 0).tolist() == [
        -0.005, -0.0025, -0.0012, -0.0005, 0.0, 0.0005, 0.0012, 0.0025, 0.005]
    assert KNOTTED.axis_to_physical(np.arange(5) * (GRID_FULL // 4), 2).tolist() == [
        101300.0, 250000.0, 400000.0, 600000.0, 950000.0]
    # between knots the map is linear: the middle of [0, 0.5] mm, and v stays uniform
    assert KNOTTED.dims_to_physical(np.array([GRID_FULL // 2, 9 * GRID_FULL // 16]), np.array([1, 0])).tolist() \
        == [0.05, 0.00025]


@pytest.mark.parametrize("knots, match", [
    ({"x": [0.0, 1.0]}, "unknown axis 'x'"),
    ({"e": [0.001, 0.0]}, r"e: knots must be finite and strictly increasing, got \[-0.005, 0.001"),
    ({"e": [-0.005, 0.0]}, r"e: knots must lie strictly between box_lo -0.005 and box_hi 0.005"),
    ({"e": list(np.linspace(-0.004, 0.004, 5000))}, "e: need 2 to 4097 knots with the faces, got 5002"),
    ({"e": [-0.001, 0.001]}, r"e: 2 knots give 3 intervals; use 2\^j - 1 knots"),
    ({"p_A": [500000.0, 500000.00001, 500000.00002]}, r"p_A: the interval \[500000.0, 500000.00001\] is too narrow")])
def test_bad_grid_knots_are_refused_naming_the_axis(knots, match):
    with pytest.raises(ValueError, match=match):
        Grid.from_knots(X_LO, X_HI, ("e", "v", "p_A", "r"), knots)
    s = Settings.from_tables({}, {"grid_knots": knots}, 4, "c.toml")
    with pytest.raises(PartitionConfigError, match=r"c.toml: \[builder\] grid_knots: " + match):
        s.grid(X_LO, X_HI, ("e", "v", "p_A", "r"))
    with pytest.raises(PartitionConfigError, match=r"c.toml: \[builder.grid_knots\] e: expected a list"):
        Settings.from_tables({}, {"grid_knots": {"e": "fine"}}, 4, "c.toml")


# --------------------------------------------------------------------------- decisions
def _state(feasible, n=2, depth=0, width=GRID_FULL):
    G = grid_points(np.zeros(n, np.int64), np.full(n, width, np.int64), [0.5])
    Q = G.shape[0]
    feas = np.zeros(Q, bool)
    feas[list(feasible)] = True
    V = np.where(feas, 1.0, np.inf)
    U = np.where(feas[:, None], 1, 0).astype(np.int8) * np.ones((Q, 3), np.int8)
    return BoxState(ilo=np.zeros(n, np.int64), ihi=np.full(n, width, np.int64), depth=depth, G=G,
                    V=V, U=U, feasible=feas)


def _leaves_of(node):
    if node is None:
        return 1
    return _leaves_of(node.left) + _leaves_of(node.right)


def test_rule1_only_centre_feasible_splits_into_2n_boxes():
    s = Settings.from_tables({}, {"min_size": 1 / 64}, 2)
    dec = decide_points(_state([0]), s)
    assert isinstance(dec, SplitNode) and _leaves_of(dec) == 4
    assert dec.value == GRID_FULL // 2 and dec.left.value == GRID_FULL // 2
    assert {dec.dim, dec.left.dim} == {0, 1}


def test_rule1_infeasible_centre_bisects_and_size_limit_makes_leaf():
    s = Settings.from_tables({}, {"min_size": 1 / 64, "min_size_infeasible": 0.0}, 2)
    dec = decide_points(_state([1, 2]), s)  # centre infeasible
    assert isinstance(dec, SplitNode) and _leaves_of(dec) == 2 and dec.value == GRID_FULL // 2
    leaf = decide_points(_state([0, 1], width=GRID_FULL // 64), s)  # at the minimum size
    assert isinstance(leaf, Leaf) and leaf.status == LEAF_INFEASIBLE
    np.testing.assert_array_equal(leaf.sequence, [1, 1, 1])  # centre's optimum as fallback
    leaf = decide_points(_state([1, 2], depth=17), s)  # at the maximum depth
    assert isinstance(leaf, Leaf) and leaf.status == LEAF_INFEASIBLE and np.all(leaf.sequence == 0)


def test_rule1_splits_through_a_feasible_point_separating_infeasible_ones():
    s = Settings.from_tables({}, {"min_size": 1 / 64}, 2)
    st = _state([])
    x = st.G[:, 0]
    st.feasible = x <= GRID_FULL * 3 // 4  # infeasible beyond three quarters of axis 0
    st.V = np.where(st.feasible, 1.0, np.inf)
    dec = decide_points(st, s)
    assert isinstance(dec, SplitNode) and dec.dim == 0 and dec.value == GRID_FULL * 3 // 4


def test_all_infeasible_small_box_stops_early():
    s = Settings.from_tables({}, {"min_size": 1 / 64, "min_size_infeasible": 0.25}, 2)
    assert isinstance(decide_points(_state([], width=GRID_FULL // 2), s), SplitNode)
    leaf = decide_points(_state([], width=GRID_FULL // 4), s)
    assert isinstance(leaf, Leaf) and leaf.status == LEAF_INFEASIBLE


def test_boundary_box_at_the_size_limit_keeps_K0_of_its_feasible_points():
    paper = Settings.from_tables({}, {"min_size": 1 / 64, "min_size_infeasible": 0.0}, 2)
    s = Settings.from_tables({}, {"min_size": 1 / 64, "min_size_infeasible": 0.0,
                                  "boundary_leaves": "feasible_points"}, 2)
    st = _state([0, 1, 2], depth=17)
    assert decide_points(st, paper).status == LEAF_INFEASIBLE  # the paper's default
    assert decide_points(st, s) == BOUNDARY
    assert isinstance(decide_points(_state([0, 1, 2]), s), SplitNode)  # not at the limit: rule 1
    assert decide_points(_state([], depth=17), s).status == LEAF_INFEASIBLE  # nothing feasible
    st.V = np.where(st.feasible, [2.0, 1.0, 3.0] + [np.inf] * (st.G.shape[0] - 3), np.inf)
    st.K, st.p2_feasible, st.J = np.array([1, 2, 3], np.int8), True, np.array([2.0, 1.5, 3.0])
    leaf = decide_boundary(st, s)
    assert leaf.status == LEAF_BOUNDARY and leaf.sequence.tolist() == [1, 2, 3]
    assert leaf.eps == pytest.approx(0.5) and leaf.tolerance == pytest.approx(max(0.001, 0.02 * 1.0))
    st.p2_feasible = False  # no common sequence on the feasible points
    assert decide_boundary(st, s).status == LEAF_INFEASIBLE
    with pytest.raises(PartitionConfigError, match="boundary_leaves"):
        Settings.from_tables({}, {"boundary_leaves": "maybe"}, 2)


@pytest.mark.slow
def test_boundary_leaves_give_the_feasible_states_of_infeasible_leaves_a_checked_move():
    paper = build(clutch_small(), workers=1, progress=False)
    tree = build(clutch_small(boundary_leaves="feasible_points"), workers=1, progress=False)
    np.testing.assert_array_equal(tree.split_dim, paper.split_dim)  # same partition
    np.testing.assert_array_equal(tree.split_value, paper.split_value)
    changed = tree.leaf_status != paper.leaf_status
    assert np.count_nonzero(tree.leaf_status == LEAF_BOUNDARY) > 10
    assert np.all(paper.leaf_status[changed] == LEAF_INFEASIBLE)
    assert np.all(tree.leaf_status[changed] == LEAF_BOUNDARY)
    report = check_leaves(tree, clutch_small(boundary_leaves="feasible_points"),
                          np.flatnonzero(changed), workers=1)
    assert report["checked"] == np.count_nonzero(changed)
    assert report["infeasible_K0"] == [] and report["eps_mismatch"] == []


def test_step7_tolerance_and_limits():
    s = Settings.from_tables({"eps_a": 0.001, "eps_r": 0.02}, {"min_size": 1 / 64}, 2)
    st = _state(range(17))
    st.V = np.linspace(0.2, 1.0, st.G.shape[0])
    assert tolerance(st.V, s) == pytest.approx(max(0.001, 0.02 * 0.2))
    st.K, st.p2_feasible = np.array([1, 1, 1], np.int8), True
    st.J = st.V + 0.003
    leaf = decide_procedure2(st, s)
    assert isinstance(leaf, Leaf) and leaf.status == LEAF_OK and leaf.eps == pytest.approx(0.003)
    st.J = st.V + 0.01
    assert isinstance(decide_procedure2(st, s), SplitNode)
    st.depth = 17
    leaf = decide_procedure2(st, s)
    assert leaf.status == LEAF_ABOVE_TOLERANCE and leaf.eps == pytest.approx(0.01)
    st.p2_feasible, st.J = False, None
    assert decide_procedure2(st, s).status == LEAF_NO_COMMON


def test_settings_validation_names_the_key():
    with pytest.raises(PartitionConfigError, match=r"\[builder\] split_rule"):
        Settings.from_tables({}, {"split_rule": "random"}, 4, "c.toml")
    with pytest.raises(PartitionConfigError, match=r"\[builder\] min_size"):
        Settings.from_tables({}, {"min_size": [0.1, 0.1]}, 4, "c.toml")
    with pytest.raises(PartitionConfigError, match=r"\[builder\] unknown key"):
        Settings.from_tables({}, {"max_dept": 3}, 4, "c.toml")
    with pytest.raises(PartitionConfigError, match=r"\[tolerance\] eps_a"):
        Settings.from_tables({"eps_a": "x"}, {}, 4, "c.toml")
    with pytest.raises(PartitionConfigError, match=r"\[builder\] max_depth"):
        Settings.from_tables({}, {"max_depth": 0}, 4, "c.toml")


def test_screen_matches_brute_force_on_small_instance():
    from partition_tools.solver import enumerate_all, evaluate_sequences

    problem = di_config().make_problem()
    N, L = problem.horizon, problem.n_levels
    every = np.array(list(itertools.product(problem.levels.tolist(), repeat=N)), dtype=np.int8)
    rng = np.random.default_rng(3)
    answers = []
    for _ in range(25):
        w = GRID_FULL >> int(rng.integers(2, 6))
        ilo = rng.integers(0, GRID_FULL - w, 2)
        X = Grid.uniform(problem.box_lo, problem.box_hi).to_physical(grid_points(ilo, ilo + w, [0.5]))
        ref = enumerate_all(problem, X)
        if not ref.feasible.all():
            continue
        tol = 0.02
        J, F = evaluate_sequences(problem, every, X)
        brute = bool(np.any(F.all(axis=1) & (np.max(J - ref.V[None, :], axis=1) <= tol)))
        found, K, _ = screen_tolerance(problem, X, ref.V, tol)
        assert found == brute
        if found:
            jk = J[np.flatnonzero((every == K).all(axis=1))[0]]
            assert np.max(jk - ref.V) <= tol * (1 + 1e-9)
        answers.append(found)
    assert len(answers) >= 10 and any(answers) and not all(answers)


# --------------------------------------------------------------------------- whole builds
@pytest.mark.slow
def test_small_instance_tree_against_brute_force(di_tree):
    """Every feasible leaf: K_0 feasible at all its V_0 points and (LEAF_OK) within its
    tolerance of the brute-force optimum there; dense samples mostly within tolerance."""
    from partition_tools.solver import enumerate_all, evaluate_sequence

    tree = di_tree
    problem = di_config().make_problem()
    assert tree.depth <= 14 and tree.n_leaves > 50
    sets = leaf_point_sets(tree)
    ok = np.flatnonzero(tree.leaf_feasible)
    assert ok.size > 0.5 * tree.n_leaves
    for leaf in ok:
        X = sets[leaf]
        ref = enumerate_all(problem, X)
        J, F = evaluate_sequence(problem, tree.leaf_sequence[leaf], X)
        assert F.all() and ref.feasible.all()
        err = np.max(J - ref.V)
        assert err == pytest.approx(tree.leaf_eps[leaf], abs=1e-12)
        if tree.leaf_status[leaf] == LEAF_OK:
            assert err <= tree.leaf_tolerance[leaf]
            assert tree.leaf_tolerance[leaf] == pytest.approx(max(0.01, 0.05 * ref.V.min()))
    # dense sampling: in LEAF_OK regions the sequence is near-optimal almost everywhere
    rng = np.random.default_rng(4)
    X = tree.box_lo + rng.random((3000, 2)) * (tree.box_hi - tree.box_lo)
    ref = enumerate_all(problem, X)
    leaves = tree.evaluate_many(X)
    inside = (tree.leaf_status[leaves] == LEAF_OK) & ref.feasible
    good = 0
    for leaf in np.unique(leaves[inside]):
        rows = np.flatnonzero(inside & (leaves == leaf))
        J, F = evaluate_sequence(problem, tree.leaf_sequence[leaf], X[rows])
        good += int(np.count_nonzero(F & (J - ref.V[rows] <= np.maximum(0.01, 0.05 * ref.V[rows]))))
    assert inside.sum() > 1000
    assert good / inside.sum() > 0.9


@pytest.mark.slow   # builds a tree
def test_a_build_on_grid_knots_splits_at_them_and_its_leaves_check_out(tmp_path):
    """[builder] grid_knots: the bisections of e fall on the knots +-0.1 (not dyadic in
    [-1, 1]), every split is a grid point of depth <= max_depth, and the V_0 that
    validation regenerates on that grid from the saved tree is the build's (check_leaves
    recomputes eps_0)."""
    cfg = di_config(max_depth=8, grid_knots={"e": [-0.1, 0.0, 0.1]})
    build(cfg, out=tmp_path / "knots.npz", workers=1, progress=False)
    tree = TreeArtifact.load(tmp_path / "knots.npz")
    assert tree.settings["builder"]["grid_knots"] == {"e": [-0.1, 0.0, 0.1]}
    grid = cfg.make_settings(2).grid(tree.box_lo, tree.box_hi, tree.param_names)
    internal = tree.split_dim >= 0
    dims, values = tree.split_dim[internal].astype(np.int64), tree.split_value[internal]
    g = grid.to_grid(np.where(dims[:, None] == np.arange(2), values[:, None], 0.0))[np.arange(dims.size), dims]
    np.testing.assert_array_equal(grid.dims_to_physical(g, dims), values)
    assert np.all(g % (GRID_FULL >> 8) == 0)
    assert {-0.1, 0.1} <= set(values[dims == 0].tolist())
    plain = build(di_config(max_depth=8), workers=1, progress=False)
    assert not {-0.1, 0.1} & set(plain.split_value[plain.split_dim == 0].tolist())
    res = check_leaves(tree, cfg, workers=1)
    assert res["checked"] == int(np.count_nonzero(tree.leaf_feasible)) > 20
    assert res["infeasible_K0"] == [] and res["eps_mismatch"] == []


@pytest.mark.slow
def test_workers_and_wave_size_do_not_change_the_tree(di_tree):
    cfg = di_config()
    two = build(cfg, workers=2, progress=False, wave_size=37, chunk_points=5)
    for name, arr in di_tree.arrays().items():
        np.testing.assert_array_equal(arr, two.arrays()[name], err_msg=name)


@pytest.mark.slow
def test_interrupted_build_resumes_to_identical_tree(tmp_path, di_tree):
    cfg = di_config()
    ckpt = tmp_path / "di.ckpt.npz"
    b = Builder(cfg, workers=1, progress=False, checkpoint=ckpt, wave_size=200)
    assert b.run(max_waves=4) is None and ckpt.exists()
    b2 = Builder(cfg, workers=2, progress=False, checkpoint=ckpt, wave_size=200)
    tree = b2.run(resume=True)
    assert b2.stats["sessions"] == 2 and b2.waves > 4
    for name, arr in di_tree.arrays().items():
        np.testing.assert_array_equal(arr, tree.arrays()[name], err_msg=name)
    # a checkpoint of another configuration is refused
    other = cfg.replace(tolerance={"eps_a": 0.02, "eps_r": 0.05})
    with pytest.raises(BuildError, match="settings"):
        Builder(other, workers=1, progress=False, checkpoint=ckpt).run(resume=True)
    with pytest.raises(BuildError, match="no checkpoint"):
        Builder(cfg, workers=1, progress=False, checkpoint=tmp_path / "none.npz").run(resume=True)


@pytest.mark.slow
def test_coarse_clutch_build_every_leaf_checks_out():
    """A small clutch build (sub-box of X, coarse tolerance): every feasible leaf is feasible at
    its V_0 points and LEAF_OK leaves meet their tolerance there (recomputed with the solver)."""
    cfg = BuildConfig.from_toml(CLUTCH_CONFIG)
    prob = dict(cfg.problem)
    prob["box_lo"] = [-0.002, -0.02, 300000.0, 0.010]
    prob["box_hi"] = [0.002, 0.02, 500000.0, 0.014]
    cfg = cfg.replace(problem=prob, tolerance={"eps_a": 0.05, "eps_r": 0.2},
                      builder={**cfg.builder, "max_depth": 8, "min_size": 0.0625})
    tree = build(cfg, workers=2, progress=False)
    assert tree.depth <= 8
    assert tree_summary(tree)["within_tolerance_regions"] > 0
    res = check_leaves(tree, cfg, workers=2)
    assert res["checked"] == int(np.count_nonzero(tree.leaf_feasible)) > 0
    assert res["infeasible_K0"] == [] and res["above_tolerance"] == [] and res["eps_mismatch"] == []


@pytest.mark.slow
def test_dask_executor_gives_the_same_tree(di_tree):
    distributed = pytest.importorskip("dask.distributed")
    with distributed.Client(processes=False, n_workers=1, threads_per_worker=2,
                            dashboard_address=":0") as client:
        tree = build(di_config(), executor=client.get_executor(), progress=False)
    for name, arr in di_tree.arrays().items():
        np.testing.assert_array_equal(arr, tree.arrays()[name], err_msg=name)


def test_max_depth_tolerance_defaults_caps_and_rejects():
    """Error splits stop at max_depth_tolerance (default: max_depth); a smaller
    max_depth caps it; nonsense values are refused naming the key."""
    from partition_tools.algorithm import Settings
    from partition_tools.errors import PartitionConfigError

    assert Settings.from_tables({}, {"max_depth": 15}, n_dim=4).max_depth_tolerance == 15
    s = Settings.from_tables({}, {"max_depth": 17, "max_depth_tolerance": 13}, n_dim=4)
    assert (s.max_depth, s.max_depth_tolerance) == (17, 13)
    assert Settings.from_tables({}, {"max_depth": 8, "max_depth_tolerance": 13}, n_dim=4).max_depth_tolerance == 8
    for bad in (0, True, 2.5):
        with pytest.raises(PartitionConfigError, match="max_depth_tolerance"):
            Settings.from_tables({}, {"max_depth_tolerance": bad}, n_dim=4)


def _deep_nodes(tree, limit: int):
    """Internal nodes at depth >= limit, whether their subtree holds an infeasible or a boundary
    leaf (the feasibility boundary), node boxes (in the partition coordinates)."""
    dim, left, right = tree.split_dim, tree.left, tree.right  # leaf: dim -1, left = leaf index
    n = len(dim)
    depth = np.zeros(n, dtype=int)
    lo = np.tile(tree.partition_box[0], (n, 1))
    hi = np.tile(tree.partition_box[1], (n, 1))
    for i in range(n):   # children have larger indices than their parent
        if dim[i] >= 0:
            a, b, d = left[i], right[i], dim[i]
            depth[a] = depth[b] = depth[i] + 1
            lo[a], hi[a], lo[b], hi[b] = lo[i], hi[i], lo[i], hi[i]
            hi[a, d] = lo[b, d] = tree.split_value[i]
    has_infeasible = np.zeros(n, dtype=bool)
    for i in range(n - 1, -1, -1):
        if dim[i] < 0:
            has_infeasible[i] = tree.leaf_status[left[i]] in (LEAF_INFEASIBLE, LEAF_BOUNDARY)
        else:
            has_infeasible[i] = has_infeasible[left[i]] or has_infeasible[right[i]]
    deep = [i for i in range(n) if dim[i] >= 0 and depth[i] >= limit]
    return deep, has_infeasible, lo, hi


def test_paper_budget_tree_splits_beyond_the_error_depth_only_at_the_feasibility_boundary():
    """In the paper-budget tree every subtree rooted below max_depth_tolerance holds an
    infeasible leaf: the extra levels refine only the boundary of the feasible set."""
    tree = TreeArtifact.load(ROOT / "trees" / "clutch-paper.npz")
    limit = BuildConfig.from_toml(ROOT / "configs" / "clutch-paper.toml").builder["max_depth_tolerance"]
    assert tree.depth > limit
    deep, has_infeasible, _, _ = _deep_nodes(tree, limit)
    assert deep, "no node was split beyond max_depth_tolerance"
    assert all(has_infeasible[i] for i in deep)


@pytest.mark.slow
def test_shipped_tree_gives_a_feasible_K0_where_the_exact_nmpc_is_feasible():
    """Boundary leaves: on 400 seeded samples of X the full shipped tree's K_0 is feasible at >= 99 %
    of the points where P2 is (10 000 samples: 99.99 %, README); its feasible leaves check out on V_0."""
    from partition_tools.validate import validate_tree

    cfg = BuildConfig.from_toml(CLUTCH_CONFIG)
    tree = TreeArtifact.load(ROOT / "trees" / "clutch-full.npz")
    assert np.count_nonzero(tree.leaf_status == LEAF_BOUNDARY) > 1000
    rep = validate_tree(tree, cfg, samples=400, seed=3, workers=1)
    assert rep["feasible_points"] > 200 and rep["feasible_fraction"] >= 0.99
    assert rep["points_in_infeasible_leaves_but_feasible"] <= 0.01 * rep["feasible_points"]
    rng = np.random.default_rng(4)
    some = rng.choice(np.flatnonzero(tree.leaf_status == LEAF_BOUNDARY), 20, replace=False)
    res = check_leaves(tree, cfg, some, workers=1)
    assert res["checked"] == 20 and res["infeasible_K0"] == [] and res["eps_mismatch"] == []


def test_shipped_tree_splits_for_the_error_beyond_max_depth_tolerance_only_in_the_operating_tube():
    """The shipped (full) tree: below max_depth_tolerance a subtree either holds an infeasible
    leaf (the boundary) or its box (mapped back to x, :class:`PartitionSpace`) meets the
    operating tube of [builder] focus."""
    from partition_tools.problems import load_problem
    from partition_tools.space import PartitionSpace

    cfg = BuildConfig.from_toml(ROOT / "configs" / "clutch.toml")
    tree = TreeArtifact.load(ROOT / "trees" / "clutch-full.npz")
    space = PartitionSpace.of_tree(tree)
    b = cfg.builder
    tube = load_problem(ROOT / "configs" / "clutch.toml").regions[b["focus"]]
    deep, has_infeasible, lo, hi = _deep_nodes(tree, b["max_depth_tolerance"])
    in_tube = [i for i in deep if not has_infeasible[i]]
    assert in_tube, "no error split beyond max_depth_tolerance"
    assert all(tube(*space.problem_box(lo[i], hi[i]), b["focus_width"]) for i in in_tube)
    assert tree.depth == b["focus_max_depth_tolerance"] == 20
