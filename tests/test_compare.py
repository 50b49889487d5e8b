"""qempc-hil compare: explicit vs exact on a short profile and two noise seeds, metrics recomputed
from the recordings and aggregated over the seeds."""
from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from hil.compare import run_compare
from hil.evaluation import reference_moves, step_metrics
from hil.profiles import ReferenceProfile, random_profile, resolve_profile
from hil.recorder import load_run
from plant_emulator.params import ClutchParams
from plant_emulator.physics import FILL, VENT, valve_flow
from runtime.contract import Mode

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "clutch.toml"
SHIPPED_TREE = ROOT / "trees" / "clutch.npz"
MODE_RUN, MODE_INFEASIBLE = Mode.RUN, Mode.INFEASIBLE


@pytest.fixture(scope="module")
def tree_path(tmp_path_factory) -> Path:
    """The shipped tree if it matches the configuration, else a quickly built coarse one."""
    if SHIPPED_TREE.exists():
        from runtime.artifact import load_tree
        from runtime.config import load_problem_config
        from runtime.errors import ArtifactError

        try:
            load_tree(SHIPPED_TREE, load_problem_config(CONFIG))
            return SHIPPED_TREE
        except ArtifactError:
            pass
    from partition_tools.builder import build

    with open(CONFIG, "rb") as fh:
        cfg = tomllib.load(fh)
    cfg["tolerance"] = {"eps_a": 0.05, "eps_r": 0.5}
    cfg["builder"] = {"max_depth": 7, "min_size": 0.125}
    out = tmp_path_factory.mktemp("tree") / "coarse.npz"
    build(cfg, out=out, workers=1, progress=False)
    return out


PROFILE = ReferenceProfile.from_breakpoints("short-step", [(0.0, 0.003), (0.1, 0.008, "step")], duration=0.4)
SEEDS = [0, 1]


