"""The control loop on python-can's virtual bus against a scripted sensor node.

The scripted node sends the frames a plant and a TCU would (through the DBC
codec) and reads back what the loop sends; the loop is serviced with explicit
times (``ControlLoop.service``), so the tests are deterministic and never
depend on wall-clock timing.
"""
from __future__ import annotations

import threading

import can
import numpy as np
import pytest

from dbc.codec import Fault
from runtime.config import RuntimeConfig
from runtime.controllers import ExplicitController
from runtime.cyclelog import CycleLog, load_cycle_record
from runtime.loop import ControlLoop
from runtime.watchdog import COUNTER_REASONS
from runtime.contract import Mode
from support import (FixedController, make_loop, CLUTCH_TOML, FILL, HOLD, P_HOLD, TS, VENT, ScriptedNode as Node, tiny_tree,
                     virtual_bus as vbus)





#: the scripted samples of these tests repeat positions while FILL is commanded; the stuck-sensor
#: check with its default (2 samples) is tested in tests/test_runtime_safety.py
#: the scripted node's positions and pressures are not one piston's: no cross-check through the model
LOOP_CONFIG = RuntimeConfig().replace(plausibility__stuck_cycles=5, plausibility__model_check=False)


def run_samples(loop, node, n, y=0.010, r=0.010, t0=0.0, dither=False, **sample_kw):
    """n triggered cycles at t0, t0 + Ts, ...; returns the rows. ``dither``: add 1 um to every
    other sample (a live sensor; a position frozen to the last bit while the valves are open
    is a stuck sensor for the plausibility check)."""
    rows = []
    for k in range(n):
        node.sample(y + (1e-6 if dither and (round(t0 / TS) + k) % 2 else 0.0), r, **sample_kw)
        rows.append(loop.service(t0 + k * TS))
    node.collect()
    return rows


def test_healthy_cycles_send_valve_and_both_status_pages(channel, problem):
    loop, node, bus = make_loop(problem, LOOP_CONFIG, channel=channel)
    rows = run_samples(loop, node, 5, y=0.006, r=0.010)    # e = +4 mm -> FILL after settling
    assert all(r is not None and r.trigger == 1 for r in rows)  # all triggered by the position frame
    # resume_cycles = 2: the first two cycles keep the failsafe valve (estimator settling, Mode INIT)
    assert node.valves == [HOLD, HOLD, FILL, FILL, FILL]
    modes = [s["Mode"] for s in node.status]
    assert len(node.status) == 2 * 5                       # pages LEAF and TIMING every cycle
    assert modes[:4] == [Mode.INIT] * 4 and modes[4:] == [Mode.RUN] * 6
    pages = [s["StatusPage"] for s in node.status]
    assert pages == [0, 1] * 5
    assert node.status[0]["FaultBits"] & Fault.ESTIMATOR_RESET   # first cycle initialises the filter
    leaf_pages = [s for s in node.status if s["StatusPage"] == 0]
    assert all(s["LeafIndex"] == rows[-1].leaf for s in leaf_pages[2:])
    loop.close()


def test_error_saturation_state_and_velocity_estimate(channel, problem):
    loop, node, bus = make_loop(problem, LOOP_CONFIG, channel=channel)
    rows = run_samples(loop, node, 4, y=0.002, r=0.020)    # r - y = 18 mm is saturated to e_sat
    e = [row.e for row in rows]
    assert e == pytest.approx([problem.e_sat] * 4)
    assert all(abs(row.v) < 0.05 for row in rows)          # at rest: the estimate stays small
    loop.close()


def test_latest_valid_frame_is_used_old_queued_frames_are_not(channel, problem):
    loop, node, bus = make_loop(problem, LOOP_CONFIG, channel=channel)
    run_samples(loop, node, 3, y=0.010, r=0.010)
    # two samples queued before the loop runs: only the newer position is used
    node.sample(0.0104, 0.010)
    node.sample(0.0102, 0.010)
    row = loop.service(3 * TS)
    assert row.y == pytest.approx(0.0102, abs=2e-6)
    assert loop.counters.superseded_position_frames == 1
    # both frames went through the filter (one step each), the reference is the latest too
    assert loop.counters.lost_position_frames == 0
    loop.close()


