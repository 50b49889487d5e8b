"""Safety of the control loop on python-can's virtual bus (issue 9).

- constraint recovery: an infeasible / off-domain decision outside [y_min, y_max] drives the
  piston back (VENT above, FILL below), never FILL above y_max (:mod:`runtime.recovery`);
- E2E freshness: the per-cycle ``decoder.check``, sequence errors on a sensor stream fail safe in
  the same cycle, a replay beside the live stream does not control the valves;
- physical plausibility in the loop (out of stroke, too fast, pressure, stuck sensor);
- the status frame carries the send fault that caused its back-off and resumes at once;
- range checks of the problem file;
- a property-based fuzz test of the loop (hypothesis).

"Within 2 cycles" is asserted on the loop times at which the ValveCommand frames were sent
(the scripted node tags every frame it reads back with the loop time of the cycle).
"""
from __future__ import annotations

import collections
import subprocess
import sys
import uuid

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dbc.codec import COUNTER_REASONS, E2EStatus, Fault, FrameDecoder, FrameEncoder, FrameError
from runtime.config import RuntimeConfig, load_problem_config, runtime_config_from_mapping
from runtime.contract import Mode
from runtime.controllers import ExplicitController
from runtime.errors import RuntimeConfigError
from runtime.loop import ControlLoop
from runtime.watchdog import RejectionWatch
from support import OPEN_BUSES, CLUTCH_TOML, FixedController, make_loop, FILL, HOLD, MM, P_0, P_HOLD, ROOT, TS, VENT, ScriptedNode, tiny_tree, virtual_bus as vbus




@pytest.fixture(scope="module")
def tree():
    return tiny_tree()


def step(loop, node, k, y, r, **kw):
    """Cycle k: the sample at t = k Ts; the watchdog cycle at its deadline if the frame did not
    trigger. Returns (row, loop time of the cycle)."""
    t = k * TS
    if y is None:
        node.sample(0.0, r, position=False, **kw)
    else:
        node.sample(y, r, **kw)
    row = loop.service(t)
    if row is None:
        t += 0.5 * TS
        row = loop.service(t)
    node.collect(t)
    return row, t


def run(loop, node, k0, n, y, r, dither=True, **kw):
    """n cycles from k0 at position y (dithered by 1 um every other sample: a live sensor)."""
    rows = []
    for k in range(k0, k0 + n):
        yk = y + (1e-6 if dither and k % 2 else 0.0)
        rows.append(step(loop, node, k, yk, r, **kw)[0])
    return rows


# ------------------------------------------------------------------ 1. constraint recovery
@pytest.mark.parametrize("y, infeasible, u_want, n_recovery", [
    (25.2 * MM, "HOLD", VENT, 5),     # above y_max: VENT instead of the HOLD (settling cycles too)
    (25.2 * MM, "FILL", VENT, 5),     # ... whatever is configured
    (25.01 * MM, "FILL", HOLD, 3),    # inside the noise margin: never FILL above y_max
    (22.0 * MM, "HOLD", HOLD, 0),     # inside the limits: the configured action
    (22.0 * MM, "VENT", VENT, 0),
    (-0.2 * MM, "VENT", FILL, 5),     # below y_min: FILL
])
def test_an_infeasible_leaf_outside_the_limits_is_recovered(problem, tree, y, infeasible, u_want, n_recovery):
    cfg = RuntimeConfig().replace(controller__infeasible=infeasible)
    loop, node, _ = make_loop(problem, cfg, tree=tree, lenient=True)
    p_a = P_0 if y < 0 else P_HOLD                       # consistent data for the estimator
    rows = run(loop, node, 0, 5, y=y, r=23.8 * MM, p_a=p_a)   # tiny tree: r > 23.5 mm is infeasible
    outside = not problem.y_min <= y <= problem.y_max
    for row in rows[2:]:
        assert row.feasible == 0 and row.u == u_want and row.mode == Mode.INFEASIBLE
        assert row.faults & Fault.INFEASIBLE_LEAF
        assert bool(row.faults & Fault.OUT_OF_DOMAIN) == outside
        assert bool(row.faults & Fault.CONSTRAINT_RECOVERY) == (n_recovery > 0)   # the rule overrode u
    assert node.valves[2:] == [u_want] * 3
    assert node.status[-1]["Mode"] == Mode.INFEASIBLE
    # on the bus: CONSTRAINT_RECOVERY in the sent ControllerStatus frames exactly in recovery cycles
    recovered = [bool(s["FaultBits"] & Fault.CONSTRAINT_RECOVERY) for s in node.status]
    assert sum(recovered) == 2 * n_recovery           # both pages of each recovery cycle
    assert loop.summary()["recovery"]["cycles"] == loop.counters.recovery_cycles == n_recovery
    # the two settling cycles at the start (failsafe valve HOLD, Mode INIT) recover as well: the
    # rule reads only the measured y, not the estimator that is settling
    settle = rows[:2]
    if n_recovery == 5:
        assert all(r.u == u_want and r.mode == Mode.OUT_OF_DOMAIN for r in settle)
    else:
        assert all(r.u == HOLD and r.mode == Mode.INIT for r in settle)
    loop.close()


