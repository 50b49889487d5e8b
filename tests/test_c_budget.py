"""Issue 23's budget of the C controller core with the ECU runtime config (configs/runtime-ecu.toml:
the cheap predictor, docs/runtime.md "The cheap predictor").

Every recorded cycle of lockstep runs of the Python runtime recorded with that config
(``qempc_mains.ISSUE_PROFILES`` and clutch-typical with each of ``qempc_mains.ISSUE_FAULTS``),
replayed through ``qempc_step`` on the host and under QEMU (``-icount shift=7``): the worst cycle
at most 50k instructions on Cortex-M7 and 160k on Cortex-M4F, and every cycle's (u, mode, fault
bits, leaf) equal to the Python record. The bare-metal images with that config: stack along the
deepest chain from ``qempc_step`` at most 1 KB, static RAM at most 4 KB, M4F flash (compact
layout) at most 128 KB. All slow (``make test-slow``); skipped only without qemu-system-arm /
arm-none-eabi-gcc.
"""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

from support import ROOT

sys.path.insert(0, str(ROOT / "ecu"))
import qempc_mains  # noqa: E402

ECU_CONFIG = qempc_mains.ECU_RUNTIME_CONFIG
RUNTIME_TOML = ROOT / "configs" / "runtime.toml"
_MISSING = [t for t in ("qemu-system-arm", "arm-none-eabi-gcc") if shutil.which(t) is None]
needs_arm = pytest.mark.skipif(shutil.which("arm-none-eabi-gcc") is None,
                               reason="arm-none-eabi-gcc is not installed (scripts/install-c-toolchain.sh)")
needs_qemu = pytest.mark.skipif(bool(_MISSING), reason=f"{' and '.join(_MISSING)} not installed "
                                "(scripts/install-c-toolchain.sh)")
pytestmark = pytest.mark.slow
RUN_NAMES = [s.name for s in qempc_mains.run_specs(qempc_mains.ISSUE_PROFILES, qempc_mains.ISSUE_FAULTS)]


@pytest.fixture(scope="module")
def budget(tmp_path_factory):
    """The QEMU measurement over every issue run, recorded with configs/runtime-ecu.toml."""
    out = tmp_path_factory.mktemp("budget")
    return qempc_mains.qemu_measure(out, cpus=("m7", "m4"), profiles=qempc_mains.ISSUE_PROFILES,
                                    runtime_config=ECU_CONFIG, faults=qempc_mains.ISSUE_FAULTS)


def test_ecu_config_is_the_clutch_default_but_the_predictor():
    """configs/runtime-ecu.toml reads as configs/runtime.toml but for [predictor] scheme, substeps
    and refine (the cheap predictor); the clutch default stays rk4."""
    from runtime.config import load_runtime_config

    ecu, base = load_runtime_config(ECU_CONFIG), load_runtime_config(RUNTIME_TOML)
    assert base.predictor.scheme in (None, "rk4")
    assert ecu.predictor.scheme == "ros4"
    for section in vars(base):
        if section not in ("predictor", "source"):
            assert getattr(ecu, section) == getattr(base, section), section
    for key in vars(base.predictor):
        if key not in ("scheme", "substeps", "refine"):
            assert getattr(ecu.predictor, key) == getattr(base.predictor, key), key


@needs_qemu
@pytest.mark.parametrize("cpu", ["m7", "m4"])
def test_worst_cycle_within_the_budget(budget, cpu):
    """Worst instructions per cycle over every recorded cycle: M7 <= 50k, M4F <= 160k."""
    rep = budget["cpus"][cpu]
    assert rep["complete"] and abs(rep["cal500_instructions"] - 500) < 2, rep
    assert set(rep["per_profile"]) == set(RUN_NAMES)
    assert rep["cycles"] == budget["recorded_cycles"] >= 11 * 300
    print(cpu, f"worst {rep['worst']:.0f} mean {rep['mean']:.0f} over {rep['cycles']} cycles")
    assert rep["worst"] <= qempc_mains.LIMITS[f"instructions_{cpu}"], rep["per_profile"]


@needs_qemu
def test_every_replayed_decision_equals_python(budget):
    """(u, mode, fault bits, leaf) of every cycle on the host, M7 and M4F as the Python record's."""
    assert (budget["scheme"], budget["runtime_config"]) == ("ros4", str(ECU_CONFIG))
    for where in ("host", "m7", "m4"):
        dec = budget["host_decisions"] if where == "host" else budget["cpus"][where]["decisions"]
        assert set(dec) == set(RUN_NAMES)
        for run, d in dec.items():
            assert d["differences"] == 0 and d["replayed"] == d["cycles"] > 0, (where, run, d)


@needs_qemu
def test_recorded_runs_are_the_python_runtime_with_the_ecu_config(budget, tmp_path):
    """The recorded steps run, replayed bit for bit (frames, every cycle's record incl. the
    predicted state, counters) through the core generated from configs/runtime-ecu.toml: 0
    differences; through the rk4 default's core the predicted state differs."""
    import qempc_replay

    run = Path(budget["run_dirs"]["steps"])
    lib = qempc_replay.build_library(tmp_path / "ecu", ROOT / "trees" / "clutch.npz", None, ECU_CONFIG, "compact")
    res = qempc_replay.replay(run, lib, None, ECU_CONFIG)
    assert res["differences"] == 0, res["first_differences"]
    lib_rk4 = qempc_replay.build_library(tmp_path / "rk4", ROOT / "trees" / "clutch.npz", None, RUNTIME_TOML,
                                         "compact")
    assert qempc_replay.replay(run, lib_rk4, None, RUNTIME_TOML)["differences"] > 0


@needs_arm
@pytest.mark.parametrize("cpu", ["m4", "m7"])
def test_images_within_stack_ram_and_flash(tmp_path, cpu):
    """The bare-metal image (core + example main, compact tree) with the ECU config: stack of the
    deepest chain from qempc_step <= 1 KB, no dynamic frames, static RAM <= 4 KB, flash <= 128 KB."""
    img = qempc_mains.baremetal(tmp_path, "compact", runtime_config=ECU_CONFIG, cpus=(cpu,))["images"][cpu]
    chain = img["stack_chains"]["qempc_step"]
    print(cpu, img["flash_text_rodata"], img["static_ram_data_bss"], chain)
    assert img["stack_dynamic_frames"] == []
    assert chain["bytes"] <= qempc_mains.LIMITS["stack"], chain
    assert img["static_ram_data_bss"] <= qempc_mains.LIMITS["static_ram"]
    assert img["flash_text_rodata"] <= qempc_mains.LIMITS["flash_m4_compact"]
