"""Watchdogs of the control loop: message freshness, E2E sequence and frame rejections.

:class:`MessageWatchdog` supervises the messages the controller needs
(``ClutchPosition``, ``ClutchPressure``, ``ClutchReference``). ``[watchdog]
<Message> = n`` is the number of consecutive frames of that message that may
be missing: a message is *stale* when its latest valid frame is older than
``(n + grace) x cycle_time`` (cycle time from the DBC, ``grace`` =
``[loop] trigger_grace``). With the default n = 0 for ClutchPosition the very
first missing position frame puts the valves into the failsafe state at the
deadline of that cycle (within one cycle). A message that becomes stale is
logged once, counted in :attr:`MessageWatchdog.timeouts` and its last value is
no longer used; it is logged again when it recovers. The decoder's AliveCounter
state is deliberately *not* reset on a timeout: a sender that froze and repeats
its last frame must stay rejected. ``ClutchPreview`` is not one of them (the loop
leaves it out): a missing or stale preview is no failsafe, the cycle uses r_N = r
(:class:`runtime.state.PreviewInput`, with the same ``(n + grace) x cycle_time`` rule
and ``[watchdog] ClutchPreview = n``); for a problem with preview :class:`E2EWatch`
runs its per-cycle check too (not strict: a sequence error only makes it unusable).

:class:`E2EWatch` runs the codec's per-cycle E2E profile 1 check
(``FrameDecoder.check``: NO_NEW_DATA when no frame of a message came since the
previous cycle; a cycle without a new frame in sequence, whether it brought no
frame or only corrupted or repeated ones, widens the counter delta the next frame
may have by one: by elapsed cycles of the loop clock, never by the number of bad
frames) once per cycle for ``ClutchPosition``, ``ClutchPressure`` and ``ClutchReference``
after the queue was drained, and says which stream the control needs (position,
pressure, reference) had a REPEATED, WRONG_SEQUENCE or SYNC outcome since the previous
cycle: the loop then sends the failsafe valve in that same cycle, whatever
``[watchdog]`` allows for lost frames (a stream out of sequence is not a lost
frame: it is a second sender, a replay or a reset sender; the codec accepts
its frames again only after ``sync_frames`` in sequence). The reference is supervised
like the sensors: an attacker whose ClutchReference frames run one counter step ahead
of the TCU's makes every live frame REPEATED, and that cycle fails safe. A counter jump after
a real gap is accepted only within the delta the cycles without a new frame
allowed; a larger one is WRONG_SEQUENCE. Every outcome is counted per message
(:meth:`E2EWatch.summary`).

:class:`RejectionWatch` turns the codec's rejection counters into the FaultBits of
the cycles in which they happened (:data:`REJECTION_FAULTS`): a frame of the
contract that fails the integrity check (bad CRC, wrong length, a remote or CAN
FD frame with a contract id) sets CRC_ERROR, every AliveCounter reason of
``dbc.codec.COUNTER_REASONS`` (repeated, wrong sequence, resynchronising)
COUNTER_ERROR, a signal outside its DBC range SENSOR_IMPLAUSIBLE (the range is
the first plausibility check), every reason of the SecOC authenticator
(``dbc.codec.AUTH_REASONS``: a classical frame of an authenticated message, a wrong MAC,
a stale freshness value; only with keys) AUTH_ERROR. A frame rejected by the
authenticator never reaches the E2E check or the store: if no authentic frame of a
message comes, the message goes stale and the cycle fails safe. An unknown id sets no bit: on a shared bus the
frames of other nodes are not faults; it is counted (``rejections``) like every
rejection.
"""
from __future__ import annotations

import collections
import logging
from typing import Iterable, Mapping

import dbc
from dbc.codec import (AUTH_REASONS, COUNTER_REASONS, AuthError, BadCrc, BadFrameType, BadLength, E2EStatus, Fault,
                       FrameDecoder, FrameError, SignalOutOfRange)