def test_recovery_can_be_turned_off(problem, tree):
    cfg = runtime_config_from_mapping({"recovery": {"enabled": False}})
    loop, node, _ = make_loop(problem, cfg, tree=tree, lenient=True)
    rows = run(loop, node, 0, 4, y=25.2 * MM, r=23.8 * MM)
    assert rows[-1].u == HOLD and rows[-1].mode == Mode.INFEASIBLE
    loop.close()


@pytest.mark.parametrize("y, u, u_want, mode_want", [
    (25.5 * MM, HOLD, VENT, Mode.OUT_OF_DOMAIN),   # above y_max: recovered like an infeasible leaf
    (-0.2 * MM, VENT, FILL, Mode.OUT_OF_DOMAIN),   # below y_min: FILL
    (22.0 * MM, HOLD, HOLD, Mode.RUN),             # inside the limits: the leaf's move
])
def test_a_boundary_leaf_outside_the_limits_is_recovered(problem, y, u, u_want, mode_want):
    cfg = RuntimeConfig().replace(estimator__model="kinematic")
    loop, node, _ = make_loop(problem, cfg, lenient=True, controller=FixedController(u, True, boundary=True), predictor=None)
    rows = run(loop, node, 0, 4, y=y, r=20 * MM, p_a=P_0 if y < 0 else P_HOLD)
    assert [r.u for r in rows[2:]] == [u_want] * 2 and rows[-1].mode == mode_want and rows[-1].feasible == 1
    assert bool(rows[-1].faults & Fault.CONSTRAINT_RECOVERY) == (u_want != u)
    loop.close()


@pytest.mark.parametrize("u, feasible, u_want, mode_want", [
    (HOLD, False, VENT, Mode.INFEASIBLE),     # the solver found no solution: VENT above y_max
    (FILL, False, VENT, Mode.INFEASIBLE),
    (FILL, True, HOLD, Mode.OUT_OF_DOMAIN),   # a "feasible" FILL above y_max is never sent
    (VENT, True, VENT, Mode.RUN),             # a feasible move that recovers anyway: its own
])
def test_an_online_controller_reporting_infeasible_above_y_max_vents(problem, u, feasible, u_want, mode_want):
    cfg = RuntimeConfig().replace(estimator__model="kinematic")
    loop, node, _ = make_loop(problem, cfg, lenient=True, controller=FixedController(u, feasible), predictor=None)
    rows = run(loop, node, 0, 4, y=25.5 * MM, r=20 * MM)
    assert [r.u for r in rows[2:]] == [u_want] * 2 and rows[-1].mode == mode_want
    assert bool(rows[-1].faults & Fault.CONSTRAINT_RECOVERY) == (u_want != u)   # overridden only
    loop.close()


def test_an_off_domain_state_above_y_max_vents_instead_of_the_clamped_leaf(problem, tree):
    # v = -0.09 m/s is below the box (CLAMP: the leaf at v = -0.05 m/s, e = -5 mm: HOLD, feasible)
    loop, node, _ = make_loop(problem, tree=tree, lenient=True, velocity_source=lambda: -0.09, predictor=None)
    rows = run(loop, node, 0, 4, y=25.3 * MM, r=20 * MM)
    row = rows[-1]
    assert row.clamped == 1 and row.feasible == 1 and row.u == VENT
    assert row.mode == Mode.OUT_OF_DOMAIN and row.faults & Fault.OUT_OF_DOMAIN
    assert row.faults & Fault.CONSTRAINT_RECOVERY
    loop.close()
    # the same state inside the limits keeps CLAMP's move (Mode RUN)
    loop, node, _ = make_loop(problem, tree=tree, lenient=True, velocity_source=lambda: -0.09, predictor=None)
    rows = run(loop, node, 0, 4, y=22.0 * MM, r=20 * MM)
    assert rows[-1].u == HOLD and rows[-1].mode == Mode.RUN
    loop.close()