def test_failsafe_within_one_cycle_when_position_stops_and_recovery(channel, problem):
    loop, node, bus = make_loop(problem, LOOP_CONFIG, channel=channel)
    run_samples(loop, node, 4, y=0.006, r=0.010)
    assert node.collect()[-1] == FILL
    t = 4 * TS
    # the position frame of this sample is missing: nothing happens at t ...
    node.sample(0.006, 0.010, position=False)
    assert loop.service(t) is None
    # ... and at the deadline t + grace*Ts the watchdog sends the failsafe valve
    row = loop.service(t + 0.5 * TS)
    assert row is not None and row.trigger == 0
    assert node.collect()[-1] == HOLD
    assert row.mode == Mode.FAILSAFE and row.faults & Fault.POSITION_TIMEOUT
    assert node.status[-1]["Mode"] == Mode.FAILSAFE
    # while frames stay away, a failsafe command every Ts
    for k in range(1, 4):
        node.sample(0.006, 0.010, position=False)
        row = loop.service(t + (k + 0.5) * TS)
        assert row.mode == Mode.FAILSAFE
    n_before = len(node.collect())
    # frames return: resume_cycles (2) settling cycles, then control again
    rows = run_samples(loop, node, 4, y=0.006, r=0.010, t0=t + 4 * TS)
    assert [r.mode for r in rows] == [Mode.FAILSAFE, Mode.FAILSAFE, Mode.RUN, Mode.RUN]
    assert node.valves[n_before:] == [HOLD, HOLD, FILL, FILL]
    assert loop.watchdog.timeouts["ClutchPosition"] == 1
    assert loop.estimator.valid
    loop.close()


def test_pressure_and_reference_timeouts_go_failsafe(channel, problem):
    loop, node, bus = make_loop(problem, LOOP_CONFIG, channel=channel)
    run_samples(loop, node, 4, y=0.006, r=0.010)
    t = 4 * TS
    # only position frames: the pressure may miss 1 frame ([watchdog] ClutchPressure = 1), not 2
    rows = []
    for k in range(3):
        node.bus.send(node.enc.encode("ClutchReference", {"Reference": 0.010}))
        node.bus.send(node.enc.encode("ClutchPosition", {"Position": 0.006}))
        rows.append(loop.service(t + k * TS))
    assert rows[0].mode == Mode.RUN
    assert rows[1].mode == Mode.FAILSAFE and rows[1].faults & Fault.PRESSURE_TIMEOUT
    # the reference may miss 2 frames
    rows = []
    for k in range(4):
        node.bus.send(node.enc.encode("ClutchPosition", {"Position": 0.006}))
        node.bus.send(node.enc.encode("ClutchPressure", {"PressureA": P_HOLD, "PressureB": 101300.0}))
        rows.append(loop.service(t + (3 + k) * TS))
    assert [bool(r.faults & Fault.REFERENCE_TIMEOUT) for r in rows] == [False, False, True, True]
    assert rows[3].mode == Mode.FAILSAFE
    assert node.collect()[-1] == HOLD
    loop.close()


def _corrupt(msg, kind):
    data = bytearray(msg.data)
    if kind == "crc":
        data[0] ^= 0x5A
        return can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, data=data)
    if kind == "length":
        return can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, data=data[:-1])
    raise ValueError(kind)


