"""The bench for a problem of your own: its plant, the contract-driven runtime and a host on one bus.

:func:`run_contract_hil` is ``qempc-hil run --contract``: for each noise seed, the problem's plant
model (:attr:`partition_tools.problem.Problem.plant_model`, or its design model) runs in a
:class:`plant_emulator.signal_node.SignalPlantNode` behind the contract (sensor frames at their
cycle times, commands in, noise, faults), the runtime's :class:`runtime.signal_loop.SignalLoop`
controls it with the tree over the same contract, and a :class:`hil.player.ReferencePlayer` sends
the contract's reference signal from the profile (the host). The clocks are the clutch bench's
(:mod:`hil.drivers`: lockstep, deterministic, or real time).

Per seed the run directory ``seed<N>/`` holds ``cycles.csv`` (the runtime's record,
:func:`runtime.signal_loop.columns`), ``truth.csv`` (the plant's state at every sample), the bus
log ``bus.blf`` and ``summary.json``; the metrics are the offline simulator's
(:func:`partition_tools.simulate.record_metrics`: the problem's closed-loop cost on the true
state, constraint violations, input switches, tracking RMS), computed from ``truth.csv`` alone.
``metrics.json`` has them per seed with mean, min and max; ``tracking.png`` is the Figure-2-style
plot of the first seed with the problem's names and units.
"""
from __future__ import annotations

import json
import logging
import os
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence

import can
import numpy as np

from dbc.codec import FrameEncoder
from dbc.contract import Contract, load_contract
from dbc.secoc import KeyRing
from partition_tools.problems import load_problem
from partition_tools.simulate import (Reference, SeedRuns, SimulationResult, check_tree, initial_state,
                                      record_metrics, sample_cost)
from plant_emulator.recorder import Recorder, load_recording
from plant_emulator.signal_node import SignalPlantNode, truth_columns
from qempc.logfiles import BusLog, LogClock, bus_echoes, load_csv_record
from runtime.config import RuntimeConfig, load_runtime_config
from runtime.controllers import ExplicitController
from runtime.cyclelog import CycleLog
from runtime.jsonsafe import write_json
from runtime.signal_loop import INTEGER_COLUMNS, SignalLoop, columns, problem_facts

from .drivers import driver
from .errors import HilConfigError
from .player import ReferencePlayer
from .rig import CLOCKS, BenchRig

