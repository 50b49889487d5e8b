"""Drivers: how time passes on the rig, one per clock.

``lockstep`` (:class:`LockstepDriver`; deterministic, faster than real time,
one thread): the plant's ``plant_emulator.clock.LockstepClock`` runs
:class:`BenchNode` (the plant with the TCU: the reference of each sample is
published with it). The closed loop, per sample t_k::

    TCU publishes r(t_k); plant publishes sample k      (BenchNode.start / step_sample)
    controller cycle at t_k, or at its watchdog
      deadline t_k + grace x Ts when no trigger came    (on_sample: Rig.controller_turn)
    plant handles the answers at that cycle's time      (BenchNode.poll_commands)
    plant simulates [t_k, t_k+1]                        (BenchNode.step_sample)

Loop time is simulated time.

``realtime`` (:class:`RealtimeDriver`): the plant runs on
``plant_emulator.clock.RealtimeClock`` and the player on absolute deadlines,
each in a thread with its own bus; the loop runs in the calling thread on
``time.monotonic`` exactly as ``qempc-runtime run`` does. Timing numbers are real.

Each driver returns the clock's statistics (``ClockStats.as_dict()``).
"""
from __future__ import annotations

import logging
import sys
import threading
from typing import Any, Optional

from plant_emulator.clock import ClockStats, LockstepClock, RealtimeClock
from runtime.rt import apply_rt

from .errors import HilError
from .rig import Rig

__all__ = ["LockstepDriver", "RealtimeDriver", "BenchNode", "driver", "SWITCH_INTERVAL"]

log = logging.getLogger(__name__)

#: GIL switch interval during realtime runs [s] (default 5 ms): the plant and player
#: threads share the interpreter with the loop; a short interval bounds how long a
#: woken loop waits for a thread that does not block.
SWITCH_INTERVAL = 0.0005


class BenchNode:
    """The plant and the TCU as the one node a plant clock drives.

    ``start`` / ``step_sample`` publish the reference r(t) of the new sample
    just before the plant's frames; ``poll_commands`` hands the controller's
    answers to the plant as arrived at the time of the cycle that sent them
    (:attr:`answer_time`, set by the driver after the controller's turn).
    """

    def __init__(self, rig: Rig) -> None:
        self.rig = rig
        self.node = rig.node
        self.sample_time = rig.node.sample_time
        #: simulated time of the controller cycle whose answers are waiting
        self.answer_time = 0.0

    @property
    def t(self) -> float:
        """The plant's simulated time [s]."""
        return self.node.t

    def start(self) -> None:
        """r(0), then the plant's sample 0."""
        self.rig.player.publish(0.0)
        self.node.start()

    def step_sample(self) -> None:
        """r(t + Ts), then the plant simulates [t, t + Ts] and publishes the new sample."""
        self.rig.player.publish(self.node.t + self.sample_time)
        self.node.step_sample()

    def poll_commands(self, timeout: float = 0.0) -> int:
        """The controller's answers to the plant, arrived at :attr:`answer_time`."""
        return self.rig.deliver_answers(self.answer_time, wait=timeout)

    def receive(self, timeout: float = 0.0) -> Any:
        """One frame of the plant's bus."""
        return self.node.receive(timeout)

    def handle_message(self, msg: Any, arrival_time: Optional[float] = None) -> Any:
        """One frame to the plant."""
        return self.node.handle_message(msg, arrival_time)


class LockstepDriver:
    """Simulated time, one sample per controller answer (``LockstepClock``)."""

    name = "lockstep"

    def run(self, rig: Rig, stop_event: Optional[threading.Event] = None) -> dict[str, Any]:
        """Run the whole profile; returns the clock statistics."""
        clock = LockstepClock(answer_timeout=rig.delivery_wait)
        bench = BenchNode(rig)
        last = rig.setup.samples

        def on_sample(t: float) -> None:   # the controller's turn after each publication
            bench.answer_time = rig.controller_turn(t)
            if stop_event is not None and stop_event.is_set():
                clock.stop()
            if clock.stop_requested or rig.node.k >= last:   # the clock polls no more: deliver now
                rig.deliver_answers(bench.answer_time)
            rig.loop.gc.idle()

        with rig.loop.gc:
            stats = clock.run(bench, rig.setup.duration, on_sample)
        return stats.as_dict()


class RealtimeDriver:
    """Real time: plant and player threads, the loop in the calling thread."""

    name = "realtime"

    def run(self, rig: Rig, stop_event: Optional[threading.Event] = None) -> dict[str, Any]:
        """Run the whole profile in real time; returns the clock statistics.

        :raises HilError: if the plant emulator thread failed.
        """
        setup = rig.setup
        clock = RealtimeClock()
        if setup.runtime.rt.enabled:  # before the threads start, so they inherit the policy
            apply_rt(setup.runtime.rt)
        result: dict[str, Any] = {}

        def plant_main() -> None:
            try:
                result["stats"] = clock.run(rig.node, setup.duration)
            except Exception as exc:  # pragma: no cover - reported below
                result["error"] = exc
            finally:
                rig.loop.stop()

        if stop_event is not None:
            def watch() -> None:
                stop_event.wait()
                rig.loop.stop()
            threading.Thread(target=watch, daemon=True).start()
        previous = sys.getswitchinterval()
        plant = threading.Thread(target=plant_main, name="qempc-plant", daemon=True)
        with rig.loop.gc:  # collect + freeze now, not when the plant already runs
            sys.setswitchinterval(SWITCH_INTERVAL)
            try:
                rig.player.start(setup.duration + 0.5)
                plant.start()
                rig.loop.run(duration=setup.duration + 1.0, handle_signals=stop_event is None)
            finally:
                clock.stop()
                rig.player.stop()
                plant.join(5.0)
                sys.setswitchinterval(previous)
        if "error" in result:
            raise HilError(f"plant emulator failed: {result['error']}")
        stats: Optional[ClockStats] = result.get("stats")
        return stats.as_dict() if stats is not None else {"clock": "realtime", "stopped": True}


_DRIVERS = {"lockstep": LockstepDriver, "realtime": RealtimeDriver}


def driver(clock: str) -> LockstepDriver | RealtimeDriver:
    """The driver of a clock name (``lockstep`` or ``realtime``)."""
    return _DRIVERS[clock]()
