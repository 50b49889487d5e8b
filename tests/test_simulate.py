"""Closed-loop simulation without CAN (partition_tools.simulate, qempc-partition simulate) on the tank.

The tank (examples/tank) is a user problem: x~ = [h, r], one state h, levels {0 off, 1 on}, Ts = 1 s.
Its tree is built here with max_depth 8 (145 regions, about a second). Figures measured on it
(no noise, s0 = 0.3 m, profile step 0.4 -> 0.6 -> 0.35 m at 30 s and 60 s, 90 s): explicit / exact
closed-loop cost 1.033; after each step the level limit-cycles around r (the pump moves h by
about 0.02-0.03 m per 1 s sample): within 0.025 m for exact, 0.043 m for the coarse tree.
"""
from __future__ import annotations

import dataclasses
import json
import math
import subprocess

import numpy as np
import pytest

from partition_tools.build_config import BuildConfig
from partition_tools.cli import main
from partition_tools.builder import build
from partition_tools.errors import PartitionConfigError
from partition_tools.problem import PlantModel
from partition_tools.problems import double_integrator_problem, load_problem
from partition_tools.simulate import (Reference, SimulationError, Simulator, make_controller, simulate,
                                      simulate_seeds, write_records)
from runtime.controllers import Controller, Decision
from runtime.errors import ArtifactMismatch, ControllerError

from support import ROOT, write_tiny_tree

TANK = ROOT / "examples" / "tank" / "tank.toml"
PROFILE = "step:0=0.4,30=0.6,60=0.35"
STEPS = Reference.parse(PROFILE)


@pytest.fixture(scope="module")
def tank():
    return load_problem(TANK)


@pytest.fixture(scope="module")
def tank_tree(tmp_path_factory):
    cfg = BuildConfig.from_toml(TANK)
    cfg = cfg.replace(builder={**cfg.builder, "max_depth": 8})
    path = tmp_path_factory.mktemp("tank") / "tank8.npz"
    build(cfg, out=path, workers=1, progress=False)
    return path


@pytest.fixture(scope="module")
def exact(tank):
    return make_controller(tank, "exact")


@pytest.fixture(scope="module")
def explicit(tank, tank_tree):
    return make_controller(tank, "explicit", tree=tank_tree)


@pytest.mark.parametrize("name, band, bias", [("exact", 0.03, 0.005), ("explicit", 0.05, 0.025)])
def test_tracks_the_steps_without_violations(tank, explicit, exact, name, band, bias):
    """15 s after each step the level limit-cycles around r. Measured |y - r| max / mean(y - r):
    exact 0.024 / -0.002 in all three windows; the depth-8 tree 0.043 / +0.021 at 0.4 m (a coarse
    region there), 0.027 / 0.004 at 0.6 m, 0.025 / 0.001 at 0.35 m."""
    res = simulate(tank, {"exact": exact, "explicit": explicit}[name], STEPS, 90.0, s0=[0.3])
    assert res.metrics.samples == 90 and res.metrics.violations == 0
    for t0, r in ((15, 0.4), (45, 0.6), (75, 0.35)):
        window = (res.t >= t0) & (res.t < t0 + 15)
        assert np.max(np.abs(res.y[window] - r)) < band
        assert abs(np.mean(res.y[window]) - r) < bias
    rise = res.t[(res.t > 30) & (res.y >= 0.59)][0]  # pump on: about 0.02 m/s net at h = 0.5 m
    assert 35 <= rise <= 42


def test_explicit_against_exact_closed_loop_cost(tank, explicit, exact):
    a = simulate(tank, explicit, STEPS, 90.0, s0=[0.3])
    b = simulate(tank, exact, STEPS, 90.0, s0=[0.3])
    assert 0.9 < a.metrics.cost / b.metrics.cost < 1.1  # 1.033 measured (depth 8)
    assert a.metrics.violations == b.metrics.violations == 0
    assert np.all(a.leaf >= 0) and np.all(b.leaf == -1)  # a tree leaf per sample, none for exact


