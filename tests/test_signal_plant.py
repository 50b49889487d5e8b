"""The plant node of any problem (plant_emulator.signal_node) with the DC motor's contract and
plant model (examples/dc_motor), on python-can's virtual bus, driven in lockstep."""
from __future__ import annotations

import sys

import can
import numpy as np
import pytest

from dbc.codec import FrameDecoder, FrameEncoder
from dbc.contract import load_contract
from dbc.errors import ContractTableError
from plant_emulator.can_node import CanPlantNode
from plant_emulator.clock import LockstepClock, RealtimeClock
from plant_emulator.errors import PlantConfigError
from plant_emulator.faults import FaultInjector, InjectedFault
from plant_emulator.node import PlantNode
from plant_emulator.recorder import Recorder, load_recording
from plant_emulator.signal_node import SignalPlantNode, truth_columns

from support import ROOT, virtual_bus

MOTOR = ROOT / "examples" / "dc_motor"
#: dc_motor.toml's [plant] table and Ts
PRM = {"tau": 0.05, "omega_max": 10.0, "L_a": 1.0e-3, "R_a": 1.0, "T_c": 0.05, "Ts": 0.01}
TS = 0.01
RESOLUTION = 1e-4          # MotorFeedback.Angle: scale 0.0001 rad
FORWARD, BRAKE, REVERSE = 1, 0, -1      # level values; raw 2, 1, 0 (the DBC's Drive choices)
S0 = (1.0, 0.0)            # shaft at 1 rad, at rest


@pytest.fixture(scope="module")
def contract():
    return load_contract(MOTOR / "dc_motor.contract.toml")


@pytest.fixture(scope="module")
def plant():
    sys.path.insert(0, str(MOTOR))
    try:
        import dc_motor
    finally:
        sys.path.remove(str(MOTOR))
    return dc_motor.plant(PRM)


class Rows:
    """A ground-truth sink keeping the rows."""

    def __init__(self):
        self.rows = []

    def write(self, row):
        self.rows.append(tuple(row))


class Controller:
    """The controller's side of the bus: decodes the plant's frames, sends MotorCommand frames
    (through a FaultInjector with ``faults``)."""

    def __init__(self, bus, contract, faults=()):
        self.bus = bus
        self.encoder = FrameEncoder(contract.db)
        self.decoder = FrameDecoder(contract.db)
        self.faults = FaultInjector(faults, db=contract.db)
        self.frames = []

    def read(self):
        while (msg := self.bus.recv(timeout=0.0)) is not None:
            self.frames.append(self.decoder.decode(msg))

    def send(self, level, t):
        raw = {FORWARD: 2, BRAKE: 1, REVERSE: 0}[level]
        msg = self.faults.encode(self.encoder, "MotorCommand", {"Drive": raw}, t)
        if msg is not None:
            self.bus.send(msg)


def make(channel, contract, plant, ctrl_faults=(), **kwargs):
    node = SignalPlantNode(virtual_bus(channel, receive_own_messages=False, preserve_timestamps=True),
                           contract, plant, ("theta", "omega"), S0, **kwargs)
    ctrl = Controller(virtual_bus(channel, receive_own_messages=False),
                      contract, ctrl_faults)
    return node, ctrl


def run(node, ctrl, levels):
    """Lockstep: per sample the controller reads, answers with ``levels[k]`` (None: silence)."""
    node.start()
    for level in levels:
        ctrl.read()
        if level is not None:
            ctrl.send(level, node.t)
        node.poll_commands(timeout=0.5 if level is not None else 0.0)
        node.step_sample()
    ctrl.read()


def model_run(plant, levels):
    """The plant model alone: ``levels`` held one sample each from S0 (the node's calls, but for
    the last bits of the durations: the node steps from k Ts to (k + 1) Ts)."""
    x = plant.initial(np.array(S0))
    for level in levels:
        x = plant.advance(x, level, TS)
    return x


def test_forward_raises_the_angle_as_the_model_says(channel, contract, plant):
    """0.1 s of FORWARD from rest: the node's state is the model's, the shaft turned ~0.54 rad."""
    node, ctrl = make(channel, contract, plant)
    run(node, ctrl, [FORWARD] * 10)
    expected = model_run(plant, [FORWARD] * 10)
    assert node.t == pytest.approx(0.1) and node.applied_level == FORWARD
    assert node.x == pytest.approx(expected, rel=1e-12, abs=1e-12)
    # the design model (no friction, no inductance) turns 10 (0.1 - 0.05 (1 - e^-2)) = 0.568 rad
    assert 0.5 < expected[0] - S0[0] < 0.568
    assert ctrl.frames[-1].signals["Angle"] == pytest.approx(expected[0], abs=RESOLUTION / 2 + 1e-12)
    assert node.stats.commands_valid == 10 and not node.rejections


