"""Plausibility that uses the model (issue 22, item 4): the position cross-checked against the
pressures through the design model (``[plausibility] model_*``, :meth:`runtime.plausibility.PlausibilityCheck.model`).

Faults are injected into the position the runtime receives (``bench/plausibility.py``: a bus proxy
re-encodes ``ClutchPosition`` with a valid CRC and the same AliveCounter), in closed loop with the
full plant and the shipped tree. Measured with the defaults (``bench/plausibility.py``: 15 onsets on
ramps, holds and after steps of clutch-typical, steps and random:25, noise seeds 0-1): freeze
detected after 0.16 s mean [0.02, 0.43] (30 of 30; 1.5 mm off mean, 5.0 max), 1-bit toggle 0.20 s
[0.02, 0.54] (30 of 30; 4.7 mm off mean, 8.0 max; the longest are onsets while the piston rests:
the frozen reading is right until it moves), 1 mm/s drift 1.20 s [0.42, 2.12] (28 of 30, 1.2 mm off
mean; the 2 others began 0.4 s before the end); 0 false alarms in 280 runs (suite and held-out
profiles, seeds 0-4, explicit and relay).
"""
from __future__ import annotations

import importlib.util
import math

import numpy as np
import pytest

from dbc.codec import Fault
from runtime.config import PlausibilitySettings, RuntimeConfig, load_problem_config, runtime_config_from_mapping
from runtime.contract import Mode
from runtime.errors import RuntimeConfigError
from runtime.plausibility import PlausibilityCheck
from support import CLUTCH_TOML, ROOT, SHIPPED_TREE

TS = 0.01
F_SENSOR = int(Fault.SENSOR_IMPLAUSIBLE)

