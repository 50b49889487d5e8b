"""The rig: plant emulator, control loop and TCU reference player on one bus.

:class:`RunOptions` says what to run (the options of ``qempc-hil run``),
:class:`Setup` is what they resolve to (configs, profile, plant parameters,
node settings, the controller), and :class:`Rig` builds the three nodes, each
with its own bus on one channel (an in-process python-can ``virtual`` channel
with a unique name by default; ``bus_factory`` gives real ones, e.g. SocketCAN):

- the plant (``plant_emulator.node.PlantNode``: full 5th-order model) with its
  ground-truth recording (``truth.csv``, :class:`plant_emulator.recorder.Recorder`) and the bus
  log (:class:`qempc.logfiles.BusLog`: every frame the plant sent or received, stamped from
  one clock: the wall clock at the start plus the monotonic time in a real-time run, plus
  the simulated time in lockstep; committed every second, rotated);
- the controller (``runtime.loop.ControlLoop``) recording its cycles through a
  :class:`hil.recorder.BenchCycleLog` (``cycles.csv`` with ``PlantTruth``
  joined), which is also its velocity source in ``--velocity truth`` runs;
- the TCU (:class:`hil.player.ReferencePlayer`).

With a SecOC key file (``RunOptions.key_file``, :mod:`dbc.secoc`) every node signs what it
sends and verifies what it receives with the keys of that file (each node keeps its own
freshness state); without one every frame is the classical frame of the contract.

Every log rotates at the runtime config's ``[log] max_bytes`` keeping ``[log] backups``
files. How time passes is the driver's business (:mod:`hil.drivers`). Closing the rig
closes the loop (failsafe valve, final status), the recordings, the logs and
the buses, on every exit path.
"""
from __future__ import annotations

import contextlib
import os
import time
import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

import can

import dbc
from dbc.codec import FrameDecoder, FrameEncoder
from dbc.secoc import KeyRing, check_fd_bus_log
from plant_emulator.errors import RecordingError
from plant_emulator.faults import InjectedFault
from plant_emulator.nodeconfig import NodeConfig
from plant_emulator.node import PlantNode
from plant_emulator.params import ClutchParams
from plant_emulator.recorder import Recorder
from qempc.logfiles import BusLog, LogClock, bus_echoes, check_bus_log_file_name
from runtime.config import (ProblemConfig, RuntimeConfig, check_runtime_with_problem, load_problem_config,
                            load_runtime_config)
from runtime.contract import PREVIEW, REFERENCE, TRAJECTORY_MESSAGE, VALVE
from runtime.controllers import Controller, create_controller
from runtime.loop import ControlLoop

from .errors import HilConfigError, HilError
from .player import ReferencePlayer, preview_horizon_fits
from .profiles import ReferenceProfile, resolve_profile
from .recorder import BenchCycleLog

__all__ = ["RunOptions", "Setup", "BenchRig", "Rig", "CLOCKS", "VELOCITY_SOURCES", "virtual_bus_factory"]

CLOCKS = ("lockstep", "realtime")
#: Velocity given to the controller: the runtime's estimate, or the plant's true velocity.
VELOCITY_SOURCES = ("estimator", "truth")


