"""ClutchPredictor: the 3rd-order design model over the valve delay (issue 11)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from plant_emulator.errors import ParameterError
from plant_emulator.params import ClutchParams
from plant_emulator.physics import FILL, HOLD, VENT, clutch_load, simplified_step
from plant_emulator.predictor import MAX_SUBSTEP, ClutchPredictor

from support import ROOT
PLANT = tomllib.loads((ROOT / "configs" / "clutch.toml").read_text())["plant"]
P0 = ClutchParams().P_0
PRM = ClutchParams().as_array()


@pytest.fixture(scope="module")
def predictor() -> ClutchPredictor:
    return ClutchPredictor.from_plant_table(PLANT)


def test_from_the_problem_files_plant_table(predictor):
    assert predictor.params == ClutchParams.from_toml(ROOT / "configs" / "clutch.toml")
    assert predictor.valve_delay == PLANT["valve_delay"] == 0.005
    assert ClutchPredictor.from_plant_table({"valve_delay": 0.02}).valve_delay == 0.02
    assert ClutchPredictor.from_plant_table({}).params == ClutchParams()


@pytest.mark.parametrize("duration, n_sub", [(0.005, 20), (0.0051, 21), (0.01, 40), (1e-5, 1),
                                             (0.00025, 1)])
def test_substeps_are_at_most_a_quarter_millisecond(predictor, duration, n_sub):
    assert predictor.substeps(duration) == n_sub
    assert duration / n_sub <= MAX_SUBSTEP * (1 + 1e-12)


def test_equals_simplified_step_bit_for_bit(predictor):
    rng = np.random.default_rng(11)
    for _ in range(200):
        y, v, p = rng.uniform(-0.004, 0.028), rng.uniform(-0.1, 0.15), rng.uniform(P0, PRM[4])
        u = int(rng.integers(1, 4))
        d = float(rng.choice([0.005, 0.002, rng.uniform(1e-4, 0.02)]))
        want = simplified_step(y, v, p, u, d, predictor.substeps(d), PRM)
        assert predictor.predict(y, v, p, u, d) == tuple(float(w) for w in want)


@pytest.mark.parametrize("duration", [0.0, -0.005, float("nan")])
def test_no_duration_is_the_identity(predictor, duration):
    assert predictor.predict(0.012, -0.03, 3.2e5, FILL, duration) == (0.012, -0.03, 3.2e5)
    with pytest.raises(ValueError):
        predictor.predict(0.012, -0.03, 3.2e5, FILL, float("inf"))


def test_fill_raises_vent_lowers_hold_keeps_the_pressure(predictor):
    d = predictor.valve_delay
    y = 0.010
    p_rest = P0 + clutch_load(y, PRM) / ClutchParams().A_A      # piston at rest: force balance
    _, _, p_fill = predictor.predict(y, 0.0, p_rest, FILL, d)
    _, _, p_vent = predictor.predict(y, 0.0, p_rest, VENT, d)
    y_hold, v_hold, p_hold = predictor.predict(y, 0.0, p_rest, HOLD, d)
    assert p_fill > p_rest + 1.5e4 and p_vent < p_rest - 5e3   # 5 ms of full flow: 0.19 / -0.08 bar
    assert abs(p_hold - p_rest) < 10.0 and abs(y_hold - y) < 1e-7 and abs(v_hold) < 1e-4
    assert predictor.predict(0.0, 0.0, P0, HOLD, d) == pytest.approx((0.0, 0.0, P0), abs=1e-9)


@pytest.mark.parametrize("table, match", [
    ({"M": 0.0}, r"<problem>: \[plant\] M: must be > 0"),
    ({"valve_delay": -0.001}, r"valve_delay: must be >= 0"),
    ({"valve_delay": "5 ms"}, r"valve_delay: must be a finite number"),
    ({"Mass": 10.0}, r"\[plant\] unknown key\(s\): Mass"),
    ({"P_S": 9e4}, r"P_S: supply pressure"),
    ([1, 2], r"\[plant\] must be a table"),
])
def test_invalid_plant_tables_raise_parameter_error(table, match):
    with pytest.raises(ParameterError, match=match):
        ClutchPredictor.from_plant_table(table)


def test_bad_substep_refused():
    with pytest.raises(ParameterError, match="max_substep"):
        ClutchPredictor(ClutchParams(), max_substep=0.0)


_PLAIN = """
import json
from plant_emulator import _jit
from plant_emulator.predictor import ClutchPredictor
p = ClutchPredictor.from_plant_table({})
rows = [p.predict(0.01, 0.02, 3e5, u, 0.005) for u in (1, 2, 3)]
print(json.dumps({"jit": _jit.HAVE_NUMBA, "rows": [[float(x).hex() for x in r] for r in rows]}))
"""


def test_plain_python_without_numba_gives_the_same_prediction(predictor):
    env = dict(os.environ, QEMPC_NO_JIT="1")
    out = json.loads(subprocess.run([sys.executable, "-c", _PLAIN], env=env, capture_output=True,
                                    text=True, check=True, timeout=120).stdout)
    assert out["jit"] is False
    here = [[float(x).hex() for x in predictor.predict(0.01, 0.02, 3e5, u, 0.005)] for u in (1, 2, 3)]
    assert out["rows"] == here


def test_compiled_at_construction_when_numba_is_installed(predictor):
    pytest.importorskip("numba")
    from plant_emulator import _jit

    if not _jit.HAVE_NUMBA:
        pytest.skip("QEMPC_NO_JIT set")
    assert len(simplified_step.signatures) >= 1     # the warm-up call compiled it
