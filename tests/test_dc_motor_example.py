"""The second user system (examples/dc_motor): a 3-level H-bridge servo, x~ = [e, omega, r].

Built here coarse (max_depth 10, eps_a 0.05: a few hundred regions, a few seconds) so the
test stays fast; the README's figures come from the config as shipped (depth 16).
"""
from __future__ import annotations

import numpy as np
import pytest

from partition_tools.build_config import BuildConfig
from partition_tools.builder import build
from partition_tools.problems import load_problem
from partition_tools.simulate import Reference, make_controller, simulate_seeds

from support import ROOT

DC = ROOT / "examples" / "dc_motor" / "dc_motor.toml"
STEPS = Reference.parse("step:0=0.5,0.5=2.0,1.5=1.0")


@pytest.fixture(scope="module")
def motor():
    return load_problem(DC)


@pytest.fixture(scope="module")
def coarse_tree(tmp_path_factory):
    cfg = BuildConfig.from_toml(DC)
    cfg = cfg.replace(builder={**cfg.builder, "max_depth": 10}, tolerance={**cfg.tolerance, "eps_a": 0.05})
    path = tmp_path_factory.mktemp("dc") / "dc10.npz"
    build(cfg, out=path, workers=1, progress=False)
    return path


def test_the_problem_module_is_found_beside_its_config(motor):
    assert motor.name == "dc_motor" and motor.param_names == ("e", "omega", "r")
    assert motor.levels.tolist() == [-1, 0, 1] and motor.state_names == ("theta", "omega")


def test_the_design_step_is_the_exact_solution(motor):
    """Held u = +1 from rest: omega = omega_max (1 - exp(-t / tau)), theta its integral."""
    s, out = np.array([1.0, 0.0]), np.zeros(2)
    motor.kernels.step(s, 1, motor.theta, out)
    ts, tau, wmax = motor.Ts, motor.plant["tau"], motor.plant["omega_max"]
    a = np.exp(-ts / tau)
    assert out[1] == pytest.approx(wmax * (1 - a), rel=1e-12)
    assert out[0] == pytest.approx(1.0 + wmax * ts - wmax * tau * (1 - a), rel=1e-12)


def test_the_plant_model_without_friction_and_inductance_is_the_design_model(motor, tmp_path):
    """With T_c = 0 and L_a -> 0 the current follows its steady state: the design model."""
    text = DC.read_text().replace("T_c = 0.05", "T_c = 0.0").replace("L_a = 1.0e-3", "L_a = 1.0e-6")
    cfg = tmp_path / "dc_motor.toml"
    cfg.write_text(text)
    (tmp_path / "dc_motor.py").write_text((DC.parent / "dc_motor.py").read_text())
    ideal = load_problem(cfg)
    plant = ideal.plant_model
    s, out = np.array([1.0, 2.0]), np.zeros(2)
    x = plant.initial(s)
    x[2] = 1.0 - s[1] / ideal.plant["omega_max"]     # the current of u = +1 at this speed
    x = plant.advance(x, 1, ideal.Ts)
    ideal.kernels.step(s, 1, ideal.theta, out)
    assert plant.measure(x) == pytest.approx(out, abs=2e-3)


def test_coulomb_friction_holds_the_shaft_at_rest(motor):
    plant = motor.plant_model
    x = plant.advance(plant.initial(np.array([1.5, 0.0])), 0, 0.5)
    assert x[0] == 1.5 and x[1] == 0.0


@pytest.mark.slow  # a tree build and numba compiles of the motor's kernels
def test_explicit_tracks_like_exact_on_the_plant_with_noise(motor, coarse_tree):
    """5 noise seeds, the plant model (current, friction): no violation, cost within 5 % of exact."""
    noise = {"theta": 0.002, "omega": 0.05}
    runs = {name: simulate_seeds(motor, make_controller(motor, name, tree=coarse_tree if name == "explicit"
                                                        else None), STEPS, duration=2.5, seeds=range(5),
                                 s0=[0.5, 0.0], noise=noise, model="plant", name=name)
            for name in ("explicit", "exact")}
    for sr in runs.values():
        assert all(r.metrics.violations == 0 for r in sr.runs)
    ratio = [e.metrics.cost / x.metrics.cost for e, x in zip(runs["explicit"].runs, runs["exact"].runs)]
    assert max(ratio) < 1.05
    final = [abs(r.y[-1] - 1.0) for r in runs["explicit"].runs]
    assert max(final) < 0.03                                 # parked at r = 1 rad after the last step


@pytest.mark.slow  # needs the built tree
def test_the_clutch_runtime_and_bench_refuse_this_problem_in_one_line(coarse_tree, capsys):
    """qempc-hil and qempc-runtime run the clutch contract only: the motor's problem file or tree
    is refused with exit status 2 and one line naming the file and what it is."""
    from hil.cli import main as hil_main
    from runtime.cli import main as runtime_main

    cases = [(hil_main, ["run", "--config", str(DC), "--tree", str(coarse_tree), "--out", "unused"], "model = "),
             (hil_main, ["compare", "--tree", str(coarse_tree), "--out", "unused"], "state ['e', 'omega', 'r']"),
             (runtime_main, ["check", "--tree", str(coarse_tree)], "state ['e', 'omega', 'r']")]
    for main, argv, what in cases:
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and what in err and "--contract" in err