@pytest.mark.parametrize("kind,reason,bit", [
    ("crc", "bad_crc", Fault.CRC_ERROR),
    ("length", "bad_length", Fault.CRC_ERROR),   # a bad-length frame sets its bit too (issue 22)
    ("counter", COUNTER_REASONS, Fault.COUNTER_ERROR),
])
def test_bad_position_frames_are_rejected_counted_and_lead_to_failsafe(channel, problem, kind, reason, bit):
    loop, node, bus = make_loop(problem, LOOP_CONFIG, channel=channel)
    run_samples(loop, node, 4, y=0.006, r=0.010)
    t = 4 * TS
    node.bus.send(node.enc.encode("ClutchReference", {"Reference": 0.010}))
    if kind == "counter":  # fresh data with the previous AliveCounter (valid CRC)
        node.bus.send(node.enc.encode("ClutchPosition", {"Position": 0.006}, counter=3))
    else:
        node.bus.send(_corrupt(node.enc.encode("ClutchPosition", {"Position": 0.006}), kind))
    node.bus.send(node.enc.encode("ClutchPressure", {"PressureA": P_HOLD, "PressureB": 101300.0}))
    assert loop.service(t) is None                      # a rejected frame does not trigger
    row = loop.service(t + 0.5 * TS)                     # the watchdog cycle
    reasons = reason if isinstance(reason, frozenset) else {reason}
    assert sum(n for r, n in loop.decoder.rejections.items() if r in reasons) == 1
    assert row.mode == Mode.FAILSAFE and row.faults & Fault.POSITION_TIMEOUT
    assert row.faults & bit
    assert node.collect()[-1] == HOLD
    loop.close()


def test_unknown_ids_error_frames_and_wrong_frames_are_ignored_and_counted(channel, problem):
    loop, node, bus = make_loop(problem, LOOP_CONFIG, channel=channel)
    run_samples(loop, node, 3, y=0.006, r=0.010)
    node.bus.send(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(8)))
    node.bus.send(can.Message(arbitration_id=0x1234567, is_extended_id=True, data=bytes(8)))
    node.bus.send(can.Message(arbitration_id=0x110, is_error_frame=True))
    node.bus.send(_corrupt(node.enc.encode("ClutchPressure", {"PressureA": P_HOLD, "PressureB": 101300.0}),
                           "length"))
    row = run_samples(loop, node, 1, y=0.006, r=0.010, t0=3 * TS)[0]
    assert loop.decoder.rejections["unknown_id"] == 2
    assert loop.decoder.rejections["bad_length"] == 1
    assert loop.counters.error_frames == 1
    assert row.mode == Mode.RUN                           # one bad pressure frame is tolerated
    loop.close()


def test_out_of_domain_and_infeasible_actions(channel, problem):
    # out of domain: r = 30 mm is above the box (24 mm) by more than the 5 % margin; action HOLD
    # (the reference cap, runtime.reference, is off here: it would cap r to the box)
    cfg = LOOP_CONFIG.replace(controller__out_of_domain="HOLD", reference__cap=False)
    loop, node, bus = make_loop(problem, cfg, channel=channel)
    run_samples(loop, node, 3, y=0.020, r=0.022)
    row = run_samples(loop, node, 1, y=0.020, r=0.030, t0=3 * TS)[0]
    assert row.mode == Mode.OUT_OF_DOMAIN and row.faults & Fault.OUT_OF_DOMAIN
    assert row.u == HOLD and row.clamped == 1              # action HOLD; x~ was clamped
    assert node.status[-1]["Mode"] == Mode.OUT_OF_DOMAIN
    loop.close()
    # the default CLAMP: the leaf of the clamped state (here the tiny tree's infeasible leaf,
    # r > 23.5 mm: the infeasible action HOLD), the fault bit shows the state is off the box
    loop, node, bus = make_loop(problem, LOOP_CONFIG.replace(reference__cap=False), channel=channel + "c")
    run_samples(loop, node, 3, y=0.020, r=0.022)
    row = run_samples(loop, node, 1, y=0.020, r=0.030, t0=3 * TS)[0]
    assert row.mode == Mode.INFEASIBLE and row.faults & Fault.OUT_OF_DOMAIN and row.clamped == 1
    assert row.u == HOLD and row.feasible == 0
    loop.close()
    # inside the margin (p_A = 9.6 bar > P_S): clamped into the box and controlled normally
    # (kinematic filter and no delay prediction: a static piston at 9.6 bar is inconsistent data
    # for the pressure model, and the design model would predict it flying off in 5 ms)
    cfg = LOOP_CONFIG.replace(estimator__model="kinematic")
    loop, node, bus = make_loop(problem, cfg, channel=channel + "a", predictor=None)
    rows = run_samples(loop, node, 4, y=0.006, r=0.010, p_a=9.6e5)
    assert rows[-1].mode == Mode.RUN and rows[-1].clamped == 1 and rows[-1].u == FILL
    assert rows[-1].faults & Fault.OUT_OF_DOMAIN == 0     # within the margin: no fault bit
    loop.close()
    # infeasible leaf (tiny tree: r > 23.5 mm) with the action configured to VENT
    cfg = LOOP_CONFIG.replace(controller__infeasible="VENT")
    loop, node, bus = make_loop(problem, cfg, channel=channel + "b")
    rows = run_samples(loop, node, 4, y=0.0235, r=0.0238)
    assert rows[-1].mode == Mode.INFEASIBLE and rows[-1].faults & Fault.INFEASIBLE_LEAF
    assert rows[-1].feasible == 0 and rows[-1].u == VENT
    assert node.status[-1]["Mode"] == Mode.INFEASIBLE
    loop.close()