def test_frames_at_the_cycle_time_with_e2e_and_scaling(channel, contract, plant):
    """One MotorFeedback per 10 ms sample, AliveCounter +1 mod 16, CRC accepted by the
    decoder, Angle the true theta of that instant within half the resolution."""
    rows = Rows()
    node, ctrl = make(channel, contract, plant, recorder=rows)
    run(node, ctrl, [FORWARD] * 20)
    frames = ctrl.frames
    assert len(frames) == 21 and node.stats.frames_sent["MotorFeedback"] == 21
    assert [f.timestamp for f in frames] == pytest.approx([k * TS for k in range(21)])
    assert [f.counter for f in frames] == [k % 16 for k in range(21)]
    assert all(f.lost == 0 for f in frames) and not ctrl.decoder.rejections
    assert [r[0] for r in rows.rows] == pytest.approx([f.timestamp for f in frames])
    err = [f.signals["Angle"] - r[1] for f, r in zip(frames, rows.rows)]
    assert max(abs(e) for e in err) <= RESOLUTION / 2 + 1e-12


def test_noise_is_seeded_and_of_its_std(channel, contract, plant):
    """Brake at rest (the shaft sticks): 200 frames scatter around 1 rad with std 0.01 rad."""
    runs = []
    for i in range(2):
        node, ctrl = make(f"{channel}-{i}", contract, plant, noise={"MotorFeedback.Angle": 0.01}, seed=4)
        run(node, ctrl, [BRAKE] * 199)
        runs.append(np.array([f.signals["Angle"] for f in ctrl.frames]))
    assert runs[0].tolist() == runs[1].tolist()
    assert np.std(runs[0] - S0[0]) == pytest.approx(0.01, rel=0.2)
    assert abs(np.mean(runs[0] - S0[0])) < 3 * 0.01 / np.sqrt(200)


def test_a_corrupted_crc_command_is_rejected_and_counted(channel, contract, plant):
    """FORWARD for 3 samples, then a REVERSE with a bad CRC: counted, not obeyed."""
    corrupt = InjectedFault("corrupt_crc", "MotorCommand", start=0.03, stop=0.035, db=contract.db)
    node, ctrl = make(channel, contract, plant, ctrl_faults=[corrupt])
    run(node, ctrl, [FORWARD, FORWARD, FORWARD, REVERSE])
    assert node.rejections == {"bad_crc": 1} and node.stats.commands_valid == 3
    assert node.applied_level == FORWARD and node.commanded_level == FORWARD
    assert node.x == pytest.approx(model_run(plant, [FORWARD] * 4), rel=1e-12, abs=1e-12)


def test_silence_applies_the_failsafe_level_after_the_hold_time(channel, contract, plant):
    """One FORWARD at t = 0, then none: FORWARD acts 50 ms (5 command cycles), then BRAKE;
    the missing command counts as a timeout after 25 ms."""
    rows = Rows()
    node, ctrl = make(channel, contract, plant, recorder=rows)
    run(node, ctrl, [FORWARD] + [None] * 9)
    assert node.hold_time == pytest.approx(0.05) and node.command_timeout == pytest.approx(0.025)
    applied = {round(r[0], 3): r[-1] for r in rows.rows}
    assert [applied[round(k * TS, 3)] for k in range(1, 11)] == [FORWARD] * 4 + [BRAKE] * 6
    assert node.rejections["timeout"] == 1 and node.stats.failsafe_entries == 1
    assert node.time_since_valid_command == pytest.approx(0.1)
    assert contract.command.failsafe == BRAKE and node.applied_level == BRAKE


def test_a_repeated_command_counter_applies_the_failsafe_level_at_once(channel, contract, plant):
    repeat = InjectedFault("repeat_counter", "MotorCommand", start=0.02, stop=0.025, db=contract.db)
    node, ctrl = make(channel, contract, plant, ctrl_faults=[repeat])
    run(node, ctrl, [FORWARD, FORWARD, FORWARD])
    assert node.rejections["counter"] == 1 and node.stats.sequence_failsafes == 1
    assert node.applied_level == BRAKE
    assert node.x == pytest.approx(model_run(plant, [FORWARD, FORWARD, BRAKE]), rel=1e-12, abs=1e-12)


def test_a_drop_fault_drops_sensor_frames(channel, contract, plant):
    """Drop in [0.03, 0.06) s: the frames of 30, 40 and 50 ms are missing, the counter goes on."""
    drop = {"kind": "drop", "message": "MotorFeedback", "start": 0.03, "stop": 0.06}
    node, ctrl = make(channel, contract, plant, faults=[drop])
    run(node, ctrl, [FORWARD] * 8)
    stamps = [round(f.timestamp, 3) for f in ctrl.frames]
    assert stamps == [0.0, 0.01, 0.02, 0.06, 0.07, 0.08]
    assert [f.counter for f in ctrl.frames] == [0, 1, 2, 3, 4, 5]
    assert node.faults.applied[("drop", "MotorFeedback")] == 3
    assert node.stats.frames_sent["MotorFeedback"] == 6


