"""Fault injection on CAN frames: :class:`InjectedFault` and :class:`FaultInjector`.

The plant node applies faults to the frames it publishes, and the scripted
commander (or a test controller) to the ``ValveCommand`` frames it sends, to
exercise the receivers' E2E checks: stop publishing a message, corrupt its
CRC, repeat its AliveCounter, send it with a wrong length, bias a signal, each
in a window of simulated time.

Faults name messages of ``clutch.dbc`` unless given another database (``db``: a contract's,
:mod:`dbc.contract`), which the :class:`FaultInjector` encoding them must share.
"""
from __future__ import annotations

import collections
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields
from typing import Optional

import can
from cantools.database.can import Database

import dbc
from dbc.codec import COUNTER_SIGNAL, CRC_SIGNAL, FrameEncoder

from ._toml import is_finite_number
from .errors import PlantConfigError

__all__ = ["FAULT_KINDS", "TIME_EPS", "InjectedFault", "FaultInjector"]

#: Fault kinds of :class:`InjectedFault`.
FAULT_KINDS = ("drop", "corrupt_crc", "repeat_counter", "wrong_length", "bias", "stuck", "delay")
#: Tolerance of comparisons of simulated times [s] (sample instants are k * Ts in floating point).
TIME_EPS = 1e-9



@dataclass(frozen=True)
class InjectedFault:
    """One fault on one message during ``start <= t < stop`` (simulated seconds).

    kinds: ``drop`` (the frame is not sent and its AliveCounter does not
    advance: a sender that falls silent), ``corrupt_crc`` (the Crc byte is
    inverted), ``repeat_counter`` (fresh data sent with the previous
    AliveCounter, valid CRC), ``wrong_length`` (the last data byte is cut off),
    ``bias`` (``value`` in SI units added to ``signal`` before encoding), ``stuck`` (every data
    signal, or only ``signal`` if given, keeps the value of the last frame sent before the
    window: a frozen sensor whose transmitter still runs, counter and CRC fresh), ``delay``
    (the frame carries the signals measured ``value`` seconds earlier, the oldest sent if the
    run is younger: a sensor with latency, counter and CRC fresh).
    ``db``: the database the message is checked against (None: ``clutch.dbc``); not part of
    the fault's value (repr, equality, hash).

    :raises PlantConfigError: for an unknown kind or message, a window without
        ``0 <= start < stop``, a bias without a valid signal or finite value, or
        a ``signal`` on another kind, a delay ``value`` that is not a positive finite number.
    """

    kind: str
    message: str
    start: float = 0.0
    stop: float = math.inf
    signal: Optional[str] = None
    value: float = 0.0
    db: Optional[Database] = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise PlantConfigError(f"fault kind {self.kind!r}: must be one of {', '.join(FAULT_KINDS)}")
        try:
            msg = (self.db if self.db is not None else dbc.load_database()).get_message_by_name(self.message)
        except KeyError as exc:
            raise PlantConfigError(f"fault {self.kind}: unknown message {self.message!r}") from exc
        if not (isinstance(self.start, (int, float)) and isinstance(self.stop, (int, float))
                and 0.0 <= self.start < self.stop):
            raise PlantConfigError(f"fault {self.kind} on {self.message}: need 0 <= start < stop, "
                                   f"got start={self.start!r}, stop={self.stop!r}")
        names = [s.name for s in msg.signals if s.name not in (CRC_SIGNAL, COUNTER_SIGNAL)]
        if self.kind == "stuck":
            if self.signal is not None and self.signal not in names:
                raise PlantConfigError(f"fault stuck on {self.message}: signal must be one of "
                                       f"{', '.join(names)}, got {self.signal!r}")
        elif self.kind == "delay":
            if self.signal is not None:
                raise PlantConfigError("fault delay: 'signal' does not apply (the whole frame is delayed)")
            if not (is_finite_number(self.value) and self.value > 0.0):
                raise PlantConfigError(f"fault delay on {self.message}: value must be a delay > 0 s, "
                                       f"got {self.value!r}")
        elif self.kind == "bias":
            if self.signal not in names:
                raise PlantConfigError(f"fault bias on {self.message}: signal must be one of "
                                       f"{', '.join(names)}, got {self.signal!r}")
            if not is_finite_number(self.value):
                raise PlantConfigError(f"fault bias on {self.message}.{self.signal}: value must be finite")
        elif self.signal is not None:
            raise PlantConfigError(f"fault {self.kind}: 'signal' applies to bias and stuck faults only")

    def active(self, t: float) -> bool:
        """True while simulated time ``t`` [s] lies in the fault's window."""
        return self.start - TIME_EPS <= t < self.stop - TIME_EPS

    @classmethod
    def from_mapping(cls, values: Mapping[str, object], where: str = "fault",
                     db: Optional[Database] = None) -> "InjectedFault":
        """From a table such as ``{"kind": "drop", "message": "ClutchPosition", ...}`` (messages of
        ``db``, default ``clutch.dbc``).

        :raises PlantConfigError: (messages starting with ``where``) for a value
            that is not a table, an unknown key, and as the constructor.

        >>> InjectedFault.from_mapping({"kind": "drop", "message": "ClutchPosition", "start": 0.5})
        InjectedFault(kind='drop', message='ClutchPosition', start=0.5, stop=inf, signal=None, value=0.0)
        >>> InjectedFault.from_mapping({"kind": "drop", "mesage": "ClutchPosition"}, "[[fault]] 1")
        Traceback (most recent call last):
        ...
        plant_emulator.errors.PlantConfigError: [[fault]] 1: unknown key(s) mesage (expected ...)
        """
        if not isinstance(values, Mapping):
            raise PlantConfigError(f"{where}: must be a table, got {values!r}")
        known = {f.name for f in fields(cls) if f.name != "db"}
        unknown = sorted(set(values) - known)
        if unknown:
            raise PlantConfigError(f"{where}: unknown key(s) {', '.join(unknown)} "
                                   f"(expected {', '.join(sorted(known))})")
        for key in ("kind", "message"):
            if not isinstance(values.get(key), str):
                raise PlantConfigError(f"{where}: {key!r} must be a string")
        try:
            return cls(**dict(values), db=db)
        except (PlantConfigError, TypeError) as exc:
            raise PlantConfigError(f"{where}: {exc}") from exc


