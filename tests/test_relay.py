"""The relay baseline (runtime/relay.py): band edges, hysteresis, lead, pressure band, config."""
from __future__ import annotations

import math

import numpy as np
import pytest

from runtime.controllers import Controller, ControllerContext, Decision, controller_class
from runtime.errors import RuntimeConfigError
from runtime.relay import DEFAULTS, FILL, HOLD, VENT, RelayController, RelaySettings

R = 0.010  # reference [m]
P = 4.0e5  # a mid-range chamber pressure [Pa]
ON = 2.0e-4  # band_on of the settings below at r = R [m]
OFF = 1.0e-4  # band_off = hysteresis * band_on [m]
TINY = 1e-9


def relay(**kw) -> RelayController:
    base = dict(band_abs=ON, band_rel=0.0, hysteresis=0.5, t_lead=0.0)
    base.update(kw)
    return RelayController(**base)


def u_of(c: RelayController, e: float, v: float = 0.0, p: float = P, r: float = R) -> int:
    return c.decide([e, v, p, r]).u


def test_is_a_runtime_controller_with_a_decision():
    c = relay()
    assert isinstance(c, Controller)
    d = c.decide(np.array([0.0, 0.0, P, R]))
    assert isinstance(d, Decision)
    assert d == Decision(HOLD, -1, 0, False, True)
    assert controller_class("relay") is RelayController


def test_band_edges_from_hold():
    c = relay()
    assert c.bands(R) == pytest.approx((ON, OFF))
    assert u_of(c, ON) == HOLD  # exactly on the edge: stays in the deadband
    assert u_of(c, ON + TINY) == FILL
    c.reset()
    assert u_of(c, -ON) == HOLD
    assert u_of(c, -ON - TINY) == VENT
    c.reset()
    assert u_of(c, 0.5 * (ON + OFF)) == HOLD  # inside the outer band, from HOLD: no valve


def test_hysteresis_keeps_filling_down_to_band_off():
    c = relay()
    assert u_of(c, 3 * ON) == FILL
    assert u_of(c, 0.5 * (ON + OFF)) == FILL  # between band_off and band_on: keeps filling
    assert u_of(c, OFF + TINY) == FILL
    assert u_of(c, OFF) == HOLD  # reached band_off: both valves closed
    assert u_of(c, 0.5 * (ON + OFF)) == HOLD  # and the same error now keeps HOLD (hysteresis)
    assert u_of(c, ON + TINY) == FILL


def test_hysteresis_keeps_venting_up_to_minus_band_off():
    c = relay()
    assert u_of(c, -3 * ON) == VENT
    assert u_of(c, -0.5 * (ON + OFF)) == VENT
    assert u_of(c, -OFF - TINY) == VENT
    assert u_of(c, -OFF) == HOLD
    assert u_of(c, -0.5 * (ON + OFF)) == HOLD


def test_direct_reversal_and_zero_hysteresis():
    c = relay()
    assert u_of(c, 3 * ON) == FILL
    assert u_of(c, -ON - TINY) == VENT  # overshoot past the opposite edge: straight to VENT
    assert u_of(c, ON + TINY) == FILL
    c0 = relay(hysteresis=0.0)
    assert u_of(c0, 3 * ON) == FILL
    assert u_of(c0, TINY) == FILL  # band_off = 0: fills until the error changes sign
    assert u_of(c0, 0.0) == HOLD


def test_band_scales_with_the_reference():
    c = relay(band_rel=0.04)
    assert c.bands(0.002)[0] == pytest.approx(ON)  # 4% of 2 mm = 0.08 mm < band_abs
    assert c.bands(0.020)[0] == pytest.approx(8e-4)  # 4% of 20 mm
    assert u_of(c, 5e-4, r=0.020) == HOLD
    assert u_of(c, 5e-4, r=0.002) == FILL


def test_velocity_lead_stops_filling_early():
    c = relay(t_lead=0.02)
    # 0.5 mm short of the target but approaching at 30 mm/s: e_lead = 0.5 - 0.6 mm < -band_on? no:
    # e_lead = 5e-4 - 0.02 * 0.03 = -1e-4 -> inside the band, HOLD (a bare relay would FILL)
    assert c.lead_error(5e-4, 0.03) == pytest.approx(-1e-4)
    assert u_of(c, 5e-4, v=0.03) == HOLD
    assert u_of(relay(), 5e-4, v=0.03) == FILL
    # moving away from the target makes the relay act earlier
    assert u_of(relay(t_lead=0.02), 1.5e-4, v=-0.005) == FILL