#: a velocity far below the box X (v_lo = -0.05 m/s, margin 5 % of 0.2 m/s: -0.06 m/s), as full
#: VENT reaches in a big downward step; injected through the loop's velocity hook
V_FAR = -0.09


@pytest.mark.parametrize("action, u_want, mode_want", [
    ("CLAMP", FILL, Mode.RUN),        # the leaf at v clamped to -0.05 m/s, e = +4 mm: FILL
    ("HOLD", HOLD, Mode.OUT_OF_DOMAIN),
    ("VENT", VENT, Mode.OUT_OF_DOMAIN),
])
def test_the_explicit_controllers_off_box_action_is_the_configured_one(channel, problem, action, u_want,
                                                                       mode_want):
    cfg = LOOP_CONFIG.replace(controller__out_of_domain=action)
    loop, node, bus = make_loop(problem, cfg, channel=channel, velocity_source=lambda: V_FAR, predictor=None)
    assert loop.domain == loop.controller.domain == (problem.box_lo, problem.box_hi)
    rows = run_samples(loop, node, 4, y=0.006, r=0.010)
    row = rows[-1]
    assert row.v == V_FAR and row.e == pytest.approx(0.004)
    assert row.u == u_want and row.mode == mode_want and node.valves[-1] == u_want
    assert row.faults & Fault.OUT_OF_DOMAIN and row.clamped == 1
    if action == "CLAMP":   # exactly the tree's move at the clamped state
        assert row.u == loop.controller.decide([row.e, -0.05, row.p_A, row.r]).u
    loop.close()


def _far_outside_x(loop, node):
    """Cycles at a state far outside X in v (-0.09 m/s), p_A (9.6 bar > P_S) and r (30 mm > 24 mm)."""
    return run_samples(loop, node, 4, y=0.010, r=0.030, p_a=9.6e5)


@pytest.mark.parametrize("action", ["HOLD", "CLAMP"])
def test_an_online_controller_is_never_overridden_by_the_trees_domain(channel, problem, action):
    cfg = LOOP_CONFIG.replace(controller__out_of_domain=action, estimator__model="kinematic",
                              reference__cap=False)   # r = 30 mm reaches the controller (no cap)
    for i, u in enumerate((FILL, VENT)):
        ctrl = FixedController(u)
        assert ctrl.domain is None
        loop = ControlLoop(vbus(channel + str(i)), ctrl, problem, cfg, velocity_source=lambda: V_FAR,
                           predictor=None)
        node = Node(vbus(channel + str(i)))
        rows = _far_outside_x(loop, node)
        assert loop.domain is None and loop.builder.outside(ctrl.seen[-1]) == []
        assert ctrl.seen[-1] == [0.005, V_FAR, 9.6e5, 0.030]           # unclamped, e saturated
        assert [r.mode for r in rows[2:]] == [Mode.RUN] * 2 and [r.u for r in rows[2:]] == [u] * 2
        assert all(r.faults & Fault.OUT_OF_DOMAIN == 0 and r.clamped == 0 for r in rows)
        loop.close()
    # the relay (no domain, no prediction) likewise: its own move far outside X, Mode RUN
    from runtime.relay import RelayController

    relay = RelayController()
    loop = ControlLoop(vbus(channel + "r"), relay, problem, cfg, velocity_source=lambda: V_FAR)
    node = Node(vbus(channel + "r"))
    rows = _far_outside_x(loop, node)
    assert loop.domain is None and loop.compensation is None
    assert rows[-1].mode == Mode.RUN and rows[-1].faults & Fault.OUT_OF_DOMAIN == 0
    assert rows[-1].u == HOLD        # e_lead = 5 mm + 0.9 mm > band, but p_A >= p_fill_max: HOLD
    loop.close()


