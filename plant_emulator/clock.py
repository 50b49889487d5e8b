"""Clocks that drive a plant node (:class:`plant_emulator.node.PlantNode`, or anything
with the :class:`ClockedNode` methods).

Two ways to let simulated time pass:

- :class:`LockstepClock`: simulated time advances one sample per controller
  answer. After the node has published the sensor frames of sample k it waits
  (up to ``answer_timeout`` s of wall time) for the ``ValveCommand`` answering
  them, applies it, then simulates the next sample. Deterministic and as fast
  as the controller answers; for tests and CI. With ``answer_timeout=None`` it
  does not wait at all: one sample per scheduled step, commands that happen to
  be on the bus are applied between steps. With ``wait_for`` (a message name,
  e.g. ``ClutchReference``) it also waits, before it publishes each sample
  (sample 0 included), for a frame of that message received since the previous
  publication: the reference of the sample from a TCU in another process
  (``qempc-hil play --follow``), so that the controller's cycle k sees r(t_k) as
  in the in-process lockstep bench, whatever the speed of each process.
- :class:`RealtimeClock`: sample k is simulated and published at the absolute
  deadline ``t0 + k * Ts`` on :func:`time.monotonic` (never a sum of relative
  sleeps, so there is no drift). Between deadlines the node blocks on the bus
  and applies each command at its arrival time. Late samples (overruns) are
  counted and caught up, never skipped; while behind schedule the frames
  already waiting are still handled before every sample (at the latest at the
  sample's deadline), so a late plant keeps following its controller. For
  hardware-in-the-loop runs with a separate controller process.

Both run the same node API (``start``, ``step_sample``, ``poll_commands``,
``receive``, ``handle_message``); a harness that wants its own loop (e.g. an
in-process lockstep HIL) can call those directly instead of using a clock.
:class:`PeriodicTimer` gives the same absolute-deadline schedule to other
periodic senders (the scripted commander of the open-loop scenario).
"""
from __future__ import annotations

import abc
import logging
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Optional, Protocol

from .errors import PlantConfigError

if TYPE_CHECKING:
    import can

log = logging.getLogger(__name__)

#: Callback after each publication: ``on_sample(t)`` with the node's simulated time [s].
SampleCallback = Callable[[float], None]
#: Frames the realtime clock handles at most per late sample (a flooded bus cannot stall the plant).
MAX_LATE_FRAMES = 1000


class ClockedNode(Protocol):
    """What a clock drives: the node API of :class:`plant_emulator.node.PlantNode`."""

    t: float
    sample_time: float

    def start(self) -> object:
        """Publish sample 0."""

    def step_sample(self) -> object:
        """Simulate one sample and publish the next."""

    def poll_commands(self, timeout: float = 0.0) -> int:
        """Handle the waiting frames (waiting up to ``timeout`` s for a command); number of commands."""

    def receive(self, timeout: float = 0.0) -> Optional["can.Message"]:
        """One frame from the bus or None."""

    def handle_message(self, msg: "can.Message", arrival_time: Optional[float] = None) -> object:
        """Apply one received frame at ``arrival_time`` (simulated s)."""


@dataclass
class ClockStats:
    """What a clock run did.

    ``samples``: samples simulated (``step_sample`` calls); ``sim_time``: simulated
    time at the end [s]; ``wall_time``: wall time of the run [s]; ``overruns``
    (realtime): samples started more than ``late_tolerance`` after their
    deadline, ``max_lateness`` the worst [s]; ``answer_timeouts`` (lockstep):
    samples for which no ValveCommand arrived within ``answer_timeout``;
    ``stopped``: ended early by :meth:`Clock.stop` (e.g. Ctrl-C / SIGTERM).
    """

    clock: str
    samples: int = 0
    sim_time: float = 0.0
    wall_time: float = 0.0
    overruns: int = 0
    max_lateness: float = 0.0
    answer_timeouts: int = 0
    stopped: bool = False
    #: lockstep with ``wait_for``: samples published without the awaited frame (None: not waiting)
    wait_timeouts: Optional[int] = None

    def as_dict(self) -> dict:
        out = dict(self.__dict__)
        if out["wait_timeouts"] is None:    # a clock that waits for no frame: the keys as before
            del out["wait_timeouts"]
        return out