class FaultInjector:
    """Encodes frames through the codec with the active :class:`InjectedFault` s applied.

    ``applied[(kind, message)]`` counts the frames each fault changed (or dropped).
    ``db``: the database of the encoder (None: ``clutch.dbc``); every fault's message must be in it.

    :raises PlantConfigError: for a fault whose message ``db`` does not have.

    >>> from dbc.codec import FrameDecoder, FrameEncoder
    >>> injector = FaultInjector([InjectedFault("corrupt_crc", "ValveCommand", start=0.1)])
    >>> enc, dec = FrameEncoder(), FrameDecoder()
    >>> dec.decode(injector.encode(enc, "ValveCommand", {"ValveState": 3}, t=0.0)).signals
    {'ValveState': 3}
    >>> dec.decode(injector.encode(enc, "ValveCommand", {"ValveState": 3}, t=0.1))
    Traceback (most recent call last):
    ...
    dbc.errors.BadCrc: ValveCommand (0x100): CRC expected 0x..., got 0x...
    >>> injector.applied
    Counter({('corrupt_crc', 'ValveCommand'): 1})
    """

    def __init__(self, faults: Iterable[InjectedFault] = (), *, saturate: bool = False,
                 db: Optional[Database] = None) -> None:
        self.faults = tuple(faults)
        #: clamp every signal to its DBC range after any bias (a sensor or transmitter that saturates)
        self.saturate = saturate
        self.applied: collections.Counter[tuple[str, str]] = collections.Counter()
        self._db = db if db is not None else dbc.load_database()
        names = {m.name for m in self._db.messages}
        for f in self.faults:
            if f.message not in names:
                raise PlantConfigError(f"fault {f.kind}: message {f.message!r} is not in the DBC of the "
                                       f"encoder (messages: {', '.join(sorted(names))})")
        self._ranges = {(m.name, s.name): (s.minimum, s.maximum) for m in self._db.messages for s in m.signals}
        self._last_counter: dict[str, int] = {}
        self._track_counter = {f.message for f in self.faults if f.kind == "repeat_counter"}
        #: per message with a delay fault: (t, signals) of the longest delay's frames, oldest first
        self._keep = {f.message: max(g.value for g in self.faults if g.message == f.message and g.kind == "delay")
                      for f in self.faults if f.kind == "delay"}
        self._history: dict[str, collections.deque] = {m: collections.deque() for m in self._keep}
        #: the signals of each message's last frame before this one; a stuck fault's frozen values
        self._last_values: dict[str, dict] = {}
        self._frozen: dict[int, dict] = {}

    def encode(self, encoder: FrameEncoder, name: str, signals: Mapping[str, float],
               t: float) -> Optional[can.Message]:
        """``encoder.encode(name, signals)`` with the faults active at t; None: dropped.

        With ``saturate`` every value is clamped to its signal's DBC range after any bias.

        :raises dbc.codec.EncodeError: as :meth:`dbc.codec.FrameEncoder.encode`.
        """
        active = [f for f in self.faults if f.message == name and f.active(t)]
        kinds = {f.kind for f in active}
        if "drop" in kinds:
            self.applied[("drop", name)] += 1
            return None
        values = self._past(name, dict(signals), active, t)
        for f in active:
            if f.kind == "bias":
                values[f.signal] = values[f.signal] + f.value
                self.applied[("bias", name)] += 1
        if self.saturate:
            values = {s: self._clamp(name, s, v) for s, v in values.items()}
        counter = None
        if "repeat_counter" in kinds and name in self._last_counter:
            counter = self._last_counter[name]
            self.applied[("repeat_counter", name)] += 1
        msg = encoder.encode(name, values, counter=counter)
        self._damage(msg, name, kinds)
        return msg

    def _past(self, name: str, values: dict, active: list[InjectedFault], t: float) -> dict:
        """The signals with the active delay and stuck faults applied; records what they need."""
        out = values
        history = self._history.get(name)
        if history is not None:
            history.append((t, values))
            while len(history) > 1 and history[1][0] <= t - self._keep[name] + TIME_EPS:
                history.popleft()      # history[0]: the newest frame at least the longest delay old
        for f in active:
            if f.kind == "delay":
                out = next((v for tv, v in reversed(history) if tv <= t - f.value + TIME_EPS), history[0][1])
                self.applied[("delay", name)] += 1
        for i, f in enumerate(self.faults):
            if f.kind == "stuck" and any(f is g for g in active):
                frozen = self._frozen.setdefault(i, self._last_values.get(name, out))
                out = {**out, **{s: frozen[s] for s in ([f.signal] if f.signal else frozen) if s in out}}
                self.applied[("stuck", name)] += 1
        self._last_values[name] = values
        return dict(out)

    def _clamp(self, name: str, signal: str, value: float) -> float:
        """``value`` within the DBC range of ``name.signal`` (an open side: unbounded)."""
        lo, hi = self._ranges[(name, signal)]
        if lo is not None and value < lo:
            return lo
        if hi is not None and value > hi:
            return hi
        return value

    def _damage(self, msg: can.Message, name: str, kinds: set[str]) -> None:
        """Remember the counter sent; corrupt the CRC / cut the frame if those faults are active."""
        m = self._db.get_message_by_name(name)
        if name in self._track_counter:
            self._last_counter[name] = int(m.decode(bytes(msg.data), decode_choices=False,
                                                    scaling=False)[COUNTER_SIGNAL])
        if "corrupt_crc" in kinds:
            data = bytearray(msg.data)
            data[m.get_signal_by_name(CRC_SIGNAL).start // 8] ^= 0xFF
            msg.data = data
            self.applied[("corrupt_crc", name)] += 1
        if "wrong_length" in kinds:
            msg.data = bytearray(msg.data[:-1])
            msg.dlc = len(msg.data)
            self.applied[("wrong_length", name)] += 1
