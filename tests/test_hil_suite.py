"""hil.suite / ``qempc-hil suite``: the comparison over several profiles and its summary."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from hil.errors import HilConfigError
from hil.suite import parse_profiles, profile_dir, suite_row, summarize

ROOT = Path(__file__).resolve().parents[1]


def test_profile_lists_expand_random_ranges_and_refuse_nonsense():
    assert parse_profiles("clutch-typical, steps,random:3-5") == [
        "clutch-typical", "steps", "random:3", "random:4", "random:5"]
    assert parse_profiles("random:7") == ["random:7"]
    for bad in ("", "steps,,random:1", "random:5-3", "steps,steps", "random:1-2,random:2"):
        with pytest.raises(HilConfigError):
            parse_profiles(bad)
    assert profile_dir("random:12") == "random-12"
    assert profile_dir("profiles/my ramp.toml") == "my-ramp"


def _m(cost, after, switches, violations=0):
    return {"closed_loop_cost": cost, "closed_loop_cost_after_startup": after, "valve_switches": switches,
            "constraint_violations": violations}


def test_summary_is_the_geometric_mean_and_worst_of_the_ratios_to_the_reference():
    comps = {"a": {"exact": _m(10.0, 5.0, 20), "explicit": _m(11.0, 6.0, 30), "relay": _m(12.0, 7.0, 10)},
             "b": {"exact": _m(4.0, 2.0, 10), "explicit": _m(4.04, 2.0, 10), "relay": _m(3.0, 1.0, 10, 2)}}
    rows = {p: {n: suite_row(m, c["exact"]) for n, m in c.items()} for p, c in comps.items()}
    assert rows["a"]["explicit"]["cost_vs_reference"] == pytest.approx(1.1)
    assert rows["a"]["explicit"]["switches_vs_reference"] == pytest.approx(1.5)
    s = summarize(rows)
    ex = s["explicit"]
    assert ex["cost_vs_reference_geomean"] == pytest.approx(math.sqrt(1.1 * 1.01))
    assert ex["cost_vs_reference_worst"] == pytest.approx(1.1)
    assert ex["within_3_percent"] == 1            # b only
    assert ex["below_relay"] == 1                 # a: 11 < 12; b: 4.04 > 3
    assert s["relay"]["constraint_violations"] == 2 and "below_relay" not in s["relay"]
    assert s["exact"]["cost_vs_reference_geomean"] == pytest.approx(1.0)


def test_suite_cli_runs_every_profile_and_writes_the_tables(tmp_path):
    out = tmp_path / "suite"
    proc = subprocess.run([sys.executable, "-m", "hil", "suite", "--profiles", "clutch-typical,random:2-3",
                           "--controllers", "explicit,relay", "--reference", "relay", "--duration", "0.4",
                           "--plant-seeds", "0,1", "--no-plot", "--no-gap", "--out", str(out)],
                          capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert proc.returncode == 0, proc.stderr
    printed = json.loads(proc.stdout)
    result = json.loads((out / "suite.json").read_text())
    assert printed["summary"] == result["summary"] and result["seeds"] == [0, 1]
    assert list(result["profiles"]) == ["clutch-typical", "random:2", "random:3"]
    for prof, d in (("clutch-typical", "clutch-typical"), ("random:2", "random-2"), ("random:3", "random-3")):
        comp = json.loads((out / d / "comparison.json").read_text())
        row = result["profiles"][prof]["explicit"]
        assert row["closed_loop_cost"] == comp["explicit"]["closed_loop_cost"]
        assert row["cost_vs_reference"] == pytest.approx(
            comp["explicit"]["closed_loop_cost"] / comp["relay"]["closed_loop_cost"])
    assert result["summary"]["explicit"]["profiles"] == 3
    assert "| random:3 | explicit |" in (out / "suite.md").read_text()


@pytest.mark.parametrize("args, message", [
    (["--profiles", "random:4-1"], "empty range"),
    (["--profiles", "steps,no-such-profile"], "no-such-profile"),          # checked before steps runs
    (["--controllers", "explicit,relay"], "reference controller 'exact'"),  # default reference missing
    (["--reference", "exactt"], "exactt"),
])
def test_suite_cli_refuses_bad_arguments_with_exit_2_before_any_run(tmp_path, args, message):
    out = tmp_path / "x"
    proc = subprocess.run([sys.executable, "-m", "hil", "suite", *args, "--out", str(out)],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr
    assert not (out / "steps").exists() and not (out / "clutch-typical").exists()
