"""The one encoder/decoder of the CAN contract, with E2E counter and CRC.

E2E scheme (AUTOSAR E2E profile 1 style, defined in ``clutch.dbc``):

* every message has ``Crc`` (8 bit, byte-aligned; byte 0 in clutch.dbc) and
  ``AliveCounter`` (4 bit, 0..15, wraps), both filled by :class:`FrameEncoder`;
* ``AliveCounter`` increments by one per sent frame of that message;
* ``Crc`` = CRC-8 SAE J1850 (poly 0x1D, init 0xFF, xorout 0xFF, not reflected,
  check 0x4B for ``b"123456789"``) over all payload bytes except the Crc byte,
  in order, followed by the message's 16-bit data id (attribute ``E2EDataId``),
  low byte then high byte.

The receiver (:class:`FrameDecoder`) runs the E2E profile 1 check per message
(:class:`E2EReceiver`, statuses :class:`E2EStatus`). With ``delta`` the counter
step since the last frame with a valid CRC and a new counter, and ``allowed`` =
``max_delta_counter`` (attribute ``E2EMaxDeltaCounter``, default 2) plus one per
receive cycle (:meth:`FrameDecoder.check`, once per cycle on the receiver's
clock) that brought no such frame (at most 15). The window widens with *time*
only, as profile 1's MaxDeltaCounter does per call of E2E_P01Check: a cycle with
no frame, with only corrupted (CRC or length) frames or with only repeated
counters counts once, however many frames it brought; without :meth:`check` calls
the window stays ``max_delta_counter``. Corrupted and repeated frames never widen it:

==============================  ==================  =========================
first frame (or after reset)    INITIAL             accepted
delta 0                         REPEATED            rejected, ``counter``
1 <= delta <= allowed           OK / OK_SOME_LOST   accepted, ``delta - 1`` lost
delta > allowed                 WRONG_SEQUENCE      rejected, ``wrong_sequence``
in sequence after that, the
first ``sync_frames`` (2)       SYNC                rejected, ``sync``
CRC or length wrong             WRONG_CRC           rejected, ``bad_crc`` ...
cycle without any frame         NO_NEW_DATA         (:meth:`FrameDecoder.check`)
==============================  ==================  =========================

A wrong sequence moves the reference to the frame that caused it (as profile 1
does), so two interleaved streams (a replay or a second sender beside the live
one, with or without corrupted frames in between) keep each other in
WRONG_SEQUENCE / SYNC: after at most the one frame a one-frame loss explains,
neither is accepted until one of them stops. A replay
whose counters equal the live ones (a multiple of 16 frames old) reads as
REPEATED frames; with ``max_no_new_or_repeated=0`` every repeated frame also
costs a resynchronisation, so of such a stream at most its first frame is accepted.

Authenticated frames (:mod:`dbc.secoc`, SecOC style) are an option: given a
:class:`dbc.secoc.KeyRing` (``keys=``), the encoder sends every message the contract
authenticates as a CAN FD frame carrying the secured PDU (the classical frame, its
freshness value and truncated MAC) and the decoder verifies it *before* the E2E check:
a classical frame of such a message (``not_secured``), a wrong MAC (``bad_mac``) or a
freshness value that did not increase (``stale_freshness``) is an :class:`AuthError`
and never reaches the E2E receiver. Without keys nothing changes: classical frames only.

Everything per message (id, length, scaling, ranges, choices, data id, allowed
delta, SecOC lengths) is read from the cantools database; nothing is hard-coded here except
the two E2E signal names. Encoders/decoders are not thread-safe: one per thread.
"""
from __future__ import annotations

import collections
import enum
import logging
import math
import numbers
import re
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field

import can
import cantools
from cantools.database.can import Database, Message
from cantools.database.conversion import BaseConversion
from cantools.database.namedsignalvalue import NamedSignalValue