def test_cost_is_the_problems_stage_cost_summed(tank, explicit):
    res = simulate(tank, explicit, STEPS, 40.0, s0=[0.3], noise={"h": 0.01}, seed=3)
    q, rr = tank.spec["Q"], tank.spec["R"]  # stage cost Q (h - r)^2 + R u^2 of examples/tank/tank.py
    by_hand = q * (res.s[:, 0] - res.r) ** 2 + rr * res.u.astype(float) ** 2
    np.testing.assert_allclose(res.cost, by_hand, rtol=1e-12)
    assert res.metrics.cost == pytest.approx(by_hand.sum(), rel=1e-12)
    assert res.metrics.switches == int(np.count_nonzero(np.diff(res.u)))
    # the controller saw the measured level, the cost is charged on the true one
    assert np.all(res.xt[:, 0] == res.s_meas[:, 0]) and np.any(res.s_meas[:, 0] != res.s[:, 0])


def test_noise_seeds_differ_and_reproduce(tank, explicit):
    def runs():
        return simulate_seeds(tank, explicit, STEPS, 60.0, s0=[0.3], noise={"h": 0.005}, seeds=range(4))

    a, b = runs(), runs()
    costs = [r.metrics.cost for r in a.runs]
    assert costs == [r.metrics.cost for r in b.runs]
    assert len(set(costs)) == 4
    c = a.metrics["cost"]
    assert c.min == min(costs) and c.max == max(costs) and c.mean == pytest.approx(np.mean(costs))
    assert [r.seed for r in a.runs] == [0, 1, 2, 3]
    noiseless = simulate(tank, explicit, STEPS, 60.0, s0=[0.3])
    assert noiseless.metrics.cost not in costs


def test_the_five_line_loop_is_simulate(tank, explicit):
    sim = Simulator(tank, STEPS, s0=[0.3], noise=[0.005], seed=1)
    xt = sim.reset()
    for _ in range(50):
        xt = sim.step(explicit.decide(xt))
    loop = sim.result("explicit")
    ref = simulate(tank, explicit, STEPS, 50.0, s0=[0.3], noise=[0.005], seed=1)
    np.testing.assert_array_equal(loop.u, ref.u)
    assert loop.metrics == ref.metrics


def test_violations_count_the_output_outside_its_bounds(tank):
    class PumpOn(Controller):
        name = "on"

        def decide(self, xt):
            return Decision(1, -1, 0, False, True)

    res = simulate(tank, PumpOn(), Reference.constant(0.5), 60.0, s0=[0.5])
    over = res.y[1:] > tank.y_max  # always on: the level rises past y_max = 0.9 m
    assert res.metrics.violations == int(np.count_nonzero(over)) > 0
    assert res.metrics.max_violation == pytest.approx(np.max(res.y) - tank.y_max)
    assert res.metrics.switches == 0


def test_a_decision_that_is_no_level_falls_back():
    problem = double_integrator_problem()

    class NoMove(Controller):
        def decide(self, xt):
            return Decision(7, -1, 0, False, False)

    res = simulate(problem, NoMove(), Reference.constant(0.0), 1.0, s0=[0.1, 0.0])
    assert res.u.tolist() == [0] * 5 and res.metrics.fallbacks == 5 and res.metrics.infeasible == 5
    res = simulate(problem, NoMove(), Reference.constant(0.0), 1.0, s0=[0.1, 0.0], fallback=-1)
    assert set(res.u.tolist()) == {-1}


