"""The bench of a problem of your own (hil.contract_run.run_contract_hil, ``qempc-hil run
--contract``) on the DC motor (examples/dc_motor): its plant model in the CAN plant node, the
contract-driven runtime with the shipped tree and the host's reference player on python-can's
virtual bus, lockstep."""
from __future__ import annotations

import json
import subprocess
import sys

import can
import numpy as np
import pytest

from hil.contract_run import ContractRunOptions, run_contract_hil
from partition_tools.problems import load_problem
from partition_tools.simulate import Reference, make_controller, simulate
from qempc.logfiles import load_csv_record

from support import DC_CONTRACT, DC_TOML, DC_TREE, ROOT, dc_contract_variant

PROFILE = "step:0=0.5,0.5=2.0,1.2=1.0"
S0 = (0.5, 0.0)                  # theta [rad], omega [rad/s]: at rest on the first reference
DURATION = 1.5
RUN, FAILSAFE = 1, 2             # Mode (runtime.contract.Mode, MotorStatus.Mode)
MESSAGE_TIMEOUT = 1              # the runtime's sensor-timeout fault bit (bit 0)
#: the motor's frame ids: MotorCommand, MotorFeedback, MotorReference, MotorStatus
MOTOR_IDS = {0x200, 0x210, 0x220, 0x300}


def options(out, **kw) -> ContractRunOptions:
    return ContractRunOptions(contract=DC_CONTRACT, config=DC_TOML, tree=DC_TREE, profile=kw.pop("profile", PROFILE),
                              duration=kw.pop("duration", DURATION), out_dir=out, s0=S0, plot=False, **kw)


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("hil-contract")
    return out, run_contract_hil(options(out))


@pytest.fixture(scope="module")
def offline():
    """The offline simulator on the same plant model, s0, profile and duration, noise-free."""
    motor = load_problem(DC_TOML)
    return simulate(motor, make_controller(motor, "explicit", tree=DC_TREE), Reference.parse(PROFILE), DURATION,
                    s0=S0, model="plant")


def test_the_bench_costs_what_the_offline_simulation_costs(clean_run, offline):
    """Noise-free, the plant model both times: the cost over CAN is the simulator's (measured:
    2954.7680 vs 2954.7672, a relative difference of 2.8e-7: the same trajectory to 1e-15 rad; the
    difference is the stage cost of the bench's one extra sample at t = 1.5 s, see below)."""
    _, report = clean_run
    hil = report["metrics"]["mean"]
    assert hil["cost"] == pytest.approx(offline.metrics.cost, rel=0.01)
    assert hil["violations"] == 0 == offline.metrics.violations
    assert report["failsafe_cycles"] == {0: 0} and report["deadline_misses"] == {0: 0}
    assert report["rejections"] == {0: {}}


def test_the_bench_and_the_simulator_count_the_same_samples(clean_run, offline):
    _, report = clean_run
    hil = report["metrics"]["mean"]
    assert hil["samples"] == offline.metrics.samples
    assert hil["cost_per_sample"] == pytest.approx(offline.metrics.cost_per_sample, rel=1e-6)


def test_every_cycle_is_triggered_and_controls_after_the_start(clean_run):
    out, _ = clean_run
    summary = json.loads((out / "seed0" / "summary.json").read_text())
    n = summary["loop"]["counters"]
    assert n["cycles"] == n["triggered_cycles"] == round(DURATION / 0.01) + 1 and n["watchdog_cycles"] == 0
    cycles = load_csv_record(out / "seed0" / "cycles.csv", "cycle record")
    assert cycles["cycle"].size == n["cycles"]
    assert set(cycles["mode"][2:]) == {RUN}          # after the 2 settling cycles of the start
    assert not np.any(cycles["faults"][2:].astype(int) & MESSAGE_TIMEOUT)


