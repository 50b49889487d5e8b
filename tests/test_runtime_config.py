"""Runtime and problem configuration, reference profiles, the cycle record and metrics."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from runtime.config import (RuntimeConfig, load_problem_config, load_runtime_config,
                            runtime_config_from_mapping, valve_levels)
from runtime.cyclelog import COLUMNS, CycleLog, load_cycle_record, rotated_files
from runtime.errors import ConfigError, ProfileError
from runtime.metrics import (MODE_FAILSAFE, MODE_RUN, RunningStats, compute_metrics, percentiles,
                             write_metrics)
from runtime.profiles import BUILTIN, ReferenceProfile, load_profile
from runtime.state import Mode, StateBuilder
from test_runtime_support import CLUTCH_TOML, RUNTIME_TOML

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
    ({"estimator": {"model": "magic"}}, "model: expected one of pressure, kinematic"),
    ({"estimator": {"position_noise": 0}}, "position_noise: must be > 0"),
    ({"rt": {"cpus": [0, "x"]}}, "cpus: expected a list of integers"),
    ({"log": {"max_bytes": 10}}, "max_bytes: must be >= 4096"),
])
def test_bad_runtime_settings_name_the_key(doc, needle):
    with pytest.raises(ConfigError) as info:
        runtime_config_from_mapping(doc, "rt.toml")
    assert needle in str(info.value) and "rt.toml" in str(info.value)


def test_controller_sub_tables_are_the_controllers_options():
    cfg = runtime_config_from_mapping({"controller": {"name": "relay", "relay": {"band_abs": 1e-4}}})
    assert cfg.controller.options == {"relay": {"band_abs": 1e-4}}
    assert cfg.replace(controller__name="explicit").controller.name == "explicit"


def test_problem_config_and_its_errors(tmp_path):
    p = load_problem_config(CLUTCH_TOML)
    assert p.Ts == 0.01 and p.e_sat == 0.005 and p.levels == (1, 2, 3)
    assert p.box_lo[2] == 101300.0 and p.y_max == 0.025
    assert len(p.problem_hash()) == 64
    with pytest.raises(ConfigError, match="not found"):
        load_problem_config(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant]\n[problem]\nTs = 0.01\n")
    with pytest.raises(ConfigError, match=r"\[problem\] e_sat"):
        load_problem_config(bad)
    bad.write_text("not toml = = 1")
    with pytest.raises(ConfigError, match="invalid TOML"):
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
    assert [m.name for m in Mode] == ["INIT", "RUN", "FAILSAFE", "OUT_OF_DOMAIN", "INFEASIBLE", "STOPPED"]
    assert (MODE_RUN, MODE_FAILSAFE) == (Mode.RUN, Mode.FAILSAFE)


# ------------------------------------------------------------------------ profiles
def test_builtin_profiles_match_their_description():
    ct = BUILTIN["clutch-typical"]
    assert ct.duration == pytest.approx(3.0)
    assert ct(0.0) == pytest.approx(1 * MM) and ct(0.3) == pytest.approx(1 * MM)
    assert ct(0.5) == pytest.approx(20 * MM) and ct(0.4) == pytest.approx(10.5 * MM)  # 0.2 s ramp
    assert ct(1.0) == pytest.approx(20 * MM) and ct(1.5) == pytest.approx(12 * MM)
    assert ct(2.2) == pytest.approx(7 * MM) and ct(3.0) == pytest.approx(2 * MM)
    st = BUILTIN["steps"]
    values = [st(t) for t in np.arange(0.0, 4.0, 0.5)]
    assert values == pytest.approx([v * MM for v in (2, 8, 15, 22, 10, 4, 18, 1)])
    assert st(0.4999) == pytest.approx(2 * MM) and st(0.5) == pytest.approx(8 * MM)   # a real step
    for p in BUILTIN.values():
        t, r = p.sample(0.01)
        assert np.all((r >= 1e-4) & (r <= 0.024))                 # inside the box X


def test_profiles_from_toml_and_csv_with_step_markers(tmp_path):
    toml = tmp_path / "p.toml"
    toml.write_text('name = "mine"\nduration = 2.0\npoints = [[0.0, 0.002], [1.0, 0.004], '
                    '[1.0, 0.010, "step"], [1.5, 0.010]]\n')
    p = load_profile(toml)
    assert p.name == "mine" and p.duration == 2.0 and p.steps == (1.0,)
    assert p(0.5) == pytest.approx(0.003) and p(0.999) == pytest.approx(0.004, abs=1e-5)
    assert p(1.0) == pytest.approx(0.010) and p(1.9) == pytest.approx(0.010)
    tables = tmp_path / "q.toml"
    tables.write_text("[[point]]\nt = 0.0\nr = 0.002\n[[point]]\nt = 0.5\nr = 0.006\nstep = true\n")
    q = load_profile(tables)
    assert q(0.49) == pytest.approx(0.002) and q(0.5) == pytest.approx(0.006) and q.duration == 0.5
    csv = tmp_path / "c.csv"
    csv.write_text("# a comment\ntime,reference,kind\n0,0.001,\n0.5,0.003,\n0.5,0.012,step\n1.0,0.012,\n")
    c = load_profile(csv)
    assert c(0.25) == pytest.approx(0.002) and c(0.5) == pytest.approx(0.012) and c.duration == 1.0


@pytest.mark.parametrize("text,needle", [
    ("points = [[0.0, 0.002], [0.5, 20.0]]", "outside the ClutchReference range"),
    ("points = [[0.5, 0.002], [0.2, 0.003]]", "goes back"),
    ("points = []", "has no points"),
    ("points = [[0.0, 0.002, \"jump\"]]", "marker must be"),
    ("pints = [[0.0, 0.002]]", "unknown key"),
    ("duration = 0.1\npoints = [[0.0, 0.002], [0.5, 0.003]]", "ends before the last point"),
])
def test_bad_profiles_are_refused(tmp_path, text, needle):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ProfileError, match=needle):
        load_profile(f)


def test_unknown_profile_names_and_missing_files():
    with pytest.raises(ProfileError, match="built-in: clutch-typical, steps"):
        load_profile("typical")
    with pytest.raises(ProfileError, match="not found"):
        load_profile("nothere.csv")
    assert isinstance(load_profile("steps"), ReferenceProfile)


# ------------------------------------------------------------------------ cycle record
def _row(i, **kw):
    base = dict.fromkeys(COLUMNS, 0.0)
    base.update(cycle=i, t=0.01 * i, trigger=1, mode=MODE_RUN, v_true=math.nan, u=2, leaf=3)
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
    assert rows["y"][123] == pytest.approx(0.123) and math.isnan(rows["v_true"][0])


def test_cycle_log_keeps_at_most_backups_files(tmp_path):
    path = tmp_path / "c.csv"
    with CycleLog(path, max_bytes=4096, backups=2) as log:
        for i in range(1000):
            log.write(_row(i))
    assert len(rotated_files(path)) == 3
    rows = load_cycle_record(path)
    assert rows["cycle"][-1] == 999 and np.all(np.diff(rows["cycle"]) == 1)


# ------------------------------------------------------------------------ metrics
def test_metrics_from_recorded_data():
    n = 101
    t = 0.01 * np.arange(n)
    r = np.full(n, 0.010)
    y = r - 0.001 * (t < 0.5)                         # 1 mm error for the first 50 samples
    u = np.where(np.arange(n) % 10 < 5, 3, 2)
    mode = np.full(n, MODE_RUN)
    mode[60:63] = MODE_FAILSAFE
    cycles = {c: np.zeros(n) for c in COLUMNS}
    cycles.update(cycle=np.arange(n), t=t, trigger=np.ones(n), y=y, r=r, u=u, mode=mode,
                  compute_us=np.linspace(10, 30, n), latency_ms=np.full(n, 0.2),
                  period_ms=np.full(n, 10.0), v=np.full(n, 0.011), v_true=np.full(n, 0.010),
                  deadline_miss=np.zeros(n), lost=np.zeros(n))
    truth = {"t": 0.001 * np.arange(1001), "y": np.linspace(0.0, 0.026, 1001)}
    m = compute_metrics(cycles, truth)
    assert m["cycles"] == n and m["duration_s"] == pytest.approx(1.0)
    assert m["tracking_rms_m"] == pytest.approx(0.001 * math.sqrt(50 / n))
    assert m["tracking_iae_m_s"] == pytest.approx(50 * 0.001 * 0.01)
    assert m["valve_switches"] == 20
    assert m["failsafe_cycles"] == 3
    assert m["max_position_m"] == pytest.approx(0.026)
    assert m["constraint_violations"] == int(np.count_nonzero(truth["y"] > 0.025))
    assert m["compute_time_us"]["max"] == pytest.approx(30.0)
    assert m["velocity_estimate_rms_m_s"] == pytest.approx(0.001)
    assert m["period_jitter_ms"]["p99"] == pytest.approx(0.0)


def test_percentiles_running_stats_and_json_without_nan(tmp_path):
    assert percentiles([]) == {"p50": None, "p99": None, "max": None}
    s = RunningStats(capacity=1000)
    for v in range(10_000):
        s.add(float(v))
    s.add(math.nan)
    out = s.summary()
    assert s.count == 10_000 and out["max"] == 9999.0
    assert 4000 < out["p50"] < 6000                   # reservoir sample of the whole run
    path = write_metrics({"a": math.nan, "b": {"c": math.inf}, "d": 1}, tmp_path / "m.json")
    assert path.read_text().count("null") == 2