__all__ = ["ContractRunOptions", "ContractRig", "run_contract_hil"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ContractRunOptions:
    """One bench run of a problem of your own (the options of ``qempc-hil run --contract``).

    :param contract: the contract table; ``config``: the problem file; ``tree``: its tree.
    :param profile: the reference (:meth:`partition_tools.simulate.Reference.parse`: ``step:...``,
        ``ramp:...``, ``const:R`` or a CSV).
    :param duration: seconds; ``clock``: ``lockstep`` or ``realtime``.
    :param seeds: plant noise seeds (one run each); ``noise``: state name -> std (SI) of the sensor
        signal that measures it (``[plant]`` of the contract).
    :param s0: initial design state (default: the problem's, the centre of its box).
    :param faults: faults on the plant's sensor frames (mappings of
        :class:`plant_emulator.faults.InjectedFault` fields).
    :param bus_factory: one bus per node (default: a new python-can virtual channel per seed).
    :param key_file: SecOC key file of the session for the contract's DBC (``qempc-runtime keygen
        --contract``), or its keys; None: no authentication. With keys every authenticated message
        goes out as its secured CAN FD frame, from every node.
    """

    contract: str | os.PathLike
    config: str | os.PathLike
    tree: str | os.PathLike
    profile: str
    duration: float
    out_dir: str | os.PathLike = "out/hil-contract"
    clock: str = "lockstep"
    seeds: tuple[int, ...] = (0,)
    noise: Mapping[str, float] = field(default_factory=dict)
    s0: Optional[Sequence[float]] = None
    faults: Sequence[Any] = ()
    runtime: RuntimeConfig | str | os.PathLike | None = None
    bus_factory: Optional[Callable[[], can.BusABC]] = None
    plot: bool = True
    lockstep_wait: float = 2.0
    key_file: Optional[str | os.PathLike | KeyRing] = None


class _Profile:
    """A :class:`partition_tools.simulate.Reference` as the player's profile (``value(t)``)."""

    def __init__(self, reference: Reference) -> None:
        self.value = reference


@dataclass(frozen=True)
class _Setup:
    duration: float
    runtime: RuntimeConfig
    ts: float

    @property
    def samples(self) -> int:
        return int(round(self.duration / self.ts))


class ContractRig(BenchRig):
    """Plant node, contract loop and host of one seed on their buses (the drivers' rig)."""

    def __init__(self, problem: Any, contract: Contract, tree: Any, opts: ContractRunOptions, seed: int,
                 out: Path, runtime: RuntimeConfig, realtime: bool) -> None:
        facts = problem_facts(tree)
        super().__init__(opts.bus_factory, opts.lockstep_wait,
                         contract.db.get_message_by_name(contract.command.message).frame_id)
        self.setup = _Setup(float(opts.duration), runtime, facts.ts)
        try:
            self._build(problem, contract, tree, facts, opts, seed, out, runtime, realtime)
        except BaseException:
            self._stack.close()
            raise

    def _build(self, problem: Any, contract: Contract, tree: Any, facts: Any, opts: ContractRunOptions,
               seed: int, out: Path, runtime: RuntimeConfig, realtime: bool) -> None:
        plant_bus, ctrl_bus, host_bus = (self._open_bus(r) for r in ("plant", "controller", "host"))
        plant = self.plant = _plant(problem)
        lc = runtime.log
        self.truth = Recorder(out / "truth.csv", columns=truth_columns(plant.state_names),
                              max_bytes=lc.max_bytes, backups=lc.backups, flush_every=lc.flush_every)
        self._stack.callback(self.truth.close)
        self.bus_log = BusLog(out / "bus.blf", max_bytes=lc.max_bytes, backups=lc.backups,
                              flush_interval=lc.flush_every * facts.ts, clock=LogClock(),
                              timestamps="now" if realtime else "offset", echoes=bus_echoes(plant_bus))
        self._stack.callback(self.bus_log.stop)
        noise = _signal_noise(contract, opts.noise)
        s0 = opts.s0 if opts.s0 is not None else _default_s0(problem)
        keys = opts.key_file if opts.key_file is None or isinstance(opts.key_file, KeyRing) \
            else KeyRing.from_file(opts.key_file, contract.db)
        self.node = SignalPlantNode(plant_bus, contract, plant, problem.state_names, s0, noise=noise, seed=seed,
                                    faults=tuple(opts.faults), recorder=self.truth, bus_log=self.bus_log, keys=keys)
        self.cycle_log = CycleLog(out / "cycles.csv", lc.max_bytes, lc.backups, lc.flush_every,
                                  columns=columns(facts.param_names), integer=INTEGER_COLUMNS)
        self.loop = SignalLoop(ctrl_bus, ExplicitController(tree), contract, facts, runtime,
                               cycle_log=self.cycle_log, deadline_check=realtime, keys=keys)
        self._stack.callback(self.loop.close)
        ref = contract.reference
        self.player = ReferencePlayer(host_bus, _Profile(Reference.parse(opts.profile)),
                                      FrameEncoder(contract.db, keys=keys),
                                      preview_horizon=None, message=ref.message, signal=ref.signal)

    def summary(self) -> dict[str, Any]:
        return {"node": self.node.summary(), "loop": self.loop.summary(),
                "player": {"sent": self.player.sent, "send_errors": self.player.send_errors}}


def _plant(problem: Any) -> Any:
    """The plant the node runs: the problem's plant model (the design model steps only whole
    samples, the node also integrates between them)."""
    if problem.plant_model is None:
        raise HilConfigError(f"problem {problem.name!r} has no plant model: give its module a plant hook "
                             "(make_problem(..., plant_model=...), examples/dc_motor/dc_motor.py `plant`)")
    return problem.plant_model


def _signal_noise(contract: Contract, noise: Mapping[str, float]) -> dict[str, float]:
    """State name -> std, as ``"Msg.Sig"`` -> std of the signals that measure the state."""
    out = {}
    for state, std in noise.items():
        refs = [str(ref) for ref, s in contract.plant.items() if s == state]
        if not refs:
            raise HilConfigError(f"noise {state}={std}: no sensor signal of {contract.path} measures "
                                 f"{state!r} ([plant] maps {', '.join(sorted(set(contract.plant.values())))})")
        out.update(dict.fromkeys(refs, float(std)))
    return out


def _default_s0(problem: Any) -> list[float]:
    return initial_state(problem, 0.5 * (problem.box_lo + problem.box_hi)).tolist()


def _result(problem: Any, plant: Any, reference: Reference, out: Path, seed: int,
            cycles: Mapping[str, np.ndarray], duration: float) -> SimulationResult:
    """The run as the simulator's result, from ``truth.csv`` (state, applied level; the samples before
    ``duration``) and the record (x~, leaf, feasibility of the cycle at or before each sample; a
    cycle without a decision, e.g. failsafe, is no infeasible decision)."""
    truth = load_recording(out / "truth.csv")
    keep = np.asarray(truth["t"], dtype=float) < duration - 1e-9   # the samples k = 0 .. n - 1, as simulate
    t = np.asarray(truth["t"], dtype=float)[keep]
    x = np.column_stack([np.asarray(truth[n])[keep] for n in plant.state_names])
    u = np.asarray(truth["u_applied"], dtype=np.int64)[keep]
    s = np.array([plant.measure(row) for row in x], dtype=float)
    yc = [sample_cost(problem, s[k], float(t[k]), reference, int(u[k])) for k in range(t.size)]
    y, cost = np.array([v[0] for v in yc]), np.array([v[1] for v in yc])
    r = np.array([float(reference(tk)) for tk in t])
    idx = np.clip(np.searchsorted(cycles["t"], t + 1e-9, side="right") - 1, 0, max(0, cycles["t"].size - 1))
    leaf = np.asarray(cycles["leaf"], dtype=np.int64)[idx] if cycles["t"].size else -np.ones(t.size, np.int64)
    feasible = (np.asarray(cycles["feasible"], dtype=bool)[idx] | (leaf < 0)) if cycles["t"].size \
        else np.ones(t.size, bool)
    xt = np.column_stack([cycles[f"x_{n}"][idx] for n in problem.param_names]) if cycles["t"].size \
        else np.full((t.size, problem.n_params), np.nan)
    fell_back = np.zeros(t.size, dtype=bool)
    return SimulationResult(problem=problem.name, controller="explicit (CAN)", seed=seed, model="plant", Ts=problem.Ts,
                            state_names=tuple(problem.state_names), param_names=tuple(problem.param_names),
                            plant_names=tuple(plant.state_names), t=t, r=r, y=y, s=s, s_meas=s, xt=xt, u=u,
                            cost=cost, feasible=feasible, leaf=leaf, x_plant=x,
                            metrics=record_metrics(problem, r, y, u, cost, feasible, fell_back))


def run_contract_hil(opts: ContractRunOptions, stop_event: Optional[threading.Event] = None) -> dict[str, Any]:
    """Run every seed; write the per-seed files, ``metrics.json`` and ``tracking.png``; the report.

    :raises HilConfigError: a bad clock, duration, noise name or profile.
    :raises dbc.errors.ContractTableError: the contract is bad or does not serve the tree's problem
        or the plant.
    :raises runtime.errors.ArtifactError: the tree cannot be read or is of another problem.
    """
    if opts.clock not in CLOCKS:
        raise HilConfigError(f"clock must be one of {', '.join(CLOCKS)}, got {opts.clock!r}")
    if not opts.duration > 0:
        raise HilConfigError(f"duration must be > 0 s, got {opts.duration}")
    problem = load_problem(opts.config)
    contract = load_contract(opts.contract)
    tree = check_tree(problem, opts.tree)
    facts = problem_facts(tree)
    contract.check_problem(facts.name, facts.param_names, facts.param_units, facts.levels)
    contract.check_plant(problem.state_names)
    reference = Reference.parse(opts.profile)
    runtime = opts.runtime if isinstance(opts.runtime, RuntimeConfig) else load_runtime_config(opts.runtime)
    out = Path(opts.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results, summaries = [], {}
    for seed in opts.seeds:
        run_dir = out / f"seed{seed}"
        run_dir.mkdir(parents=True, exist_ok=True)
        with ContractRig(problem, contract, tree, opts, seed, run_dir, runtime, opts.clock == "realtime") as rig:
            clock = driver(opts.clock).run(rig, stop_event)
            rig.close()
            interrupted = bool(clock.get("stopped")) and rig.loop.counters.cycles < rig.setup.samples
            summary = {"clock": clock, "interrupted": interrupted, **rig.summary()}
            plant = rig.plant
        write_json(run_dir / "summary.json", summary)
        results.append(_result(problem, plant, reference, run_dir, seed,
                               load_csv_record(run_dir / "cycles.csv", "cycle record"), float(opts.duration)))
        summaries[seed] = summary
        if stop_event is not None and stop_event.is_set():
            break
    runs = SeedRuns.of(results)
    report = {"problem": problem.name, "contract": str(opts.contract), "tree": str(opts.tree),
              "profile": opts.profile, "duration_s": float(opts.duration), "clock": opts.clock,
              "noise_std": dict(opts.noise), "metrics": runs.as_dict(),
              "interrupted": any(v["interrupted"] for v in summaries.values()),
              "failsafe_cycles": {s: v["loop"]["counters"]["failsafe_cycles"] for s, v in summaries.items()},
              "deadline_misses": {s: v["loop"]["counters"]["deadline_misses"] for s, v in summaries.items()},
              "rejections": {s: v["loop"]["rejections"] for s, v in summaries.items()}}
    (out / "metrics.json").write_text(json.dumps(report, indent=2, sort_keys=True, default=float) + "\n")
    if opts.plot:
        try:
            from partition_tools.simulate_plot import plot_simulation
            report["figure"] = str(plot_simulation({"explicit (CAN)": results[0]}, problem, out / "tracking.png",
                                                   title=f"{problem.name} over CAN ({opts.clock}), seed "
                                                         f"{results[0].seed}"))
        except ImportError:
            log.warning("no plot: matplotlib is part of the tools extra")
    return report
