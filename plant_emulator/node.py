"""The CAN plant node: the full clutch model behind the CAN contract.

:class:`PlantNode` integrates the full 5th-order model
(:func:`plant_emulator.physics.full_advance`, internal step ``dt``) and talks to
a controller over any python-can bus through the DBC codec
(:mod:`dbc.codec`: AliveCounter, CRC, scaling and quantization):

- receives ``ValveCommand`` frames; a valid command takes effect
  ``valve_delay`` s after it arrived (default ``ClutchParams.valve_delay``);
- publishes ``ClutchPosition``, ``ClutchPressure`` and ``PlantTruth`` at their
  DBC cycle times, with seeded Gaussian sensor noise, clamped to the DBC
  signal ranges (a saturating sensor);
- invalid commands (bad CRC, AliveCounter repeated / out of sequence /
  resynchronising (the codec's E2E profile 1 check, one receive cycle per
  ValveCommand cycle), wrong length, out of range)
  and missing ones (no valid command for ``command_timeout``) are counted per
  reason in :attr:`PlantNode.rejections` and logged rate-limited. Like a real
  actuator it keeps the last valid valve state for ``hold_time`` s after the
  last valid command, then closes both valves (applied valve 0 CLOSED, the
  HOLD flow) until a valid command arrives (and its delay has passed).
  Before the first valid command the valves are closed;
- a ValveCommand stream out of sequence (a REPEATED, WRONG_SEQUENCE or SYNC outcome:
  a second sender, a replay, a reset controller) closes both valves at once, and no
  command of that command cycle is obeyed, not even a valid one (it may be the
  attacker's): an injected command stream beside the controller's keeps the valves
  closed (``stats.sequence_failsafes``, ``stats.commands_distrusted``);
- with SecOC keys (``keys``, :mod:`dbc.secoc`) its sensor frames go out authenticated
  (CAN FD, freshness value, MAC) and a ValveCommand must be authentic: a classical
  frame, a wrong MAC or a stale freshness value is rejected and counted like any
  invalid command (``not_secured``, ``bad_mac``, ``stale_freshness``), i.e. treated as
  no command;
- survives whatever the bus does: a failing ``bus.recv`` (e.g. udp_multicast's
  "could not unpack received message") or ``bus.send`` is counted
  (``stats.rx_errors`` / ``stats.tx_errors``) and logged rate-limited;
- records the ground truth (a :class:`plant_emulator.recorder.Recorder`: ``truth.csv``,
  crash-safe and rotated) and every frame sent or received (a
  :class:`qempc.logfiles.BusLog`, or any ``can.Listener``);
- injects faults on its frames (:mod:`plant_emulator.faults`).

Settings are a :class:`plant_emulator.nodeconfig.NodeConfig`. All of it but the clutch
physics (the protocol, command reception, E2E, timeout, hold time, the sequence failsafe, the
publication schedule and fault injection) is :class:`plant_emulator.can_node.CanPlantNode`'s;
PlantNode adds the 5th-order model, the sensor signals and the truth rows.

Time: ``node.t`` is the simulated time [s]; sample k is at ``k * sample_time``.
Frame timestamps (sent frames and the bus log) are simulated time. The node
never reads a wall clock itself; a clock (:mod:`plant_emulator.clock`) or a
harness drives it. The lockstep harness protocol::

    node = PlantNode(bus, params, config, recorder=rec, bus_log=logger)
    node.start()                      # publishes the frames of sample 0 (t = 0)
    for k in range(n):
        ...controller reads the frames and sends ValveCommand...
        node.poll_commands(timeout=1.0)   # applies the answer (arrival time = node.t)
        node.step_sample()            # simulates [t_k, t_k+1], publishes sample k+1

or ``LockstepClock().run(node, duration)`` / ``RealtimeClock().run(node, None)``.
The node does not own the bus, recorder or logger: the caller closes them
(use ``with`` blocks / ``contextlib.ExitStack``).
"""
from __future__ import annotations

from typing import Optional, Sequence

import can
import numpy as np

import dbc
from dbc.codec import DecodedFrame, FrameDecoder, FrameEncoder
from dbc.secoc import KeyRing

from .can_node import CanPlantNode, GroundTruthSink, NodeSchedule, NodeStats
from .errors import PlantConfigError
from .faults import FaultInjector
from .nodeconfig import PUBLISHED, STATE_NAMES, NodeConfig
from .params import ClutchParams
from .physics import HOLD, full_advance, valve_flow

__all__ = ["PlantNode", "NodeStats", "GroundTruthSink", "CLOSED", "COMMAND", "PUBLISHED"]

COMMAND = "ValveCommand"
#: Applied valve value meaning "both valves closed after a command timeout" (PlantTruth.AppliedValve).
CLOSED = dbc.choices("PlantTruth", "AppliedValve")["CLOSED"]


