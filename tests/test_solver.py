"""The exact NIP solver and Procedures 2/3 against brute-force enumeration."""
from __future__ import annotations

import copy
import itertools
import math
import tomllib

import numpy as np
import pytest

from partition_tools.errors import SolverError
from partition_tools.points import box_points as procedure1_points
from partition_tools.problems import (DOUBLE_INTEGRATOR_CONFIG, clutch_problem,
                                      double_integrator_problem, problem_from_config)
from partition_tools.solver import (enumerate_all, evaluate_sequence, evaluate_sequences,
                                    procedure2, procedure3, solve_points)

from support import CLUTCH_TOML


def _clutch_config(**problem_changes) -> dict:
    with open(CLUTCH_TOML, "rb") as fh:
        cfg = tomllib.load(fh)
    cfg["problem"].update(problem_changes)
    return cfg


def _di_config(**problem_changes) -> dict:
    cfg = copy.deepcopy(DOUBLE_INTEGRATOR_CONFIG)
    cfg["problem"].update(problem_changes)
    return cfg


@pytest.fixture(scope="module")
def clutch():
    return clutch_problem(CLUTCH_TOML)


@pytest.fixture(scope="module")
def clutch6():
    """The clutch problem with N = 6 (729 sequences): brute force of Procedure 2 is cheap."""
    return clutch_problem(_clutch_config(horizon=6))


@pytest.fixture(scope="module")
def di():
    return double_integrator_problem()


def assert_same_solutions(a, b):
    np.testing.assert_array_equal(a.feasible, b.feasible)
    f = a.feasible
    assert np.all(np.isinf(a.V[~f])) and np.all(np.isinf(b.V[~f]))
    np.testing.assert_allclose(a.V[f], b.V[f], rtol=1e-9, atol=0)
    # same fold, same tie rule: identical to the last bit, identical sequences
    np.testing.assert_array_equal(a.V, b.V)
    np.testing.assert_array_equal(a.U, b.U)


# ---------------------------------------------------------------------------
# solve_points == enumerate_all
# ---------------------------------------------------------------------------
@pytest.mark.slow  # ~15 s: brute force of 3^10 sequences at 200 points
def test_clutch_branch_and_bound_equals_enumeration_of_all_3_to_10(clutch):
    X = clutch.random_points(200, 2024)  # box vertices / facets: test_exact_ties_...
    bnb = solve_points(clutch, X)
    brute = enumerate_all(clutch, X, threads=2)
    assert_same_solutions(bnb, brute)
    f = bnb.feasible
    assert 0.3 < f.mean() < 0.95  # both feasible and infeasible points are exercised
    assert len(np.unique(bnb.U[f], axis=0)) > 20
    # the search is much smaller than the full tree (88573 steps)
    assert np.median(bnb.nodes[f]) < 2000 < np.median(brute.nodes[f])
    # V* is the cost of U*, bit for bit
    for p in np.flatnonzero(f)[:40]:
        J, feas = evaluate_sequence(clutch, bnb.U[p], X[p:p + 1])
        assert feas[0] and J[0] == bnb.V[p]


def test_double_integrator_branch_and_bound_equals_enumeration(di):
    g = np.linspace(-1.0, 1.0, 11)
    grid = np.array([(a, b) for a in g for b in g])
    X = np.vstack([di.random_points(400, 7), grid])
    bnb = solve_points(di, X)
    assert_same_solutions(bnb, enumerate_all(di, X))
    assert 0.5 < bnb.feasible.mean() < 1.0


def test_double_integrator_with_terminal_constraint():
    d = problem_from_config(_di_config(delta=0.1, horizon=8))
    X = d.random_points(300, 8)
    bnb = solve_points(d, X)
    assert_same_solutions(bnb, enumerate_all(d, X))
    f = bnb.feasible
    assert 0.05 < f.mean() < 0.95
    J, feas = evaluate_sequences(d, bnb.U[f][:20], X[f][:20])
    assert np.all(np.diag(feas))


def test_exact_ties_go_to_the_lexicographically_smallest_sequence():
    # zero weights: every feasible sequence costs exactly 0
    d = problem_from_config(_di_config(Q=0.0, R=0.0, P=0.0))
    X = np.array([[0.0, 0.0], [0.9, 0.0], [-0.95, 0.9], [0.5, -1.0]])
    bnb = solve_points(d, X)
    brute = enumerate_all(d, X)
    assert_same_solutions(bnb, brute)
    assert np.all(bnb.V[bnb.feasible] == 0.0)
    assert d.no_move == -128 and np.all(bnb.U[~bnb.feasible] == -128)
    # at the origin the smallest sequence, all -1, is feasible
    assert bnb.U[0].tolist() == [-1] * 7
    # clutch box vertices and facet centres (Procedure 1 points of X): at p_A = P_0
    # VENT has no flow, so VENT and HOLD start identically
    c = clutch_problem(CLUTCH_TOML)
    Xc = procedure1_points(c.box_lo, c.box_hi)
    Xc = Xc[Xc[:, 2] == c.box_lo[2]]
    assert len(Xc) == 9
    assert_same_solutions(solve_points(c, Xc), enumerate_all(c, Xc, threads=2))


