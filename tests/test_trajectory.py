"""The trajectory preview (``[problem] preview = "trajectory"``, issue 20): the reference at every
stage of the horizon, carried by the CAN FD frame ``ClutchTrajectory``.

What a user relies on: the problem charges stage k against r(t + k Ts) (with a linear trajectory it
*is* the linear preview problem, bit for bit); the loop gives the controller x~ = [e, v, p_A, r,
dr_1..dr_N] from the frame and falls back to the constant reference (counted, fault bit) when the
frame is missing, stale, implausible or of another step; the linear tree serves as the trajectory
problem's partition (its reduction); the relay tracks the trajectory at its lead.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from dbc.codec import BadFrameType, DecodedFrame, Fault, FrameDecoder, FrameEncoder
from partition_tools.problems import load_problem
from partition_tools.refined_controller import RefinedController
from partition_tools.solver import solve_points
from runtime.artifact import load_tree
from runtime.config import RuntimeConfig, load_problem_config, parameter_names, preview_shape
from runtime.contract import TRAJECTORY_MESSAGE
from runtime.controllers import ControllerContext
from runtime.cyclelog import controller_state
from runtime.errors import ArtifactMismatch, ControllerError, RuntimeConfigError
from runtime.loop import ControlLoop
from runtime.relay import RelayController
from runtime.state import FrameStore, TrajectoryInput
from support import HOLD, ROOT, SHIPPED_TREE, TS, FixedController, ScriptedNode, virtual_bus

TRAJECTORY_CONFIG = ROOT / "configs" / "clutch-trajectory.toml"
LINEAR_CONFIG = ROOT / "configs" / "clutch-preview.toml"
PREVIEW_TREE = ROOT / "trees" / "clutch-preview.npz"
CONFIG = RuntimeConfig().replace(plausibility__stuck_cycles=50)
N = 10


@pytest.fixture(scope="module")
def trajectory():
    return load_problem_config(TRAJECTORY_CONFIG)


def _path(r0: float, k0: int = 0) -> dict:
    """Trajectory signals: a ramp of 0.5 mm per step from r0 (k0 steps in)."""
    return {"TrajectoryStep": TS, **{f"Reference{k}": r0 + 0.0005 * (k + k0) for k in range(1, N + 1)}}


# --- the problem ------------------------------------------------------------------

def test_a_linear_trajectory_is_the_linear_preview_problem_bit_for_bit():
    lin, traj = load_problem(LINEAR_CONFIG), load_problem(TRAJECTORY_CONFIG)
    assert traj.param_names == parameter_names("trajectory", N) and traj.n_params == 4 + N
    X = lin.random_points(40, 3)
    phi = np.array(preview_shape("linear", 4, N)[1:])
    XT = np.column_stack([X[:, :4], X[:, 4:5] * phi[None, :]])
    a, b = solve_points(lin, X), solve_points(traj, XT)
    np.testing.assert_array_equal(a.U, b.U)
    np.testing.assert_array_equal(a.feasible, b.feasible)
    assert np.array_equal(a.V[a.feasible], b.V[b.feasible]) and a.feasible.sum() > 10


def test_a_step_seen_later_costs_what_its_timing_says():
    """A step 8 samples ahead is charged from stage 8 on: holding now costs less than with the
    step believed at stage 1."""
    traj = load_problem(TRAJECTORY_CONFIG)
    x = np.zeros((2, 4 + N))
    x[:, :4] = [0.0, 0.0, 3.5e5, 0.012]
    x[0, 4 + 7:] = -0.008        # r_k = 4 mm from k = 8 on
    x[1, 4:] = -0.008            # from k = 1 on
    sol = solve_points(traj, x)
    assert sol.feasible.all() and sol.V[0] < sol.V[1]


@pytest.mark.parametrize("key, value, text", [
    ("preview_samples", 4, "previews every stage of the horizon"),
    ("box_lo", [-0.005, -0.05, 101300.0, 0.0001], "expected 5 entries"),
])
def test_bad_trajectory_configs_are_located(tmp_path, key, value, text):
    import tomllib

    cfg = tomllib.loads(TRAJECTORY_CONFIG.read_text())
    cfg["problem"][key] = value
    path = tmp_path / "bad.toml"
    lines = []
    for table, body in cfg.items():
        lines.append(f"[{table}]")
        for k, v in body.items():
            lines.append(f"{k} = {v!r}".replace("'", '"') if not isinstance(v, dict) else f"{k} = {{}}")
    path.write_text("\n".join(lines).replace("True", "true").replace("False", "false") + "\n")
    from partition_tools.errors import PartitionConfigError
    with pytest.raises((RuntimeConfigError, PartitionConfigError), match=text):
        if key == "preview_samples":
            load_problem_config(path)
        load_problem(path)


# --- the frame and its supervision --------------------------------------------------

def test_the_trajectory_frame_is_can_fd_and_a_classical_one_is_rejected():
    msg = FrameEncoder().encode(TRAJECTORY_MESSAGE, _path(0.010))
    assert msg.is_fd and msg.dlc == 20
    dec = FrameDecoder()
    frame = dec.decode(msg)
    assert frame.signals["Reference10"] == pytest.approx(0.015, abs=1e-6)
    msg.is_fd = False
    with pytest.raises(BadFrameType):
        dec.decode(msg)
    assert dec.rejections["classical_frame"] == 1


def test_trajectory_input_reasons():
    store, pre = FrameStore(), TrajectoryInput(TS, N, 1, 0.5)
    assert pre.value(store, 0.0, 0.01) == ((0.01,) * N, True)                  # missing
    store.put(DecodedFrame(TRAJECTORY_MESSAGE, _path(0.010), 0.0, 0, 0), 0.0)
    values, fell_back = pre.value(store, 0.0, 0.01)
    assert not fell_back and values[0] == pytest.approx(0.0105) and values[-1] == pytest.approx(0.015)
    assert pre.value(store, 0.03, 0.01) == ((0.01,) * N, True)                 # 30 ms old > 15 ms
    store.put(DecodedFrame(TRAJECTORY_MESSAGE, {**_path(0.010), "TrajectoryStep": 0.02}, 0.04, 1, 0), 0.04)
    assert pre.value(store, 0.04, 0.01)[1]                                     # another step
    store.put(DecodedFrame(TRAJECTORY_MESSAGE, {**_path(0.010), "Reference3": math.nan}, 0.05, 2, 0), 0.05)
    assert pre.value(store, 0.05, 0.01)[1]                                     # implausible
    assert dict(pre.fallbacks) == {"missing": 1, "stale": 1, "horizon": 1, "implausible": 1}
    with pytest.raises(ValueError, match="carries 10 instants"):
        TrajectoryInput(TS, 12, 1, 0.5)


def test_the_loop_gives_the_trajectory_and_falls_back_when_it_stops(channel, trajectory):
    ctrl = FixedController(HOLD, predicts_delay=False)
    loop = ControlLoop(virtual_bus(channel), ctrl, trajectory, CONFIG)
    node = ScriptedNode(virtual_bus(channel))
    rows = []
    for k in range(8):
        if k < 4:
            node.send(TRAJECTORY_MESSAGE, _path(0.010, k))
        node.sample(0.010 + 1e-6 * (k % 2), 0.010)
        rows.append(loop.service(k * TS))
    node.collect()
    assert [len(x) for x in ctrl.seen] == [4 + N] * 8
    assert ctrl.seen[2][4] == pytest.approx(0.0005 * 3, abs=2e-6)              # r_1 - r at sample 2
    fell = [bool(row.faults & Fault.PREVIEW_FALLBACK) for row in rows]
    assert fell == [False] * 5 + [True] * 3                                    # one frame may be missed
    assert all(x[4:] == [0.0] * N for x in ctrl.seen[5:])                      # r_k = r: the constant reference
    assert loop.counters.preview_fallback_cycles == 3
    assert loop.summary()["preview"]["fallbacks"]["stale"] == 3
    record = {name: np.array([getattr(r, name) for r in rows]) for name in rows[0]._fields}
    np.testing.assert_allclose(controller_state(record)[:, 4:], np.array(ctrl.seen)[:, 4:], atol=1e-9)
    loop.close()


# --- the partition, the refined controller and the relay ------------------------------------

def test_the_linear_tree_is_the_trajectory_problems_partition(trajectory):
    tree = load_tree(PREVIEW_TREE, trajectory)
    assert tree.n_dim == 5
    with pytest.raises(ArtifactMismatch, match="linear"):
        load_tree(SHIPPED_TREE, trajectory)


def test_refined_on_a_trajectory_reduces_for_the_lookups(trajectory):
    tree = load_tree(PREVIEW_TREE, trajectory)
    c = RefinedController.from_config(ControllerContext(problem=trajectory, tree=tree,
                                                        options={"constant_tree": str(SHIPPED_TREE)}))
    assert c.domain is None and c.trajectory
    x = [0.0, 0.0, 3.9e5, 0.020] + [0.0] * 6 + [-0.012] * 4           # a step down 7 samples ahead
    assert c.reduce(x) == x[:4] + [0.0]                                # dr_4 = 0: the constant tree decides
    K = c.candidates(x)
    assert len(K) > N                                                  # the delayed starts are there
    d = c.decide(x)
    assert d.feasible and d.u == c.last_sequence[0]
    with pytest.raises(ControllerError, match="is not the tree's"):
        RefinedController(c.explicit, load_problem(ROOT / "configs" / "clutch.toml"))


def test_the_relay_tracks_the_trajectory_at_its_lead():
    relay = RelayController({"preview_span": 0.0}, preview_horizon=N * TS)     # lead 0.02 s on the path
    path = [0.001 * k for k in range(1, N + 1)]
    assert relay.trajectory_reference(0.010, path) == pytest.approx(0.012)
    assert relay.trajectory_reference(0.010, [0.0] * 2 + [0.004] * 8) == pytest.approx(0.010)  # not yet
    spanned = RelayController(preview_horizon=N * TS)            # the default: lead 0.02 s, span 0.04 s
    assert spanned.trajectory_reference(0.010, [0.0] * 3 + [0.004] * 7) == pytest.approx(0.012)  # r + dr_4 / 2
    assert relay.trajectory_reference(0.010, [math.nan] * N) == 0.010
    with pytest.raises(RuntimeConfigError, match="preview_span"):
        RelayController({"preview_span": -1.0})


def test_the_c_core_refuses_a_trajectory_preview():
    import sys
    sys.path.insert(0, str(ROOT / "ecu"))
    import qempc_gen_core

    with pytest.raises(ValueError, match="no trajectory preview"):
        qempc_gen_core.load_setup(PREVIEW_TREE, TRAJECTORY_CONFIG, None)


def test_a_trajectory_run_refuses_a_bus_log_that_cannot_hold_can_fd(tmp_path):
    from hil.errors import HilConfigError
    from hil.run import RunOptions, run_hil

    with pytest.raises(HilConfigError, match="cannot log the CAN FD frames of ClutchTrajectory"):
        run_hil(RunOptions(profile="clutch-typical", out_dir=tmp_path, problem=TRAJECTORY_CONFIG,
                           controller="relay", duration=0.05, bus_log="bus.trc", plot=False))