def test_the_lockstep_clock_drives_it_and_the_truth_is_a_recording(channel, contract, plant, tmp_path):
    path = tmp_path / "truth.csv"
    with Recorder(path, columns=truth_columns(plant.state_names), flush_every=1) as rec:
        node, _ = make(channel, contract, plant, recorder=rec)
        stats = LockstepClock(answer_timeout=None).run(node, 0.05)
    truth = load_recording(path)
    assert stats.samples == 5 and node.t == pytest.approx(0.05)
    assert list(truth) == ["t", "theta", "omega", "i", "u_cmd", "u_applied"]
    assert truth["t"] == pytest.approx([0.0, 0.01, 0.02, 0.03, 0.04, 0.05])
    assert truth["u_applied"].tolist() == [BRAKE] * 6      # no command yet: the failsafe level
    assert truth["theta"] == pytest.approx([S0[0]] * 6)     # braked at rest, friction holds it


def test_the_realtime_clock_drives_it(channel, contract, plant):
    """30 ms on the wall clock: 3 samples, the frames of 0, 10, 20 and 30 ms (no timing asserted)."""
    node, ctrl = make(channel, contract, plant)
    stats = RealtimeClock().run(node, 0.03)
    ctrl.read()
    assert stats.samples == 3 and node.t == pytest.approx(0.03)
    assert [round(f.timestamp, 3) for f in ctrl.frames] == [0.0, 0.01, 0.02, 0.03]


def test_contract_and_settings_errors_are_one_line(channel, contract, plant):
    bus = virtual_bus(channel)
    cases = [
        (ContractTableError, dict(measured_names=("phi", "omega")),
         "[plant] \"MotorFeedback.Angle\": the plant measures no state 'theta' (its states: phi, omega)"),
        (PlantConfigError, dict(noise={"MotorFeedback.Current": 0.1}), "noise: 'MotorFeedback.Current' is not"),
        (PlantConfigError, dict(s0=(1.0,)), "s0: expected 2 finite values (theta, omega)"),
        (PlantConfigError, dict(sample_time=0.003), "does not divide the MotorFeedback cycle time 0.01 s"),
        (PlantConfigError, dict(faults=[{"kind": "drop", "message": "MotorCommand"}]),
         "'MotorCommand' is not a message the plant sends"),
        (PlantConfigError, dict(faults=[{"kind": "drop", "message": "ClutchPosition"}]),
         "faults[0]: fault drop: unknown message 'ClutchPosition'"),
        (PlantConfigError, dict(hold_time=0.01, delay=0.02), "hold_time: 0.01 s must exceed the delay 0.02 s"),
    ]
    for error, change, text in cases:
        args = {"measured_names": ("theta", "omega"), "s0": S0, **change}
        with pytest.raises(error) as info:
            SignalPlantNode(bus, contract, plant, args.pop("measured_names"), args.pop("s0"), **args)
        assert text in str(info.value) and "\n" not in str(info.value)


def test_a_contract_without_a_source_for_a_sensor_signal_is_refused(channel, plant, tmp_path):
    text = (MOTOR / "dc_motor.contract.toml").read_text()
    (tmp_path / "dc_motor.dbc").write_text((MOTOR / "dc_motor.dbc").read_text())
    (tmp_path / "no_plant.contract.toml").write_text(text.split("[plant]")[0])
    bare = load_contract(tmp_path / "no_plant.contract.toml")
    with pytest.raises(ContractTableError, match=r'\[plant\] "MotorFeedback.Angle": missing: the plant '
                                                 r'emulator has no source') as info:
        SignalPlantNode(virtual_bus(channel), bare, plant, ("theta", "omega"), S0)
    assert "\n" not in str(info.value)


def test_both_plant_nodes_are_one_can_node():
    """The protocol, command handling and publication are CanPlantNode's alone: neither node
    defines them again; each adds only its plant (the hooks)."""
    shared = {"start", "step_sample", "receive", "poll_commands", "handle_message", "summary",
              "_update_level", "_advance_to", "_check_missing", "_publish", "_send"}
    hooks = {"_integrate", "_measure", "_signals", "_truth_row", "_command_level"}
    for cls in (PlantNode, SignalPlantNode):
        assert issubclass(cls, CanPlantNode)
        assert not shared & set(vars(cls)), cls.__name__
        assert hooks <= set(vars(cls)), cls.__name__


class FailingBus:
    """A bus whose every recv and send raises (a garbled datagram, a full queue)."""

    def recv(self, timeout=None):
        raise OSError("could not unpack received message")

    def send(self, msg, timeout=None):
        raise can.CanError("transmit buffer full")


def test_a_failing_bus_is_counted_not_raised(contract, plant):
    """3 samples on a bus that fails both ways: 4 MotorFeedback frames not sent, 3 failed
    receives, the same summary keys as the clutch's node; the plant runs on (failsafe BRAKE)."""
    node = SignalPlantNode(FailingBus(), contract, plant, ("theta", "omega"), S0)
    node.start()
    for _ in range(3):
        assert node.poll_commands() == 0
        node.step_sample()
    assert node.stats.tx_errors == 4 and node.stats.rx_errors == 3 and not node.stats.frames_sent
    assert node.applied_level == BRAKE and node.x == pytest.approx(model_run(plant, [BRAKE] * 3))
    summary = node.summary()
    assert summary["tx_errors"] == 4 and summary["rx_errors"] == 3 and summary["samples"] == 3
    clutch = PlantNode(FailingBus())
    assert set(summary) == set(clutch.summary())