@dataclass(frozen=True)
class RunOptions:
    """One bench run (the options of ``qempc-hil run``).

    :param tree: tree artifact (required by the ``explicit`` controller).
    :param profile: built-in name, ``random:N``, ``.toml``/``.csv`` file or a :class:`ReferenceProfile`.
    :param out_dir: output directory (created if missing).
    :param clock: ``lockstep`` (simulated time, deterministic) or ``realtime``.
    :param problem: problem config or its path (default ``configs/clutch.toml``; ``[plant]``
        also parameterises the plant).
    :param runtime: runtime config or its path (None: built-in defaults).
    :param controller: controller name overriding ``[controller] name``.
    :param bus_factory: makes one bus per node (default: a new virtual channel).
    :param node_config: plant node settings (``NodeConfig``, mapping or TOML path).
    :param seed: seed of the plant's sensor noise; ``noise=False``: noise-free sensors.
    :param faults: extra faults (``InjectedFault`` s or mappings): on the plant's frames, and on
        the TCU's (``ClutchReference``, ``ClutchPreview``), which the reference player applies.
    :param velocity: ``estimator`` (Kalman filter) or ``truth`` (PlantTruth.Velocity;
        lockstep only, to measure what the estimation costs in closed loop).
    :param duration: simulated seconds (default: the profile's duration).
    :param bus_log: file name (in ``out_dir``) of the bus log; the suffix picks the format.
    :param plot: write ``figure2.png`` and ``velocity.png``.
    :param lockstep_wait: lockstep with a given ``bus_factory`` (asynchronous delivery):
        wall seconds to wait for each sample's frames at the controller and the answer at the plant.
    :param key_file: SecOC key file of the session (None: no authentication), or its keys.
    """

    tree: Optional[str | os.PathLike] = None
    profile: str | os.PathLike | ReferenceProfile = "clutch-typical"
    out_dir: str | os.PathLike = "out/hil"
    clock: str = "lockstep"
    problem: ProblemConfig | str | os.PathLike | None = None
    runtime: RuntimeConfig | str | os.PathLike | None = None
    controller: Optional[str] = None
    bus_factory: Optional[Callable[[], can.BusABC]] = None
    node_config: Any = None
    seed: Optional[int] = None
    noise: bool = True
    faults: Sequence = ()
    velocity: str = "estimator"
    duration: Optional[float] = None
    bus_log: str = "bus.blf"
    plot: bool = True
    lockstep_wait: float = 2.0
    key_file: Optional[str | os.PathLike | KeyRing] = None

    def check(self) -> None:
        """Check the options.

        :raises HilConfigError: for an unknown clock or velocity source, velocity ``truth``
            without the lockstep clock, or a bad bus-log name (or one that cannot hold CAN FD
            frames, with a key file).
        """
        if self.clock not in CLOCKS:
            raise HilConfigError(f"clock must be one of {', '.join(CLOCKS)}, got {self.clock!r}")
        if self.velocity not in VELOCITY_SOURCES:
            raise HilConfigError(f"velocity must be one of {', '.join(VELOCITY_SOURCES)}, got {self.velocity!r}")
        if self.velocity == "truth" and self.clock != "lockstep":
            raise HilConfigError("velocity 'truth' needs the lockstep clock (the truth frame must be there "
                              "when the cycle runs)")
        try:
            check_bus_log_file_name(self.bus_log)
            if self.key_file is not None:
                check_fd_bus_log(self.bus_log)
        except ValueError as exc:
            raise HilConfigError(f"bus log {self.bus_log!r}: {exc}") from exc


#: the messages the reference player (the TCU) sends: their faults are the player's
TCU_MESSAGES = (REFERENCE, PREVIEW, TRAJECTORY_MESSAGE)


def _split_faults(faults: Sequence) -> tuple[tuple[InjectedFault, ...], tuple[InjectedFault, ...]]:
    """(plant faults, player faults) of ``RunOptions.faults``, by the message each one is on.

    :raises plant_emulator.errors.PlantConfigError: a fault table that is not valid
    """
    parsed = tuple(f if isinstance(f, InjectedFault) else InjectedFault.from_mapping(f, f"faults[{i}]")
                   for i, f in enumerate(faults))
    return (tuple(f for f in parsed if f.message not in TCU_MESSAGES),
            tuple(f for f in parsed if f.message in TCU_MESSAGES))


def _node_config(spec: Any, seed: Optional[int], noise: bool, faults: Sequence) -> NodeConfig:
    if spec is None:
        cfg = NodeConfig()
    elif isinstance(spec, NodeConfig):
        cfg = spec
    elif isinstance(spec, Mapping):
        cfg = NodeConfig.from_mapping(spec)
    else:
        cfg = NodeConfig.from_toml(spec)
    changes: dict[str, Any] = {}
    if seed is not None:
        changes["seed"] = seed
    if not noise:
        changes.update(position_noise=0.0, pressure_noise=0.0)
    if faults:
        changes["faults"] = tuple(cfg.faults) + tuple(faults)
    return cfg.replace(**changes) if changes else cfg


@dataclass(frozen=True)
class Setup:
    """What the options of a run resolve to (validated before any bus is opened)."""

    problem: ProblemConfig
    runtime: RuntimeConfig
    profile: ReferenceProfile
    duration: float
    params: ClutchParams
    node_config: NodeConfig
    controller: Controller
    #: faults on the reference player's frames
    player_faults: tuple[InjectedFault, ...] = ()
    #: SecOC keys of the run (None: classical frames, no authentication)
    keys: Optional[KeyRing] = None

    @classmethod
    def from_options(cls, o: RunOptions) -> "Setup":
        """Load and check configs, profile, plant settings and the controller.

        :raises HilConfigError: as :meth:`RunOptions.check`, for a profile that does not resolve
            (:class:`~hil.errors.ProfileError`) or a duration <= 0.
        :raises RuntimeConfigError: if the problem or runtime config is invalid
            (:class:`~runtime.errors.ControllerError` for the controller).
        :raises ArtifactError: if the controller's tree cannot be read or does not match.
        :raises dbc.errors.KeyFileError: if the key file cannot be used.
        :raises ConfigError: for invalid plant parameters or node settings
            (:class:`~plant_emulator.errors.ParameterError`, ``PlantConfigError``).
        """
        o.check()
        prob = o.problem if isinstance(o.problem, ProblemConfig) else load_problem_config(o.problem)
        rcfg = o.runtime if isinstance(o.runtime, RuntimeConfig) else load_runtime_config(o.runtime)
        check_runtime_with_problem(rcfg, prob)
        if o.controller is not None:
            rcfg = rcfg.replace(controller__name=o.controller)
        prof = resolve_profile(o.profile)
        duration = prof.duration if o.duration is None else float(o.duration)
        if not duration > 0:
            raise HilConfigError(f"duration must be > 0 s, got {duration}")
        params = ClutchParams.from_mapping(prob.plant)
        plant_faults, player_faults = _split_faults(o.faults)
        ncfg = _node_config(o.node_config, o.seed, o.noise, plant_faults)
        keys = o.key_file if o.key_file is None or isinstance(o.key_file, KeyRing) \
            else KeyRing.from_file(o.key_file)
        ctrl = create_controller(rcfg.controller, prob, o.tree)
        return cls(problem=prob, runtime=rcfg, profile=prof, duration=duration, params=params,
                   node_config=ncfg, controller=ctrl, player_faults=player_faults, keys=keys)

    @property
    def samples(self) -> int:
        """Samples simulated after the one at t = 0."""
        return int(round(self.duration / self.problem.Ts))


