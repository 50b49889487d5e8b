"""The TCU reference player: ``ClutchReference`` = r(t) of a profile on its own bus, then
``ClutchPreview`` = r(t + H) (H: the preview horizon, ``PreviewHorizon``)."""
from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterable
from typing import Optional

import can

import dbc
from dbc.codec import FrameEncoder
from dbc.secoc import KeyRing
from plant_emulator.clock import PeriodicTimer
from plant_emulator.faults import FaultInjector, InjectedFault
from runtime.contract import PREVIEW, REFERENCE, TRAJECTORY_MESSAGE, VALVE

from .errors import HilConfigError
from .profiles import ReferenceProfile

__all__ = ["ReferencePlayer", "DEFAULT_PREVIEW_HORIZON", "DEFAULT_FOLLOW_TIMEOUT", "FOLLOW_MESSAGE",
           "preview_horizon_fits"]

log = logging.getLogger(__name__)

#: Preview horizon of a player not told the problem's [s]: N x Ts of the clutch (10 x 10 ms).
DEFAULT_PREVIEW_HORIZON = 0.1
#: The plant's frame a following player counts samples by (the last one the clutch plant sends
#: per sample by default; no injected fault of the comparisons touches it).
FOLLOW_MESSAGE = "PlantTruth"
#: Wall seconds a following player waits for the controller's answer to a plant sample.
DEFAULT_FOLLOW_TIMEOUT = 1.0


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
    :param trajectory_step: with a trajectory preview, the problem's Ts: after ``ClutchPreview``
        a ``ClutchTrajectory`` frame (CAN FD) with ``Reference1..10`` = r(t + k step) (None: none).
    :param keys: SecOC keys of the session (None: classical frames); with keys the default
        encoder signs ``ClutchReference`` and ``ClutchPreview`` (CAN FD, freshness value, MAC).
    :param faults: faults on the player's own frames (:class:`plant_emulator.faults.InjectedFault`,
        e.g. ``drop`` of ``ClutchPreview`` from 1.0 to 1.5 s of profile time), counted in
        ``faults.applied``.
    :param message, signal: the reference's message and signal (another contract's: give its
        ``encoder``, whose DBC has them; the cycle time is that DBC's).
    :raises hil.errors.HilConfigError: a preview horizon ``PreviewHorizon`` cannot carry.

    :meth:`publish` sends the values for time t (lockstep); :meth:`start` sends
    every cycle time (DBC) on absolute deadlines of ``time.monotonic``
    (``plant_emulator.clock.PeriodicTimer``) in a daemon thread until
    ``duration`` or :meth:`stop`. Received frames are
    discarded. Send errors are counted, never raised.

    :meth:`follow` (:meth:`start_following` in a thread) plays on the plant's time instead of
    the wall clock, for a lockstep plant in another process (``qempc-plant serve --clock lockstep
    --wait-for ClutchReference``): r(0) at once, then for every plant sample k, counted by the
    plant's :data:`FOLLOW_MESSAGE` frames (the first is sample 0; a jump of its AliveCounter
    counts the samples whose frame was lost), r(t_k+1) = r((k + 1) x cycle time) as soon as the
    controller answered sample k (a ``ValveCommand`` since the previous reference) or
    ``answer_timeout`` wall seconds after the plant's frame (an answer counts from the sample's
    first plant frame on: the ValveCommands before it answered earlier samples or none; the bus
    then receives only the plant's frames and ValveCommand). The plant publishes sample k + 1 only
    after that reference, so the controller's cycle k + 1 sees r(t_k+1) as in the in-process
    lockstep bench (:class:`hil.drivers.BenchNode`: reference first, then the plant's frames), and
    never a reference of a later sample. The fault windows are in plant time.
    """

    def __init__(self, bus: can.BusABC, profile: ReferenceProfile,
                 encoder: Optional[FrameEncoder] = None, *,
                 preview_horizon: Optional[float] = DEFAULT_PREVIEW_HORIZON,
                 faults: Iterable[InjectedFault] = (), keys: Optional[KeyRing] = None,
                 message: str = REFERENCE, signal: str = "Reference",
                 trajectory_step: Optional[float] = None) -> None:
        if preview_horizon is not None and not preview_horizon_fits(preview_horizon):
            raise HilConfigError(f"reference player: preview horizon {preview_horizon} s does not fit "
                                 f"{PREVIEW}.PreviewHorizon")
        self.bus = bus
        self.profile = profile
        self.preview_horizon = preview_horizon
        #: the step of the ClutchTrajectory frames (None: none sent)
        self.trajectory_step = trajectory_step
        self._trajectory = tuple(sorted((s.name for s in dbc.message(TRAJECTORY_MESSAGE).signals
                                         if s.name.startswith("Reference")), key=lambda n: int(n[9:])))
        self.encoder = encoder if encoder is not None else FrameEncoder(keys=keys)
        self.message, self.signal = message, signal
        db = None if message == REFERENCE else self.encoder.db
        # a biased reference saturates at the DBC range
        self.faults = FaultInjector(faults, saturate=True, db=db)
        self.period = dbc.cycle_time(message, db)
        #: ClutchReference / ClutchPreview frames sent
        self.sent = 0
        self.preview_sent = 0
        self.trajectory_sent = 0
        self.send_errors = 0
        #: following: the last plant sample seen (-1: none yet), samples whose plant frame was lost,
        #: samples the controller did not answer within the follow timeout, receive errors
        self.plant_sample = -1
        self.plant_frames_lost = 0
        self.unanswered = 0
        self.rx_errors = 0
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
        return self._send_values(t)

    def _send_values(self, t: float) -> Optional[can.Message]:
        """r(t), then the preview r(t + H), each with the faults active at t (see :meth:`publish`)."""
        msg = self.faults.encode(self.encoder, self.message, {self.signal: self.profile.value(t)}, t)
        sent = msg is not None and self._send(msg)
        self.sent += sent
        h = self.preview_horizon
        if h is not None:
            ahead = self.faults.encode(self.encoder, PREVIEW,
                                       {"ReferenceAhead": self.profile.ahead(t, h), "PreviewHorizon": h}, t)
            self.preview_sent += ahead is not None and self._send(ahead)
        step = self.trajectory_step
        if step is not None:
            path = {n: self.profile.ahead(t, k * step) for k, n in enumerate(self._trajectory, 1)}
            frame = self.faults.encode(self.encoder, TRAJECTORY_MESSAGE, {"TrajectoryStep": step, **path}, t)
            self.trajectory_sent += frame is not None and self._send(frame)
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

    def follow(self, duration: Optional[float] = None, answer_timeout: float = DEFAULT_FOLLOW_TIMEOUT) -> None:
        """Play on the plant's time (see the class): r(0), then r(t_k+1) for every plant sample k,
        until :meth:`stop` or, with ``duration``, until r(t) with t > ``duration`` would be next."""
        truth_id = dbc.message(FOLLOW_MESSAGE).frame_id
        answer_id = dbc.message(VALVE).frame_id
        plant_ids = {m.frame_id for m in dbc.load_database().messages if "PLANT" in m.senders}
        try:   # only what it follows: a slow player must not fall behind on the status pages
            self.bus.set_filters([{"can_id": i, "can_mask": 0x7FF, "extended": False}
                                  for i in sorted(plant_ids | {answer_id})])
        except (can.CanError, NotImplementedError, OSError) as exc:
            log.debug("reference player: no receive filter: %s", exc)
        self._send_values(0.0)
        seen_at: Optional[float] = None      # wall time of the plant's frame of the sample to answer
        counter: Optional[int] = None
        in_sample = False                     # a plant frame since the last reference: the sample is out
        answered = False                      # a ValveCommand since the sample's first plant frame
        while not self._stop.is_set():
            if seen_at is not None:
                left = seen_at + answer_timeout - time.monotonic()
                if answered or left <= 0.0:
                    if not answered:
                        self.unanswered += 1
                    t = (self.plant_sample + 1) * self.period
                    if duration is not None and t > duration + 1e-9:
                        return
                    self._send_values(t)
                    seen_at, answered, in_sample = None, False, False
                    continue
                wait = min(left, 0.1)
            else:
                wait = 0.1
            try:
                msg = self.bus.recv(timeout=wait)
            except (can.CanError, OSError) as exc:
                self.rx_errors += 1
                if self.rx_errors == 1:
                    log.warning("reference player: receive failed: %s", exc)
                continue
            if msg is None or msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
                continue
            if msg.arbitration_id == answer_id:
                answered = answered or in_sample     # earlier ones answered an earlier sample
                continue
            if msg.arbitration_id in plant_ids and not in_sample:
                in_sample, answered = True, False
            if msg.arbitration_id == truth_id and len(msg.data) >= 2:
                alive = msg.data[1] & 0x0F
                step = 1 if counter is None else ((alive - counter) % 16 or 1)
                self.plant_frames_lost += step - 1
                self.plant_sample += step
                counter, seen_at = alive, time.monotonic()

    def start_following(self, duration: Optional[float] = None,
                        answer_timeout: float = DEFAULT_FOLLOW_TIMEOUT) -> threading.Thread:
        """:meth:`follow` in a daemon thread (ended by :meth:`stop`)."""
        self._thread = threading.Thread(target=self.follow, args=(duration, answer_timeout),
                                        name="qempc-tcu-follow", daemon=True)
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
