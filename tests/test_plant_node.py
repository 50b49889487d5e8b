"""The CAN plant node on python-can's virtual bus, driven in lockstep by a scripted controller."""
from __future__ import annotations

import re
import uuid

import can
import numpy as np
import pytest

import dbc
from support import virtual_bus
from dbc.codec import FrameDecoder, FrameEncoder, FrameError, e2e_crc
from plant_emulator.clock import LockstepClock, RealtimeClock
from plant_emulator.errors import PlantConfigError, RecordingError, ScenarioError
from plant_emulator.faults import FaultInjector, InjectedFault
from plant_emulator.node import CLOSED, PlantNode
from plant_emulator.nodeconfig import NodeConfig
from plant_emulator.params import ClutchParams
from plant_emulator.physics import FILL, HOLD, VENT, full_advance
from plant_emulator.recorder import Recorder, load_recording
from plant_emulator.scenarios import (BUILTIN_SEQUENCES, ScriptedCommander, ValveSequence,
                                      load_sequence, serve)

TS = 0.01
PUBLISHED = ("ClutchPosition", "ClutchPressure", "PlantTruth")



class ScriptedController:
    """Test controller: records every frame it receives, answers each sample with a command.

    ``faults`` corrupt its commands (through the node's FaultInjector); ``raw``
    maps a sample time to a function of the controller's encoder giving a
    hand-made frame, sent instead of the scripted one.
    """

    def __init__(self, bus, sequence, faults=(), raw=None):
        self.bus = bus
        self.sequence = sequence
        self.encoder = FrameEncoder()
        self.decoder = FrameDecoder()
        self.faults = FaultInjector(faults)
        self.raw = raw or {}
        self.received: list[can.Message] = []
        self.sent: list[can.Message] = []

    def drain(self):
        while (msg := self.bus.recv(timeout=0.0)) is not None:
            self.received.append(msg)

    def answer(self, t):
        self.drain()
        key = round(t / TS)
        if key in self.raw:
            msg = self.raw[key](self.encoder)
        else:
            msg = self.faults.encode(self.encoder, "ValveCommand",
                                     {"ValveState": self.sequence.valve_at(t)}, t)
        if msg is not None:
            msg.timestamp = t
            self.bus.send(msg)
            self.sent.append(msg)

    def decoded(self, name):
        """(timestamp, DecodedFrame) of the received frames of one message that decode, with the
        receiver's E2E check once per sample (its receive cycle) as a controller runs it."""
        out, sample = [], None
        for msg in self.received:
            if msg.arbitration_id != dbc.message(name).frame_id:
                continue
            k = round(msg.timestamp / TS)
            for _ in range(k - sample if sample is not None else 0):
                self.decoder.check(name)
            sample = k
            try:
                out.append(self.decoder.decode(msg))
            except FrameError:
                pass
        return out


def truth_at(rec, times):
    """Rows of the recording at the given times (exact sample instants)."""
    idx = np.searchsorted(rec["t"], np.asarray(times) - 1e-9)
    assert np.allclose(rec["t"][idx], times, atol=1e-9)
    return {k: v[idx] for k, v in rec.items()}


def run_lockstep(channel, tmp_path, sequence, config, duration=2.0, faults=(), raw=None,
                 log_name="bus.blf", params=None):
    with virtual_bus(channel, preserve_timestamps=True) as plant_bus, virtual_bus(channel, preserve_timestamps=True) as ctrl_bus, \
            Recorder(tmp_path / "truth.csv") as rec, can.Logger(str(tmp_path / log_name)) as logger:
        node = PlantNode(plant_bus, params, config, recorder=rec, bus_log=logger)
        ctrl = ScriptedController(ctrl_bus, sequence, faults, raw)
        stats = LockstepClock(answer_timeout=1.0).run(node, duration, on_sample=ctrl.answer)
        ctrl.drain()
    return node, ctrl, stats, load_recording(tmp_path / "truth.csv")