from . import data_id as _data_id
from . import load_database
from . import max_delta_counter as _max_delta_counter
from .errors import (AuthError, BadCrc, BadFrameType, BadLength, BadMac, ContractError, CounterError,
                     DbcError, EncodeError, FrameError, NotSecured, RepeatedCounter, Resynchronising,
                     SignalOutOfRange, StaleFreshness, UnknownFrameId, WrongSequence)
from .secoc import KeyRing, SecOCReceiver, SecOCTransmitter

__all__ = ["crc8_j1850", "e2e_crc", "FrameEncoder", "FrameDecoder", "DecodedFrame", "Fault",
           "E2EStatus", "E2EReceiver", "COUNTER_REASONS", "DEFAULT_SYNC_FRAMES",
           "DbcError", "ContractError", "EncodeError", "FrameError", "UnknownFrameId",
           "BadFrameType", "BadLength", "BadCrc", "CounterError", "RepeatedCounter",
           "WrongSequence", "Resynchronising", "SignalOutOfRange", "AuthError", "NotSecured", "BadMac",
           "StaleFreshness", "AUTH_REASONS"]

log = logging.getLogger(__name__)

CRC_SIGNAL = "Crc"
COUNTER_SIGNAL = "AliveCounter"
COUNTER_MODULO = 16
_E2E = frozenset((CRC_SIGNAL, COUNTER_SIGNAL))
#: Consecutive frames in sequence a receiver rejects after a wrong sequence (default).
DEFAULT_SYNC_FRAMES = 2
#: The ``FrameError.reason`` s of the AliveCounter check (all :class:`CounterError`).
COUNTER_REASONS = frozenset((RepeatedCounter.reason, WrongSequence.reason, Resynchronising.reason))
#: The ``FrameError.reason`` s of the SecOC authenticator (all :class:`AuthError`).
AUTH_REASONS = frozenset((NotSecured.reason, BadMac.reason, StaleFreshness.reason))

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
    """CRC-8 SAE J1850: poly 0x1D, init 0xFF, xorout 0xFF, not reflected.

    >>> hex(crc8_j1850(b"123456789"))  # the standard check value
    '0x4b'
    """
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
    """The contract CRC of a payload of message ``name`` (the Crc byte itself is ignored).

    :raises ContractError: if ``name`` is not a message of the database (or it
        lacks the E2E signals).

    >>> frame = FrameEncoder().encode("ValveCommand", {"ValveState": "FILL"})
    >>> e2e_crc("ValveCommand", frame.data) == frame.data[0]  # Crc is byte 0
    True
    >>> e2e_crc("ValveCommand", bytes(8)) == e2e_crc("ValveCommand", b"\\xff" + bytes(7))
    True
    """
    db = db if db is not None else load_database()
    try:
        msg = db.get_message_by_name(name)
    except KeyError as exc:
        raise ContractError(f"message {name!r} is not in the database") from exc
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
    """Encodes signal dicts into ``can.Message``, filling AliveCounter and Crc.

    :param db: the contract (default :func:`dbc.load_database`).
    :param keys: SecOC keys (None: classical frames only, as without authentication); with
        keys every authenticated message is sent as its secured CAN FD frame.
    :raises ContractError: if a message of ``db`` lacks what the codec needs.
    """

    def __init__(self, db: Database | None = None, *, keys: KeyRing | None = None) -> None:
        self.db = db if db is not None else load_database()
        self._by_name = {lay.message.name: lay for lay in _layouts(self.db).values()}
        self._counters: dict[str, int] = {}
        #: the SecOC sending side (None: no keys)
        self.secoc: SecOCTransmitter | None = SecOCTransmitter(keys) if keys is not None else None

    def secured(self, name: str) -> bool:
        """True when frames of ``name`` go out authenticated (keys given and the contract says so)."""
        return self.secoc is not None and name in self.secoc.profiles

    def secure(self, name: str, authentic: bytes | bytearray) -> can.Message:
        """The secured CAN FD frame of an authentic PDU (a classical frame's data) of ``name``,
        with the next freshness value.

        :raises EncodeError: if ``name`` is not authenticated (or there are no keys), or its
            freshness counter is exhausted.
        """
        if not self.secured(name):
            raise EncodeError(f"{name}: not an authenticated message (or no keys)")
        assert self.secoc is not None
        lay = self._get(name)
        data = self.secoc.protect(name, bytes(authentic))
        return can.Message(arbitration_id=lay.message.frame_id, is_extended_id=False,
                           is_fd=True, bitrate_switch=False, dlc=len(data), data=data)

    def _get(self, name: str) -> _Layout:
        try:
            return self._by_name[name]
        except KeyError as exc:
            raise EncodeError(f"unknown message {name!r}; known: {sorted(self._by_name)}") from exc

    def encode_pdu(self, name: str, signals: Mapping[str, SignalValue], *,
                   counter: int | None = None) -> bytearray:
        """The classical frame's data (the authentic PDU) of :meth:`encode`, AliveCounter advanced;
        never secured (:meth:`secure` makes the secured frame of it).

        :raises EncodeError: as :meth:`encode`.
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
        return data

    def encode(self, name: str, signals: Mapping[str, SignalValue], *,
               counter: int | None = None) -> can.Message:
        """Encode one frame; choices may be ints or choice names.

        ``counter`` overrides the next AliveCounter (fault injection); the
        sequence continues from it.

        :raises EncodeError: for an unknown message or signal, a value out of
            range or not finite, a missing signal, ``AliveCounter``/``Crc`` in
            ``signals`` or a ``counter`` outside 0..15.

        >>> enc = FrameEncoder()
        >>> frame = enc.encode("ValveCommand", {"ValveState": "FILL"})
        >>> hex(frame.arbitration_id), frame.dlc
        ('0x100', 8)
        >>> enc.encode("ValveCommand", {"ValveState": 2}).data[1] & 0x0F  # AliveCounter
        1
        >>> enc.encode("ValveCommand", {"ValveState": 7})
        Traceback (most recent call last):
        ...
        dbc.errors.EncodeError: cannot encode ValveCommand (0x100): ...
        """
        data = self.encode_pdu(name, signals, counter=counter)
        lay = self._by_name[name]
        if self.secoc is not None and name in self.secoc.profiles:
            return self.secure(name, data)
        return can.Message(arbitration_id=lay.message.frame_id, is_extended_id=False,
                           is_fd=bool(lay.message.is_fd), dlc=lay.message.length, data=data)

    def encode_pages(self, name: str, signals: Mapping[str, SignalValue]) -> list[can.Message]:
        """Encode all signals of a (multiplexed) message: one frame per multiplexer value.

        ``signals`` holds every signal except the multiplexer; a plain message gives one frame.

        :raises EncodeError: as :meth:`encode`, for nested multiplexing, a signal
            missing from a page or a signal of no page.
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