# ------------------------------------------------------------------ 2. E2E freshness
@pytest.mark.parametrize("reason", sorted(COUNTER_REASONS))
def test_every_counter_reason_of_the_codec_is_the_counter_error_bit(reason):
    class Dec:
        rejections = collections.Counter()

    dec = Dec()
    watch = RejectionWatch(dec)
    assert watch.check() == 0
    dec.rejections[reason] += 1
    assert watch.check() == int(Fault.COUNTER_ERROR)
    assert watch.check() == 0


def test_the_loop_checks_each_message_once_per_cycle_and_counts_the_outcomes(problem, tree):
    loop, node, _ = make_loop(problem, tree=tree, lenient=True)
    run(loop, node, 0, 4, y=6 * MM, r=10 * MM)
    # two cycles without a reference frame (the TCU's frames are lost: its counter runs on)
    for k in (4, 5):
        node.enc.encode("ClutchReference", {"Reference": 0.010})        # not sent
        node.send("ClutchPosition", {"Position": 0.006 + k * 1e-6})     # a live sensor moves
        node.send("ClutchPressure", {"PressureA": P_HOLD, "PressureB": P_0})
        assert loop.service(k * TS).mode == Mode.RUN
    # the next reference jumps 3 counts: accepted (2 + the 2 NO_NEW_DATA cycles), 2 frames lost
    rows = run(loop, node, 6, 1, y=6 * MM, r=10 * MM)
    assert rows[0].mode == Mode.RUN and not rows[0].faults & Fault.COUNTER_ERROR
    assert sum(loop.decoder.rejections.values()) == 0
    e2e = loop.summary()["e2e"]
    assert e2e["ClutchReference"]["no_new_data"] == 2 and e2e["ClutchReference"]["ok_some_lost"] == 1
    assert e2e["ClutchPosition"]["ok"] == 6 and e2e["ClutchPosition"]["initial"] == 1
    assert e2e["ClutchPosition"]["no_new_data"] == 0
    loop.close()


def _jump(node, k, delta, y=6 * MM, r=10 * MM):
    """Cycle k's position frame with the AliveCounter advanced by ``delta`` instead of 1."""
    nxt = (node.enc._counters["ClutchPosition"] + delta) % 16
    node.send("ClutchReference", {"Reference": r})
    node.send("ClutchPosition", {"Position": y}, counter=nxt)
    node.send("ClutchPressure", {"PressureA": P_HOLD, "PressureB": P_0})


@pytest.mark.parametrize("coast", [0, 2])
def test_a_counter_jump_reaches_the_failsafe_valve_within_half_a_cycle(problem, tree, coast):
    """Counter jump by 8 (wrong sequence, then 2 frames resynchronising) at cycle 4 (t = 40 ms):
    the failsafe valve is sent at the deadline of that cycle, 45 ms, also when [watchdog] lets
    the loop coast over 2 lost position frames (before: only at 65 ms, 2.5 cycles later)."""
    cfg = RuntimeConfig().replace(watchdog__timeouts={"ClutchPosition": coast, "ClutchPressure": 1,
                                                      "ClutchReference": 2})
    loop, node, _ = make_loop(problem, cfg, tree=tree, lenient=True)
    run(loop, node, 0, 4, y=6 * MM, r=10 * MM)
    assert node.valves[-1] == FILL
    t_fault = 4 * TS
    _jump(node, 4, 8)
    assert loop.service(t_fault) is None                 # rejected: no trigger
    row = loop.service(t_fault + 0.5 * TS)
    node.collect(t_fault + 0.5 * TS)
    assert row.mode == Mode.FAILSAFE and row.faults & Fault.COUNTER_ERROR
    assert node.valve_at(t_fault + 0.5 * TS) == [HOLD]
    # the two frames after it are resynchronising (rejected): failsafe; then 2 settling cycles
    rows = run(loop, node, 5, 6, y=6 * MM, r=10 * MM)
    assert [r.mode for r in rows] == [Mode.FAILSAFE] * 4 + [Mode.RUN] * 2
    assert [r.trigger for r in rows[:2]] == [0, 0]
    assert loop.decoder.rejections["wrong_sequence"] == 1 and loop.decoder.rejections["sync"] == 2
    e2e = loop.summary()["e2e"]["ClutchPosition"]
    assert e2e["wrong_sequence"] == 1 and e2e["sync"] == 2 and e2e["failsafe_cycles"] == 3
    loop.close()


