"""The one encoder/decoder of the CAN contract, with E2E counter and CRC.

E2E scheme (AUTOSAR E2E Profile-1-like, defined in ``clutch.dbc``):

* every message has ``Crc`` (8 bit, byte-aligned; byte 0 in clutch.dbc) and
  ``AliveCounter`` (4 bit, 0..15, wraps), both filled by :class:`FrameEncoder`;
* ``AliveCounter`` increments by one per sent frame of that message; a receiver
  rejects a repeated counter and reports a jump of ``d`` as ``d - 1`` lost frames
  (jumps larger than ``max_counter_gap`` are rejected, the receiver then resyncs);
* ``Crc`` = CRC-8 SAE J1850 (poly 0x1D, init 0xFF, xorout 0xFF, not reflected,
  check 0x4B for ``b"123456789"``) over all payload bytes except the Crc byte,
  in order, followed by the message's 16-bit data id (attribute ``E2EDataId``),
  low byte then high byte.

Everything per message (id, length, scaling, ranges, choices, data id) is read
from the cantools database; nothing is hard-coded here except the two E2E
signal names. Encoders/decoders are not thread-safe: one per thread.
"""
from __future__ import annotations

import collections
import enum
import logging
import math
import numbers
import re
from collections.abc import Mapping
from dataclasses import dataclass, field

import can
import cantools
from cantools.database.can import Database, Message
from cantools.database.conversion import BaseConversion
from cantools.database.namedsignalvalue import NamedSignalValue

from . import data_id as _data_id
from . import load_database
from .errors import (BadCrc, BadFrameType, BadLength, ContractError, CounterError, DbcError,
                     EncodeError, FrameError, SignalOutOfRange, UnknownFrameId)

__all__ = ["crc8_j1850", "e2e_crc", "FrameEncoder", "FrameDecoder", "DecodedFrame", "Fault",
           "DbcError", "ContractError", "EncodeError", "FrameError", "UnknownFrameId",
           "BadFrameType", "BadLength", "BadCrc", "CounterError", "SignalOutOfRange"]

log = logging.getLogger(__name__)

CRC_SIGNAL = "Crc"
COUNTER_SIGNAL = "AliveCounter"
COUNTER_MODULO = 16
_E2E = frozenset((CRC_SIGNAL, COUNTER_SIGNAL))

SignalValue = float | int | str


def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_TABLE = _crc8_table(0x1D)


def crc8_j1850(data: bytes) -> int:
    """CRC-8 SAE J1850: poly 0x1D, init 0xFF, xorout 0xFF, not reflected."""
    crc = 0xFF
    for byte in data:
        crc = _TABLE[crc ^ byte]
    return crc ^ 0xFF


@dataclass(frozen=True)
class _Layout:
    """What the codec needs of one message, checked once against the contract."""

    message: Message
    data_id: int
    crc_byte: int
    limits: dict[str, tuple[int, int]]   # raw [lo, hi] of every value signal
    choice_raws: dict[str, frozenset[int]]
    conversions: dict[str, BaseConversion]  # cantools raw -> scaled conversion per value signal

    def crc(self, data: bytes | bytearray) -> int:
        body = bytes(data[:self.crc_byte]) + bytes(data[self.crc_byte + 1:])
        return crc8_j1850(body + self.data_id.to_bytes(2, "little"))


