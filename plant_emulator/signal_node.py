"""The CAN plant node of any problem: a plant model behind a contract table (:mod:`dbc.contract`).

:class:`SignalPlantNode` is a :class:`plant_emulator.can_node.CanPlantNode` (the protocol, command
reception, E2E, timeout, hold time, sequence failsafe, publication and fault injection of
:class:`plant_emulator.node.PlantNode`) over any plant model: the plant is any object with the
:class:`PlantModelLike` methods (a problem's ``partition_tools.problem.PlantModel``, taken by
duck typing: this package never imports the offline side), the frames are the contract's (the
user's DBC, through :mod:`dbc.codec`):

- publishes every sensor message (:attr:`dbc.contract.Contract.sensor_messages`) at its cycle
  time (``contract.receive[name].cycle_time``); each signal is the model state
  ``contract.plant`` names, taken from ``plant.measure(x)`` (ordered as ``measured_names``,
  the problem's ``state_names``), plus seeded Gaussian noise (``noise``: ``"Msg.Sig"`` -> std,
  SI), clamped to the DBC signal range (a saturating sensor); AliveCounter and Crc by the codec;
- receives the command message (``contract.command``); a valid frame's raw value becomes the
  level value (``contract.command.levels`` inverted), applied ``delay`` s after it arrived
  (default 0: at once). Invalid frames are counted per reason in :attr:`rejections`
  (the codec's reasons, ``unknown_level`` for a raw value without a level, ``timeout`` when
  no valid command came for ``command_timeout``); ``hold_time`` s after the last valid command
  the contract's failsafe level is applied until a valid command arrives. Before the first
  valid command the failsafe level acts;
- a command stream out of sequence (REPEATED, WRONG_SEQUENCE, SYNC: a second sender, a
  replay) applies the failsafe level at once and no command of that command cycle is obeyed
  (``stats.sequence_failsafes``, ``stats.commands_distrusted``), as PlantNode closes its valves;
- records the ground truth (any ``write(row)`` sink, e.g. a
  :class:`plant_emulator.recorder.Recorder` opened with ``columns=truth_columns(...)``): ``t``,
  every plant state (``plant.state_names``), ``u_cmd`` (the last valid command's level, the
  failsafe level before the first) and ``u_applied`` (the level acting on the plant);
- injects faults on its sensor frames (:class:`plant_emulator.faults.FaultInjector` over the
  contract's DBC: ``InjectedFault(..., db=contract.db)``), logs every frame to ``bus_log``.

The lockstep protocol and the clocks are those of every plant node (:class:`plant_emulator.clock.ClockedNode`)::

    node = SignalPlantNode(bus, contract, problem.plant_model, problem.state_names, s0)
    node.start()                          # the frames of sample 0 (t = 0)
    for k in range(n):
        ...the controller answers...
        node.poll_commands(timeout=1.0)   # applies the command (arrival time = node.t)
        node.step_sample()                # simulates [t_k, t_k+1], publishes sample k+1

or ``LockstepClock().run(node, duration)`` / ``RealtimeClock().run(node, None)``. The node
never reads a wall clock; it does not own the bus, the recorder or the bus log.
"""
from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Optional, Protocol

import can
import numpy as np

from dbc.codec import DecodedFrame, FrameDecoder, FrameEncoder
from dbc.contract import Contract
from dbc.secoc import KeyRing

from ._toml import is_finite_number
from .can_node import CanPlantNode, GroundTruthSink, NodeSchedule
from .errors import PlantConfigError
from .faults import FaultInjector, InjectedFault

__all__ = ["SignalPlantNode", "PlantModelLike", "truth_columns"]


class PlantModelLike(Protocol):
    """The plant model a node runs (``partition_tools.problem.PlantModel`` has these members)."""

    #: names of the plant state x
    state_names: Sequence[str]
    #: ``initial(s0) -> x`` for a design-model state s0 (the problem's ``state_names`` order)
    initial: Callable[[np.ndarray], np.ndarray]
    #: ``advance(x, u, duration) -> x`` holding the level *value* u for ``duration`` [s]
    advance: Callable[[np.ndarray, int, float], np.ndarray]
    #: ``measure(x) -> s``: the design-model state a sensor reports (before noise)
    measure: Callable[[np.ndarray], np.ndarray]


def truth_columns(state_names: Iterable[str]) -> tuple[str, ...]:
    """The ground-truth columns of a node over a plant with these states.

    :raises PlantConfigError: for a state named like another column or twice.

    >>> truth_columns(("theta", "omega", "i"))
    ('t', 'theta', 'omega', 'i', 'u_cmd', 'u_applied')
    """
    names = tuple(state_names)
    cols = ("t", *names, "u_cmd", "u_applied")
    if len(set(cols)) != len(cols):
        raise PlantConfigError(f"plant state_names {list(names)}: a state is named twice or like "
                               f"a column of the recording (t, u_cmd, u_applied)")
    return cols