def test_a_replay_beside_the_live_stream_never_controls_the_valves(problem, tree):
    """Frames of 16 cycles ago (same AliveCounters, valid CRCs, y = 9.9 mm: HOLD) sent just before
    each live frame (y = 6 mm: FILL): without the check the replay was accepted and the live frame
    rejected as repeated. Now the first replayed cycle (k = 20, t = 200 ms) sends the failsafe valve."""
    loop, node, _ = make_loop(problem, tree=tree, lenient=True)
    recorded = []
    for k in range(16):
        node.sample(9.9 * MM + (1e-6 if k % 2 else 0.0), 10 * MM)
        recorded.append(node.sent[-2])                     # the position frame
        loop.service(k * TS)
        node.collect(k * TS)
    run(loop, node, 16, 4, y=6 * MM, r=10 * MM)
    assert node.valves[-1] == FILL
    rows = []
    for k in range(20, 26):
        node.bus.send(recorded[k % 16])                    # replay first, then the live sample
        rows.append(step(loop, node, k, 6 * MM + (1e-6 if k % 2 else 0.0), 10 * MM)[0])
    assert node.valve_at(20 * TS) == [HOLD] and rows[0].mode == Mode.FAILSAFE
    assert all(r.mode == Mode.FAILSAFE for r in rows)
    assert not any(abs(r.y - 9.9 * MM) < 1e-4 for r in rows)   # the replayed position is never the state
    assert loop.summary()["e2e"]["ClutchPosition"]["repeated"] >= 6
    loop.close()


def test_a_replay_of_another_age_beside_the_live_stream_fails_safe_in_its_first_cycle(problem, tree):
    loop, node, _ = make_loop(problem, tree=tree, lenient=True)
    recorded = []
    for k in range(10):
        node.sample(9.9 * MM + (1e-6 if k % 2 else 0.0), 10 * MM)
        recorded.append(node.sent[-2])
        loop.service(k * TS)
        node.collect(k * TS)
    run(loop, node, 10, 4, y=6 * MM, r=10 * MM)
    rows = []
    for j, k in enumerate(range(14, 20)):                  # 10 frames old (counters 10 behind)
        node.bus.send(recorded[4 + j])
        rows.append(step(loop, node, k, 6 * MM + (1e-6 if k % 2 else 0.0), 10 * MM)[0])
    assert rows[0].mode == Mode.FAILSAFE and node.valve_at(14.5 * TS) == [HOLD]   # its deadline
    assert all(r.mode == Mode.FAILSAFE for r in rows)
    loop.close()


# ------------------------------------------------------------------ 3. plausibility in the loop
@pytest.mark.parametrize("y_bad, check, y_after", [
    (45 * MM, "stroke", 6 * MM),     # inside the DBC range, beyond the 0..30 mm stroke (+1 mm)
    (12 * MM, "rate", 12 * MM),      # 6 mm in 10 ms = 0.6 m/s > 0.5 m/s; the new value then holds
])
def test_an_implausible_position_reaches_the_failsafe_valve_in_its_own_cycle(problem, tree, y_bad, check,
                                                                            y_after):
    loop, node, _ = make_loop(problem, tree=tree, lenient=True)
    run(loop, node, 0, 4, y=6 * MM, r=10 * MM)
    row, t = step(loop, node, 4, y_bad, 10 * MM)
    assert row.trigger == 1 and t == pytest.approx(4 * TS)   # a valid frame: its own cycle, 40 ms
    assert row.mode == Mode.FAILSAFE and row.faults & Fault.SENSOR_IMPLAUSIBLE
    assert not row.faults & (Fault.POSITION_TIMEOUT | Fault.PRESSURE_TIMEOUT)   # a valid frame came
    assert node.status[-1]["FaultBits"] & Fault.SENSOR_IMPLAUSIBLE            # ... on the bus
    assert node.valve_at(4 * TS) == [HOLD]
    assert loop.summary()["plausibility"][check] == 1 and loop.counters.implausible_cycles == 1
    rows = run(loop, node, 5, 4, y=y_after, r=10 * MM)
    assert [r.mode for r in rows] == [Mode.FAILSAFE, Mode.FAILSAFE, Mode.RUN, Mode.RUN]
    assert loop.counters.implausible_cycles == 1
    loop.close()