class E2EStatus(enum.Enum):
    """Outcome of the E2E profile 1 check of one message (AUTOSAR ``E2E_P01STATUS_*``)."""

    OK = "ok"
    OK_SOME_LOST = "ok_some_lost"
    INITIAL = "initial"
    REPEATED = "repeated"
    WRONG_SEQUENCE = "wrong_sequence"
    SYNC = "sync"
    WRONG_CRC = "wrong_crc"
    NO_NEW_DATA = "no_new_data"

    @property
    def accepted(self) -> bool:
        """True for the statuses whose frame is used: OK, OK_SOME_LOST, INITIAL."""
        return self in _ACCEPTED


_ACCEPTED = frozenset((E2EStatus.OK, E2EStatus.OK_SOME_LOST, E2EStatus.INITIAL))


@dataclass(slots=True)
class E2EReceiver:
    """The E2E profile 1 receive state of one message (rules: the module docstring).

    ``status`` is the outcome of the latest frame or :meth:`check`,
    ``outcomes`` counts every outcome, ``missed`` the receive cycles (:meth:`check`
    calls) since the last frame with a valid CRC and a new counter that brought
    no such frame (each widens ``allowed_delta`` by one; corrupted and repeated
    frames do not count, only the cycles), ``sync_remaining`` the frames still to be
    rejected in a resynchronisation, ``lost`` the frames lost before the latest
    one. ``max_no_new_or_repeated`` (None: off) is profile 1's
    MaxNoNewOrRepeatedData: after more REPEATED / NO_NEW_DATA outcomes than
    that, the next frame in sequence starts a resynchronisation.
    """

    name: str
    max_delta_counter: int
    sync_frames: int
    max_no_new_or_repeated: int | None = None
    status: E2EStatus = E2EStatus.NO_NEW_DATA
    last_counter: int | None = None
    sync_remaining: int = 0
    missed: int = 0
    lost: int = 0
    outcomes: collections.Counter = field(default_factory=collections.Counter)
    _stale: int = 0
    _fresh: bool = False
    _advanced: bool = False

    @property
    def allowed_delta(self) -> int:
        """The largest AliveCounter delta the next frame may have."""
        return min(self.max_delta_counter + self.missed, COUNTER_MODULO - 1)

    def _set(self, status: E2EStatus) -> E2EStatus:
        self.status = status
        self.outcomes[status] += 1
        if status is E2EStatus.REPEATED or status is E2EStatus.NO_NEW_DATA:
            self._stale = min(self._stale + 1, 255)
        return status

    def _miss(self) -> None:
        self.missed = min(self.missed + 1, COUNTER_MODULO - 1)

    def corrupted(self) -> E2EStatus:
        """A frame of this message arrived with a wrong CRC or length (its counter is unknown).

        It does not widen the window: only a receive cycle without a new frame does (:meth:`check`)."""
        self._fresh = True
        return self._set(E2EStatus.WRONG_CRC)

    def receive(self, counter: int) -> E2EStatus:
        """Check the AliveCounter of a frame with a valid CRC; sets ``lost``."""
        self._fresh = True
        self.lost = 0
        if self.last_counter is None:
            self.last_counter, self.missed, self.sync_remaining, self._stale = counter, 0, 0, 0
            self._advanced = True
            return self._set(E2EStatus.INITIAL)
        delta = (counter - self.last_counter) % COUNTER_MODULO
        if delta == 0:
            return self._set(E2EStatus.REPEATED)
        in_sequence = delta <= self.allowed_delta
        stale, self._stale = self._stale, 0
        self.last_counter, self.missed, self._advanced = counter, 0, True
        if not in_sequence:
            self.sync_remaining = self.sync_frames
            return self._set(E2EStatus.WRONG_SEQUENCE)
        if self.max_no_new_or_repeated is not None and stale > self.max_no_new_or_repeated:
            self.sync_remaining = self.sync_frames
        if self.sync_remaining:
            self.sync_remaining -= 1
            return self._set(E2EStatus.SYNC)
        self.lost = delta - 1
        return self._set(E2EStatus.OK if delta == 1 else E2EStatus.OK_SOME_LOST)

    def check(self) -> E2EStatus:
        """Once per receive cycle: NO_NEW_DATA if no frame came since the previous call,
        else the latest frame's status. A cycle that brought no frame with a valid CRC and
        a new counter (none, or only corrupted or repeated ones) lets the next frame jump
        one step further (``missed`` + 1), once per cycle whatever the number of frames."""
        if not self._advanced:
            self._miss()
        self._advanced = False
        if self._fresh:
            self._fresh = False
            return self.status
        return self._set(E2EStatus.NO_NEW_DATA)

    def reset(self) -> None:
        """Forget the counter state: the next frame is INITIAL (``outcomes`` are kept)."""
        self.last_counter, self.sync_remaining, self.missed, self.lost = None, 0, 0, 0
        self.status, self._fresh, self._stale, self._advanced = E2EStatus.NO_NEW_DATA, False, 0, False