def test_every_file_is_written(clean_run):
    out, report = clean_run
    for name in ("cycles.csv", "truth.csv", "bus.blf", "summary.json"):
        assert (out / "seed0" / name).stat().st_size > 0, name
    assert json.loads((out / "metrics.json").read_text())["metrics"]["mean"]["cost"] == report["metrics"]["mean"]["cost"]
    truth = load_csv_record(out / "seed0" / "truth.csv", "truth")
    assert truth["t"].size == round(DURATION / 0.01) + 1 and set(truth["u_applied"]) <= {-1, 0, 1}
    assert {m.arbitration_id for m in can.LogReader(str(out / "seed0" / "bus.blf"))} == MOTOR_IDS


def test_dropped_feedback_frames_fail_safe_in_their_window_and_control_resumes(tmp_path):
    """MotorFeedback dropped for 0.5 <= t < 0.6 (its 10 frames; timeout = 0 frames): every cycle
    in the window is a deadline cycle with BRAKE, MESSAGE_TIMEOUT; the 2 settling cycles after the
    first new frame (0.60, 0.61) are failsafe too, control from 0.62 s on: 12 failsafe cycles."""
    report = run_contract_hil(options(tmp_path, profile="step:0=0.5,0.3=1.5", duration=1.0,
                                      faults=({"kind": "drop", "message": "MotorFeedback", "start": 0.5,
                                               "stop": 0.6},)))
    assert report["failsafe_cycles"] == {0: 12}
    assert report["metrics"]["mean"]["violations"] == 0
    c = load_csv_record(tmp_path / "seed0" / "cycles.csv", "cycle record")
    window = (c["t"] > 0.5) & (c["t"] < 0.6)
    assert np.count_nonzero(window) == 10
    assert np.all(c["trigger"][window] == 0) and np.all(c["mode"][window] == FAILSAFE)
    assert np.all(c["u"][window] == 0) and np.all(c["faults"][window].astype(int) & MESSAGE_TIMEOUT)
    before, after = c["t"] < 0.5 - 1e-9, c["t"] > 0.62 - 1e-9
    assert set(c["mode"][before][2:]) == {RUN} and set(c["mode"][after]) == {RUN}
    summary = json.loads((tmp_path / "seed0" / "summary.json").read_text())
    assert summary["loop"]["timeouts"] == {"MotorFeedback": 1}


def test_a_stuck_or_late_angle_reaches_the_controller_in_valid_frames(tmp_path):
    """A stuck angle sensor (0.6 <= t < 0.7) and a 20 ms late one (0.9 <= t < 1.2): the frames
    stay valid (fresh counter and CRC: no rejection, no failsafe), the controller decides on the
    frozen or old angle, and the plant counts each changed frame; 0 constraint violations."""
    faults = ({"kind": "stuck", "message": "MotorFeedback", "start": 0.6, "stop": 0.7},
              {"kind": "delay", "message": "MotorFeedback", "start": 0.9, "stop": 1.2, "value": 0.02})
    report = run_contract_hil(options(tmp_path, faults=faults))
    assert report["failsafe_cycles"] == {0: 0} and report["rejections"] == {0: {}}
    assert report["metrics"]["mean"]["violations"] == 0
    summary = json.loads((tmp_path / "seed0" / "summary.json").read_text())
    assert summary["node"]["faults_applied"] == {"stuck:MotorFeedback": 10, "delay:MotorFeedback": 30}
    c = load_csv_record(tmp_path / "seed0" / "cycles.csv", "cycle record")
    truth = load_csv_record(tmp_path / "seed0" / "truth.csv", "truth")
    theta = dict(zip(np.round(truth["t"], 6), truth["theta"]))
    y = dict(zip(np.round(c["t"], 6), c["y"]))
    stuck = [y[round(t, 6)] for t in np.arange(0.6, 0.695, 0.01)]
    assert set(stuck) == {y[0.59]} and abs(theta[0.69] - y[0.59]) > 0.01     # the motor moved on
    for t in (0.95, 1.05, 1.15):                                          # the angle of 20 ms before
        assert y[t] == pytest.approx(theta[round(t - 0.02, 6)], abs=1e-4)
    assert y[1.25] == pytest.approx(theta[1.25], abs=1e-4)


