"""The E2E receiver cannot be widened (issue 22, item 2).

The counter window of a message (``E2EReceiver.allowed_delta``) is ``max_delta_counter``
plus one per receive cycle (``FrameDecoder.check``) without a new frame in sequence: it
depends on elapsed cycles of the loop clock only, never on how many bad-length, bad-CRC or
repeated frames arrived. The attack of the issue: after every live ``ClutchPosition`` frame
(counter c) an attacker sends its own with counter c + 2 and then 13 empty frames. With the
window widened by one per empty frame (the receiver before this change) both streams stayed
accepted and the loop ran on the attacker's positions; now the two streams keep each other
in WRONG_SEQUENCE / SYNC: at most the attacker's first frame (a one-frame loss explains it)
is accepted, and the loop fails safe with COUNTER_ERROR and CRC_ERROR in every later cycle.
"""
from __future__ import annotations

import random

import can
import pytest

from dbc.codec import E2EStatus, Fault, FrameDecoder, FrameEncoder, FrameError, e2e_crc
from runtime.config import RuntimeConfig
from runtime.contract import Mode
from runtime.watchdog import REJECTION_FAULTS
from support import HOLD, P_HOLD, TS, make_loop

POS, PRES = "ClutchPosition", "ClutchPressure"
POS_ID = 0x110
LIVE_Y, EVIL_Y = 0.010, 0.008      # live and attacker positions [m] (a plausible 2 mm offset)
CYCLES, JUNK = 200, 13             # the issue's attack: 200 cycles, 13 empty frames after each pair
#: scripted samples repeat positions while FILL is commanded (as in tests/test_runtime_loop.py)
CONFIG = RuntimeConfig().replace(plausibility__stuck_cycles=5)


def empty(fid: int = POS_ID) -> can.Message:
    """A frame of the contract id with no data (bad length)."""
    return can.Message(arbitration_id=fid, is_extended_id=False, dlc=0, data=b"")


def crc_broken(msg: can.Message) -> can.Message:
    data = bytearray(msg.data)
    data[0] ^= 0xFF
    return can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, data=data)


def junk_frames(kind: str, n: int, evil: can.Message) -> list[can.Message]:
    """n bad frames: ``empty`` (dlc 0), ``crc`` (the attacker's frame, CRC broken) or
    ``repeated`` (copies of the attacker's frame: valid CRC, repeated counter)."""
    make = {"empty": lambda: empty(), "crc": lambda: crc_broken(evil),
            "repeated": lambda: can.Message(arbitration_id=evil.arbitration_id, is_extended_id=False,
                                            data=bytes(evil.data))}[kind]
    return [make() for _ in range(n)]


def attack_frames(live: FrameEncoder, evil: FrameEncoder, kind: str = "empty", n_junk: int = JUNK,
                  offset: int = 2) -> tuple[can.Message, list[can.Message]]:
    """One cycle of the attack: (the live frame, [the attacker's frame with counter + offset, junk])."""
    frame = live.encode(POS, {"Position": LIVE_Y})
    forged = evil.encode(POS, {"Position": EVIL_Y}, counter=((frame.data[1] & 0x0F) + offset) % 16)
    return frame, [forged, *junk_frames(kind, n_junk, forged)]


def run_codec_attack(dec: FrameDecoder, kind: str = "empty", n_junk: int = JUNK, offset: int = 2,
                     cycles: int = CYCLES) -> dict[str, int]:
    """The attack on a decoder checked once per cycle (5 healthy cycles first): frames of each
    stream accepted during the attack and the largest window seen."""
    live, evil = FrameEncoder(), FrameEncoder()
    for _ in range(5):
        dec.decode(live.encode(POS, {"Position": LIVE_Y}))
        dec.check(POS)
    out = {"live": 0, "attacker": 0, "max_allowed_delta": 0}
    for _ in range(cycles):
        frame, rest = attack_frames(live, evil, kind, n_junk, offset)
        for msg in (frame, *rest):
            try:
                f = dec.decode(msg)
            except FrameError:
                continue
            out["attacker" if f.signals["Position"] == pytest.approx(EVIL_Y, abs=1e-7) else "live"] += 1
            out["max_allowed_delta"] = max(out["max_allowed_delta"], dec.receiver(POS).allowed_delta)
        out["max_allowed_delta"] = max(out["max_allowed_delta"], dec.receiver(POS).allowed_delta)
        dec.check(POS)
    return out


# ------------------------------------------------------------------ the codec
def test_the_issue_attack_gets_at_most_one_attacker_frame_through_and_never_widens_the_window():
    dec = FrameDecoder()
    got = run_codec_attack(dec)
    # the first live frame (in sequence) and the attacker's first (delta 2: one live frame "lost");
    # then each stream's frame is a wrong sequence / resynchronisation after the other's
    assert got == {"live": 1, "attacker": 1, "max_allowed_delta": 2}
    assert dec.rejections["bad_length"] == CYCLES * JUNK
    assert dec.rejections["wrong_sequence"] == CYCLES - 1 and dec.rejections["sync"] == CYCLES - 1
    assert dec.status(POS) is E2EStatus.WRONG_CRC                # the latest frame: empty