def test_lockstep_frames_match_truth_cycle_counters_crc_and_bus_log(channel, tmp_path):
    config = NodeConfig(seed=7)
    seq = BUILTIN_SEQUENCES["fill-hold-vent"]
    node, ctrl, stats, rec = run_lockstep(channel, tmp_path, seq, config)

    assert stats.samples == 200 and stats.answer_timeouts == 0
    assert node.t == pytest.approx(2.0)
    assert node.stats.commands_valid == 200 and not node.rejections
    # the plant really followed the commands: ~11 mm stroke, then back to the released stop
    assert 0.009 < rec["y"].max() < 0.014 and rec["y"][-1] < 1e-4

    res = {"Position": 1e-6, "PressureA": 10.0, "PressureB": 10.0, "Velocity": 1e-6, "FrictionState": 1e-9}
    for name in PUBLISHED:
        frames = ctrl.decoded(name)
        # every frame received decodes: CRC valid, counter +1 mod 16, no loss
        assert ctrl.decoder.rejections == {} and ctrl.decoder.lost[name] == 0
        assert 199 <= len(frames) <= 201
        ts = np.array([f.timestamp for f in frames])
        assert ts[0] == 0.0 and np.allclose(np.diff(ts), TS, atol=1e-9)   # cycle time, simulated
        counters = np.array([f.counter for f in frames])
        assert np.all((np.diff(counters) % 16) == 1) and counters[0] == 0
        truth = truth_at(rec, ts)
        if name == "ClutchPosition":
            err = np.array([f.signals["Position"] for f in frames]) - truth["y"]
            sigma = config.position_noise
        elif name == "ClutchPressure":
            err = np.concatenate([np.array([f.signals["PressureA"] for f in frames]) - truth["p_A"],
                                  np.array([f.signals["PressureB"] for f in frames]) - truth["p_B"]])
            sigma = config.pressure_noise
        else:
            for sig, col in (("Velocity", "v"), ("FrictionState", "z")):
                err = np.array([f.signals[sig] for f in frames]) - truth[col]
                assert np.max(np.abs(err)) <= 0.5 * res[sig] * (1 + 1e-6)     # quantization only
            assert [f.signals["AppliedValve"] for f in frames] == list(truth["u_applied"])
            continue
        # within DBC resolution + noise; and the noise is there, with the configured size
        assert np.max(np.abs(err)) <= 0.5 * res[next(iter(frames[0].signals))] + 5 * sigma
        assert 0.75 * sigma < np.std(err) < 1.25 * sigma

    # the bus log read back holds exactly the frames on the bus, stamped in simulated time
    logged = list(can.LogReader(str(tmp_path / "bus.blf")))
    tx = [m for m in logged if not m.is_rx]
    rx = [m for m in logged if m.is_rx]
    assert [(m.arbitration_id, bytes(m.data)) for m in tx] == \
        [(m.arbitration_id, bytes(m.data)) for m in ctrl.received]
    assert np.allclose([m.timestamp for m in tx], [m.timestamp for m in ctrl.received], atol=1e-6)
    assert [(m.arbitration_id, bytes(m.data)) for m in rx] == \
        [(m.arbitration_id, bytes(m.data)) for m in ctrl.sent[:200]]
    assert len(tx) == 3 * 201 and len(rx) == 200


def test_same_seed_same_frames_other_log_format(channel, tmp_path):
    seq = BUILTIN_SEQUENCES["pulses"]
    a = run_lockstep(channel, tmp_path / "a", seq, NodeConfig(seed=3), duration=0.3, log_name="bus.asc")[1]
    b = run_lockstep(channel + "b", tmp_path / "b", seq, NodeConfig(seed=3), duration=0.3, log_name="bus.log")[1]
    assert [bytes(m.data) for m in a.received] == [bytes(m.data) for m in b.received]
    for d, name in ((tmp_path / "a", "bus.asc"), (tmp_path / "b", "bus.log")):
        assert len(list(can.LogReader(str(d / name)))) == 3 * 31 + 30


