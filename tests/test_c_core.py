"""The single-entry C controller core (ecu/qempc_core.c, issue 23) sends what the Python runtime sends.

Lockstep HIL runs of the Python runtime (in process) are replayed through the C core by
ecu/qempc_replay.py: the frames the controller received, at the loop's times, cycle by cycle;
every frame the C core would send is compared byte for byte with the controller's frames in the
run's bus log, and every cycle's record (decision, mode, fault bits, leaf, x~ and the predicted
state) bit for bit with cycles.csv. Fast part: one short run with a position dropout (watchdog
cycles, failsafe, recovery) and the check that the comparison sees a change. Slow part: every
profile and fault scenario of the plant node, the preview problem, the compact layout, the
warning gates and the core's library calls.
"""
from __future__ import annotations

import csv
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "ecu"))
import qempc_build  # noqa: E402
import qempc_gen_core  # noqa: E402
import qempc_replay  # noqa: E402

TREE = ROOT / "trees" / "clutch.npz"
PREVIEW_TREE = ROOT / "trees" / "clutch-preview.npz"
PREVIEW_CONFIG = ROOT / "configs" / "clutch-preview.toml"


def _build(out: Path, tree: Path = TREE, config: Path | None = None, layout: str = "standard",
           opt: str = "-O0") -> tuple[qempc_build.Sources, Path]:
    src = qempc_gen_core.generate(out, tree, config, None, layout)
    return src, qempc_gen_core.build(src, opt=opt)


@pytest.fixture(scope="module")
def core_lib(tmp_path_factory):
    """The core of the shipped tree and configs, built once (-O0: the fast part's budget)."""
    return _build(tmp_path_factory.mktemp("core"))[1]


def record_run(out: Path, profile: str, faults=(), duration=None, preview: bool = False,
               runtime: Path | None = None) -> Path:
    """A lockstep HIL run of the Python runtime, in process; its directory."""
    from hil.cli import _fault
    from hil.run import RunOptions, run_hil

    run_hil(RunOptions(tree=PREVIEW_TREE if preview else TREE, problem=PREVIEW_CONFIG if preview else None,
                       runtime=runtime, profile=profile, out_dir=out, clock="lockstep", duration=duration,
                       faults=tuple(_fault(f) for f in faults), plot=False))
    return out


def constant_tree_runtime(path: Path) -> Path:
    """configs/runtime.toml with the explicit controller's constant-reference tree (trees/clutch.npz)."""
    text = (ROOT / "configs" / "runtime.toml").read_text()
    path.write_text(f'{text}\n[controller.explicit]\nconstant_tree = "{TREE.as_posix()}"\n')
    return path


def test_replay_short_run_with_dropout(core_lib, tmp_path):
    """1 s of clutch-typical with a 0.1 s position dropout: every frame and cycle equal."""
    run = record_run(tmp_path / "run", "clutch-typical", ("drop:ClutchPosition:0.5:0.6",), duration=1.0)
    res = qempc_replay.replay(run, core_lib)
    assert res["differences"] == 0, res["first_differences"]
    assert res["cycles"] == res["cycles_recorded"] == 101
    assert res["frames"] == res["frames_recorded"] == 3 * 101
    assert res["watchdog_cycles"] >= 5 and res["failsafe_cycles"] >= 5
    assert res["modes"] == [0, 1, 2] and res["counters_compared"] == 7
    # the comparison sees a change: one bit of one recorded value
    rows = list(csv.reader(open(run / "cycles.csv", newline="")))
    col = rows[0].index("v_pred")
    rows[1 + 40][col] = repr(float(rows[1 + 40][col]) * (1 + 2 ** -52))   # cycle 40 (after the header)
    with open(run / "cycles.csv", "w", newline="") as f:
        csv.writer(f).writerows(rows)
    res = qempc_replay.replay(run, core_lib)
    assert res["differences"] == 2    # the column and x~[1]
    assert [d[:3] for d in res["first_differences"]] == [["cycle", 40, "v_pred"], ["cycle", 40, "xt[1]"]]


