"""Property-based fuzz test of the decoder: arbitrary ids, data, dlc and flags."""
from __future__ import annotations

import can
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import dbc
from dbc.codec import E2EStatus, FrameDecoder, FrameEncoder, FrameError, e2e_crc

DB = dbc.load_database()
MESSAGES = {m.frame_id: m for m in DB.messages}
rare = st.sampled_from([False] * 9 + [True])        # a flag set in one frame of ten


@st.composite
def raw_frames(draw) -> can.Message:
    """Any frame: known or random id, random payload, length and flags; often a valid CRC."""
    fid = draw(st.one_of(st.sampled_from(sorted(MESSAGES)), st.integers(0, 0x7FF),
                         st.integers(0, 0x1FFFFFFF)))
    extended = fid > 0x7FF or draw(rare)
    data = bytearray(draw(st.one_of(st.binary(min_size=8, max_size=8), st.binary(max_size=64))))
    dlc = draw(st.one_of(st.just(len(data)), st.integers(0, 15)))
    if fid in MESSAGES and len(data) == 8 and draw(st.booleans()):
        m = MESSAGES[fid]
        data[m.get_signal_by_name("Crc").start // 8] = e2e_crc(m.name, data)
    return can.Message(arbitration_id=fid, is_extended_id=extended, data=data, dlc=dlc,
                       is_remote_frame=draw(rare), is_error_frame=draw(rare), is_fd=draw(rare),
                       timestamp=draw(st.floats(0, 1e9)))


@st.composite
def encoded_frames(draw, encoder: FrameEncoder) -> can.Message:
    """A valid frame from the encoder (its counters advance: often in sequence)."""
    m = draw(st.sampled_from(DB.messages))
    frames = encoder.encode_pages(m.name, {
        s.name: draw(st.integers(int(s.minimum), int(s.maximum))) if s.scale == 1
        else draw(st.floats(s.minimum, s.maximum))
        for s in m.signals if s.name not in ("Crc", "AliveCounter") and not s.is_multiplexer})
    return draw(st.sampled_from(frames))


def attributable(msg: can.Message) -> bool:
    """The frame reaches a message's E2E check (a classical data frame with a known id)."""
    return (msg.arbitration_id in MESSAGES and not msg.is_extended_id and not msg.is_error_frame
            and not msg.is_remote_frame and bool(msg.is_fd) == bool(MESSAGES[msg.arbitration_id].is_fd))


def round_trip(frame) -> None:
    """Re-encode an accepted frame and decode it again: the same signals and counter."""
    again = FrameEncoder().encode(frame.name, frame.signals, counter=frame.counter)
    back = FrameDecoder().decode(again)
    assert (back.name, back.signals, back.counter) == (frame.name, frame.signals, frame.counter)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_decoder_fuzz(data):
    enc, dec = FrameEncoder(), FrameDecoder()
    n_frames = data.draw(st.integers(1, 40))
    rejected = accepted = 0
    per_message = {m.name: 0 for m in DB.messages}
    for _ in range(n_frames):
        msg = data.draw(st.one_of(raw_frames(), encoded_frames(enc)))
        if data.draw(rare):
            dec.check_all()
        try:
            frame = dec.decode(msg)          # anything but a FrameError fails the test
        except FrameError as exc:
            rejected += 1
            assert exc.reason in dec.rejections
        else:
            accepted += 1
            assert frame.frame_id == msg.arbitration_id and frame.timestamp == msg.timestamp
            round_trip(frame)
        if attributable(msg):
            per_message[MESSAGES[msg.arbitration_id].name] += 1
    assert sum(dec.rejections.values()) == rejected and dec.accepted == accepted
    for name, n in per_message.items():
        outcomes = dec.receiver(name).outcomes
        assert sum(outcomes.values()) - outcomes[E2EStatus.NO_NEW_DATA] == n, name
