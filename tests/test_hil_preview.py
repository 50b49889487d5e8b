"""Closed-loop evaluation of runs with reference preview (configs/clutch-preview.toml): cost (28)
charged against r(t) whatever the controller knew in advance, step metrics of previewed moves,
the r_N column of the cycle record."""
from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from hil.compare import run_compare
from hil.evaluation import step_metrics
from hil.profiles import ReferenceProfile
from hil.recorder import load_run
from plant_emulator.params import ClutchParams
from plant_emulator.physics import FILL, VENT, valve_flow
from runtime.cyclelog import PREVIEW_COLUMN, columns, controller_state

from support import ROOT
CONFIG = ROOT / "configs" / "clutch.toml"
PREVIEW_CONFIG = ROOT / "configs" / "clutch-preview.toml"
MM = 1e-3
#: a step the preview sees 0.1 s ahead (r_N != r from 0.2 s on)
STEP = ReferenceProfile.from_breakpoints("preview-step", [(0.0, 4.0 * MM), (0.3, 12.0 * MM, "step")],
                                         duration=0.6)
#: a constant reference: r_N = r(t + N Ts) = r in every cycle
CONSTANT = ReferenceProfile.from_breakpoints("constant-8mm", [(0.0, 8.0 * MM)], duration=0.5)


def _compare(profile: ReferenceProfile, config: Path, out: Path) -> dict:
    return run_compare(profile, ["exact"], out_dir=out, problem=config, noise_seeds=1, gap=False, plot=False)


def _cost_against_r(cycles: dict, config: Path) -> float:
    """Cost (28) recomputed from cycles.csv alone: sum Q ((y - r)/r)^2 + R (w_v(p_A, u)/w_span)^2
    against the recorded r(t), with the weights and plant of ``config`` (no problem kernels)."""
    cfg = tomllib.loads(config.read_text())
    q, r_w = cfg["problem"]["Q"], cfg["problem"]["R"]
    prm = ClutchParams.from_toml(config)
    a = prm.as_array()
    total = 0.0
    for y, r, p_a, u in zip(cycles["y"], cycles["r"], cycles["p_A"], cycles["u"]):
        if not (np.isfinite(y) and np.isfinite(r) and r > 0 and np.isfinite(p_a)):
            continue
        w = valve_flow(p_a, int(u), a) if np.isfinite(u) and int(u) in (VENT, FILL) else 0.0
        total += q * ((y - r) / r) ** 2 + r_w * (w / prm.w_span) ** 2
    return total


def test_preview_cost_is_against_the_recorded_reference(tmp_path):
    out = tmp_path / "preview"
    comparison = _compare(STEP, PREVIEW_CONFIG, out)
    cycles, _ = load_run(out / "exact" / "seed0")
    expected = _cost_against_r(cycles, PREVIEW_CONFIG)
    assert expected > 0.1                        # the step costs: the test compares a real number
    assert comparison["exact"]["closed_loop_cost"] == pytest.approx(expected, rel=1e-9)
    stored = json.loads((out / "comparison.json").read_text())
    assert stored["exact"]["closed_loop_cost"] == pytest.approx(expected, rel=1e-9)
    assert stored["exact"]["constraint_violations"] == 0


def test_preview_with_constant_reference_costs_as_without(tmp_path):
    """r_N = r in every cycle: the preview problem is the constant-reference one bit for bit
    (tests/test_problem_preview.py), so exact decides the same and the runs are identical; the
    tolerance (1e-12 relative) only allows for a different summation order, none is expected."""
    with_preview = _compare(CONSTANT, PREVIEW_CONFIG, tmp_path / "p")["exact"]
    without = _compare(CONSTANT, CONFIG, tmp_path / "c")["exact"]
    cp, _ = load_run(tmp_path / "p" / "exact" / "seed0")
    cc, _ = load_run(tmp_path / "c" / "exact" / "seed0")
    np.testing.assert_array_equal(cp["u"], cc["u"])
    assert with_preview["closed_loop_cost"] == pytest.approx(without["closed_loop_cost"], rel=1e-12)
    assert without["closed_loop_cost"] > 0.0


def _cycles(t: np.ndarray, r: np.ndarray, y: np.ndarray) -> dict:
    return {"t": t, "r": r, "y": y}


