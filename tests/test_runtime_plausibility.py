"""Physical plausibility of the sensor data (runtime.plausibility, ``[plausibility]``)."""
from __future__ import annotations

import pytest

from dbc.codec import Fault
from runtime.config import PlausibilitySettings, RuntimeConfig, runtime_config_from_mapping
from runtime.errors import RuntimeConfigError
from runtime.plausibility import CHECKS, PlausibilityCheck
from support import FILL, HOLD, VENT

TS = 0.01
MM = 1e-3



def check(problem, **kw):
    return PlausibilityCheck(PlausibilitySettings(**kw), problem)


def test_the_default_thresholds_come_from_the_plants_range(problem):
    pc = check(problem)
    assert pc.y_range == pytest.approx((-1 * MM, 31 * MM))          # stroke 0..30 mm + 1 mm
    assert pc.p_range == pytest.approx((0.5e5, 10.0e5))              # 0.5 bar .. P_S + 0.5 bar
    assert pc.v_max == 0.5 and pc.stuck_cycles == 2 and pc.stop_band == 0.5 * MM
    assert RuntimeConfig().plausibility == PlausibilitySettings()
    assert set(pc.summary()) == set(CHECKS) and sum(pc.summary().values()) == 0


def test_each_threshold_is_configurable_and_a_bad_one_is_named():
    cfg = runtime_config_from_mapping({"plausibility": {"stroke_margin": 2e-3, "max_velocity": 1.0, "p_min": 0.8e5,
                                                        "p_margin": 1e5, "stuck_cycles": 8, "stop_band": 1e-3,
                                                        "enabled": True}})
    assert cfg.plausibility == PlausibilitySettings(True, 2e-3, 1.0, 0.8e5, 1e5, 8, 1e-3)
    for doc, needle in (({"stuck_cycles": 1}, "[plausibility] stuck_cycles: must be >= 2"),
                        ({"max_velocity": 0}, "[plausibility] max_velocity: must be > 0"),
                        ({"stroke_margin": -1e-3}, "[plausibility] stroke_margin: must be >= 0"),
                        ({"bogus": 1}, "[plausibility] unknown key(s): bogus")):
        with pytest.raises(RuntimeConfigError) as info:
            runtime_config_from_mapping({"plausibility": doc}, "rt.toml")
        assert needle in str(info.value)
    with pytest.raises(RuntimeConfigError) as info:
        runtime_config_from_mapping({"recovery": {"margin": -1.0}}, "rt.toml")
    assert "[recovery] margin: must be >= 0" in str(info.value)


@pytest.mark.parametrize("y, ok", [(45 * MM, False), (31.5 * MM, False), (-1.5 * MM, False), (float("nan"), False),
                                   (30.9 * MM, True), (-0.9 * MM, True), (12 * MM, True)])
def test_stroke(problem, y, ok):
    pc = check(problem)
    assert pc.position(y, 0.0, 1, HOLD) == (None if ok else "stroke")
    assert pc.counts["stroke"] == (0 if ok else 1)