from .contract import POSITION, PRESSURE, REFERENCE
from .state import FrameStore

__all__ = ["MessageWatchdog", "RejectionWatch", "E2EWatch", "TIMEOUT_FAULTS", "REJECTION_FAULTS",
           "COUNTER_REASONS", "SEQUENCE_ERRORS"]

log = logging.getLogger(__name__)

#: message -> the FaultBits bit set while it is stale
TIMEOUT_FAULTS: dict[str, int] = {
    POSITION: int(Fault.POSITION_TIMEOUT),
    PRESSURE: int(Fault.PRESSURE_TIMEOUT),
    REFERENCE: int(Fault.REFERENCE_TIMEOUT),
}


class MessageWatchdog:
    """Freshness of the required messages.

    :param missed: ``{message: frames that may be missing}``.
    :param grace: fraction of a cycle time added to the limit (trigger jitter).
    :param decoder: the loop's ``FrameDecoder`` (kept for diagnostics; its DBC gives the cycle times).
    :param cycle_times: ``{message: cycle time [s]}`` instead of the DBC's (a contract table's).
    :param bits: ``{message: FaultBits bit}`` set while it is stale (default :data:`TIMEOUT_FAULTS`).
    :raises dbc.ContractError: for a message that is not in the DBC or has no cycle time.
    """

    def __init__(self, missed: Mapping[str, int], grace: float,
                 decoder: FrameDecoder | None = None, *, cycle_times: Mapping[str, float] | None = None,
                 bits: Mapping[str, int] | None = None) -> None:
        self.limits: dict[str, float] = {}
        db = decoder.db if decoder is not None else None
        for name, n in missed.items():
            cycle = cycle_times[name] if cycle_times is not None else dbc.cycle_time(name, db)
            self.limits[name] = (int(n) + float(grace)) * cycle + 1e-9
        self.decoder = decoder
        self.stale: dict[str, bool] = {name: True for name in self.limits}
        self.seen: dict[str, bool] = {name: False for name in self.limits}
        self.timeouts: collections.Counter[str] = collections.Counter()
        bits = TIMEOUT_FAULTS if bits is None else bits
        self._bits = [(name, bits.get(name, 0), limit) for name, limit in self.limits.items()]

    def check(self, store: FrameStore, now: float) -> int:
        """FaultBits of the stale messages at loop time ``now`` (updates transitions)."""
        bits = 0
        rx = store.rx_time
        for name, bit, limit in self._bits:
            t = rx.get(name)
            is_stale = t is None or now - t > limit
            if is_stale:
                bits |= bit
            if is_stale != self.stale[name]:
                self._transition(name, is_stale, store, now)
        return bits

    def _transition(self, name: str, is_stale: bool, store: FrameStore, now: float) -> None:
        self.stale[name] = is_stale
        if is_stale:
            self.timeouts[name] += 1
            log.warning("%s timed out (no valid frame for %.1f ms): failsafe", name,
                        1e3 * (now - store.rx_time.get(name, now)))
            store.drop(name)
        else:
            if self.seen[name]:
                log.warning("%s valid again", name)
            else:
                log.info("%s received", name)
            self.seen[name] = True

    @property
    def all_fresh(self) -> bool:
        """True when no supervised message is stale."""
        return not any(self.stale.values())


def _reasons(error: type[FrameError]) -> set[str]:
    """The rejection reasons of a codec error class and its subclasses."""
    return {error.reason} | {r for sub in error.__subclasses__() for r in _reasons(sub)}


