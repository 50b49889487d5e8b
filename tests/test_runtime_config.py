"""Runtime and problem configuration, the cycle record and the running statistics."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import qempc.errors
from runtime.config import (RuntimeConfig, load_problem_config, load_runtime_config,
                            runtime_config_from_mapping)
from runtime.contract import Mode, Valve, valve_levels
from qempc.logfiles import rotated_files
from runtime.cyclelog import COLUMNS, CycleLog, load_cycle_record
from runtime.errors import RuntimeConfigError, QempcRuntimeError
from runtime.jsonsafe import jsonable, write_json
from runtime.state import StateBuilder
from runtime.stats import RunningStats, percentiles
from runtime.tree import TreeArtifact
from support import CLUTCH_TOML, RUNTIME_TOML, SHIPPED_TREE, make_loop

MM = 1e-3


# ------------------------------------------------------------------------ configuration
def test_shipped_runtime_config_equals_the_built_in_defaults():
    cfg = load_runtime_config(RUNTIME_TOML)
    default = RuntimeConfig()
    for f in dataclasses.fields(RuntimeConfig):
        if f.name != "source":
            assert getattr(cfg, f.name) == getattr(default, f.name), f.name
    assert cfg.failsafe_valve == valve_levels()["HOLD"] == 2
    assert load_runtime_config(None) == RuntimeConfig()


@pytest.mark.parametrize("doc,needle", [
    ({"loop": {"bogus": 1}}, "[loop] unknown key(s): bogus"),
    ({"nonsense": {}}, "unknown table(s): nonsense"),
    ({"controller": {"out_of_domain": "EXPLODE"}}, "out_of_domain: expected one of"),
    ({"failsafe": {"valve": "LEAF"}}, "[failsafe] valve"),
    ({"watchdog": {"ClutchSpeed": 1}}, "ClutchSpeed: unknown message"),
    ({"watchdog": {"ClutchPosition": -1}}, "must be >= 0"),
    ({"loop": {"trigger_grace": 2.0}}, "trigger_grace: must be <= 0.95"),
    ({"loop": {"trigger_grace": 2.0, "slow_bench": "yes"}}, "slow_bench: expected true or false"),
    ({"loop": {"trigger_grace": 0.01, "slow_bench": True}}, "trigger_grace: must be >= 0.05"),
    ({"estimator": {"model": "magic"}}, "model: expected one of pressure, kinematic"),
    ({"estimator": {"position_noise": 0}}, "position_noise: must be > 0"),
    ({"rt": {"cpus": [0, "x"]}}, "cpus: expected a list of integers"),
    ({"log": {"max_bytes": 10}}, "max_bytes: must be >= 4096"),
])
def test_bad_runtime_settings_name_the_key(doc, needle):
    with pytest.raises(RuntimeConfigError) as info:
        runtime_config_from_mapping(doc, "rt.toml")
    assert needle in str(info.value) and "rt.toml" in str(info.value)


def test_a_slow_bench_may_wait_longer_than_a_cycle_for_its_trigger_and_is_warned(problem, caplog):
    cfg = runtime_config_from_mapping({"loop": {"trigger_grace": 1000.0, "slow_bench": True}}, "bench.toml")
    assert cfg.loop.trigger_grace == 1000.0 and cfg.loop.slow_bench
    loop, node, bus = make_loop(problem, cfg)
    try:
        assert loop.grace == pytest.approx(10.0)
    finally:
        loop.close()
        node.bus.shutdown()
        bus.shutdown()
    assert "slow_bench: trigger_grace = 1000 Ts" in caplog.text
    assert not RuntimeConfig().loop.slow_bench


def test_controller_sub_tables_are_the_controllers_options():
    cfg = runtime_config_from_mapping({"controller": {"name": "relay", "relay": {"band_abs": 1e-4}}})
    assert cfg.controller.options == {"relay": {"band_abs": 1e-4}}
    assert cfg.replace(controller__name="explicit").controller.name == "explicit"


def test_problem_config_and_its_errors(tmp_path):
    p = load_problem_config(CLUTCH_TOML)
    assert p.Ts == 0.01 and p.e_sat == 0.005 and p.levels == (1, 2, 3)
    assert p.problem_hash() == TreeArtifact.load(SHIPPED_TREE).problem_hash
    assert p.box_lo[2] == 101300.0 and p.y_max == 0.025
    assert len(p.problem_hash()) == 64
    with pytest.raises(RuntimeConfigError, match="not found"):
        load_problem_config(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant]\n[problem]\nTs = 0.01\n")
    with pytest.raises(RuntimeConfigError, match=r"\[problem\] horizon: missing required key"):
        load_problem_config(bad)
    bad.write_text(CLUTCH_TOML.read_text().replace("e_sat = 0.005", ""))
    with pytest.raises(RuntimeConfigError, match=r"\[problem\] e_sat: missing required key"):
        load_problem_config(bad)
    bad.write_text("not toml = = 1")
    with pytest.raises(RuntimeConfigError, match="invalid TOML"):
        load_problem_config(bad)


def test_state_builder_saturates_e_and_flags_out_of_domain():
    p = load_problem_config(CLUTCH_TOML)
    sb = StateBuilder(p.e_sat, (p.box_lo, p.box_hi), 0.05)
    xt, ood = sb.build(0.002, 0.01, 3e5, 0.020)
    assert xt == [0.005, 0.01, 3e5, 0.020] and not ood          # eq. (30)
    xt, ood = sb.build(0.020, 0.01, 3e5, 0.002)
    assert xt[0] == -0.005 and not ood
    assert sb.build(0.010, 0.155, 3e5, 0.010)[1] is False       # within the 5 % margin
    assert sb.build(0.010, 0.17, 3e5, 0.010)[1] is True
    assert sb.outside([0.0, 0.17, 3e5, 0.03]) == [1, 3]


def test_valve_and_mode_values_are_the_dbc_value_tables():
    import dbc

    assert [m.name for m in Mode] == ["INIT", "RUN", "FAILSAFE", "OUT_OF_DOMAIN", "INFEASIBLE", "STOPPED"]
    assert {m.name: int(m) for m in Mode} == dbc.choices("ControllerStatus", "Mode")
    assert valve_levels() == {"VENT": 1, "HOLD": 2, "FILL": 3} == dbc.choices("ValveCommand", "ValveState")
    assert Valve.HOLD == 2 and Valve["FILL"] == 3


def test_plant_constants_come_from_the_problem_config_and_a_missing_one_is_named(tmp_path):
    p = load_problem_config(CLUTCH_TOML)
    assert p.plant_constant("M") == 10.0 and p.plant_constant("y_stop_max") == 0.030
    with pytest.raises(RuntimeConfigError, match=r"\[plant\] no_such_constant: missing required key"):
        p.plant_constant("no_such_constant")
    # the estimator needs every constant it uses: no silent fallback to copied defaults
    from runtime.estimator import PLANT_CONSTANTS, VelocityEstimator

    text = CLUTCH_TOML.read_text().replace("F_C = 200.0\n", "")
    cut = tmp_path / "cut.toml"
    cut.write_text(text)
    with pytest.raises(RuntimeConfigError, match=r"cut.toml: \[plant\] F_C: missing required key"):
        VelocityEstimator(RuntimeConfig().estimator, load_problem_config(cut))
    assert "F_C" in PLANT_CONSTANTS


def test_runtime_errors_are_qempc_errors():
    assert issubclass(QempcRuntimeError, qempc.errors.QempcError)
    assert issubclass(RuntimeConfigError, qempc.errors.ConfigError) and issubclass(RuntimeConfigError, QempcRuntimeError)
    with pytest.raises(qempc.errors.ConfigError):
        runtime_config_from_mapping({"loop": {"bogus": 1}})


# ------------------------------------------------------------------------ cycle record
def _row(i, **kw):
    base = dict.fromkeys(COLUMNS, 0.0)
    base.update(cycle=i, t=0.01 * i, trigger=1, mode=Mode.RUN, v=math.nan, u=2, leaf=3)
    base.update(kw)
    return [base[c] for c in COLUMNS]


def test_cycle_log_rotates_by_size_and_reads_back_in_order(tmp_path):
    path = tmp_path / "cycles.csv"
    log = CycleLog(path, max_bytes=4096, backups=50, flush_every=7)
    for i in range(500):
        log.write(_row(i, y=1e-3 * i))
    log.close()
    files = rotated_files(path)
    assert len(files) > 5 and files[-1] == path
    assert all(f.read_text().startswith("cycle,t,wall,") for f in files)   # every file has the header
    rows = load_cycle_record(path)
    assert list(rows["cycle"]) == list(range(500))
    assert rows["y"][123] == pytest.approx(0.123) and math.isnan(rows["v"][0])


def test_cycle_log_keeps_at_most_backups_files(tmp_path):
    path = tmp_path / "c.csv"
    with CycleLog(path, max_bytes=4096, backups=2) as log:
        for i in range(1000):
            log.write(_row(i))
    assert len(rotated_files(path)) == 3
    rows = load_cycle_record(path)
    assert rows["cycle"][-1] == 999 and np.all(np.diff(rows["cycle"]) == 1)


# ------------------------------------------------------------------------ statistics
def test_percentiles_running_stats_and_json_without_nan(tmp_path):
    assert percentiles([]) == {"p50": None, "p99": None, "max": None}
    s = RunningStats(capacity=1000)
    for v in range(10_000):
        s.add(float(v))
    s.add(math.nan)
    out = s.summary()
    assert s.count == 10_000 and out["max"] == 9999.0
    assert 4000 < out["p50"] < 6000                   # reservoir sample of the whole run
    path = write_json(tmp_path / "m.json", {"a": math.nan, "b": {"c": math.inf}, "d": 1})
    assert path.read_text().count("null") == 2
    assert jsonable({"x": (np.float64(1.5), np.int64(2), np.bool_(True)), 3: tmp_path}) == \
        {"x": [1.5, 2, True], "3": str(tmp_path)}
    assert math.isnan(jsonable(math.nan, keep_nan=True))