class Clock(abc.ABC):
    """Base class: runs a node for a duration (or until :meth:`stop`)."""

    name = "clock"

    def __init__(self) -> None:
        self._stop = threading.Event()

    def stop(self) -> None:
        """Ask a running :meth:`run` to return after the current sample (thread and signal safe)."""
        self._stop.set()

    @property
    def stop_requested(self) -> bool:
        return self._stop.is_set()

    @staticmethod
    def _step(node: ClockedNode, stats: "ClockStats", on_sample: Optional[SampleCallback]) -> None:
        """Advance the plant one sample, count it and call the per-sample callback."""
        node.step_sample()
        stats.samples += 1
        if on_sample is not None:
            on_sample(node.t)

    def _finish(self, node: ClockedNode, stats: "ClockStats", wall0: float) -> None:
        """Close the statistics of a run started at perf_counter() == wall0."""
        stats.sim_time = node.t
        stats.wall_time = time.perf_counter() - wall0
        stats.stopped = self.stop_requested

    @staticmethod
    def _n_samples(node: ClockedNode, duration: Optional[float]) -> Optional[int]:
        if duration is None:
            return None
        if not duration >= 0.0:
            raise PlantConfigError(f"duration: must be >= 0 s, got {duration!r}")
        return int(round(duration / node.sample_time))

    @abc.abstractmethod
    def run(self, node: ClockedNode, duration: Optional[float] = None,
            on_sample: Optional[SampleCallback] = None) -> ClockStats:
        """Start ``node`` (publishes sample 0) and simulate ``round(duration / Ts)`` samples.

        ``duration=None`` runs until :meth:`stop`. ``on_sample(t)`` is called after
        every publication, including the one at t = 0.

        :raises PlantConfigError: for a negative ``duration``.
        """