class SignalPlantNode(CanPlantNode):
    """A plant model on a CAN bus behind a contract (see the module docstring).

    :param bus: any python-can bus (not owned).
    :param contract: the loaded contract (:func:`dbc.contract.load_contract`).
    :param plant: the plant model (:class:`PlantModelLike`).
    :param measured_names: the names of ``plant.measure(x)``'s entries, in order (the
        problem's ``state_names``); ``contract.plant`` maps signals to them.
    :param s0: the initial design-model state (``measured_names`` order, SI): x = ``plant.initial(s0)``.
    :param sample_time: base period [s]; None: the shortest sensor cycle time. Every sensor
        cycle time must be a whole multiple of it.
    :param record_period: ground-truth row period [s], divides ``sample_time``; None: one row per sample.
    :param noise: sensor noise std per signal (``"Msg.Sig"`` -> std in the signal's SI unit).
    :param seed: seed of the noise (None: not reproducible).
    :param faults: faults on the sensor frames (:class:`InjectedFault` with ``db=contract.db``,
        or mappings of its fields).
    :param delay: command-to-actuator delay [s].
    :param hold_time: the last valid level acts this long after the last valid command, then
        the failsafe level [s]; must exceed ``delay``; None: 5 command cycles.
    :param command_timeout: no valid command for this long counts as ``timeout`` [s]; None:
        2.5 command cycles (the command message's GenMsgCycleTime, else ``sample_time``).
    :param log_interval: at most one warning per reason per this many simulated seconds.
    :param recorder: optional ``write(row)`` sink of ground-truth rows (:func:`truth_columns`).
    :param bus_log: optional ``can.Listener`` getting every frame sent and received (simulated time).
    :param keys: SecOC keys (None: classical frames, no authentication).

    Attributes: ``t`` simulated time [s], ``k`` sample index, ``x`` plant state (a copy),
    ``sample_time``, ``delay``, ``hold_time``, ``command_timeout``, ``commanded_level``
    (None before the first valid command), ``applied_level``, ``rejections`` (Counter),
    ``stats`` (:class:`plant_emulator.can_node.NodeStats`), ``faults`` (:class:`FaultInjector`),
    ``columns`` (:func:`truth_columns`).

    :raises ContractTableError: if ``contract.plant`` names a state not in ``measured_names``
        or a sensor signal has no source (:meth:`dbc.contract.Contract.check_plant`).
    :raises PlantConfigError: for a setting that is out of range or does not fit the cycle
        times, ``s0`` or a plant whose ``initial`` / ``measure`` give vectors of the wrong length.
    """

    def __init__(self, bus: can.BusABC, contract: Contract, plant: PlantModelLike,
                 measured_names: Sequence[str], s0: Sequence[float], *,
                 sample_time: Optional[float] = None, record_period: Optional[float] = None,
                 noise: Optional[Mapping[str, float]] = None, seed: Optional[int] = 0,
                 faults: Iterable[InjectedFault | Mapping[str, object]] = (), delay: float = 0.0,
                 hold_time: Optional[float] = None, command_timeout: Optional[float] = None,
                 log_interval: float = 1.0, recorder: Optional[GroundTruthSink] = None,
                 bus_log: Optional[can.Listener] = None, keys: Optional[KeyRing] = None) -> None:
        self.contract = contract
        self.plant = plant
        self.measured_names = tuple(measured_names)
        contract.check_plant(self.measured_names)
        schedule = self._schedule(sample_time, record_period)
        cycle = self._command_cycle(schedule.sample_time)
        delay = _nonnegative("delay", delay)
        hold_time = 5.0 * cycle if hold_time is None else _positive("hold_time", hold_time)
        if command_timeout is not None:
            command_timeout = _positive("command_timeout", command_timeout)
        super().__init__(
            bus, contract.db, contract.command.message, schedule=schedule, command_cycle=cycle,
            delay=delay, hold_time=hold_time, command_timeout=command_timeout,
            failsafe_level=contract.command.failsafe,
            encoder=FrameEncoder(contract.db, keys=keys), decoder=FrameDecoder(contract.db, keys=keys),
            faults=FaultInjector(self._faults(faults), saturate=True, db=contract.db), seed=seed,
            log_interval=_nonnegative("log_interval", log_interval), recorder=recorder, bus_log=bus_log)
        self._level_of = {raw: level for level, raw in contract.command.levels.items()}
        self._sensors = self._sensor_table(dict(noise or {}))
        self._x = self._initial_state(s0)
        self.columns = truth_columns(plant.state_names)

    # ------------------------------------------------------------------ setup
    def _schedule(self, sample_time: Optional[float], record_period: Optional[float]) -> NodeSchedule:
        """Sample time, the publication period of each sensor message, record rows per sample."""
        cycles = {name: self.contract.receive[name].cycle_time for name in self.contract.sensor_messages}
        if sample_time is None:
            sample_time = min(cycles.values()) if cycles else self._command_cycle(None)
        ts = _positive("sample_time", sample_time)
        rp = None if record_period is None else _positive("record_period", record_period)
        return NodeSchedule.fit(ts, cycles, rp)

    def _command_cycle(self, fallback: Optional[float]) -> float:
        """The command message's GenMsgCycleTime [s], else ``fallback`` (the sample time)."""
        ms = self.contract.db.get_message_by_name(self.contract.command.message).cycle_time or 0
        if ms > 0:
            return ms / 1000.0
        if fallback is None:
            raise PlantConfigError(f"sample_time: the contract has no sensor message and "
                                   f"{self.contract.command.message} no cycle time: give sample_time")
        return fallback

    def _sensor_table(self, noise: dict[str, float]) -> dict[str, list[tuple[str, int, float]]]:
        """Per sensor message: (signal, index into ``measure(x)``, noise std) of each signal."""
        index = {name: i for i, name in enumerate(self.measured_names)}
        refs = {str(ref): (ref, state) for ref, state in self.contract.plant.items()}
        for key, std in noise.items():
            if key not in refs:
                raise PlantConfigError(f"noise: {key!r} is not a signal the plant sends "
                                       f"(signals: {', '.join(sorted(refs))})")
            _nonnegative(f"noise[{key!r}]", std)
        table: dict[str, list[tuple[str, int, float]]] = {name: [] for name in self.contract.sensor_messages}
        for key, (ref, state) in refs.items():
            table[ref.message].append((ref.signal, index[state], float(noise.get(key, 0.0))))
        for name, entries in table.items():    # the DBC's signal order: a reproducible noise sequence
            order = [s.name for s in self.contract.db.get_message_by_name(name).signals]
            entries.sort(key=lambda e: order.index(e[0]))
        return table

    def _initial_state(self, s0: Sequence[float]) -> np.ndarray:
        """``plant.initial(s0)``, with ``s0`` and the vectors of the plant checked for length."""
        s = np.asarray(s0, dtype=np.float64)
        n = len(self.measured_names)
        if s.shape != (n,) or not np.all(np.isfinite(s)):
            raise PlantConfigError(f"s0: expected {n} finite values ({', '.join(self.measured_names)}), "
                                   f"got {list(np.atleast_1d(s0))}")
        x = np.array(self.plant.initial(s.copy()), dtype=np.float64)
        if x.shape != (len(self.plant.state_names),):
            raise PlantConfigError(f"plant.initial: returned {x.shape[0] if x.ndim == 1 else x.shape} values "
                                   f"for the states {', '.join(self.plant.state_names)}")
        m = np.asarray(self.plant.measure(x.copy()))
        if m.shape != (n,):
            raise PlantConfigError(f"plant.measure: returned {m.shape[0] if m.ndim == 1 else m.shape} values, "
                                   f"measured_names has {n} ({', '.join(self.measured_names)})")
        return x

    def _faults(self, faults: Iterable[InjectedFault | Mapping[str, object]]) -> list[InjectedFault]:
        """Faults (mappings read against the contract's DBC) on sensor messages only."""
        out = [f if isinstance(f, InjectedFault) else InjectedFault.from_mapping(f, f"faults[{i}]", self.contract.db)
               for i, f in enumerate(faults)]
        sensors = self.contract.sensor_messages
        for f in out:
            if f.message not in sensors:
                raise PlantConfigError(f"fault {f.kind}: {f.message!r} is not a message the plant sends "
                                       f"({', '.join(sensors)})")
        return out

    # ------------------------------------------------------------------ plant hooks
    def _command_level(self, frame: DecodedFrame, arrival: float) -> Optional[int]:
        """The level of the frame's raw value; None: no level of the contract (``unknown_level``)."""
        raw = int(frame.signals[self.contract.command.signal])
        if raw not in self._level_of:
            self._reject("unknown_level", arrival, f"raw value {raw} is no level of the contract")
            return None
        return self._level_of[raw]

    def _integrate(self, duration: float) -> None:
        self._x = np.asarray(self.plant.advance(self._x, int(self.applied_level), duration), dtype=np.float64)

    def _truth_row(self) -> tuple[float, ...]:
        cmd = self.contract.command.failsafe if self.commanded_level is None else self.commanded_level
        return (self.t, *self._x.tolist(), cmd, self.applied_level)

    def _measure(self) -> np.ndarray:
        return np.asarray(self.plant.measure(self._x.copy()), dtype=np.float64)

    def _signals(self, name: str, measured: np.ndarray) -> dict[str, float]:
        out = {}
        for signal, i, std in self._sensors[name]:
            out[signal] = float(measured[i]) + (float(self._rng.normal(0.0, std)) if std else 0.0)
        return out


def _positive(name: str, value: object) -> float:
    if not is_finite_number(value) or not value > 0.0:   # type: ignore[operator]
        raise PlantConfigError(f"{name}: must be a finite number > 0, got {value!r}")
    return float(value)   # type: ignore[arg-type]


def _nonnegative(name: str, value: object) -> float:
    if not is_finite_number(value) or not value >= 0.0:   # type: ignore[operator]
        raise PlantConfigError(f"{name}: must be a finite number >= 0, got {value!r}")
    return float(value)   # type: ignore[arg-type]
