"""Bench runs: closed loop with the plant emulator (lockstep, virtual bus), faults, the CLI, metrics.

Most tests use the tiny hand-made tree of ``support.tiny_tree`` (a coarse
relay-like partition) so they do not depend on the shipped artifact; the
clutch-typical acceptance test uses ``trees/clutch.npz``.
"""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from hil.metrics import compute_metrics
from hil.recorder import load_run
from hil.run import RunOptions, run_hil
from runtime.contract import Mode
from runtime.watchdog import COUNTER_REASONS
from support import CLUTCH_TOML, HOLD, ROOT, SHIPPED_TREE, three_processes, write_tiny_tree

TS = 0.01
REQUIRED_KEYS = {"cycles", "duration_s", "min_position_m", "max_position_m", "constraint_violations",
                 "tracking_rms_m", "tracking_iae_m_s", "valve_switches", "deadline_misses",
                 "failsafe_cycles", "compute_time_us", "reaction_latency_ms",
                 "velocity_estimate_rms_m_s"}



def hil(tree, profile, out_dir, **kw):
    return run_hil(RunOptions(tree=tree, profile=profile, out_dir=out_dir, **kw))


def _rows_at(cycles, t0, t1):
    t = cycles["t"]
    return np.flatnonzero((t >= t0 - 1e-9) & (t < t1 - 1e-9))