@pytest.mark.parametrize("offset", [2, 3, 8, 15])
@pytest.mark.parametrize("n_junk", [0, 1, 13, 40])
@pytest.mark.parametrize("kind", ["empty", "crc", "repeated"])
def test_interleaved_streams_with_any_junk_do_not_both_stay_accepted(kind, n_junk, offset):
    got = run_codec_attack(FrameDecoder(), kind, n_junk, offset)
    assert got["attacker"] <= 1 and got["live"] <= 1
    assert got["max_allowed_delta"] == 2


@pytest.mark.parametrize("seed", range(5))
def test_the_window_is_a_function_of_the_cycles_without_a_new_frame_only(seed):
    """Random cycles of 0-30 bad frames (empty, bad CRC, repeated counter), some with a frame in
    sequence: after every frame and every check the window is 2 + the cycles since the last
    frame with a new counter (at most 15), whatever the number of bad frames."""
    rng = random.Random(seed)
    enc, dec = FrameEncoder(), FrameDecoder()
    last = enc.encode(POS, {"Position": LIVE_Y})
    dec.decode(last)
    dec.check(POS)                  # the cycle of the first frame
    quiet = 0                       # cycles (checks) since the last frame with a new counter
    bad_frames = 0
    for _ in range(400):
        fresh = rng.random() < 0.3
        kind, n_bad = rng.choice(["empty", "crc", "repeated"]), rng.randrange(31)
        bad_frames += n_bad
        steps = ["bad"] * n_bad
        if fresh:                   # the live sender, its counter a gap within the window later
            steps.insert(rng.randrange(n_bad + 1), "fresh")
        for step in steps:
            if step == "fresh":
                for _ in range(rng.randrange(1, min(2 + quiet, 15) + 1)):
                    last = enc.encode(POS, {"Position": LIVE_Y})
                dec.decode(last)    # accepted (lost frames within the window)
                quiet = 0
            else:                   # copies of the latest frame: its counter is the receiver's
                with pytest.raises(FrameError):
                    dec.decode(junk_frames(kind, 1, last)[0])
            assert dec.receiver(POS).allowed_delta == min(2 + quiet, 15)
        dec.check(POS)
        quiet = 0 if fresh else quiet + 1
        assert dec.receiver(POS).allowed_delta == min(2 + quiet, 15)
    assert bad_frames > 4000 and dec.accepted > 100
    assert dec.rejections.keys() <= {"bad_length", "bad_crc", "counter"}


# ------------------------------------------------------------------ the loop
def service(loop, t: float):
    """The row of the sample at t: the triggered cycle, else the watchdog cycle half a Ts later."""
    row = loop.service(t)
    return row if row is not None else loop.service(t + 0.5 * TS)


def test_the_widening_attack_on_the_loop_runs_at_most_one_cycle_on_forged_data_and_is_flagged(problem):
    loop, node, bus = make_loop(problem, CONFIG)
    evil = FrameEncoder()
    healthy = []
    for k in range(5):
        node.sample(LIVE_Y + (1e-6 if k % 2 else 0.0), LIVE_Y)
        healthy.append(service(loop, k * TS))
    node.collect()
    assert healthy[-1].mode == Mode.RUN and not healthy[-1].faults & (Fault.CRC_ERROR | Fault.COUNTER_ERROR)
    rows, valves = [], []
    for k in range(5, 5 + CYCLES):
        node.send("ClutchReference", {"Reference": LIVE_Y})
        frame = node.send(POS, {"Position": LIVE_Y + (1e-6 if k % 2 else 0.0)})
        forged = evil.encode(POS, {"Position": EVIL_Y}, counter=((frame.data[1] & 0x0F) + 2) % 16)
        for msg in (forged, *junk_frames("empty", JUNK, forged)):
            node.bus.send(msg)
        node.send(PRES, {"PressureA": P_HOLD, "PressureB": 101300.0})
        rows.append(service(loop, k * TS))
        valves.append(node.collect(k * TS)[-1])
    assert all(r is not None for r in rows) and len(valves) == CYCLES
    on_forged = [i for i, r in enumerate(rows) if r.y == pytest.approx(EVIL_Y, abs=1e-7)]
    assert on_forged == [0]         # the attacker's first frame only (a one-frame loss explains it)
    flagged = Fault.CRC_ERROR | Fault.COUNTER_ERROR
    assert all(r.faults & flagged == flagged for r in rows[1:])     # both bits in every later cycle
    assert rows[0].faults & Fault.CRC_ERROR                          # the empty frames, from the first
    assert all(r.mode == Mode.FAILSAFE for r in rows[1:]) and set(valves[1:]) == {HOLD}
    summary = loop.summary()
    assert summary["rejections"]["bad_length"] == CYCLES * JUNK
    assert summary["rejections"]["wrong_sequence"] + summary["rejections"]["sync"] >= 2 * (CYCLES - 1)
    assert loop.counters.sequence_failsafe_cycles == CYCLES - 1
    assert loop.decoder.receiver(POS).allowed_delta == 2
    loop.close()


