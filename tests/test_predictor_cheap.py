"""The cheap valve-delay predictor (``[predictor] scheme = "ros4"``, issue 23 item 2).

The same 3rd-order design model as today's predictor, integrated by a 4th-order Rosenbrock
method in 2 steps (the one crossing the friction band in 2 more): it must stay within a stated
tolerance of today's event-aware RK4 over a grid of operating states and every valve command,
converge to it with 4th order away from the friction band, and leave the default (today's
predictor, bit for bit) untouched.
"""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from plant_emulator.errors import ParameterError
from plant_emulator.params import ClutchParams
from plant_emulator.physics import FILL, HOLD, VENT, holding_pressure, simplified_step
from plant_emulator.predictor import ROS4_REFINE, ROS4_SUBSTEPS, ClutchPredictor, ros4_step
from runtime.config import PredictorSettings, RuntimeConfig, runtime_config_from_mapping
from runtime.errors import RuntimeConfigError
from runtime.predictor import create_compensation

DELAY = 0.005  # s, [plant] valve_delay
PARAMS = ClutchParams()
PRM = PARAMS.as_array()

#: Tolerance of the default ros4 (2 steps, refine 2) against today's predictor over GRID
#: (measured: 61.7 um, 24.2 mm/s, 1.70 kPa at worst; median |dy| 1.3 um). Over the states of
#: recorded closed-loop runs the worst is 44 um / 19.9 mm/s / 0.99 kPa, p99 8.9 um / 3.6 mm/s /
#: 169 Pa (bench/predictor.py), all where the velocity crosses the friction band.
TOL_Y, TOL_V, TOL_P = 75e-6, 0.030, 2.5e3      # m, m/s, Pa
TOL_Y_MEDIAN = 5e-6                            # m

#: Operating states: the stroke the controllers use, |v| up to 0.18 m/s (closed loop: -0.10 ..
#: 0.17 m/s), p_A from 35 kPa below to 50 kPa above the holding pressure (closed loop: -35 .. +51
#: kPa), each with VENT, HOLD and FILL in flight.
GRID = [(y, v, holding_pressure(y, PRM) + dp, u) for y, v, dp, u in itertools.product(
    (0.0005, 0.003, 0.008, 0.014, 0.020, 0.023), (-0.12, -0.03, -0.005, 0.0, 0.005, 0.03, 0.12, 0.18),
    (-35e3, -10e3, 0.0, 10e3, 35e3, 50e3), (VENT, HOLD, FILL))]


def _predict_grid(pred: ClutchPredictor) -> np.ndarray:
    return np.array([pred.predict(*state, DELAY) for state in GRID])


@pytest.fixture(scope="module")
def today() -> np.ndarray:
    """Today's predictor over GRID."""
    return _predict_grid(ClutchPredictor(PARAMS))


def test_the_cheap_prediction_is_within_the_stated_tolerance_of_todays(today):
    cheap = ClutchPredictor(PARAMS, scheme="ros4")
    assert (cheap.fixed_substeps, cheap.refine) == (ROS4_SUBSTEPS, ROS4_REFINE) == (2, 2)
    err = np.abs(_predict_grid(cheap) - today)
    assert np.isfinite(err).all()
    assert err[:, 0].max() <= TOL_Y, err[:, 0].max()
    assert err[:, 1].max() <= TOL_V, err[:, 1].max()
    assert err[:, 2].max() <= TOL_P, err[:, 2].max()
    assert np.median(err[:, 0]) <= TOL_Y_MEDIAN
    # the refinement at the friction band is what makes 2 steps good enough: without it, worse
    plain = np.abs(_predict_grid(ClutchPredictor(PARAMS, scheme="ros4", refine=0)) - today)
    assert plain[:, 0].max() > 1.5 * err[:, 0].max()


def test_more_steps_converge_to_todays_prediction(today):
    fine = np.abs(_predict_grid(ClutchPredictor(PARAMS, scheme="ros4", substeps=16, refine=0)) - today)
    assert fine[:, 0].max() < 3e-6 and fine[:, 1].max() < 5e-4 and fine[:, 2].max() < 75.0