def player_horizon(problem: ProblemConfig) -> Optional[float]:
    """The player's preview horizon: the problem's N x Ts (None, no preview frames, when a
    problem without preview has a horizon ``PreviewHorizon`` cannot carry).

    :raises HilConfigError: a problem with preview whose horizon ``PreviewHorizon`` cannot carry
    """
    h = problem.preview_horizon
    if preview_horizon_fits(h):
        return h
    if problem.has_preview:
        raise HilConfigError(f"{problem.source}: preview horizon N x Ts = {h} s does not fit "
                             "ClutchPreview.PreviewHorizon")
    return None


def virtual_bus_factory(channel: Optional[str] = None) -> Callable[[], can.BusABC]:
    """A factory of python-can ``virtual`` buses on one (unique by default) channel."""
    chan = channel or f"qempc-hil-{uuid.uuid4().hex[:8]}"

    def make() -> can.BusABC:
        return can.Bus(interface="virtual", channel=chan, receive_own_messages=False)

    make.channel = chan  # type: ignore[attr-defined]
    return make


class BenchRig:
    """What every bench rig shares: a bus per node from one factory (shut down with the rig), the
    lockstep steps the drivers (:mod:`hil.drivers`) call, and the close. A subclass builds its
    ``node``, ``loop`` and ``player`` on :meth:`_open_bus` buses, registering what it opens on
    ``_stack``.

    :param bus_factory: one bus per node (None: a new virtual channel).
    :param lockstep_wait: see :class:`RunOptions` (used with a given ``bus_factory`` only).
    :param command_id: the frame id of the controller's command (its answer to a sample).
    """

    def __init__(self, bus_factory: Optional[Callable[[], can.BusABC]], lockstep_wait: float,
                 command_id: int) -> None:
        #: wall seconds to wait for frames in lockstep (0 on the in-process virtual bus)
        self.delivery_wait = 0.0 if bus_factory is None else float(lockstep_wait)
        self._factory = bus_factory or virtual_bus_factory()
        self._command_id = command_id
        self._stack = contextlib.ExitStack()

    def _open_bus(self, role: str) -> can.BusABC:
        try:
            bus = self._factory()
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise HilError(f"cannot open the {role} bus: {type(exc).__name__}: {exc}") from exc
        self._stack.callback(bus.shutdown)
        return bus

    # ------------------------------------------------------------------ lockstep steps
    def controller_turn(self, t: float) -> float:
        """Service the loop at sample time ``t`` and, if no trigger came, at its watchdog
        deadline; returns the time of the cycle that answered."""
        if self.loop.service(t, wait=self.delivery_wait) is not None:
            return t
        t_cycle = t + self.loop.grace
        self.loop.service(t_cycle)
        return t_cycle

    def deliver_answers(self, at: float, wait: Optional[float] = None) -> int:
        """Hand the frames waiting at the plant to it as arrived at ``at`` (simulated s), waiting
        up to ``wait`` wall seconds (default ``delivery_wait``) for the command; returns the
        number of command frames handed over."""
        wait = self.delivery_wait if wait is None else wait
        end = time.perf_counter() + wait
        n_command = 0
        while True:
            timeout = 0.0 if n_command else max(0.0, end - time.perf_counter())
            msg = self.node.receive(timeout=timeout)
            if msg is None:
                return n_command
            n_command += msg.arbitration_id == self._command_id
            self.node.handle_message(msg, arrival_time=at)

    def close(self) -> None:
        """Close the loop, the recordings, the logs and the buses (idempotent)."""
        self._stack.close()

    def __enter__(self) -> "BenchRig":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class Rig(BenchRig):
    """Plant, control loop and reference player of one run, wired to their buses and files.

    :param files: ``cycles``, ``truth`` and ``bus_log`` paths.
    :param bus_factory: one bus per node (None: a new virtual channel).
    :param velocity: the controller's velocity source (``estimator`` or ``truth``).
    :param realtime: real-time run (reaction deadlines are checked).
    :param lockstep_wait: see :class:`RunOptions` (used with a given ``bus_factory`` only).
    :raises HilError: if the truth recorder or the bus log cannot be opened, or the plant's
        sample time differs from ``[problem] Ts`` (what was opened is closed again).
    """

    def __init__(self, setup: Setup, files: Mapping[str, Path], *,
                 bus_factory: Optional[Callable[[], can.BusABC]] = None, velocity: str = "estimator",
                 realtime: bool = False, lockstep_wait: float = 2.0) -> None:
        super().__init__(bus_factory, lockstep_wait, dbc.message(VALVE).frame_id)
        self.setup = setup
        try:
            self._build(files, velocity, realtime)
        except BaseException:
            self._stack.close()
            raise

    def _build(self, files: Mapping[str, Path], velocity: str, realtime: bool) -> None:
        s = self.setup
        plant_bus, ctrl_bus, tcu_bus = (self._open_bus(role) for role in ("plant", "controller", "TCU"))
        log = s.runtime.log
        try:
            # every file of the run commits every [log] flush_every cycles (1 s by default)
            truth = Recorder(files["truth"], max_bytes=log.max_bytes, backups=log.backups,
                             flush_every=log.flush_every * s.node_config.rows_per_sample())
        except RecordingError as exc:
            raise HilError(str(exc)) from exc
        self._stack.callback(truth.close)
        self.truth = truth
        #: the one clock of the run's logs
        self.clock = LogClock()
        if s.problem.trajectory:
            try:
                check_fd_bus_log(files["bus_log"], f"{TRAJECTORY_MESSAGE} (a trajectory preview)")
            except ValueError as exc:
                raise HilConfigError(f"bus log {str(files['bus_log'])!r}: {exc}") from exc
        try:
            bus_log = BusLog(files["bus_log"], max_bytes=log.max_bytes, backups=log.backups,
                             flush_interval=log.flush_every * s.problem.Ts, clock=self.clock, timestamps="now" if realtime else "offset",
                             echoes=bus_echoes(plant_bus))
        except (ValueError, OSError) as exc:
            raise HilError(f"{files['bus_log']}: cannot open the bus log: {exc}") from exc
        self._stack.callback(bus_log.stop)
        self.bus_log = bus_log
        self.node = PlantNode(plant_bus, s.params, s.node_config, recorder=truth, bus_log=bus_log, keys=s.keys)
        if abs(self.node.sample_time - s.problem.Ts) > 1e-12:
            raise HilError(f"plant sample time {self.node.sample_time} s differs from [problem] Ts "
                           f"{s.problem.Ts} s")
        self.cycle_log = BenchCycleLog(files["cycles"], log.max_bytes, log.backups, log.flush_every,
                                       preview=s.problem.has_preview,
                                       points=s.problem.horizon if s.problem.trajectory else 0)
        self.loop = ControlLoop(ctrl_bus, s.controller, s.problem, s.runtime, cycle_log=self.cycle_log,
                                deadline_check=realtime, frame_tap=self.cycle_log.observe,
                                velocity_source=self.cycle_log.velocity if velocity == "truth" else None,
                                encoder=FrameEncoder(keys=s.keys), decoder=FrameDecoder(keys=s.keys))
        self._stack.callback(self.loop.close)
        self.player = ReferencePlayer(tcu_bus, s.profile, preview_horizon=player_horizon(s.problem),
                                      faults=s.player_faults, keys=s.keys,
                                      trajectory_step=s.problem.Ts if s.problem.trajectory else None)

    # ------------------------------------------------------------------ the end
    def summary(self) -> dict[str, Any]:
        """The nodes' counters (plant, loop, player)."""
        return {"node": self.node.summary(), "loop": self.loop.summary(),
                "player": {"sent": self.player.sent, "preview_sent": self.player.preview_sent, "trajectory_sent": self.player.trajectory_sent,
                           "send_errors": self.player.send_errors,
                           "faults_applied": {f"{k}:{m}": n for (k, m), n in self.player.faults.applied.items()}},
                "logs": self.log_stats()}

    def log_stats(self) -> dict[str, Any]:
        """Counters of the run's logs (frames / rows on disk, dropped, rotations, complete)."""
        return {"cycles": self.cycle_log.log.stats(), "truth": self.truth.stats(),
                "bus_log": self.bus_log.stats()}
