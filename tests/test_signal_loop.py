"""The contract-driven control loop (runtime.signal_loop.SignalLoop) of the DC motor
(examples/dc_motor: its contract table, DBC and shipped tree) on python-can's virtual bus.

The test plays the drive (MotorFeedback) and the host (MotorReference) with frames encoded by
the motor's DBC, drives ``loop.service(t)`` in lockstep at Ts = 10 ms and decodes what the loop
sends back (MotorCommand, MotorStatus).
"""
from __future__ import annotations

import importlib
import math
import uuid

import pytest

from dbc.codec import FrameDecoder, FrameEncoder
from dbc.contract import load_contract
from runtime.controllers import ExplicitController
from runtime.signal_loop import SignalLoop, columns, problem_facts
from runtime.tree import TreeArtifact

from support import DC_CONTRACT, DC_TREE, dc_contract_variant, virtual_bus

TS = 0.01
ANGLE_LSB = 1e-4           # MotorFeedback.Angle, MotorReference.Reference: scale 0.0001 rad
SPEED_LSB = 1e-3           # MotorFeedback.Speed: scale 0.001 rad/s
#: raw values of MotorCommand.Drive (the DBC's VAL_ table) and of the levels they carry
REVERSE_RAW, BRAKE_RAW, FORWARD_RAW = 0, 1, 2
REVERSE, BRAKE, FORWARD = -1, 0, 1
#: MotorStatus.Mode (the DBC's VAL_ table)
INIT, RUN, FAILSAFE, OUT_OF_DOMAIN, INFEASIBLE, STOPPED = range(6)
#: MotorStatus.FaultBits (the DBC comment's ``bitN NAME`` list)
MESSAGE_TIMEOUT = 1 << 0
CRC_ERROR = 1 << 3
COUNTER_ERROR = 1 << 4
OUT_OF_DOMAIN_BIT = 1 << 5
SENSOR_IMPLAUSIBLE = 1 << 10
CONSTRAINT_RECOVERY = 1 << 11
REFERENCE_IMPLAUSIBLE = 1 << 15
SETTLING = 2               # [failsafe] resume_cycles: the cycles after a start that send the failsafe level


@pytest.fixture(scope="module")
def tree():
    return TreeArtifact.load(DC_TREE)


@pytest.fixture(scope="module")
def contract():
    return load_contract(DC_CONTRACT)


class Cycle:
    """One cycle as the loop recorded it and as it went out on the bus."""

    def __init__(self, row: tuple, param_names: tuple[str, ...], frames: list):
        self.rec = dict(zip(columns(param_names), row))
        self.xt = {n: self.rec[f"x_{n}"] for n in param_names}
        self.commands = [f.signals["Drive"] for f in frames if f.name == "MotorCommand"]
        self.status = [dict(f.signals) for f in frames if f.name == "MotorStatus"]

    @property
    def drive(self) -> int:
        """The one Drive raw value the cycle sent."""
        assert len(self.commands) == 1, self.commands
        return int(self.commands[0])

    @property
    def mode(self) -> int:
        assert len(self.status) == 1, self.status
        return int(self.status[0]["Mode"])

    @property
    def faults(self) -> int:
        return int(self.status[0]["FaultBits"])