def _out_of_range_command(encoder):
    """The next ValveCommand (valid CRC, AliveCounter in sequence) with raw ValveState 0 (not expressible)."""
    m = dbc.message("ValveCommand")
    good = encoder.encode("ValveCommand", {"ValveState": HOLD})
    raw = m.decode(bytes(good.data), decode_choices=False, scaling=False)
    data = bytearray(m.encode({**raw, "ValveState": 0}, scaling=False, strict=False))
    data[m.get_signal_by_name("Crc").start // 8] = e2e_crc("ValveCommand", data)
    return can.Message(arbitration_id=m.frame_id, is_extended_id=False, data=data)


def test_invalid_and_missing_commands_counted_hold_then_close(channel, tmp_path):
    """Hand-driven (the in-process HIL protocol): start / poll_commands / step_sample."""
    seq = ValveSequence.from_rows("vent", [(0.0, VENT)], 2.0)
    faults = [InjectedFault("corrupt_crc", "ValveCommand", 0.5, 0.6),
              InjectedFault("repeat_counter", "ValveCommand", 1.0, 1.02),
              InjectedFault("wrong_length", "ValveCommand", 1.2, 1.21),
              InjectedFault("drop", "ValveCommand", 1.6, 1.8)]
    config = NodeConfig(position_noise=0.0, pressure_noise=0.0)
    with virtual_bus(channel, preserve_timestamps=True) as plant_bus, virtual_bus(channel, preserve_timestamps=True) as ctrl_bus, \
            Recorder(tmp_path / "truth.csv") as rec:
        node = PlantNode(plant_bus, None, config, recorder=rec)
        ctrl = ScriptedController(ctrl_bus, seq, faults, raw={140: _out_of_range_command})
        node.start()
        for _ in range(200):
            ctrl.answer(node.t)
            node.poll_commands()
            node.step_sample()
    rec = load_recording(tmp_path / "truth.csv")

    # timeouts (no valid command for > 25 ms): after 0.49 s, after 0.99 s (two repeated
    # counters leave a 30 ms gap) and after 1.59 s
    assert dict(node.rejections) == {"bad_crc": 10, "counter": 2, "bad_length": 1,
                                     "out_of_range": 1, "timeout": 3}
    # the hold time ran out twice; the repeated counters (a stream out of sequence) closed at once
    assert node.stats.failsafe_entries == 3 and node.stats.sequence_failsafes == 2
    assert node.stats.commands_valid == 200 - 10 - 2 - 1 - 1 - 20

    def applied(t):
        return int(rec["u_applied"][np.argmin(np.abs(rec["t"] - t))])

    assert applied(0.0) == CLOSED and applied(0.005) == VENT          # delay before the first command
    # last valid command at 0.49 s: VENT is kept for the 50 ms hold time, then both valves close
    assert applied(0.539) == VENT and applied(0.540) == CLOSED
    # valid again at 0.60 s: VENT after the 5 ms valve delay
    assert applied(0.604) == CLOSED and applied(0.605) == VENT
    # 2 repeated counters at 1.00 and 1.01 s: a stream out of sequence closes both valves at
    # once (the rows after 1.00 s), until the next valid command (1.02 s) and its delay
    assert all(applied(t) == VENT for t in np.arange(0.605, 1.0005, 0.001))
    assert all(applied(t) == CLOSED for t in np.arange(1.001, 1.0245, 0.001)) and applied(1.025) == VENT
    # 1 short frame, 1 out of range: gaps shorter than the hold time keep the valve
    assert all(applied(t) == VENT for t in np.arange(1.025, 1.59, 0.001))
    # silence from 1.6 s (last valid 1.59 s): closed at 1.64 s, VENT again at 1.805 s
    assert applied(1.639) == VENT and applied(1.640) == CLOSED
    assert applied(1.804) == CLOSED and applied(1.805) == VENT
    assert rec["u_cmd"][-1] == VENT


def test_valve_delay_honoured_and_physics_matches_full_model(channel, tmp_path):
    seq = ValveSequence.from_rows("hold-fill", [(0.0, HOLD), (0.1, FILL)], 0.2)
    prm = ClutchParams().as_array()
    for delay in (None, 0.02):
        config = NodeConfig(position_noise=0.0, pressure_noise=0.0, valve_delay=delay)
        node, ctrl, stats, rec = run_lockstep(f"{channel}-{delay}", tmp_path / str(delay), seq, config,
                                              duration=0.2)
        d = 0.005 if delay is None else delay
        assert node.valve_delay == d
        switch = rec["t"][np.argmax(rec["u_applied"] == FILL)]
        assert switch == pytest.approx(0.1 + d, abs=1e-9)
        i = np.searchsorted(rec["t"], 0.1 + d - 1e-9)
        assert rec["p_A"][i] == pytest.approx(ClutchParams().P_0)    # nothing flowed before the switch
        assert rec["p_A"][i + 5] > rec["p_A"][i] + 1e3
        # the node integrates exactly the full model with the delayed switch
        x = np.array([0.0, 0.0, ClutchParams().P_0, ClutchParams().P_0, 0.0])
        full_advance(x, HOLD, 0.1 + d, 1e-4, prm)
        full_advance(x, FILL, 0.1 - d, 1e-4, prm)
        assert np.allclose(node.x, x, rtol=1e-9, atol=1e-12)


def test_faults_on_published_frames(channel, tmp_path):
    faults = (InjectedFault("drop", "ClutchPosition", 0.5, 0.6),
              InjectedFault("corrupt_crc", "ClutchPressure", 0.2, 0.25),
              InjectedFault("repeat_counter", "PlantTruth", 0.3, 0.32),
              InjectedFault("wrong_length", "PlantTruth", 0.7, 0.71),
              InjectedFault("bias", "ClutchPressure", 0.8, 1.0, signal="PressureA", value=2e4))
    config = NodeConfig(position_noise=0.0, pressure_noise=0.0, faults=faults)
    node, ctrl, _, rec = run_lockstep(channel, tmp_path, BUILTIN_SEQUENCES["fill-hold-vent"], config,
                                      duration=1.0)
    pos = ctrl.decoded("ClutchPosition")
    assert len(pos) == 101 - 10 and node.stats.frames_sent["ClutchPosition"] == 91
    assert not any(0.5 - 1e-9 <= f.timestamp < 0.6 - 1e-9 for f in pos)
    press = ctrl.decoded("ClutchPressure")
    truth = ctrl.decoded("PlantTruth")
    assert ctrl.decoder.rejections == {"bad_crc": 5, "counter": 2, "bad_length": 1}
    assert len(press) == 101 - 5 and len(truth) == 101 - 3
    biased = [f for f in press if 0.8 - 1e-9 <= f.timestamp < 1.0 - 1e-9]
    assert len(biased) == 20
    err = np.array([f.signals["PressureA"] for f in biased]) - truth_at(rec, [f.timestamp for f in biased])["p_A"]
    assert np.allclose(err, 2e4, atol=5.0 + 1e-6)
    assert node.summary()["faults_applied"] == {"drop:ClutchPosition": 10, "corrupt_crc:ClutchPressure": 5,
                                                "repeat_counter:PlantTruth": 2, "wrong_length:PlantTruth": 1,
                                                "bias:ClutchPressure": 20}


def test_stuck_and_delayed_sensors_send_old_values_in_valid_frames(channel, tmp_path):
    faults = (InjectedFault("stuck", "ClutchPosition", 0.3, 0.5),
              InjectedFault("delay", "ClutchPressure", 0.2, 0.6, value=0.03),
              InjectedFault("stuck", "ClutchPressure", 0.7, 0.8, signal="PressureB"))
    config = NodeConfig(position_noise=0.0, pressure_noise=0.0, faults=faults)
    node, ctrl, _, rec = run_lockstep(channel, tmp_path, BUILTIN_SEQUENCES["fill-hold-vent"], config,
                                      duration=1.0)
    assert ctrl.decoder.rejections == {}                      # counter and CRC fresh: every frame valid
    pos = {round(f.timestamp, 6): f.signals["Position"] for f in ctrl.decoded("ClutchPosition")}
    press = {round(f.timestamp, 6): f.signals for f in ctrl.decoded("ClutchPressure")}
    assert len(pos) == len(press) == 101
    truth = lambda name, t: float(truth_at(rec, [t])[name][0])           # noqa: E731
    frozen = pos[0.29]
    assert abs(frozen - truth("y", 0.29)) < 1e-6 and abs(truth("y", 0.49) - frozen) > 1e-4
    assert all(pos[round(t, 6)] == frozen for t in np.arange(0.3, 0.495, 0.01))
    assert abs(pos[0.5] - truth("y", 0.5)) < 1e-6                   # the window over: live again
    for t in (0.2, 0.35, 0.59):                                    # 30 ms old, both pressures
        assert press[t]["PressureA"] == pytest.approx(truth("p_A", t - 0.03), abs=5.0)
        assert abs(press[t]["PressureA"] - truth("p_A", t)) > 100.0 or t == 0.2
    assert press[0.6]["PressureA"] == pytest.approx(truth("p_A", 0.6), abs=5.0)
    assert {press[round(t, 6)]["PressureB"] for t in np.arange(0.7, 0.795, 0.01)} == {press[0.69]["PressureB"]}
    assert press[0.75]["PressureA"] == pytest.approx(truth("p_A", 0.75), abs=5.0)   # only PressureB frozen
    assert node.summary()["faults_applied"] == {"stuck:ClutchPosition": 20, "delay:ClutchPressure": 40,
                                                "stuck:ClutchPressure": 10}


@pytest.mark.parametrize("fault, message", [
    (dict(kind="delay", message="ClutchPosition", value=0.0), "value must be a delay > 0 s, got 0.0"),
    (dict(kind="delay", message="ClutchPosition", value=0.01, signal="Position"), "'signal' does not apply"),
    (dict(kind="stuck", message="ClutchPosition", signal="Pressure"), "signal must be one of Position"),
    (dict(kind="drop", message="ClutchPosition", signal="Position"), "applies to bias and stuck faults only"),
])
def test_bad_stuck_and_delay_faults_are_located_errors(fault, message):
    with pytest.raises(PlantConfigError, match=re.escape(message)):
        InjectedFault.from_mapping(fault, "[[node.fault]] 1")


def test_sensor_saturates_at_dbc_range(channel, tmp_path):
    faults = (InjectedFault("bias", "ClutchPosition", signal="Position", value=1.0),)
    config = NodeConfig(position_noise=0.0, pressure_noise=0.0, faults=faults)
    _, ctrl, _, _ = run_lockstep(channel, tmp_path, BUILTIN_SEQUENCES["stroke"], config, duration=0.05)
    values = [f.signals["Position"] for f in ctrl.decoded("ClutchPosition")]
    assert len(values) == 6 and values == pytest.approx([0.05] * 6)


def test_lockstep_without_controller_times_out_and_stays_closed(channel):
    with virtual_bus(channel, preserve_timestamps=True) as bus:
        node = PlantNode(bus, None, NodeConfig())
        stats = LockstepClock(answer_timeout=0.001).run(node, 0.05)
    assert stats.answer_timeouts == 5 and stats.samples == 5
    assert node.rejections == {"timeout": 1} and node.applied_valve == CLOSED
    assert node.summary()["frames_sent"] == {n: 6 for n in PUBLISHED}


def test_realtime_clock_with_periodic_commander(channel):
    """Functional only (no timing assertions): samples on deadlines, commands applied."""
    seq = ValveSequence.from_rows("fill", [(0.0, FILL)], 0.1)
    with virtual_bus(channel, preserve_timestamps=True) as plant_bus, virtual_bus(channel, preserve_timestamps=True) as cmd_bus:
        node = PlantNode(plant_bus, None, NodeConfig())
        commander = ScriptedCommander(cmd_bus, seq)
        commander.start_periodic(0.1)
        try:
            stats = RealtimeClock().run(node, 0.1)
        finally:
            commander.stop()
    assert stats.samples == 10 and node.t == pytest.approx(0.1)
    assert node.stats.commands_valid >= 5 and node.applied_valve == FILL
    assert node.x[2] > ClutchParams().P_0 + 1e4


def test_clock_stop_ends_run_early(channel):
    with virtual_bus(channel, preserve_timestamps=True) as bus:
        node = PlantNode(bus)
        clock = LockstepClock(answer_timeout=0.0)
        stats = clock.run(node, None, on_sample=lambda t: clock.stop() if t >= 0.1 - 1e-9 else None)
    assert stats.stopped and stats.samples == 10


# ----------------------------------------------------------------- whatever the bus does

class RecvFailsOnceBus:
    """A bus whose ``recv`` raises ``error`` once (like udp_multicast on a garbled datagram), then works."""

    def __init__(self, bus, error):
        self._bus = bus
        self.error = error

    def recv(self, timeout=None):
        if self.error is not None:
            error, self.error = self.error, None
            raise error
        return self._bus.recv(timeout=timeout)

    def send(self, msg, timeout=None):
        self._bus.send(msg, timeout)


@pytest.mark.parametrize("error", [can.CanOperationError("could not unpack received message"),
                                   can.CanError("bus error"), ValueError("garbage datagram")])
def test_lockstep_survives_a_failing_recv(channel, error, caplog):
    seq = ValveSequence.from_rows("fill", [(0.0, FILL)], 0.1)
    with virtual_bus(channel, preserve_timestamps=True) as plant_bus, virtual_bus(channel, preserve_timestamps=True) as ctrl_bus:
        node = PlantNode(RecvFailsOnceBus(plant_bus, error), None, NodeConfig())
        ctrl = ScriptedController(ctrl_bus, seq)
        stats = LockstepClock(answer_timeout=1.0).run(node, 0.1, on_sample=ctrl.answer)
    assert stats.samples == 10 and stats.answer_timeouts == 0
    assert node.stats.rx_errors == 1 and node.summary()["rx_errors"] == 1
    assert node.stats.commands_valid == 10 and node.applied_valve == FILL
    assert f"receiving failed: {type(error).__name__}: {error}" in caplog.text


def test_serve_survives_a_failing_recv(channel):
    """The serve loop (realtime clock) counts the failed receive and goes on."""
    with virtual_bus(channel, preserve_timestamps=True) as plant_bus:
        bus = RecvFailsOnceBus(plant_bus, can.CanOperationError("could not unpack received message"))
        result = serve(bus, RealtimeClock(), 0.05, None, plot=False)
    assert result.summary["clock"]["samples"] == 5
    assert result.summary["node"]["rx_errors"] == 1


class LateTime:
    """``time.monotonic`` stand-in: t0 = 0 at the first call, 1000 s later ever after (always behind)."""

    def __init__(self):
        self.calls = 0

    def __call__(self):
        self.calls += 1
        return 0.0 if self.calls == 1 else 1000.0


def test_realtime_clock_reads_the_bus_while_behind_schedule(channel):
    seq = ValveSequence.from_rows("fill", [(0.0, FILL)], 0.1)
    with virtual_bus(channel, preserve_timestamps=True) as plant_bus, virtual_bus(channel, preserve_timestamps=True) as ctrl_bus:
        node = PlantNode(plant_bus, None, NodeConfig(position_noise=0.0, pressure_noise=0.0))
        ctrl = ScriptedController(ctrl_bus, seq)
        stats = RealtimeClock(time_source=LateTime()).run(node, 0.1, on_sample=ctrl.answer)
    assert stats.samples == 10 and stats.overruns == 10
    # every answer waiting at a (late) sample is handled, as arriving at that sample's deadline
    assert node.stats.commands_valid == 10 and not node.rejections
    assert node.applied_valve == FILL and node.x[2] > ClutchParams().P_0 + 1e4
    assert node.time_since_valid_command == pytest.approx(0.0, abs=1e-9)   # the last one: at t = 0.1 s


class FloodedBus:
    """A bus that always has one more (foreign) frame waiting."""

    def recv(self, timeout=None):
        return can.Message(arbitration_id=0x7F0, is_extended_id=False, data=b"\x00")

    def send(self, msg, timeout=None):
        pass


def test_realtime_clock_behind_schedule_is_not_stalled_by_a_flooded_bus():
    from plant_emulator.clock import MAX_LATE_FRAMES

    node = PlantNode(FloodedBus(), None, NodeConfig())
    stats = RealtimeClock(time_source=LateTime()).run(node, 0.03)
    assert stats.samples == 3 and node.stats.frames_received == 3 * MAX_LATE_FRAMES


# ----------------------------------------------------------------- configuration and files

def test_node_config_errors_name_the_setting(tmp_path):
    with pytest.raises(PlantConfigError, match=r"\[node\] unknown key\(s\): noise"):
        NodeConfig.from_mapping({"noise": 1.0})
    with pytest.raises(PlantConfigError, match="hold_time"):
        with can.Bus(interface="virtual", channel=uuid.uuid4().hex) as bus:
            PlantNode(bus, None, NodeConfig(hold_time=0.004))
    with pytest.raises(PlantConfigError, match="unknown message 'Nope'"):
        NodeConfig.from_mapping({"faults": [{"kind": "drop", "message": "Nope"}]})
    with pytest.raises(PlantConfigError, match="signal must be one of"):
        InjectedFault("bias", "ClutchPosition", value=1.0)
    with pytest.raises(PlantConfigError, match="position_noise"):
        NodeConfig(position_noise=-1.0)
    bad = tmp_path / "plant.toml"
    bad.write_text("[node]\nseed = 'x'\n")
    with pytest.raises(PlantConfigError, match=r"plant.toml: \[node\] seed"):
        NodeConfig.from_toml(bad)
    bad.write_text("[node\n")
    with pytest.raises(PlantConfigError, match="invalid TOML"):
        NodeConfig.from_toml(bad)


def test_shipped_plant_config_equals_defaults():
    from pathlib import Path

    cfg = NodeConfig.from_toml(Path(__file__).parents[1] / "configs" / "plant.toml")
    assert cfg == NodeConfig(initial={"y": 0.0, "v": 0.0})


def test_strict_node_config_refuses_other_kinds_of_file(tmp_path):
    from pathlib import Path

    configs = Path(__file__).parents[1] / "configs"
    assert NodeConfig.from_toml(configs / "plant.toml", strict=True) == NodeConfig(initial={"y": 0.0, "v": 0.0})
    for name in ("runtime.toml", "clutch.toml"):
        with pytest.raises(PlantConfigError, match=rf"{name}: no \[node\] table"):
            NodeConfig.from_toml(configs / name, strict=True)
        assert NodeConfig.from_toml(configs / name) == NodeConfig()      # lenient: defaults
    f = tmp_path / "node.toml"
    f.write_text("[node]\nseed = 3\n[plant]\nM = 10.0\n")
    with pytest.raises(PlantConfigError, match=r"unknown table\(s\) plant"):
        NodeConfig.from_toml(f, strict=True)
    f.write_text("[node]\nseed = 3\n[[node.faults]]\nkind = \"drop\"\nmessage = \"PlantTruth\"\nstart = 2\n")
    cfg = NodeConfig.from_toml(f, strict=True)
    assert cfg.seed == 3 and cfg.faults == (InjectedFault("drop", "PlantTruth", 2.0),)
    f.write_text("[node]\nfaults = 3\n")
    with pytest.raises(PlantConfigError, match=r"node.toml: \[node\] faults: must be a list of tables"):
        NodeConfig.from_toml(f)


def test_error_classes_and_contract_values():
    from qempc.errors import ConfigError, QempcError

    from plant_emulator.errors import PlantEmulatorError

    for error in (PlantConfigError, ScenarioError):
        assert issubclass(error, PlantEmulatorError) and issubclass(error, ConfigError)
    assert issubclass(RecordingError, PlantEmulatorError) and issubclass(PlantEmulatorError, QempcError)
    assert not issubclass(RecordingError, ConfigError)
    assert CLOSED == dbc.choices("PlantTruth", "AppliedValve")["CLOSED"] == 0


def test_sequences_from_files(tmp_path):
    csv = tmp_path / "seq.csv"
    csv.write_text("time,valve\n# comment\n0.0,HOLD\n0.1, fill\n0.3,1\n")
    seq = load_sequence(csv)
    assert seq.times == (0.0, 0.1, 0.3) and seq.valves == (HOLD, FILL, VENT)
    assert seq.duration == pytest.approx(0.8) and seq.valve_at(0.2) == FILL
    toml = tmp_path / "seq.toml"
    toml.write_text('duration = 1.0\n[[step]]\ntime = 0.0\nvalve = "FILL"\n[[step]]\ntime = 0.5\nvalve = 1\n')
    seq = load_sequence(toml)
    assert seq.valves == (FILL, VENT) and seq.duration == 1.0
    csv.write_text("0.0,HOLD\n0.1,OPEN\n")
    with pytest.raises(ScenarioError, match=r"seq.csv:2: valve must be"):
        load_sequence(csv)
    csv.write_text("0.2,HOLD\n0.1,FILL\n")
    with pytest.raises(ScenarioError, match="times must increase"):
        load_sequence(csv)
    with pytest.raises(ScenarioError, match="not a built-in"):
        load_sequence("no-such-sequence")
    for body, message in (("[[step]]\ntime = 0.0\n", r"seq.toml: \[step 1\] valve: missing required key"),
                          ("[[step]]\ntime = 0.0\nvalve = 2\nopen = 1\n", r"\[step 1\] unknown key\(s\): open"),
                          ("speed = 2\n[[step]]\ntime = 0.0\nvalve = 2\n", r"seq.toml: unknown key\(s\): speed"),
                          ("duration = 1.0\n", r"seq.toml: needs \[\[step\]\] tables"),
                          ("[[step]]\ntime = 0.0\nvalve = 4\n", r"seq.toml: \[step 1\]: valve must be"),
                          ("[[step\n", "seq.toml: invalid TOML")):
        toml.write_text(body)
        with pytest.raises(ScenarioError, match=message):
            load_sequence(toml)


def test_recorder_commits_every_flush_every_rows_rotates_and_reads_back(tmp_path):
    path = tmp_path / "r.csv"
    row = (0.0, 1e-3, 0.0, 1e5, 1e5, 0.0, 2, 0, 0.0)
    rec = Recorder(path, flush_every=3, max_bytes=4096, backups=2)
    rec.write(row)
    assert path.read_text().count("\n") == 1          # the header only: the row is not committed yet
    rec.write_many([row, row])
    assert path.read_text().count("\n") == 4          # committed with the 3rd row: whole lines only
    rec.write_many([(0.001 * k, *row[1:]) for k in range(1, 200)])
    rec.close()
    assert rec.rotations >= 1 and (tmp_path / "r.1.csv").exists() and rec.complete
    data = load_recording(path)                        # the rotated set, oldest first
    assert data["y"][0] == 1e-3 and data["u_cmd"].dtype.kind == "i"
    assert len(data["t"]) <= 202 and data["t"][-1] == pytest.approx(0.199)
    assert np.all(np.diff(data["t"][-100:]) > 0)
    with pytest.raises(RecordingError, match=r"must end in \.csv"):
        Recorder(tmp_path / "r.txt")
    with pytest.raises(RecordingError, match="not found"):
        load_recording(tmp_path / "missing.csv")
    (tmp_path / "bad.csv").write_text("t,y\n0.0,1.0\n0.1\n0.2,1.0\n")
    with pytest.raises(RecordingError, match=r"bad.csv: line 3"):
        load_recording(tmp_path / "bad.csv")


@pytest.mark.socketcan
def test_lockstep_on_socketcan_vcan0(tmp_path):
    """The same node on a real SocketCAN bus (run via ../shared/vcan-vm)."""
    seq = BUILTIN_SEQUENCES["fill-hold-vent"]
    with can.Bus(interface="socketcan", channel="vcan0") as plant_bus, \
            can.Bus(interface="socketcan", channel="vcan0") as ctrl_bus, \
            can.Logger(str(tmp_path / "bus.blf")) as logger:
        node = PlantNode(plant_bus, None, NodeConfig(seed=1), bus_log=logger)
        ctrl = ScriptedController(ctrl_bus, seq)
        stats = LockstepClock(answer_timeout=2.0).run(node, 0.3, on_sample=ctrl.answer)
        for _ in range(50):                 # the last frames may still be on their way
            if len(ctrl.received) >= 3 * 31:
                break
            if (msg := ctrl.bus.recv(timeout=0.1)) is not None:
                ctrl.received.append(msg)
    assert stats.answer_timeouts == 0 and node.stats.commands_valid == 30 and not node.rejections
    for name in PUBLISHED:
        frames = ctrl.decoded(name)
        assert len(frames) == 31 and ctrl.decoder.lost[name] == 0
    assert ctrl.decoder.rejections == {}
    assert len(list(can.LogReader(str(tmp_path / "bus.blf")))) == 3 * 31 + 30
