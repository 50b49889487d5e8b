"""``qempc-plant`` (python -m plant_emulator) as a user runs it: subprocesses of this interpreter."""
from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import can
import numpy as np
import pytest

from dbc.codec import FrameEncoder
from plant_emulator import cli
from plant_emulator.node import PlantNode
from plant_emulator.nodeconfig import NodeConfig
from plant_emulator.recorder import load_recording
from plant_emulator.status import StatusLine
from qempc.logfiles import BUS_LOG_SUFFIXES, read_bus_log, rotated_files

from support import ROOT


def plant(*args, timeout=120, **kwargs):
    return subprocess.run([sys.executable, "-m", "plant_emulator", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout, **kwargs)


def virtual():
    return ["--interface", "virtual", "--channel", f"cli-{uuid.uuid4().hex}"]


def test_open_loop_writes_recording_bus_log_plot_and_summary(tmp_path):
    out = tmp_path / "stroke"
    r = plant("run", "--scenario", "open-loop", "--sequence", "stroke", "--duration", "0.5",
              "--out", out, *virtual())
    assert r.returncode == 0, r.stderr
    for name in ("truth.csv", "bus.blf", "plot.png", "summary.json"):
        assert (out / name).is_file() and str(out / name) in r.stdout
    rec = load_recording(out / "truth.csv")
    assert len(rec["t"]) == 501 and rec["t"][-1] == pytest.approx(0.5)      # 1 ms rows
    assert rec["y"].max() == pytest.approx(0.030)                            # hits the end stop
    assert set(np.unique(rec["u_applied"])) == {0, 2, 3}
    logged = list(can.LogReader(str(out / "bus.blf")))
    assert sum(not m.is_rx for m in logged) == 3 * 51 and sum(m.is_rx for m in logged) == 50
    assert (out / "plot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["node"]["commands_valid"] == 50 and summary["node"]["rejections"] == {}
    assert summary["clock"]["clock"] == "lockstep" and summary["clock"]["samples"] == 50


def test_without_matplotlib_the_run_writes_its_data_and_warns(tmp_path, monkeypatch, capsys, caplog):
    """A vehicle install has no matplotlib: the plot is skipped with a warning, the run succeeds."""
    monkeypatch.setitem(sys.modules, "matplotlib", None)     # import matplotlib -> ImportError
    out = tmp_path / "novis"
    rc = cli.main(["run", "--sequence", "stroke", "--duration", "0.2", "--out", str(out), "--interface",
                   "virtual", "--channel", f"plant-nomatplotlib-{uuid.uuid4().hex}"])
    assert rc == 0
    assert (out / "truth.csv").is_file() and (out / "summary.json").is_file() and (out / "bus.blf").is_file()
    assert not (out / "plot.png").exists()
    assert "plot:" not in capsys.readouterr().out
    assert any("no plot (matplotlib missing" in r.getMessage() for r in caplog.records)


def test_open_loop_from_csv_sequence_with_config_files(tmp_path):
    seq = tmp_path / "seq.csv"
    seq.write_text("time,valve\n0.0,HOLD\n0.05,FILL\n0.1,HOLD\n")
    out = tmp_path / "csv"
    r = plant("run", "--sequence", seq, "--duration", "0.2", "--out", out, "--no-plot",
              "--config", ROOT / "configs" / "clutch.toml", "--node-config", ROOT / "configs" / "plant.toml",
              "--bus-log", "traffic.asc", "--seed", "4", *virtual())
    assert r.returncode == 0, r.stderr
    assert not (out / "plot.png").exists()
    rec = load_recording(out / "truth.csv")
    fill = rec["t"][rec["u_applied"] == 3]
    assert fill[0] == pytest.approx(0.055) and fill[-1] == pytest.approx(0.104)   # 5 ms valve delay
    assert len(list(can.LogReader(str(out / "traffic.asc")))) == 3 * 21 + 20


def test_help_explains_the_options():
    r = plant("run", "--help")
    assert r.returncode == 0
    for option in ("--scenario", "--sequence", "--duration", "--out", "--clock", "--config",
                   "--node-config", "--interface", "--channel", "--bus-log", "fill-hold-vent"):
        assert option in r.stdout
    r = plant("serve", "--help")
    assert r.returncode == 0 and "Ctrl-C" in r.stdout
    script = Path(sys.executable).parent / "qempc-plant"
    if script.exists():
        r = subprocess.run([script, "--help"], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and "serve" in r.stdout


@pytest.mark.parametrize("args, message", [
    (["--sequence", "missing.csv"], "no such file"),
    (["--sequence", "{bad_csv}"], "bad.csv:2: valve must be"),
    (["--config", "{bad_toml}"], "invalid TOML"),
    (["--node-config", "{unknown_key}"], "[node] unknown key(s): noise"),
    (["--bus-log", "bus.xyz"], "'.xyz' not offered"),
    (["--bus-log", "bus.log.gz"], "'.gz' not offered: a compressed file cannot be committed piecewise"),
    (["--duration", "0"], "must be a finite number > 0"),
    (["--interface", "nope"], "invalid choice"),
    (["--hold-time", "0.001"], "hold_time"),
    (["--config", "{runtime_toml}"], "runtime.toml: no [plant] table"),
    (["--node-config", "{clutch_toml}"], "clutch.toml: no [node] table"),
    (["--node-config", "{mixed_toml}"], "mixed.toml: unknown table(s) loop"),
])
def test_bad_inputs_exit_2_with_a_clear_message(tmp_path, args, message):
    (tmp_path / "bad.csv").write_text("0.0,HOLD\n0.1,OPEN\n")
    (tmp_path / "bad.toml").write_text("[plant\n")
    (tmp_path / "unknown.toml").write_text("[node]\nnoise = 1.0\n")
    (tmp_path / "mixed.toml").write_text("[node]\nseed = 1\n[loop]\nperiod = 0.01\n")
    args = [a.format(bad_csv=tmp_path / "bad.csv", bad_toml=tmp_path / "bad.toml",
                     unknown_key=tmp_path / "unknown.toml", mixed_toml=tmp_path / "mixed.toml",
                     runtime_toml=ROOT / "configs" / "runtime.toml",
                     clutch_toml=ROOT / "configs" / "clutch.toml") for a in args]
    r = plant("run", "--out", tmp_path / "out", *virtual(), *args)
    assert r.returncode == 2
    assert message in r.stderr and "Traceback" not in r.stderr


def test_without_bus_configuration_run_uses_virtual_and_serve_refuses(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env["CAN_CONFIG"] = "{}"
    r = plant("serve", "--duration", "0.1", env=env)
    assert r.returncode == 2 and "cannot open the CAN bus" in r.stderr and "Traceback" not in r.stderr
    # the message names every way to choose the bus
    for way in ("no interface given", "-i/--interface", "-c/--channel", "CAN_INTERFACE", "CAN_CHANNEL",
                "python-can config file", "~/.canrc", "CAN_CONFIG", "-i udp_multicast"):
        assert way in r.stderr, way
    assert r.stderr.count("\n") == 1
    r = plant("run", "--duration", "0.05", "--no-plot", "--out", tmp_path / "demo", env=env)
    assert r.returncode == 0 and "virtual interface" in r.stderr
    assert json.loads((tmp_path / "demo" / "summary.json").read_text())["node"]["commands_valid"] == 5


def test_bus_from_python_can_environment(tmp_path):
    env = {**os.environ, "CAN_INTERFACE": "virtual", "CAN_CHANNEL": f"env-{uuid.uuid4().hex}"}
    r = plant("run", "--duration", "0.05", "--no-plot", "--out", tmp_path / "env", env=env)
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "env" / "summary.json").read_text())["node"]["commands_valid"] == 5


def test_serve_lockstep_without_controller(tmp_path):
    r = plant("serve", "--clock", "lockstep", "--answer-timeout", "0", "--duration", "0.1",
              "--out", tmp_path / "srv", "--no-plot", *virtual())
    assert r.returncode == 0, r.stderr
    summary = json.loads((tmp_path / "srv" / "summary.json").read_text())
    assert summary["node"]["rejections"] == {"timeout": 1} and summary["node"]["commands_valid"] == 0
    assert summary["node"]["frames_sent"]["ClutchPosition"] == 11


@pytest.mark.slow  # real time / signals: make test-slow (make test stays under 2 min)
def test_serve_realtime_stops_on_sigterm_and_flushes_everything(tmp_path):
    out = tmp_path / "srv"
    proc = subprocess.Popen([sys.executable, "-m", "plant_emulator", "serve", "--out", str(out),
                             "--no-plot", *virtual()], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stderr.readline()          # printed once the bus is open
        assert "serving the plant" in line
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:     # wait until some samples were recorded
            if (out / "truth.csv").exists() and (out / "truth.csv").read_text().count("\n") > 100:
                break
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    assert "SIGTERM" in stderr and "Traceback" not in stderr
    rec = load_recording(out / "truth.csv")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["clock"]["stopped"] is True
    samples = summary["clock"]["samples"]
    assert len(rec["t"]) == 10 * samples + 1 and rec["t"][-1] == pytest.approx(samples * 0.01)
    logged = list(can.LogReader(str(out / "bus.blf")))
    assert len(logged) == 3 * (samples + 1) == sum(summary["node"]["frames_sent"].values())


@pytest.mark.parametrize("code, text, steps", [
    (errno.EAFNOSUPPORT, "Address family not supported by protocol",
     ["SocketCAN is not available", cli.VCAN_SETUP, "-i virtual", "-i udp_multicast"]),
    (errno.ENODEV, "No such device", ["no CAN network device 'vcan0'", cli.VCAN_SETUP]),
    (errno.ENETDOWN, "Network is down", ["sudo ip link set up vcan0"]),
])
def test_socketcan_errors_name_the_next_step(monkeypatch, capsys, code, text, steps):
    def no_socketcan(*args, **kwargs):
        raise OSError(code, text)

    monkeypatch.setattr(can, "Bus", no_socketcan)
    rc = cli.main(["serve", "--duration", "0.1", "--interface", "socketcan", "--channel", "vcan0"])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err and err.count("\n") == 1
    assert f"cannot open the CAN bus {{'interface': 'socketcan', 'channel': 'vcan0'}}: OSError: [Errno {code}]" in err
    for step in steps:
        assert step in err, step
    assert "sudo modprobe vcan; sudo ip link add dev vcan0 type vcan; sudo ip link set up vcan0" in cli.VCAN_SETUP


def test_status_line_reports_valve_position_pressure_rates_and_rejections():
    channel = f"status-{uuid.uuid4().hex}"
    lines, now = [], [0.0]
    with can.Bus(interface="virtual", channel=channel) as plant_bus, \
            can.Bus(interface="virtual", channel=channel) as ctrl_bus:
        node = PlantNode(plant_bus, None, NodeConfig(position_noise=0.0, pressure_noise=0.0))
        status = StatusLine(lines.append, interval=1.0, clock=lambda: now[0])
        status.attach(node)
        assert "waiting for ValveCommand on Virtual bus channel" in status.line(1.0)
        enc = FrameEncoder()
        node.start()
        for k in range(150):
            msg = enc.encode("ValveCommand", {"ValveState": "FILL"})
            if k == 50:                      # one corrupted frame beside the valid one
                ctrl_bus.send(can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False,
                                          data=bytes([msg.data[0] ^ 0xFF]) + bytes(msg.data[1:])))
            ctrl_bus.send(msg)
            node.poll_commands(timeout=1.0)
            node.step_sample()
            now[0] = (k + 1) / 100
            status(node.t)
            if k == 99:
                x = node.x
    assert len(lines) == 1 and status.lines == 1
    line = lines[0]
    assert line.startswith("t=1.00 s  valve FILL  ")
    assert f"y={1e3 * x[0]:.2f} mm  p_A={1e-5 * x[2]:.2f} bar" in line and x[2] > 3e5
    assert "sent/s ClutchPosition 101, ClutchPressure 101, PlantTruth 101" in line
    assert "received/s ValveCommand 101" in line
    assert "rejected bad_crc 1 | command timeouts 0" in line and "waiting" not in line


@pytest.mark.slow
def test_serve_prints_a_status_line_a_second_unless_quiet(tmp_path):
    args = ("serve", "--duration", "1.5", "--no-plot", *virtual())
    r = plant(*args)
    assert r.returncode == 0, r.stderr
    status = [line for line in r.stderr.splitlines() if "sent/s" in line]
    assert 1 <= len(status) <= 2
    assert "valve CLOSED  y=0.00 mm  p_A=1.01 bar  (waiting for ValveCommand on Virtual bus" in status[0]
    assert "sent/s ClutchPosition" in status[0] and "rejected none | command timeouts 1" in status[0]
    quiet = plant(*args, "--quiet")
    assert quiet.returncode == 0 and "sent/s" not in quiet.stderr


@pytest.mark.socketcan
def test_open_loop_on_socketcan_vcan0(tmp_path):
    r = plant("run", "--sequence", "pulses", "--duration", "0.3", "--out", tmp_path / "vcan",
              "--no-plot", "--interface", "socketcan", "--channel", "vcan0", timeout=300)
    assert r.returncode == 0, r.stderr
    summary = json.loads((tmp_path / "vcan" / "summary.json").read_text())
    assert summary["node"]["commands_valid"] == 30 and summary["node"]["rejections"] == {}


def _wait_for(paths, timeout=60.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not all(p.exists() for p in paths):
        time.sleep(0.05)
    return all(p.exists() for p in paths)


#: .blf in make test, the other offered formats in make test-slow
SIGKILL_SUFFIXES = [s if s == ".blf" else pytest.param(s, marks=pytest.mark.slow) for s in BUS_LOG_SUFFIXES]


@pytest.mark.parametrize("suffix", SIGKILL_SUFFIXES)
def test_serve_logs_rotate_at_log_max_bytes_and_read_after_sigkill(tmp_path, suffix):
    """[log] max_bytes = 4096: truth.csv and the bus log rotate (every file bounded, none lost with
    backups = 1000) and after SIGKILL every file reads: can.LogReader, load_recording."""
    cfg = tmp_path / "plant.toml"
    cfg.write_text("[node]\nseed = 3\n\n[log]\nmax_bytes = 4096\nbackups = 1000\nflush_every = 10\n")
    out = tmp_path / "srv"
    bus_log = out / f"bus{suffix}"
    proc = subprocess.Popen([sys.executable, "-m", "plant_emulator", "serve", "--out", str(out), "--no-plot",
                             "--quiet", "--node-config", str(cfg), "--bus-log", bus_log.name, *virtual()],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        rotated = [out / "truth.4.csv", out / f"bus.3{suffix}"]
        assert _wait_for(rotated), proc.stderr.read1().decode() if proc.poll() is not None else "no rotation"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    truth_files = rotated_files(out / "truth.csv")
    bus_files = rotated_files(bus_log)
    assert len(truth_files) >= 5 and len(bus_files) >= 4
    one_commit = 10 * 10 * 200              # flush_every samples x rows per sample x bytes per row, at most
    assert all(f.stat().st_size <= 4096 + one_commit for f in truth_files)
    assert all(f.stat().st_size <= 2 * 4096 + 4096 for f in bus_files)
    for f in truth_files:                   # every file self-contained: header, whole lines
        text = f.read_text()
        assert text.startswith("t,y,v,p_A,p_B,z,u_cmd,u_applied,w_v\n") and text.endswith("\n")
    rec = load_recording(out / "truth.csv")
    assert len(rec["t"]) > 100 and np.allclose(np.diff(rec["t"]), 0.001, atol=1e-9)   # none lost
    counts = []
    for f in bus_files:                     # each reads alone; the current one may hold no commit yet
        if f.stat().st_size == 0:           # (cut by the kill right after its rotation: empty)
            assert f == bus_files[-1]
            continue
        with can.LogReader(str(f)) as reader:
            counts.append(len(list(reader)))
    assert all(n > 0 for n in counts[:-1])
    frames = read_bus_log(bus_log)
    stamps = np.array([m.timestamp for m in frames])
    # each file restarts from a start time of the format's resolution: ASC's header keeps it to
    # the millisecond, TRC's in days (about 1 us); across files the order holds to that
    tol = {".asc": 1e-3, ".trc": 1e-6}.get(suffix, 0.0)
    assert len(frames) > 30 and np.all(np.diff(stamps) >= -tol) and stamps[0] > 1e9   # absolute, in order


@pytest.mark.slow  # real time / signals: make test-slow (make test stays under 2 min)
def test_serve_a_second_signal_says_already_stopping_and_never_aborts(tmp_path):
    """qempc.signals.graceful_stop: SIGINT stops after the current sample (said once); a second
    one during the shutdown only says "already stopping": exit 0, files complete, no traceback."""
    out = tmp_path / "srv"
    proc = subprocess.Popen([sys.executable, "-m", "plant_emulator", "serve", "--out", str(out), "--no-plot",
                             "--quiet", *virtual()], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert "serving the plant" in proc.stderr.readline()
        assert _wait_for([out / "truth.csv"])
        time.sleep(1.2)                        # a commit is on disk
        proc.send_signal(signal.SIGINT)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    assert stderr.count("SIGINT: stopping after the current sample") == 1
    assert stderr.count("already stopping") <= 1 and "Traceback" not in stderr and "abort" not in stderr
    summary = json.loads((out / "summary.json").read_text())
    rec = load_recording(out / "truth.csv")
    assert len(rec["t"]) == 10 * summary["clock"]["samples"] + 1
