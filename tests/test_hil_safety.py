"""The constraint y <= y_max on the plant emulator (issue 9): the shipped tree, lockstep, virtual bus.

The plant node starts *above* y_max with the pressure that holds it there (``[node.initial]``:
y and p_A; the clutch spring's force falls with y above ~20 mm, so at the holding pressure a
closed chamber keeps the piston up): the tree's leaves there are infeasible, and before the
constraint recovery (:mod:`runtime.recovery`) the configured HOLD kept the piston above 25 mm for
the whole run (measured: 27.0 -> 27.7 mm over 3 s, 3.0 s above y_max). Now VENT brings it back.

Figures (seed 0, truth at 1 kHz): from 27.0 mm 0.070 s above y_max; from 25.4 mm 0.038 s, max
25.42 mm; from 29.5 mm (near the stop) 0.103 s; the 60 s hold of 22 mm (started at 25.4 mm)
0.038 s above y_max, max 25.42 mm, no sample above 25.5 mm.
"""
from __future__ import annotations

import numpy as np
import pytest

from hil.profiles import ReferenceProfile
from hil.recorder import load_run
from hil.run import RunOptions, run_hil
from plant_emulator.nodeconfig import NodeConfig
from dbc.codec import Fault
from runtime.contract import Mode
from support import CLUTCH_TOML, SHIPPED_TREE, VENT

Y_MAX = 0.025

pytestmark = pytest.mark.skipif(not SHIPPED_TREE.exists(), reason=f"{SHIPPED_TREE} not built")


def hold(out_dir, duration, y0, p_a0, ref=0.022, seed=0):
    """The reference held at ``ref`` from t = 0, the plant started at (y0, p_a0), at rest."""
    profile = ReferenceProfile.from_breakpoints(f"hold-{1e3 * ref:g}mm", [[0.0, ref]], duration=duration)
    node = NodeConfig(initial={"y": y0, "p_A": p_a0})
    return run_hil(RunOptions(tree=SHIPPED_TREE, profile=profile, out_dir=out_dir, problem=CLUTCH_TOML,
                              duration=duration, seed=seed, node_config=node, plot=False))


@pytest.mark.parametrize("y0, p_a0, t_above_max", [
    (0.0270, 3.90e5, 0.10),     # 2 mm above y_max at the holding pressure
    (0.0254, 3.88e5, 0.10),
    (0.0295, 3.90e5, 0.15),     # next to the end stop (30 mm)
])
def test_a_plant_started_above_y_max_is_driven_back_below_it(tmp_path, y0, p_a0, t_above_max):
    res = hold(tmp_path, 1.0, y0, p_a0)
    m = res.metrics
    assert m["time_above_y_max_s"] <= t_above_max, m["time_above_y_max_s"]
    c, truth = load_run(tmp_path)
    # once below, never above again; the reference is reached
    t_back = truth["t"][np.argmax(truth["y"] <= Y_MAX)]
    assert t_back <= t_above_max and np.all(truth["y"][truth["t"] >= t_back] <= Y_MAX)
    assert abs(c["y"][-1] - 0.022) < 1e-3
    # the recovery is visible: VENT with Mode INFEASIBLE / OUT_OF_DOMAIN, never RUN above y_max,
    # and counted
    above = c["y"] > Y_MAX + 3e-5
    assert np.all(c["u"][above] == VENT)
    assert np.all(np.isin(c["mode"][above], (Mode.INFEASIBLE, Mode.OUT_OF_DOMAIN)))
    assert np.all(c["faults"][above].astype(int) & 0x20)                 # OUT_OF_DOMAIN bit
    assert np.all(c["faults"][above].astype(int) & int(Fault.CONSTRAINT_RECOVERY))   # the rule acted
    loop = res.summary["loop"]
    assert loop["recovery"]["vent_cycles"] == np.count_nonzero(above) >= 1
    assert loop["counters"]["recovery_cycles"] == loop["recovery"]["cycles"]
    assert m["failsafe_cycles"] == 0


def test_from_25_4_mm_no_sample_is_above_25_5_mm(tmp_path):
    res = hold(tmp_path, 0.5, 0.0254, 3.88e5)
    assert res.metrics["max_position_m"] <= 0.0255
    assert res.metrics["time_above_y_max_s"] <= 0.1


@pytest.mark.slow
def test_holding_22_mm_for_60_s_keeps_the_piston_below_y_max(tmp_path):
    """The issue's soak: 22 mm held for 60 s (started above y_max at 25.4 mm, at the holding
    pressure): at most 0.1 s above y_max and no sample above 25.5 mm; the hold itself stays
    within 1 mm of the reference (measured 21.38-21.72 mm) in RUN."""
    res = hold(tmp_path, 60.0, 0.0254, 3.88e5)
    m = res.metrics
    assert m["cycles"] == 6001 and m["truth_samples"] == 60001
    assert m["time_above_y_max_s"] <= 0.1 and m["max_position_m"] <= 0.0255
    c, truth = load_run(tmp_path)
    late = c["t"] >= 1.0
    assert np.all(np.abs(c["y"][late] - 0.022) < 1e-3)
    assert np.all(truth["y"][truth["t"] >= 0.1] <= Y_MAX)
    assert np.all(c["mode"][late] == Mode.RUN) and m["failsafe_cycles"] == 0
    loop = res.summary["loop"]
    assert sum(loop["plausibility"].values()) == 0                       # no false alarm in 60 s
    assert loop["e2e"]["ClutchPosition"]["ok"] == 6000
