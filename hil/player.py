"""The TCU reference player: ``ClutchReference`` = r(t) of a profile on its own bus."""
from __future__ import annotations

import logging
import threading
from typing import Optional

import can

import dbc
from dbc.codec import FrameEncoder
from plant_emulator.clock import PeriodicTimer
from runtime.contract import REFERENCE

from .profiles import ReferenceProfile

__all__ = ["ReferencePlayer"]

log = logging.getLogger(__name__)


class ReferencePlayer:
    """The TCU: sends ``ClutchReference`` = r(t) of a profile on its own bus.

    :meth:`publish` sends the value for time t (lockstep); :meth:`start` sends
    every cycle time (DBC) on absolute deadlines of ``time.monotonic``
    (``plant_emulator.clock.PeriodicTimer``) in a daemon thread until
    ``duration`` or :meth:`stop`. Received frames are
    discarded. Send errors are counted, never raised.
    """

    def __init__(self, bus: can.BusABC, profile: ReferenceProfile,
                 encoder: Optional[FrameEncoder] = None) -> None:
        self.bus = bus
        self.profile = profile
        self.encoder = encoder if encoder is not None else FrameEncoder()
        self.period = dbc.cycle_time(REFERENCE)
        self.sent = 0
        self.send_errors = 0
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None

    def publish(self, t: float) -> Optional[can.Message]:
        """Send r(t) now; the frame sent, or None when the send failed."""
        while True:  # discard what others sent (open loop)
            try:
                if self.bus.recv(timeout=0.0) is None:
                    break
            except can.CanError:
                break
        msg = self.encoder.encode(REFERENCE, {"Reference": self.profile.value(t)})
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:
            self.send_errors += 1
            if self.send_errors == 1:
                log.warning("reference player: send failed: %s", exc)
            return None
        self.sent += 1
        return msg

    def start(self, duration: Optional[float] = None) -> threading.Thread:
        """Send r(k * period) at t0 + k * period (absolute deadlines) in a thread."""
        def loop() -> None:
            timer = PeriodicTimer(self.period)
            k = 0
            while not self._stop.is_set():
                t = k * self.period
                if duration is not None and t > duration + 1e-9:
                    break
                self.publish(t)
                k = timer.wait(self._stop)

        self._thread = threading.Thread(target=loop, name="qempc-tcu", daemon=True)
        self._thread.start()
        return self._thread

    def request_stop(self) -> None:
        """Ask the thread of :meth:`start` to end after its current frame (signal safe: no wait)."""
        self._stop.set()

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the thread of :meth:`start` (waits up to ``timeout`` s)."""
        self.request_stop()
        if self._thread is not None:
            self._thread.join(timeout)
