"""Reference preview in the clutch problem (issue 20, item 1): ``[problem] preview``
(``linear`` / ``step``, ``preview_samples`` L), x~ = [e, v, p_A, r, dr] with dr = r_N - r, the
stage cost (28) against r_k = r + dr phi_k."""
from __future__ import annotations

import copy
import math
import tomllib

import numpy as np
import pytest

from partition_tools.errors import PartitionConfigError, SolverError
from partition_tools.exact_controller import ExactController
from partition_tools.nip import evaluate_sequence
from partition_tools.problem import Problem
from partition_tools.problems import clutch_problem, double_integrator_problem, load_problem
from partition_tools.solver import solve_points
from plant_emulator.params import ClutchParams
from plant_emulator.physics import FILL, HOLD, VENT, holding_pressure, simplified_step, valve_flow
from runtime.config import load_problem_config
from runtime.controllers import ControllerContext
from runtime.errors import ControllerError

from support import CLUTCH_TOML, ROOT
PREVIEW_TOML = ROOT / "configs" / "clutch-preview.toml"
#: Problem.hash() / source_hash() of the shipped clutch configs before preview existed
CLUTCH_HASH = "3c733d52f34460e1f06dac1394a72ad9ad07a77c4c600eaa2930eb4c7ebf0a30"
CLUTCH_SOURCE_HASH = "40eb472ea10fff9874111b1480a3a32cd885f789ea1645303f2d57035cdd115c"


@pytest.fixture(scope="module")
def const() -> Problem:
    return clutch_problem(CLUTCH_TOML)


@pytest.fixture(scope="module")
def preview() -> Problem:
    return clutch_problem(PREVIEW_TOML)


@pytest.fixture(scope="module")
def preview_config() -> dict:
    with open(PREVIEW_TOML, "rb") as fh:
        return tomllib.load(fh)


def with_r_n(X: np.ndarray, r_n: np.ndarray) -> np.ndarray:
    """x~ of the preview problem: X with dr = r_n - r appended."""
    return np.ascontiguousarray(np.column_stack([X, r_n - X[:, 3]]))


def settled(r: float, prm: np.ndarray) -> np.ndarray:
    """At rest on the reference: e = 0, v = 0, p_A the holding pressure p_eq(r)."""
    return np.array([0.0, 0.0, holding_pressure(r, prm), r])


# ---------------------------------------------------------------------------
# preview off: nothing changes
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["clutch.toml", "clutch-paper.toml"])
def test_shipped_configs_keep_their_hashes(name):
    p = load_problem(ROOT / "configs" / name)
    assert (p.hash(), p.source_hash()) == (CLUTCH_HASH, CLUTCH_SOURCE_HASH)
    assert "preview" not in p.spec and p.n_params == 4 and p.n_state == 3


def test_preview_none_is_the_paper_problem(const, preview_config):
    cfg = copy.deepcopy(preview_config)
    cfg["problem"]["preview"] = "none"
    del cfg["problem"]["preview_samples"]
    cfg["problem"]["box_lo"] = cfg["problem"]["box_lo"][:4]
    cfg["problem"]["box_hi"] = cfg["problem"]["box_hi"][:4]
    p = clutch_problem(cfg)
    assert p.hash() == const.hash() and "preview" not in p.spec
    assert np.array_equal(p.theta, const.theta) and p.kernels is const.kernels
    assert p.param_names == const.param_names and p.state_names == const.state_names


# ---------------------------------------------------------------------------
# the preview problem
# ---------------------------------------------------------------------------
def test_preview_problem_definition(const, preview):
    assert preview.param_names == ("e", "v", "p_A", "r", "dr")
    assert preview.param_units == ("m", "m/s", "Pa", "m", "m")
    assert preview.state_names == ("y", "v", "p_A", "k")
    assert preview.spec["preview"] == "linear" and preview.hash() != const.hash()
    assert preview.spec["preview_samples"] == 4  # L of configs/clutch-preview.toml
    span = const.box_hi[3] - const.box_lo[3]  # dr: any change within the range of r
    assert preview.box_lo.tolist() == const.box_lo.tolist() + [-span]
    assert preview.box_hi.tolist() == const.box_hi.tolist() + [span]
    assert (preview.horizon, preview.Ts, preview.y_max) == (const.horizon, const.Ts, const.y_max)


def test_r_n_equal_r_is_the_constant_problem_bit_for_bit(const, preview):
    X = const.random_points(120, 11)
    a = solve_points(const, X)
    b = solve_points(preview, with_r_n(X, X[:, 3]))
    assert a.feasible.sum() > 50
    assert np.array_equal(a.feasible, b.feasible)
    assert np.array_equal(a.V, b.V)  # inf where infeasible on both
    assert np.array_equal(a.U, b.U)