class Motor:
    """The drive and the host on one virtual bus with the loop, in lockstep (``keys``: SecOC, all nodes)."""

    def __init__(self, tree: TreeArtifact, contract, channel: str | None = None, keys=None):
        channel = channel or f"signal-loop-{uuid.uuid4().hex}"
        self.facts = problem_facts(tree)
        self.contract = contract
        self.loop = SignalLoop(virtual_bus(channel), ExplicitController(tree), contract, self.facts,
                               deadline_check=False, keys=keys)
        self.bus = virtual_bus(channel)
        self.enc = FrameEncoder(contract.db, keys=keys)
        self.dec = FrameDecoder(contract.db, keys=keys)
        self.k = 0
        self.last_feedback = None

    @property
    def t(self) -> float:
        return self.k * TS

    def send_feedback(self, angle: float, speed: float = 0.0):
        self.last_feedback = self.enc.encode("MotorFeedback", {"Angle": angle, "Speed": speed})
        self.bus.send(self.last_feedback)

    def send_reference(self, r: float):
        self.bus.send(self.enc.encode("MotorReference", {"Reference": r}))

    def received(self) -> list:
        out = []
        while (msg := self.bus.recv(timeout=0.0)) is not None:
            out.append(self.dec.decode(msg))
        return out

    def service(self, t: float | None = None) -> Cycle | None:
        """The loop's turn at ``t`` (default: the current sample); the cycle it ran, if any."""
        row = self.loop.service(self.t if t is None else t)
        frames = self.received()
        if row is None:
            assert not frames
            return None
        return Cycle(row, self.facts.param_names, frames)

    def step(self, angle: float = 1.0, speed: float = 0.0, r: float | None = 1.0, *,
             feedback: bool = True) -> Cycle | None:
        """One sample: the reference (unless None), the feedback frame, the loop's turn; next sample."""
        if r is not None:
            self.send_reference(r)
        if feedback:
            self.send_feedback(angle, speed)
        cycle = self.service()
        self.k += 1
        return cycle

    def settle(self, n: int = 5, **kw) -> list[Cycle]:
        """``n`` samples of the same frames (``kw`` as :meth:`step`)."""
        return [self.step(**kw) for _ in range(n)]


@pytest.fixture
def motor(tree, contract):
    m = Motor(tree, contract)
    yield m


@pytest.fixture
def motor_with(tree, tmp_path):
    """A Motor whose contract is the shipped one with one text replaced (closed after the test)."""
    made = []

    def make(old: str, new: str) -> Motor:
        made.append(Motor(tree, load_contract(dc_contract_variant(tmp_path, old, new))))
        return made[-1]

    yield make
    for m in made:
        m.loop.close()


# --------------------------------------------------------------------------- x~ from the sources
def test_error_signal_and_reference_make_the_state(motor):
    """e = r - Angle, omega = Speed, r = Reference (the shipped table), y = Angle."""
    c = motor.step(angle=1.0, speed=0.3, r=1.2)
    assert c.xt["e"] == pytest.approx(0.2, abs=2 * ANGLE_LSB)
    assert c.xt["omega"] == pytest.approx(0.3, abs=SPEED_LSB)
    assert c.xt["r"] == pytest.approx(1.2, abs=ANGLE_LSB)
    assert c.rec["y"] == pytest.approx(1.0, abs=ANGLE_LSB) and c.rec["r"] == pytest.approx(1.2, abs=ANGLE_LSB)
    assert c.rec["trigger"] == 1 and c.rec["leaf"] >= 0


OMEGA_FROM_ANGLE = ('omega = { signal = "MotorFeedback.Speed" }',
                    'omega = { derivative = "MotorFeedback.Angle", noise = 0.0, acceleration = 1.0 }')


def test_a_derivative_source_is_the_difference_quotient(motor_with):
    """noise = 0: omega is (Angle_k - Angle_k-1) / Ts; a ramp of 1 rad/s gives 1 rad/s (the first
    sample 0: no rate known yet), whatever the Speed signal says."""
    m = motor_with(*OMEGA_FROM_ANGLE)
    omegas = [m.step(angle=0.5 + 1.0 * m.t, speed=-7.0, r=1.0).xt["omega"] for _ in range(8)]
    assert omegas[0] == 0.0
    assert omegas[1:] == pytest.approx([1.0] * 7, abs=1e-9)


def test_a_lost_feedback_frame_makes_a_two_sample_difference(motor_with):
    """A frame lost on the bus (its AliveCounter skipped, within E2EMaxDeltaCounter 2): the rate
    is the difference over 2 Ts, still 1 rad/s on a 1 rad/s ramp."""
    m = motor_with(*OMEGA_FROM_ANGLE)
    for _ in range(4):
        m.step(angle=0.5 + m.t, r=1.0)
    m.enc.encode("MotorFeedback", {"Angle": 0.5 + m.t, "Speed": 0.0})   # sample 4: encoded, never arrives
    m.k += 1                                     # (and the loop is not asked in between)
    c = m.step(angle=0.5 + m.t, r=1.0)
    assert c.rec["lost"] == 1
    assert c.xt["omega"] == pytest.approx(1.0, abs=1e-9)


