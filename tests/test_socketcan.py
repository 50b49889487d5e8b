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
import subprocess
from pathlib import Path

import pytest

from support import ROOT, SHIPPED_TREE, console_command, three_processes, write_tiny_tree

pytestmark = pytest.mark.socketcan
CHANNEL = os.environ.get("QEMPC_VCAN", "vcan0")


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


@requires_vcan
def test_cli_hil_lockstep_over_vcan0(tree, tmp_path):
    """Runtime, plant and TCU each on their own SocketCAN socket on vcan0, lockstep."""
    out = tmp_path / "hil"
    p = subprocess.run(console_command("qempc-hil", "run", "--tree", tree, "--profile", "clutch-typical",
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
