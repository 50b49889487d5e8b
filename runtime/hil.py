"""Hardware-in-the-loop harness: runtime + plant emulator + TCU reference player on one bus.

Dependency direction: the runtime's control path (``runtime.controllers``,
``runtime.loop``, ``runtime.cli``) never imports ``plant_emulator``. This
module is the one exception and imports the emulator *lazily*, inside
:func:`run_hil` only (``ReferencePlayer`` needs nothing of it); the CLI
imports this module only for the ``hil`` subcommand. Keeping the harness here
rather than in ``plant_emulator`` keeps the emulator free of runtime imports
(the direction of DEVELOPERS.md) while the harness can use both sides.

Two clocks:

``lockstep`` (deterministic, faster than real time): one thread. Per sample
    t_k: the player sends r(t_k), the plant publishes sample k, the loop is
    serviced at t_k (and, if no trigger came, again at its watchdog deadline
    t_k + grace x Ts), the plant handles the answers at the time they were
    sent, then simulates [t_k, t_k+1]. Loop time is simulated time.
``realtime``: the plant runs on ``plant_emulator.clock.RealtimeClock`` and the
    player on absolute deadlines, each in a thread with its own bus; the loop
    runs in the calling thread on ``time.monotonic`` exactly as ``qempc-runtime
    run`` does. Timing numbers are real.

Buses: by default an in-process python-can ``virtual`` channel with a unique
name (each node has its own bus object on it); ``bus_factory`` (e.g. from
python-can CLI arguments: ``-i socketcan -c vcan0``) gives real ones.

Output directory: ``cycles.csv`` (cycle record), ``truth.csv`` (plant ground
truth, full model at 1 kHz), the bus log (``bus.blf`` by default; every frame
the plant sent or received, simulated timestamps), ``metrics.json``,
``summary.json``, ``figure2.png`` (paper Figure 2 style) and ``velocity.png``.
"""
from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence

import can

import dbc

from .config import (DEFAULT_PROBLEM_CONFIG, ProblemConfig, RuntimeConfig, load_problem_config,
                     load_runtime_config)
from .errors import HilError
from .profiles import ReferenceProfile, load_profile

__all__ = ["ReferencePlayer", "HilResult", "run_hil", "compare_controllers", "virtual_bus_factory"]

log = logging.getLogger(__name__)

REFERENCE = "ClutchReference"


class ReferencePlayer:
    """The TCU: sends ``ClutchReference`` = r(t) of a profile on its own bus.

    :meth:`publish` sends the value for time t (lockstep); :meth:`start` sends
    every cycle time (DBC) on absolute deadlines of ``time.monotonic`` in a
    daemon thread until ``duration`` or :meth:`stop`. Received frames are
    discarded. Send errors are counted, never raised.
    """

    def __init__(self, bus: can.BusABC, profile: ReferenceProfile, encoder=None) -> None:
        import dbc
        from dbc.codec import FrameEncoder

        self.bus = bus
        self.profile = profile
        self.encoder = encoder if encoder is not None else FrameEncoder()
        self.period = dbc.cycle_time(REFERENCE)
        self.sent = 0
        self.send_errors = 0
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None

    def publish(self, t: float) -> Optional[can.Message]:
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
            t0 = time.monotonic()
            k = 0
            while not self._stop.is_set():
                t = k * self.period
                if duration is not None and t > duration + 1e-9:
                    break
                self.publish(t)
                k += 1
                remaining = t0 + k * self.period - time.monotonic()
                if remaining > 0:
                    self._stop.wait(remaining)

        self._thread = threading.Thread(target=loop, name="qempc-tcu", daemon=True)
        self._thread.start()
        return self._thread

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)


def virtual_bus_factory(channel: Optional[str] = None) -> Callable[[], can.BusABC]:
    """A factory of python-can ``virtual`` buses on one (unique by default) channel."""
    chan = channel or f"qempc-hil-{uuid.uuid4().hex[:8]}"

    def make() -> can.BusABC:
        return can.Bus(interface="virtual", channel=chan, receive_own_messages=False)

    make.channel = chan  # type: ignore[attr-defined]
    return make


@dataclass
class HilResult:
    """What :func:`run_hil` wrote (paths) and computed (metrics, summary)."""

    out_dir: Path
    metrics: dict
    summary: dict
    files: dict = field(default_factory=dict)

    @property
    def metrics_file(self) -> Path:
        return self.files["metrics"]

    @property
    def plot(self) -> Optional[Path]:
        return self.files.get("plot")