HOOKS = '''
calls = []

def speed(values, t):
    calls.append((dict(values), t))
    return 2.0 * values["MotorFeedback.Speed"]

class Count:
    instances = 0

    def __init__(self):
        Count.instances += 1
        self.n = 0

    def __call__(self, values, t):
        self.n += 1
        return 0.25 * self.n

def broken(values, t):
    raise ZeroDivisionError("the user's bug")

flaky_calls = 0

def flaky(values, t):
    global flaky_calls
    flaky_calls += 1
    if flaky_calls % 2:
        raise RuntimeError("every other call")
    return 0.0
'''


@pytest.fixture
def hooks(tmp_path, monkeypatch):
    """A module of hooks on sys.path (a fresh name per test: no cached import)."""
    name = f"motor_hooks_{uuid.uuid4().hex}"
    (tmp_path / f"{name}.py").write_text(HOOKS)
    monkeypatch.syspath_prepend(str(tmp_path))
    return name


def hook_motor(motor_with, hooks, attr):
    return motor_with('omega = { signal = "MotorFeedback.Speed" }',
                      f'omega = {{ hook = "{hooks}:{attr}", unit = "rad/s" }}')


def test_a_hook_function_gets_the_latest_values_and_the_loop_time(motor_with, hooks):
    m = hook_motor(motor_with, hooks, "speed")
    cycles = [m.step(angle=1.0, speed=0.5, r=1.2) for _ in range(3)]
    assert [c.xt["omega"] for c in cycles] == pytest.approx([1.0] * 3, abs=2 * SPEED_LSB)
    calls = importlib.import_module(hooks).calls
    assert [t for _, t in calls] == pytest.approx([0.0, 0.01, 0.02])
    values = calls[-1][0]
    assert values["MotorFeedback.Angle"] == pytest.approx(1.0, abs=ANGLE_LSB)
    assert values["MotorReference.Reference"] == pytest.approx(1.2, abs=ANGLE_LSB)


def test_a_hook_class_is_instantiated_once_and_keeps_its_state(motor_with, hooks):
    m = hook_motor(motor_with, hooks, "Count")
    omegas = [m.step().xt["omega"] for _ in range(4)]
    assert omegas == [0.25, 0.5, 0.75, 1.0]
    assert importlib.import_module(hooks).Count.instances == 1


def test_a_failing_hook_gives_the_failsafe_level_and_the_loop_goes_on(motor_with, hooks):
    m = hook_motor(motor_with, hooks, "broken")
    cycles = m.settle(5)
    assert [c.drive for c in cycles] == [BRAKE_RAW] * 5
    assert all(c.rec["leaf"] == -1 for c in cycles)
    assert m.loop.counters.controller_errors == 5 and m.loop.counters.cycles == 5


def test_every_hook_failure_stays_counted(motor_with, hooks):
    """A hook that fails every other call: the failures stay in the counters (summary.json)."""
    m = hook_motor(motor_with, hooks, "flaky")
    cycles = m.settle(6)
    assert [c.rec["leaf"] >= 0 for c in cycles] == [False, True] * 3
    assert m.loop.counters.controller_errors == 3


# --------------------------------------------------------------------------- command and status frames
@pytest.mark.parametrize("angle, r, level, raw", [(1.0, 1.2, FORWARD, FORWARD_RAW),
                                                  (1.2, 1.0, REVERSE, REVERSE_RAW),
                                                  (1.2, 1.2, BRAKE, BRAKE_RAW)])
