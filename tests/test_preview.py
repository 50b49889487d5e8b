"""The reference preview (issue 20, first slice): ``ClutchPreview`` on the bus, ``[problem] preview``,
dr = r_N - r in x~ = [e, v, p_A, r, dr] and the fallback to r_N = r (dr = 0).

The loop runs on python-can's virtual bus against the scripted node of ``support`` and is
serviced with explicit times, so every test is deterministic.
"""
from __future__ import annotations

import math
from pathlib import Path

import can
import pytest

import dbc
from dbc.codec import DecodedFrame, EncodeError, Fault, FrameDecoder, FrameEncoder
from hil.errors import HilConfigError
from hil.player import ReferencePlayer
from hil.profiles import BUILTIN
from runtime.config import (RuntimeConfig, load_problem_config, parameter_names, read_preview,
                            runtime_config_from_mapping)
from runtime.contract import PREVIEW, REFERENCE
from runtime.controllers import ExplicitController
from runtime.errors import RuntimeConfigError
from runtime.loop import ControlLoop
from runtime.state import FrameStore, PreviewInput
from support import (CLUTCH_TOML, FILL, HOLD, TS, FixedController, ScriptedNode, preview_problem, tiny_preview_tree,
                     tiny_tree, virtual_bus)

#: positions repeat in these scripts: the stuck-sensor check would fire (tested elsewhere)
CONFIG = RuntimeConfig().replace(plausibility__stuck_cycles=50)
HORIZON = 0.1   # N x Ts of configs/clutch.toml


def make(channel: str, problem, controller=None, config=CONFIG):
    loop = ControlLoop(virtual_bus(channel), controller or FixedController(HOLD, predicts_delay=False), problem, config)
    return loop, ScriptedNode(virtual_bus(channel))


def step(loop, node, k: int, r: float = 0.010, r_n: float | None = None, horizon: float = HORIZON,
         y: float = 0.010):
    """Sample k (the preview unless ``r_n`` is None, then reference and sensors) and its cycle."""
    if r_n is not None:
        node.send(PREVIEW, {"ReferenceAhead": r_n, "PreviewHorizon": horizon})
    node.sample(y + 1e-6 * (k % 2), r)
    return loop.service(k * TS)


# --- the contract -----------------------------------------------------------------

def test_preview_frame_round_trip_through_the_codec():
    msg = dbc.message(PREVIEW)
    assert (msg.frame_id, dbc.cycle_time(PREVIEW), dbc.max_delta_counter(PREVIEW)) == (0x121, 0.01, 2)
    ahead, ref = msg.get_signal_by_name("ReferenceAhead"), dbc.message(REFERENCE).get_signal_by_name("Reference")
    assert (ahead.scale, ahead.offset, ahead.minimum, ahead.maximum, ahead.unit) == (
        ref.scale, ref.offset, ref.minimum, ref.maximum, "m")
    enc, dec = FrameEncoder(), FrameDecoder()
    for counter, (r_n, h) in enumerate([(0.0123, 0.1), (-0.004, 0.01), (0.049, 2.55)]):
        f = dec.decode(enc.encode(PREVIEW, {"ReferenceAhead": r_n, "PreviewHorizon": h}))
        assert f.name == PREVIEW and f.counter == counter and f.lost == 0
        assert f.signals["ReferenceAhead"] == pytest.approx(r_n, abs=5e-7)
        assert f.signals["PreviewHorizon"] == pytest.approx(h, abs=5e-3)
    with pytest.raises(EncodeError, match="PreviewHorizon"):
        enc.encode(PREVIEW, {"ReferenceAhead": 0.01, "PreviewHorizon": 2.6})
    assert int(Fault.PREVIEW_FALLBACK) == 1 << 13


# --- the problem file ------------------------------------------------------------

def _problem_file(tmp_path: Path, preview: str | None, box_entries: int = 5) -> Path:
    text = CLUTCH_TOML.read_text()
    lo, hi = "box_lo = [-0.005, -0.05, 101300.0, 0.0001]", "box_hi = [0.005, 0.15, 950000.0, 0.024]"
    assert lo in text and hi in text
    if box_entries == 5:
        text = text.replace(lo, lo[:-1] + ", -0.0239]").replace(hi, hi[:-1] + ", 0.0239]")
    if preview is not None:
        text = text.replace("horizon = 10", f'horizon = 10\npreview = "{preview}"')
    path = tmp_path / "clutch.toml"
    path.write_text(text)
    return path