def test_a_frozen_position_with_valid_counters_fails_safe_after_stuck_cycles(problem, tree):
    """Live until cycle 4, then the same position to the last bit with valid counters while FILL
    is commanded: the 2nd unchanged sample (cycle 6, t = 60 ms: 2 cycles after the freeze) sends
    the failsafe valve, and it stays failsafe (latched) while the sensor stays frozen (before:
    FILL for ever)."""
    loop, node, _ = make_loop(problem, tree=tree, lenient=True)
    run(loop, node, 0, 5, y=6 * MM, r=10 * MM)
    frozen = 6 * MM   # cycle 4's value (no dither on even cycles)
    rows = [step(loop, node, k, frozen, 10 * MM)[0] for k in range(5, 15)]
    assert [r.u for r in rows[:1]] == [FILL]
    assert rows[1].mode == Mode.FAILSAFE and rows[1].faults & Fault.SENSOR_IMPLAUSIBLE
    assert not rows[1].faults & Fault.POSITION_TIMEOUT
    assert all(r.faults & Fault.SENSOR_IMPLAUSIBLE for r in rows[1:])         # latched
    assert not any(r.faults & Fault.SENSOR_IMPLAUSIBLE for r in rows[:1])
    assert node.valve_at(6 * TS) == [HOLD]
    assert all(r.mode == Mode.FAILSAFE and r.u == HOLD for r in rows[1:])
    assert loop.summary()["plausibility"]["stuck"] == 9
    # the sensor moves again: control after the settling cycles
    rows = run(loop, node, 15, 4, y=6.01 * MM, r=10 * MM)
    assert [r.mode for r in rows] == [Mode.FAILSAFE, Mode.FAILSAFE, Mode.RUN, Mode.RUN]
    loop.close()


def test_a_position_at_an_end_stop_is_not_a_stuck_sensor(problem, tree):
    loop, node, _ = make_loop(problem, tree=tree, lenient=True)
    rows = run(loop, node, 0, 12, y=0.0, r=10 * MM, dither=False, p_a=P_0)   # FILL at the released stop
    assert all(r.mode == Mode.RUN and r.u == FILL for r in rows[2:])
    loop.close()


@pytest.mark.parametrize("p_a, p_b", [(0.2e5, P_0), (11e5, P_0), (P_HOLD, 0.3e5)])
def test_an_implausible_pressure_fails_safe(problem, tree, p_a, p_b):
    loop, node, _ = make_loop(problem, tree=tree, lenient=True)
    run(loop, node, 0, 4, y=6 * MM, r=10 * MM)
    row, _ = step(loop, node, 4, 6 * MM, 10 * MM, p_a=p_a, p_b=p_b)
    assert row.mode == Mode.FAILSAFE and row.faults & Fault.SENSOR_IMPLAUSIBLE
    assert not row.faults & (Fault.POSITION_TIMEOUT | Fault.PRESSURE_TIMEOUT)
    assert node.status[-1]["FaultBits"] & Fault.SENSOR_IMPLAUSIBLE
    assert node.valve_at(4 * TS) == [HOLD]
    assert loop.summary()["plausibility"]["pressure"] == 1
    loop.close()


# ------------------------------------------------------------------ 4. status frames and send faults
class FlakyBus(can.BusABC):
    """Wraps a bus; ``send`` raises CanOperationError on every ``every``-th attempt or while ``down``."""

    def __init__(self, inner, every=0):
        self.inner, self.every, self.down, self.attempts = inner, every, False, 0
        super().__init__(channel="wrapped")

    def send(self, msg, timeout=None):
        self.attempts += 1
        if self.down or (self.every and self.attempts % self.every == 0):
            raise can.CanOperationError("Transmit buffer full", error_code=105)
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout):
        return self.inner.recv(timeout), False


