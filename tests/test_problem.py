"""The problem definition: config parsing, identity (hash), cost (28) and constraints."""
from __future__ import annotations

import copy
import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from partition_tools.errors import PartitionConfigError, PartitionToolsError
from partition_tools.nip import evaluate_sequence
from partition_tools.problem import Problem
from partition_tools.problems import (DOUBLE_INTEGRATOR_CONFIG, clutch_problem, double_integrator_problem,
                                      load_problem, problem_from_config)
from plant_emulator.params import ClutchParams
from plant_emulator.physics import simplified_step, valve_flow

from support import CLUTCH_TOML


@pytest.fixture(scope="module")
def clutch() -> Problem:
    return clutch_problem(CLUTCH_TOML)


@pytest.fixture(scope="module")
def clutch_config() -> dict:
    with open(CLUTCH_TOML, "rb") as fh:
        return tomllib.load(fh)


def _write_toml(path: Path, config: dict) -> Path:
    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    lines = []
    for table, entries in config.items():
        lines.append(f"[{table}]")
        lines += [f"{k} = {value(v)}" for k, v in entries.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


# ---------------------------------------------------------------------------
# the clutch instance
# ---------------------------------------------------------------------------
def test_clutch_problem_matches_paper_section_4_2(clutch):
    assert clutch.name == "clutch"
    assert clutch.horizon == 10
    assert clutch.Ts == 0.01
    assert clutch.levels.tolist() == [1, 2, 3]
    assert (clutch.y_min, clutch.y_max) == (0.0, 0.025)
    assert math.isinf(clutch.delta)  # no terminal constraint (6) in section 4.2
    assert clutch.param_names == ("e", "v", "p_A", "r")
    assert clutch.param_units == ("m", "m/s", "Pa", "m")
    np.testing.assert_array_equal(clutch.box_lo, [-0.005, -0.05, 101300.0, 0.0001])
    np.testing.assert_array_equal(clutch.box_hi, [0.005, 0.15, 950000.0, 0.024])
    assert clutch.spec["substeps"] == 20
    assert (clutch.spec["Q"], clutch.spec["R"], clutch.spec["P"]) == (1.0, 0.1, 1.0)
    assert clutch.n_sequences == 3 ** 10
    assert clutch.plant == {k: getattr(ClutchParams(), k) for k in clutch.plant}


def test_default_config_is_the_shipped_file(clutch):
    assert clutch_problem().hash() == clutch.hash()
    assert load_problem(CLUTCH_TOML).hash() == clutch.hash()


def test_definition_is_json_and_hash_tracks_every_value(clutch, clutch_config):
    d = clutch.definition()
    assert json.loads(json.dumps(d)) == d
    assert set(d) == {"plant", "problem"}
    assert len(clutch.hash()) == 64
    # same values from a dict -> same hash; any change of [plant] or [problem] -> new hash
    assert clutch_problem(copy.deepcopy(clutch_config)).hash() == clutch.hash()
    for table, key, value in (("problem", "Q", 2.0), ("problem", "horizon", 9),
                              ("plant", "F_C", 150.0), ("problem", "substeps", 10)):
        cfg = copy.deepcopy(clutch_config)
        cfg[table][key] = value
        assert clutch_problem(cfg).hash() != clutch.hash(), (table, key)
    # tables outside [plant]/[problem] do not enter the problem identity
    cfg = copy.deepcopy(clutch_config)
    cfg.setdefault("builder", {})["anything"] = 1
    assert clutch_problem(cfg).hash() == clutch.hash()


def test_source_hash_is_the_artifact_problem_hash(clutch, clutch_config):
    from partition_tools.build_config import BuildConfig
    from runtime.config import load_problem_config

    assert clutch.source_hash() == BuildConfig.from_toml(CLUTCH_TOML).problem_hash
    assert clutch.source_hash() == load_problem_config(CLUTCH_TOML).problem_hash()
    assert clutch.raw["problem"]["horizon"] == 10
    # spelling does not change the definition hash, but does change the raw-table hash
    cfg = copy.deepcopy(clutch_config)
    cfg["plant"]["M"] = 10  # int instead of 10.0
    cfg["problem"]["e_sat"] = 0.005  # the same value again
    cfg["plant"]["valve_delay"] = ClutchParams().valve_delay
    spelled = clutch_problem(cfg)
    assert spelled.hash() == clutch.hash()
    cfg2 = copy.deepcopy(clutch_config)
    del cfg2["problem"]["e_sat"]  # required, as in the runtime (runtime.config.read_e_sat)
    with pytest.raises(PartitionConfigError, match=r"\[problem\] e_sat: missing required key"):
        clutch_problem(cfg2)


def _plain_cost_28(xt, seq, prm: ClutchParams, Ts=0.01, n_sub=20, Q=1.0, R=0.1, P=1.0):
    """Plain-Python (28) on the 3rd-order model; returns (J, feasible)."""
    e, v, p_a, r = (float(x) for x in xt)
    arr = prm.as_array()
    y = r - e
    w_span = 2.0 * prm.rho_0 * prm.C_v_in * prm.P_S
    J = 0.0
    feasible = True
    for u in seq:
        J += Q * ((y - r) / r) ** 2 + R * (valve_flow(p_a, int(u), arr) / w_span) ** 2
        y, v, p_a = simplified_step(y, v, p_a, int(u), Ts, n_sub, arr)
        feasible &= 0.0 <= y <= 0.025
    J += P * ((y - r) / r) ** 2
    return J, feasible


def test_cost_28_matches_plain_python(clutch):
    rng = np.random.default_rng(28)
    X = clutch.random_points(6, rng)
    X[0] = [0.002, 0.01, 3.5e5, 0.012]
    prm = ClutchParams.from_toml(CLUTCH_TOML)
    seqs = [np.full(10, 2), np.full(10, 3), np.full(10, 1), [3, 3, 2, 2, 1, 1, 2, 3, 2, 2],
            rng.integers(1, 4, 10)]
    n_feasible = 0
    for seq in seqs:
        J, feas = evaluate_sequence(clutch, np.asarray(seq, dtype=np.int8), X)
        for p in range(X.shape[0]):
            J_ref, feas_ref = _plain_cost_28(X[p], seq, prm)
            assert J[p] == pytest.approx(J_ref, rel=1e-12)
            assert feas[p] == feas_ref
            n_feasible += feas_ref
    assert 0 < n_feasible < len(seqs) * X.shape[0]  # both cases exercised


# ---------------------------------------------------------------------------
# the small instance
# ---------------------------------------------------------------------------
def test_double_integrator_default_and_toml_roundtrip(tmp_path):
    d = double_integrator_problem()
    assert d.name == "double_integrator"
    assert d.levels.tolist() == [-1, 0, 1]
    assert d.n_params == 2 and d.n_state == 2
    path = _write_toml(tmp_path / "di.toml", DOUBLE_INTEGRATOR_CONFIG)
    d2 = load_problem(path)
    assert d2.hash() == d.hash()
    assert problem_from_config(copy.deepcopy(DOUBLE_INTEGRATOR_CONFIG)).hash() == d.hash()


def test_double_integrator_cost_matches_plain_python():
    d = double_integrator_problem()
    cfg = DOUBLE_INTEGRATOR_CONFIG["problem"]
    Ts, Q, R, P = cfg["Ts"], cfg["Q"], cfg["R"], cfg["P"]
    X = np.array([[0.3, -0.2], [-0.5, 0.4], [0.9, 1.0]])
    for seq in ([1, 1, 0, -1, -1, 0, 0], [-1] * 7, [0] * 7):
        J, feas = evaluate_sequence(d, np.array(seq, dtype=np.int8), X)
        for p, (e, v) in enumerate(X):
            y, ref, ok = -e, 0.0, True
            J_ref = 0.0
            for u in seq:
                J_ref += Q * (y - ref) ** 2 + R * u * u
                y, v = y + Ts * v + 0.5 * Ts * Ts * u, v + Ts * u
                ok &= -1.0 <= y <= 1.0
            J_ref += P * (y - ref) ** 2
            assert J[p] == pytest.approx(J_ref, rel=1e-12)
            assert feas[p] == ok


def test_terminal_constraint_delta():
    cfg = copy.deepcopy(DOUBLE_INTEGRATOR_CONFIG)
    cfg["problem"]["delta"] = 0.05
    d = problem_from_config(cfg)
    assert d.delta == 0.05 and d.spec["delta"] == 0.05
    assert double_integrator_problem().spec["delta"] is None
    assert d.hash() != double_integrator_problem().hash()
    X = np.array([[0.0, 0.0], [0.5, 0.0]])  # y_0 = 0 (at r) and y_0 = -0.5
    J, feas = evaluate_sequence(d, np.zeros(7, dtype=np.int8), X)
    assert feas.tolist() == [True, False]  # staying at -0.5 misses |y_N - r| <= 0.05


# ---------------------------------------------------------------------------
# config errors name the key
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("table,key,value,needle", [
    ("problem", "horizon", 0, "[problem] horizon"),
    ("problem", "horizon", 2.5, "[problem] horizon"),
    ("problem", "levels", [1, 2, 4], "[problem] levels"),
    ("problem", "levels", [1, 1, 2], "[problem] levels"),
    ("problem", "levels", "123", "[problem] levels"),
    ("problem", "Q", -1.0, "[problem] Q"),
    ("problem", "R", "0.1", "[problem] R"),
    ("problem", "Ts", 0.0, "[problem] Ts"),
    ("problem", "Ts", 10.0, "[problem] Ts: must be <= 1.0"),          # the runtime's TS_MAX
    ("problem", "y_max", -1.0, "[problem] y_max"),
    ("problem", "box_lo", [0.0, 0.0, 0.0], "[problem] box_lo"),
    ("problem", "box_hi", [0.005, 0.15, 950000.0, 0.00001], "[problem] box_hi"),
    ("problem", "box_lo", [-0.005, -0.05, 101300.0, 0.0], "[problem] box_lo"),
    ("problem", "box_lo", [-0.01, -0.05, 101300.0, 0.0001], "[problem] box_lo"),
    ("problem", "substeps", 0, "[problem] substeps"),
    ("problem", "delta", -0.1, "[problem] delta"),
    ("problem", "name", "tank", "[problem] name"),
    ("problem", "colour", "red", "colour"),
    ("plant", "M", -10.0, "M"),
    ("plant", "no_such_parameter", 1.0, "no_such_parameter"),
])
def test_config_errors_name_the_key(clutch_config, table, key, value, needle):
    cfg = copy.deepcopy(clutch_config)
    cfg[table][key] = value
    with pytest.raises(PartitionConfigError) as exc:
        clutch_problem(cfg)
    assert needle in str(exc.value)
    assert isinstance(exc.value, PartitionToolsError) and isinstance(exc.value, ValueError)


def test_missing_required_key(clutch_config):
    cfg = copy.deepcopy(clutch_config)
    del cfg["problem"]["horizon"]
    with pytest.raises(PartitionConfigError, match=r"\[problem\] horizon: missing required key"):
        clutch_problem(cfg)


def test_file_level_errors(tmp_path):
    with pytest.raises(PartitionConfigError, match="config file not found"):
        load_problem(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[problem\nname = 1\n")
    with pytest.raises(PartitionConfigError, match="invalid TOML"):
        load_problem(bad)
    no_table = tmp_path / "no_problem.toml"
    no_table.write_text("[plant]\nM = 10.0\n")
    with pytest.raises(PartitionConfigError, match=r"missing table \[problem\]"):
        load_problem(no_table)
    unknown = _write_toml(tmp_path / "unknown.toml", {"problem": {"name": "tank"}})
    with pytest.raises(PartitionConfigError, match=r"\[problem\] name: unknown problem 'tank'"):
        load_problem(unknown)
    cfg = copy.deepcopy(DOUBLE_INTEGRATOR_CONFIG)
    cfg["plant"]["gain"] = 0.0
    with pytest.raises(PartitionConfigError, match=r"<config>: \[plant\] gain"):
        problem_from_config(cfg)
    with pytest.raises(PartitionConfigError, match=str(tmp_path / "di.toml").replace("\\", "\\\\")
                       + r": \[problem\] levels"):
        cfg = copy.deepcopy(DOUBLE_INTEGRATOR_CONFIG)
        cfg["problem"]["levels"] = [0]
        load_problem(_write_toml(tmp_path / "di.toml", cfg))


def test_level_index_and_random_points(clutch):
    assert clutch.level_index(np.array([3, 1, 2])).tolist() == [2, 0, 1]
    with pytest.raises(PartitionToolsError, match="not quantization levels"):
        clutch.level_index(np.array([1, 4]))
    X = clutch.random_points(500, 3)
    assert X.shape == (500, 4)
    assert np.all(X >= clutch.box_lo) and np.all(X <= clutch.box_hi)
    np.testing.assert_array_equal(X, clutch.random_points(500, 3))


def test_no_move_filler_matches_the_artifact_convention(clutch):
    from runtime.tree import no_move_value

    d = double_integrator_problem()
    assert clutch.no_move == no_move_value(clutch.levels) == 0
    assert d.no_move == no_move_value(d.levels) == -128


def test_config_file_hashes_are_the_hashes_of_the_raw_tables(tmp_path):
    from partition_tools.build_config import BuildConfig
    from runtime.hashing import problem_hash, settings_hash

    cfg = tomllib.loads(CLUTCH_TOML.read_text())
    built = BuildConfig.from_toml(CLUTCH_TOML)
    assert built.problem_hash == problem_hash(cfg["plant"], cfg["problem"])
    assert built.settings_hash == settings_hash(cfg["tolerance"], cfg["builder"])
    with pytest.raises(PartitionConfigError, match="config file not found"):
        BuildConfig.from_toml(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant\n")
    with pytest.raises(PartitionConfigError, match="bad.toml: invalid TOML"):
        BuildConfig.from_toml(bad)