@pytest.fixture(scope="module")
def comparison(tree_path, tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    result = run_compare(PROFILE, ["explicit", "exact"], out_dir=out, tree=tree_path, problem=CONFIG,
                         runtime=None, velocity="estimator", noise_seeds=2, plot=True)
    return out, result


def _records(out: Path, name: str, seed: int = 0):
    return load_run(out / name / f"seed{seed}")


def _controller_states(cycles, rows):
    """x~ the controller was given: the predicted state where the loop recorded one."""
    pred = np.isfinite(cycles["e_pred"][rows])
    cols = [np.where(pred, cycles[p][rows], cycles[m][rows])
            for p, m in (("e_pred", "e"), ("v_pred", "v"), ("p_A_pred", "p_A"), ("r", "r"))]
    return np.column_stack(cols)


def test_outputs_are_written(comparison):
    out, result = comparison
    assert list(result) == ["explicit", "exact"]
    on_disk = json.loads((out / "comparison.json").read_text())
    assert on_disk == result
    assert (out / "comparison.png").stat().st_size > 10_000
    md = (out / "comparison.md").read_text()
    assert "| metric | explicit | exact |" in md and "closed-loop cost (28)" in md
    assert "seeds 0, 1 (2 runs each)" in md and "after start-up" in md
    for name in ("explicit", "exact"):
        m = result[name]
        assert m["cycles"] == 41  # 0.4 s at 10 ms, both ends
        assert m["velocity_source"] == "estimator" and m["profile"] == "short-step"
        assert m["seeds"] == SEEDS and [p["seed"] for p in m["per_seed"]] == SEEDS
        for key in ("closed_loop_cost", "closed_loop_cost_min", "closed_loop_cost_max",
                    "closed_loop_cost_after_startup", "closed_loop_cost_after_startup_min",
                    "closed_loop_cost_after_startup_max", "tracking_rms_m", "tracking_iae_m_s",
                    "constraint_violations", "valve_switches", "supply_air_g", "air_supply_kg",
                    "time_above_y_max_s", "time_below_y_min_s", "max_position_m", "compute_time_us",
                    "steps", "first_move_vs_exact", "per_seed", "delay_compensation"):
            assert key in m, key
        for s in SEEDS:
            assert (out / name / f"seed{s}" / "cycles.csv").exists()
        # the table cell: mean [min, max] over the seeds
        cell = f"{m['closed_loop_cost']:.4f} [{m['closed_loop_cost_min']:.4f}, {m['closed_loop_cost_max']:.4f}]"
        assert cell in md
    assert "leaf_depth" in result["explicit"] and "leaf_depth" not in result["exact"]
    assert "gap_vs_exact" in result["explicit"] and "gap_vs_exact" not in result["exact"]
    assert result["exact"]["runtime_actions"]["domain"] == "none"
    assert result["explicit"]["runtime_actions"] == {"infeasible": "HOLD", "out_of_domain": "CLAMP",
                                                     "domain": "box"}


def test_the_aggregate_is_the_mean_min_max_and_sum_of_the_seeds(comparison):
    _, result = comparison
    for name in ("explicit", "exact"):
        m, per = result[name], result[name]["per_seed"]
        for key in ("closed_loop_cost", "closed_loop_cost_after_startup", "valve_switches", "supply_air_g"):
            vals = [p[key] for p in per]
            assert m[key] == pytest.approx(np.mean(vals), rel=1e-12)
            assert m[f"{key}_min"] == min(vals) and m[f"{key}_max"] == max(vals)
        assert m["supply_air_g"] == pytest.approx(1e3 * m["air_supply_kg"])
        assert m["constraint_violations"] == sum(p["constraint_violations"] for p in per)
        assert m["max_position_m"] == max(p["max_position_m"] for p in per)
        fm = [p["first_move_vs_exact"] for p in per]
        assert m["first_move_vs_exact"]["first_move_compared_samples"] == sum(
            f["first_move_compared_samples"] for f in fm)
    g = result["explicit"]["gap_vs_exact"]
    assert g["closed_loop_cost"]["diff"] == pytest.approx(result["explicit"]["closed_loop_cost"]
                                                         - result["exact"]["closed_loop_cost"])
    per_seed_rel = [(a["closed_loop_cost"] - b["closed_loop_cost"]) / b["closed_loop_cost"]
                    for a, b in zip(result["explicit"]["per_seed"], result["exact"]["per_seed"])]
    assert g["closed_loop_cost_rel_per_seed"] == pytest.approx(per_seed_rel)
    assert g["seeds_better_than_exact"] == sum(r < 0 for r in per_seed_rel)
    # the seeds are different noise: the measured positions differ between the seeds' records
    a, _ = _records(comparison[0], "exact", 0)
    b, _ = _records(comparison[0], "exact", 1)
    assert not np.array_equal(a["y"], b["y"])


def test_closed_loop_cost_is_recomputed_from_the_cycle_record(comparison):
    out, result = comparison
    with open(CONFIG, "rb") as fh:
        cfg = tomllib.load(fh)
    prm = ClutchParams.from_mapping(cfg["plant"])
    a = prm.as_array()
    Q, R = cfg["problem"]["Q"], cfg["problem"]["R"]
    for name in ("explicit", "exact"):
        for s, per in zip(SEEDS, result[name]["per_seed"]):
            cycles, _ = _records(out, name, s)
            J = J_after = 0.0
            n = 0
            for t, y, r, p_a, u in zip(cycles["t"], cycles["y"], cycles["r"], cycles["p_A"], cycles["u"]):
                if not (np.isfinite(y) and np.isfinite(r) and np.isfinite(p_a) and r > 0):
                    continue
                w = valve_flow(p_a, int(u), a) if int(u) in (VENT, FILL) else 0.0
                stage = Q * ((y - r) / r) ** 2 + R * (w / prm.w_span) ** 2
                J += stage
                J_after += stage if t >= 0.1 - 1e-9 else 0.0
                n += 1
            # the cost is of the *measured* y and p_A, not of the predicted state the controller saw
            assert np.isfinite(cycles["y_pred"][cycles["mode"] == MODE_RUN]).all()
            assert n == per["closed_loop_cost_samples"] >= 40
            assert per["closed_loop_cost"] == pytest.approx(J, rel=1e-12)
            assert per["closed_loop_cost_after_startup"] == pytest.approx(J_after, rel=1e-12)
            assert 0 < J_after < J


def test_first_move_difference_is_recomputed_with_the_exact_solver(comparison):
    from partition_tools.problems import load_problem
    from partition_tools.solver import solve_points

    out, result = comparison
    problem = load_problem(CONFIG)
    for name in ("explicit", "exact"):
        cycles, _ = _records(out, name)
        run = np.flatnonzero(np.isin(cycles["mode"], (MODE_RUN, MODE_INFEASIBLE)))
        X = _controller_states(cycles, run)      # the state each decision was taken at
        sol = solve_points(problem, X)
        u = cycles["u"][run]
        feasible = sol.feasible
        diff = np.count_nonzero(feasible & (u != sol.U[:, 0]))
        fm = result[name]["per_seed"][0]["first_move_vs_exact"]
        assert fm["first_move_compared_samples"] == int(feasible.sum()) > 0
        assert fm["exact_infeasible_samples"] == int((~feasible).sum())
        assert fm["first_move_diff_samples"] == diff
        assert fm["first_move_diff_fraction"] == pytest.approx(diff / feasible.sum())
    # the exact controller's own record reproduces its decisions exactly (at the predicted states)
    assert result["exact"]["first_move_vs_exact"]["first_move_diff_samples"] == 0
    assert result["exact"]["first_move_vs_exact"]["first_move_compared_samples"] > 60


def test_truth_metrics_are_recomputed_from_the_plant_recording(comparison):
    out, result = comparison
    for name in ("explicit", "exact"):
        cycles, truth = _records(out, name)
        per = result[name]["per_seed"][0]
        t, w, ua = truth["t"], truth["w_v"], truth["u_applied"]
        fill = ua[:-1] == FILL
        supply = float(np.sum(w[:-1][fill] * np.diff(t)[fill]))
        assert per["air_supply_kg"] == pytest.approx(supply, rel=1e-12)
        if name == "exact":
            assert supply > 0  # the step up needs air
        y = truth["y"]
        assert per["constraint_violations"] == int(np.count_nonzero((y < 0.0) | (y > 0.025))) == 0
        assert per["time_above_y_max_s"] == per["time_below_y_min_s"] == 0.0
        assert per["max_position_m"] == float(np.max(y))
        err = (cycles["r"] - cycles["y"])[cycles["trigger"] == 1]
        assert per["tracking_rms_m"] == pytest.approx(np.sqrt(np.mean(err ** 2)), rel=1e-12)
        steps = result[name]["steps"]
        assert len(steps) == 1 and steps[0]["kind"] == "step"
        assert steps[0]["r_to_m"] == pytest.approx(0.008, abs=1e-5)


def test_reference_moves_and_settling_from_a_synthetic_record():
    t = np.round(np.arange(0, 101) * 0.01, 10)
    r = np.where(t < 0.2, 0.002, 0.010)
    r = np.where((t >= 0.6) & (t < 0.8), 0.010 - (t - 0.6) * 0.025, r)  # ramp 10 -> 5 mm
    r = np.where(t >= 0.8, 0.005, r)
    assert reference_moves(r) == [(20, 20), (61, 80)]
    y = np.where(t < 0.25, 0.002, 0.0103)  # jumps at 0.25 s to 10.3 mm and stays there
    y = np.where(t >= 0.6, r, y)  # then follows the ramp exactly
    s = step_metrics({"t": t, "r": r, "y": y})
    assert [m["kind"] for m in s] == ["step", "ramp"]
    assert s[0]["band_m"] == pytest.approx(4e-4)  # max(5% of 8 mm, 0.2 mm)
    assert s[0]["overshoot_m"] == pytest.approx(3e-4)
    assert s[0]["overshoot_pct"] == pytest.approx(3.75)
    assert s[0]["settling_time_s"] == pytest.approx(0.05)
    assert s[1]["overshoot_m"] == 0.0
    # band max(5% of 5 mm, 0.2 mm) = 0.25 mm: entered when r <= 5.25 mm at 0.79 s, 0.18 s after the start
    assert s[1]["settling_time_s"] == pytest.approx(0.18)
    y_bad = y.copy()
    y_bad[t >= 0.95] = 0.006  # leaves the band again before the end: not settled
    assert step_metrics({"t": t, "r": r, "y": y_bad})[1]["settling_time_s"] is None


def test_random_profile_is_seeded_and_spans_the_range():
    a, b, c = random_profile(1), random_profile(1), random_profile(2)
    assert a == b and a != c
    assert resolve_profile("random", seed=1) == a == resolve_profile("random:1")
    vals = np.array(a.values)
    assert vals.min() >= 0.001 and vals.max() <= 0.023
    assert a.duration == 4.0 and a.steps  # has steps
    assert len(a.times) > len(a.steps) * 2  # and ramps


def test_seed_lists():
    from hil.compare import parse_seeds, resolve_seeds
    from hil.errors import HilConfigError

    assert resolve_seeds() == [0, 1, 2, 3, 4] and resolve_seeds(3) == [0, 1, 2]
    assert resolve_seeds(5, [4, 2]) == [4, 2] and resolve_seeds(5, 7) == [7]
    assert parse_seeds("0, 1,2") == [0, 1, 2]
    for bad, needle in (("0,x", "comma-separated integers"), ("1,1", "given twice"), ("-1", ">= 0"),
                        ("", "empty")):
        with pytest.raises(HilConfigError, match=needle):
            parse_seeds(bad)
    with pytest.raises(HilConfigError, match="noise seeds"):
        resolve_seeds(0)


def test_a_tree_is_required_by_the_controllers_whose_class_says_so(tmp_path):
    from hil.errors import HilConfigError

    missing = tmp_path / "no-tree.npz"
    with pytest.raises(HilConfigError, match="the explicit controller needs one"):
        run_compare(PROFILE, ["relay", "explicit"], out_dir=tmp_path / "a", tree=missing, problem=CONFIG,
                    plant_seeds=[0], gap=False, plot=False)
    table = run_compare(PROFILE, ["relay"], out_dir=tmp_path / "b", tree=missing, problem=CONFIG, duration=0.1,
                        plant_seeds=[0], gap=False, plot=False)
    assert table["relay"]["cycles"] == 11 and "open_loop_suboptimality" not in table["relay"]


def test_noise_seed_default_is_one_constant_and_cli_start_stays_light():
    """``--noise-seeds``' default comes from hil.report (light), not from hil.compare (numba)."""
    import subprocess
    import sys

    import hil.compare
    import hil.report

    assert hil.compare.DEFAULT_NOISE_SEEDS is hil.report.DEFAULT_NOISE_SEEDS
    code = ("import sys, hil.cli; hil.cli.build_parser(); "
            "print('hil.compare' in sys.modules, 'partition_tools' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]
    help_text = subprocess.run([sys.executable, "-m", "hil", "compare", "--help"], capture_output=True, text=True,
                               check=True).stdout
    assert f"(default: {hil.report.DEFAULT_NOISE_SEEDS})" in " ".join(help_text.split())
