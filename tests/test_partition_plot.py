"""qempc-partition plot on the shipped clutch tree: the first move and the error J - V* over a slice."""
from __future__ import annotations


import numpy as np
import pytest

pytest.importorskip("matplotlib")

from partition_tools import plot  # noqa: E402
from partition_tools.cli import main  # noqa: E402
from partition_tools.solver import solve_points  # noqa: E402
from runtime.tree import LEAF_BOUNDARY, TreeArtifact  # noqa: E402

from support import SHIPPED_TREE
SLICE = "v=0,r=0.012"
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def tree():
    return TreeArtifact.load(SHIPPED_TREE)


@pytest.fixture(scope="module")
def errors(tree):
    fixed = plot.parse_slice(SLICE, tree.partition_names)
    return plot.slice_errors(tree, plot.tree_config(tree), fixed, samples=80, seed=3, threads=1)


def _close(fig):
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_cli_first_move_is_the_default_and_error_runs_on_the_shipped_tree(tmp_path, capsys):
    fm = tmp_path / "first_move.png"
    assert main(["plot", str(SHIPPED_TREE), "--slice", SLICE, "--out", str(fm)]) == 0
    assert fm.read_bytes()[:8] == PNG and capsys.readouterr().out.strip() == f"wrote {fm}"
    fm2 = tmp_path / "first_move2.png"
    assert main(["plot", str(SHIPPED_TREE), "--slice", SLICE, "--show", "first-move", "--out", str(fm2)]) == 0
    assert fm2.read_bytes()[:8] == PNG and capsys.readouterr().out.strip() == f"wrote {fm2}"
    err = tmp_path / "error.png"
    assert main(["plot", str(SHIPPED_TREE), "--slice", SLICE, "--show", "error", "--samples", "40", "--seed", "1",
                 "--workers", "1", "--out", str(err)]) == 0
    out = capsys.readouterr().out
    assert err.read_bytes()[:8] == PNG and out.startswith(f"wrote {err}: 40 samples, ")
    assert "in infeasible leaves" in out


def test_cli_rejects_an_unknown_picture(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["plot", str(SHIPPED_TREE), "--slice", SLICE, "--show", "regions", "--out", str(tmp_path / "x.png")])
    assert exc.value.code == 2 and "first-move" in capsys.readouterr().err


def test_first_move_figure_in_mm_and_bar_with_a_legend_by_valve_name(tree):
    fixed = plot.parse_slice(SLICE, tree.partition_names)
    idx, lo, hi, free = plot.slice_leaves(tree, fixed)
    fig = plot.first_move_figure(tree, fixed)
    try:
        ax = fig.axes[0]
        assert (ax.get_xlabel(), ax.get_ylabel()) == ("e [mm]", "dp_A [bar]")  # the tube coordinates
        assert ax.get_xlim() == pytest.approx((-5.0, 5.0))          # e in [-5 mm, 5 mm]
        # dp_A = p_A - p_eq(r - e) from P_0 - max p_eq to P_S - P_0
        assert ax.get_ylim() == pytest.approx((1.013 - 4.0827, 9.5 - 1.013), abs=1e-3)
        assert "v=0 mm/s, r=12 mm" in ax.get_title()
        texts = [t.get_text() for t in ax.get_legend().get_texts()]
        for name in ("VENT (u=1)", "HOLD (u=2)", "FILL (u=3)", "infeasible"):
            assert any(t.startswith(name) for t in texts), (name, texts)
        # every region of the slice is drawn once, counted in the legend; boundary leaves apart
        counts = sum(int(t.rsplit(": ", 1)[1].split()[0]) for t in texts)
        assert counts == len(idx) == sum(len(c.get_paths()) for c in ax.collections)
        n_boundary = sum(int(t.rsplit(": ", 1)[1].split()[0]) for t in texts if "boundary leaf" in t)
        assert n_boundary == int(np.count_nonzero(tree.leaf_status[idx] == LEAF_BOUNDARY)) > 0
    finally:
        _close(fig)


def test_slice_errors_are_the_exact_solvers(tree, errors):
    X = errors.X
    # the samples of the slice in dp_A whose p_A lies in [P_0, P_S], as states
    assert 40 <= X.shape[0] < 80 and X.shape[1] == 4
    assert np.all(X[:, 1] == 0.0) and np.all(X[:, 3] == 0.012)
    assert np.all((X[:, 2] >= 101300.0) & (X[:, 2] <= 950000.0))
    assert np.all((X[:, 0] >= -5e-3) & (X[:, 0] <= 5e-3))
    # V* is the solver's at the same points; the tree's sequence is never better than the optimum
    from partition_tools.build_config import BuildConfig

    again = solve_points(BuildConfig.from_mapping(tree.header["problem"]).make_problem(), X[:10])
    np.testing.assert_array_equal(again.V, errors.V[:10])
    err = errors.error
    assert np.all(err[errors.valid] >= 0.0) and np.all(np.isnan(err[~errors.valid]))
    assert errors.valid.sum() > 20 and (~errors.leaf_feasible).sum() > 5   # both kinds on this slice
    np.testing.assert_array_equal(errors.leaf_feasible, tree.leaf_feasible[tree.evaluate_many(X)])


def test_error_figure_colours_the_error_and_marks_infeasible_leaves(tree, errors):
    fixed = plot.parse_slice(SLICE, tree.partition_names)
    fig = plot.error_figure(tree, fixed, errors)
    try:
        ax, cbar_ax = fig.axes
        assert (ax.get_xlabel(), ax.get_ylabel()) == ("e [mm]", "dp_A [bar]")
        assert cbar_ax.get_ylabel().startswith("error J - V*")
        coloured, *marked = [c for c in ax.collections if c.get_offsets().shape[0]][1:]
        ok = errors.valid
        np.testing.assert_allclose(coloured.get_offsets(), np.column_stack([1e3 * errors.Z[ok, 0],
                                                                           1e-5 * errors.Z[ok, 2]]))
        np.testing.assert_allclose(coloured.get_array(), np.maximum(errors.error[ok], plot.ERROR_FLOOR))
        assert coloured.norm.vmin == plot.ERROR_FLOOR
        texts = [t.get_text() for t in ax.get_legend().get_texts()]
        n_inf = int((~errors.leaf_feasible).sum())
        assert f"in an infeasible leaf: {n_inf}" in texts
        assert marked[0].get_offsets().shape[0] == n_inf
    finally:
        _close(fig)


def test_display_units_and_level_names():
    assert plot.display_unit("m") == ("mm", 1e3) and plot.display_unit("Pa") == ("bar", 1e-5)
    assert plot.display_unit("m/s") == ("mm/s", 1e3) and plot.display_unit("K") == ("K", 1.0)
    assert plot.level_names([1, 2, 3]) == {1: "VENT", 2: "HOLD", 3: "FILL"}
    assert plot.level_names([0, 1]) == {0: "u=0", 1: "u=1"}