@pytest.mark.parametrize("mode, samples", [("linear", 10), ("linear", 3), ("step", 1), ("step", 4)])
def test_kernels_track_the_previewed_reference(const, preview_config, mode, samples):
    """Stage k tracks r_k = r + (r_N - r) phi_k (linear over L samples, or a step at L);
    (y, v, p_A) and the input cost are the plain model's; stage N and (6) are against r_N."""
    cfg = copy.deepcopy(preview_config)
    cfg["problem"].update(preview=mode, preview_samples=samples)
    prob = clutch_problem(cfg)
    k, th, N = prob.kernels, prob.theta, prob.horizon
    prm = ClutchParams.from_mapping(const.plant).as_array()
    r, r_n = 0.006, 0.017
    xt = np.array([0.001, 0.02, 3.0e5, r, r_n - r])
    s, s_next = np.empty(4), np.empty(4)
    k.init(xt, th, s)
    assert s.tolist() == [0.005, 0.02, 3.0e5, 0.0]
    for step in range(N):
        phi = min(step / samples, 1.0) if mode == "linear" else float(step >= samples)
        r_k = r + (r_n - r) * phi
        assert k.stage_state(s, xt, th) == pytest.approx(const.spec["Q"] * ((s[0] - r_k) / r_k) ** 2, rel=1e-12)
        u = (FILL, HOLD, VENT)[step % 3]
        assert k.stage_input(s, u, xt, th) == const.kernels.stage_input(s[:3].copy(), u, xt[:4], const.theta)
        assert k.stage_input(s, u, xt, th) == pytest.approx(const.spec["R"] * (
            valve_flow(s[2], u, prm) / ClutchParams.from_mapping(const.plant).w_span) ** 2, rel=1e-15)
        k.step(s, u, th, s_next)
        y, v, p = simplified_step(s[0], s[1], s[2], u, const.Ts, const.spec["substeps"], prm)
        assert s_next.tolist() == [y, v, p, step + 1.0]
        s[:] = s_next
    assert k.terminal(s, xt, th) == pytest.approx(const.spec["P"] * ((s[0] - r_n) / r_n) ** 2, rel=1e-12)
    assert k.reference(xt, th) == pytest.approx(r_n, rel=1e-15)  # the terminal constraint (6) is against r_N


def test_a_reference_below_the_box_is_clamped_to_its_smallest_r(preview):
    """dr pointing below the smallest reference of X (a corner no runtime gives) is charged
    against r_min, so the cost stays finite."""
    r_min = preview.box_lo[3]
    xt = np.array([0.0, 0.0, 2.0e5, 0.002, -0.010])
    assert preview.kernels.reference(xt, preview.theta) == r_min
    J, feas = evaluate_sequence(preview, np.full(10, VENT, dtype=np.int8), xt[None, :])
    assert math.isfinite(J[0])


def test_preview_samples_is_checked(preview_config):
    cfg = copy.deepcopy(preview_config)
    cfg["problem"]["preview_samples"] = 11
    with pytest.raises(PartitionConfigError, match=r"preview_samples: must be <= 10"):
        clutch_problem(cfg)


def test_sequence_cost_is_cost_28_against_r_k(const, preview):
    seq = np.array([3, 3, 2, 1, 2, 2, 3, 2, 1, 2], dtype=np.int8)
    xt = np.array([0.002, 0.0, 2.5e5, 0.008, 0.004])
    J, feas = evaluate_sequence(preview, seq, xt[None, :])
    prm = ClutchParams.from_mapping(const.plant).as_array()
    w_span, q, r_w, p_w = ClutchParams.from_mapping(const.plant).w_span, 1.0, 0.1, 1.0
    y, v, p, ref = 0.006, 0.0, 2.5e5, 0.008
    total = q * ((y - ref) / ref) ** 2
    for k, u in enumerate(seq):
        total += r_w * (valve_flow(p, int(u), prm) / w_span) ** 2
        y, v, p = simplified_step(y, v, p, int(u), 0.01, 20, prm)
        ref = 0.008 + 0.004 * min(k + 1, 4) / 4  # linear over L = 4 samples, then r_N
        total += p_w * ((y - 0.012) / 0.012) ** 2 if k == 9 else q * ((y - ref) / ref) ** 2
    assert feas[0] and J[0] == pytest.approx(total, rel=1e-12)


@pytest.mark.parametrize("r,r_n,first", [(0.010, 0.015, FILL), (0.005, 0.010, FILL), (0.010, 0.012, FILL),
                                         (0.010, 0.005, VENT), (0.015, 0.010, VENT), (0.010, 0.0102, HOLD)])
def test_a_step_ahead_moves_first(const, preview, r, r_n, first):
    """Settled on r, the constant problem holds; with a move ahead the preview problem moves
    towards r_N at once (a tiny one: not at all or within the horizon), its first valve move never
    against it."""
    prm = ClutchParams.from_mapping(const.plant).as_array()
    x = settled(r, prm)
    a = solve_points(const, x[None, :])
    b = solve_points(preview, np.append(x, r_n - r)[None, :])
    assert a.U[0].tolist() == [HOLD] * 10 and a.V[0] == 0.0
    assert b.feasible[0] and b.V[0] > 0.0 and b.U[0, 0] == first
    towards = FILL if r_n > r else VENT
    moves = [u for u in b.U[0].tolist() if u != HOLD]
    assert moves[0] == towards if first != HOLD else moves in ([], [towards] * len(moves))


