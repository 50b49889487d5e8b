"""What the control loop sends: ``ValveCommand`` first, then both ``ControllerStatus`` pages.

:class:`Sender` holds the ValveCommand frames pre-encoded by the codec for
every valve state and AliveCounter (the latency-critical send needs no
encoding), sends with retries and back-off on ``CanError`` (``[send]``), and
skips status frames for a while (doubling) when sends keep failing so the
valve command keeps priority. Every frame sent goes to the bus log (if any)
through the loop's ``log_tx`` callback. Send errors are counted, never raised.
"""
from __future__ import annotations

import logging
import time
from typing import Callable, Optional

import can

from dbc.codec import FrameEncoder

from .config import SendSettings
from .contract import NO_LEAF_RAW, STATUS, VALVE, valve_levels

__all__ = ["Sender"]

log = logging.getLogger(__name__)


class Sender:
    """Valve command and status frames on ``bus`` (counters in ``counters``, a ``LoopCounters``).

    :param failsafe_valve: sent instead of a value that is not a valve state.
    :param log_tx: called with every frame sent (its timestamp set to the send time).
    """

    def __init__(self, bus: can.BusABC, encoder: FrameEncoder, settings: SendSettings, counters,
                 failsafe_valve: int, status_enabled: bool = True,
                 log_tx: Optional[Callable[[can.Message], None]] = None) -> None:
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
        for u in sorted(set(valve_levels().values())):
            for ctr in range(16):
                m = encoder.encode(VALVE, {"ValveState": u}, counter=ctr)
                self._valve_frames[(u, ctr)] = bytes(m.data)
                self._valve_id, self._valve_dlc = m.arbitration_id, m.dlc
        self._valve_ctr = 0
        self._status_skip = 0
        self._status_backoff = 0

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
            except (can.CanError, OSError) as exc:
                c.send_errors += 1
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

    def valve_message(self, u: int) -> can.Message:
        """The next ValveCommand frame (pre-encoded by the codec, AliveCounter advanced)."""
        data = self._valve_frames.get((u, self._valve_ctr))
        if data is None:  # pragma: no cover - u comes from the levels / configured actions
            log.error("ValveCommand %r is not a valve state; sending the failsafe state", u)
            data = self._valve_frames[(self.failsafe_valve, self._valve_ctr)]
        self._valve_ctr = (self._valve_ctr + 1) & 0x0F
        return can.Message(arbitration_id=self._valve_id, is_extended_id=False, dlc=self._valve_dlc,
                           data=data, check=False)

    def send_valve(self, u: int) -> Optional[float]:
        """Send the valve command ``u`` (critical: with retries); the wall time sent or None."""
        msg = self.valve_message(int(u))
        sent = self.send(msg, critical=True)
        if sent is not None:
            self._logged(msg, sent)
        return sent

    def send_status(self, mode: int, faults: int, leaf: int, compute: float, final: bool = False) -> None:
        """Both ControllerStatus pages (skipped while sends fail, unless ``final``)."""
        if not self.status_enabled:
            return
        if self._status_skip > 0 and not final:
            self._status_skip -= 1
            self.counters.status_skipped += 1
            return
        try:
            frames = self.encoder.encode_pages(STATUS, {
                "Mode": int(mode), "FaultBits": int(faults) & 0xFFFF,
                "LeafIndex": NO_LEAF_RAW if leaf < 0 else min(int(leaf), NO_LEAF_RAW - 1),
                "ComputeTime": min(max(compute, 0.0), 0.065535),
                "DeadlineMisses": min(self.counters.deadline_misses, 65535)})
        except Exception as exc:  # pragma: no cover - values are clamped to the DBC ranges
            log.error("ControllerStatus not encoded: %s", exc)
            return
        for frame in frames:
            sent = self.send(frame, critical=final)
            if sent is None:
                self._status_backoff = min(max(1, 2 * self._status_backoff), self.settings.max_skip_cycles)
                self._status_skip = self._status_backoff
                return
            self._logged(frame, sent)
        self._status_backoff = 0

    def _logged(self, msg: can.Message, sent: float) -> None:
        if self.log_tx is not None:
            msg.timestamp = sent
            self.log_tx(msg)
