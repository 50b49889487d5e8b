"""The CAN contract: clutch.dbc content and the E2E codec."""
from __future__ import annotations

import collections
import math
import subprocess
import sys

import can
import numpy as np
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import dbc
from dbc import codec
from dbc.codec import (BadCrc, BadFrameType, BadLength, CounterError, EncodeError, Fault,
                       FrameDecoder, FrameEncoder, FrameError, SignalOutOfRange, UnknownFrameId)

MESSAGES = ["ValveCommand", "ClutchPosition", "ClutchPressure", "ClutchReference",
            "ClutchPreview", "ControllerStatus", "PlantTruth", "ClutchTrajectory"]
E2E = {"Crc", "AliveCounter"}
DB = dbc.load_database()


def value_signals(name: str) -> list:
    """Signals of a message other than the E2E ones and multiplexers."""
    return [s for s in DB.get_message_by_name(name).signals
            if s.name not in E2E and not s.is_multiplexer]


def frames(name: str, values: dict, enc: FrameEncoder) -> list[can.Message]:
    return enc.encode_pages(name, values)


def limit_values(name: str, where: str) -> dict:
    """All value signals of a message at their minimum, maximum or mid value."""
    out = {}
    for s in value_signals(name):
        lo, hi = s.minimum, s.maximum
        out[s.name] = {"min": lo, "max": hi, "mid": (lo + hi) / 2}[where]
        if s.scale == 1 and s.offset == 0:
            out[s.name] = int(out[s.name])
    return out


def decode_all(dec: FrameDecoder, msgs: list[can.Message]) -> dict:
    out = {}
    for m in msgs:
        out.update(dec.decode(m).signals)
    return out


