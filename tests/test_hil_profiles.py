"""The bench's building blocks: reference profiles, the PlantTruth join, metrics, errors."""
from __future__ import annotations

import math

import numpy as np
import pytest

import qempc.errors
from dbc.codec import DecodedFrame
from hil.errors import HilConfigError, HilError, ProfileError
from hil.metrics import compute_metrics
from hil.profiles import BUILTIN, ReferenceProfile, load_profile
from hil.recorder import COLUMNS as HIL_COLUMNS
from hil.recorder import TRUTH_COLUMNS, BenchCycleLog
from runtime.contract import Mode
from runtime.cyclelog import COLUMNS, CycleRow, load_cycle_record

MM = 1e-3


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


def test_metrics_from_recorded_data():
    n = 101
    t = 0.01 * np.arange(n)
    r = np.full(n, 0.010)
    y = r - 0.001 * (t < 0.5)                         # 1 mm error for the first 50 samples
    u = np.where(np.arange(n) % 10 < 5, 3, 2)
    mode = np.full(n, Mode.RUN)
    mode[60:63] = Mode.FAILSAFE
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


def test_metrics_without_ground_truth_columns_have_no_velocity_error():
    n = 20
    cycles = {c: np.zeros(n) for c in COLUMNS}
    cycles.update(cycle=np.arange(n), t=0.01 * np.arange(n), trigger=np.ones(n), mode=np.full(n, Mode.RUN),
                  y=np.full(n, 0.01), r=np.full(n, 0.01), u=np.full(n, 2))
    m = compute_metrics(cycles)
    assert m["velocity_estimate_samples"] == 0 and m["velocity_estimate_rms_m_s"] is None
    assert m["position_source"] == "measured" and m["tracking_rms_m"] == 0.0


# ------------------------------------------------------------------------ the PlantTruth join
def _frame(name, **signals):
    return DecodedFrame(name=name, signals=signals, timestamp=0.0, counter=0)


def _cycle(i, trigger=1):
    values = dict.fromkeys(COLUMNS, 0.0)
    values.update(cycle=i, t=0.01 * i, trigger=trigger, u=2, leaf=-1, mode=int(Mode.RUN))
    return CycleRow(**values)


def test_truth_recorder_joins_the_truth_frame_of_the_same_sample(tmp_path):
    rec = BenchCycleLog(tmp_path / "cycles.csv")
    assert rec.velocity() is None
    # lockstep order: position, truth, then the cycle
    rec.observe(_frame("ClutchPosition", Position=0.01))
    rec.observe(_frame("PlantTruth", Velocity=0.1, FrictionState=0.0, AppliedValve=3))
    rec.write(_cycle(0))
    assert rec.velocity() == 0.1
    # a real bus: the cycle runs before its truth frame arrives (the row waits for it)
    rec.observe(_frame("ClutchPosition", Position=0.01))
    rec.write(_cycle(1))
    rec.observe(_frame("PlantTruth", Velocity=0.2, FrictionState=0.0, AppliedValve=1))
    # the truth frame never comes: written without it when the next sample starts
    rec.observe(_frame("ClutchPosition", Position=0.01))
    rec.write(_cycle(2))
    rec.observe(_frame("ClutchPosition", Position=0.01))
    # a watchdog cycle has no sample of its own
    rec.write(_cycle(3, trigger=0))
    rec.close()
    c = load_cycle_record(tmp_path / "cycles.csv")
    assert tuple(c) == HIL_COLUMNS == COLUMNS + TRUTH_COLUMNS
    assert list(c["cycle"]) == [0, 1, 2, 3]
    assert c["v_true"][:2].tolist() == [0.1, 0.2] and np.isnan(c["v_true"][2:]).all()
    assert c["u_applied"].tolist() == [3, 1, -1, -1]


def test_bench_errors_are_qempc_errors():
    assert issubclass(HilError, qempc.errors.QempcError)
    assert issubclass(ProfileError, HilConfigError) and issubclass(HilConfigError, qempc.errors.ConfigError)
    with pytest.raises(qempc.errors.ConfigError):
        load_profile("typical")
