"""Online controllers: exact NMPC (partition_tools/exact_controller.py), the CasADi/Bonmin MINLP
(partition_tools/minlp_controller.py) and its model on another backend (symbolic_model.py)."""
from __future__ import annotations


import numpy as np
import pytest

from partition_tools.controller_support import shift_sequence
from partition_tools.exact_controller import ExactController
from partition_tools.minlp_controller import MinlpController
from partition_tools.problems import load_problem, problem_from_config
from partition_tools.solver import evaluate_sequence, solve_points
from partition_tools.symbolic_model import FLOAT_OPS, SymbolicClutch, Valves, psi
from plant_emulator import physics
from plant_emulator.params import ClutchParams
from runtime.controllers import Controller, ControllerContext, Decision, controller_class

from support import CLUTCH_TOML


@pytest.fixture(scope="module")
def clutch_problem():
    return load_problem(CLUTCH_TOML)


@pytest.fixture(scope="module")
def exact(clutch_problem):
    return ExactController(clutch_problem)


def trajectory_states(clutch_problem, n: int = 25, seed: int = 3) -> np.ndarray:
    """A sequence of nearby states (like consecutive samples), plus random ones."""
    rng = np.random.default_rng(seed)
    x = np.array([0.003, 0.0, 3.6e5, 0.010])
    out = []
    for _ in range(n):
        out.append(x.copy())
        x = x + rng.normal(0, 1, 4) * np.array([2e-4, 5e-3, 1e4, 0.0])
        x = np.clip(x, clutch_problem.box_lo, clutch_problem.box_hi)
    return np.vstack([np.array(out), clutch_problem.random_points(15, seed)])


def test_registry_loads_the_online_controllers_lazily():
    from importlib.metadata import entry_points

    registered = {ep.name: ep.value for ep in entry_points(group="qempc.controllers")}
    assert registered["exact"] == "partition_tools.exact_controller:ExactController"
    assert registered["minlp"] == "partition_tools.minlp_controller:MinlpController"
    assert controller_class("exact") is ExactController
    assert controller_class("minlp") is MinlpController
    assert issubclass(ExactController, Controller) and issubclass(MinlpController, Controller)


def test_exact_decision_is_solve_points_first_move(clutch_problem, exact):
    exact.reset()
    X = trajectory_states(clutch_problem)
    cold = solve_points(clutch_problem, X)  # no warm start: the reference
    n_feasible = 0
    for i, x in enumerate(X):
        d = exact.decide(x)
        assert isinstance(d, Decision)
        assert d.feasible == bool(cold.feasible[i])
        if cold.feasible[i]:
            n_feasible += 1
            assert d.u == int(cold.U[i, 0])
            np.testing.assert_array_equal(exact.last_sequence, cold.U[i])
            assert exact.last_cost == cold.V[i]  # bit-identical: warm start changes only the effort
        else:
            assert d.u == 0 and exact.last_sequence is None
        assert d.leaf == -1 and d.depth == exact.last_nodes > 0
    assert n_feasible >= 20


def test_exact_warm_start_is_the_shifted_previous_optimum(clutch_problem, exact):
    exact.reset()
    assert exact.warm() is None
    x = np.array([0.003, 0.0, 4.0e5, 0.010])
    exact.decide(x)
    seq = exact.last_sequence
    np.testing.assert_array_equal(exact.warm(), np.concatenate([seq[1:], seq[-1:]]))
    assert shift_sequence(None) is None


def test_exact_from_runtime_config_uses_the_same_problem(clutch_problem):
    from runtime.config import load_problem_config

    pc = load_problem_config(CLUTCH_TOML)
    c = ExactController.from_config(ControllerContext(problem=pc, options={}))
    assert c.problem.hash() == clutch_problem.hash()
    assert c.problem.definition() == clutch_problem.definition()
    with pytest.raises(Exception, match="unknown key"):
        ExactController.from_config(ControllerContext(problem=pc, options={"horizon": 5}))


# ---------------------------------------------------------------------------
# the model on another backend is the numba physics and the problem's own kernels
# ---------------------------------------------------------------------------
def test_float_instance_of_the_symbolic_model_equals_the_plant_physics(clutch_problem):
    prm = ClutchParams.from_mapping(clutch_problem.plant)
    a = prm.as_array()
    m = SymbolicClutch(clutch_problem, FLOAT_OPS)
    X = clutch_problem.random_points(200, 7)
    # include the laminar band and both flow directions
    extra = np.array([[0.0, 0.0, p, 0.01] for p in (0.99 * prm.P_S, 0.999 * prm.P_S, 1.002 * prm.P_0, 0.9 * prm.P_0)])
    for x in np.vstack([X, extra]):
        y = x[3] - x[0]
        for u in (physics.VENT, physics.HOLD, physics.FILL):
            w = m.valve_flow(x[2], u)
            assert w == physics.valve_flow(x[2], u, a)
            valves = Valves(float(u == physics.FILL), float(u == physics.VENT))
            assert m.valve_flow(x[2], valves) == w
            assert m.rhs(y, x[1], x[2], u) == pytest.approx(physics.simplified_rhs(y, x[1], x[2], u, a),
                                                             rel=1e-13, abs=1e-12)
            assert m.rhs(y, x[1], x[2], valves) == tuple(physics.simplified_rhs(y, x[1], x[2], u, a))