def test_the_exact_controller_gets_its_own_move_far_outside_x(channel, problem):
    pytest.importorskip("partition_tools.exact_controller")
    from partition_tools.solver import solve_points
    from runtime.controllers import controller_class

    ctrl = controller_class("exact")(problem=CLUTCH_TOML)
    assert ctrl.domain is None and ctrl.predicts_delay
    cfg = LOOP_CONFIG.replace(controller__out_of_domain="HOLD")
    loop = ControlLoop(vbus(channel), ctrl, problem, cfg, velocity_source=lambda: V_FAR, predictor=None)
    node = Node(vbus(channel))
    rows = run_samples(loop, node, 4, y=0.010, r=0.010)
    for row in rows[2:]:
        x = np.array([[row.e, row.v, row.p_A, row.r]])
        assert row.v == V_FAR and row.mode == Mode.RUN and row.faults & Fault.OUT_OF_DOMAIN == 0
        sol = solve_points(ctrl.problem, x)
        assert sol.feasible[0] and row.u == int(sol.U[0, 0])      # the solver's move, not HOLD
    loop.close()


class FailingSendBus(can.BusABC):
    """Wraps a bus; ``send`` raises CanOperationError while ``fail`` > 0 (counting down)."""

    def __init__(self, inner):
        self.inner = inner
        self.fail = 0
        self.attempts = 0
        super().__init__(channel="wrapped")

    def send(self, msg, timeout=None):
        self.attempts += 1
        if self.fail > 0:
            self.fail -= 1
            raise can.CanOperationError("Transmit buffer full", error_code=105)
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout):
        return self.inner.recv(timeout), False



def test_send_errors_are_counted_retried_and_the_loop_survives(channel, problem):
    inner = vbus(channel)
    bus = FailingSendBus(inner)
    node = Node(vbus(channel))
    cfg = LOOP_CONFIG.replace(send__backoff=0.0)
    loop = ControlLoop(bus, ExplicitController(tiny_tree()), problem, cfg)
    run_samples(loop, node, 3, y=0.006, r=0.010, dither=True)
    # one failure: the valve command goes out on the first retry
    bus.fail = 1
    run_samples(loop, node, 1, y=0.006, r=0.010, t0=3 * TS, dither=True)
    assert loop.counters.send_errors == 1 and loop.counters.send_retries == 1
    assert loop.counters.send_failures == 0
    assert node.valves[-1] == FILL
    # a burst longer than the retries: the command of that cycle is lost, the loop goes on
    bus.fail = 10
    for k in range(4, 8):
        run_samples(loop, node, 1, y=0.006, r=0.010, t0=k * TS, dither=True)
    assert loop.counters.send_failures >= 1
    assert loop.counters.status_skipped >= 1           # status backs off while sends fail
    bus.fail = 0
    rows = run_samples(loop, node, 3, y=0.006, r=0.010, t0=8 * TS, dither=True)
    assert node.valves[-1] == FILL
    assert any(r.faults & Fault.SEND_ERROR for r in rows[:1]) or loop.counters.send_errors >= 10
    assert loop.counters.cycles == 11
    loop.close()


class InterruptingBus(FailingSendBus):
    """recv raises KeyboardInterrupt (a Ctrl-C) once ``loop`` has run ``after`` cycles."""

    def __init__(self, inner, after):
        super().__init__(inner)
        self.after = after
        self.loop = None
        self.fired = False

    def _recv_internal(self, timeout):
        if not self.fired and self.loop is not None and self.loop.counters.cycles >= self.after:
            self.fired = True
            raise KeyboardInterrupt
        return self.inner.recv(timeout), False