class LockstepClock(Clock):
    """Simulated time advances one sample per controller answer (deterministic).

    :param answer_timeout: wall time [s] to wait, after publishing a sample, for
        a ValveCommand frame (valid or not); on timeout the sample is simulated
        anyway with the command logic of the node (hold, then close) and counted
        in ``ClockStats.answer_timeouts``. ``None`` or 0: never wait.
    :param wait_for: a message name (None: none): before publishing a sample, also wait
        for a frame of it (valid or not) received since the previous publication, as
        counted by the node (``node.stats.received``); the frames stamped before the run (queued
        while the node was set up) are discarded unhandled, but for that message; before sample 0
        without a limit
        (until the frame or :meth:`stop`), then up to ``wait_timeout`` wall seconds
        after the answer (or its timeout); a sample published without it counts in
        ``ClockStats.wait_timeouts``.
    :param wait_timeout: see ``wait_for`` (None: ``answer_timeout``, at least 1 s when that is 0).
    :raises PlantConfigError: for a negative ``answer_timeout`` or a ``wait_timeout`` not > 0.
    """

    name = "lockstep"

    def __init__(self, answer_timeout: Optional[float] = 1.0, wait_for: Optional[str] = None,
                 wait_timeout: Optional[float] = None) -> None:
        super().__init__()
        if answer_timeout is not None and not answer_timeout >= 0.0:
            raise PlantConfigError(f"answer_timeout: must be >= 0 s or None, got {answer_timeout!r}")
        if wait_timeout is not None and not wait_timeout > 0.0:
            raise PlantConfigError(f"wait_timeout: must be > 0 s, got {wait_timeout!r}")
        self.answer_timeout = answer_timeout or 0.0
        self.wait_for = wait_for
        self._wait_id: Optional[int] = None
        if wait_for is not None:
            import dbc      # plant_emulator may import dbc; only a waiting clock needs it
            from dbc.errors import ContractError

            try:
                self._wait_id = dbc.message(wait_for).frame_id
            except ContractError as exc:
                raise PlantConfigError(f"wait_for: no message {wait_for!r} in the DBC") from exc
        self.wait_timeout = wait_timeout if wait_timeout is not None else (self.answer_timeout or 1.0)

    def _frames_seen(self, node: ClockedNode) -> int:
        """Frames of ``wait_for`` the node has received so far."""
        try:
            return int(node.stats.received.get(self.wait_for, 0))   # type: ignore[attr-defined]
        except AttributeError:
            raise PlantConfigError(f"wait_for {self.wait_for!r}: the node does not count received "
                                   "frames by message (stats.received)") from None

    def _wait_frame(self, node: ClockedNode, seen: int, timeout: Optional[float]) -> bool:
        """Handle frames until one more of ``wait_for`` than ``seen`` was received (True), up to
        ``timeout`` wall seconds (None: until :meth:`stop`)."""
        end = None if timeout is None else time.perf_counter() + timeout
        while self._frames_seen(node) <= seen:
            if self.stop_requested:
                return False
            wait = 0.1 if end is None else min(0.1, end - time.perf_counter())
            if wait <= 0.0:
                return False
            msg = node.receive(timeout=wait)
            if msg is not None:
                node.handle_message(msg)
        return True

    def run(self, node: ClockedNode, duration: Optional[float] = None,
            on_sample: Optional[SampleCallback] = None) -> ClockStats:
        stats = ClockStats(clock=self.name)
        n = self._n_samples(node, duration)
        wall0 = time.perf_counter()
        waiting = self.wait_for is not None
        if waiting:
            stats.wait_timeouts = 0
            # what queued while the node was set up (a controller's watchdog cycles, possibly
            # already cut by a full socket buffer) is no part of the run: frames stamped before
            # now are dropped unhandled, but for the awaited message
            t_run = time.time()
            while True:
                msg = node.receive(timeout=0.0)
                if msg is None:
                    break
                if msg.timestamp >= t_run or msg.arbitration_id == self._wait_id:
                    node.handle_message(msg)
                    if msg.timestamp >= t_run:
                        break
            log.info("lockstep: waiting for the first %s frame before sample 0", self.wait_for)
            if not self._wait_frame(node, 0, None):
                self._finish(node, stats, wall0)     # stopped before sample 0
                return stats
        node.start()
        seen = self._frames_seen(node) if waiting else 0
        if on_sample is not None:
            on_sample(node.t)
        while (n is None or stats.samples < n) and not self.stop_requested:
            if node.poll_commands(timeout=self.answer_timeout) == 0 and self.answer_timeout > 0.0:
                stats.answer_timeouts += 1
                log.warning("lockstep: no ValveCommand within %.3f s after the sample at t = %.3f s",
                            self.answer_timeout, node.t)
            if waiting and not self._wait_frame(node, seen, self.wait_timeout):
                if self.stop_requested:
                    break
                stats.wait_timeouts += 1
                log.warning("lockstep: no %s frame within %.3f s after the sample at t = %.3f s",
                            self.wait_for, self.wait_timeout, node.t)
            self._step(node, stats, on_sample)
            if waiting:
                seen = self._frames_seen(node)
        self._finish(node, stats, wall0)
        return stats


