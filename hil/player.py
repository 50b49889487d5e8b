"""The TCU reference player: ``ClutchReference`` = r(t) of a profile on its own bus, then
``ClutchPreview`` = r(t + H) (H: the preview horizon, ``PreviewHorizon``)."""
from __future__ import annotations

import logging
import threading
from collections.abc import Iterable
from typing import Optional

import can

import dbc
from dbc.codec import FrameEncoder
from dbc.secoc import KeyRing
from plant_emulator.clock import PeriodicTimer
from plant_emulator.faults import FaultInjector, InjectedFault
from runtime.contract import PREVIEW, REFERENCE

from .errors import HilConfigError
from .profiles import ReferenceProfile

__all__ = ["ReferencePlayer", "DEFAULT_PREVIEW_HORIZON", "preview_horizon_fits"]

log = logging.getLogger(__name__)

#: Preview horizon of a player not told the problem's [s]: N x Ts of the clutch (10 x 10 ms).
DEFAULT_PREVIEW_HORIZON = 0.1


def preview_horizon_fits(horizon: float) -> bool:
    """True when ``ClutchPreview.PreviewHorizon`` can carry ``horizon`` [s] (DBC range, > 0)."""
    sig = dbc.message(PREVIEW).get_signal_by_name("PreviewHorizon")
    return 0.0 < horizon <= sig.maximum + 0.5 * sig.scale


class ReferencePlayer:
    """The TCU: sends ``ClutchReference`` = r(t) of a profile on its own bus, and right after it
    ``ClutchPreview`` with ``ReferenceAhead`` = r(t + ``preview_horizon``) (beyond the profile's
    end its last value) and ``PreviewHorizon`` = ``preview_horizon``.

    :param preview_horizon: how far ahead the preview looks [s] (the problem's N x Ts; None:
        no ``ClutchPreview`` frames).
    :param keys: SecOC keys of the session (None: classical frames); with keys the default
        encoder signs ``ClutchReference`` and ``ClutchPreview`` (CAN FD, freshness value, MAC).
    :param faults: faults on the player's own frames (:class:`plant_emulator.faults.InjectedFault`,
        e.g. ``drop`` of ``ClutchPreview`` from 1.0 to 1.5 s of profile time), counted in
        ``faults.applied``.
    :raises hil.errors.HilConfigError: a preview horizon ``PreviewHorizon`` cannot carry.

    :meth:`publish` sends the values for time t (lockstep); :meth:`start` sends
    every cycle time (DBC) on absolute deadlines of ``time.monotonic``
    (``plant_emulator.clock.PeriodicTimer``) in a daemon thread until
    ``duration`` or :meth:`stop`. Received frames are
    discarded. Send errors are counted, never raised.
    """

    def __init__(self, bus: can.BusABC, profile: ReferenceProfile,
                 encoder: Optional[FrameEncoder] = None, *,
                 preview_horizon: Optional[float] = DEFAULT_PREVIEW_HORIZON,
                 faults: Iterable[InjectedFault] = (), keys: Optional[KeyRing] = None) -> None:
        if preview_horizon is not None and not preview_horizon_fits(preview_horizon):
            raise HilConfigError(f"reference player: preview horizon {preview_horizon} s does not fit "
                                 f"{PREVIEW}.PreviewHorizon")
        self.bus = bus
        self.profile = profile
        self.preview_horizon = preview_horizon
        self.encoder = encoder if encoder is not None else FrameEncoder(keys=keys)
        self.faults = FaultInjector(faults, saturate=True)   # a biased reference saturates at the DBC range
        self.period = dbc.cycle_time(REFERENCE)
        #: ClutchReference / ClutchPreview frames sent
        self.sent = 0
        self.preview_sent = 0
        self.send_errors = 0
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None

    def publish(self, t: float) -> Optional[can.Message]:
        """Send r(t) now, then the preview r(t + H), each with the faults active at t; the
        reference frame sent, or None when it was dropped or its send failed."""
        while True:  # discard what others sent (open loop)
            try:
                if self.bus.recv(timeout=0.0) is None:
                    break
            except can.CanError:
                break
        msg = self.faults.encode(self.encoder, REFERENCE, {"Reference": self.profile.value(t)}, t)
        sent = msg is not None and self._send(msg)
        self.sent += sent
        h = self.preview_horizon
        if h is not None:
            ahead = self.faults.encode(self.encoder, PREVIEW,
                                       {"ReferenceAhead": self.profile.ahead(t, h), "PreviewHorizon": h}, t)
            self.preview_sent += ahead is not None and self._send(ahead)
        return msg if sent else None

    def _send(self, msg: can.Message) -> bool:
        """One frame to the bus; False (counted in ``send_errors``) when the send failed."""
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:
            self.send_errors += 1
            if self.send_errors == 1:
                log.warning("reference player: send failed: %s", exc)
            return False
        return True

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