#: GIL switch interval during realtime HIL runs [s] (default 5 ms): the plant and
#: player threads share the interpreter with the loop; a short interval bounds how
#: long a woken loop waits for a thread that does not block.
SWITCH_INTERVAL = 0.0005


def _warm_up_plant(params) -> None:
    """Compile/load the plant's numba kernels before the clock starts (no first-sample stall)."""
    import numpy as np
    from plant_emulator.physics import full_advance, valve_flow

    prm = params.as_array()
    x = np.array([0.001, 0.0, params.P_0, params.P_0, 0.0])
    full_advance(x, 2, 0.001, 1e-4, prm)
    valve_flow(params.P_0, 2, prm)


def _node_config(node_config: Any, seed: Optional[int], noise: bool, faults: Sequence):
    from plant_emulator.node import NodeConfig

    if node_config is None:
        cfg = NodeConfig()
    elif isinstance(node_config, NodeConfig):
        cfg = node_config
    elif isinstance(node_config, Mapping):
        cfg = NodeConfig.from_mapping(node_config)
    else:
        cfg = NodeConfig.from_toml(node_config)
    changes: dict[str, Any] = {}
    if seed is not None:
        changes["seed"] = seed
    if not noise:
        changes.update(position_noise=0.0, pressure_noise=0.0)
    if faults:
        changes["faults"] = tuple(cfg.faults) + tuple(faults)
    return cfg.replace(**changes) if changes else cfg