def test_ctrl_c_in_run_sends_failsafe_final_status_and_flushes_logs(channel, problem, tmp_path):
    inner = vbus(channel)
    bus = InterruptingBus(inner, after=12)
    node = Node(vbus(channel))
    logger = can.Logger(str(tmp_path / "bus.asc"))
    cycle_log = CycleLog(tmp_path / "cycles.csv", flush_every=10_000)   # nothing flushed before the end
    loop = ControlLoop(bus, ExplicitController(tiny_tree()), problem, LOOP_CONFIG,
                       cycle_log=cycle_log, bus_log=logger)
    bus.loop = loop
    stop = threading.Event()

    def feeder():   # a sensor node sending a sample every 5 ms of wall time
        while not stop.is_set():
            node.sample(0.006, 0.010)
            stop.wait(0.005)

    th = threading.Thread(target=feeder, daemon=True)
    th.start()
    try:
        loop.run(duration=30.0, handle_signals=False)     # ends through the injected Ctrl-C
    finally:
        stop.set()
        th.join()
    assert loop.closed and bus.fired
    n = loop.counters.cycles
    assert n >= 12
    rows = load_cycle_record(tmp_path / "cycles.csv")
    assert len(rows["cycle"]) == n                        # every cycle's row is on disk
    assert list(rows["cycle"]) == list(range(n))
    node.collect()
    assert node.valves[-1] == HOLD                        # failsafe valve at the end ...
    assert node.status[-1]["Mode"] == Mode.STOPPED        # ... and a final status STOPPED
    text = (tmp_path / "bus.asc").read_text()
    # the bus log is complete (every frame received, valve + 2 status pages per cycle + the
    # final 3) and closed
    assert text.count("Rx") >= 3 * loop.counters.triggered_cycles and text.count("Tx") == 3 * n + 3
    assert text.rstrip().endswith("End TriggerBlock")


def test_stop_from_another_thread_and_watchdog_cycles_without_any_frames(channel, problem, tmp_path):
    bus = vbus(channel)
    peer = Node(vbus(channel))
    loop = ControlLoop(bus, ExplicitController(tiny_tree()), problem, LOOP_CONFIG,
                       cycle_log=CycleLog(tmp_path / "c.csv"))
    def stopper():   # stop from another thread once a few watchdog cycles ran
        while loop.counters.cycles < 5 and not loop.closed:
            threading.Event().wait(0.005)
        loop.stop()

    th = threading.Thread(target=stopper, daemon=True)
    th.start()
    loop.run(duration=60.0, handle_signals=False)
    th.join()
    rows = load_cycle_record(tmp_path / "c.csv")
    assert len(rows["cycle"]) == loop.counters.cycles >= 5
    assert np.all(rows["trigger"] == 0) and np.all(rows["mode"] == Mode.INIT)
    assert set(peer.collect()) == {HOLD}                  # the watchdog keeps sending the failsafe valve


class Exploding(ExplicitController):
    """A controller whose decide raises for negative errors (a bug)."""

    resets = 0

    def reset(self):
        self.resets += 1
        super().reset()

    def decide(self, xt):
        if xt[0] < 0:
            raise ZeroDivisionError("bug")
        return super().decide(xt)


def test_a_failing_controller_gives_failsafe_cycles_not_a_dead_loop(channel, problem):
    bus = vbus(channel)
    node = Node(vbus(channel))
    # (the scripted 4 mm jumps are no piston's: no cross-check through the model)
    loop = ControlLoop(bus, Exploding(tiny_tree()), problem, RuntimeConfig().replace(plausibility__model_check=False))
    run_samples(loop, node, 4, y=0.006, r=0.010)
    rows = run_samples(loop, node, 3, y=0.0101, r=0.010, t0=4 * TS)    # e < 0: the controller raises
    assert [r.mode for r in rows] == [Mode.FAILSAFE] * 3 and node.valves[-3:] == [HOLD] * 3
    assert loop.counters.controller_errors == 3
    resets = loop.controller.resets
    rows = run_samples(loop, node, 3, y=0.006, r=0.010, t0=7 * TS)     # healthy again
    # settling for [failsafe] resume_cycles (2) as after any failsafe period, controller reset
    assert [r.mode for r in rows] == [Mode.FAILSAFE, Mode.FAILSAFE, Mode.RUN] and node.valves[-1] == FILL
    assert loop.controller.resets == resets + 1
    loop.close()


