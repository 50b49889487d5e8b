"""Valve-delay compensation in the loop: the predictor registry, the predicted state, the record.

Most tests use a small fake predictor (this module's :class:`FakePredictor`, also
loaded by name as ``"test_runtime_predictor:FakePredictor"``); the last ones use
the clutch's design model registered as ``clutch`` in the group ``qempc.predictors``.
"""
from __future__ import annotations

import math
import uuid
from importlib import metadata

import numpy as np
import pytest

from runtime.config import PredictorSettings, RuntimeConfig, runtime_config_from_mapping
from runtime.controllers import Controller, Decision, ExplicitController
from runtime.cyclelog import CycleLog, controller_state, load_cycle_record
from runtime.errors import RuntimeConfigError
from runtime.loop import ControlLoop
from runtime.predictor import DelayCompensation, create_compensation, known_predictors, predictor_class
from runtime.relay import RelayController
from support import FILL, HOLD, TS, VENT, ScriptedNode as Node, tiny_tree, virtual_bus

#: these tests script constant positions while FILL is commanded; the stuck-sensor check with
#: its default (2 samples) is tested in tests/test_runtime_safety.py, the cross-check of position
#: against pressure through the model (which such samples fail) in tests/test_model_plausibility.py
SCRIPTED = RuntimeConfig().replace(plausibility__stuck_cycles=5, plausibility__model_check=False)


class FakePredictor:
    """y += 1 mm per valve value, v += 0.01 m/s, p_A += 1 kPa per valve value; counts its calls."""

    def __init__(self, valve_delay=0.005):
        self.valve_delay = valve_delay
        self.calls: list[tuple] = []

    @classmethod
    def from_plant_table(cls, plant):
        return cls(plant.get("valve_delay", 0.005))

    def predict(self, y, v, p_a, u, duration):
        self.calls.append((y, v, p_a, u, duration))
        return y + 1e-3 * u, v + 0.01, p_a + 1e3 * u


class NoConstructor:
    valve_delay = 0.005


class Broken(FakePredictor):
    @classmethod
    def from_plant_table(cls, plant):
        raise ValueError("[plant] M: must be > 0")


class Spy(Controller):
    """No domain; FILL for e > 0, VENT otherwise; records the x~ it was given."""

    name = "spy"

    def __init__(self):
        self.seen: list[list[float]] = []

    def decide(self, xt):
        self.seen.append(list(xt))
        return Decision(FILL if xt[0] > 0 else VENT, -1, 0, False, True)



@pytest.fixture
def buses():
    """Make a pair of virtual buses on a fresh channel (closed by the conftest)."""
    def make():
        chan = f"rt-pred-{uuid.uuid4().hex}"
        return virtual_bus(chan), virtual_bus(chan)

    return make


def cycles(loop, node, n, y, r, p_a=3.9e5, t0=0.0):
    rows = []
    for k in range(n):
        node.sample(y, r, p_a)
        rows.append(loop.service(t0 + k * TS))
    node.collect()
    return rows


def test_the_controller_decides_at_the_state_predicted_with_the_command_in_flight(problem, buses, tmp_path):
    fake = FakePredictor()
    comp = DelayCompensation(fake, None, TS, "fake")
    assert comp.delay == 0.005 and comp.describe() == {"predictor": "fake", "delay_s": 0.005}
    ctrl = Spy()
    a, b = buses()
    loop = ControlLoop(a, ctrl, problem, SCRIPTED, predictor=comp,
                       cycle_log=CycleLog(tmp_path / "c.csv"))
    assert loop.compensation is comp
    assert len(fake.calls) == 1          # the warm-up, at construction (nothing compiles in the loop)
    node = Node(b)
    rows = cycles(loop, node, 5, y=0.006, r=0.010)
    loop.close()
    calls = fake.calls[1:]
    assert len(calls) == 5 and {c[4] for c in calls} == {0.005}
    # the command in flight: HOLD until the first move is sent (2 settling cycles), then FILL
    assert node.valves == [HOLD, HOLD, FILL, FILL, FILL]
    assert [c[3] for c in calls] == [HOLD, HOLD, HOLD, FILL, FILL]
    for row, call, seen in zip(rows, calls, ctrl.seen):
        # the record keeps the measured state ...
        assert row.y == 0.006 and row.p_A == 390000 and row.e == pytest.approx(0.004)
        assert (call[0], call[1], call[2]) == (row.y, row.v, row.p_A)
        # ... and the predicted one, which the controller got
        u = call[3]
        assert row.y_pred == pytest.approx(0.006 + 1e-3 * u) and row.v_pred == pytest.approx(row.v + 0.01)
        assert row.p_A_pred == pytest.approx(3.9e5 + 1e3 * u)
        assert row.e_pred == pytest.approx(max(-problem.e_sat, min(problem.e_sat, 0.010 - row.y_pred)))
        assert seen == [row.e_pred, row.v_pred, row.p_A_pred, row.r]
    rec = load_cycle_record(tmp_path / "c.csv")
    np.testing.assert_allclose(controller_state(rec), np.array(ctrl.seen))
    assert loop.summary()["delay_compensation"] == {"predictor": "fake", "delay_s": 0.005}