def _per_message(value: int | Mapping[str, int] | None, names: list[str], what: str,
                 lo: int, hi: int, default: Callable[[str], int | None]) -> dict[str, int | None]:
    """``{message: setting}``: one int for all, a mapping for some (others ``default``)."""
    given = value if isinstance(value, Mapping) else {n: value for n in names if value is not None}
    unknown = sorted(set(given) - set(names))
    if unknown:
        raise ValueError(f"{what}: unknown message(s) {unknown}; known: {sorted(names)}")
    out = {n: given[n] if n in given else default(n) for n in names}
    for name, n in out.items():
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or not lo <= n <= hi):
            raise ValueError(f"{what} of {name}: {n!r} not an integer in {lo}..{hi}")
    return out


class FrameDecoder:
    """Validates and decodes received frames (id, type, length, CRC, counter, ranges).

    :param db: the contract (default :func:`dbc.load_database`).
    :param max_delta_counter: largest accepted AliveCounter delta (1..15): one int
        for every message, or ``{message: int}``; default per message its DBC
        attribute ``E2EMaxDeltaCounter`` (2: at most 1 lost frame between two).
    :param sync_frames: frames in sequence rejected after a wrong sequence
        (0..255, int or ``{message: int}``; default 2).
    :param max_no_new_or_repeated: profile 1's MaxNoNewOrRepeatedData (0..254,
        int or ``{message: int}``; default None: off); e.g. 0 makes any repeated
        frame (a replay with the live counters) cost a resynchronisation.
    :param keys: SecOC keys (None: classical frames, no authentication); with keys every
        authenticated message must arrive as its secured CAN FD frame with a valid MAC and
        a fresh freshness value (else :class:`AuthError`, before the E2E check).
    :raises ValueError: if a setting names an unknown message or is out of range.
    :raises ContractError: if a message of ``db`` lacks what the codec needs.

    Rejections raise a :class:`FrameError` subclass and are counted in
    ``rejections[reason]``; accepted frames in ``accepted``, lost frames (counter
    jumps) per message in ``lost``. The E2E state of each message is
    :meth:`receiver` (status and outcome counters); call :meth:`check` (or
    :meth:`check_all`) once per receive cycle to detect NO_NEW_DATA. The counter
    state advances with every frame whose CRC is valid, also when a signal is then
    out of range.
    """

    def __init__(self, db: Database | None = None, *,
                 max_delta_counter: int | Mapping[str, int] | None = None,
                 sync_frames: int | Mapping[str, int] = DEFAULT_SYNC_FRAMES,
                 max_no_new_or_repeated: int | Mapping[str, int] | None = None,
                 keys: KeyRing | None = None) -> None:
        self.db = db if db is not None else load_database()
        self._layouts = _layouts(self.db)
        #: the SecOC receiving side (None: no keys)
        self.secoc: SecOCReceiver | None = SecOCReceiver(keys) if keys is not None else None
        names = [lay.message.name for lay in self._layouts.values()]
        deltas = _per_message(max_delta_counter, names, "max_delta_counter", 1, COUNTER_MODULO - 1,
                              lambda n: _max_delta_counter(n, self.db))
        syncs = _per_message(sync_frames, names, "sync_frames", 0, 255,
                             lambda n: DEFAULT_SYNC_FRAMES)
        stale = _per_message(max_no_new_or_repeated, names, "max_no_new_or_repeated", 0, 254,
                             lambda n: None)
        self._rx = {n: E2EReceiver(n, deltas[n], syncs[n], stale[n]) for n in names}
        self.rejections: collections.Counter[str] = collections.Counter()
        self.lost: collections.Counter[str] = collections.Counter()
        self.accepted = 0
        self._secured_ids = frozenset(p.frame_id for p in self.secoc.profiles.values()) \
            if self.secoc is not None else frozenset()

    def receiver(self, name: str) -> E2EReceiver:
        """The E2E receive state of message ``name``.

        :raises KeyError: if ``name`` is not a message of the database.
        """
        try:
            return self._rx[name]
        except KeyError as exc:
            raise KeyError(f"unknown message {name!r}") from exc

    def status(self, name: str) -> E2EStatus:
        """The E2E status of message ``name``: its latest frame's or :meth:`check`'s.

        :raises KeyError: if ``name`` is not a message of the database.
        """
        return self.receiver(name).status

    def check(self, name: str) -> E2EStatus:
        """Once per receive cycle of ``name``: NO_NEW_DATA if no frame of it arrived since the
        previous call, else its latest status. A cycle without a frame with a valid CRC and a
        new counter (none, or only corrupted or repeated ones) widens the allowed delta by one.

        :raises KeyError: if ``name`` is not a message of the database.
        """
        return self.receiver(name).check()

    def check_all(self, names: Iterable[str] | None = None) -> dict[str, E2EStatus]:
        """:meth:`check` of several messages (default: all).

        :raises KeyError: if a name is not a message of the database.
        """
        return {n: self.check(n) for n in (self._rx if names is None else names)}

    def reset(self, name: str | None = None) -> None:
        """Forget the counter state of one message (or all): the next frame is INITIAL.

        :raises KeyError: if ``name`` is not a message of the database.
        """
        for rx in (self._rx.values() if name is None else (self.receiver(name),)):
            rx.reset()

    def decode(self, msg: can.Message) -> DecodedFrame:
        """Validate and decode one frame (SI signals, choices as ints).

        :raises UnknownFrameId: for an id not in the database or an extended id.
        :raises BadFrameType: for an error, remote or CAN FD frame.
        :raises BadLength: if DLC or payload length differ from the DBC's.
        :raises BadCrc: if the E2E CRC does not match.
        :raises CounterError: (:class:`RepeatedCounter`, :class:`WrongSequence`,
            :class:`Resynchronising`) if the AliveCounter check rejects the frame.
        :raises SignalOutOfRange: for a signal outside its DBC range.
        :raises AuthError: (with keys: :class:`NotSecured`, :class:`BadMac`,
            :class:`StaleFreshness`) if an authenticated message fails its authenticator.

        Every rejection is a :class:`FrameError`, counted in ``rejections[reason]``.

        >>> enc, dec = FrameEncoder(), FrameDecoder()
        >>> dec.decode(enc.encode("ValveCommand", {"ValveState": "FILL"}))
        DecodedFrame(name='ValveCommand', signals={'ValveState': 3}, timestamp=0.0, counter=0, lost=0, frame_id=256)
        >>> bad = enc.encode("ValveCommand", {"ValveState": "VENT"})
        >>> bad.data[1] ^= 0xF0  # corrupt the payload: the CRC no longer matches
        >>> dec.decode(bad)
        Traceback (most recent call last):
        ...
        dbc.errors.BadCrc: ValveCommand (0x100): CRC expected 0x..., got 0x...
        >>> dec.rejections
        Counter({'bad_crc': 1})
        """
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

    def _layout_of(self, msg: can.Message) -> _Layout:
        """The layout of a data frame with a known standard id, in the frame format its message
        declares (``VFrameFormat``: classical, or CAN FD for a message longer than 8 bytes; with
        keys a secured message is CAN FD, checked by the authenticator)."""
        fid = msg.arbitration_id
        secured = self.secoc is not None and fid in self._secured_ids
        lay = None if msg.is_extended_id else self._layouts.get(fid)
        declared_fd = lay is not None and bool(lay.message.is_fd)
        fd = bool(msg.is_fd) and not secured and not declared_fd
        classic = not msg.is_fd and not secured and declared_fd
        for flag, kind in ((msg.is_error_frame, "error"), (msg.is_remote_frame, "remote"),
                           (fd, "CAN FD"), (classic, "classical")):
            if flag:
                raise BadFrameType(f"{kind} frame with id 0x{fid:X} rejected", frame_id=fid,
                                   reason=f"{kind.replace(' ', '_').lower()}_frame")
        if lay is None:
            kind = "extended" if msg.is_extended_id else "standard"
            raise UnknownFrameId(f"unknown {kind} frame id 0x{fid:X}", frame_id=fid)
        return lay

    def _decode(self, msg: can.Message) -> DecodedFrame:
        lay = self._layout_of(msg)
        m, fid = lay.message, lay.message.frame_id
        rx = self._rx[m.name]
        ctx = {"frame_id": fid, "name": m.name}
        data = bytes(msg.data or b"")
        if self.secoc is not None and m.name in self.secoc.profiles:
            data = self.secoc.verify(m.name, data, bool(msg.is_fd), msg.dlc)   # before the E2E check
        elif msg.dlc != m.length or len(data) != m.length:
            rx.corrupted()
            raise BadLength(f"{m.name} (0x{fid:03X}): expected {m.length} bytes, got dlc "
                            f"{msg.dlc} with {len(data)} data bytes", **ctx)
        want = lay.crc(data)
        if data[lay.crc_byte] != want:
            rx.corrupted()
            raise BadCrc(f"{m.name} (0x{fid:03X}): CRC expected 0x{want:02X}, "
                         f"got 0x{data[lay.crc_byte]:02X}", **ctx)
        try:
            raw = m.decode(data, decode_choices=False, scaling=False)
        except cantools.database.DecodeError as exc:
            rx.corrupted()
            raise SignalOutOfRange(f"{m.name} (0x{fid:03X}): {exc}", **ctx) from exc
        counter = int(raw.pop(COUNTER_SIGNAL))
        raw.pop(CRC_SIGNAL)
        lost = self._check_counter(rx, fid, counter)
        self._check_ranges(lay, raw)
        signals = {k: lay.conversions[k].raw_to_scaled(v, False) for k, v in raw.items()}
        return DecodedFrame(m.name, signals, msg.timestamp, counter, lost, fid)

    @staticmethod
    def _check_counter(rx: E2EReceiver, fid: int, counter: int) -> int:
        """Lost frames before this one; raises the :class:`CounterError` of a rejected counter."""
        last, allowed = rx.last_counter, rx.allowed_delta
        status = rx.receive(counter)
        if status.accepted:
            return rx.lost
        where = f"{rx.name} (0x{fid:03X}): AliveCounter"
        ctx = {"frame_id": fid, "name": rx.name}
        if status is E2EStatus.REPEATED:
            raise RepeatedCounter(f"{where} {counter} repeated", **ctx)
        if status is E2EStatus.WRONG_SEQUENCE:
            delta = (counter - last) % COUNTER_MODULO
            raise WrongSequence(f"{where} jumped {last} -> {counter}, delta {delta} > {allowed}: "
                                f"wrong sequence, resynchronising over {rx.sync_frames} frames", **ctx)
        done = rx.sync_frames - rx.sync_remaining
        raise Resynchronising(f"{where} {counter} in sequence, resynchronising "
                              f"({done} of {rx.sync_frames} frames)", **ctx)

    @staticmethod
    def _check_ranges(lay: _Layout, raw: Mapping[str, int]) -> None:
        """Raise :class:`SignalOutOfRange` for a raw value outside its DBC range (choices allowed)."""
        m = lay.message
        for sname, value in raw.items():
            lo, hi = lay.limits[sname]
            if not lo <= value <= hi and value not in lay.choice_raws[sname]:
                sig = m.get_signal_by_name(sname)
                raise SignalOutOfRange(
                    f"{m.name}.{sname} (0x{m.frame_id:03X}): raw {value} -> "
                    f"{sig.conversion.raw_to_scaled(value, False)} {sig.unit or ''} outside "
                    f"[{sig.minimum}, {sig.maximum}]", frame_id=m.frame_id, name=m.name)