def _out_of_range(node, name: str = PRES) -> can.Message:
    """A pressure frame in sequence, valid CRC, PressureB raw 0xFFFFFF (167 MPa, above the range)."""
    msg = node.enc.encode(name, {"PressureA": P_HOLD, "PressureB": 101300.0})
    data = bytearray(msg.data)
    data[5:8] = b"\xff\xff\xff"
    data[0] = e2e_crc(name, data)
    return can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, data=data)


BAD_PRESSURE = {
    "length": (lambda node: empty(0x111), "bad_length", Fault.CRC_ERROR),
    "short": (lambda node: can.Message(arbitration_id=0x111, is_extended_id=False,
                                       data=bytes(node.enc.encode(PRES, {"PressureA": P_HOLD,
                                                                         "PressureB": 101300.0}).data[:7])),
              "bad_length", Fault.CRC_ERROR),
    "crc": (lambda node: crc_broken(node.enc.encode(PRES, {"PressureA": P_HOLD, "PressureB": 101300.0})),
            "bad_crc", Fault.CRC_ERROR),
    "remote": (lambda node: can.Message(arbitration_id=0x111, is_extended_id=False, is_remote_frame=True,
                                        dlc=8), "remote_frame", Fault.CRC_ERROR),
    "range": (_out_of_range, "out_of_range", Fault.SENSOR_IMPLAUSIBLE),
    "unknown": (lambda node: can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(8)),
                "unknown_id", 0),
}


@pytest.mark.parametrize("kind", sorted(BAD_PRESSURE))
def test_every_rejected_frame_sets_its_fault_bit_and_is_counted(problem, kind):
    """One bad pressure frame beside a healthy sample (tolerated: [watchdog] ClutchPressure = 1):
    the cycle stays in RUN, carries the bit of the rejection (also on the bus) and counts it;
    the next healthy cycle has no bit. An unknown id (another node's frame) is counted, no bit."""
    make, reason, bit = BAD_PRESSURE[kind]
    assert REJECTION_FAULTS.get(reason, 0) == int(bit)
    loop, node, bus = make_loop(problem, CONFIG)
    for k in range(4):
        node.sample(LIVE_Y + (1e-6 if k % 2 else 0.0), LIVE_Y)
        service(loop, k * TS)
    node.collect()
    node.send("ClutchReference", {"Reference": LIVE_Y})
    node.send(POS, {"Position": LIVE_Y})
    node.bus.send(make(node))
    row = service(loop, 4 * TS)
    node.sample(LIVE_Y + 1e-6, LIVE_Y)
    after = service(loop, 5 * TS)
    node.collect()
    assert loop.decoder.rejections == {reason: 1}
    assert row.mode == Mode.RUN and after.mode == Mode.RUN
    alarm = Fault.CRC_ERROR | Fault.COUNTER_ERROR | Fault.SENSOR_IMPLAUSIBLE
    assert row.faults & alarm == bit and after.faults & alarm == 0
    pages = [s for s in node.status if s["FaultBits"] & alarm]
    assert len(pages) == (2 if bit else 0) and all(s["FaultBits"] & alarm == bit for s in pages)
    loop.close()


def test_bad_length_and_bad_crc_frames_of_one_cycle_are_all_counted_and_flag_it(problem):
    loop, node, bus = make_loop(problem, CONFIG)
    for k in range(4):
        node.sample(LIVE_Y + (1e-6 if k % 2 else 0.0), LIVE_Y)
        service(loop, k * TS)
    node.sample(LIVE_Y, LIVE_Y)
    for _ in range(7):
        node.bus.send(empty(0x120))                                          # ClutchReference
        node.bus.send(crc_broken(node.enc.encode(PRES, {"PressureA": P_HOLD, "PressureB": 101300.0})))
    row = service(loop, 4 * TS)
    assert loop.decoder.rejections == {"bad_length": 7, "bad_crc": 7}
    assert row.faults & Fault.CRC_ERROR and not row.faults & Fault.COUNTER_ERROR
    # the 7 corrupted pressure frames did not widen the window: the next frame in sequence
    # after them, 8 counter steps on, is a wrong sequence (before: accepted, 7 "lost")
    assert loop.decoder.receiver(PRES).allowed_delta == 2
    node.sample(LIVE_Y + 1e-6, LIVE_Y)
    row = service(loop, 5 * TS)
    assert loop.decoder.rejections["wrong_sequence"] == 1
    assert row.faults & Fault.COUNTER_ERROR and row.mode == Mode.FAILSAFE     # a sensor stream broke
    loop.close()