class BrokenBus(FailingSendBus):
    """recv raises an unexpected error after some calls (a driver bug)."""

    def __init__(self, inner, after):
        super().__init__(inner)
        self.after, self.calls = after, 0

    def _recv_internal(self, timeout):
        self.calls += 1
        if self.calls >= self.after:
            raise RuntimeError("driver exploded")
        return self.inner.recv(timeout), False


def test_an_unexpected_error_still_flushes_and_closes_the_logs(channel, problem, tmp_path):
    bus = BrokenBus(vbus(channel), after=15)
    logger = can.Logger(str(tmp_path / "bus.log"))
    loop = ControlLoop(bus, ExplicitController(tiny_tree()), problem, LOOP_CONFIG,
                       cycle_log=CycleLog(tmp_path / "c.csv", flush_every=10_000), bus_log=logger)
    with pytest.raises(RuntimeError, match="driver exploded"):
        loop.run(duration=30.0, handle_signals=False)
    assert loop.closed and loop.counters.cycles >= 1
    rows = load_cycle_record(tmp_path / "c.csv")
    assert len(rows["cycle"]) == loop.counters.cycles
    assert len(list(can.LogReader(str(tmp_path / "bus.log")))) >= 3 * loop.counters.cycles


def test_lost_position_frames_are_counted_and_predicted_over(channel, problem):
    loop, node, bus = make_loop(problem, LOOP_CONFIG, channel=channel)
    run_samples(loop, node, 4, y=0.006, r=0.010)                  # counters 0..3
    node.bus.send(node.enc.encode("ClutchReference", {"Reference": 0.010}))
    node.bus.send(node.enc.encode("ClutchPosition", {"Position": 0.006}, counter=5))   # 4 lost
    node.bus.send(node.enc.encode("ClutchPressure", {"PressureA": P_HOLD, "PressureB": 101300.0}))
    row = loop.service(4 * TS)
    assert row.lost == 1 and loop.counters.lost_position_frames == 1
    assert loop.decoder.lost["ClutchPosition"] == 1
    assert row.mode == Mode.RUN                                     # valid frame: control goes on
    loop.close()


def test_the_cycle_row_is_a_typed_record_of_the_column_list(channel, problem, tmp_path):
    from runtime.cyclelog import COLUMNS, CycleRow

    loop, node, bus = make_loop(problem, LOOP_CONFIG, channel=channel, cycle_log=CycleLog(tmp_path / "c.csv"))
    rows = run_samples(loop, node, 3, y=0.006, r=0.010)
    loop.close()
    assert CycleRow._fields == COLUMNS and all(isinstance(r, CycleRow) for r in rows)
    assert [r.cycle for r in rows] == [0, 1, 2] and rows[-1].u == FILL and rows[-1].mode == Mode.RUN
    on_disk = load_cycle_record(tmp_path / "c.csv")
    assert tuple(on_disk) == COLUMNS                      # the loop records no plant ground truth
    assert list(on_disk["u"]) == [r.u for r in rows]


def test_frame_tap_sees_every_valid_frame_and_velocity_source_replaces_the_estimate(channel, problem):
    seen: list[str] = []
    source = {"v": None}
    loop, node, bus = make_loop(problem, LOOP_CONFIG, channel=channel, frame_tap=lambda f: seen.append(f.name),
                                velocity_source=lambda: source["v"])
    rows = run_samples(loop, node, 3, y=0.006, r=0.010, truth_v=0.02)
    # None keeps the estimator's velocity (at rest: small), the loop never reads PlantTruth itself
    assert all(abs(r.v) < 0.05 and r.v != 0.02 for r in rows)
    assert seen.count("PlantTruth") == 3 and seen.count("ClutchPosition") == 3
    assert seen.count("ClutchReference") == seen.count("ClutchPressure") == 3
    source["v"] = 0.031
    rows = run_samples(loop, node, 2, y=0.006, r=0.010, t0=3 * TS)
    assert [r.v for r in rows] == [0.031, 0.031]          # the hook's number is the controller's v
    assert loop.estimator.valid                           # the estimator still runs
    # a watchdog cycle (no trigger) does not ask the hook
    node.sample(0.006, 0.010, position=False)
    assert loop.service(5 * TS) is None
    source["v"] = 9.0
    row = loop.service(5.5 * TS)
    assert row.trigger == 0 and row.v != 9.0
    loop.close()