def test_the_command_frame_carries_the_dbc_raw_value_of_the_level(motor, angle, r, level, raw):
    motor.settle(SETTLING, angle=angle, r=r)
    c = motor.step(angle=angle, r=r)
    assert c.rec["u"] == level and c.drive == raw
    assert c.status == [{"Mode": RUN, "FaultBits": 0, "LeafIndex": c.rec["leaf"]}]


def test_the_start_sends_the_failsafe_level_in_mode_init(motor):
    """The settling cycles after the start: BRAKE in Mode INIT although the tree says FORWARD."""
    cycles = motor.settle(SETTLING + 1, angle=1.0, r=1.2)
    assert [(c.drive, c.mode) for c in cycles] == [(BRAKE_RAW, INIT)] * SETTLING + [(FORWARD_RAW, RUN)]
    assert all(c.rec["u"] == BRAKE for c in cycles[:SETTLING])


def test_close_sends_brake_and_a_stopped_status(motor):
    motor.settle(SETTLING + 1, angle=1.0, r=1.2)      # driving FORWARD
    motor.loop.close()
    frames = motor.received()
    assert [(f.name, f.signals.get("Drive")) for f in frames][0] == ("MotorCommand", BRAKE_RAW)
    status = [f.signals for f in frames if f.name == "MotorStatus"]
    assert status[-1]["Mode"] == STOPPED and status[-1]["LeafIndex"] == 16777215


# --------------------------------------------------------------------------- safety
def test_a_silent_drive_gives_brake_from_the_first_deadline_cycle(motor):
    """MotorFeedback timeout = 0 frames: the first watchdog cycle (Ts + grace after the last frame)
    sends BRAKE with Mode FAILSAFE and MESSAGE_TIMEOUT; so does every one after it."""
    motor.settle(SETTLING + 1, angle=1.0, r=1.2)
    cycles = [c for c in (motor.step(r=1.2, feedback=False) for _ in range(5)) if c is not None]
    assert len(cycles) == 4                      # the sample right after the last frame is inside the grace
    for c in cycles:
        assert c.rec["trigger"] == 0 and c.drive == BRAKE_RAW and c.mode == FAILSAFE
        assert c.faults & MESSAGE_TIMEOUT and c.status[0]["LeafIndex"] == 16777215
    assert motor.loop.counters.failsafe_cycles == 4


def test_control_resumes_after_the_settling_cycles(motor):
    motor.settle(SETTLING + 1, angle=1.0, r=1.2)
    for _ in range(3):
        motor.step(r=1.2, feedback=False)
    back = motor.settle(SETTLING + 1, angle=1.0, r=1.2)
    assert [(c.drive, c.mode) for c in back] == [(BRAKE_RAW, FAILSAFE)] * SETTLING + [(FORWARD_RAW, RUN)]
    assert back[0].faults == 0


def test_a_stale_reference_gives_brake_after_its_five_frames(motor):
    """MotorReference timeout = 5 frames: five samples without it still control, the sixth is
    failsafe with MESSAGE_TIMEOUT (the DBC's one timeout bit for every message)."""
    motor.settle(SETTLING + 1, angle=1.0, r=1.2)
    cycles = [motor.step(angle=1.0, r=None) for _ in range(7)]
    assert [c.mode for c in cycles] == [RUN] * 5 + [FAILSAFE] * 2
    assert [c.drive for c in cycles] == [FORWARD_RAW] * 5 + [BRAKE_RAW] * 2
    assert cycles[5].faults & MESSAGE_TIMEOUT and not cycles[4].faults


@pytest.mark.parametrize("angle, r, bit", [(3.3, 2.5, SENSOR_IMPLAUSIBLE),     # [plausibility] [-0.2, 3.2]
                                           (-0.3, 0.5, SENSOR_IMPLAUSIBLE),
                                           (1.0, 3.1, REFERENCE_IMPLAUSIBLE)])  # the reference: [0, 3]