def test_problem_preview_key(tmp_path):
    shipped = load_problem_config(CLUTCH_TOML)
    assert (shipped.preview, shipped.has_preview, len(shipped.box_lo)) == ("none", False, 4)
    assert shipped.preview_horizon == pytest.approx(HORIZON)
    prob = load_problem_config(_problem_file(tmp_path, "linear"))
    assert (prob.preview, prob.has_preview, prob.horizon, prob.preview_samples) == ("linear", True, 10, 10)
    assert prob.preview_horizon == pytest.approx(HORIZON)       # L = N by default
    assert (prob.box_lo[4], prob.box_hi[4]) == (-0.0239, 0.0239)
    assert prob.problem_hash() != shipped.problem_hash()
    assert parameter_names("linear") == ("e", "v", "p_A", "r", "dr")
    text = _problem_file(tmp_path, "step").read_text().replace('preview = "step"', 'preview = "step"\npreview_samples = 3')
    (tmp_path / "l3.toml").write_text(text)
    prob3 = load_problem_config(tmp_path / "l3.toml")
    assert (prob3.preview, prob3.preview_samples) == ("step", 3) and prob3.preview_horizon == pytest.approx(0.03)
    with pytest.raises(RuntimeConfigError, match="box_lo"):
        load_problem_config(_problem_file(tmp_path, "linear", box_entries=4))
    with pytest.raises(RuntimeConfigError, match=r"preview: expected one of none, linear, step, trajectory, got 'cubic'"):
        load_problem_config(_problem_file(tmp_path, "cubic"))


def test_read_preview_default_and_watchdog_key():
    from qempc.tomlconf import Table

    assert read_preview(Table({}, "problem", "<t>", RuntimeConfigError)) == "none"
    assert RuntimeConfig().watchdog.timeouts["ClutchPreview"] == 1
    cfg = runtime_config_from_mapping({"watchdog": {"ClutchPreview": 0}})
    assert cfg.watchdog.timeouts["ClutchPreview"] == 0


# --- the loop ---------------------------------------------------------------------

def test_preview_problem_gets_r_n_from_the_frame(channel, problem):
    ctrl = FixedController(HOLD, predicts_delay=False)
    loop, node = make(channel, preview_problem(problem), ctrl)
    rows = [step(loop, node, k, r=0.010, r_n=0.004 + 0.001 * k) for k in range(4)]
    assert [len(x) for x in ctrl.seen] == [5] * 4
    assert [x[3] + x[4] for x in ctrl.seen] == pytest.approx([0.004, 0.005, 0.006, 0.007], abs=1e-6)
    assert [x[3] for x in ctrl.seen] == pytest.approx([0.010] * 4, abs=1e-6)
    assert all(not row.faults & Fault.PREVIEW_FALLBACK for row in rows)
    s = loop.summary()
    assert s["counters"]["preview_fallback_cycles"] == 0 and s["preview"]["previewed_cycles"] == 4
    assert (s["e2e"][PREVIEW]["initial"], s["e2e"][PREVIEW]["ok"]) == (1, 3)
    loop.close()


def test_tree_with_a_preview_axis_follows_r_n(channel, problem):
    prob = preview_problem(problem)
    loop, node = make(channel, prob, ExplicitController(tiny_preview_tree(prob, dr_split=0.005)))
    for k in range(3):                                    # settling cycles (failsafe HOLD)
        step(loop, node, k, r_n=0.010)
    rows = [step(loop, node, 3, r_n=0.010), step(loop, node, 4, r_n=0.020), step(loop, node, 5, r_n=0.010)]
    node.collect()
    assert [row.u for row in rows] == [HOLD, FILL, HOLD]  # e = 0: only dr above the split fills
    loop.close()


@pytest.mark.parametrize("missed, first_fallback", [(1, 6), (0, 5)])
def test_silenced_preview_falls_back_to_r(channel, problem, missed, first_fallback):
    """Frames stop after sample 4: the first cycle whose preview is older than
    (missed + grace) x 10 ms uses r_N = r, with the fault bit, counted."""
    ctrl = FixedController(HOLD, predicts_delay=False)
    cfg = CONFIG.replace(watchdog__timeouts={**CONFIG.watchdog.timeouts, "ClutchPreview": missed})
    loop, node = make(channel, preview_problem(problem), ctrl, cfg)
    rows = [step(loop, node, k, r=0.012, r_n=0.020 if k < 5 else None) for k in range(10)]
    node.collect()
    r_n = [x[3] + x[4] for x in ctrl.seen]
    assert r_n[:first_fallback] == pytest.approx([0.020] * first_fallback, abs=1e-6)
    assert r_n[first_fallback:] == pytest.approx([0.012] * (10 - first_fallback), abs=1e-6)
    bits = [bool(row.faults & Fault.PREVIEW_FALLBACK) for row in rows]
    assert bits == [k >= first_fallback for k in range(10)]
    assert all(row.mode == 1 for row in rows[3:])         # a fallback is no failsafe
    assert loop.counters.preview_fallback_cycles == 10 - first_fallback
    assert loop.summary()["preview"]["fallbacks"]["stale"] == 10 - first_fallback
    status_bits = [s["FaultBits"] for t, s in node.tagged_status]
    assert sum(bool(b & Fault.PREVIEW_FALLBACK) for b in status_bits) == 2 * (10 - first_fallback)
    # the preview comes back: used again in the same cycle (counter delta allowed by NO_NEW_DATA)
    step(loop, node, 10, r=0.012, r_n=0.021)
    assert ctrl.seen[-1][3] + ctrl.seen[-1][4] == pytest.approx(0.021, abs=1e-6)
    loop.close()


