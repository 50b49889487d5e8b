"""HIL over real SocketCAN (vcan0): functional checks only (marker ``socketcan``).

Run on a kernel with CAN (vcan0 up), or through the throw-away VM:

    ../shared/vcan-vm/run-in-vcan-vm.sh .venv/bin/python -m pytest -m socketcan tests/

Inside the VM timing is emulated (Python is ~10x slower), so nothing here
asserts timing: only that frames flow both ways through the kernel's CAN
stack, the controller runs cycles in RUN mode, nothing is rejected, and every
process ends cleanly with its files written.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from support import ROOT, SHIPPED_TREE, write_tiny_tree

pytestmark = pytest.mark.socketcan
CHANNEL = os.environ.get("QEMPC_VCAN", "vcan0")
BIN = Path(sys.executable).parent


def _vcan_up() -> bool:
    if not Path(f"/sys/class/net/{CHANNEL}").exists():
        return False
    try:
        import can

        bus = can.Bus(interface="socketcan", channel=CHANNEL)
        bus.shutdown()
        return True
    except Exception:
        return False


requires_vcan = pytest.mark.skipif(not _vcan_up(), reason=f"no SocketCAN interface {CHANNEL} "
                                   "(run through ../shared/vcan-vm/run-in-vcan-vm.sh)")


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    if SHIPPED_TREE.exists():
        return SHIPPED_TREE
    return write_tiny_tree(tmp_path_factory.mktemp("tree") / "tiny.npz")


def _cmd(tool: str, *args) -> list[str]:
    exe = BIN / tool
    if exe.exists():
        return [str(exe), *map(str, args)]
    module = {"qempc-runtime": "runtime", "qempc-hil": "hil", "qempc-plant": "plant_emulator"}[tool]
    return [sys.executable, "-m", module, *map(str, args)]


def _wait_for(path: Path, min_size: int, timeout: float) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if path.exists() and path.stat().st_size >= min_size:
            return
        time.sleep(0.2)
    raise AssertionError(f"{path} did not appear within {timeout} s")


@requires_vcan
def test_cli_hil_lockstep_over_vcan0(tree, tmp_path):
    """Runtime, plant and TCU each on their own SocketCAN socket on vcan0, lockstep."""
    out = tmp_path / "hil"
    p = subprocess.run(_cmd("qempc-hil", "run", "--tree", tree, "--profile", "clutch-typical",
                            "--clock", "lockstep", "--duration", 1.0, "--out", out, "--no-plot",
                            "-i", "socketcan", "-c", CHANNEL),
                       cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["cycles"] == 101 and m["truth_samples"] == 1001
    assert m["watchdog_cycles"] == 0 and m["failsafe_cycles"] == 0   # every frame arrived via the kernel
    assert m["constraint_violations"] == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["loop"]["counters"]["triggered_cycles"] == 101
    assert set(summary["loop"]["rejections"]) <= {"unknown_id"}
    assert summary["node"]["commands_valid"] >= 100
    import can

    ids = {msg.arbitration_id for msg in can.LogReader(str(out / "bus.blf"))}
    assert {0x100, 0x110, 0x111, 0x120, 0x300, 0x700} <= ids


@requires_vcan
def test_runtime_plant_and_tcu_in_separate_processes_over_vcan0(tree, tmp_path):
    """qempc-runtime run, qempc-plant serve (lockstep: it waits for each answer, so the
    emulated VM's slowness does not matter) and qempc-hil play as three processes."""
    three_processes(["-i", "socketcan", "-c", CHANNEL], tree, tmp_path)


def three_processes(bus: list[str], tree: Path, tmp_path: Path) -> None:
    """The controller, the plant and the TCU as separate processes on one bus (any
    python-can interface that crosses processes); functional checks of what each wrote."""
    cycles, rt_log = tmp_path / "cycles.csv", tmp_path / "runtime.asc"
    # the TCU plays on wall time while the lockstep plant's time runs slower in the VM:
    # let the runtime coast over missing frames instead of going failsafe at every 10 ms deadline
    rt_cfg = tmp_path / "runtime.toml"
    rt_cfg.write_text("[watchdog]\nClutchPosition = 1000\nClutchPressure = 1000\nClutchReference = 1000\n")
    runtime = subprocess.Popen(_cmd("qempc-runtime", "run", "--tree", tree, "--runtime-config", rt_cfg,
                                    "--cycle-log", cycles, "--bus-log", rt_log, *bus),
                               cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    procs = [runtime]
    try:
        _wait_for(cycles, 200, 300)            # the runtime is up (its watchdog cycles are logged)
        tcu = subprocess.Popen(_cmd("qempc-hil", "play", "--profile", "clutch-typical",
                                    "--duration", 3600, *bus),
                               cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(tcu)
        plant = subprocess.Popen(_cmd("qempc-plant", "serve", "--clock", "lockstep", "--answer-timeout", 5,
                                      "--duration", 1.0, "--out", tmp_path / "plant", "--no-plot",
                                      "--bus-log", "plant.asc", *bus),
                                 cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(plant)
        p_out, p_err = plant.communicate(timeout=900)
        assert plant.returncode == 0, p_err
        for p in (tcu, runtime):
            p.send_signal(signal.SIGTERM)
        t_out, t_err = tcu.communicate(timeout=300)
        r_out, r_err = runtime.communicate(timeout=300)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert tcu.returncode == 0, t_err
    assert runtime.returncode == 0, r_err
    summary = json.loads(r_out)
    assert set(summary["rejections"]) <= {"unknown_id"}
    # every position frame came through (the VM's lockstep plant may take a coasting cycle's
    # command as its answer, so two frames can queue: the older one is superseded, not lost)
    c = summary["counters"]
    assert c["triggered_cycles"] + c["superseded_position_frames"] >= 95, c
    from runtime.cyclelog import load_cycle_record

    rows = load_cycle_record(cycles)
    assert len(rows["cycle"]) == summary["counters"]["cycles"]    # nothing lost at SIGTERM
    assert np.count_nonzero((rows["mode"] == 1) & (rows["trigger"] == 1)) >= 50   # controlled cycles
    assert np.nanmax(rows["r"]) >= 0.001                          # the TCU's reference arrived
    plant_summary = json.loads((tmp_path / "plant" / "summary.json").read_text())
    assert plant_summary["node"]["commands_valid"] >= 100         # our ValveCommands reached the plant
    assert plant_summary["node"]["rejections"].get("bad_crc", 0) == 0
    assert plant_summary["clock"]["samples"] == 100
    truth = np.genfromtxt(tmp_path / "plant" / "truth.csv", delimiter=",", names=True)
    assert np.all((truth["y"] >= 0.0) & (truth["y"] <= 0.030))
    assert rt_log.read_text().rstrip().endswith("End TriggerBlock")
