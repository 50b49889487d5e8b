"""The region-dependent depth budget: ``[builder] focus`` (a region of the problem with its
own error-split depth) and ``max_depth_boundary`` (feasibility splits outside it)."""
from __future__ import annotations


import numpy as np
import pytest

from partition_tools.algorithm import (BoxState, Leaf, Settings, SplitNode, at_tolerance_limit,
                                       decide_points, decide_procedure2)
from partition_tools.build_config import BuildConfig
from partition_tools.builder import Builder
from partition_tools.errors import PartitionConfigError
from partition_tools.points import GRID_FULL, grid_points
from partition_tools.problems import load_problem
from plant_emulator.params import ClutchParams
from plant_emulator.physics import clutch_load, holding_pressure

from support import ROOT
FOCUS = {"max_depth": 20, "max_depth_tolerance": 13, "max_depth_boundary": 17,
         "focus": "operating_tube", "focus_width": [0.001, 0.02, 30000.0],
         "focus_max_depth_tolerance": 20}


def _state(n_feasible: int | None, depth: int, focus: bool, n: int = 2) -> BoxState:
    G = grid_points(np.zeros(n, np.int64), np.full(n, GRID_FULL, np.int64), [0.5])
    feas = np.zeros(G.shape[0], bool)
    feas[:G.shape[0] if n_feasible is None else n_feasible] = True
    return BoxState(ilo=np.zeros(n, np.int64), ihi=np.full(n, GRID_FULL, np.int64), depth=depth, G=G,
                    V=np.where(feas, 1.0, np.inf), U=np.ones((G.shape[0], 3), np.int8), feasible=feas,
                    focus=focus)


def test_settings_read_the_focus_keys_and_default_to_the_paper_budget():
    s = Settings.from_tables({}, FOCUS, 4, "c.toml")
    assert (s.focus, s.focus_width, s.focus_max_depth_tolerance, s.max_depth_boundary) == \
        ("operating_tube", (0.001, 0.02, 30000.0), 20, 17)
    plain = Settings.from_tables({}, {"max_depth": 17, "max_depth_tolerance": 13}, 4, "c.toml")
    assert plain.focus is None and plain.max_depth_boundary == 17


def test_settings_refuse_focus_keys_without_a_focus_and_a_smaller_max_depth_caps_the_depths():
    with pytest.raises(PartitionConfigError, match=r"\[builder\] focus_width: needs \[builder\] focus"):
        Settings.from_tables({}, {"focus_width": [1.0]}, 4, "c.toml")
    with pytest.raises(PartitionConfigError, match=r"\[builder\] focus_max_depth_tolerance: must be >= max_depth_tol"):
        Settings.from_tables({}, {**FOCUS, "focus_max_depth_tolerance": 12}, 4, "c.toml")
    s = Settings.from_tables({}, {**FOCUS, "max_depth": 8}, 4, "c.toml")   # e.g. --set builder.max_depth=8
    assert (s.max_depth, s.max_depth_tolerance, s.focus_max_depth_tolerance, s.max_depth_boundary) == (8, 8, 8, 8)


def test_error_splits_go_deeper_inside_the_focus_region_only():
    s = Settings.from_tables({"eps_a": 0.001, "eps_r": 0.0}, {**FOCUS, "min_size": 1 / 64}, 2)
    for depth, focus, limited in ((13, False, True), (13, True, False), (19, True, False), (20, True, True)):
        st = _state(None, depth, focus)
        assert at_tolerance_limit(st, s) is limited
        st.K, st.p2_feasible, st.J = np.ones(3, np.int8), True, st.V + 0.01   # above tolerance
        assert isinstance(decide_procedure2(st, s), Leaf if limited else SplitNode)


def test_feasibility_splits_stop_at_max_depth_boundary_outside_the_focus():
    s = Settings.from_tables({}, {**FOCUS, "min_size": 1 / 64, "min_size_infeasible": 0.0}, 2)
    assert isinstance(decide_points(_state(1, 17, focus=False), s), Leaf)
    assert isinstance(decide_points(_state(1, 17, focus=True), s), SplitNode)
    assert isinstance(decide_points(_state(1, 16, focus=False), s), SplitNode)


def test_holding_pressure_balances_the_clutch_load():
    p = ClutchParams()
    prm = p.as_array()
    for y in (0.0, 0.002, 0.0092, 0.02):
        assert holding_pressure(y, prm) == pytest.approx(p.P_0 + clutch_load(y, prm) / p.A_A, rel=1e-15)
    assert holding_pressure(0.0, prm) == p.P_0


def test_operating_tube_of_the_clutch_is_the_band_around_the_holding_pressure():
    tube = load_problem(ROOT / "configs" / "clutch.toml").regions["operating_tube"]
    prm = ClutchParams().as_array()
    w = (0.001, 0.02, 30000.0)
    peq = holding_pressure(0.002, prm)
    box = lambda e, v, p, r: (np.array([e[0], v[0], p[0], r[0]]), np.array([e[1], v[1], p[1], r[1]]))
    assert tube(*box((-2e-4, 2e-4), (-0.01, 0.01), (peq - 1e4, peq + 1e4), (0.0019, 0.0021)), w)
    assert not tube(*box((-2e-4, 2e-4), (-0.01, 0.01), (peq + 5e4, peq + 9e4), (0.0019, 0.0021)), w)
    assert not tube(*box((0.002, 0.004), (-0.01, 0.01), (peq - 1e4, peq + 1e4), (0.0019, 0.0021)), w)
    assert not tube(*box((-2e-4, 2e-4), (0.05, 0.1), (peq - 1e4, peq + 1e4), (0.0019, 0.0021)), w)


def test_an_unknown_focus_region_is_refused_naming_the_known_ones():
    cfg = BuildConfig.from_toml(ROOT / "configs" / "clutch.toml")
    cfg = cfg.replace(builder={**cfg.builder, "focus": "nowhere", "focus_width": [1.0]})
    with pytest.raises(PartitionConfigError, match=r"no region 'nowhere' \(regions: operating_tube\)"):
        Builder(cfg, workers=1, progress=False)