def test_parameter_map_hook_and_the_naming_rule(tank):
    # default rule: x~ = [h, r] from the state h and r(t)
    assert tank.parameters_at(np.array([0.3]), 31.0, STEPS).tolist() == [0.3, 0.6]
    di = double_integrator_problem()  # x~ = [e, v], e = r - y
    assert di.parameters_at(np.array([0.2, 0.1]), 0.0, Reference.constant(0.5)).tolist() == pytest.approx([0.3, 0.1])
    # a hook: the controller is told a reference 0.05 m higher
    raised = dataclasses.replace(tank, parameter_map=lambda s, t, ref: [s[0], ref(t) + 0.05])
    res = simulate(raised, make_controller(raised, "exact"), Reference.constant(0.4), 40.0, s0=[0.4])
    assert np.all(res.xt[:, 1] == pytest.approx(0.45))
    assert np.mean(res.y[20:]) == pytest.approx(0.45, abs=0.01)  # it tracks what it was told
    odd = dataclasses.replace(tank, param_names=("h", "q"))
    with pytest.raises(PartitionConfigError, match="parameter 'q'.*parameter_map"):
        odd.parameters_at(np.array([0.3]), 0.0, STEPS)


def test_plant_model_hook(tank, exact):
    """A plant with a 20 % stronger pump than the design model, and its own state [h, pumped volume]."""
    strong = dataclasses.replace(tank, theta=tank.theta.copy())
    strong.theta[3] *= 1.2  # q_pump (theta layout of examples/tank/tank.py)

    def advance(x, u, duration):
        s = np.empty(1)
        strong.kernels.step(x[:1].copy(), int(u), strong.theta, s)
        return np.array([s[0], x[1] + strong.theta[3] * u * duration])

    plant = PlantModel(state_names=("h", "V_in"), initial=lambda s0: np.array([s0[0], 0.0]), advance=advance,
                       measure=lambda x: x[:1])
    with_plant = dataclasses.replace(tank, plant_model=plant)
    on_plant = simulate(with_plant, exact, STEPS, 60.0, s0=[0.3], model="plant")
    on_design = simulate(with_plant, exact, STEPS, 60.0, s0=[0.3])
    assert on_plant.model == "plant" and on_plant.plant_names == ("h", "V_in")
    assert on_plant.x_plant.shape == (60, 2) and on_design.x_plant.shape == (60, 0)
    # the stronger pump reaches 0.6 m sooner and pumps V_in = q_pump * (seconds on)
    def rise(r):
        return r.t[(r.t > 30) & (r.y >= 0.59)][0]

    assert rise(on_plant) < rise(on_design)
    assert on_plant.x_plant[-1, 1] == pytest.approx(strong.theta[3] * on_plant.u[:-1].sum())
    with pytest.raises(SimulationError, match="no plant model"):
        Simulator(tank, STEPS, model="plant")


def test_reference_forms(tmp_path):
    csv = tmp_path / "ref.csv"
    csv.write_text("# a ramp then a step\nt,r\n0,0.3\n10,0.5\n20,0.5\n20,0.4\n")
    ref = Reference.parse(str(csv))
    assert [ref(t) for t in (0, 5, 15, 19.99, 20, 99)] == pytest.approx([0.3, 0.4, 0.5, 0.5, 0.4, 0.4])
    assert Reference.parse("ramp:0=0,10=1")(2.5) == 0.25
    for bad in ("step:0=a", "step:", "wave:1", str(tmp_path / "missing.csv")):
        with pytest.raises(SimulationError):
            Reference.parse(bad)
    with pytest.raises(SimulationError, match="goes back"):
        Reference.ramps([(1.0, 0.0), (0.0, 1.0)])


def test_bad_arguments(tank, tank_tree, tmp_path):
    with pytest.raises(ControllerError, match="needs a tree"):
        make_controller(tank, "explicit")
    with pytest.raises(ControllerError, match="unknown controller"):
        make_controller(tank, "no-such-controller")
    with pytest.raises(ArtifactMismatch):
        make_controller(tank, "explicit", tree=write_tiny_tree(tmp_path / "clutch.npz"))
    with pytest.raises(SimulationError, match="s0"):
        Simulator(tank, STEPS, s0=[0.3, 0.1])
    with pytest.raises(SimulationError, match="not states"):
        Simulator(tank, STEPS, noise={"p_A": 1.0})