class RealtimeClock(Clock):
    """Sample k at the absolute deadline ``t0 + k * Ts`` of :func:`time.monotonic`.

    :param late_tolerance: lateness [s] above which a sample counts as an
        overrun (default: a tenth of the sample time).
    :param time_source: monotonic time function (tests may inject one).
    :raises PlantConfigError: for a negative ``late_tolerance``.
    """

    name = "realtime"

    def __init__(self, late_tolerance: Optional[float] = None,
                 time_source: Callable[[], float] = time.monotonic) -> None:
        super().__init__()
        if late_tolerance is not None and not late_tolerance >= 0.0:
            raise PlantConfigError(f"late_tolerance: must be >= 0 s, got {late_tolerance!r}")
        self.late_tolerance = late_tolerance
        self.time_source = time_source

    def run(self, node: ClockedNode, duration: Optional[float] = None,
            on_sample: Optional[SampleCallback] = None) -> ClockStats:
        stats = ClockStats(clock=self.name)
        n = self._n_samples(node, duration)
        ts = node.sample_time
        tol = 0.1 * ts if self.late_tolerance is None else self.late_tolerance
        now = self.time_source
        t0 = now()
        wall0 = time.perf_counter()
        node.start()
        if on_sample is not None:
            on_sample(node.t)
        k = 0
        while (n is None or k < n) and not self.stop_requested:
            k += 1
            deadline = t0 + k * ts
            self._serve_until(node, deadline, t0)
            if self.stop_requested:
                break
            lateness = now() - deadline
            if lateness > tol:
                stats.overruns += 1
                log.debug("realtime: sample %d started %.3f ms late", k, 1e3 * lateness)
            stats.max_lateness = max(stats.max_lateness, lateness)
            self._step(node, stats, on_sample)
        self._finish(node, stats, wall0)
        if stats.overruns:
            log.warning("realtime: %d of %d samples overran (worst %.3f ms late)",
                        stats.overruns, stats.samples, 1e3 * stats.max_lateness)
        return stats

    def _serve_until(self, node: ClockedNode, deadline: float, t0: float) -> None:
        """Handle frames as they arrive until ``deadline``, then the ones already waiting.

        Commands take effect at their arrival time (``now - t0``), at the latest
        at the deadline: when the clock is behind schedule the waiting frames are
        still read (up to :data:`MAX_LATE_FRAMES`), as arriving at the deadline.
        """
        now = self.time_source
        late_frames = 0
        while not self.stop_requested and late_frames < MAX_LATE_FRAMES:
            remaining = deadline - now()
            msg = node.receive(timeout=min(remaining, 0.1) if remaining > 0.0 else 0.0)
            if msg is None:
                if remaining <= 0.0:
                    return
                continue
            if remaining <= 0.0:
                late_frames += 1
            node.handle_message(msg, arrival_time=min(now(), deadline) - t0)


class PeriodicTimer:
    """Absolute-deadline periodic wake-ups: the k-th :meth:`wait` returns at ``t0 + k * period``.

    ``t0`` is the time of construction (or ``start``). A wake-up already past
    returns at once and counts in ``overruns``; deadlines never drift.

    :raises PlantConfigError: for a ``period`` that is not > 0.

    >>> now = [0.0]  # a simulated clock: sleeping advances it
    >>> timer = PeriodicTimer(0.01, time_source=lambda: now[0],
    ...                       sleep=lambda s: now.__setitem__(0, now[0] + s))
    >>> timer.wait(), timer.wait(), round(timer.elapsed(), 9)
    (1, 2, 0.02)
    >>> now[0] += 0.05  # 50 ms late: the next wake-up returns at once
    >>> timer.wait(), timer.overruns
    (3, 1)
    """

    def __init__(self, period: float, start: Optional[float] = None,
                 time_source: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        if not period > 0.0:
            raise PlantConfigError(f"period: must be > 0 s, got {period!r}")
        self.period = period
        self.time_source = time_source
        self._sleep = sleep
        self.t0 = time_source() if start is None else start
        self.k = 0
        self.overruns = 0

    def elapsed(self) -> float:
        """Seconds since ``t0``."""
        return self.time_source() - self.t0

    def wait(self, stop: Optional[threading.Event] = None) -> int:
        """Sleep until the next deadline; return its index k (1, 2, ...)."""
        self.k += 1
        deadline = self.t0 + self.k * self.period
        remaining = deadline - self.time_source()
        if remaining < 0.0:
            self.overruns += 1
        elif stop is not None:
            stop.wait(remaining)
        else:
            self._sleep(remaining)
        return self.k