#: codec rejection reason -> the FaultBits bit of the cycle in which it happened (the module
#: docstring); ``unknown_id`` sets none (frames of other nodes on a shared bus)
REJECTION_FAULTS: dict[str, int] = {
    **dict.fromkeys(_reasons(BadCrc) | _reasons(BadLength), int(Fault.CRC_ERROR)),
    **dict.fromkeys((f"{kind}_frame" for kind in ("error", "remote", "can_fd")), int(Fault.CRC_ERROR)),
    **dict.fromkeys(_reasons(BadFrameType), int(Fault.CRC_ERROR)),
    **dict.fromkeys(COUNTER_REASONS, int(Fault.COUNTER_ERROR)),
    **dict.fromkeys(_reasons(SignalOutOfRange), int(Fault.SENSOR_IMPLAUSIBLE)),
    **dict.fromkeys(AUTH_REASONS | _reasons(AuthError), int(Fault.AUTH_ERROR)),
}


class RejectionWatch:
    """FaultBits for codec rejections since the previous cycle (:data:`REJECTION_FAULTS`):
    CRC_ERROR for a bad CRC, a wrong length or a wrong frame type, COUNTER_ERROR for every
    reason of ``dbc.codec.COUNTER_REASONS``, SENSOR_IMPLAUSIBLE for a value out of range,
    AUTH_ERROR for every reason of ``dbc.codec.AUTH_REASONS``."""

    _BITS = REJECTION_FAULTS

    def __init__(self, decoder: FrameDecoder) -> None:
        self.decoder = decoder
        self._last: dict[str, int] = dict(decoder.rejections)

    def check(self) -> int:
        """Bits of the rejection reasons that occurred since the last call."""
        rej = self.decoder.rejections
        bits = 0
        if rej != self._last:
            for reason, n in rej.items():
                if n != self._last.get(reason, 0):
                    bits |= self._BITS.get(reason, 0)
            self._last = dict(rej)
        return bits


#: E2E outcomes of a frame that mean the stream is not one sender in sequence.
SEQUENCE_ERRORS = frozenset((E2EStatus.REPEATED, E2EStatus.WRONG_SEQUENCE, E2EStatus.SYNC))


class E2EWatch:
    """The per-cycle E2E check of the supervised messages (see the module docstring).

    :param decoder: the loop's ``FrameDecoder``.
    :param names: the messages checked once per cycle.
    :param strict: the messages whose sequence errors fail the cycle safe (the sensor streams
        and the reference).
    """

    def __init__(self, decoder: FrameDecoder, names: Iterable[str] = (POSITION, PRESSURE, REFERENCE),
                 strict: Iterable[str] = (POSITION, PRESSURE, REFERENCE)) -> None:
        self.decoder = decoder
        self.names = tuple(names)
        self.strict = tuple(n for n in strict if n in self.names)
        self._seen = {n: self._errors(n) for n in self.strict}
        #: cycles in which a strict stream had a sequence error (each one a failsafe cycle)
        self.broken_cycles: collections.Counter[str] = collections.Counter()
        #: the latest cycle's status per message
        self.status: dict[str, E2EStatus] = {}

    def _errors(self, name: str) -> int:
        outcomes = self.decoder.receiver(name).outcomes
        return sum(outcomes[s] for s in SEQUENCE_ERRORS)

    def check(self) -> tuple[str, ...]:
        """Once per cycle, after draining: ``decoder.check`` of every message; returns the strict
        messages with a REPEATED / WRONG_SEQUENCE / SYNC outcome since the previous call."""
        check = self.decoder.check
        for name in self.names:
            self.status[name] = check(name)
        broken = []
        for name in self.strict:
            n = self._errors(name)
            if n != self._seen[name]:
                self._seen[name] = n
                broken.append(name)
                self.broken_cycles[name] += 1
        return tuple(broken)

    def summary(self) -> dict[str, dict[str, int]]:
        """Every E2E outcome counted per message (frames and NO_NEW_DATA cycles), plus the
        failsafe cycles of sequence errors (``"failsafe_cycles"``)."""
        out = {}
        for name in self.names:
            outcomes = self.decoder.receiver(name).outcomes
            row = {s.value: int(outcomes[s]) for s in E2EStatus}
            if name in self.strict:
                row["failsafe_cycles"] = int(self.broken_cycles[name])
            out[name] = row
        return out
