"""What the control loop sends: ``ValveCommand`` first, then both ``ControllerStatus`` pages.

:class:`Sender` holds the ValveCommand frames pre-encoded by the codec for
every valve state and AliveCounter (the latency-critical send needs no
encoding; with SecOC keys the encoder only adds the freshness value and the MAC of the
pre-encoded frame, :meth:`dbc.codec.FrameEncoder.secure`), sends with retries and back-off on ``CanError`` (also ``OSError`` and the
``ValueError`` some interfaces raise: any send error; ``[send]``), and
skips status frames for a while (doubling, at most ``max_skip_cycles``) while
the valve command of the cycle needed retries or failed, so the valve command
keeps priority on a congested bus. As soon as a cycle's valve command goes out
at the first attempt (the bus takes frames again) the status frames of that
cycle are sent: they resume in the first cycle after an outage. A status frame
carries the fault bits of every status that was skipped or failed since the
last one that reached the bus, and SEND_ERROR for the failure that caused the
back-off, so the fault that made the status fall silent is on the bus once it
speaks again. Every frame sent goes to the bus log (if any) through the loop's
``log_tx`` callback. Send errors are counted, never raised.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Callable, Mapping, Optional

import can

from dbc.codec import Fault, FrameEncoder

from .config import SendSettings
from .contract import NO_LEAF_RAW, STATUS, VALVE, valve_levels

__all__ = ["Sender", "CommandLink", "clutch_link"]

log = logging.getLogger(__name__)

_F_SEND = int(Fault.SEND_ERROR)


#: ``status_signals(mode, faults, leaf, compute, deadline_misses)``: the status message's signals
StatusSignals = Callable[[int, int, int, float, int], dict]


@dataclass(frozen=True)
class CommandLink:
    """What a loop sends: the command message and signal with the raw value of each input level,
    and the status message (None: none) with the function giving its signals from the runtime's
    mode, fault bits, leaf (-1: none), compute time [s] and deadline misses."""

    command: str
    signal: str
    values: Mapping[int, int]
    status: Optional[str]
    status_signals: Optional[StatusSignals] = None


def _clutch_status(mode: int, faults: int, leaf: int, compute: float, misses: int) -> dict:
    return {"Mode": int(mode), "FaultBits": faults,
            "LeafIndex": NO_LEAF_RAW if leaf < 0 else min(int(leaf), NO_LEAF_RAW - 1),
            "ComputeTime": min(max(compute, 0.0), 0.065535),
            "DeadlineMisses": min(misses, 65535)}


def clutch_link() -> CommandLink:
    """The clutch's: ``ValveCommand.ValveState`` (the valve state is its own raw value) and both
    ``ControllerStatus`` pages."""
    return CommandLink(VALVE, "ValveState", {u: u for u in sorted(set(valve_levels().values()))},
                       STATUS, _clutch_status)


class Sender:
    """Command and status frames on ``bus`` (counters in ``counters``, a ``LoopCounters``).

    :param failsafe_valve: sent instead of a value that is not a level.
    :param log_tx: called with every frame sent (its timestamp set to the send time).
    :param link: the messages (default: the clutch's, :func:`clutch_link`).
    """

    def __init__(self, bus: can.BusABC, encoder: FrameEncoder, settings: SendSettings, counters,
                 failsafe_valve: int, status_enabled: bool = True,
                 log_tx: Optional[Callable[[can.Message], None]] = None,
                 link: Optional[CommandLink] = None) -> None:
        self.link = link = link if link is not None else clutch_link()
        status_enabled = status_enabled and link.status is not None
        self.bus = bus
        self.settings = settings
        self.counters = counters
        self.failsafe_valve = failsafe_valve
        self.status_enabled = status_enabled
        self.encoder = encoder
        self.log_tx = log_tx
        #: a send failed since :meth:`take_failure` was last called
        self.failed = False
        self._timeout = settings.timeout if settings.timeout > 0 else 0.0
        self._valve_frames: dict[tuple[int, int], bytes] = {}
        for u, raw in link.values.items():
            for ctr in range(16):
                self._valve_frames[(u, ctr)] = bytes(encoder.encode_pdu(link.command, {link.signal: raw},
                                                                        counter=ctr))
        msg = encoder.db.get_message_by_name(link.command)
        self._valve_id, self._valve_dlc = msg.frame_id, msg.length
        self._valve_ctr = 0
        self._secured = encoder.secured(link.command)
        self._status_skip = 0
        self._status_backoff = 0
        #: the latest valve command went out at its first attempt
        self.valve_clean = True
        #: fault bits of the status frames skipped or failed since the last one sent
        self.pending_faults = 0

    def take_failure(self) -> bool:
        """Whether a send failed since the last call (and clear the flag)."""
        failed, self.failed = self.failed, False
        return failed

    def send(self, msg: can.Message, critical: bool) -> Optional[float]:
        """Send with retries (critical) or once; returns the wall time sent, None if it failed."""
        attempts = 1 + (self.settings.retries if critical else 0)
        delay = self.settings.backoff
        c = self.counters
        for i in range(attempts):
            try:
                self.bus.send(msg, timeout=self._timeout)
                return time.time()
            except (can.CanError, OSError, ValueError) as exc:   # ValueError: python-can's own
                c.send_errors += 1                                 # checks, some interfaces' bad state
                self.failed = True
                if c.send_errors == 1 or c.send_errors % 1000 == 0:
                    log.warning("send error (%d so far): %s", c.send_errors, exc)
                if i + 1 < attempts:
                    c.send_retries += 1
                    if delay > 0:
                        time.sleep(delay)
                    delay *= 2.0
        c.send_failures += 1
        return None

    def command_message(self, u: int) -> can.Message:
        """The next command frame (pre-encoded by the codec, AliveCounter advanced)."""
        data = self._valve_frames.get((u, self._valve_ctr))
        if data is None:  # pragma: no cover - u comes from the levels / configured actions
            log.error("%s %r is not a level; sending the failsafe level", self.link.command, u)
            data = self._valve_frames[(self.failsafe_valve, self._valve_ctr)]
        self._valve_ctr = (self._valve_ctr + 1) & 0x0F
        if self._secured:
            return self.encoder.secure(self.link.command, data)
        return can.Message(arbitration_id=self._valve_id, is_extended_id=False, dlc=self._valve_dlc,
                           data=data, check=False)

    def send_command(self, u: int) -> Optional[float]:
        """Send the command of level ``u`` (critical: with retries); the wall time sent or None."""
        msg = self.command_message(int(u))
        errors = self.counters.send_errors
        sent = self.send(msg, critical=True)
        self.valve_clean = sent is not None and self.counters.send_errors == errors
        if sent is not None:
            self._logged(msg, sent)
        return sent

    def send_status(self, mode: int, faults: int, leaf: int, compute: float, final: bool = False) -> None:
        """The status frames (every page; skipped while the command needs retries, unless
        ``final``), with the fault bits of the statuses skipped or failed before."""
        if not self.status_enabled:
            return
        faults = (int(faults) | self.pending_faults) & 0xFFFF
        if self.valve_clean or final:
            self._status_skip = 0
        elif self._status_skip > 0:
            self._status_skip -= 1
            self.counters.status_skipped += 1
            self.pending_faults = faults | _F_SEND
            return
        try:
            frames = self.encoder.encode_pages(self.link.status, self.link.status_signals(
                mode, faults, leaf, compute, self.counters.deadline_misses))
        except Exception as exc:  # pragma: no cover - values are clamped to the DBC ranges
            log.error("%s not encoded: %s", self.link.status, exc)
            return
        for frame in frames:
            sent = self.send(frame, critical=final)
            if sent is None:
                self._status_backoff = min(max(1, 2 * self._status_backoff), self.settings.max_skip_cycles)
                self._status_skip = self._status_backoff
                self.pending_faults = faults | _F_SEND
                return
            self._logged(frame, sent)
        self._status_backoff = 0
        self.pending_faults = 0

    def _logged(self, msg: can.Message, sent: float) -> None:
        if self.log_tx is not None:
            msg.timestamp = sent
            self.log_tx(msg)