@pytest.mark.parametrize("state", [(0.010, 0.15, 4.38e5, FILL), (0.012, -0.12, 3.76e5, VENT),
                                   (0.008, 0.10, 4.28e5, HOLD)])
def test_it_is_fourth_order_away_from_the_friction_band(state):
    ref = simplified_step(*state, DELAY, 2000, PRM)
    errs = [abs(ros4_step(*state, DELAY, n, PRM, 0)[0] - ref[0]) for n in (4, 8)]
    assert errs[0] / errs[1] > 10.0, errs            # 2^4 = 16 for order 4; 8 would be order 3
    assert errs[0] < 1e-8                           # m


def test_the_default_config_is_todays_predictor_exactly(problem):
    settings = RuntimeConfig().predictor
    assert settings == PredictorSettings() and settings.options() == {}
    comp = create_compensation(settings, problem)
    pred = comp.predictor
    assert pred.scheme == "rk4" and pred.fixed_substeps is None and pred.refine is None
    assert repr(pred) == "ClutchPredictor(valve_delay=0.005, max_substep=0.00025)"
    assert comp.describe() == {"predictor": "clutch", "delay_s": 0.005}        # the summary unchanged
    for y, v, p_a, u in GRID[::7]:
        assert comp.predict(y, v, p_a, u) == simplified_step(y, v, p_a, u, DELAY, 20, PRM)


def test_the_cheap_scheme_is_selected_in_the_predictor_section(problem):
    cfg = runtime_config_from_mapping({"predictor": {"scheme": "ROS4", "substeps": 3, "refine": 0}})
    assert cfg.predictor.options() == {"scheme": "ros4", "substeps": 3, "refine": 0}
    comp = create_compensation(cfg.predictor, problem)
    assert (comp.predictor.scheme, comp.predictor.fixed_substeps, comp.predictor.refine) == ("ros4", 3, 0)
    state = (0.012, 0.0, 4.1e5, FILL)
    assert comp.predict(*state) == ros4_step(*state, DELAY, 3, PRM, 0)
    assert comp.describe()["options"] == {"scheme": "ros4", "substeps": 3, "refine": 0}
    # scheme only: the ros4 defaults; today's rk4 with a fixed sub-step count is also selectable
    only = create_compensation(runtime_config_from_mapping({"predictor": {"scheme": "ros4"}}).predictor, problem)
    assert (only.predictor.fixed_substeps, only.predictor.refine) == (2, 2)
    rk4 = create_compensation(runtime_config_from_mapping({"predictor": {"substeps": 10}}).predictor, problem)
    assert rk4.predict(*state) == simplified_step(*state, DELAY, 10, PRM)


@pytest.mark.parametrize("doc, needle", [
    ({"scheme": "euler"}, "scheme: expected one of rk4, ros4, got 'euler'"),
    ({"scheme": "rk4", "refine": 2}, "refine: only for scheme = 'ros4'"),
    ({"substeps": 0}, "[predictor] substeps: must be >= 1"),
    ({"substeps": 2.5}, "[predictor] substeps: expected an integer"),
    ({"scheme": "ros4", "refine": -1}, "[predictor] refine: must be >= 0"),
])
def test_bad_scheme_settings_name_the_key(problem, doc, needle):
    with pytest.raises(RuntimeConfigError) as info:
        create_compensation(runtime_config_from_mapping({"predictor": doc}, "rt.toml").predictor, problem)
    assert needle in str(info.value), str(info.value)


@pytest.mark.parametrize("kwargs", [{"scheme": "ros2"}, {"substeps": 0}, {"substeps": True},
                                    {"scheme": "ros4", "refine": 1.5}])
def test_the_predictor_refuses_bad_scheme_arguments(kwargs):
    with pytest.raises(ParameterError):
        ClutchPredictor(PARAMS, **kwargs)