def test_pressure_hold_band():
    c = relay(p_fill_max=8.0e5, p_vent_min=1.2e5)
    assert u_of(c, 3 * ON, p=8.0e5) == HOLD  # no FILL at/above p_fill_max
    assert u_of(c, 3 * ON, p=7.99e5) == FILL
    c.reset()
    assert u_of(c, -3 * ON, p=1.2e5) == HOLD  # no VENT at/below p_vent_min
    assert u_of(c, -3 * ON, p=1.21e5) == VENT


def test_stroke_guard_vents_before_the_piston_reaches_y_max():
    y_max = 0.025
    c = relay(y_max=y_max, stroke_lead=0.03)
    r = 0.0227  # a reference 2.3 mm below y_max, like random --seed 6
    # far below the guard: the relay law (FILL for a large positive error)
    assert u_of(c, 3 * ON, v=0.0, r=r) == FILL
    # rising at 0.1 m/s, 3 mm below y_max: 3 mm ahead in 30 ms -> guard
    y = y_max - 0.003
    assert u_of(c, r - y, v=0.1 + TINY, r=r) == VENT
    assert c.state == VENT
    # the same state 1 mm lower is clear of the guard
    c.reset()
    assert u_of(c, r - (y - 0.001), v=0.1, r=r) == FILL
    # at p_vent_min the guard holds instead of venting
    c.reset()
    assert u_of(c, r - y, v=0.2, p=DEFAULTS.p_vent_min, r=r) == HOLD
    # e saturated at e_sat: y is somewhere below r - e_sat, the guard cannot tell (no VENT)
    low = relay(y_max=y_max, e_sat=0.005, stroke_lead=0.03)
    assert u_of(low, 0.005, v=0.25, r=0.024) == FILL  # y = 12 mm at 0.25 m/s, seen as 19 mm
    assert u_of(low, 0.0049, v=0.25, r=0.024) == VENT  # not saturated: y = 19.1 mm, 26.6 mm ahead
    # no y_max (a bare RelayController) or stroke_lead = 0: no guard
    assert u_of(relay(stroke_lead=0.03), r - y, v=0.2, r=r) == FILL
    assert u_of(relay(y_max=y_max, stroke_lead=0.0), r - y, v=0.2, r=r) == FILL


def test_stroke_guard_takes_y_max_from_the_problem():
    from pathlib import Path

    from runtime.config import load_problem_config

    prob = load_problem_config(Path(__file__).resolve().parents[1] / "configs" / "clutch.toml")
    c = RelayController.from_config(ControllerContext(problem=prob, options={"stroke_lead": 0.05}))
    assert c.y_max == prob.y_max == 0.025 and c.settings.stroke_lead == 0.05
    assert c.e_sat == prob.e_sat == 0.005
    assert RelayController(y_max=np.float32(0.025)).y_max == pytest.approx(0.025)
    with pytest.raises(RuntimeConfigError, match="y_max"):
        RelayController(y_max=True)
    assert RelayController.from_config(ControllerContext()).y_max is None
    with pytest.raises(RuntimeConfigError, match="stroke_lead"):
        RelaySettings(stroke_lead=-0.01)
    with pytest.raises(RuntimeConfigError, match="y_max"):
        RelayController(y_max=math.nan)


def test_non_finite_state_closes_the_valves():
    c = relay()
    assert u_of(c, 3 * ON) == FILL
    d = c.decide([math.nan, 0.0, P, R])
    assert d.u == HOLD and not d.feasible
    assert c.state == HOLD
    with pytest.raises(ValueError):
        c.decide([0.0, 0.0, P])


def test_defaults_and_config():
    assert RelayController().settings == DEFAULTS
    assert DEFAULTS.p_vent_min < DEFAULTS.p_fill_max
    c = RelayController.from_config(ControllerContext(options={"band_abs": 3e-4, "t_lead": 0.01}))
    assert c.settings.band_abs == 3e-4 and c.settings.t_lead == 0.01
    assert c.settings.band_rel == DEFAULTS.band_rel
    with pytest.raises(RuntimeConfigError, match="unknown key.*band_ab\\b"):
        RelayController(band_ab=1e-4)
    with pytest.raises(RuntimeConfigError, match="hysteresis"):
        RelaySettings(hysteresis=1.0)
    with pytest.raises(RuntimeConfigError, match="band_abs"):
        RelaySettings(band_abs=0.0)
    with pytest.raises(RuntimeConfigError, match="t_lead"):
        RelaySettings(t_lead="fast")
    with pytest.raises(RuntimeConfigError, match="p_vent_min"):
        RelaySettings(p_vent_min=9e5, p_fill_max=8e5)