def test_warm_start_and_threads_do_not_change_the_result(clutch):
    X = clutch.random_points(80, 99)
    cold = solve_points(clutch, X)
    rng = np.random.default_rng(5)
    warm_random = rng.choice(clutch.levels, size=(80, clutch.horizon)).astype(np.int8)
    warm_neigh = np.roll(cold.U, 1, axis=0)  # another point's optimum (or 0 rows: no warm)
    for warm in (warm_random, warm_neigh, cold.U, np.array([3, 3, 2, 2, 2, 2, 2, 2, 2, 2])):
        assert_same_solutions(cold, solve_points(clutch, X, warm=warm))
    own = solve_points(clutch, X, warm=cold.U)
    assert own.nodes[cold.feasible].sum() <= cold.nodes[cold.feasible].sum()
    assert_same_solutions(cold, solve_points(clutch, X, threads=2))
    t2 = solve_points(clutch, X, warm=warm_neigh, threads=3)
    np.testing.assert_array_equal(t2.nodes, solve_points(clutch, X, warm=warm_neigh).nodes)


def test_infeasible_points_are_flagged(clutch):
    # far above the reference, moving up fast at full pressure: y leaves [0, 0.025]
    X = np.array([[-0.005, 0.15, 950000.0, 0.024], [0.0, 0.0, 4.0e5, 0.01]])
    s = solve_points(clutch, X)
    assert s.feasible.tolist() == [False, True]
    assert math.isinf(s.V[0]) and s.U[0].tolist() == [0] * 10
    assert s.U.dtype == np.int8 and s.U.shape == (2, 10) and s.nodes.dtype == np.int64
    assert set(s.U[1].tolist()) <= {1, 2, 3}
    # every constant sequence is infeasible there too, and evaluate_sequence says so
    for level in (1, 2, 3):
        J, feas = evaluate_sequence(clutch, np.full(10, level, dtype=np.int8), X[:1])
        assert not feas[0] and np.isfinite(J[0])  # J is the full cost, flagged infeasible


def test_argument_validation(clutch):
    with pytest.raises(SolverError, match=r"shape \(P, 4\)"):
        solve_points(clutch, np.zeros((3, 3)))
    with pytest.raises(SolverError, match="warm must have shape"):
        solve_points(clutch, clutch.random_points(2), warm=np.ones((3, 10), dtype=np.int8))
    with pytest.raises(SolverError, match="not quantization levels"):
        evaluate_sequence(clutch, np.array([1, 2, 3, 4, 1, 1, 1, 1, 1, 1]), clutch.random_points(1))
    with pytest.raises(SolverError, match=r"K must have shape"):
        evaluate_sequence(clutch, np.ones((2, 10), dtype=np.int8), clutch.random_points(1))
    with pytest.raises(SolverError, match="non-finite"):
        solve_points(clutch, np.full((1, 4), np.nan))
    empty = solve_points(clutch, np.zeros((0, 4)))
    assert empty.V.shape == (0,) and empty.U.shape == (0, 10)
    single = solve_points(clutch, np.array([0.001, 0.0, 4.0e5, 0.01]))  # (n,) accepted
    assert single.V.shape == (1,)


# ---------------------------------------------------------------------------
# Procedure 2 == brute-force argmin of the summed gap; Procedure 3
# ---------------------------------------------------------------------------
def brute_force_procedure2(problem, X, V):
    """(K, F - sum V) of the lexicographically first minimizer, or (None, inf)."""
    seqs = np.array(list(itertools.product(problem.levels.tolist(), repeat=problem.horizon)),
                    dtype=np.int8)
    J, feas = evaluate_sequences(problem, seqs, X)
    F = np.zeros(seqs.shape[0])
    for i in range(X.shape[0]):  # left fold over the points, as the solver does
        F = F + J[:, i]
    ok = feas.all(axis=1)
    if not ok.any():
        return None, math.inf
    F[~ok] = np.inf
    s = int(np.argmin(F))  # first minimum = lexicographically smallest (product order)
    sum_v = 0.0
    for v in V:
        sum_v = sum_v + v
    return seqs[s], F[s] - sum_v


