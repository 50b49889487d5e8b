"""The codec's E2E profile 1 receiver: allowed counter delta, statuses, resynchronisation."""
from __future__ import annotations

import can
import cantools
import pytest

import dbc
from dbc.codec import (COUNTER_REASONS, CounterError, E2EStatus, FrameDecoder, FrameEncoder,
                       FrameError, RepeatedCounter, Resynchronising, WrongSequence)

POS = "ClutchPosition"
LIVE, OLD = 0.020, 0.005          # live and replayed positions [m]


def position_frames(n: int, value: float, enc: FrameEncoder | None = None) -> list[can.Message]:
    enc = enc if enc is not None else FrameEncoder()
    return [enc.encode(POS, {"Position": value}) for _ in range(n)]


def feed(dec: FrameDecoder, msgs: list[can.Message]) -> list:
    """Decoded frame or the FrameError of each frame."""
    out = []
    for m in msgs:
        try:
            out.append(dec.decode(m))
        except FrameError as exc:
            out.append(exc)
    return out


def accepted(results: list) -> list:
    return [r for r in results if not isinstance(r, FrameError)]


def interleaved(offset: int, n: int = 50, *, replay_first: bool = False) -> tuple[list, list]:
    """Frames 0..4 live, then n live frames each with a replayed one beside it whose
    AliveCounter is ``offset`` ahead of the live frame's (mod 16): (warm-up, mixed)."""
    live_enc, old_enc = FrameEncoder(), FrameEncoder()
    warm = position_frames(5, LIVE, live_enc)
    mixed = []
    for k in range(n):
        live = live_enc.encode(POS, {"Position": LIVE})
        old = old_enc.encode(POS, {"Position": OLD}, counter=(5 + k + offset) % 16)
        mixed += [old, live] if replay_first else [live, old]
    return warm, mixed


def old_values(results: list) -> list:
    return [f for f in accepted(results) if f.signals["Position"] == pytest.approx(OLD, abs=1e-6)]


def test_interleaved_replay_is_a_wrong_sequence_and_does_not_override_the_live_stream():
    warm, mixed = interleaved(8)
    dec = FrameDecoder()
    feed(dec, warm)
    results = feed(dec, mixed)
    assert not old_values(results) and len(accepted(results)) == 1   # the first live frame only
    assert dec.rejections == {"wrong_sequence": 99}
    assert dec.status(POS) is E2EStatus.WRONG_SEQUENCE
    # the replay stops: the live stream is accepted again after 2 frames in sequence
    enc = FrameEncoder()
    after = feed(dec, [enc.encode(POS, {"Position": LIVE}, counter=(55 + k) % 16) for k in range(4)])
    assert [type(r) for r in after[:3]] == [WrongSequence, Resynchronising, Resynchronising]
    assert not isinstance(after[3], FrameError) and dec.status(POS) is E2EStatus.OK


@pytest.mark.parametrize("replay_first", [False, True])
@pytest.mark.parametrize("offset", range(2, 16))
def test_interleaved_replay_at_any_counter_offset_gets_at_most_one_frame_through(offset, replay_first):
    warm, mixed = interleaved(offset, replay_first=replay_first)
    dec = FrameDecoder()
    feed(dec, warm)
    results = feed(dec, mixed)
    assert len(old_values(results)) <= 1
    assert sum(dec.rejections.values()) >= 49 and set(dec.rejections) <= COUNTER_REASONS


@pytest.mark.parametrize("offset", [0, 1])
@pytest.mark.parametrize("replay_first", [False, True])
def test_replay_in_step_with_the_live_counters_is_rejected_with_max_no_new_or_repeated_0(offset, replay_first):
    warm, mixed = interleaved(offset, replay_first=replay_first)
    dec = FrameDecoder(max_no_new_or_repeated=0)
    feed(dec, warm)
    results = feed(dec, mixed)
    assert len(old_values(results)) <= 1 and len(accepted(results)) <= 2
    assert sum(dec.rejections.values()) >= 98


def test_counter_jumping_by_8_per_frame_is_rejected():
    enc, dec = FrameEncoder(), FrameDecoder()
    frames = [enc.encode(POS, {"Position": LIVE}, counter=8 * i % 16) for i in range(20)]
    results = feed(dec, frames)
    assert not isinstance(results[0], FrameError)                      # INITIAL
    assert all(isinstance(r, WrongSequence) for r in results[1:])
    assert dec.rejections == {"wrong_sequence": 19} and dec.accepted == 1
    assert "delta 8 > 2" in str(results[1])


