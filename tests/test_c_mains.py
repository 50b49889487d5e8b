"""The mains of the C controller core (issue 23): ecu/main_socketcan.c, ecu/main_baremetal.c and
ecu/qempc_mains.py (builds, bare-metal sizes and stack, instructions per cycle under QEMU), and the
SocketCAN main in closed loop against the Python plant and reference player.

Default suite: the mains compile with -Werror (gcc; the stack analysis on a synthetic call graph).
``-m slow``: the Cortex-M4F / M7 images (flash, static RAM, stack against the issue's limits) and
the QEMU replay of a recorded lockstep run (decisions equal to Python's, instructions per cycle).
``-m socketcan`` (through ../shared/vcan-vm/run-in-vcan-vm.sh): the C main and qempc-runtime, each
on the deterministic bench of separate processes on vcan0 (qempc-plant serve --clock lockstep
--wait-for ClutchReference, qempc-hil play --follow: tests/support.py lockstep_bench), nominal and
with every fault the plant node (and the player) offers over the bus; cycles aligned by plant sample.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from support import ROOT, answers_by_sample, console_command, lockstep_bench

sys.path.insert(0, str(ROOT / "ecu"))
import qempc_mains  # noqa: E402

TREE = ROOT / "trees" / "clutch.npz"
CHANNEL = os.environ.get("QEMPC_VCAN", "vcan0")
needs_arm = pytest.mark.skipif(shutil.which("arm-none-eabi-gcc") is None, reason="no arm-none-eabi-gcc")
needs_qemu = pytest.mark.skipif(shutil.which("qemu-system-arm") is None or shutil.which("arm-none-eabi-gcc") is None,
                                reason="no qemu-system-arm / arm-none-eabi-gcc")


@pytest.fixture(scope="module")
def core_src(tmp_path_factory):
    """The generated core (compact tree) in a module tmp dir."""
    return qempc_mains.generate(tmp_path_factory.mktemp("core"), TREE, layout="compact")


# ------------------------------------------------------------------ default suite
def test_mains_compile_without_warnings(core_src, tmp_path):
    """main_socketcan.c and main_baremetal.c (with the example main) under gcc's gate, -Werror."""
    for main in (qempc_mains.SOCKETCAN_MAIN, qempc_mains.BAREMETAL_MAIN):
        res = subprocess.run(["gcc", *qempc_mains.GCC_GATE, "-O1", "-DQEMPC_EXAMPLE_MAIN", *core_src.includes(),
                              "-c", str(main), "-o", str(tmp_path / (main.stem + ".o"))],
                             capture_output=True, text=True)
        assert res.returncode == 0 and not res.stderr.strip(), res.stderr


def test_deepest_chain_sums_frames_and_refuses_recursion():
    stack = {"main": 32, "a": 100, "b": 10, "c": 200, "lib": 24}
    edges = {"main": {"a", "b"}, "a": {"lib"}, "b": {"c"}}
    assert qempc_mains.deepest_chain(stack, edges, "main") == (242, ["main", "b", "c"])
    with pytest.raises(ValueError, match="recursion"):
        qempc_mains.deepest_chain(stack, {"main": {"a"}, "a": {"main"}}, "main")


def test_runtime_config_with_scheme_sets_the_predictor_key(tmp_path):
    from runtime.config import load_runtime_config

    for base in ((ROOT / "configs" / "runtime.toml").read_text(), "[loop]\nsync_wait = 0.0\n"):
        path = tmp_path / "runtime.toml"
        path.write_text(qempc_mains._with_scheme(base, "ros4"))
        assert load_runtime_config(path).predictor.scheme == "ros4"


# ------------------------------------------------------------------ slow: images, QEMU
@pytest.mark.slow
@needs_arm
def test_baremetal_images_within_flash_and_ram(tmp_path):
    """M4F and M7 images of the core + example main, compact tree: flash <= 128 KB, static RAM
    <= 4 KB (the issue's limits); the stack measured along the deepest call chain."""
    rep = qempc_mains.baremetal(tmp_path, "compact")
    for cpu, img in rep["images"].items():
        assert img["flash_text_rodata"] <= 128 * 1024, (cpu, img["flash_text_rodata"])
        assert img["static_ram_data_bss"] <= 4096, (cpu, img["static_ram_data_bss"])
        assert img["stack_dynamic_frames"] == []
        assert "qempc_core_decide" in " ".join(img["stack_chains"]["qempc_step"]["chain"])
    assert rep["images"]["m7"]["stack_chains"]["qempc_step"]["bytes"] <= 1024


@pytest.mark.slow
@needs_arm
@pytest.mark.xfail(strict=True, reason="M4F -Os: qempc_step's deepest chain (through qempc_pred.c's ros4 frame "
                   "of 288 B and newlib's soft-double sqrt) is 1,008 B, within 1 KB; with the example main's "
                   "32 B frame the firmware needs 1,040 B")
def test_baremetal_m4f_stack_below_1k(tmp_path):
    rep = qempc_mains.baremetal(tmp_path, "compact", cpus=("m4",))
    assert rep["images"]["m4"]["stack_deepest_bytes"] < 1024


