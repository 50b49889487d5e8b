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

import numpy as np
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


# --------------------------------------------------------------------------- a problem of your own
#: the DC motor's frame ids (examples/dc_motor/dc_motor.dbc): MotorCommand, MotorFeedback,
#: MotorReference, MotorStatus
MOTOR_IDS = {0x200, 0x210, 0x220, 0x300}
MOTOR_RUN = 1       # MotorStatus.Mode RUN
MOTOR_BRAKE = 0     # the level of the contract's failsafe (BRAKE)
STALE_BITS = 1 | 4  # cycles.csv (the runtime's fault bits): a sensor (bit 0) or the reference (bit 2) stale


def _motor_over_vcan0(out: Path, clock: str) -> tuple[dict, dict, dict]:
    """``qempc-hil run --contract`` of the DC motor for 1 s on vcan0 (plant node, contract-driven
    runtime and host each on its own socket); (metrics.json, seed0/summary.json, cycles.csv)."""
    from qempc.logfiles import load_csv_record
    from support import DC_CONTRACT, DC_TOML, DC_TREE

    p = subprocess.run(console_command("qempc-hil", "run", "--contract", DC_CONTRACT, "--config", DC_TOML,
                                       "--tree", DC_TREE, "--profile", "step:0=0.5,0.3=1.5", "--duration", 1.0,
                                       "--s0", "theta=0.5,omega=0", "--clock", clock, "--out", out, "--no-plot",
                                       "-i", "socketcan", "-c", CHANNEL),
                       cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    summary = json.loads((out / "seed0" / "summary.json").read_text())
    cycles = load_csv_record(out / "seed0" / "cycles.csv", "cycle record")
    assert metrics["metrics"]["mean"]["violations"] == 0
    assert set(summary["loop"]["rejections"]) <= {"unknown_id"}
    import can

    ids = {msg.arbitration_id for msg in can.LogReader(str(out / "seed0" / "bus.blf"))}
    assert MOTOR_IDS <= ids
    return metrics, summary, cycles


@requires_vcan
def test_cli_hil_contract_lockstep_over_vcan0(tmp_path):
    """The DC motor over the kernel's CAN stack, lockstep: every sample's frame arrived, every
    cycle after the 2 settling cycles of the start ran in RUN mode, no failsafe cycle."""
    metrics, summary, cycles = _motor_over_vcan0(tmp_path / "hil", "lockstep")
    n = summary["loop"]["counters"]
    assert n["triggered_cycles"] == n["cycles"] == 101 and n["watchdog_cycles"] == 0
    assert n["failsafe_cycles"] == 0 and metrics["failsafe_cycles"] == {"0": 0}
    assert set(cycles["mode"][2:]) == {MOTOR_RUN}
    assert summary["node"]["commands_valid"] >= 100        # the runtime's MotorCommands reached the plant


@requires_vcan
def test_cli_hil_contract_realtime_over_vcan0(tmp_path):
    """The same in real time. The VM's emulated timing lets the plant emulator run only part of
    the profile (19 to 60 of 100 samples seen) and delays frames past their timeouts, so nothing
    here counts cycles: frames flow both ways, and every cycle is either controlled (RUN) or sends
    BRAKE, a cycle without a state only for a stale message (no CRC, sequence or other fault)."""
    _, summary, cycles = _motor_over_vcan0(tmp_path / "hil", "realtime")
    assert summary["loop"]["counters"]["triggered_cycles"] >= 1 and summary["node"]["commands_valid"] >= 1
    assert summary["loop"]["counters"]["sequence_failsafe_cycles"] == 0
    not_run = cycles["mode"] != MOTOR_RUN
    assert np.all(cycles["u"][not_run] == MOTOR_BRAKE)
    no_state = cycles["leaf"] < 0
    assert np.all(cycles["faults"][no_state].astype(int) & STALE_BITS)