_spec = importlib.util.spec_from_file_location("bench_plausibility", ROOT / "bench" / "plausibility.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

needs_tree = pytest.mark.skipif(not SHIPPED_TREE.exists(), reason=f"{SHIPPED_TREE} not built")


@pytest.fixture(scope="module")
def problem():
    return load_problem_config(CLUTCH_TOML)


def feed(pc: PlausibilityCheck, forces, t0: float = 0.0) -> list:
    """The model check for disturbance forces [N] (d = F / M) one cycle apart."""
    return [pc.model(f / pc.mass, t0 + k * TS) for k, f in enumerate(forces)]


def test_the_residual_cusum_allows_the_model_error_and_latches_a_fault(problem):
    pc = PlausibilityCheck(PlausibilitySettings(), problem)
    assert pc.mass == 10.0 and pc.model_check
    assert feed(pc, [399.0] * 1000) == [None] * 1000 and pc.cusum == 0.0       # at the allowance: never
    # 30 N beyond it: 0.3 N s a cycle, over 1 N s in the 4th, then latched for 0.5 s
    out = feed(pc, [430.0] * 4 + [0.0] * 60, t0=10.0)
    assert out[:3] == [None] * 3 and out[3] == "model"
    assert out[4:53] == ["model"] * 49 and out[54:] == [None] * 10             # 0.5 s latched, then free
    assert pc.counts["model"] == 50 and pc.cusum_peak == pytest.approx(1.2)
    # below the allowance the sum decays: 30 N beyond and 30 N below in turn never trips
    assert feed(PlausibilityCheck(PlausibilitySettings(), problem), [430.0, 370.0] * 100) == [None] * 200
    # a large residual in one cycle: 500 N (100 N beyond) is not enough, 510 N is
    pc2 = PlausibilityCheck(PlausibilitySettings(), problem)
    assert feed(pc2, [100.0, 499.0, 0.0, 0.0])[1] is None and feed(pc2, [510.0], 1.0)[0] == "model"
    assert pc2.residual_summary()["residual_peak_N"] == 510.0
    # the negative direction is the same residual
    assert feed(PlausibilityCheck(PlausibilitySettings(), problem), [-1400.0])[0] == "model"


class RampPredictor:
    """A stand-in design model: p_A rises 1 kPa/ms under FILL (3), stays otherwise; y, v unchanged."""

    valve_delay = 0.005

    def predict(self, y, v, p_a, u, duration):
        return y, v, p_a + (1e6 * duration if u == 3 else 0.0)


def test_the_pressure_residual_is_measured_p_a_against_the_models_one_sample_prediction(problem):
    from runtime.predictor import DelayCompensation

    s = PlausibilitySettings(model_pressure=True)
    assert not PlausibilityCheck(PlausibilitySettings(), problem,
                                 predictor=DelayCompensation(RampPredictor(), None, TS))._predictor   # off by default
    pc = PlausibilityCheck(s, problem, predictor=DelayCompensation(RampPredictor(), None, TS))

    def sample(t, p, u, steps=1):
        return pc.model(0.0, t, False, 0.01, 0.0, p, steps, u)

    assert sample(0.00, 3.0e5, 2) is None                      # no previous sample: no residual
    # in flight: HOLD for the delay, then FILL: +5 kPa predicted, measured +5 kPa: no residual
    assert sample(0.01, 3.05e5, 3) is None and pc.cusum_p == 0.0
    # FILL all the sample: +10 kPa predicted; measured +10 kPa + allowance + 4 kPa: 40 Pa s > 30
    assert sample(0.02, 3.05e5 + 1e4 + s.model_pressure_allowance + 4e3, 3) == "model"
    assert pc.residual_summary()["pressure_residual_peak_Pa"] == pytest.approx(s.model_pressure_allowance + 4e3)
    # a lost frame (2 steps) or a gap in the checked samples: no prediction across it
    pc2 = PlausibilityCheck(s, problem, predictor=DelayCompensation(RampPredictor(), None, TS))
    assert pc2.model(0.0, 0.0, False, 0.01, 0.0, 3e5, 1, 3) is None
    assert pc2.model(0.0, 0.02, False, 0.01, 0.0, 9e5, 2, 3) is None and pc2.pressure_peak == 0.0
    assert pc2.model(0.0, 0.05, False, 0.01, 0.0, 2e5, 1, 3) is None and pc2.pressure_peak == 0.0
    assert not PlausibilityCheck(s, problem).residual_summary()["pressure_residual"]


def test_the_model_check_needs_the_pressure_model_and_can_be_off(problem):
    assert not PlausibilityCheck(PlausibilitySettings(), problem, pressure_model=False).model_check
    off = PlausibilityCheck(PlausibilitySettings(model_check=False), problem)
    assert feed(off, [1e5] * 10) == [None] * 10
    assert not PlausibilityCheck(PlausibilitySettings(enabled=False), problem).model_check


@pytest.mark.parametrize("key, value, needle", [
    ("model_allowance", -1.0, "[plausibility] model_allowance: must be >= 0"),
    ("model_threshold", 0.0, "[plausibility] model_threshold: must be > 0"),
    ("model_latch", math.inf, "[plausibility] model_latch"),
    ("model_check", 1, "[plausibility] model_check"),
])
def test_model_check_config_errors_are_one_line(key, value, needle):
    with pytest.raises(RuntimeConfigError) as info:
        runtime_config_from_mapping({"plausibility": {key: value}}, "rt.toml")
    assert needle in str(info.value) and "\n" not in str(info.value)


def test_the_shipped_runtime_toml_has_the_model_defaults():
    from runtime.config import load_runtime_config
    from support import RUNTIME_TOML

    assert load_runtime_config(RUNTIME_TOML).plausibility == RuntimeConfig().plausibility


# --------------------------------------------------------------------------- closed loop
PRESSURE_ON = RuntimeConfig().replace(plausibility__model_pressure=True)


def fault_run(kind, onset, profile="clutch-typical", seed=0, duration=None, runtime=None):
    out = bench.run(profile, seed, "explicit", bench.SensorFault(kind, onset), runtime=runtime, duration=duration)
    return out, bench.detection(out, onset)


@needs_tree
def test_a_sensor_toggling_its_lowest_bit_while_the_piston_moves_is_caught_by_the_model(tmp_path):
    """Toggled from 1.9 s, in the slow ramp down (alternating FILL / HOLD / VENT with 1-bit changes
    evade the bit-exact stuck check): measured 0.24 s."""
    out, det = fault_run("toggle", 1.9, duration=2.5)
    assert det["detected_s"] is not None and det["detected_s"] <= 0.3, det
    assert det["checks"].get("model", 0) >= 1 and det["checks"].get("stuck", 0) == 0
    c = out["cycles"]
    i = np.flatnonzero((c["t"] >= 1.9) & (c["faults"].astype(int) & F_SENSOR > 0))[0]
    assert c["mode"][i] == Mode.FAILSAFE and c["u"][i] == RuntimeConfig().failsafe_valve   # that cycle
    assert out["loop"]["counters"]["implausible_cycles"] == sum(out["loop"]["plausibility"].values())


@needs_tree
def test_the_pressure_residual_catches_a_toggling_sensor_where_the_load_curve_is_flat():
    """Toggled from 1.25 s, the piston vented down from 20 mm (flat load curve): the force residual
    alone took 0.22 s (the piston 16.7 mm away), with the pressure residual 0.09 s (6.5 mm)."""
    out, det = fault_run("toggle", 1.25, duration=1.6, runtime=PRESSURE_ON)
    assert det["detected_s"] is not None and det["detected_s"] <= 0.12 and det["error_at_detection_mm"] < 8.0, det
    assert out["loop"]["model_residual"]["pressure_residual"]
    assert out["loop"]["model_residual"]["pressure_cusum_peak_Pas"] > PlausibilitySettings().model_pressure_threshold


@needs_tree
def test_a_1_mm_per_s_drift_is_caught_by_the_model_where_the_load_curve_is_steep():
    """Drift from 1.9 s (clutch-typical's ramp down to 2 mm): measured 0.82 s, 0.81 mm off."""
    _, det = fault_run("drift", 1.9)
    assert det["detected_s"] is not None and det["detected_s"] <= 1.0, det
    assert det["checks"].get("model", 0) >= 1 and det["error_at_detection_mm"] <= 1.0


@needs_tree
def test_no_false_alarm_on_the_steps_profile():
    out = bench.run("steps", 3, "explicit")
    assert sum(out["loop"]["plausibility"].values()) == 0
    assert out["loop"]["model_residual"]["cusum_peak_Ns"] < 0.5 * PlausibilitySettings().model_threshold


@pytest.mark.slow
@needs_tree
@pytest.mark.parametrize("kind", ["freeze", "toggle", "drift"])
def test_detection_over_onsets_and_seeds(kind):
    """Every freeze and toggle detected within 0.8 s; every drift with more than 3 s left in the
    profile within 3 s, and at least 24 of the 30 drifts in the run (bench/plausibility.py prints
    the whole table)."""
    detected = runs = 0
    for profile, onsets in bench.ONSETS.items():
        for onset in onsets:
            for seed in (0, 1):
                out, det = fault_run(kind, onset, profile, seed)
                left = out["cycles"]["t"][-1] - onset
                runs += 1
                detected += det["detected_s"] is not None
                if kind != "drift" or left > 3.0:
                    limit = 0.8 if kind != "drift" else 3.0
                    assert det["detected_s"] is not None and det["detected_s"] <= limit, (profile, onset, seed, det)
    assert runs == 30 and detected >= (30 if kind != "drift" else 24)


@pytest.mark.slow
@needs_tree
@pytest.mark.parametrize("controller, runtime", [("explicit", None), ("relay", None), ("explicit", PRESSURE_ON)])
def test_no_false_alarms_on_the_suite_over_noise_seeds(controller, runtime):
    res = bench.false_alarms(bench.SUITE, list(range(5)), controller, runtime)
    assert res["runs"] == 70 and res["runs_with_alarm"] == 0, res
    s = PlausibilitySettings()
    assert res["cusum_peak_Ns"] < 0.5 * s.model_threshold and res["pressure_cusum_peak_Pas"] < 0.5 * s.model_pressure_threshold