def test_a_step_up_ahead_only_fills_earlier(const, preview):
    X = const.random_points(150, 5)
    a = solve_points(const, X)
    b = solve_points(preview, with_r_n(X, np.minimum(X[:, 3] + 0.008, const.box_hi[3])))
    both = a.feasible & b.feasible
    moved = both & (a.U[:, 0] != b.U[:, 0])
    assert moved.sum() >= 10  # the preview changes the first move at some states ...
    assert np.all(b.U[moved, 0] > a.U[moved, 0])  # ... always towards FILL


# ---------------------------------------------------------------------------
# the box and the config errors
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("key,value,needle", [
    ("box_lo", [-0.005, -0.05, 101300.0, 0.0001], r"\[problem\] box_lo: expected 5 entries.*dr.*got 4"),
    ("box_hi", [0.005, 0.15, 950000.0, 0.024], r"\[problem\] box_hi: expected 5 entries.*dr.*got 4"),
    ("box_lo", [-0.005, -0.05, 101300.0, 0.0, -0.01], r"\[problem\] box_lo: entry 3 \(r\) must be > 0"),
    ("box_hi", [0.005, 0.15, 950000.0, 0.024, -0.03], r"\[problem\] box_hi: entry 4 \(dr\) must exceed"),
    ("preview_samples", 0, r"\[problem\] preview_samples: must be >= 1"),
    ("preview_samples", 2.5, r"\[problem\] preview_samples: expected an integer"),
    ("preview", "quadratic", r"\[problem\] preview"),
    ("preview", 1, r"\[problem\] preview"),
])
def test_bad_preview_configs_name_the_key(preview_config, key, value, needle):
    cfg = copy.deepcopy(preview_config)
    cfg["problem"][key] = value
    with pytest.raises(PartitionConfigError, match=needle):
        clutch_problem(cfg)


def test_regions_and_coordinates_take_r_n_as_one_more_axis(const, preview):
    tube, tube5 = const.regions["operating_tube"], preview.regions["operating_tube"]
    width = (0.001, 0.02, 30000.0)
    rng = np.random.default_rng(2)
    for _ in range(40):
        a, b = const.random_points(2, rng)
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        assert tube5(np.append(lo, -0.01), np.append(hi, 0.02), width) == tube(lo, hi, width)
    c4, c5 = const.coordinates["holding_pressure"], preview.coordinates["holding_pressure"]
    assert c5.n_dim == 5 and c5.weights.tolist() == [-1.0, 0.0, 0.0, 1.0, 0.0]
    X = preview.random_points(50, 3)
    Z4, Z5 = c4.forward_many(np.ascontiguousarray(X[:, :4])), c5.forward_many(X)
    assert np.array_equal(Z5[:, :4], Z4) and np.array_equal(Z5[:, 4], X[:, 4])
    assert np.allclose(c5.inverse_many(Z5), X, rtol=1e-12, atol=0.0)


# ---------------------------------------------------------------------------
# the online exact controller
# ---------------------------------------------------------------------------
def test_exact_controller_runs_on_the_preview_problem(preview):
    c = ExactController(preview)
    X = preview.random_points(8, 9)
    sol = solve_points(preview, X)
    for x, u, ok in zip(X, sol.U[:, 0], sol.feasible):
        c.reset()
        d = c.decide(x)
        assert d.feasible == ok and d.u == (int(u) if ok else 0)
    with pytest.raises(SolverError, match=r"expected 5 values \[e, v, p_A, r, dr\]"):
        c.decide(X[0, :4])


def test_exact_controller_from_the_runtime_preview_config(preview):
    ctx = ControllerContext(problem=load_problem_config(PREVIEW_TOML))
    c = ExactController.from_config(ctx)
    assert c.problem.hash() == preview.hash() and c.problem.n_params == 5


def test_exact_controller_names_what_the_runtime_gives():
    """Any problem is solved (the closed-loop simulator uses that); the runtime's way in
    (``from_config``) refuses a problem whose x~ the runtime does not give, naming both."""
    tank = ROOT / "examples" / "tank" / "tank.toml"
    with pytest.raises(ControllerError, match=r"parameters.*runtime gives 4 \(\[e, v, p_A, r\]\) or 5 "
                                              r"\(\[e, v, p_A, r, dr\]"):
        ExactController.from_config(ControllerContext(options={"problem": str(tank)}))
    di = double_integrator_problem()
    X = di.random_points(20, 0)
    sol = solve_points(di, X)
    x = X[np.flatnonzero(sol.feasible)[0]]
    assert ExactController(di).decide(x).u == int(solve_points(di, x[None, :]).U[0, 0])
    assert math.isfinite(ExactController(clutch_problem(CLUTCH_TOML)).decide([0.0, 0.0, 2e5, 0.01]).u)
