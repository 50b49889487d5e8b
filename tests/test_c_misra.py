"""cppcheck's MISRA C:2012 addon on every C file of the controller (issue 23): each finding is a
documented deviation.

The deviation table is the one in ecu/README.md, section "MISRA C:2012": a row gives a rule, the
files it may be found in and how many findings it covers. The test generates the core (compact
layout, the shipped tree and configs), runs the addon once over the hand-written C, the mains and
all the generated C, and fails on a finding whose rule and file are in no row, or on a row whose
findings outnumber its count.
"""
from __future__ import annotations

import re
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ECU = ROOT / "ecu"
sys.path.insert(0, str(ECU))

README = ECU / "README.md"
HAND_WRITTEN = ["qempc_e2e.c", "qempc_rx.c", "qempc_est.c", "qempc_pred.c", "qempc_sup.c", "qempc_schedule.c",
                "qempc_core.c",
                "main_baremetal.c", "main_socketcan.c", "cortexm/startup.c", "cortexm/qemu_replay.c"]
GENERATED = ["qempc_contract.c", "qempc_state_params.c", "qempc_sup_params.c", "qempc_core_params.c",
             "qempc_tree.c", "clutch.c"]
#: the contract-table core (ecu/SIGNAL.md), generated for the DC motor: a second invocation
SIGNAL_HAND_WRITTEN = ["qempc_sig.c"]
SIGNAL_GENERATED = ["qempc_sig_params.c", "qempc_contract.c", "qempc_tree.c", "dc_motor.c"]
FINDING = re.compile(r"^(?P<file>[^:\s]+):(?P<line>\d+):\d+: \w+: .*\[misra-c2012-(?P<rule>\d+\.\d+)\]$")
ROW = re.compile(r"^\| (?P<rule>\d+\.\d+) \| (?:advisory|required|mandatory) \| (?P<files>[^|]+) \| "
                 r"(?P<count>\d+) \| (?P<reason>[^|]+) \|$")


def deviations(readme: Path = README) -> list[tuple[str, frozenset, int, str]]:
    """The rows of the README's deviation table: (rule, files, count, reason)."""
    text = readme.read_text()
    section = text.split("\n## MISRA C:2012", 1)[1].split("\n## ", 1)[0]
    rows = []
    for line in section.splitlines():
        m = ROW.match(line)
        if m:
            files = frozenset(f.strip().strip("`") for f in m["files"].split(","))
            rows.append((m["rule"], files, int(m["count"]), m["reason"].strip()))
    return rows


def test_the_deviation_table_parses():
    """Every row has a rule, files, a count and a reason; no (rule, file) is in two rows."""
    rows = deviations()
    assert len(rows) >= 10
    seen = set()
    for rule, files, count, reason in rows:
        assert files and count > 0 and len(reason) > 20, rule
        for f in files:
            assert (rule, f) not in seen, (rule, f)
            seen.add((rule, f))


def misra_findings(tmp_path: Path) -> list[tuple[str, str, int]]:
    """Generate the core, run the addon over every file: (rule, file name, line) per finding."""
    import qempc_gen_core
    import qempc_gen_sig
    import qempc_mains

    out = tmp_path / "ecu"
    qempc_gen_core.generate(out, ROOT / "trees" / "clutch.npz", ROOT / "configs" / "clutch.toml",
                            ROOT / "configs" / "runtime.toml", "compact")
    replay = tmp_path / "replay"
    replay.mkdir()
    qempc_mains.write_replay_data([], replay)  # replay_data.h for qemu_replay.c
    found = _cppcheck([str(ECU / f) for f in HAND_WRITTEN] + [str(out / f) for f in GENERATED],
                      [ECU, out, ECU / "cortexm", replay])
    sig = tmp_path / "ecu-sig"
    qempc_gen_sig.generate(sig, ROOT / "examples" / "dc_motor" / "dc_motor.contract.toml",
                           ROOT / "examples" / "dc_motor" / "dc_motor.npz", None, "compact")
    return found + _cppcheck([str(ECU / f) for f in SIGNAL_HAND_WRITTEN] + [str(sig / f) for f in SIGNAL_GENERATED],
                             [ECU, sig])


def _cppcheck(files: list[str], includes: list[Path]) -> list[tuple[str, str, int]]:
    """One cppcheck run of the MISRA addon: (rule, file name, line) per finding."""
    r = subprocess.run(["cppcheck", "--addon=misra", "--std=c99", "-q", *(f"-I{d}" for d in includes), *files],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    found = []
    for line in r.stderr.splitlines():
        m = FINDING.match(line)
        if m:
            found.append((m["rule"], Path(m["file"]).name, int(m["line"])))
    unparsed = [ln for ln in r.stderr.splitlines() if "misra-c2012" in ln and not FINDING.match(ln)]
    assert not unparsed, unparsed
    return found


@pytest.mark.slow  # cppcheck over the generated tree and cantools' C: ~90 s
def test_every_misra_finding_is_a_documented_deviation(tmp_path):
    if shutil.which("cppcheck") is None:
        pytest.skip("needs cppcheck (scripts/install-c-toolchain.sh)")
    rows = deviations()
    found = misra_findings(tmp_path)
    assert found, "the addon reported nothing: did it run?"
    undocumented = [f for f in found if not any(f[0] == rule and f[1] in files for rule, files, _, _ in rows)]
    assert not undocumented, f"MISRA findings not in ecu/README.md's deviation table: {undocumented}"
    per_row = Counter()
    for rule, name, _ in found:
        for i, (r, files, _, _) in enumerate(rows):
            if rule == r and name in files:
                per_row[i] += 1
    over = [(rows[i][0], sorted(rows[i][1]), n, rows[i][2]) for i, n in per_row.items() if n > rows[i][2]]
    assert not over, f"more findings than documented (rule, files, found, documented): {over}"