def _flaky_loop(problem, tree, every=0):
    channel = f"rt-flaky-{uuid.uuid4().hex}"
    bus = FlakyBus(vbus(channel), every)
    OPEN_BUSES.append(bus)                 # shut down after the test, as every bus
    node = ScriptedNode(vbus(channel), lenient=True)
    loop = ControlLoop(bus, ExplicitController(tree), problem, RuntimeConfig().replace(send__backoff=0.0))
    return loop, node, bus


def test_with_every_5th_send_failing_the_status_frames_carry_send_error(problem, tree):
    loop, node, bus = _flaky_loop(problem, tree, every=5)
    run(loop, node, 0, 60, y=6 * MM, r=10 * MM)
    assert loop.counters.send_errors >= 25
    # the cycles whose status frames carry the bit: every failure is reported in the next
    # status frame that reached the bus
    flagged = sorted({t for t, s in node.tagged_status if s["FaultBits"] & Fault.SEND_ERROR})
    assert len(flagged) >= 25
    loop.close()


def test_status_frames_resume_in_the_first_cycle_after_an_outage(problem, tree):
    loop, node, bus = _flaky_loop(problem, tree)
    run(loop, node, 0, 5, y=6 * MM, r=10 * MM)
    bus.down = True
    run(loop, node, 5, 20, y=6 * MM, r=10 * MM)          # 200 ms without any send
    assert loop.counters.send_failures >= 20
    bus.down = False
    run(loop, node, 25, 3, y=6 * MM, r=10 * MM)
    first = [s for t, s in node.tagged_status if t == pytest.approx(25 * TS)]
    assert len(first) == 2                                # both pages in the first cycle back
    assert all(s["FaultBits"] & Fault.SEND_ERROR for s in first)   # ... saying what happened
    assert node.valve_at(25 * TS) == [FILL]
    loop.close()


# ------------------------------------------------------------------ 5. the problem file's ranges
def _problem_file(tmp_path, old, new):
    text = CLUTCH_TOML.read_text()
    assert old in text
    path = tmp_path / "p.toml"
    path.write_text(text.replace(old, new))
    return path


@pytest.mark.parametrize("old, new, needle", [
    ("Ts = 0.01 ", "Ts = 10 ", "[problem] Ts: must be <= 1.0, got 10.0"),
    ("Ts = 0.01 ", "Ts = 0 ", "[problem] Ts: must be > 0.0"),
    ("M = 10.0", "M = 0", "[plant] M: must be > 0.0, got 0.0"),
    ("A_A = 0.0123", "A_A = -0.0123", "[plant] A_A: must be > 0.0"),
    ("P_S = 950000.0", "P_S = 90000.0", "[plant] P_S: supply pressure must be above"),
    ("F_C = 200.0", "F_C = -1.0", "[plant] F_C: must be >= 0.0"),
    ("y_stop_max = 0.030", "y_stop_max = -0.01", "[plant] y_stop_min: must be < y_stop_max"),
    ("valve_delay = 0.005", "valve_delay = 0.05", "[plant] valve_delay: must be <= 0.01"),
    ("M = 10.0", 'M = "ten"', "[plant] M: expected a finite number"),
])
def test_physical_parameters_out_of_range_are_refused_naming_the_key(tmp_path, old, new, needle):
    path = _problem_file(tmp_path, old, new)
    with pytest.raises(RuntimeConfigError) as info:
        load_problem_config(path)
    assert needle in str(info.value) and str(path) in str(info.value)


@pytest.mark.parametrize("old, new, needle", [
    ("Ts = 0.01 ", "Ts = 10 ", "[problem] Ts: must be <= 1.0"),
    ("M = 10.0", "M = 0", "[plant] M: must be > 0.0"),
])
def test_the_runtime_cli_refuses_them_with_one_line_and_no_traceback(tmp_path, old, new, needle):
    path = _problem_file(tmp_path, old, new)
    p = subprocess.run([sys.executable, "-m", "runtime", "run", "--controller", "relay", "--config", str(path),
                        "-i", "virtual", "--duration", "0.05"], capture_output=True, text=True, cwd=ROOT,
                       timeout=120)
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert needle in p.stderr and "Traceback" not in p.stderr
    assert "ZeroDivisionError" not in p.stderr