def test_rate_against_the_previous_in_stroke_sample(problem):
    pc = check(problem)
    assert pc.position(10 * MM, 0.00, 1, HOLD) is None
    assert pc.position(14.9 * MM, 0.01, 1, HOLD) is None            # 0.49 m/s
    assert pc.position(20.0 * MM, 0.02, 1, HOLD) == "rate"          # 0.51 m/s
    assert pc.position(20.1 * MM, 0.03, 1, HOLD) is None            # 0.26 m/s since 14.9 mm: reachable
    assert pc.position(26.0 * MM, 0.04, 1, HOLD) == "rate"          # a one-sample spike ...
    assert pc.position(20.2 * MM, 0.05, 1, HOLD) is None            # ... is rejected once, not twice
    assert pc.position(45 * MM, 0.06, 1, HOLD) == "stroke"          # an out-of-stroke spike ...
    assert pc.position(20.3 * MM, 0.07, 1, HOLD) is None            # ... is not the rate reference
    assert pc.counts == {"stroke": 1, "rate": 2, "pressure": 0, "stuck": 0, "model": 0}
    # a spike in the very first sample is the reference: the next true sample is rejected once,
    # the one after it agrees with that one and re-anchors the check
    pc = check(problem)
    assert pc.position(25.0 * MM, 0.00, 1, HOLD) is None
    assert pc.position(10.0 * MM, 0.01, 1, HOLD) == "rate"
    assert pc.position(10.1 * MM, 0.02, 1, HOLD) is None
    assert pc.position(10.2 * MM, 0.03, 1, HOLD) is None
    assert pc.counts["rate"] == 1
    # lost frames: the AliveCounter says 3 sample steps since the previous one, 3 x the distance
    for steps, want in ((1, "rate"), (3, None)):
        pc = check(problem)
        pc.position(10 * MM, 0.0, 1, HOLD)
        assert pc.position(22 * MM, 0.01, steps, HOLD) == want       # 12 mm: 1.2 or 0.4 m/s


def test_pressure(problem):
    pc = check(problem)
    assert pc.pressure(3.9e5, 1.013e5) is None
    assert pc.pressure(0.4e5, 1.013e5) == "pressure"
    assert pc.pressure(3.9e5, 10.1e5) == "pressure"
    assert pc.pressure(float("nan"), 1.013e5) == "pressure"
    assert pc.counts["pressure"] == 3
    # the precise bit: an implausible value is not a timeout
    assert pc.check(None, 0.0, 1, HOLD, 3.9e5, 0.3e5) == int(Fault.SENSOR_IMPLAUSIBLE)
    assert pc.check(45 * MM, 0.0, 1, HOLD, 3.9e5, 1e5) == int(Fault.SENSOR_IMPLAUSIBLE)
    assert pc.check(45 * MM, 0.0, 1, HOLD, 3.9e5, 0.3e5) == int(Fault.SENSOR_IMPLAUSIBLE)
    assert pc.check(10 * MM, 0.0, 1, HOLD, 3.9e5, 1e5) == 0


def test_stuck_needs_open_valves_for_every_unchanged_sample_and_is_latched(problem):
    pc = check(problem, stuck_cycles=5)
    y = 10 * MM
    assert pc.position(y, 0.00, 1, FILL) is None
    outcomes = [pc.position(y, 0.01 * k, 1, FILL) for k in range(1, 6)]
    assert outcomes == [None, None, None, None, "stuck"]            # the 5th unchanged sample
    assert pc.position(y, 0.06, 1, HOLD) == "stuck"                 # latched while frozen
    assert pc.position(y + 1e-6, 0.07, 1, HOLD) is None             # one bit of change clears it
    # HOLD in between restarts the count; VENT counts like FILL
    pc = check(problem, stuck_cycles=5)
    seq = [FILL, FILL, FILL, HOLD, VENT, VENT, VENT, VENT, VENT]
    out = [pc.position(y, 0.01 * k, 1, u) for k, u in enumerate(seq)]
    assert out == [None] * 8 + ["stuck"]
    # the default: the 2nd unchanged sample
    pc = check(problem)
    assert [pc.position(y, 0.01 * k, 1, FILL) for k in range(3)] == [None, None, "stuck"]


@pytest.mark.parametrize("y", [0.0, 0.4 * MM, 29.6 * MM, 30.0 * MM])
def test_a_piston_resting_at_an_end_stop_is_not_stuck(problem, y):
    pc = check(problem)
    assert all(pc.position(y, 0.01 * k, 1, FILL if y > 0.015 else VENT) is None for k in range(20))
    assert all(pc.position(y, 0.2 + 0.01 * k, 1, VENT if y > 0.015 else FILL) is None for k in range(20))


def test_disabled_checks_accept_anything(problem):
    pc = check(problem, enabled=False)
    assert pc.position(45 * MM, 0.0, 1, FILL) is None and pc.pressure(0.0, 20e5) is None