# ------------------------------------------------------------------------------------ slow
RUNS = {
    "typical": ("clutch-typical", ()),
    "steps": ("steps", ()),
    "random1": ("random:1", ()),
    "random2": ("random:2", ()),
    "random3": ("random:3", ()),
    "drop-reference": ("clutch-typical", ("drop:ClutchReference:1.0:1.3",)),
    "bias-position": ("clutch-typical", ("bias:ClutchPosition:Position:0.004:1.5:1.6",)),
    "bias-pressure": ("clutch-typical", ("bias:ClutchPressure:PressureA:200000:1.5:1.6",)),
}
for _m in ("ClutchPosition", "ClutchPressure"):
    RUNS[f"drop-{_m}"] = ("clutch-typical", (f"drop:{_m}:1.0:1.2",))
    RUNS[f"crc-{_m}"] = ("clutch-typical", (f"corrupt_crc:{_m}:0.8:1.0",))
    RUNS[f"repeat-{_m}"] = ("clutch-typical", (f"repeat_counter:{_m}:1.0:1.5",))
    RUNS[f"length-{_m}"] = ("clutch-typical", (f"wrong_length:{_m}:2.0:2.1",))
    RUNS[f"stuck-{_m}"] = ("clutch-typical", (f"stuck:{_m}:1.0:1.3",))
    RUNS[f"delay-{_m}"] = ("clutch-typical", (f"delay:{_m}:0.02:1.0:1.5",))
#: faults in valid frames (old values, fresh counter and CRC): no rejection, no failsafe needed
VALID_FRAME_FAULTS = ("stuck", "delay")


@pytest.mark.slow
@pytest.mark.parametrize("run", sorted(RUNS))
def test_replay(core_lib, tmp_path, run):
    """Every profile and fault scenario: 0 differences in frames, cycles and counters."""
    profile, faults = RUNS[run]
    res = qempc_replay.replay(record_run(tmp_path / run, profile, faults), core_lib)
    assert res["differences"] == 0, res["first_differences"]
    assert res["cycles"] == res["cycles_recorded"] > 250 and res["frames"] == res["frames_recorded"]
    if faults and not faults[0].startswith(VALID_FRAME_FAULTS):
        assert res["failsafe_cycles"] > 0
    print(run, {k: res[k] for k in ("cycles", "watchdog_cycles", "frames", "failsafe_cycles", "fault_bits")})


@pytest.mark.slow
@pytest.mark.parametrize("profile,faults", [("clutch-typical", ()), ("steps", ("drop:ClutchPreview:1.0:1.3",))])
def test_replay_preview(tmp_path, profile, faults):
    """The preview problem (x~ with dr, ClutchPreview decoded, the fallback): 0 differences."""
    _, lib = _build(tmp_path / "core", PREVIEW_TREE, PREVIEW_CONFIG)
    res = qempc_replay.replay(record_run(tmp_path / "run", profile, faults, preview=True), lib, PREVIEW_CONFIG)
    assert res["differences"] == 0, res["first_differences"]
    assert res["cycles"] > 250
    if faults:
        assert int(res["fault_bits"], 16) & 0x2000   # PREVIEW_FALLBACK


@pytest.mark.slow
def test_replay_preview_with_the_constant_tree(tmp_path):
    """The preview tree with [controller.explicit] constant_tree: the cycles at dr = 0 decided by the
    4-entry tree (leaf after the preview tree's), the others by the 5-entry one; 0 differences, and
    both trees did decide (steps, with the preview dropped for 0.3 s: fallback cycles at dr = 0)."""
    rc = constant_tree_runtime(tmp_path / "runtime.toml")
    src = qempc_gen_core.generate(tmp_path / "core", PREVIEW_TREE, PREVIEW_CONFIG, rc)
    assert (tmp_path / "core" / "qempc_ctree.c") in src.core
    gates = qempc_build.warning_gates(src, m7=True, harness=False)
    assert all(diags == [] for diags in gates.values()), gates
    lib = qempc_gen_core.build(src)
    run = record_run(tmp_path / "run", "steps", ("drop:ClutchPreview:1.0:1.3",), preview=True, runtime=rc)
    res = qempc_replay.replay(run, lib, PREVIEW_CONFIG, rc)
    assert res["differences"] == 0, res["first_differences"]
    assert res["cycles"] > 350
    leaves = [row["leaf"] for row in qempc_replay.read_cycles(run / "cycles.csv")]
    n_preview = 15749                    # trees/clutch-preview.npz: its leaves, then the constant tree's
    assert sum(leaf >= n_preview for leaf in leaves) > 300 and sum(0 <= leaf < n_preview for leaf in leaves) > 10
    alone = qempc_gen_core.build(qempc_gen_core.generate(tmp_path / "alone", PREVIEW_TREE, PREVIEW_CONFIG))
    assert qempc_replay.replay(run, alone, PREVIEW_CONFIG, rc)["differences"] > 300    # the 5-entry tree alone