def test_preview_of_another_horizon_is_refused(channel, problem):
    ctrl = FixedController(HOLD, predicts_delay=False)
    loop, node = make(channel, preview_problem(problem), ctrl)
    rows = [step(loop, node, k, r=0.008, r_n=0.020, horizon=0.2) for k in range(3)]
    rows.append(step(loop, node, 3, r=0.008, r_n=0.020, horizon=0.1))
    assert [x[4] for x in ctrl.seen] == pytest.approx([0.0, 0.0, 0.0, 0.012], abs=1e-6)
    assert [bool(r.faults & Fault.PREVIEW_FALLBACK) for r in rows] == [True, True, True, False]
    assert loop.summary()["preview"]["fallbacks"] == {"missing": 0, "stale": 0, "implausible": 0, "horizon": 3}
    assert loop.counters.preview_fallback_cycles == 3
    loop.close()


def test_missing_preview_from_the_start_is_counted(channel, problem):
    ctrl = FixedController(HOLD, predicts_delay=False)
    loop, node = make(channel, preview_problem(problem), ctrl)
    rows = [step(loop, node, k, r=0.011) for k in range(3)]
    assert [x[4] for x in ctrl.seen] == [0.0] * 3   # r_N = r: dr = 0
    assert all(row.faults & Fault.PREVIEW_FALLBACK for row in rows)
    assert loop.summary()["preview"]["fallbacks"]["missing"] == 3
    loop.close()


def test_implausible_preview_falls_back():
    store = FrameStore()
    pre = PreviewInput(HORIZON, 1, 0.5)
    store.put(DecodedFrame(PREVIEW, {"ReferenceAhead": math.nan, "PreviewHorizon": HORIZON}, 0.0, 0, 0), 0.0)
    assert pre.value(store, 0.0, 0.01) == (0.01, True)
    store.put(DecodedFrame(PREVIEW, {"ReferenceAhead": 0.02, "PreviewHorizon": HORIZON}, 0.01, 1, 0), 0.01)
    assert pre.value(store, 0.02, 0.01) == (0.02, False)
    assert pre.value(store, 0.04, 0.01) == (0.01, True)    # 30 ms old > 15 ms
    assert dict(pre.fallbacks) == {"implausible": 1, "stale": 1} and pre.previewed == 1


def test_preview_off_loop_ignores_the_frame(channel, problem):
    ctrl = FixedController(HOLD, predicts_delay=False)
    loop, node = make(channel, problem, ctrl)
    rows = [step(loop, node, k, r=0.010, r_n=0.020) for k in range(4)]
    bad = bytearray(FrameEncoder().encode(PREVIEW, {"ReferenceAhead": 0.02, "PreviewHorizon": 0.1}).data)
    bad[0] ^= 0xFF                                         # a bad CRC: not even decoded
    node.bus.send(can.Message(arbitration_id=dbc.message(PREVIEW).frame_id, is_extended_id=False, data=bad))
    node.sample(0.010, 0.010)
    rows.append(loop.service(4 * TS))
    assert [len(x) for x in ctrl.seen] == [4] * 5
    assert all(row.faults == 0 for row in rows[1:])
    s = loop.summary()
    assert s["preview"] is None and s["counters"]["preview_fallback_cycles"] == 0
    assert PREVIEW not in s["e2e"] and loop.decoder.rejections == {} and loop.store.get(PREVIEW) is None
    loop.close()


def test_preview_problem_needs_a_tree_with_r_n(channel, problem):
    with pytest.raises(RuntimeConfigError, match=r"x~ = \[e, v, p_A, r, dr\].*4 entries"):
        make(channel, preview_problem(problem), ExplicitController(tiny_tree()))


# --- the reference player ---------------------------------------------------------

def test_player_sends_the_preview_after_the_reference(channel):
    tcu, ctrl_bus = virtual_bus(channel), virtual_bus(channel)
    player = ReferencePlayer(tcu, BUILTIN["steps"])
    dec = FrameDecoder()
    for t in (0.40, 3.95):
        assert player.publish(t) is not None
        frames = [dec.decode(ctrl_bus.recv(timeout=1.0)) for _ in range(2)]
        assert [f.name for f in frames] == [REFERENCE, PREVIEW]
        assert frames[1].signals["PreviewHorizon"] == pytest.approx(HORIZON)
        assert frames[1].signals["ReferenceAhead"] == pytest.approx(BUILTIN["steps"].value(t + HORIZON), abs=1e-6)
    assert frames[1].signals["ReferenceAhead"] == pytest.approx(0.001, abs=1e-6)   # beyond the end: last value
    assert (player.sent, player.preview_sent) == (2, 2)
    quiet = ReferencePlayer(virtual_bus(channel), BUILTIN["steps"], preview_horizon=None)
    quiet.publish(0.0)
    assert (quiet.sent, quiet.preview_sent) == (1, 0)
    with pytest.raises(HilConfigError, match="preview horizon 3.0 s"):
        ReferencePlayer(tcu, BUILTIN["steps"], preview_horizon=3.0)