def test_runtime_config_table_reaches_the_relay():
    from runtime.config import load_problem_config, runtime_config_from_mapping
    from runtime.controllers import create_controller

    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    prob = load_problem_config(root / "configs" / "clutch.toml")
    rcfg = runtime_config_from_mapping({"controller": {"name": "relay", "relay": {"hysteresis": 0.25}}})
    c = create_controller(rcfg.controller, prob)
    assert isinstance(c, RelayController)
    assert c.settings.hysteresis == 0.25


# ---------------------------------------------------------------------------
# a previewed reference: x~ = [e, v, p_A, r, dr], dr = r_N - r (issue 20)
# ---------------------------------------------------------------------------
NTS = 0.1  # N Ts of the shipped problem [s]


def test_preview_lead_reference():
    c = relay(preview_horizon=NTS, preview_lead=0.02)
    assert c.lead_reference(0.010, 0.005) == pytest.approx(0.011)  # 20 of 100 ms along r -> r_N
    assert relay(preview_horizon=NTS, preview_lead=0.3).lead_reference(0.010, 0.005) == 0.015  # capped at r_N
    assert c.lead_reference(0.010, math.nan) == 0.010  # no usable preview: the constant reference
    assert DEFAULTS.preview_lead == 0.02


def test_preview_equal_to_r_or_no_lead_decides_as_without_preview():
    rng = np.random.default_rng(4)
    X = np.column_stack([rng.uniform(-2e-3, 2e-3, 300), rng.uniform(-0.05, 0.05, 300),
                         rng.uniform(1.0e5, 9.0e5, 300), rng.uniform(1e-3, 0.024, 300)])
    dr = np.clip(X[:, 3] + rng.normal(0.0, 0.005, 300), 1e-4, 0.024) - X[:, 3]
    plain = relay(y_max=0.025, stroke_lead=0.03, t_lead=0.01)
    same = relay(y_max=0.025, stroke_lead=0.03, t_lead=0.01, preview_horizon=NTS)
    no_lead = relay(y_max=0.025, stroke_lead=0.03, t_lead=0.01, preview_horizon=NTS, preview_lead=0.0)
    for x, d_r in zip(X, dr):
        d = plain.decide(x)
        assert same.decide(np.append(x, 0.0)) == d  # r_N = r: the lead reference is r
        assert no_lead.decide(np.append(x, d_r)) == d  # preview_lead = 0: the preview is ignored
        assert plain.state == same.state == no_lead.state


def test_a_step_ahead_makes_the_relay_move_early():
    up, down = relay(preview_horizon=NTS), relay(preview_horizon=NTS)
    # settled on r = 10 mm: 0.2 * 5 mm = 1 mm of lead error, beyond band_on = 0.2 mm
    assert u_of(relay(), 0.0) == HOLD
    assert up.decide([0.0, 0.0, P, R, 0.005]).u == FILL
    assert down.decide([0.0, 0.0, P, R, -0.005]).u == VENT
    # a small step ahead stays inside the band
    assert relay(preview_horizon=NTS).decide([0.0, 0.0, P, R, 0.0005]).u == HOLD
    # the stroke guard still looks at the measured y = r - e, not at the lead reference
    g = relay(preview_horizon=NTS, y_max=0.025, stroke_lead=0.03)
    assert g.decide([0.0, 0.1, P, 0.024, 0.0]).u == VENT
    assert g.decide([0.0, 0.0, P, 0.010, 0.020]).u == FILL


def test_preview_needs_the_horizon():
    with pytest.raises(ValueError, match="preview_horizon"):
        relay().decide([0.0, 0.0, P, R, 0.0])
    with pytest.raises(ValueError, match=r"\(4,\)"):
        relay(preview_horizon=NTS).decide([0.0, 0.0, P])
    with pytest.raises(ValueError, match="preview_horizon"):                # a trajectory needs it too
        relay().decide([0.0, 0.0, P, R, 0.0, 0.0])
    with pytest.raises(RuntimeConfigError, match="preview_horizon"):
        relay(preview_horizon=0.0)
    with pytest.raises(RuntimeConfigError, match="preview_lead"):
        RelaySettings(preview_lead=-0.01)


def test_preview_horizon_comes_from_the_problem():
    from pathlib import Path

    from runtime.config import load_problem_config

    root = Path(__file__).resolve().parents[1]
    for name, horizon in (("clutch.toml", NTS), ("clutch-preview.toml", 0.04)):  # L Ts, L = 4
        c = RelayController.from_config(ControllerContext(problem=load_problem_config(root / "configs" / name)))
        assert c.preview_horizon == pytest.approx(horizon)
    assert RelayController.from_config(ControllerContext()).preview_horizon is None