def variant_runtime(path: Path) -> Path:
    """configs/runtime.toml with the ros4 predictor, the model check's pressure residual, coasting
    (ClutchPosition may miss 2 frames), HOLD out of the domain and 3 settling cycles."""
    text = (ROOT / "configs" / "runtime.toml").read_text()
    for old, new in (('# scheme = "rk4" ', 'scheme = "ros4" #'), ("model_pressure = false", "model_pressure = true"),
                     ("ClutchPosition = 0", "ClutchPosition = 2"), ('out_of_domain = "CLAMP"', 'out_of_domain = "HOLD"'),
                     ("resume_cycles = 2 ", "resume_cycles = 3 ")):
        assert old in text
        text = text.replace(old, new, 1)
    path.write_text(text)
    return path


@pytest.mark.slow
@pytest.mark.parametrize("profile,faults", [("random:3", ()), ("clutch-typical", ("drop:ClutchPosition:1.0:1.2",)),
                                            ("clutch-typical", ("bias:ClutchPressure:PressureA:200000:1.5:1.6",))])
def test_replay_variant_config(tmp_path, profile, faults):
    """Another runtime config (ros4, pressure residual, coasting, HOLD out of domain): 0 differences."""
    from hil.cli import _fault
    from hil.run import RunOptions, run_hil

    rt = variant_runtime(tmp_path / "runtime.toml")
    src = qempc_gen_core.generate(tmp_path / "core", TREE, None, rt)
    lib = qempc_gen_core.build(src, opt="-O0")
    run = tmp_path / "run"
    run_hil(RunOptions(tree=TREE, profile=profile, out_dir=run, clock="lockstep", runtime=rt,
                       faults=tuple(_fault(f) for f in faults), plot=False))
    res = qempc_replay.replay(run, lib, None, rt)
    assert res["differences"] == 0, res["first_differences"]
    assert 3 in res["modes"]     # OUT_OF_DOMAIN (HOLD)


@pytest.mark.slow
def test_replay_compact_layout(tmp_path):
    """The compact tree layout decides the same: 0 differences (a run with a counter fault)."""
    _, lib = _build(tmp_path / "core", layout="compact", opt="-O2")
    run = record_run(tmp_path / "run", "random:2", ("repeat_counter:ClutchPosition:1.0:1.5",))
    res = qempc_replay.replay(run, lib)
    assert res["differences"] == 0, res["first_differences"]


@pytest.mark.slow
def test_replay_cli(core_lib, tmp_path):
    """ecu/qempc_replay.py: JSON summary, exit status 0; 1 after a change of the record."""
    run = record_run(tmp_path / "run", "clutch-typical", duration=0.5)
    cmd = [sys.executable, str(ROOT / "ecu" / "qempc_replay.py"), str(run), "--lib", str(core_lib)]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    assert '"differences": 0' in res.stdout
    text = (run / "cycles.csv").read_text().splitlines()
    head = text[0].split(",")
    row = text[10].split(",")
    row[head.index("u")] = "1" if row[head.index("u")] != "1" else "3"
    text[10] = ",".join(row)
    (run / "cycles.csv").write_text("\n".join(text) + "\n")
    assert subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT).returncode == 1


@pytest.mark.slow
def test_warning_gates(tmp_path):
    """0 warnings with -Werror: gcc, clang -Weverything, arm-none-eabi-gcc M4F and M7, on the core and
    everything it is built from (generated code included)."""
    if not all(shutil.which(cc) for cc in ("gcc", "clang", "arm-none-eabi-gcc")):
        pytest.skip("a compiler of the gates is missing")
    src = qempc_gen_core.generate(tmp_path, TREE, layout="compact")
    gates = qempc_build.warning_gates(src, m7=True, harness=False)
    assert set(gates) == {"gcc", "clang", "arm-none-eabi-gcc", "arm-none-eabi-gcc-m7"}
    assert all(diags == [] for diags in gates.values()), gates
    # the core's library calls: memset/memcpy and libm only (no malloc, free, printf, stdio)
    undefined = qempc_build.core_imports(src)
    assert undefined <= {"memset", "memcpy", "exp", "sqrt", "floor", "fabs"}, undefined
    text = (ROOT / "ecu" / "qempc_core.c").read_text() + (ROOT / "ecu" / "qempc_core.h").read_text()
    assert not re.search(r"\b(malloc|calloc|realloc|free|printf|fprintf|puts)\s*\(", text)
    includes = set(re.findall(r'#include [<"]([^>"]+)[>"]', text))
    assert includes == {"qempc_core.h", "qempc_core_params.h", "qempc_est.h", "qempc_pred.h", "qempc_rx.h",
                        "qempc_sup.h", "stdbool.h", "stddef.h", "stdint.h", "math.h", "string.h", "clutch.h",
                        "qempc_contract.h", "qempc_state_params.h", "qempc_sup_params.h", "qempc_tree.h",
                        "qempc_ctree.h", "qempc_schedule.h"}