def test_a_failed_valve_send_leaves_the_command_in_flight_unchanged(problem, buses):
    comp = DelayCompensation(FakePredictor(), 0.004, TS, "fake")
    a, b = buses()
    loop = ControlLoop(a, Spy(), problem, SCRIPTED, predictor=comp)
    node = Node(b)
    cycles(loop, node, 4, y=0.006, r=0.010)
    assert loop.u_in_flight == FILL
    loop.sender.send_command = lambda u: None       # the bus refuses every send from now on
    cycles(loop, node, 2, y=0.006, r=0.002, t0=4 * TS)   # the controller decides VENT
    assert loop.last_u == VENT and loop.u_in_flight == FILL
    assert comp.predictor.calls[-1][3] == FILL and comp.predictor.calls[-1][4] == 0.004
    loop.close()


def test_the_relay_and_none_get_the_measured_state(problem, buses, tmp_path):
    # the relay has its own lead: no prediction even when one is configured and given
    a, b = buses()
    fake = FakePredictor()
    loop = ControlLoop(a, RelayController(), problem, SCRIPTED,
                       predictor=DelayCompensation(fake, None, TS, "fake"))
    assert loop.compensation is None and not RelayController.predicts_delay
    rows = cycles(loop, Node(b), 4, y=0.006, r=0.010)
    assert fake.calls == [] and all(math.isnan(r.y_pred) and math.isnan(r.e_pred) for r in rows)
    loop.close()
    # from the config: the relay never even loads the predictor
    cfg = runtime_config_from_mapping({"predictor": {"name": "test_runtime_predictor:Broken"}})
    a, b = buses()
    ControlLoop(a, RelayController(), problem, cfg).close()
    # name = "none": nothing predicted for the explicit controller either
    cfg = runtime_config_from_mapping({"predictor": {"name": "None"}})
    assert cfg.predictor == PredictorSettings(name="none") and not cfg.predictor.enabled
    a, b = buses()
    loop = ControlLoop(a, ExplicitController(tiny_tree()), problem, cfg, cycle_log=CycleLog(tmp_path / "c.csv"))
    assert loop.compensation is None
    rows = cycles(loop, Node(b), 4, y=0.006, r=0.010)
    loop.close()
    assert all(math.isnan(r.v_pred) for r in rows) and rows[-1].u == FILL
    rec = load_cycle_record(tmp_path / "c.csv")
    np.testing.assert_array_equal(controller_state(rec), np.column_stack([rec[c] for c in ("e", "v", "p_A", "r")]))


def test_the_predictor_comes_from_the_config_by_name(problem, buses):
    cfg = runtime_config_from_mapping({"predictor": {"name": "test_runtime_predictor:FakePredictor"}})
    a, b = buses()
    loop = ControlLoop(a, ExplicitController(tiny_tree()), problem, cfg)
    comp = loop.compensation
    assert isinstance(comp.predictor, FakePredictor)
    assert comp.delay == problem.plant["valve_delay"] == 0.005          # default: the valve delay
    loop.close()
    cfg = runtime_config_from_mapping({"predictor": {"name": "test_runtime_predictor:FakePredictor",
                                                     "delay": 0.002}})
    assert create_compensation(cfg.predictor, problem).delay == 0.002
    assert create_compensation(PredictorSettings(name="none"), problem) is None


@pytest.mark.parametrize("doc, needle", [
    ({"predictor": {"delay": -0.001}}, "[predictor] delay: must be >= 0"),
    ({"predictor": {"delay": "5ms"}}, "[predictor] delay: expected a finite number"),
    ({"predictor": {"name": ""}}, "[predictor] name: expected a non-empty string"),
    ({"predictor": {"horizon": 2}}, "[predictor] unknown key(s): horizon"),
    ({"controller": {"out_of_domain": "IGNORE"}}, "out_of_domain: expected one of CLAMP, HOLD, VENT, FILL"),
])
def test_bad_predictor_settings_name_the_key(doc, needle):
    with pytest.raises(RuntimeConfigError) as info:
        runtime_config_from_mapping(doc, "rt.toml")
    assert needle in str(info.value) and "rt.toml" in str(info.value)