def test_an_implausible_signal_gives_brake(motor, angle, r, bit):
    motor.settle(SETTLING + 1, angle=1.0, r=1.2)
    c = motor.step(angle=angle, r=r)
    assert c.drive == BRAKE_RAW and c.mode == FAILSAFE and c.faults & bit
    assert c.rec["leaf"] == -1 and math.isnan(c.xt["e"])
    assert motor.loop.counters.implausible_cycles == 1


@pytest.mark.parametrize("live", [True, False])
def test_a_replayed_feedback_frame_gives_brake_in_the_cycle_that_sees_it(motor, live):
    """The previous MotorFeedback frame again (same AliveCounter and CRC): E2E REPEATED.
    Beside the live frame: that frame's own cycle is failsafe with COUNTER_ERROR; instead of
    it: the deadline cycle (Ts + grace after the last valid frame), with MESSAGE_TIMEOUT too.
    Fresh frames control again after the settling cycles."""
    motor.settle(SETTLING + 1, angle=1.0, r=1.2)
    motor.send_reference(1.2)
    motor.bus.send(motor.last_feedback)          # the replay
    if live:
        motor.send_feedback(1.0)
        c = motor.service()
        assert c.rec["trigger"] == 1 and c.faults == COUNTER_ERROR
    else:
        assert motor.service() is None           # a rejected frame starts no cycle
        c = motor.service(motor.t + 0.5 * TS)    # the deadline
        assert c.rec["trigger"] == 0 and c.faults == COUNTER_ERROR | MESSAGE_TIMEOUT
    motor.k += 1
    assert c.drive == BRAKE_RAW and c.mode == FAILSAFE
    assert motor.loop.counters.sequence_failsafe_cycles == 1
    assert motor.loop.summary()["e2e"]["MotorFeedback"]["repeated"] == 1
    after = motor.settle(SETTLING + 1, angle=1.0, r=1.2)
    assert [(c.drive, c.mode) for c in after] == [(BRAKE_RAW, FAILSAFE)] * SETTLING + [(FORWARD_RAW, RUN)]


def test_a_feedback_frame_with_a_bad_crc_is_never_the_state(motor):
    """Angle 2.9 with its Crc byte inverted: rejected (no cycle of its own), the deadline cycle is
    failsafe with CRC_ERROR and MESSAGE_TIMEOUT, and 2.9 never reaches the record."""
    motor.settle(SETTLING + 1, angle=1.0, r=1.2)
    motor.send_reference(1.2)
    msg = motor.enc.encode("MotorFeedback", {"Angle": 2.9, "Speed": 0.0})
    msg.data[0] ^= 0xFF
    motor.bus.send(msg)
    assert motor.service() is None
    c = motor.service(motor.t + 0.5 * TS)
    assert c.drive == BRAKE_RAW and c.mode == FAILSAFE and c.faults == CRC_ERROR | MESSAGE_TIMEOUT
    assert math.isnan(c.rec["y"]) and motor.loop.summary()["rejections"] == {"bad_crc": 1}


@pytest.mark.parametrize("angle, speed, r, level, raw, mode", [
    (3.1, 0.0, 2.8, REVERSE, REVERSE_RAW, INFEASIBLE),       # above y_max = 3: an infeasible leaf (BRAKE)
    (3.05, -11.0, 2.9, REVERSE, REVERSE_RAW, OUT_OF_DOMAIN),  # above y_max, omega and r outside the box
                                                              # (the clamped leaf says FORWARD)
    (-0.1, 0.0, 0.2, FORWARD, FORWARD_RAW, INFEASIBLE),      # below y_min = 0: an infeasible leaf (BRAKE)
])
def test_outside_the_output_bounds_the_recovery_level_of_the_contract(motor, angle, speed, r, level, raw, mode):
    """[recovery] above_y_max = -1, below_y_min = 1 replace the decision of an infeasible leaf or
    an out-of-domain state; CONSTRAINT_RECOVERY and OUT_OF_DOMAIN on the bus."""
    motor.settle(SETTLING + 1, angle=1.0, r=1.2)
    c = motor.step(angle=angle, speed=speed, r=r)
    assert c.rec["u"] == level and c.drive == raw and c.mode == mode
    assert c.faults & CONSTRAINT_RECOVERY and c.faults & OUT_OF_DOMAIN_BIT
    assert motor.loop.summary()["recovery"]["cycles"] == 1


