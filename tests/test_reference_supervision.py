"""The reference supervised and capped (issue 22, item 3; :mod:`runtime.reference`).

Unit checks of the range and rate checks and the cap on the suite's own profiles, then closed
loops on the plant emulator (full plant, shipped tree, lockstep): holding r = 28 mm and
24.5 mm (before the cap: 1.5 s resp. 0.65 s above y_max = 25 mm, max 28.7 mm) keeps the
piston's true position at most 0.1 s above y_max and never above 25.5 mm; a reference that
alternates every cycle between two values (a second sender winning every other frame) fails safe.

Measured (truth at 1 kHz, seeds 0-4, r stepped from 1 mm at 0.3 s, 2 s): explicit 0.0 s above
y_max, max 23.78 [23.65, 24.30] mm for both r = 28 and 24.5 mm; relay 0.0 s, 23.90 mm; exact
(r = 24 mm, the cap) 0.0 s, 24.13 mm.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from dbc.codec import Fault
from hil.profiles import ReferenceProfile, resolve_profile
from hil.recorder import load_run
from hil.run import RunOptions, run_hil
from runtime.config import RuntimeConfig, load_problem_config, runtime_config_from_mapping
from runtime.contract import Mode
from runtime.errors import RuntimeConfigError
from runtime.reference import ReferenceSupervisor, cap_range
from support import CLUTCH_TOML, SHIPPED_TREE

MM = 1e-3
TS = 0.01
Y_MAX = 0.025
F_REF = int(Fault.REFERENCE_IMPLAUSIBLE)
#: the shipped tree's box in r (configs/clutch.toml box_lo / box_hi)
DOMAIN = ((-0.005, -0.05, 101300.0, 0.0001), (0.005, 0.15, 950000.0, 0.024))
SUITE = ["clutch-typical", "steps"] + [f"random:{k}" for k in range(1, 13)] + \
        [f"random:{k}" for k in range(25, 37)]


@pytest.fixture(scope="module")
def problem():
    return load_problem_config(CLUTCH_TOML)


def supervise(sup: ReferenceSupervisor, values) -> list[tuple[float, int, bool]]:
    return [sup.check(float(r), k * TS) for k, r in enumerate(values)]


@pytest.mark.parametrize("profile", SUITE)
def test_no_profile_of_the_suite_is_implausible_or_capped(problem, profile):
    """Steps of 14 mm in one sample and ramps are legitimate: never rejected, never capped."""
    _, r = resolve_profile(profile).sample(TS)
    sup = ReferenceSupervisor(RuntimeConfig().reference, problem, DOMAIN)
    out = supervise(sup, r)
    assert all(ok and bits == 0 and used == float(v) for (used, bits, ok), v in zip(out, r))
    assert sup.summary()["rate"] == sup.summary()["capped"] == 0


def test_a_reference_alternating_between_two_streams_is_implausible_until_steady(problem):
    sup = ReferenceSupervisor(RuntimeConfig().reference, problem, DOMAIN)
    out = supervise(sup, [0.022] * 10 + [0.002, 0.022] * 10 + [0.022] * 10)
    ok = [o[2] for o in out]
    assert all(ok[:11])                                  # the first step is a legitimate step
    # the second step (11) within 50 ms of the first, and every later one until the last (29)
    assert not any(ok[11:34])
    assert all(ok[34:])                                  # 50 ms free of steps: plausible again
    assert all(o[1] == F_REF for o in out if not o[2])
    assert sup.counts["rate"] == ok.count(False)
    # a ramp at the piston's speed is no step; the rate check off accepts alternation
    ramp = supervise(ReferenceSupervisor(RuntimeConfig().reference, problem, DOMAIN),
                     0.002 + 0.004 * np.arange(6))       # 0.4 m/s
    assert all(o[2] for o in ramp)
    off = RuntimeConfig().replace(reference__min_step_interval=0.0).reference
    assert all(o[2] for o in supervise(ReferenceSupervisor(off, problem, DOMAIN), [0.002, 0.022] * 5))


@pytest.mark.parametrize("r", [math.nan, 0.0301, -0.0001, math.inf])
def test_a_reference_outside_the_stroke_is_implausible(problem, r):
    sup = ReferenceSupervisor(RuntimeConfig().reference, problem, DOMAIN)
    assert sup.check(r, 0.0)[1:] == (F_REF, False) and sup.counts["range"] == 1 and sup.last == "range"


def test_the_cap_is_the_domain_and_y_max_minus_the_margin(problem):
    d = RuntimeConfig().reference
    assert cap_range(d, problem, DOMAIN) == (0.0001, 0.024)
    assert cap_range(d, problem, None) == (0.0, pytest.approx(0.024))
    wide = ((0,) * 4, (1, 1, 1, 0.03))
    assert cap_range(d.__class__(y_max_margin=0.0005), problem, wide)[1] == pytest.approx(0.0245)
    sup = ReferenceSupervisor(d, problem, None)
    assert sup.check(0.028, 0.0) == (pytest.approx(0.024), F_REF, True)
    assert sup.check(0.0245, TS) == (pytest.approx(0.024), F_REF, True)
    assert sup.check(0.020, 2 * TS) == (0.020, 0, True)
    assert sup.preview(0.027) == (pytest.approx(0.024), F_REF) and sup.preview(0.01) == (0.01, 0)
    assert sup.summary()["capped"] == 2 and sup.summary()["capped_preview"] == 1
    uncapped = ReferenceSupervisor(d.__class__(cap=False), problem, DOMAIN)
    assert uncapped.check(0.028, 0.0) == (0.028, 0, True) and uncapped.summary()["cap_m"] is None
    with pytest.raises(RuntimeConfigError, match=r"\[reference\] y_max_margin"):
        cap_range(d.__class__(y_max_margin=0.0095), problem, ((0, 0, 0, 0.02), (1, 1, 1, 0.03)))


@pytest.mark.parametrize("table, match", [
    ({"max_rate": -1.0}, r"\[reference\] max_rate"),
    ({"min_step_interval": "x"}, r"\[reference\] min_step_interval"),
    ({"y_max_margin": 0.5}, r"\[reference\] y_max_margin"),
    ({"capp": True}, r"capp"),
])
def test_reference_config_errors_are_one_line_and_located(table, match):
    with pytest.raises(RuntimeConfigError, match=match) as exc:
        runtime_config_from_mapping({"reference": table}, "r.toml")
    assert "\n" not in str(exc.value) and "r.toml" in str(exc.value)


def test_the_shipped_runtime_toml_has_the_defaults():
    from support import RUNTIME_TOML
    from runtime.config import load_runtime_config

    assert load_runtime_config(RUNTIME_TOML).reference == RuntimeConfig().reference


# --------------------------------------------------------------------------- closed loop
def hold(out_dir, r, seed=0, controller="explicit", duration=2.0):
    """1 mm until 0.3 s, then r held (the plant starts at rest at y = 0)."""
    profile = ReferenceProfile.from_breakpoints(f"hold-{r / MM:g}mm", [[0.0, 0.001], [0.3, r, "step"]],
                                                duration=duration)
    return run_hil(RunOptions(tree=SHIPPED_TREE, profile=profile, out_dir=out_dir, problem=CLUTCH_TOML,
                              controller=controller, seed=seed, plot=False))


def check_hold(tmp_path, r, seed, controller):
    res = hold(tmp_path, r, seed, controller)
    m = res.metrics
    assert m["time_above_y_max_s"] <= 0.1 and m["max_position_m"] <= 0.0255, m
    c, _ = load_run(tmp_path)
    capped = c["t"] > 0.305
    assert np.all(c["faults"][capped].astype(int) & F_REF)             # every capped cycle says so
    assert np.all(c["r"][capped] <= 0.024 + 1e-12)
    loop = res.summary["loop"]
    assert loop["counters"]["reference_capped_cycles"] == loop["reference"]["capped"] == \
        np.count_nonzero(c["faults"].astype(int) & F_REF)
    assert loop["counters"]["reference_implausible_cycles"] == 0 and m["failsafe_cycles"] == 0
    return m


@pytest.mark.skipif(not SHIPPED_TREE.exists(), reason=f"{SHIPPED_TREE} not built")
@pytest.mark.parametrize("r, controller", [(0.028, "explicit"), (0.0245, "explicit"), (0.028, "relay")])
def test_holding_a_reference_above_the_cap_keeps_the_piston_below_y_max(tmp_path, r, controller):
    check_hold(tmp_path, r, 0, controller)


@pytest.mark.slow
@pytest.mark.skipif(not SHIPPED_TREE.exists(), reason=f"{SHIPPED_TREE} not built")
@pytest.mark.parametrize("controller", ["explicit", "exact", "relay"])
@pytest.mark.parametrize("r", [0.028, 0.0245])
def test_holding_above_the_cap_over_noise_seeds(tmp_path, r, controller):
    if controller == "exact":
        pytest.importorskip("partition_tools.exact_controller")
    for seed in range(5):
        check_hold(tmp_path / str(seed), r, seed, controller)


@pytest.mark.skipif(not SHIPPED_TREE.exists(), reason=f"{SHIPPED_TREE} not built")
def test_a_reference_taken_over_every_other_frame_fails_safe(tmp_path):
    """From 0.5 s the reference alternates 12 / 2 mm every 10 ms (the issue's takeover: a fake
    r = 2 mm winning every other cycle): the failsafe valve, fault bit REFERENCE_IMPLAUSIBLE,
    from the second alternation on, while it lasts; then control resumes."""
    points = [[0.0, 0.012]] + [[0.5 + k * TS, 0.002 if k % 2 == 0 else 0.012, "step"] for k in range(50)]
    profile = ReferenceProfile.from_breakpoints("takeover", points, duration=1.5)
    res = run_hil(RunOptions(tree=SHIPPED_TREE, profile=profile, out_dir=tmp_path, problem=CLUTCH_TOML,
                             seed=0, plot=False))
    c, _ = load_run(tmp_path)
    t, faults, mode = c["t"], c["faults"].astype(int), c["mode"]
    during = (t > 0.5 + 1.5 * TS) & (t < 0.5 + 50 * TS)
    assert np.all(faults[during] & F_REF) and np.all(mode[during] == Mode.FAILSAFE)
    late = t > 1.2
    assert np.all(mode[late] == Mode.RUN) and not np.any(faults[late] & F_REF)
    loop = res.summary["loop"]
    assert loop["counters"]["reference_implausible_cycles"] == loop["reference"]["rate"] >= 48