@pytest.mark.slow
@needs_qemu
def test_qemu_replay_m7_equals_python_and_fits_the_budget(tmp_path):
    """A recorded lockstep clutch-typical run through qempc_step on the host and on Cortex-M7 under
    QEMU: every cycle's (u, mode, fault bits, leaf) and the frames it sent as Python's; the worst cycle
    <= 50k instructions."""
    rep = qempc_mains.qemu_measure(tmp_path, "rk4", cpus=("m7",), profiles=("clutch-typical",))
    assert rep["host_decisions"]["clutch-typical"]["differences"] == 0, rep["host_decisions"]
    m7 = rep["cpus"]["m7"]
    assert m7["complete"] and abs(m7["cal500_instructions"] - 500) < 2
    assert m7["decisions"]["clutch-typical"] == {"cycles": 301, "replayed": 301, "frames": 903, "differences": 0,
                                                 "first": None}
    assert m7["cycles"] == 301 and m7["worst"] <= 50_000


def test_qemu_comparison_sees_a_changed_frame_and_a_changed_decision():
    """compare_decisions: the firmware's (u, mode, faults, leaf) and the checksum of the frames it sent
    against the Python record; one byte of one frame, or one frame more, is a difference."""
    sent = [(0x100, bytes([3, 0, 0, 0, 0, 0, 0x1C, 0x5A])), (0x300, bytes(8))]
    assert qempc_mains.frames_checksum([]) == 0
    assert qempc_mains.frames_checksum(sent[:1]) != qempc_mains.frames_checksum([(0x100, bytes([3] + [0] * 7))])
    run = qempc_mains.ReplayRun("r", [(0.0, [], 0.0, 0)], {"cycle": [0], "u": [3], "mode": [1], "faults": [0], "leaf": [7]},
                                [sent])
    crc = qempc_mains.frames_checksum(sent)

    def diffs(*cycle):
        return qempc_mains.compare_decisions([run], {"cycles": [(0, 100, *cycle)]})["r"]["differences"]

    assert diffs(3, 1, 0, 7, 2, crc) == 0
    assert diffs(3, 1, 0, 7, 2, crc ^ 1) == 1 and diffs(3, 1, 0, 7, 3, crc) == 1
    assert diffs(2, 1, 0, 7, 2, crc) == 1 and diffs(2, 1, 0, 7, 1, crc) == 2


# ------------------------------------------------------------------ socketcan: closed loop in the VM
def _vcan_up() -> bool:
    return Path(f"/sys/class/net/{CHANNEL}").exists()


#: the bench's scenarios: nominal, and every fault the plant node (and the player) offers over the
#: bus, each in its own window of one run (plant time [s]; the reference drop is the player's): the
#: emulated VM takes about a minute to start plant and player, so one run holds them all
FAULTS = {
    "nominal": {},
    "faults": {"plant": [{"kind": "corrupt_crc", "message": "ClutchPressure", "start": 0.5, "stop": 0.6},
                         {"kind": "drop", "message": "ClutchPosition", "start": 0.8, "stop": 0.9},
                         {"kind": "repeat_counter", "message": "ClutchPosition", "start": 1.1, "stop": 1.3},
                         {"kind": "bias", "message": "ClutchPosition", "signal": "Position", "value": 0.004,
                          "start": 1.6, "stop": 1.7},
                         {"kind": "wrong_length", "message": "ClutchPosition", "start": 2.0, "stop": 2.05},
                         {"kind": "stuck", "message": "ClutchPosition", "start": 2.2, "stop": 2.3},
                         {"kind": "delay", "message": "ClutchPressure", "value": 0.02, "start": 2.4, "stop": 2.6}],
               "player": [{"kind": "drop", "message": "ClutchReference", "start": 1.4, "stop": 1.5}]},
}
PROFILE_SAMPLES = 300          # clutch-typical: 3 s of plant time
#: the controllers' config on the bench: their deadline watchdog (last trigger + Ts + grace x Ts, then
#: every Ts, on the wall clock) must not fire between two lockstep samples of the emulated VM (a
#: sample takes 0.1-0.5 s of wall time there, a sample without an answer the plant's answer timeout
#: more; the start of plant and player takes up to 2 min): with a grace of 1000 s ([loop] slow_bench)
#: only the frames decide (E2E counters, CRC, lengths, values), never the VM's speed; no
#: reaction-deadline verdicts (emulated timing). The model plausibility check is off: a model fault
#: is latched for model_latch = 0.5 s of loop (wall) time, which is 10 to 20 samples of the slow VM
#: and not the same number for the two processes (measured: one of three runs differed where the C
#: main, the faster one, left the latch a sample earlier); the replays (x86, QEMU) compare it with
#: the recorded times.
RUNTIME_TOML = ("[loop]\nslow_bench = true\ntrigger_grace = 100000.0\nsync_wait = 0.005\nreaction_deadline = 100.0\n"
                "[plausibility]\nmodel_check = false\n")