# ------------------------------------------------------------------ 6. fuzz
_IDS = [0x100, 0x110, 0x111, 0x120, 0x300, 0x700]
_POSITION = 0x110


@st.composite
def _frame(draw):
    """One frame: valid (in sequence, a counter out of sequence, or a bad CRC) or random bytes."""
    kind = draw(st.sampled_from(["valid", "valid", "counter", "crc", "raw", "raw_known", "replay", "replay"]))
    if kind == "replay":     # a frame sent before, again (same counter and CRC: a replay / duplicate)
        return ("replay", draw(st.integers(1, 20)))
    if kind == "raw":
        return ("raw", can.Message(arbitration_id=draw(st.integers(0, 0x7FF)), is_extended_id=False,
                                   data=draw(st.binary(min_size=0, max_size=8))))
    if kind == "raw_known":
        return ("raw", can.Message(arbitration_id=draw(st.sampled_from(_IDS)), is_extended_id=False,
                                   data=draw(st.binary(min_size=0, max_size=8))))
    name = draw(st.sampled_from(["ClutchPosition", "ClutchPosition", "ClutchPressure", "ClutchReference"]))
    if name == "ClutchPressure":
        signals = {"PressureA": draw(st.floats(0.0, 1.6e6)), "PressureB": draw(st.floats(0.0, 1.6e6))}
    else:
        key = "Position" if name == "ClutchPosition" else "Reference"
        signals = {key: draw(st.floats(-0.01, 0.05))}
    counter = draw(st.integers(0, 15)) if kind == "counter" else None
    return (kind, name, signals, counter)


def _to_message(enc, item, history):
    if item[0] == "raw":
        return item[1]
    if item[0] == "replay":
        return history[-min(item[1], len(history))] if history else None
    kind, name, signals, counter = item
    msg = enc.encode(name, signals, counter=counter)
    if kind == "crc":
        data = bytearray(msg.data)
        data[0] ^= 0xA5
        msg = can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, data=data)
    return msg


_FUZZ_LOOP = {}


@st.composite
def _cycle(draw):
    """One sample period: (random frames, healthy sample or None, where the sample goes among them).

    The random frames are valid (in sequence: the healthy samples' own encoder), out of
    sequence, with a bad CRC, or random ids and bytes. The healthy sample is a step of a slow
    random walk (at most 0.3 mm and 0.2 bar per sample) that the test turns into plausible frames."""
    frames = draw(st.lists(_frame(), min_size=0, max_size=3))
    healthy = None
    if draw(st.integers(0, 4)) > 0:
        healthy = (draw(st.floats(-3e-4, 3e-4)), draw(st.floats(-2e4, 2e4)), draw(st.floats(0.001, 0.024)))
    return frames, healthy, draw(st.integers(0, len(frames)))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                 HealthCheck.function_scoped_fixture])