def test_branch_free_psi_equals_the_physics_bit_for_bit(clutch_problem):
    prm = ClutchParams.from_mapping(clutch_problem.plant)
    b, r_lam = prm.B_v_in, prm.r_laminar
    ratios = np.concatenate([np.linspace(0.0, 1.2, 241), [b, r_lam, 1.0, np.nextafter(r_lam, 1.0)]])
    for r in ratios:
        assert psi(float(r), b, r_lam, FLOAT_OPS) == physics.psi(float(r), b, r_lam)


def test_symbolic_cost_is_the_problems_own_kernels(clutch_problem):
    """The float instance of l_s, l_u, l_N and s_0 equals the compiled kernels of the problem."""
    m = SymbolicClutch(clutch_problem, FLOAT_OPS)
    k, theta = clutch_problem.kernels, clutch_problem.theta
    for x in clutch_problem.random_points(50, 11):
        s = np.empty(3)
        k.init(x, theta, s)
        assert m.initial_state(x) == s.tolist()
        assert m.stage_state(list(s), x) == k.stage_state(s, x, theta)
        assert m.terminal(list(s), x) == k.terminal(s, x, theta)
        for u in (physics.VENT, physics.HOLD, physics.FILL):
            valves = Valves(float(u == physics.FILL), float(u == physics.VENT))
            assert m.stage_input(list(s), valves, x) == k.stage_input(s, u, x, theta)


def test_symbolic_sample_equals_simplified_step_away_from_the_friction_band(clutch_problem):
    a = ClutchParams.from_mapping(clutch_problem.plant).as_array()
    n_sub = clutch_problem.spec["substeps"]
    m = SymbolicClutch(clutch_problem, FLOAT_OPS)
    assert m.substeps == n_sub
    # samples without a velocity reversal (no event refinement in simplified_step)
    cases = [(0.005, 0.1, 8e5, physics.FILL), (0.015, -0.1, 1.5e5, physics.VENT),
             (0.005, 0.1, 6e5, physics.HOLD), (0.015, -0.1, 2e5, physics.HOLD)]
    for y, v, p_a, u in cases:
        ref = physics.simplified_step(y, v, p_a, u, clutch_problem.Ts, n_sub, a)
        got = m.sample(y, v, p_a, u)
        assert np.sign(ref[1]) == np.sign(v)
        assert got == pytest.approx(ref, rel=1e-12)


# ---------------------------------------------------------------------------
# MINLP (CasADi + Bonmin), optional
# ---------------------------------------------------------------------------
def _short_problem(horizon: int = 4):
    import tomllib

    with open(CLUTCH_TOML, "rb") as fh:
        cfg = tomllib.load(fh)
    cfg["problem"]["horizon"] = horizon
    return problem_from_config(cfg)


def test_minlp_returns_feasible_sequences_no_better_than_the_exact_optimum(tmp_path):
    pytest.importorskip("casadi")
    pb = _short_problem(4)  # short horizon and no C compilation: seconds, not minutes
    c = MinlpController(pb, compile="none", time_limit=20.0)
    assert c.compiled_library is None
    X = np.array([[0.003, 0.0, 4.0e5, 0.010],
                  [-0.002, 0.02, 4.5e5, 0.015],
                  [0.004, 0.0, 3.0e5, 0.020],
                  [-0.004, 0.0, 4.5e5, 0.005]])
    exact = solve_points(pb, X)
    assert exact.feasible.all()
    for i, x in enumerate(X):
        res = c.solve(x)
        assert res.success, res.status
        assert res.feasible
        J, feas = evaluate_sequence(pb, res.sequence, x[None, :])
        assert feas[0] and J[0] == res.cost
        assert res.cost >= exact.V[i] - 1e-9 * max(1.0, exact.V[i])
        # the symbolic model is the same problem (plain RK4 vs event-refined RK4)
        assert res.model_cost == pytest.approx(res.cost, rel=2e-2, abs=1e-6)
        assert c.model_cost(x, exact.U[i]) == pytest.approx(exact.V[i], rel=2e-2, abs=1e-6)
    d = c.decide(X[0])
    assert d.u == int(c.last.sequence[0]) and d.feasible
    assert d.depth == min(int(round(c.last.solve_time * 1e6)), 2 ** 31 - 1)


def test_minlp_options_are_validated():
    pytest.importorskip("casadi")
    from runtime.errors import ControllerError

    with pytest.raises(ControllerError, match="unknown key"):
        MinlpController.from_config(ControllerContext(options={"horizon": 3}))
    with pytest.raises(ControllerError, match="substeps"):
        MinlpController(_short_problem(2), substeps=0, compile="none")
    with pytest.raises(ControllerError, match="algorithm"):
        MinlpController(_short_problem(2), algorithm="simplex", compile="none")