def raw_frame(name: str, raw: dict, counter: int = 0) -> can.Message:
    """Frame from raw signal values with a valid E2E CRC (bypasses the range checks)."""
    msg = DB.get_message_by_name(name)
    full = {s.name: 0 for s in msg.signals} | raw | {"AliveCounter": counter, "Crc": 0}
    mux = [s.name for s in msg.signals if s.is_multiplexer]
    data = bytearray(msg.encode(msg.gather_signals(full) if mux else full,
                                scaling=False, strict=False))
    data[msg.get_signal_by_name("Crc").start // 8] = codec.e2e_crc(name, data)
    return can.Message(arbitration_id=msg.frame_id, is_extended_id=False, dlc=8, data=data)


# --- the DBC itself ---------------------------------------------------------------

def test_loads_strict_from_package_data():
    assert dbc.DBC_PATH.is_file() and dbc.DBC_PATH.parent.name == "dbc"
    db = cantools.database.load_file(str(dbc.DBC_PATH), strict=True)
    assert sorted(m.name for m in db.messages) == sorted(MESSAGES)
    assert {"CTRL", "PLANT", "TCU"} <= {n.name for n in db.nodes}
    assert dbc.load_database() is dbc.load_database()


def test_cantools_dump_lists_all_messages():
    out = subprocess.run([sys.executable, "-m", "cantools", "dump", str(dbc.DBC_PATH)],
                         capture_output=True, text=True, check=True).stdout
    for name in MESSAGES:
        assert f"Name:           {name}" in out


def test_every_message_has_cycle_time_data_id_counter_and_crc():
    ids = {}
    for m in DB.messages:
        assert dbc.cycle_time(m.name) == pytest.approx(0.010)
        ids[m.name] = dbc.data_id(m.name)
        assert 0 < ids[m.name] <= 0xFFFF
        assert not m.is_extended_frame and m.frame_id <= 0x7FF
        # classical 8-byte frames; the trajectory preview (10 references) is the one CAN FD message
        assert (m.is_fd, m.length) == ((True, 20) if m.name == "ClutchTrajectory" else (False, 8))
        ctr, crc = m.get_signal_by_name("AliveCounter"), m.get_signal_by_name("Crc")
        assert (ctr.length, crc.length) == (4, 8)
    assert len(set(ids.values())) == len(ids)
    by_id = sorted(DB.messages, key=lambda m: m.frame_id)
    assert by_id[0].name == "ValveCommand" and by_id[-1].name == "PlantTruth"
    assert DB.messages[-1].name == "ClutchTrajectory"  # last in the file: the C core's message indices stay
    assert "TEST ONLY" in DB.get_message_by_name("PlantTruth").comment


def test_every_signal_range_fits_its_raw_bits():
    for m in DB.messages:
        for s in m.signals:
            raw = sorted(s.conversion.numeric_scaled_to_raw(v) for v in (s.minimum, s.maximum))
            lo, hi = (-(1 << s.length - 1), (1 << s.length - 1) - 1) if s.is_signed \
                else (0, (1 << s.length) - 1)
            assert lo <= raw[0] <= raw[1] <= hi, f"{m.name}.{s.name}"


@pytest.mark.parametrize("msg, sig, unit, step, lo, hi", [
    ("ClutchPosition", "Position", "m", 1e-6, -0.005, 0.035),
    ("ClutchReference", "Reference", "m", 1e-6, -0.005, 0.035),
    ("ClutchPreview", "ReferenceAhead", "m", 1e-6, -0.005, 0.035),
    ("ClutchPreview", "PreviewHorizon", "s", 0.01, 0, 2.5),
    ("ClutchPressure", "PressureA", "Pa", 100, 0, 1.2e6),
    ("ClutchPressure", "PressureB", "Pa", 100, 0, 1.2e6),
    ("ControllerStatus", "ComputeTime", "s", 1e-6, 0, 0.065),
    ("PlantTruth", "Velocity", "m/s", 1e-5, -2, 2),
    ("PlantTruth", "FrictionState", "m", 1e-9, -2e-3, 2e-3),
])
def test_si_scaling_resolution_and_range(msg, sig, unit, step, lo, hi):
    s = DB.get_message_by_name(msg).get_signal_by_name(sig)
    assert s.unit == unit and s.scale <= step * (1 + 1e-9)
    assert s.minimum <= lo and s.maximum >= hi


def test_counts_and_choices():
    status = DB.get_message_by_name("ControllerStatus")
    assert status.get_signal_by_name("LeafIndex").maximum >= 2**20 - 1
    assert status.get_signal_by_name("DeadlineMisses").maximum == 65535
    assert status.get_signal_by_name("FaultBits").length == 16
    assert dbc.choices("ValveCommand", "ValveState") == {"VENT": 1, "HOLD": 2, "FILL": 3}
    assert dbc.choices("ControllerStatus", "Mode") == {
        "INIT": 0, "RUN": 1, "FAILSAFE": 2, "OUT_OF_DOMAIN": 3, "INFEASIBLE": 4, "STOPPED": 5}
    assert dbc.choices("PlantTruth", "AppliedValve") == {"CLOSED": 0, "VENT": 1, "HOLD": 2,
                                                         "FILL": 3}
    valve = DB.get_message_by_name("ValveCommand").get_signal_by_name("ValveState")
    assert (valve.minimum, valve.maximum) == (1, 3)


def test_fault_flag_from_dbc_comment():
    names = ["POSITION_TIMEOUT", "PRESSURE_TIMEOUT", "REFERENCE_TIMEOUT", "CRC_ERROR",
             "COUNTER_ERROR", "OUT_OF_DOMAIN", "SEND_ERROR", "INFEASIBLE_LEAF", "DEADLINE_MISS",
             "ESTIMATOR_RESET", "SENSOR_IMPLAUSIBLE", "CONSTRAINT_RECOVERY", "LOG_WRITE_ERROR",
             "PREVIEW_FALLBACK", "AUTH_ERROR", "REFERENCE_IMPLAUSIBLE"]
    assert [f.name for f in Fault] == names
    assert [int(f) for f in Fault] == [1 << i for i in range(16)]
    assert int(Fault.CRC_ERROR | Fault.DEADLINE_MISS) == 0x108
    assert (int(Fault.SENSOR_IMPLAUSIBLE), int(Fault.CONSTRAINT_RECOVERY), int(Fault.LOG_WRITE_ERROR)) == (
        0x400, 0x800, 0x1000)
    assert int(Fault.PREVIEW_FALLBACK) == 0x2000
    assert (int(Fault.AUTH_ERROR), int(Fault.REFERENCE_IMPLAUSIBLE)) == (0x4000, 0x8000)


def test_new_fault_bits_round_trip_in_controller_status():
    bits = Fault.SENSOR_IMPLAUSIBLE | Fault.CONSTRAINT_RECOVERY | Fault.LOG_WRITE_ERROR
    enc, dec = FrameEncoder(), FrameDecoder()
    for frame in enc.encode_pages("ControllerStatus", {"Mode": 2, "FaultBits": int(bits), "LeafIndex": 1,
                                                       "ComputeTime": 1e-4, "DeadlineMisses": 0}):
        assert Fault(dec.decode(frame).signals["FaultBits"]) == bits


def test_crc8_j1850_check_value():
    assert codec.crc8_j1850(b"123456789") == 0x4B
    assert codec.crc8_j1850(b"") == 0x00


def _crc_bitwise(data: bytes) -> int:
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


@given(st.binary(max_size=32))
def test_crc8_table_equals_bitwise(data):
    assert codec.crc8_j1850(data) == _crc_bitwise(data)


def test_e2e_crc_covers_payload_then_data_id_low_high():
    m = FrameEncoder().encode("ClutchPosition", {"Position": 0.012})
    did = dbc.data_id("ClutchPosition")
    assert m.data[0] == codec.crc8_j1850(bytes(m.data[1:]) + bytes([did & 0xFF, did >> 8]))


# --- encode / decode ---------------------------------------------------------------

@pytest.mark.parametrize("name", MESSAGES)
@pytest.mark.parametrize("where", ["min", "max", "mid"])
def test_round_trip_at_limits(name, where):
    enc, dec = FrameEncoder(), FrameDecoder()
    values = limit_values(name, where)
    msgs = frames(name, values, enc)
    m_db = DB.get_message_by_name(name)
    for m in msgs:
        assert (m.is_extended_id, m.is_fd, m.dlc) == (False, bool(m_db.is_fd), m_db.length)
    got = decode_all(dec, msgs)
    for s in value_signals(name):
        assert abs(got[s.name] - values[s.name]) <= s.scale / 2 * (1 + 1e-9), s.name
    assert dec.accepted == len(msgs) and not dec.rejections


@st.composite
def in_range(draw, name):
    return {s.name: draw(st.floats(s.minimum, s.maximum)) if s.scale != 1
            else draw(st.integers(int(s.minimum), int(s.maximum)))
            for s in value_signals(name)}


@settings(max_examples=50, deadline=None)
@given(st.sampled_from(MESSAGES).flatmap(lambda n: st.tuples(st.just(n), in_range(n))))
def test_round_trip_property(case):
    name, values = case
    got = decode_all(FrameDecoder(), FrameEncoder().encode_pages(name, values))
    for s in value_signals(name):
        assert abs(got[s.name] - values[s.name]) <= s.scale / 2 * (1 + 1e-6), s.name


def test_choices_as_names_or_ints_decode_to_ints():
    enc, dec = FrameEncoder(), FrameDecoder()
    assert dec.decode(enc.encode("ValveCommand", {"ValveState": "VENT"})).signals == {
        "ValveState": 1}
    assert dec.decode(enc.encode("ValveCommand", {"ValveState": 3})).signals == {"ValveState": 3}
    f = dec.decode(enc.encode("PlantTruth", {"AppliedValve": "CLOSED", "Velocity": -0.1,
                                             "FrictionState": 1e-4}))
    assert f.signals["AppliedValve"] == 0 and type(f.signals["AppliedValve"]) is int


def test_numpy_scalars_and_int_flags_encode():
    enc, dec = FrameEncoder(), FrameDecoder()
    f = dec.decode(enc.encode("ClutchPressure", {"PressureA": np.float32(3e5),
                                                 "PressureB": np.int64(101300)}))
    assert f.signals == {"PressureA": 300000, "PressureB": 101300}
    f = dec.decode(enc.encode("ControllerStatus", {
        "StatusPage": 0, "Mode": np.uint8(1), "FaultBits": Fault.DEADLINE_MISS, "LeafIndex": 7}))
    assert Fault(f.signals["FaultBits"]) == Fault.DEADLINE_MISS


def test_controller_status_pages_carry_mode_and_faults():
    enc, dec = FrameEncoder(), FrameDecoder()
    status = {"Mode": "FAILSAFE", "FaultBits": Fault.POSITION_TIMEOUT | Fault.SEND_ERROR,
              "LeafIndex": 10870, "ComputeTime": 0.000250, "DeadlineMisses": 3}
    leaf, timing = (dec.decode(m) for m in enc.encode_pages("ControllerStatus", status))
    assert leaf.signals == {"StatusPage": 0, "Mode": 2, "FaultBits": 0x41, "LeafIndex": 10870}
    assert timing.signals["StatusPage"] == 1 and timing.signals["DeadlineMisses"] == 3
    assert timing.signals["ComputeTime"] == pytest.approx(250e-6, abs=0.5e-6)
    assert (leaf.counter, timing.counter, timing.lost) == (0, 1, 0)
    single = enc.encode("ControllerStatus", {"StatusPage": "TIMING", "Mode": 1, "FaultBits": 0,
                                             "ComputeTime": 0.001, "DeadlineMisses": 0})
    assert dec.decode(single).signals["ComputeTime"] == pytest.approx(0.001)
    with pytest.raises(EncodeError, match="missing signals"):
        enc.encode_pages("ControllerStatus", {"Mode": 1, "FaultBits": 0, "LeafIndex": 1})


@pytest.mark.parametrize("name", MESSAGES)
def test_out_of_range_rejected_on_encode(name):
    enc = FrameEncoder()
    for s in value_signals(name):
        for bad in (s.minimum - 2 * s.scale, s.maximum + 2 * s.scale):
            values = limit_values(name, "mid") | {s.name: bad}
            with pytest.raises(EncodeError, match=s.name):
                enc.encode_pages(name, values)


def test_encode_errors_are_clear():
    enc = FrameEncoder()
    with pytest.raises(EncodeError, match="unknown message 'Nope'"):
        enc.encode("Nope", {})
    with pytest.raises(EncodeError, match="Bogus"):
        enc.encode("ValveCommand", {"ValveState": 2, "Bogus": 1})
    with pytest.raises(EncodeError, match="ValveCommand"):
        enc.encode("ValveCommand", {})
    with pytest.raises(EncodeError, match="not finite"):
        enc.encode("ClutchPosition", {"Position": math.nan})
    with pytest.raises(EncodeError, match="filled by the codec"):
        enc.encode("ClutchPosition", {"Position": 0.0, "AliveCounter": 3})
    with pytest.raises(EncodeError):
        enc.encode("ValveCommand", {"ValveState": "OPEN_BOTH"})
    assert isinstance(EncodeError("x"), ValueError)


@pytest.mark.parametrize("name, raw", [
    ("ValveCommand", {"ValveState": 0}),            # both valves open: not expressible
    ("ControllerStatus", {"StatusPage": 0, "Mode": 6}),
    ("ClutchPosition", {"Position": 65535}),
    ("ClutchReference", {"Reference": 60001}),
    ("ClutchPreview", {"ReferenceAhead": 60001}),
    ("ClutchPressure", {"PressureA": 160001}),
    ("PlantTruth", {"Velocity": -5_000_001}),
    ("PlantTruth", {"FrictionState": 8_000_001}),
])
def test_out_of_range_rejected_on_decode(name, raw):
    dec = FrameDecoder()
    with pytest.raises(SignalOutOfRange, match=f"{name}.{next(iter(raw.keys() - {'StatusPage'}))}"):
        dec.decode(raw_frame(name, raw))
    assert dec.rejections == {"out_of_range": 1} and dec.accepted == 0


def test_any_single_bit_flip_is_a_bad_crc():
    good = FrameEncoder().encode("ClutchPressure", {"PressureA": 4.1e5, "PressureB": 1.013e5})
    for bit in range(64):
        data = bytearray(good.data)
        data[bit // 8] ^= 1 << bit % 8
        with pytest.raises(BadCrc, match=r"ClutchPressure \(0x111\): CRC expected"):
            FrameDecoder().decode(can.Message(arbitration_id=0x111, is_extended_id=False,
                                              data=data))


def test_data_id_separates_messages_with_the_same_layout():
    ref = FrameEncoder().encode("ClutchReference", {"Reference": 0.01})
    pos_id = DB.get_message_by_name("ClutchPosition").frame_id
    masquerade = can.Message(arbitration_id=pos_id, is_extended_id=False, data=ref.data)
    with pytest.raises(BadCrc):
        FrameDecoder().decode(masquerade)


def test_repeated_counter_rejected_then_sequence_continues():
    enc, dec = FrameEncoder(), FrameDecoder()
    first = enc.encode("ClutchPosition", {"Position": 0.01})
    assert dec.decode(first).counter == 0
    with pytest.raises(CounterError, match="AliveCounter 0 repeated"):
        dec.decode(first)
    assert dec.decode(enc.encode("ClutchPosition", {"Position": 0.01})).lost == 0
    dec.reset("ClutchPosition")
    dec.decode(first)                                # after a reset any counter is accepted
    dec.reset()
    with pytest.raises(KeyError):
        dec.reset("Nope")


def test_counter_jump_reports_lost_frames_and_max_delta_is_configurable():
    enc = FrameEncoder()
    msgs = [enc.encode("ClutchReference", {"Reference": 0.02}) for _ in range(8)]
    dec = FrameDecoder()                               # E2EMaxDeltaCounter 2 from the DBC
    dec.decode(msgs[0])
    assert dec.decode(msgs[2]).lost == 1 and dec.lost["ClutchReference"] == 1
    with pytest.raises(CounterError, match=r"jumped 2 -> 5, delta 3 > 2: wrong sequence"):
        dec.decode(msgs[5])
    # resynchronising on the jump: 2 frames in sequence are rejected, then accepted
    for m in msgs[6:8]:
        with pytest.raises(CounterError, match="resynchronising"):
            dec.decode(m)
    assert dec.decode(enc.encode("ClutchReference", {"Reference": 0.02})).lost == 0
    wide = FrameDecoder(max_delta_counter={"ClutchReference": 4})
    wide.decode(msgs[0])
    assert wide.decode(msgs[4]).lost == 3
    with pytest.raises(ValueError):
        FrameDecoder(max_delta_counter=16)


def test_counters_wrap_mod_16_per_message():
    enc, dec = FrameEncoder(), FrameDecoder(max_delta_counter=1)
    for i in range(40):
        pos = dec.decode(enc.encode("ClutchPosition", {"Position": 0.0}))
        assert pos.counter == i % 16 and pos.lost == 0
        if i % 2 == 0:
            assert dec.decode(enc.encode("ValveCommand", {"ValveState": 2})).counter == i // 2 % 16
    assert enc.encode("ClutchPosition", {"Position": 0.0}, counter=15).data[1] & 0x0F == 15
    assert enc.encode("ClutchPosition", {"Position": 0.0}).data[1] & 0x0F == 0


def test_wrong_length_unknown_id_and_frame_types_rejected():
    dec = FrameDecoder()
    good = FrameEncoder().encode("ValveCommand", {"ValveState": 2})
    with pytest.raises(BadLength, match=r"ValveCommand \(0x100\): expected 8 bytes, got dlc 7"):
        dec.decode(can.Message(arbitration_id=0x100, is_extended_id=False, data=good.data[:7]))
    with pytest.raises(UnknownFrameId, match="unknown standard frame id 0x7FF"):
        dec.decode(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=good.data))
    with pytest.raises(UnknownFrameId, match="extended"):
        dec.decode(can.Message(arbitration_id=0x100, is_extended_id=True, data=good.data))
    with pytest.raises(BadFrameType, match="remote"):
        dec.decode(can.Message(arbitration_id=0x100, is_extended_id=False,
                               is_remote_frame=True, dlc=8))
    with pytest.raises(BadFrameType, match="error"):
        dec.decode(can.Message(is_error_frame=True))
    assert dec.rejections == collections.Counter(
        bad_length=1, unknown_id=2, remote_frame=1, error_frame=1)
    assert all(issubclass(e, FrameError) for e in (BadLength, UnknownFrameId, BadFrameType))


def test_rejection_and_accept_counters():
    enc, dec = FrameEncoder(), FrameDecoder()
    ok = enc.encode("ClutchPressure", {"PressureA": 2e5, "PressureB": 1e5})
    bad = can.Message(arbitration_id=ok.arbitration_id, is_extended_id=False,
                      data=bytes([ok.data[0] ^ 0xFF]) + bytes(ok.data[1:]))
    dec.decode(ok)
    for m in (ok, bad, bad, raw_frame("ValveCommand", {"ValveState": 0})):
        with pytest.raises(FrameError):
            dec.decode(m)
    assert dec.accepted == 1
    assert dec.rejections == {"counter": 1, "bad_crc": 2, "out_of_range": 1}


def test_over_virtual_bus_timestamps_pass_through():
    with can.Bus(interface="virtual", channel="qempc-test-dbc") as tx, \
            can.Bus(interface="virtual", channel="qempc-test-dbc") as rx:
        tx.send(FrameEncoder().encode("ClutchPosition", {"Position": 0.0123}))
        msg = rx.recv(timeout=1.0)
    frame = FrameDecoder().decode(msg)
    assert frame.name == "ClutchPosition" and frame.timestamp == msg.timestamp
    assert frame.signals["Position"] == pytest.approx(0.0123, abs=0.5e-6)