def test_the_recovery_applies_in_the_settling_cycles_of_the_start(motor):
    """Started above y_max: REVERSE at once (the recovery), not BRAKE in Mode INIT."""
    c = motor.step(angle=3.1, r=2.8)
    assert c.drive == REVERSE_RAW and c.faults & CONSTRAINT_RECOVERY


def test_the_cycle_record_names_every_column_once(tree):
    """The motor's x~ has an r of its own: cycles.csv still names each column once (a reader by
    name, e.g. qempc.logfiles.load_csv_record, keeps only the last of two)."""
    names = columns(problem_facts(tree).param_names)
    assert len(set(names)) == len(names), names


def test_status_fault_bits_of_several_timeouts_on_one_dbc_bit_are_that_bit():
    """POSITION_TIMEOUT and REFERENCE_TIMEOUT both map to the motor DBC's MESSAGE_TIMEOUT (bit 0): both
    at once still set that one bit (1), not a sum (2 would be bit 1, which the DBC does not define)."""
    from dbc.codec import Fault
    from runtime.signal_loop import _status_mapper

    signals = _status_mapper(load_contract(DC_CONTRACT))
    one = signals(1, int(Fault.POSITION_TIMEOUT), 5, 0.0, 0)
    both = signals(1, int(Fault.POSITION_TIMEOUT) | int(Fault.REFERENCE_TIMEOUT), 5, 0.0, 0)
    assert one["FaultBits"] == both["FaultBits"] == 1
    assert signals(1, 0, 5, 0.0, 0)["FaultBits"] == 0


AUTH_ERROR = 1 << 14       # MotorStatus.FaultBits bit14 (with a key file)


def test_with_keys_a_forged_or_unauthenticated_angle_is_dropped_and_fails_safe(tree, contract):
    """SecOC on your own contract (dc_motor.dbc's SecOC attributes, a key file of its DBC): the loop
    runs on the secured CAN FD frames; a classical MotorFeedback (the E2E is valid) and an FD frame
    with a wrong MAC are dropped and counted; the sample without a valid angle is a timeout failsafe
    (BRAKE) with AUTH_ERROR; the next authentic frame is used again."""
    from dbc.secoc import KeyRing

    keys = KeyRing.generate(contract.db)
    m = Motor(tree, contract, keys=keys)
    try:
        run = m.settle(6, angle=1.0, r=1.2)[-1]
        assert run.mode == RUN and run.drive == FORWARD_RAW and m.last_feedback.is_fd and len(m.last_feedback.data) == 20
        cycles = []
        for _ in range(2):                        # two samples of frames that must not count
            m.send_reference(1.2)
            m.bus.send(FrameEncoder(contract.db).encode("MotorFeedback", {"Angle": 2.9, "Speed": 0.0}))  # no key
            forged = m.enc.encode("MotorFeedback", {"Angle": 2.9, "Speed": 0.0})
            forged.data = bytearray(forged.data[:-1]) + bytes([forged.data[-1] ^ 1])       # MAC altered
            m.bus.send(forged)
            cycles.append(m.service())
            m.k += 1
        assert cycles[0] is None                  # within the grace after the last authentic frame
        wd = cycles[1]
        assert wd.rec["trigger"] == 0 and wd.mode == FAILSAFE and wd.drive == BRAKE_RAW
        assert wd.faults & AUTH_ERROR and wd.faults & MESSAGE_TIMEOUT and wd.xt["e"] != wd.xt["e"]
        assert m.loop.decoder.rejections == {"not_secured": 2, "bad_mac": 2}
        after = m.settle(SETTLING + 1, angle=1.0, r=1.2)
        assert after[-1].mode == RUN and after[-1].xt["e"] == pytest.approx(0.2)
    finally:
        m.loop.close()
        m.bus.shutdown()