def test_jumps_up_to_the_max_delta_are_lost_frames_beyond_it_a_wrong_sequence():
    enc = FrameEncoder()
    frames = position_frames(16, LIVE, enc)
    dec = FrameDecoder(max_delta_counter=3)
    assert dec.decode(frames[0]).lost == 0
    assert dec.decode(frames[3]).lost == 2 and dec.status(POS) is E2EStatus.OK_SOME_LOST
    with pytest.raises(WrongSequence, match="jumped 3 -> 7, delta 4 > 3"):
        dec.decode(frames[7])


def test_repeated_counter_rejected():
    enc, dec = FrameEncoder(), FrameDecoder()
    first, second = position_frames(2, LIVE, enc)
    dec.decode(first)
    for _ in range(3):
        with pytest.raises(RepeatedCounter, match="AliveCounter 0 repeated") as info:
            dec.decode(first)
        assert info.value.reason == "counter" and isinstance(info.value, CounterError)
    assert dec.status(POS) is E2EStatus.REPEATED
    assert dec.decode(second).lost == 0 and dec.status(POS) is E2EStatus.OK
    assert dec.rejections == {"counter": 3}


@pytest.mark.parametrize("sync_frames", [0, 1, 2, 4])
def test_resynchronisation_after_sync_frames_in_sequence(sync_frames):
    enc = FrameEncoder()
    dec = FrameDecoder(sync_frames={POS: sync_frames})
    dec.decode(enc.encode(POS, {"Position": LIVE}, counter=0))
    with pytest.raises(WrongSequence):
        dec.decode(enc.encode(POS, {"Position": LIVE}, counter=9))
    for i in range(sync_frames):
        with pytest.raises(Resynchronising, match=f"{i + 1} of {sync_frames} frames"):
            dec.decode(enc.encode(POS, {"Position": LIVE}))
        assert dec.status(POS) is E2EStatus.SYNC
    frame = dec.decode(enc.encode(POS, {"Position": LIVE}))
    assert frame.counter == (10 + sync_frames) % 16 and dec.status(POS) is E2EStatus.OK
    assert dec.rejections == {"wrong_sequence": 1, **({"sync": sync_frames} if sync_frames else {})}
    assert dec.receiver(POS).outcomes[E2EStatus.SYNC] == sync_frames


def test_a_jump_during_the_resynchronisation_starts_it_again():
    enc, dec = FrameEncoder(), FrameDecoder()
    dec.decode(enc.encode(POS, {"Position": LIVE}, counter=0))
    kinds = []
    for c in (8, 9, 3, 4, 5, 6):
        try:
            dec.decode(enc.encode(POS, {"Position": LIVE}, counter=c))
            kinds.append("ok")
        except CounterError as exc:
            kinds.append(exc.reason)
    assert kinds == ["wrong_sequence", "sync", "wrong_sequence", "sync", "sync", "ok"]


def test_no_new_data_per_cycle_widens_the_allowed_delta():
    enc = FrameEncoder()
    frames = position_frames(10, LIVE, enc)
    dec = FrameDecoder()
    dec.decode(frames[0])
    assert dec.check(POS) is E2EStatus.INITIAL             # a frame came in this cycle
    for _ in range(4):                                       # 4 cycles: the frames were lost on the bus
        assert dec.check(POS) is E2EStatus.NO_NEW_DATA
    assert dec.receiver(POS).allowed_delta == 6
    assert dec.decode(frames[5]).lost == 4 and dec.status(POS) is E2EStatus.OK_SOME_LOST
    assert dec.receiver(POS).allowed_delta == 2
    assert dec.receiver(POS).outcomes[E2EStatus.NO_NEW_DATA] == 4
    statuses = dec.check_all()
    assert statuses[POS] is E2EStatus.OK_SOME_LOST and statuses["ClutchPressure"] is E2EStatus.NO_NEW_DATA
    with pytest.raises(KeyError):
        dec.check("Nope")


def _crc_broken(m: can.Message) -> can.Message:
    bad = bytearray(m.data)
    bad[0] ^= 0xFF
    return can.Message(arbitration_id=m.arbitration_id, is_extended_id=False, data=bad)