def test_leaf_is_read_as_clamp_and_clamp_is_the_default():
    assert RuntimeConfig().controller.out_of_domain == "CLAMP"
    cfg = runtime_config_from_mapping({"controller": {"out_of_domain": "leaf"}})
    assert cfg.controller.out_of_domain == "CLAMP"


@pytest.mark.parametrize("name, needle", [
    ("kalman", "unknown predictor 'kalman'; known: clutch"),
    ("no_such_package.model:Predictor", "cannot import no_such_package.model"),
    ("test_runtime_predictor:Missing", "test_runtime_predictor has no Missing"),
    ("test_runtime_predictor:NoConstructor", "has no from_plant_table(plant) constructor"),
    ("test_runtime_predictor:Broken", "cannot be built from [plant]"),
])
def test_a_predictor_that_cannot_be_loaded_is_a_config_error_naming_the_fix(problem, name, needle):
    with pytest.raises(RuntimeConfigError) as info:
        create_compensation(PredictorSettings(name=name), problem)
    msg = str(info.value)
    assert needle in msg, msg
    if "import" in needle or "has no M" in needle:
        assert 'name = "none"' in msg and "pip install" in msg


def test_a_registered_predictor_whose_package_is_missing_names_the_fix(problem, monkeypatch):
    ep = metadata.EntryPoint(name="clutch", value="plant_emulator_gone.predictor:ClutchPredictor",
                             group="qempc.predictors")
    monkeypatch.setattr("runtime.predictor.REGISTRY.entry_points", lambda: {"clutch": ep})
    with pytest.raises(RuntimeConfigError) as info:
        create_compensation(PredictorSettings(), problem)
    msg = str(info.value)
    assert "[predictor] 'clutch'" in msg and "plant_emulator_gone" in msg
    assert "pip install" in msg and '[predictor] name = "none"' in msg
    monkeypatch.setattr("runtime.predictor.REGISTRY.entry_points", lambda: {})
    with pytest.raises(RuntimeConfigError, match="none registered: is the qempc package installed"):
        predictor_class("clutch")


@pytest.mark.parametrize("delay", [0.0101, math.inf, math.nan])
def test_the_delay_must_fit_one_sample(problem, delay):
    with pytest.raises(RuntimeConfigError, match=r"\[predictor\] delay"):
        DelayCompensation(FakePredictor(), delay, TS, "fake")
    with pytest.raises(RuntimeConfigError, match="valve_delay of predictor 'fake'"):
        DelayCompensation(FakePredictor(valve_delay=delay), None, TS, "fake")
    assert DelayCompensation(FakePredictor(), 0.0, TS).delay == 0.0


# ------------------------------------------------------------------ the clutch's design model
def test_the_clutch_predictor_is_the_registered_design_model(problem):
    assert known_predictors()["clutch"] == "plant_emulator.predictor:ClutchPredictor"
    predictor_mod = pytest.importorskip("plant_emulator.predictor")   # written by another engineer
    comp = create_compensation(RuntimeConfig().predictor, problem)
    assert isinstance(comp.predictor, predictor_mod.ClutchPredictor)
    assert comp.delay == comp.predictor.valve_delay == problem.plant["valve_delay"] == 0.005
    ref = predictor_mod.ClutchPredictor.from_plant_table(problem.plant)
    for state in [(0.006, 0.0, 3.9e5, FILL), (0.012, -0.08, 2.5e5, VENT), (0.020, 0.03, 4.4e5, HOLD)]:
        got = comp.predict(*state)
        assert got == ref.predict(*state, 0.005) and all(isinstance(g, float) for g in got)
    fill, hold, vent = (comp.predict(0.012, 0.0, 3.0e5, u) for u in (FILL, HOLD, VENT))
    assert fill[2] > hold[2] > vent[2] and fill[1] > hold[1] > vent[1]   # the command in flight matters
    # compiled (or loaded from numba's cache) at construction, not in the first control cycle
    from plant_emulator import physics

    sigs = getattr(physics.simplified_step, "signatures", None)
    assert sigs is None or len(sigs) >= 1


def test_the_explicit_controller_gets_the_clutch_prediction_by_default(problem, buses):
    pytest.importorskip("plant_emulator.predictor")
    a, b = buses()
    loop = ControlLoop(a, ExplicitController(tiny_tree()), problem, SCRIPTED)
    assert loop.compensation is not None and loop.compensation.name == "clutch"
    rows = cycles(loop, Node(b), 5, y=0.006, r=0.010)
    loop.close()
    ref = create_compensation(RuntimeConfig().predictor, problem)
    for row, u in zip(rows, [HOLD, HOLD, HOLD, FILL, FILL]):
        assert (row.y_pred, row.v_pred, row.p_A_pred) == ref.predict(row.y, row.v, row.p_A, u)
    assert [r.u for r in rows] == [HOLD, HOLD, FILL, FILL, FILL]