def run_hil(tree: Optional[str | os.PathLike], profile: str | os.PathLike | ReferenceProfile, *,
            out_dir: str | os.PathLike, clock: str = "lockstep",
            problem: ProblemConfig | str | os.PathLike = DEFAULT_PROBLEM_CONFIG,
            runtime: RuntimeConfig | str | os.PathLike | None = None,
            controller: Optional[str] = None,
            bus_factory: Optional[Callable[[], can.BusABC]] = None,
            node_config: Any = None, seed: Optional[int] = None, noise: bool = True,
            faults: Sequence = (), velocity: str = "estimate", duration: Optional[float] = None,
            bus_log: str = "bus.blf", plot: bool = True, stop_event: Optional[threading.Event] = None,
            lockstep_wait: float = 2.0) -> HilResult:
    """Run the closed loop for a reference profile and write everything to ``out_dir``.

    :param tree: tree artifact (required by the ``explicit`` controller).
    :param profile: built-in name, ``.toml``/``.csv`` file or a :class:`ReferenceProfile`.
    :param clock: ``lockstep`` or ``realtime``.
    :param problem: problem config (or its path; ``[plant]`` also parameterises the plant).
    :param runtime: runtime config (or its path; None: defaults).
    :param controller: controller name overriding ``[controller] name``.
    :param bus_factory: makes one bus per node (default: a new virtual channel).
    :param node_config: plant node settings (``NodeConfig``, mapping or TOML path).
    :param faults: extra ``plant_emulator.node.InjectedFault`` s (or mappings).
    :param velocity: ``estimate`` (Kalman filter) or ``truth`` (PlantTruth.Velocity;
        lockstep only, to measure what the estimation costs in closed loop).
    :param duration: simulated seconds (default: the profile's duration).
    :param lockstep_wait: lockstep with a given ``bus_factory`` (e.g. SocketCAN, whose
        delivery is asynchronous): wall seconds to wait for each sample's frames
        (position and pressure at the controller, the answer at the plant).
    """
    from .controllers import create_controller
    from .cyclelog import CycleLog, load_cycle_record
    from .loop import ControlLoop
    from .metrics import compute_metrics, load_truth, write_metrics

    if clock not in ("lockstep", "realtime"):
        raise HilError(f"clock must be 'lockstep' or 'realtime', got {clock!r}")
    if velocity not in ("estimate", "truth"):
        raise HilError(f"velocity must be 'estimate' or 'truth', got {velocity!r}")
    if velocity == "truth" and clock != "lockstep":
        raise HilError("velocity = 'truth' needs the lockstep clock (the truth frame must be there "
                       "when the cycle runs)")
    try:
        import plant_emulator.node as pnode
        from plant_emulator.clock import RealtimeClock
        from plant_emulator.errors import PlantEmulatorError
        from plant_emulator.params import ClutchParams, ParameterError
        from plant_emulator.recorder import Recorder
    except ImportError as exc:
        raise HilError(f"the HIL harness needs the plant emulator package: {exc}") from None

    prob = problem if isinstance(problem, ProblemConfig) else load_problem_config(problem)
    rcfg = runtime if isinstance(runtime, RuntimeConfig) else load_runtime_config(runtime)
    if controller is not None:
        rcfg = rcfg.replace(controller__name=controller)
    prof = profile if isinstance(profile, ReferenceProfile) else load_profile(profile)
    sim_duration = prof.duration if duration is None else float(duration)
    if not sim_duration > 0:
        raise HilError(f"duration must be > 0 s, got {sim_duration}")
    try:
        params = ClutchParams.from_mapping(prob.plant)
        ncfg = _node_config(node_config, seed, noise, faults)
    except (ParameterError, PlantEmulatorError) as exc:
        raise HilError(f"plant emulator: {exc}") from None
    ctrl = create_controller(rcfg.controller, prob, tree)

    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise HilError(f"{out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    if Path(bus_log).name != bus_log or not Path(bus_log).suffix:
        raise HilError(f"bus log {bus_log!r}: give a plain file name with a suffix (.blf, .asc, .log)")
    files = {"cycles": out / "cycles.csv", "truth": out / "truth.csv", "bus_log": out / bus_log,
             "metrics": out / "metrics.json", "summary": out / "summary.json"}
    factory = bus_factory or virtual_bus_factory()
    # lockstep over a real bus (delivery is asynchronous): wait for each sample's frames
    delivery_wait = 0.0 if bus_factory is None else float(lockstep_wait)
    stats: dict[str, Any] = {}
    interrupted = False

    with contextlib.ExitStack() as stack:
        def open_bus(role: str) -> can.BusABC:
            try:
                bus = factory()
            except (can.CanError, OSError, ValueError, ImportError) as exc:
                raise HilError(f"cannot open the {role} bus: {type(exc).__name__}: {exc}") from None
            stack.callback(bus.shutdown)
            return bus

        plant_bus, ctrl_bus, tcu_bus = open_bus("plant"), open_bus("controller"), open_bus("TCU")
        recorder = stack.enter_context(Recorder(files["truth"], flush_every=200))
        try:
            logger = can.Logger(str(files["bus_log"]))
        except (ValueError, OSError) as exc:
            raise HilError(f"{files['bus_log']}: cannot open the bus log: {exc}") from None
        stack.callback(logger.stop)
        node = pnode.PlantNode(plant_bus, params, ncfg, recorder=recorder, bus_log=logger)
        if abs(node.sample_time - prob.Ts) > 1e-12:
            raise HilError(f"plant sample time {node.sample_time} s differs from [problem] Ts {prob.Ts} s")
        cycle_log = CycleLog(files["cycles"], rcfg.log.max_bytes, rcfg.log.backups, rcfg.log.flush_every)
        loop = ControlLoop(ctrl_bus, ctrl, prob, rcfg, cycle_log=cycle_log,
                           velocity_from_truth=(velocity == "truth"),
                           deadline_check=(clock == "realtime"))
        stack.callback(loop.close)
        player = ReferencePlayer(tcu_bus, prof)
        n = int(round(sim_duration / prob.Ts))
        wall0 = time.perf_counter()
        try:
            if clock == "lockstep":
                grace = rcfg.loop.trigger_grace * prob.Ts
                stack.enter_context(loop.gc)
                player.publish(0.0)
                node.start()
                k = 0
                valve_id = dbc.message("ValveCommand").frame_id
                while True:
                    t = node.t
                    t_cycle = t
                    if loop.service(t, wait=delivery_wait) is None:
                        t_cycle = t + grace
                        loop.service(t_cycle)
                    got_valve = False
                    end = time.perf_counter() + delivery_wait
                    while True:
                        timeout = 0.0 if got_valve else max(0.0, end - time.perf_counter())
                        msg = plant_bus.recv(timeout=timeout)
                        if msg is None:
                            break
                        got_valve |= msg.arbitration_id == valve_id
                        node.handle_message(msg, arrival_time=t_cycle)
                    if k >= n or (stop_event is not None and stop_event.is_set()):
                        break
                    player.publish(t + prob.Ts)
                    node.step_sample()
                    k += 1
                    loop.gc.idle()
                stats["clock"] = {"clock": "lockstep", "samples": k, "sim_time": node.t}
            else:
                rt_clock = RealtimeClock()
                _warm_up_plant(params)
                if rcfg.rt.enabled:  # before the threads start, so they inherit the policy
                    from .rt import apply_rt

                    apply_rt(rcfg.rt)
                stack.enter_context(loop.gc)  # collect + freeze now, not when the plant already runs
                stack.callback(sys.setswitchinterval, sys.getswitchinterval())
                sys.setswitchinterval(SWITCH_INTERVAL)
                result: dict[str, Any] = {}

                def plant_main() -> None:
                    try:
                        result["stats"] = rt_clock.run(node, sim_duration)
                    except Exception as exc:  # pragma: no cover - reported below
                        result["error"] = exc
                    finally:
                        loop.stop()

                if stop_event is not None:
                    def watch() -> None:
                        stop_event.wait()
                        loop.stop()
                    threading.Thread(target=watch, daemon=True).start()
                plant_thread = threading.Thread(target=plant_main, name="qempc-plant", daemon=True)
                player.start(sim_duration + 0.5)
                plant_thread.start()
                try:
                    loop.run(duration=sim_duration + 1.0)
                finally:
                    rt_clock.stop()
                    player.stop()
                    plant_thread.join(5.0)
                if "error" in result:
                    raise HilError(f"plant emulator failed: {result['error']}")
                st = result.get("stats")
                stats["clock"] = st.as_dict() if st is not None else {"clock": "realtime"}
                interrupted = bool(st is None or st.stopped) and loop.counters.cycles < n
        except KeyboardInterrupt:
            interrupted = True
        loop.close()
        stats["wall_time_s"] = time.perf_counter() - wall0
        stats["node"] = node.summary()
        stats["loop"] = loop.summary()
        stats["player"] = {"sent": player.sent, "send_errors": player.send_errors}
    # every bus, log and recording is closed and flushed here

    cycles = load_cycle_record(files["cycles"])
    truth = load_truth(files["truth"])
    metrics = compute_metrics(cycles, truth, ts=prob.Ts, y_min=prob.y_min, y_max=prob.y_max)
    metrics.update({"profile": prof.name, "clock": clock, "controller": rcfg.controller.name,
                    "velocity_source": velocity})
    write_metrics(metrics, files["metrics"])
    summary = {"profile": prof.as_dict(), "controller": ctrl.describe(), "clock": clock,
               "interrupted": interrupted, **stats,
               "files": {k: str(v) for k, v in files.items()}}
    files["summary"].write_text(json.dumps(_jsonable(summary), indent=2, sort_keys=True) + "\n")
    if plot:
        try:
            from .plots import plot_figure2, plot_velocity

            files["plot"] = plot_figure2(cycles, out / "figure2.png", truth=truth, y_max=prob.y_max,
                                         title=f"{prof.name} ({clock}, {rcfg.controller.name})")
            if metrics.get("velocity_estimate_samples"):
                files["velocity_plot"] = plot_velocity(cycles, out / "velocity.png",
                                                       title=f"velocity estimate, {prof.name}")
        except ImportError as exc:
            log.warning("no plot (matplotlib missing: %s)", exc)
    return HilResult(out_dir=out, metrics=metrics, summary=summary, files=files)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    return str(obj)



#: Colours of Figure 2 of the paper: explicit red, exact blue (reference black).
COLOURS = {"explicit": "r", "exact": "b", "relay": "g", "minlp": "m"}


def compare_controllers(tree: Optional[str | os.PathLike], profile: str | os.PathLike | ReferenceProfile,
                        controllers: Sequence[str], *, out_dir: str | os.PathLike, plot: bool = True,
                        **kwargs: Any) -> dict:
    """Run :func:`run_hil` once per controller (same profile, plant, seed) into
    ``out_dir/<name>``; write ``compare.json`` and an overlaid Figure 2
    (``figure2.png``: explicit red, exact blue, reference black, as in the paper)."""
    from .cyclelog import load_cycle_record
    from .metrics import load_truth, write_metrics

    if not controllers:
        raise HilError("compare needs at least one controller name")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results: dict[str, HilResult] = {}
    for name in controllers:
        results[name] = run_hil(tree, profile, out_dir=out / name, controller=name, plot=plot, **kwargs)
    table = {name: res.metrics for name, res in results.items()}
    write_metrics(table, out / "compare.json")
    files = {"compare": out / "compare.json"}
    if plot:
        try:
            from .plots import plot_figure2_compare

            runs = {name: (load_cycle_record(res.files["cycles"]), load_truth(res.files["truth"]))
                    for name, res in results.items()}
            first = next(iter(results.values()))
            files["plot"] = plot_figure2_compare(
                runs, out / "figure2.png", colours=COLOURS,
                title=f"{first.metrics['profile']} ({first.metrics['clock']})")
        except ImportError as exc:
            log.warning("no plot (matplotlib missing: %s)", exc)
    return {"metrics": table, "files": files, "results": results}