def test_lockstep_hil_writes_every_output_and_metrics_recompute(tiny, tmp_path):
    res = hil(tiny, "steps", out_dir=tmp_path, problem=CLUTCH_TOML, duration=1.5, seed=3)
    m = res.metrics
    assert REQUIRED_KEYS <= set(m)
    for key in ("compute_time_us", "reaction_latency_ms"):
        assert set(m[key]) == {"p50", "p99", "max"}
    for name in ("cycles.csv", "truth.csv", "bus.blf", "metrics.json", "summary.json", "figure2.png",
                 "velocity.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    assert m["cycles"] == 151 and m["duration_s"] == pytest.approx(1.5)
    assert m["failsafe_cycles"] == 0 and m["watchdog_cycles"] == 0 and m["deadline_misses"] == 0
    assert m["constraint_violations"] == 0
    # the metrics are a function of the recorded files only
    again = compute_metrics(*load_run(tmp_path))
    on_disk = json.loads((tmp_path / "metrics.json").read_text())
    for key in REQUIRED_KEYS:
        assert again[key] == on_disk[key], key
    # the velocity estimate is compared with PlantTruth.Velocity of the same sample
    assert m["velocity_estimate_samples"] >= 140
    assert m["velocity_estimate_rms_m_s"] < 0.02
    # the bus log holds the traffic of all three nodes
    import can

    ids = {msg.arbitration_id for msg in can.LogReader(str(tmp_path / "bus.blf"))}
    assert {0x100, 0x110, 0x111, 0x120, 0x300, 0x700} <= ids


def test_failsafe_within_one_cycle_when_the_plant_stops_position_frames_and_recovery(tiny, tmp_path):
    res = hil(tiny, "clutch-typical", out_dir=tmp_path, problem=CLUTCH_TOML, duration=1.6,
                  faults=[{"kind": "drop", "message": "ClutchPosition", "start": 1.0, "stop": 1.2}])
    c, truth = load_run(tmp_path)
    before = _rows_at(c, 0.5, 1.0)
    assert np.all(c["mode"][before] != Mode.FAILSAFE)
    # the first position frame missing is the one of t = 1.00 s: the watchdog cycle at
    # 1.005 s (deadline = 1.00 + grace) already sends the failsafe valve
    gap = _rows_at(c, 1.0, 1.2)
    assert len(gap) == 20
    assert c["t"][gap[0]] == pytest.approx(1.005)
    assert np.all(c["trigger"][gap] == 0)
    assert np.all(c["mode"][gap] == Mode.FAILSAFE) and np.all(c["u"][gap] == HOLD)
    assert np.all(c["faults"][gap].astype(int) & 1)          # POSITION_TIMEOUT
    # the plant applied it: its commanded valve is HOLD from 1.005 s until control resumes
    hold = (truth["t"] > 1.0055) & (truth["t"] < 1.2)
    assert np.all(truth["u_cmd"][hold] == HOLD)
    # frames return at 1.20 s: 2 settling cycles (estimator), control again from 1.22 s
    after = _rows_at(c, 1.2, 1.6)
    assert list(c["mode"][after[:2]]) == [Mode.FAILSAFE, Mode.FAILSAFE]
    assert np.all(c["mode"][after[2:]] != Mode.FAILSAFE)
    assert res.summary["loop"]["timeouts"]["ClutchPosition"] == 1
    assert res.metrics["failsafe_cycles"] == 22


@pytest.mark.parametrize("kind,reason", [("corrupt_crc", "bad_crc"), ("repeat_counter", COUNTER_REASONS),
                                         ("wrong_length", "bad_length")])
def test_corrupted_plant_frames_are_rejected_counted_and_fail_safe(tiny, tmp_path, kind, reason):
    res = hil(tiny, "clutch-typical", out_dir=tmp_path, problem=CLUTCH_TOML, duration=1.0,
                  faults=[{"kind": kind, "message": "ClutchPosition", "start": 0.6, "stop": 0.65}],
                  plot=False)
    reasons = reason if isinstance(reason, frozenset) else {reason}
    assert sum(n for r, n in res.summary["loop"]["rejections"].items() if r in reasons) == 5
    c, _ = load_run(tmp_path)
    bad = _rows_at(c, 0.6, 0.65)
    assert np.all(c["mode"][bad] == Mode.FAILSAFE) and np.all(c["u"][bad] == HOLD)
    assert np.all(c["mode"][_rows_at(c, 0.67, 1.0)] != Mode.FAILSAFE)


def test_lockstep_runs_are_deterministic(tiny, tmp_path):
    a = hil(tiny, "steps", out_dir=tmp_path / "a", problem=CLUTCH_TOML, duration=0.8, plot=False)
    b = hil(tiny, "steps", out_dir=tmp_path / "b", problem=CLUTCH_TOML, duration=0.8, plot=False)
    (ca, _), (cb, _) = load_run(tmp_path / "a"), load_run(tmp_path / "b")
    for col in ("y", "v", "u", "leaf", "mode"):
        assert np.array_equal(ca[col], cb[col], equal_nan=True), col
    assert a.metrics["tracking_rms_m"] == b.metrics["tracking_rms_m"]


# ---------------------------------------------------------------------------- the CLI
def _cli(*args, timeout=120, tool="hil", **kw):
    return subprocess.run([sys.executable, "-m", tool, *map(str, args)], capture_output=True,
                          text=True, cwd=ROOT, timeout=timeout, **kw)


def test_cli_hil_prints_where_the_plot_and_metrics_are(tiny, tmp_path):
    out = tmp_path / "demo"
    p = _cli("run", "--tree", tiny, "--profile", "clutch-typical", "--clock", "lockstep", "--out", out,
             "--duration", "0.5")
    assert p.returncode == 0, p.stderr
    assert f"plot:          {out / 'figure2.png'}" in p.stdout
    assert f"metrics:       {out / 'metrics.json'}" in p.stdout
    p = _cli("metrics", out)
    assert p.returncode == 0 and json.loads(p.stdout)["cycles"] == 51


@pytest.mark.parametrize("args,needle", [
    (["--tree", "missing.npz"], "missing.npz: no such file"),
    (["--profile", "nope"], "unknown profile 'nope'"),
    (["--config", "missing.toml"], "missing.toml: problem config file not found"),
    (["--runtime-config", "BADRUNTIME"], "unknown key(s): bogus"),
    (["--fault", "drop:NoSuchMessage"], "unknown message"),
    (["-i", "socketcan", "-c", "qempc-no-such-if0"], "cannot open the CAN bus"),
])
def test_cli_errors_exit_2_with_one_line_and_no_traceback(tiny, tmp_path, args, needle):
    bad_rt = tmp_path / "rt.toml"
    bad_rt.write_text("[loop]\nbogus = 1\n")
    args = [str(bad_rt) if a == "BADRUNTIME" else a for a in args]
    base = ["run", "--tree", tiny, "--out", tmp_path / "o", "--duration", "0.05"]
    if "--tree" in args:
        base = base[:1] + base[3:]
    p = _cli(*base, *args)
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert needle in p.stderr
    assert "Traceback" not in p.stderr
    assert p.stderr.strip().count("\n") == 0 or "WARNING" in p.stderr


def test_cli_refuses_a_tree_of_another_problem(tmp_path):
    other = tmp_path / "other.toml"
    other.write_text(CLUTCH_TOML.read_text().replace("horizon = 10", "horizon = 8"))
    tree = write_tiny_tree(tmp_path / "other.npz", config=other)
    for cmd in (["check", "--tree", tree], ["run", "--tree", tree, "-i", "virtual", "--duration", "0.1"]):
        p = _cli(*cmd, tool="runtime")
        assert p.returncode == 2, p.stderr
        assert "does not match" in p.stderr and "[problem] horizon: tree 8 != config 10" in p.stderr
        assert "Traceback" not in p.stderr


@pytest.mark.slow  # real time / signals: make test-slow (make test stays under 2 min)
def test_cli_run_ends_cleanly_on_sigterm_with_logs_flushed(tiny, tmp_path):
    cyc, blog = tmp_path / "cycles.csv", tmp_path / "bus.asc"
    proc = subprocess.Popen([sys.executable, "-m", "runtime", "run", "--tree", str(tiny), "-i", "virtual",
                             "-c", "qempc-sigterm", "--cycle-log", str(cyc), "--bus-log", str(blog)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:     # wait until the loop runs (some rows flushed)
            if cyc.exists() and cyc.stat().st_size > 2000:
                break
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    summary = json.loads(out)
    n = summary["counters"]["cycles"]
    from runtime.cyclelog import load_cycle_record

    rows = load_cycle_record(cyc)
    assert len(rows["cycle"]) == n > 0                 # no record lost at the signal
    assert summary["mode"] == Mode.STOPPED
    text = blog.read_text()
    assert text.rstrip().endswith("End TriggerBlock")  # the bus log was closed properly
    assert text.count(" 100 ") >= n + 1 and text.count(" 300 ") >= 2 * n + 2   # valve + status, final ones too


# ------------------------------------------------------------------ the shipped tree
def test_clutch_typical_closed_loop_with_the_shipped_tree(tmp_path):
    """Acceptance run of the issue: the explicit controller with trees/clutch.npz, lockstep,
    virtual bus, full 5th-order plant with sensor noise (seed 0), default runtime settings.

    Held to, and why (measured with the trees built so far in brackets):
    - constraint: no sample of the full model (1 kHz truth) outside [0, 0.025] m: the
      constraint (29) of the design must hold on the plant the controller was *not*
      designed on (5th-order, LuGre friction, chamber B, valve delay) [peak 20.0-21.6 mm];
    - tracking RMS < 1.5 mm over the whole profile [0.87-1.14 mm; the exact online MPC gets
      0.66 mm]: the profile has a 19 mm ramp in 0.2 s that the actuator follows with a lag;
      the first 0.3 s hold r = 1 mm from the released stop (the first trees left the piston
      at 0 mm there, in an infeasible region; the shipped tree is within 0.07 mm of 1 mm
      from 0.1 s on);
    - at the end of the holds the position is near the reference: within 0.5 mm at 20 mm
      [0.07-0.38 mm] and at the final 2 mm [0.13-0.37 mm], within 1.5 mm at the 12 mm touch
      point [0.28-1.15 mm], where a coarse tree may end in a leaf above tolerance that holds a
      little above the reference (the exact MPC reaches 0.12 mm);
    - no failsafe and no watchdog cycle (every sample controlled), velocity estimate RMS
      < 0.02 m/s against PlantTruth.Velocity [0.010-0.013 m/s; the true velocity carries the
      ~70 Hz pre-sliding oscillation of the LuGre friction that 100 Hz samples cannot resolve].
    """
    if not SHIPPED_TREE.exists():
        pytest.skip(f"{SHIPPED_TREE} has not been built yet (qempc-partition build); this acceptance "
                    "test needs the real tree")
    res = hil(SHIPPED_TREE, "clutch-typical", out_dir=tmp_path, problem=CLUTCH_TOML, seed=0)
    m = res.metrics
    assert m["cycles"] == 301 and m["truth_samples"] == 3001
    assert m["constraint_violations"] == 0
    assert 0.0 <= m["min_position_m"] and m["max_position_m"] <= 0.025
    assert m["tracking_rms_m"] < 1.5e-3
    assert m["failsafe_cycles"] == 0 and m["watchdog_cycles"] == 0
    assert m["velocity_estimate_rms_m_s"] < 0.02
    c, _ = load_run(tmp_path)
    for t0, t1, ref, tol in ((1.0, 1.2, 0.020, 0.5e-3), (1.55, 1.7, 0.012, 1.5e-3),
                             (2.85, 3.0, 0.002, 0.5e-3)):
        idx = _rows_at(c, t0, t1)
        assert np.all(np.abs(c["y"][idx] - ref) < tol), (t0, c["y"][idx])
    # the Figure-2 plot and the metrics are there for the README / make demo
    assert (tmp_path / "figure2.png").stat().st_size > 0


def _udp_multicast_args():
    """python-can udp_multicast bus arguments on a random group/port (crosses processes, no VM)."""
    import random

    import can

    rng = random.Random()
    group, port = f"239.{rng.randint(1, 254)}.{rng.randint(1, 254)}.{rng.randint(1, 254)}", rng.randint(20000, 60000)
    try:
        a = can.Bus(interface="udp_multicast", channel=group, port=port)
        b = can.Bus(interface="udp_multicast", channel=group, port=port)
        try:
            a.send(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(8)))
            if b.recv(2.0) is None:
                return None
        finally:
            a.shutdown()
            b.shutdown()
    except Exception:
        return None
    return ["-i", "udp_multicast", "-c", group, "--bus-kwargs", f"port={port}"]


@pytest.mark.slow
def test_controller_plant_and_tcu_as_three_processes(tiny, tmp_path):
    """The separate-process HIL of tests/test_socketcan.py, over python-can's udp_multicast
    interface so it also runs where there is no SocketCAN."""
    args = _udp_multicast_args()
    if args is None:
        pytest.skip("python-can udp_multicast does not work here (no multicast loopback)")

    three_processes(args, tiny, tmp_path)


def test_compare_runs_each_controller_through_the_one_pipeline(tiny, tmp_path):
    from hil.compare import run_compare

    out = tmp_path / "cmp"
    table = run_compare("steps", ["explicit", "relay"], out_dir=out, tree=tiny, problem=CLUTCH_TOML,
                        duration=0.6, gap=False, plant_seeds=[0, 3])
    assert json.loads((out / "comparison.json").read_text()) == table
    assert set(table) == {"explicit", "relay"}
    assert table["explicit"]["controller"] == "explicit" and table["relay"]["controller"] == "relay"
    assert table["explicit"]["cycles"] == table["relay"]["cycles"] == 61
    assert table["explicit"]["seeds"] == table["relay"]["seeds"] == [0, 3]
    assert (out / "comparison.png").stat().st_size > 0
    for name in ("explicit", "relay"):
        for s in (0, 3):
            assert (out / name / f"seed{s}" / "cycles.csv").exists()
        assert [m["seed"] for m in table[name]["per_seed"]] == [0, 3]
    # the relay is never predicted over the delay, the explicit controller is (default [predictor])
    assert table["relay"]["delay_compensation"] is None
    assert table["explicit"]["delay_compensation"] == {"predictor": "clutch", "delay_s": 0.005}
    assert table["explicit"]["runtime_actions"]["domain"] == "box"
    assert table["relay"]["runtime_actions"]["domain"] == "none"
    p = _cli("compare", "--help")
    assert p.returncode == 0 and "--controllers" in p.stdout and "estimator,truth,both" in p.stdout
    assert "--noise-seeds" in p.stdout and "--plant-seeds" in p.stdout
    p = _cli("compare", "--out", tmp_path / "x", "--noise-seeds", "2", "--plant-seeds", "0,1")
    assert p.returncode == 2 and "not allowed with argument" in p.stderr
    p = _cli("compare", "--out", tmp_path / "x", "--plant-seeds", "0,0")
    assert p.returncode == 2 and "plant seeds given twice" in p.stderr
    p = _cli("compare", "--out", tmp_path / "x", "--noise-seeds", "0")
    assert p.returncode == 2 and "must be >= 1" in p.stderr


def test_time_outside_the_position_limits_is_counted_at_the_truths_sample_rate():
    t = np.round(np.arange(0, 101) * 1e-3, 9)
    y = np.full(t.shape, 0.010)
    y[10:17] = 0.0252            # 7 samples above y_max = 25 mm
    y[50:52] = -0.0001           # 2 below y_min = 0
    cycles = {"cycle": np.arange(11.0), "t": np.arange(11) * TS, "trigger": np.ones(11), "y": np.full(11, 0.01),
              "r": np.full(11, 0.01), "u": np.full(11, 2.0), "mode": np.ones(11), "deadline_miss": np.zeros(11),
              "clamped": np.zeros(11), "lost": np.zeros(11), "faults": np.zeros(11), "compute_us": np.ones(11),
              "latency_ms": np.ones(11), "period_ms": np.full(11, 10.0), "v": np.zeros(11)}
    m = compute_metrics(cycles, {"t": t, "y": y}, ts=TS, y_min=0.0, y_max=0.025)
    assert m["constraint_violations"] == 9 and m["max_position_m"] == pytest.approx(0.0252)
    assert m["time_above_y_max_s"] == pytest.approx(7e-3) and m["time_below_y_min_s"] == pytest.approx(2e-3)
    cycles["y"][3] = 0.026
    m = compute_metrics(cycles, None, ts=TS, y_min=0.0, y_max=0.025)     # measured: at Ts
    assert m["time_above_y_max_s"] == pytest.approx(0.01) and m["time_below_y_min_s"] == 0.0


@pytest.mark.slow  # real time / signals: make test-slow (make test stays under 2 min)
def test_velocity_truth_runs_the_loop_on_the_plants_velocity(tiny, tmp_path):
    est = hil(tiny, "steps", tmp_path / "est", problem=CLUTCH_TOML, duration=0.6, plot=False)
    tru = hil(tiny, "steps", tmp_path / "tru", problem=CLUTCH_TOML, duration=0.6, plot=False,
              velocity="truth")
    assert est.metrics["velocity_source"] == "estimator" and tru.metrics["velocity_source"] == "truth"
    c, _ = load_run(tmp_path / "tru")
    run = np.isfinite(c["v_true"]) & (c["trigger"] == 1)
    # the controller's v is PlantTruth.Velocity of the same sample
    assert np.count_nonzero(run) >= 55 and np.array_equal(c["v"][run], c["v_true"][run])
    assert tru.metrics["velocity_estimate_rms_m_s"] == 0.0 < est.metrics["velocity_estimate_rms_m_s"]
    with pytest.raises(Exception, match="velocity 'truth' needs the lockstep clock"):
        hil(tiny, "steps", tmp_path / "rt", problem=CLUTCH_TOML, velocity="truth", clock="realtime")
    p = _cli("run", "--tree", tiny, "--out", tmp_path / "o", "--velocity", "estimate")
    assert p.returncode == 2 and "invalid choice: 'estimate'" in p.stderr