def random_boxes(problem, rng, count, fractions):
    W = problem.box_hi - problem.box_lo
    for _ in range(count):
        size = W * rng.choice(fractions)
        lo = problem.box_lo + rng.random(W.size) * (W - size)
        yield lo, lo + size


def check_procedure2(problem, X, expect_some_infeasible=False):
    s = solve_points(problem, X)
    K_bf, gap_bf = brute_force_procedure2(problem, X, s.V)
    results = [procedure2(problem, X, s.V, U=s.U), procedure2(problem, X, s.V)]
    for r in results:
        if K_bf is None:
            assert not r.feasible and r.status == "infeasible"
            assert np.all(np.isinf(r.J)) and r.K.tolist() == [problem.no_move] * problem.horizon
        else:
            assert r.feasible and r.status == "optimal"
            assert r.K.tolist() == K_bf.tolist()
            assert r.gap == pytest.approx(gap_bf, rel=1e-9, abs=1e-12)
            J, feas = evaluate_sequence(problem, r.K, X)
            assert feas.all()
            np.testing.assert_array_equal(r.J, J)
            assert procedure3(r.J, s.V) >= 0.0
    return K_bf is not None, s


def test_procedure2_equals_brute_force_double_integrator(di):
    rng = np.random.default_rng(13)
    outcomes = []
    for lo, hi in random_boxes(di, rng, 30, [0.05, 0.1, 0.25, 0.5]):
        m = rng.integers(3, 10)
        X = lo + rng.random((m, 2)) * (hi - lo)
        X[0], X[1] = lo, hi
        outcomes.append(check_procedure2(di, X)[0])
    assert any(outcomes) and not all(outcomes)  # feasible and infeasible boxes


@pytest.mark.slow
def test_procedure2_equals_brute_force_clutch_n6(clutch6):
    rng = np.random.default_rng(21)
    n_checked = 0
    n_nonzero_gap = 0
    for lo, hi in random_boxes(clutch6, rng, 12, [1 / 4, 1 / 8, 1 / 16, 1 / 32]):
        X = procedure1_points(lo, hi)  # 25 points
        feasible, s = check_procedure2(clutch6, X)
        n_checked += 1
        if feasible:
            r = procedure2(clutch6, X, s.V, U=s.U)
            n_nonzero_gap += r.gap > 0
    assert n_checked == 12 and n_nonzero_gap >= 3


@pytest.mark.slow
def test_procedure2_fast_path_and_gap_limit(clutch6):
    rng = np.random.default_rng(3)
    saw_fast = saw_limit = 0
    for lo, hi in random_boxes(clutch6, rng, 16, [1 / 8, 1 / 64, 1 / 256]):
        X = procedure1_points(lo, hi)
        s = solve_points(clutch6, X)
        if not s.feasible.all():
            continue
        exact = procedure2(clutch6, X, s.V, U=s.U)
        K_bf, gap_bf = brute_force_procedure2(clutch6, X, s.V)
        assert exact.K.tolist() == K_bf.tolist()
        if len(np.unique(s.U, axis=0)) == 1:
            assert exact.gap == 0.0 and exact.K.tolist() == s.U[0].tolist()
            saw_fast += 1
        limit = 0.5 * gap_bf
        r = procedure2(clutch6, X, s.V, U=s.U, gap_limit=limit)
        if gap_bf > 0:
            # every sequence is worse than the limit: the best candidate comes back
            assert r.status == "gap_limit" and r.feasible and r.gap > limit
            assert procedure3(r.J, s.V) > limit / X.shape[0]
            saw_limit += 1
        r2 = procedure2(clutch6, X, s.V, U=s.U, gap_limit=2 * gap_bf + 1e-9)
        assert r2.status == "optimal" and r2.K.tolist() == K_bf.tolist()
    assert saw_fast and saw_limit


def test_procedure2_infeasible_inputs(clutch6):
    X = np.array([[-0.005, 0.15, 950000.0, 0.024], [0.0, 0.0, 4.0e5, 0.01]])
    s = solve_points(clutch6, X)
    r = procedure2(clutch6, X, s.V, U=s.U)
    assert (r.feasible, r.status, math.isinf(r.gap)) == (False, "infeasible", True)
    K, feasible, J = r  # unpacks as the 3-tuple (K, feasible, J)
    assert K.dtype == np.int8 and J.shape == (2,)
    with pytest.raises(SolverError, match=r"V must have shape"):
        procedure2(clutch6, X, s.V[:1])


def test_procedure3():
    assert procedure3([1.0, 2.5, 3.0], [1.0, 2.0, 2.9]) == pytest.approx(0.5)
    assert procedure3([1.0, np.inf], [1.0, 2.0]) == math.inf
    with pytest.raises(SolverError):
        procedure3([1.0], [1.0, 2.0])