class PlantNode(CanPlantNode):
    """The clutch actuator on a CAN bus (see the module docstring for the protocol).

    :param bus: any python-can bus (not owned: the caller shuts it down).
    :param params: clutch parameters (default: :class:`ClutchParams` defaults).
    :param config: node settings (default: :class:`NodeConfig` defaults).
    :param recorder: optional object with ``write(row)`` getting ground-truth
        rows (:data:`plant_emulator.recorder.COLUMNS`), e.g. a ``Recorder``.
    :param bus_log: optional ``can.Listener`` (a :class:`qempc.logfiles.BusLog`, ``can.Logger(...)``)
        getting every frame sent (``is_rx=False``) and received (``is_rx=True``),
        stamped with simulated time (received: the arrival time used) and
        without channel (one bus per log).
    :param encoder, decoder: :mod:`dbc.codec` instances (default: new ones, with ``keys``).
    :param keys: SecOC keys of the session (None: classical frames, no authentication);
        used by the default encoder and decoder.

    Attributes: ``t`` simulated time [s], ``k`` sample index, ``x`` state
    ``[y, v, p_A, p_B, z]`` (read only), ``sample_time``, ``valve_delay``,
    ``commanded_valve`` (last valid command, 0 before any), ``applied_valve``
    (0 CLOSED, 1 VENT, 2 HOLD, 3 FILL), ``rejections`` (Counter: bad_crc,
    counter (repeated), wrong_sequence, sync, bad_length, out_of_range, bad_frame_type, timeout), ``stats``
    (:class:`NodeStats`), ``faults`` (:class:`FaultInjector`); and those of
    :class:`~plant_emulator.can_node.CanPlantNode` (``delay`` = ``valve_delay``, ``hold_time``,
    ``command_timeout``, ``commanded_level``, ``applied_level`` = ``applied_valve``).

    :raises PlantConfigError: if ``sample_time``, ``record_period``, ``dt`` or ``hold_time`` do not
        fit the frame cycle times, each other or the valve delay.
    """

    DELAY_NAME = "valve delay"
    FAILSAFE_TEXT = "both valves closed"
    FOLLOW_TEXT = "valves follow"

    def __init__(self, bus: can.BusABC, params: Optional[ClutchParams] = None,
                 config: Optional[NodeConfig] = None, *, recorder: Optional[GroundTruthSink] = None,
                 bus_log: Optional[can.Listener] = None, encoder: Optional[FrameEncoder] = None,
                 decoder: Optional[FrameDecoder] = None, keys: Optional[KeyRing] = None) -> None:
        self.params = params if params is not None else ClutchParams()
        self.config = cfg = config if config is not None else NodeConfig()
        self._prm = self.params.as_array()
        schedule = NodeSchedule.fit(cfg.sample_period(), {name: dbc.cycle_time(name) for name in cfg.publish},
                                    cfg.record_period)
        if cfg.dt > schedule.sample_time:
            raise PlantConfigError(f"dt: {cfg.dt} s exceeds sample_time {schedule.sample_time} s")
        super().__init__(
            bus, dbc.load_database(), COMMAND, schedule=schedule, command_cycle=dbc.cycle_time(COMMAND),
            delay=self.params.valve_delay if cfg.valve_delay is None else cfg.valve_delay,
            hold_time=cfg.hold_time, command_timeout=cfg.command_timeout, failsafe_level=CLOSED,
            encoder=encoder if encoder is not None else FrameEncoder(keys=keys),
            decoder=decoder if decoder is not None else FrameDecoder(keys=keys),
            faults=FaultInjector(cfg.faults, saturate=True),   # sensors saturate at the DBC range
            seed=cfg.seed, log_interval=cfg.log_interval, recorder=recorder, bus_log=bus_log)
        self._x = self._initial_state(cfg)
        # load/compile the numba physics now, not in the first (realtime) sample
        full_advance(self._x.copy(), HOLD, cfg.dt, cfg.dt, self._prm)
        valve_flow(self._x[2], HOLD, self._prm)

    def _initial_state(self, cfg: NodeConfig) -> np.ndarray:
        """``[y, v, p_A, p_B, z]``: released clutch at rest at ambient pressure, overridden by ``initial``."""
        init = {"y": self.params.y_stop_min, "v": 0.0, "p_A": self.params.P_0,
                "p_B": self.params.P_0, "z": 0.0, **cfg.initial}
        return np.array([init[name] for name in STATE_NAMES], dtype=np.float64)

    # ------------------------------------------------------------------ state
    @property
    def valve_delay(self) -> float:
        """Seconds from a valid ValveCommand's arrival to the valve switch (``delay``)."""
        return self.delay

    @property
    def commanded_valve(self) -> int:
        """The last valid command's valve (0 before any)."""
        return 0 if self.commanded_level is None else self.commanded_level

    @property
    def applied_valve(self) -> int:
        """The valve acting: 0 CLOSED (both closed, the HOLD flow), 1 VENT, 2 HOLD, 3 FILL."""
        return self.applied_level

    def _physics_valve(self) -> int:
        return HOLD if self.applied_level == CLOSED else self.applied_level

    # ------------------------------------------------------------------ physics hooks
    def _command_level(self, frame: DecodedFrame, arrival: float) -> Optional[int]:
        return int(frame.signals["ValveState"])

    def _integrate(self, duration: float) -> None:
        full_advance(self._x, self._physics_valve(), duration, self.config.dt, self._prm)

    def _truth_row(self) -> Sequence[float]:
        x = self._x
        w = valve_flow(x[2], self._physics_valve(), self._prm)
        return (self.t, x[0], x[1], x[2], x[3], x[4], self.commanded_valve, self.applied_valve, w)

    def _measure(self) -> np.ndarray:
        return self._x

    def _signals(self, name: str, measured: np.ndarray) -> dict[str, float]:
        x, cfg, rng = measured, self.config, self._rng
        if name == "ClutchPosition":
            return {"Position": x[0] + (rng.normal(0.0, cfg.position_noise) if cfg.position_noise else 0.0)}
        if name == "ClutchPressure":
            noise = rng.normal(0.0, cfg.pressure_noise, 2) if cfg.pressure_noise else (0.0, 0.0)
            return {"PressureA": x[2] + noise[0], "PressureB": x[3] + noise[1]}
        return {"Velocity": x[1], "FrictionState": x[4], "AppliedValve": self.applied_valve}