# --------------------------------------------------------------------------- one stop-signal behaviour
def test_graceful_stop_first_signal_stops_once_second_says_already_stopping_never_raises(capfd):
    import os
    import signal

    from qempc.signals import graceful_stop

    before = signal.getsignal(signal.SIGINT)
    calls = []
    with graceful_stop(lambda: calls.append(1), prog="prog", stopping="stopping after the cycle") as stop:
        assert stop.installed and not stop.requested
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGINT):
            os.kill(os.getpid(), sig)              # handled at once, in this (the main) thread
    assert calls == [1] and stop.name == "SIGINT" and len(stop.signals) == 3
    assert signal.getsignal(signal.SIGINT) is before    # restored
    err = capfd.readouterr().err
    assert err.count("prog: SIGINT: stopping after the cycle") == 1
    assert err.count("prog: SIGTERM again: already stopping") == 1 and err.count("\n") == 2


def test_graceful_stop_is_a_no_op_outside_the_main_thread_and_bind_runs_a_late_action():
    from qempc.signals import graceful_stop

    seen = {}

    def worker():
        with graceful_stop(prog="x") as stop:
            seen["installed"] = stop.installed
    th = threading.Thread(target=worker)
    th.start()
    th.join()
    assert seen == {"installed": False}
    with graceful_stop(prog="x") as stop:
        stop.finish()                              # silent from now on
        stop.handle(2)                             # as the handler would be called
        late = []
        stop.bind(lambda: late.append(1))          # a stop already requested: runs now
        assert late == [1] and stop.requested


# --------------------------------------------------------------------------- the sink interface
def test_the_loop_talks_to_its_sinks_through_one_interface(channel, problem, tmp_path):
    """A LogSink, a foreign record writer and a can.Listener: the loop wraps each as a GuardedSink;
    a sink's own fault gives LOG_WRITE_ERROR, its counters reach log_stats."""
    from qempc.logsinks import GuardedSink, ListenerSink, LogSink, RecordWriterSink

    class Flaky(LogSink):
        def __init__(self):
            self.rows, self.failing, self.closed = [], False, False

        def write(self, record):
            self.rows.append(record)

        def close(self):
            self.closed = True

        def stats(self):
            return {"rows": len(self.rows)}

        @property
        def fault(self):
            return self.failing

    class Foreign:       # write/close only
        def __init__(self):
            self.rows = []

        def write(self, row):
            self.rows.append(row)

        def close(self):
            pass

    node = Node(vbus(channel))
    sink = Flaky()
    listener = can.BufferedReader()
    loop = ControlLoop(vbus(channel), ExplicitController(tiny_tree()), problem, LOOP_CONFIG, cycle_log=sink,
                       bus_log=listener, deadline_check=False)
    assert all(isinstance(s, GuardedSink) for s in loop.sinks)
    assert loop.sinks[0].sink is sink and isinstance(loop.sinks[1].sink, ListenerSink)
    for k in range(4):
        sink.failing = k == 2
        node.sample(0.006, 0.010)
        loop.service(k * TS)
    loop.close()
    faults = [int(r[list(r._fields).index("faults")]) for r in sink.rows]
    assert [bool(f & Fault.LOG_WRITE_ERROR) for f in faults] == [False, False, True, False]   # while it lasts
    assert sink.closed and loop.log_stats()["cycle_log"] == {"rows": 4} and "bus_log" not in loop.log_stats()
    assert listener.get_message(0.0) is not None and loop.logs_complete()
    foreign = ControlLoop(vbus(channel), ExplicitController(tiny_tree()), problem, LOOP_CONFIG,
                          cycle_log=Foreign())
    assert isinstance(foreign.sinks[0].sink, RecordWriterSink)
    foreign.close()