def _by_sample(run: dict, cycles: Path) -> dict:
    """The controller's cycles from its answer to sample 0 on, each with the plant sample its
    ValveCommand answered (the plant's bus log: :func:`support.answers_by_sample`)."""
    from runtime.cyclelog import load_cycle_record

    rows = load_cycle_record(cycles)
    samples = answers_by_sample(run["plant_bus_log"])
    i0 = int(np.argmax(rows["trigger"] == 1))
    n = min(len(samples), len(rows["cycle"]) - i0)
    sel = slice(i0, i0 + n)
    k = np.asarray(samples[:n])
    trig, mode, faults, u = (rows[c][sel].astype(int) for c in ("trigger", "mode", "faults", "u"))
    y, r = rows["y"][sel], rows["r"][sel]
    profile = (k < PROFILE_SAMPLES) & (trig == 1) & np.isfinite(y) & np.isfinite(r)
    truth = np.genfromtxt(run["truth"], delimiter=",", names=True)
    return {"cycles": n, "watchdog_cycles": int(np.sum(trig == 0)), "pre_start_cycles": i0,
            "extra_answers": int(len(samples) - len(set(samples))),
            "sequence": [(int(a), int(b), int(c), int(d)) for a, b, c, d in zip(k, mode, faults, u)],
            "rms": float(np.sqrt(np.mean((r - y)[profile] ** 2))), "profile_cycles": int(profile.sum()),
            "violations": int(np.sum((truth["y"] < 0.0) | (truth["y"] > 0.025))),
            "answer_timeouts": run["plant"]["clock"]["answer_timeouts"],
            "wait_timeouts": run["plant"]["clock"]["wait_timeouts"], "player": run["player"],
            "rejections": run["controller"].get("rejections", {})}


def bench_pair(tmp_path: Path, scenarios=FAULTS) -> dict:
    """Every scenario with the C main and with qempc-runtime run, on the same bench and config."""
    rc = tmp_path / "runtime.toml"
    rc.write_text(RUNTIME_TOML)
    src = qempc_mains.generate(tmp_path / "gen", TREE, runtime_config=rc, layout="compact")
    exe = qempc_mains.build_socketcan(src, tmp_path)
    bus = ["-i", "socketcan", "-c", CHANNEL]
    results = {}
    for name, spec in scenarios.items():
        for who in ("c", "python"):
            out = tmp_path / name / who
            cycles = out / "cycles.csv"
            if who == "c":
                cmd, ready = [exe, CHANNEL, "--cycle-log", cycles], "qempc_socketcan:"
            else:
                cmd = console_command("qempc-runtime", "run", "--tree", TREE, "--runtime-config", rc, *bus,
                                      "--cycle-log", cycles)
                ready = "controlling on"
            run = lockstep_bench(cmd, ready, bus, out, duration=PROFILE_SAMPLES * 0.01,
                                 plant_faults=spec.get("plant", ()), player_faults=spec.get("player", ()))
            results[(name, who)] = _by_sample(run, cycles)
    return results


@pytest.mark.socketcan
@pytest.mark.skipif(not _vcan_up(), reason=f"no SocketCAN interface {CHANNEL}")
def test_c_main_closed_loop_over_vcan0_as_the_python_runtime(tmp_path):
    """Issue 23: the C SocketCAN main and qempc-runtime run, one after the other in the same VM, each
    against the lockstep plant and the following player (deterministic across processes): 0
    constraint violations and the C tracking RMS within 10 % of Python's on clutch-typical, and in
    every scenario the same (mode, fault bits, valve) at every plant sample."""
    results = bench_pair(tmp_path)
    report = {f"{n}/{w}": {k: v for k, v in res.items() if k != "sequence"} for (n, w), res in results.items()}
    out_dir = os.environ.get("QEMPC_MAINS_REPORT")
    if out_dir:
        Path(out_dir, "closed_loop.json").write_text(json.dumps(report, indent=1))
    c, py = results[("nominal", "c")], results[("nominal", "python")]
    assert c["violations"] == 0 and py["violations"] == 0, report
    # every sample of the profile answered by a triggered cycle, and nothing else between them
    assert c["profile_cycles"] == py["profile_cycles"] == PROFILE_SAMPLES, report
    assert c["rms"] <= 1.1 * py["rms"], report
    for (name, who), res in results.items():
        assert res["watchdog_cycles"] == 0 and res["extra_answers"] == 0, (name, who, report[f"{name}/{who}"])
        assert res["player"]["unanswered"] == res["answer_timeouts"], (name, who, report[f"{name}/{who}"])
    assert set(c["rejections"]) <= {"unknown_id"}, c["rejections"]
    faulted = results[("faults", "c")]["sequence"]
    assert sum(1 for _, mode, bits, _ in faulted if bits) >= 20, report    # the faults did reach the loop
    differ = {}
    for name in FAULTS:
        a, b = results[(name, "c")]["sequence"], results[(name, "python")]["sequence"]
        if a != b:
            first = next((i for i, (x, y) in enumerate(zip(a, b)) if x != y), min(len(a), len(b)))
            differ[name] = {"first": first, "c": a[first:first + 3], "python": b[first:first + 3]}
    assert not differ, differ