def _layout(msg: Message, db: Database) -> _Layout:
    names = {s.name for s in msg.signals}
    if not _E2E <= names:
        raise ContractError(f"message {msg.name!r} lacks {sorted(_E2E - names)}")
    crc = msg.get_signal_by_name(CRC_SIGNAL)
    aligned = crc.start % 8 == (0 if crc.byte_order == "little_endian" else 7)
    if crc.length != 8 or not aligned or crc.is_signed or crc.scale != 1 or crc.offset != 0:
        raise ContractError(f"{msg.name}.{CRC_SIGNAL} must be an unscaled byte-aligned uint8")
    ctr = msg.get_signal_by_name(COUNTER_SIGNAL)
    if ctr.length != 4 or ctr.is_signed or ctr.scale != 1 or ctr.offset != 0:
        raise ContractError(f"{msg.name}.{COUNTER_SIGNAL} must be an unscaled uint4")
    limits, choice_raws, conversions = {}, {}, {}
    for sig in msg.signals:
        if sig.name in _E2E:
            continue
        if sig.is_float or sig.scale <= 0:
            raise ContractError(f"{msg.name}.{sig.name}: only integer signals with a positive "
                                f"factor are supported")
        lo, hi = (-(1 << sig.length - 1), (1 << sig.length - 1) - 1) if sig.is_signed \
            else (0, (1 << sig.length) - 1)
        if sig.minimum is not None:
            lo = max(lo, math.ceil((sig.minimum - sig.offset) / sig.scale - 1e-6))
        if sig.maximum is not None:
            hi = min(hi, math.floor((sig.maximum - sig.offset) / sig.scale + 1e-6))
        limits[sig.name] = (lo, hi)
        choice_raws[sig.name] = frozenset(int(v) for v in (sig.choices or {}))
        conversions[sig.name] = sig.conversion
    return _Layout(msg, _data_id(msg, db), crc.start // 8, limits, choice_raws, conversions)


def _layouts(db: Database) -> dict[int, _Layout]:
    return {m.frame_id: _layout(m, db) for m in db.messages}


def e2e_crc(name: str, data: bytes | bytearray, db: Database | None = None) -> int:
    """The contract CRC of a payload of message ``name`` (the Crc byte itself is ignored)."""
    db = db if db is not None else load_database()
    try:
        msg = db.get_message_by_name(name)
    except KeyError:
        raise ContractError(f"message {name!r} is not in the database") from None
    return _layout(msg, db).crc(data)


def _fault_flag(db: Database) -> type[enum.IntFlag]:
    """``enum.IntFlag`` built from the ``bitN NAME`` list in the FaultBits comment."""
    comment = db.get_message_by_name("ControllerStatus").get_signal_by_name("FaultBits").comment
    members = {name: 1 << int(bit) for bit, name in
               re.findall(r"\bbit(\d+)\s+([A-Z][A-Z0-9_]*)", comment or "")}
    if not members:
        raise ContractError("ControllerStatus.FaultBits comment lists no 'bitN NAME' faults")
    return enum.IntFlag("Fault", members, module=__name__)


#: Fault bits of ``ControllerStatus.FaultBits`` (POSITION_TIMEOUT = bit 0, ...).
Fault = _fault_flag(load_database())


def _plain(name: str, key: str, value: object) -> SignalValue:
    """Python int/float/str of a signal value (numpy scalars and IntFlags included)."""
    if isinstance(value, (str, NamedSignalValue)):
        return str(value)
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        if not math.isfinite(value):
            raise EncodeError(f"{name}.{key}: value {value} is not finite")
        return float(value)
    raise EncodeError(f"{name}.{key}: expected a number or choice name, got {value!r}")


class FrameEncoder:
    """Encodes signal dicts into ``can.Message``, filling AliveCounter and Crc."""

    def __init__(self, db: Database | None = None) -> None:
        self.db = db if db is not None else load_database()
        self._by_name = {lay.message.name: lay for lay in _layouts(self.db).values()}
        self._counters: dict[str, int] = {}

    def _get(self, name: str) -> _Layout:
        try:
            return self._by_name[name]
        except KeyError:
            raise EncodeError(f"unknown message {name!r}; known: {sorted(self._by_name)}") from None

    def encode(self, name: str, signals: Mapping[str, SignalValue], *,
               counter: int | None = None) -> can.Message:
        """Encode one frame; choices may be ints or choice names.

        ``counter`` overrides the next AliveCounter (fault injection); the
        sequence continues from it.
        """
        lay = self._get(name)
        reserved = _E2E & signals.keys()
        if reserved:
            raise EncodeError(f"{name}: {sorted(reserved)} are filled by the codec, do not pass them")
        plain = {key: _plain(name, key, value) for key, value in signals.items()}
        if counter is None:
            counter = (self._counters.get(name, -1) + 1) % COUNTER_MODULO
        elif not 0 <= counter < COUNTER_MODULO:
            raise EncodeError(f"{name}: counter {counter} not in 0..{COUNTER_MODULO - 1}")
        payload = {**plain, COUNTER_SIGNAL: counter, CRC_SIGNAL: 0}
        try:
            data = bytearray(lay.message.encode(payload, strict=True))
        except (cantools.database.EncodeError, KeyError, ValueError, TypeError,
                OverflowError) as exc:
            raise EncodeError(f"cannot encode {name} (0x{lay.message.frame_id:03X}): {exc}") from exc
        data[lay.crc_byte] = lay.crc(data)
        self._counters[name] = counter
        return can.Message(arbitration_id=lay.message.frame_id, is_extended_id=False,
                           is_fd=False, dlc=lay.message.length, data=data)

    def encode_pages(self, name: str, signals: Mapping[str, SignalValue]) -> list[can.Message]:
        """Encode all signals of a (multiplexed) message: one frame per multiplexer value.

        ``signals`` holds every signal except the multiplexer; a plain message gives one frame.
        """
        msg = self._get(name).message
        muxes = [s for s in msg.signals if s.is_multiplexer]
        if not muxes:
            return [self.encode(name, signals)]
        if len(muxes) > 1:
            raise EncodeError(f"{name}: nested multiplexing is not supported")
        mux = muxes[0].name
        pages = sorted({i for s in msg.signals if s.multiplexer_signal == mux
                        for i in (s.multiplexer_ids or ())})
        frames, used = [], set()
        for page in pages:
            members = {s.name for s in msg.signals if s.multiplexer_signal != mux
                       or page in (s.multiplexer_ids or ())} - _E2E - {mux}
            missing = members - signals.keys()
            if missing:
                raise EncodeError(f"{name} page {mux}={page}: missing signals {sorted(missing)}")
            used |= members
            frames.append(self.encode(name, {mux: page, **{k: signals[k] for k in members}}))
        unknown = set(signals) - used
        if unknown:
            raise EncodeError(f"{name}: unknown signals {sorted(unknown)}")
        return frames


@dataclass(frozen=True, slots=True)
class DecodedFrame:
    """A validated frame: SI signals (choices as ints), without AliveCounter/Crc."""

    name: str
    signals: dict[str, float | int]
    timestamp: float
    counter: int
    lost: int = 0
    frame_id: int = field(default=0)


class FrameDecoder:
    """Validates and decodes received frames (id, type, length, CRC, counter, ranges).

    Rejections raise a :class:`FrameError` subclass and are counted in
    ``rejections[reason]``; accepted frames in ``accepted``, lost frames (counter
    jumps) per message in ``lost``. The counter state of a message advances with
    every frame whose CRC is valid (also when a signal is then out of range); a
    jump beyond ``max_counter_gap`` is rejected and the receiver resynchronises.
    """

    def __init__(self, db: Database | None = None, max_counter_gap: int = COUNTER_MODULO - 1) -> None:
        if not 1 <= max_counter_gap < COUNTER_MODULO:
            raise ValueError(f"max_counter_gap {max_counter_gap} not in 1..{COUNTER_MODULO - 1}")
        self.db = db if db is not None else load_database()
        self.max_counter_gap = max_counter_gap
        self._layouts = _layouts(self.db)
        self._names = {lay.message.name for lay in self._layouts.values()}
        self._last: dict[str, int] = {}
        self.rejections: collections.Counter[str] = collections.Counter()
        self.lost: collections.Counter[str] = collections.Counter()
        self.accepted = 0

    def reset(self, name: str | None = None) -> None:
        """Forget the counter state of one message (or all), e.g. after a timeout."""
        if name is None:
            self._last.clear()
        elif name in self._names:
            self._last.pop(name, None)
        else:
            raise KeyError(f"unknown message {name!r}")

    def decode(self, msg: can.Message) -> DecodedFrame:
        """Validate and decode one frame; raises a :class:`FrameError` subclass."""
        try:
            frame = self._decode(msg)
        except FrameError as exc:
            self.rejections[exc.reason] += 1
            log.debug("rejected frame: %s", exc)
            raise
        self.accepted += 1
        if frame.lost:
            self.lost[frame.name] += frame.lost
        return frame

    def _decode(self, msg: can.Message) -> DecodedFrame:
        fid = msg.arbitration_id
        for flag, kind in ((msg.is_error_frame, "error"), (msg.is_remote_frame, "remote"),
                           (msg.is_fd, "CAN FD")):
            if flag:
                raise BadFrameType(f"{kind} frame with id 0x{fid:X} rejected", frame_id=fid,
                                   reason=f"{kind.replace(' ', '_').lower()}_frame")
        lay = None if msg.is_extended_id else self._layouts.get(fid)
        if lay is None:
            kind = "extended" if msg.is_extended_id else "standard"
            raise UnknownFrameId(f"unknown {kind} frame id 0x{fid:X}", frame_id=fid)
        m = lay.message
        ctx = {"frame_id": fid, "name": m.name}
        if msg.dlc != m.length or len(msg.data) != m.length:
            raise BadLength(f"{m.name} (0x{fid:03X}): expected {m.length} bytes, got dlc "
                            f"{msg.dlc} with {len(msg.data)} data bytes", **ctx)
        data = bytes(msg.data)
        want = lay.crc(data)
        if data[lay.crc_byte] != want:
            raise BadCrc(f"{m.name} (0x{fid:03X}): CRC expected 0x{want:02X}, "
                         f"got 0x{data[lay.crc_byte]:02X}", **ctx)
        try:
            raw = m.decode(data, decode_choices=False, scaling=False)
        except cantools.database.DecodeError as exc:
            raise SignalOutOfRange(f"{m.name} (0x{fid:03X}): {exc}", **ctx) from exc
        counter = int(raw.pop(COUNTER_SIGNAL))
        raw.pop(CRC_SIGNAL)
        lost = self._check_counter(m.name, fid, counter)
        for sname, value in raw.items():
            lo, hi = lay.limits[sname]
            if not lo <= value <= hi and value not in lay.choice_raws[sname]:
                sig = m.get_signal_by_name(sname)
                raise SignalOutOfRange(
                    f"{m.name}.{sname} (0x{fid:03X}): raw {value} -> "
                    f"{sig.conversion.raw_to_scaled(value, False)} {sig.unit or ''} outside "
                    f"[{sig.minimum}, {sig.maximum}]", **ctx)
        signals = {k: lay.conversions[k].raw_to_scaled(v, False) for k, v in raw.items()}
        return DecodedFrame(m.name, signals, msg.timestamp, counter, lost, fid)

    def _check_counter(self, name: str, fid: int, counter: int) -> int:
        """Lost frames since the last accepted counter; raises on repeat/too large jump."""
        last = self._last.get(name)
        self._last[name] = counter
        if last is None:
            return 0
        delta = (counter - last) % COUNTER_MODULO
        if delta == 0:
            raise CounterError(f"{name} (0x{fid:03X}): AliveCounter {counter} repeated",
                               frame_id=fid, name=name)
        if delta > self.max_counter_gap:
            raise CounterError(f"{name} (0x{fid:03X}): AliveCounter jumped {last} -> {counter}, "
                               f"gap {delta} > {self.max_counter_gap}", frame_id=fid, name=name)
        return delta - 1