# --------------------------------------------------------------------------- the command
@pytest.fixture
def cli(capsys):
    """``qempc-partition ARGS`` in this process: (status, stdout, stderr)."""
    def run(*args: str) -> subprocess.CompletedProcess:
        status = main(list(args))
        out, err = capsys.readouterr()
        return subprocess.CompletedProcess(args, status, out, err)

    return run


def test_cli_writes_record_metrics_and_plot(tank, tank_tree, tmp_path, cli):
    out = tmp_path / "sim"
    r = cli("simulate", "--config", str(TANK), "--tree", str(tank_tree), "--controller", "explicit",
            "--controller", "exact", "--profile", PROFILE, "--duration", "60", "--s0", "h=0.3",
            "--noise", "h=0.005", "--noise-seeds", "3", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "explicit / exact cost" in r.stdout
    report = json.loads((out / "metrics.json").read_text())
    assert set(report["controllers"]) == {"explicit", "exact"} and report["problem"] == "tank"
    ex = report["controllers"]["explicit"]
    assert ex["seeds"] == [0, 1, 2] and ex["mean"]["violations"] == 0
    rows = np.genfromtxt(out / "record.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    assert rows.size == 2 * 3 * 60
    for name in ("explicit", "exact"):
        for s, per_seed in enumerate(report["controllers"][name]["per_seed"]):
            mine = rows[(rows["controller"] == name) & (rows["seed"] == s)]
            assert per_seed["cost"] == pytest.approx(mine["cost"].sum(), rel=1e-12)
    q = report["cost_ratio_vs_exact"]["explicit"]
    assert q["min"] <= q["mean"] <= q["max"]
    assert (out / "simulation.png").stat().st_size > 10_000
    # the same seeds give the same numbers (the API's)
    api = simulate(tank, make_controller(tank, "explicit", tree=tank_tree), STEPS, 60.0, s0=[0.3],
                   noise={"h": 0.005}, seed=2)
    assert ex["per_seed"][2]["cost"] == api.metrics.cost


@pytest.mark.parametrize("args, message", [
    (["--tree", "missing.npz"], "missing.npz"),
    (["--controller", "nope"], "unknown controller 'nope'"),
    (["--controller", "explicit"], "needs a tree"),
    ([], "give --tree NPZ"),
    (["--controller", "exact", "--noise-seeds", "3"], "needs --noise"),
    (["--controller", "exact", "--noise", "p_A=1"], "--noise"),
    (["--controller", "exact", "--s0", "h=x"], "--s0"),
    (["--controller", "exact", "--profile", "step:zero=1"], "profile"),
])
def test_cli_bad_input_is_one_line_and_status_2(args, message, tmp_path, cli):
    base = {"--profile": "const:0.5"}
    argv = ["simulate", "--config", str(TANK), "--duration", "5", "--out", str(tmp_path / "o")]
    if "--profile" not in args:
        argv += ["--profile", base["--profile"]]
    r = cli(*argv, *args)
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("qempc-partition: error:") and message in lines[0]


def test_cli_tree_of_another_problem_and_missing_config(tmp_path, cli):
    clutch_tree = write_tiny_tree(tmp_path / "clutch.npz")
    r = cli("simulate", "--config", str(TANK), "--tree", str(clutch_tree), "--profile", "const:0.5",
            "--duration", "5", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "does not match" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = cli("simulate", "--config", str(tmp_path / "none.toml"), "--controller", "exact", "--profile",
            "const:0.5", "--duration", "5", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "none.toml" in r.stderr


def test_write_records_columns(tank, exact, tmp_path):
    res = simulate(tank, exact, Reference.constant(0.5), 3.0, s0=[0.45])
    path = write_records([res], tmp_path / "r.csv")
    header = path.read_text().splitlines()[0].split(",")
    assert header == ["controller", "seed", "k", "t", "r", "y", "u", "cost", "feasible", "leaf", "s_h", "m_h",
                      "x_h", "x_r"]
    assert math.isclose(float(path.read_text().splitlines()[1].split(",")[7]), res.cost[0])