@given(cycles=st.lists(_cycle(), min_size=5, max_size=30))
def test_fuzzed_frames_never_raise_and_an_invalid_position_stream_gets_the_failsafe_valve(problem, cycles):
    channel = f"rt-fuzz-{uuid.uuid4().hex}"
    bus, peer = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)
    try:
        loop = ControlLoop(bus, ExplicitController(_FUZZ_LOOP.setdefault("tree", tiny_tree())), problem,
                           RuntimeConfig())
        loop.start(-TS)                             # first deadline at 0.5 Ts: one cycle per sample
        enc = FrameEncoder()
        shadow = FrameDecoder()                     # what the position stream is, independently
        checker = FrameDecoder()                    # the node's view of what the loop sends
        stroke = (problem.plant_constant("y_stop_min") - 1e-3, problem.plant_constant("y_stop_max") + 1e-3)
        modes: collections.Counter = collections.Counter()
        y, p_a = 0.010, P_HOLD
        history: list[can.Message] = []             # position frames sent (for replays)
        for k, (frames, healthy, at) in enumerate(cycles):
            if healthy is not None:
                dy, dp, r = healthy
                y, p_a = min(max(y + dy, 0.0), 0.03), min(max(p_a + dp, 1.5e5), 8.0e5)
                frames = frames[:at] + [("valid", "ClutchReference", {"Reference": r}, None),
                                        ("valid", "ClutchPosition", {"Position": y}, None),
                                        ("valid", "ClutchPressure", {"PressureA": p_a, "PressureB": P_0},
                                         None)] + frames[at:]
            msgs = []
            for f in frames:
                m = _to_message(enc, f, history)
                if m is not None:
                    msgs.append(m)
                    if m.arbitration_id == _POSITION and f[0] != "replay":
                        history.append(m)
            for m in msgs:
                peer.send(m)
            # the shadow: a position accepted in sequence, in stroke, no sequence error this cycle
            rx = shadow.receiver("ClutchPosition")
            errors_before = sum(rx.outcomes[s] for s in (E2EStatus.REPEATED, E2EStatus.WRONG_SEQUENCE,
                                                          E2EStatus.SYNC))
            y_ok = None
            for m in msgs:
                try:
                    f = shadow.decode(m)
                except FrameError:
                    continue
                if f.name == "ClutchPosition":
                    y_ok = f.signals["Position"]
            for name in ("ClutchPosition", "ClutchPressure", "ClutchReference"):
                shadow.check(name)
            broken = sum(rx.outcomes[s] for s in (E2EStatus.REPEATED, E2EStatus.WRONG_SEQUENCE,
                                                   E2EStatus.SYNC)) != errors_before
            valid = y_ok is not None and not broken and stroke[0] <= y_ok <= stroke[1]
            t = k * TS
            row = loop.service(t)
            if row is None:
                row = loop.service(t + 0.5 * TS)
            assert row is not None
            sent = []
            while (m := peer.recv(timeout=0.0)) is not None:
                f = checker.decode(m)               # raises on any invalid frame from the loop
                if f.name == "ValveCommand":
                    sent.append(int(f.signals["ValveState"]))
            assert len(sent) == 1 and sent[0] in (VENT, HOLD, FILL)
            if not valid:
                assert sent == [HOLD] and row.mode in (Mode.FAILSAFE, Mode.INIT), (k, row)
            modes[row.mode] += 1
        loop.close()
        summary = loop.summary()
        assert summary["counters"]["cycles"] == len(cycles)
        _FUZZ_LOOP.setdefault("modes", collections.Counter()).update(modes)
    finally:
        bus.shutdown()
        peer.shutdown()


def test_the_decision_pipeline_decides_resolves_settles_then_recovers_in_that_order(problem):
    """One place for the valve decision (runtime.state.DecisionPipeline): the settling cycles keep
    the failsafe valve over the controller's move, the recovery overrides both outside the limits,
    a failing controller skips the recovery and restarts the settling."""
    from runtime.state import DecisionPipeline

    cfg = RuntimeConfig()
    n = cfg.failsafe.resume_cycles
    ctrl = FixedController(FILL, feasible=False)                # infeasible: resolve gives [controller] infeasible
    pipe = DecisionPipeline(ctrl, cfg, problem)
    inside, above = 0.5 * (problem.y_min + problem.y_max), problem.y_max + 1e-3
    xt = [0.0, 0.0, P_HOLD, 0.01]
    for _ in range(n):                                 # settling: failsafe valve, Mode INIT
        _, u, mode, _ = pipe.decide(xt, False, inside)
        assert (u, mode) == (cfg.failsafe_valve, Mode.INIT)
    assert ctrl.resets == 1                            # reset once, when control resumes
    _, u, mode, faults = pipe.decide(xt, False, inside)
    assert (u, mode) == (HOLD, Mode.INFEASIBLE) and faults & Fault.INFEASIBLE_LEAF   # resolved
    _, u, mode, faults = pipe.decide(xt, False, above)
    assert (u, mode) == (VENT, Mode.INFEASIBLE) and faults & Fault.CONSTRAINT_RECOVERY  # recovered
    pipe.fail_safe()                                   # a failsafe period: settle again, recovery still on
    _, u, mode, faults = pipe.decide(xt, False, above)  # settled to FAILSAFE first, then recovered
    assert (u, mode) == (VENT, Mode.OUT_OF_DOMAIN) and pipe.resume == n - 1
    ctrl.fail = True                                   # a controller error: failsafe, no recovery
    _, u, mode, faults = pipe.decide(xt, False, above)
    assert (u, mode, faults) == (cfg.failsafe_valve, Mode.FAILSAFE, 0)
    assert pipe.controller_errors == 1 and pipe.resume == n
