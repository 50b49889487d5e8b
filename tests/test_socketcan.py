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

from test_runtime_support import ROOT, SHIPPED_TREE, write_tiny_tree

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
    module = {"qempc-runtime": "runtime", "qempc-plant": "plant_emulator"}[tool]
    return [sys.executable, "-m", module, *map(str, args)]


def _wait_for(path: Path, min_size: int, timeout: float) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if path.exists() and path.stat().st_size >= min_size:
            return
        time.sleep(0.2)
    raise AssertionError(f"{path} did not appear within {timeout} s")


@requires_vcan
def test_runtime_plant_and_tcu_in_separate_processes_over_vcan0(tree, tmp_path):
    bus = ["-i", "socketcan", "-c", CHANNEL]
    cycles, rt_log = tmp_path / "cycles.csv", tmp_path / "runtime.asc"
    runtime = subprocess.Popen(_cmd("qempc-runtime", "run", "--tree", tree, "--cycle-log", cycles,
                                    "--bus-log", rt_log, *bus),
                               cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    procs = [runtime]
    try:
        _wait_for(cycles, 200, 120)            # the runtime is up (its watchdog cycles are logged)
        plant = subprocess.Popen(_cmd("qempc-plant", "serve", "--duration", 4, "--out", tmp_path / "plant",
                                      "--no-plot", "--bus-log", "plant.asc", *bus),
                                 cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        tcu = subprocess.Popen(_cmd("qempc-runtime", "play", "--profile", "clutch-typical",
                                    "--duration", 30, *bus),
                               cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs += [plant, tcu]
        p_out, p_err = plant.communicate(timeout=300)
        assert plant.returncode == 0, p_err
        for p in (tcu, runtime):
            p.send_signal(signal.SIGTERM)
        t_out, t_err = tcu.communicate(timeout=120)
        r_out, r_err = runtime.communicate(timeout=120)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert tcu.returncode == 0, t_err
    assert runtime.returncode == 0, r_err
    summary = json.loads(r_out)
    assert summary["rejections"] == {} or set(summary["rejections"]) <= {"unknown_id"}
    assert summary["counters"]["triggered_cycles"] > 20          # position frames came over vcan0
    from runtime.cyclelog import load_cycle_record

    rows = load_cycle_record(cycles)
    assert len(rows["cycle"]) == summary["counters"]["cycles"]
    assert np.count_nonzero(rows["mode"] == 1) > 10              # controlled (Mode RUN) cycles
    assert np.nanmax(rows["r"]) > 0.010                          # the TCU's reference arrived
    plant_summary = json.loads((tmp_path / "plant" / "summary.json").read_text())
    assert plant_summary["node"]["commands_valid"] > 20          # our ValveCommands reached the plant
    assert plant_summary["node"]["rejections"].get("bad_crc", 0) == 0
    truth = np.genfromtxt(tmp_path / "plant" / "truth.csv", delimiter=",", names=True)
    assert np.all((truth["y"] >= 0.0) & (truth["y"] <= 0.030))
    text = rt_log.read_text()
    assert text.rstrip().endswith("End TriggerBlock")


@requires_vcan
def test_cli_hil_over_vcan0(tree, tmp_path):
    out = tmp_path / "hil"
    p = subprocess.run(_cmd("qempc-runtime", "hil", "--tree", tree, "--profile", "clutch-typical",
                            "--clock", "realtime", "--duration", 2, "--out", out, "--no-plot",
                            "-i", "socketcan", "-c", CHANNEL),
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["cycles"] > 20 and m["truth_samples"] > 100
    assert (out / "bus.blf").stat().st_size > 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["loop"]["counters"]["triggered_cycles"] > 20
    assert set(summary["loop"]["rejections"]) <= {"unknown_id"}
