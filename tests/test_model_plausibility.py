"""Plausibility that uses the model (issue 22, item 4): the position cross-checked against the
pressures through the design model (``[plausibility] model_*``, :meth:`runtime.plausibility.PlausibilityCheck.model`).

Faults are injected into the position the runtime receives (``bench/plausibility.py``: a bus proxy
re-encodes ``ClutchPosition`` with a valid CRC and the same AliveCounter), in closed loop with the
full plant and the shipped tree. Measured with the defaults (allowance 300 N, threshold 1 N s; 2
noise seeds, onsets on ramps, holds and after steps of clutch-typical, steps and random:25): see
``bench/plausibility.py`` and the report in docs/runtime.md; 0 false alarms on the suite and the
held-out profiles over seeds 0-4 (explicit and relay).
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
def fault_run(kind, onset, profile="clutch-typical", seed=0, duration=None):
    out = bench.run(profile, seed, "explicit", bench.SensorFault(kind, onset), duration=duration)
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
def test_a_1_mm_per_s_drift_is_caught_by_the_model_where_the_load_curve_is_steep():
    """Drift from 1.9 s (clutch-typical's ramp down to 2 mm): measured 0.82 s, about 0.8 mm off
    (caught as the piston comes below ~10 mm, where the load curve is steep)."""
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
@pytest.mark.parametrize("controller", ["explicit", "relay"])
def test_no_false_alarms_on_the_suite_over_noise_seeds(controller):
    res = bench.false_alarms(bench.SUITE, list(range(5)), controller)
    assert res["runs"] == 70 and res["runs_with_alarm"] == 0, res