def test_corrupted_frames_do_not_widen_the_allowed_delta_only_the_cycles_do():
    enc = FrameEncoder()
    frames = position_frames(8, LIVE, enc)
    dec = FrameDecoder()
    dec.decode(frames[0])
    for m in frames[1:6]:                                     # 5 corrupted frames in one cycle
        with pytest.raises(FrameError):
            dec.decode(_crc_broken(m))
        assert dec.status(POS) is E2EStatus.WRONG_CRC
    assert dec.receiver(POS).allowed_delta == 2
    with pytest.raises(WrongSequence, match="delta 6 > 2"):
        dec.decode(frames[6])
    assert dec.rejections == {"bad_crc": 5, "wrong_sequence": 1}
    # the same 5 frames one per receive cycle: each cycle without a new frame widens by one
    enc = FrameEncoder()
    frames = position_frames(8, LIVE, enc)
    dec = FrameDecoder()
    dec.decode(frames[0])
    dec.check(POS)
    for m in frames[1:6]:
        with pytest.raises(FrameError):
            dec.decode(_crc_broken(m))
        assert dec.check(POS) is E2EStatus.WRONG_CRC
    assert dec.receiver(POS).allowed_delta == 7
    assert dec.decode(frames[6]).lost == 5 and dec.receiver(POS).allowed_delta == 2
    assert dec.rejections == {"bad_crc": 5}


def test_a_cycle_of_only_repeated_frames_widens_by_one_whatever_their_number():
    enc, dec = FrameEncoder(), FrameDecoder()
    frames = position_frames(6, LIVE, enc)
    dec.decode(frames[0])
    dec.check(POS)
    for _ in range(3):                                        # 3 cycles of 5 repeated frames each
        for _ in range(5):
            with pytest.raises(RepeatedCounter):
                dec.decode(frames[0])
        assert dec.check(POS) is E2EStatus.REPEATED
    assert dec.receiver(POS).allowed_delta == 5 and dec.rejections == {"counter": 15}
    assert dec.decode(frames[4]).lost == 3


def test_silence_beyond_max_no_new_data_needs_a_resynchronisation():
    enc = FrameEncoder()
    frames = position_frames(6, LIVE, enc)
    dec = FrameDecoder(max_no_new_or_repeated=2, sync_frames=1)
    dec.decode(frames[0])
    dec.check(POS)
    for _ in range(3):
        dec.check(POS)
    with pytest.raises(Resynchronising):
        dec.decode(frames[1])                               # in sequence, but after 3 silent cycles
    assert dec.decode(frames[2]).lost == 0


def test_reset_makes_the_next_frame_initial_and_keeps_the_outcomes():
    enc, dec = FrameEncoder(), FrameDecoder()
    frames = position_frames(2, LIVE, enc)
    dec.decode(frames[1])
    dec.reset(POS)
    assert dec.status(POS) is E2EStatus.NO_NEW_DATA
    dec.decode(frames[0])
    assert dec.status(POS) is E2EStatus.INITIAL
    assert dec.receiver(POS).outcomes[E2EStatus.INITIAL] == 2
    assert [s.accepted for s in E2EStatus] == [True, True, True, False, False, False, False, False]


def test_max_delta_counter_from_the_dbc_attribute():
    text = dbc.DBC_PATH.read_text().replace('BA_ "E2EMaxDeltaCounter" BO_ 272 2;',
                                            'BA_ "E2EMaxDeltaCounter" BO_ 272 5;')
    db = cantools.database.load_string(text, database_format="dbc", strict=True)
    assert dbc.max_delta_counter(POS, db) == 5 and dbc.max_delta_counter("ValveCommand", db) == 2
    dec = FrameDecoder(db)
    assert dec.receiver(POS).max_delta_counter == 5
    enc = FrameEncoder(db)
    frames = [enc.encode(POS, {"Position": LIVE}) for _ in range(12)]
    dec.decode(frames[0])
    assert dec.decode(frames[5]).lost == 4
    with pytest.raises(WrongSequence):
        dec.decode(frames[11])
    assert FrameDecoder(db, max_delta_counter=1).receiver(POS).max_delta_counter == 1
    assert all(dbc.max_delta_counter(m.name) == 2 for m in dbc.load_database().messages)


@pytest.mark.parametrize("kwargs, match", [
    ({"max_delta_counter": 0}, "max_delta_counter of .*: 0 not an integer in 1..15"),
    ({"max_delta_counter": {"Nope": 2}}, "unknown message"),
    ({"sync_frames": -1}, "sync_frames"),
    ({"sync_frames": True}, "sync_frames"),
    ({"max_no_new_or_repeated": 2.5}, "max_no_new_or_repeated"),
])
def test_bad_settings_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        FrameDecoder(**kwargs)


def test_counter_reasons_are_the_counter_error_subclasses():
    assert COUNTER_REASONS == {"counter", "wrong_sequence", "sync"}
    assert {c.reason for c in (RepeatedCounter, WrongSequence, Resynchronising)} == COUNTER_REASONS