def test_with_secoc_keys_every_frame_is_authenticated_and_the_run_is_the_same(clean_run, tmp_path):
    """A key file of the motor's DBC (here its keys): every node sends its secured CAN FD frames
    (16 or 20 bytes, dc_motor.dbc's SecOC attributes), every one is accepted, and the controller
    decides as without keys: the same cost, switches and bus traffic."""
    from dbc.contract import load_contract
    from dbc.secoc import KeyRing, secoc_profiles

    contract = load_contract(DC_CONTRACT)
    report = run_contract_hil(options(tmp_path, key_file=KeyRing.generate(contract.db)))
    _, plain = clean_run
    assert report["rejections"] == {0: {}} and report["failsafe_cycles"] == {0: 0}
    assert report["metrics"]["mean"]["cost"] == plain["metrics"]["mean"]["cost"]
    assert report["metrics"]["mean"]["switches"] == plain["metrics"]["mean"]["switches"]
    lengths = {p.frame_id: p.secured_length for p in secoc_profiles(contract.db).values()}
    frames = list(can.LogReader(str(tmp_path / "seed0" / "bus.blf")))
    assert {m.arbitration_id for m in frames} == MOTOR_IDS == set(lengths)
    assert all(m.is_fd and len(m.data) == lengths[m.arbitration_id] for m in frames)


def test_a_run_stopped_before_its_end_says_so(tmp_path):
    import threading

    stop = threading.Event()
    timer = threading.Timer(1.0, stop.set)      # a 10 s profile in real time, stopped after about 1 s
    timer.start()
    try:
        report = run_contract_hil(options(tmp_path, clock="realtime", duration=10.0), stop)
    finally:
        timer.cancel()
    assert report["metrics"]["mean"]["samples"] < 1000
    assert report.get("interrupted") is True


@pytest.fixture(scope="module")
def cli_errors(tmp_path_factory):
    """``python -m hil run --contract`` without --duration, and with a contract of problem "tank":
    both processes at once (each is mostly interpreter start and imports)."""
    tmp = tmp_path_factory.mktemp("cli")
    tank = dc_contract_variant(tmp, 'problem = "dc_motor"', 'problem = "tank"', "tank.contract.toml")
    common = ("--config", DC_TOML, "--tree", DC_TREE, "--profile", PROFILE)
    argv = {"no duration": ("--contract", DC_CONTRACT, *common, "--out", tmp / "out1"),
            "tank": ("--contract", tank, *common, "--duration", 0.5, "--out", tmp / "out2")}
    procs = {k: subprocess.Popen([sys.executable, "-m", "hil", "run", *map(str, a)], cwd=ROOT, text=True,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE) for k, a in argv.items()}
    done = {k: (p.communicate(timeout=120), p.returncode) for k, p in procs.items()}
    return tmp, tank, {k: (rc, out, err.strip().splitlines()) for k, ((out, err), rc) in done.items()}


def test_the_cli_without_a_duration_is_a_one_line_usage_error(cli_errors):
    tmp, _, runs = cli_errors
    rc, out, err = runs["no duration"]
    assert rc == 2 and out == ""
    assert err == ["qempc-hil: error: --contract needs --config (the problem file), --tree and --duration"]
    assert not (tmp / "out1").exists()


def test_the_cli_refuses_a_contract_of_another_problem_in_one_line(cli_errors):
    tmp, tank, runs = cli_errors
    rc, out, err = runs["tank"]
    assert rc == 2 and out == "" and len(err) == 1
    assert err[0] == (f"qempc-hil: error: {tank}: [contract] problem: the contract is for problem 'tank', "
                      "the tree's problem is 'dc_motor'")
    assert not (tmp / "out2").exists()