def test_step_metrics_window_ends_where_the_next_move_is_previewed():
    """y settles on 10 mm, then moves up 0.05 s ahead of the next step (as a previewing
    controller does): without look-ahead that is overshoot and 'not settled' of the first move."""
    t = np.round(np.arange(0.0, 1.0, 0.01), 10)
    r = np.where(t < 0.1, 0.002, np.where(t < 0.6, 0.010, 0.018))
    y = np.where(t < 0.2, 0.002 + (t / 0.2) * 0.008, 0.010)
    y = np.where(t >= 0.55, 0.010 + (t - 0.55) * 0.16, y)
    y = np.minimum(y, 0.018)
    plain = step_metrics(_cycles(t, r, y))[0]
    ahead = step_metrics(_cycles(t, r, y), lookahead=0.1)[0]
    assert plain["settling_time_s"] is None and plain["overshoot_m"] > 1e-3
    assert ahead["overshoot_m"] == 0.0
    assert ahead["settling_time_s"] == pytest.approx(0.1, abs=0.011)


def test_controller_state_has_dr_when_r_n_is_recorded():
    names = columns(True)
    rec = {c: np.full(3, np.nan) for c in names}
    rec.update(e=np.zeros(3), v=np.ones(3), p_A=np.full(3, 2e5), r=np.full(3, 0.01),
               **{PREVIEW_COLUMN: np.full(3, 0.02)})
    x = controller_state(rec)
    assert x.shape == (3, 5) and np.all(x[:, 4] == 0.02 - 0.01) and np.all(x[:, 3] == 0.01)  # dr = r_N - r
    del rec[PREVIEW_COLUMN]
    assert controller_state(rec).shape == (3, 4)
    assert names.index(PREVIEW_COLUMN) == names.index("r") + 1 and columns(False) == columns()


def test_a_silenced_preview_falls_back_to_the_constant_reference_within_one_cycle(tmp_path):
    """Issue 20's fallback in closed loop: the TCU's ClutchPreview dropped from 0.5 to 0.8 s
    (the player applies faults on its own frames): those cycles run on r_N = r, each counted
    and flagged PREVIEW_FALLBACK, from the second silent cycle on (``[watchdog] ClutchPreview
    = 1``: the one-cycle-old preview is still used once), none outside; 0 constraint violations."""
    from dbc.codec import Fault
    from hil.run import run_hil
    from hil.rig import RunOptions

    res = run_hil(RunOptions(problem=ROOT / "configs" / "clutch-preview.toml", controller="relay",
                             profile="steps", clock="lockstep", duration=1.2, out_dir=tmp_path, plot=False,
                             faults=({"kind": "drop", "message": "ClutchPreview", "start": 0.5, "stop": 0.8},)))
    cycles, _ = load_run(tmp_path)
    t = cycles["t"]
    flagged = (cycles["faults"].astype(int) & int(Fault.PREVIEW_FALLBACK)) != 0
    assert res.summary["player"]["faults_applied"] == {"drop:ClutchPreview": 30}
    assert np.all((t[flagged] > 0.5 + 1e-9) & (t[flagged] < 0.8 + 1e-9))       # only while silent
    assert np.count_nonzero(flagged) == 29                                     # 0.51 ... 0.79 s
    assert np.array_equal(cycles["r_N"][flagged], cycles["r"][flagged])         # the constant reference
    assert not np.array_equal(cycles["r_N"][~flagged], cycles["r"][~flagged])   # the preview elsewhere
    assert res.summary["loop"]["counters"]["preview_fallback_cycles"] == 29
    assert res.metrics["constraint_violations"] == 0


def test_a_biased_reference_saturates_at_the_dbc_range_instead_of_stopping_the_player(channel):
    """--fault bias on the TCU's frames: the value is clamped to the signal's DBC range (as the
    plant's sensors saturate), the frame is sent and the fault counted; no EncodeError."""
    import dbc
    from dbc.codec import FrameDecoder
    from hil.player import ReferencePlayer
    from plant_emulator.faults import InjectedFault
    from support import virtual_bus

    bias = InjectedFault("bias", "ClutchPreview", signal="ReferenceAhead", value=1.0)
    player = ReferencePlayer(virtual_bus(channel), ReferenceProfile.from_breakpoints("flat", [(0.0, 0.010)], duration=1.0), faults=[bias])
    rx = virtual_bus(channel)
    player.publish(0.0)
    frames = [FrameDecoder().decode(rx.recv(timeout=1.0)) for _ in range(2)]
    preview = next(f for f in frames if f.name == "ClutchPreview")
    top = dbc.load_database().get_message_by_name("ClutchPreview").get_signal_by_name("ReferenceAhead").maximum
    assert preview.signals["ReferenceAhead"] == pytest.approx(top, abs=1e-6)
    assert player.preview_sent == 1 and player.faults.applied[("bias", "ClutchPreview")] == 1
