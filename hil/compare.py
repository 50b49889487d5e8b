"""The one comparison pipeline: several controllers on the same plant and reference.

Every controller (``explicit`` tree, ``exact`` online NMPC, ``relay``,
``minlp``, or any registered name / ``module:Class``) is run through the same
bench, :func:`hil.run.run_hil` with the lockstep clock: the same runtime
loop, CAN contract (virtual bus), full 5th-order plant emulator, sensor-noise
seed and reference player. Deterministic and faster than real time. Then each
run is evaluated from its recorded data (:mod:`hil.evaluation`) and compared.

Output directory::

    DIR/<controller>/            one run directory per controller (cycles.csv, truth.csv, ...)
    DIR/<controller>@truth/      the same with velocity from PlantTruth (--velocity truth|both)
    DIR/comparison.json          {controller: metrics}, see below
    DIR/comparison.md            the Markdown tables (:mod:`hil.report`)
    DIR/comparison.png           paper Figure 2: valve flow w_v(p_A, u) and position y vs time

``comparison.json`` is an object keyed by controller name. Each entry holds the
metrics of :func:`hil.evaluation.evaluate_run` of the run with the
estimator's velocity (the deployed case; with ``--velocity truth`` only: the
truth run) - ``closed_loop_cost`` is the closed-loop sum of (28) -, plus:

- ``first_move_vs_exact``: :func:`hil.evaluation.first_move_difference` of the
  run's recorded states against the exact solver (:mod:`hil.exact`; for
  ``exact`` itself this is a consistency check and must be 0);
- ``open_loop_suboptimality`` (tree controllers): J(K_leaf, x~_k) - V*(x~_k)
  of the leaf sequence at the recorded states (mean, p99, max; relative mean);
- ``gap_vs_exact`` (every controller but ``exact`` when exact was run):
  :func:`hil.evaluation.gap` of the two runs (closed-loop cost, RMS, IAE,
  air, switches: difference and relative difference) and
  ``decision_diff_between_runs`` (commands differing cycle by cycle; the runs'
  states diverge, so this mixes approximation and trajectory difference);
- ``velocity_truth`` (``--velocity both``): the same metrics for the run with
  the plant's true velocity, and its own ``gap_vs_exact`` - the estimator's
  share of the gap is the difference between the two;
- ``run_dir``, ``profile``, ``velocity_source``, ``describe`` (the controller's).
"""
from __future__ import annotations

import dataclasses
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence

import qempc.paths
from plant_emulator.params import ClutchParams
from plant_emulator.physics import valve_flow
from runtime.config import ProblemConfig, RuntimeConfig, load_problem_config, load_runtime_config
from runtime.jsonsafe import jsonable, write_json

from .errors import ConfigError
from .evaluation import decision_difference, evaluate_run, first_move_difference, run_rows, states
from .evaluation import gap as metric_gap
from .exact import ExactReference, exact_reference
from .profiles import ReferenceProfile, resolve_profile
from .recorder import load_run
from .report import write_markdown
from .rig import RunOptions
from .run import run_hil

__all__ = ["run_compare", "parse_options", "VELOCITY_CHOICES"]

log = logging.getLogger(__name__)

#: ``--velocity`` of the comparison: the run modes of :data:`hil.rig.VELOCITY_SOURCES`, or both.
VELOCITY_CHOICES = ("estimator", "truth", "both")


def plant_flow(plant: Mapping[str, Any]) -> Callable[[float, int], float]:
    """``flow(p_A, u)`` = the plant emulator's valve flow w_v (22)-(24) with the ``[plant]`` table."""
    prm = ClutchParams.from_mapping(plant).as_array()
    return lambda p_a, u: float(valve_flow(float(p_a), int(u), prm))


def parse_options(items: Sequence[str]) -> dict[str, dict]:
    """``NAME.KEY=VALUE`` (VALUE as JSON, else a string) -> {NAME: {KEY: VALUE}}."""
    out: dict[str, dict] = {}
    for item in items:
        key, sep, value = item.partition("=")
        name, dot, opt = key.partition(".")
        if not sep or not dot or not name or not opt:
            raise ConfigError(f"--option {item!r}: expected CONTROLLER.KEY=VALUE, e.g. relay.t_lead=0.02")
        try:
            parsed = json.loads(value)
        except json.JSONDecodeError:
            parsed = value
        out.setdefault(name, {})[opt] = parsed
    return out


@dataclass
class _Plan:
    """What every run of a comparison shares."""

    names: list[str]
    variants: list[str]
    profile: ReferenceProfile
    problem: ProblemConfig
    runtime: RuntimeConfig
    tree: Path
    out: Path
    exact: Optional[ExactReference]


def _with_options(rcfg: RuntimeConfig, controller_options: Optional[Mapping[str, Mapping[str, Any]]]
                  ) -> RuntimeConfig:
    if not controller_options:
        return rcfg
    opts = {k: dict(v) for k, v in rcfg.controller.options.items()}
    for k, v in controller_options.items():
        opts.setdefault(k, {}).update(v)
    return rcfg.replace(controller=dataclasses.replace(rcfg.controller, options=opts))


def _plan(profile: Any, controllers: Sequence[str], out_dir: Any, tree: Any, problem: Any, runtime: Any,
          seed: Optional[int], velocity: str, controller_options: Any, with_exact: bool) -> _Plan:
    if velocity not in VELOCITY_CHOICES:
        raise ConfigError(f"velocity must be one of {', '.join(VELOCITY_CHOICES)}, got {velocity!r}")
    names = [c.strip() for c in controllers if c.strip()]
    if not names:
        raise ConfigError("no controllers given")
    if len(set(names)) != len(names):
        raise ConfigError(f"controllers given twice: {names}")
    prof = resolve_profile(profile, seed, None)
    prob = problem if isinstance(problem, ProblemConfig) else load_problem_config(problem)
    rcfg = runtime if isinstance(runtime, RuntimeConfig) else load_runtime_config(runtime)
    tree_path = Path(tree) if tree is not None else qempc.paths.tree()
    if "explicit" in names and not tree_path.exists():
        raise ConfigError(f"{tree_path}: tree artifact not found (the explicit controller needs one; "
                          "build it with qempc-partition build or pass --tree)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    variants = {"estimator": ["estimator"], "truth": ["truth"], "both": ["estimator", "truth"]}[velocity]
    return _Plan(names, variants, prof, prob, _with_options(rcfg, controller_options), tree_path, out,
                 exact_reference(prob) if with_exact else None)


def _run_one(plan: _Plan, name: str, velocity: str, flow: Callable, *, duration: Optional[float],
             noise: bool, plant_seed: int) -> dict[str, Any]:
    """One lockstep run of one controller, evaluated: ``{metrics, cycles, truth}``."""
    prob, rcfg = plan.problem, plan.runtime
    run_dir = plan.out / (name if velocity == "estimator" else f"{name}@truth")
    t0 = time.perf_counter()
    res = run_hil(RunOptions(tree=plan.tree if name == "explicit" else None, profile=plan.profile,
                             out_dir=run_dir, clock="lockstep", problem=prob, runtime=rcfg, controller=name,
                             seed=plant_seed, noise=noise, duration=duration, velocity=velocity, plot=False))
    wall = time.perf_counter() - t0
    cycles, truth = load_run(run_dir)
    ev = evaluate_run(cycles, truth, flow=flow, plant=prob.plant, ts=prob.Ts,
                      Q=float(prob.problem.get("Q", 1.0)), R=float(prob.problem.get("R", 0.1)),
                      y_min=prob.y_min, y_max=prob.y_max, controller=name)
    ev.update({"run_dir": str(run_dir), "profile": plan.profile.name, "velocity_source": velocity,
               "describe": res.summary.get("controller"), "run_wall_time_s": wall,
               "runtime_config": rcfg.source,
               "runtime_actions": {"infeasible": rcfg.controller.infeasible,
                                   "out_of_domain": rcfg.controller.out_of_domain}})
    if plan.exact is not None:
        rows = run_rows(cycles)
        X = states(cycles, rows)
        u0, V = plan.exact.first_moves(X)
        ev["first_move_vs_exact"] = first_move_difference(cycles, u0, rows)
        if name == "explicit":
            ev["open_loop_suboptimality"] = plan.exact.open_loop_suboptimality(plan.tree, cycles, rows, X, V)
    log.info("compare: %s (%s velocity) done in %.1f s: J_cl = %.4g", name, velocity, wall,
             ev["closed_loop_cost"])
    return {"metrics": ev, "cycles": cycles, "truth": truth}


def _assemble(plan: _Plan, runs: Mapping[tuple[str, str], dict]) -> dict[str, Any]:
    """``comparison.json``: each controller's primary run with its gaps to exact's run."""
    primary = plan.variants[0]
    comparison: dict[str, Any] = {}
    for name in plan.names:
        entry = dict(runs[(name, primary)]["metrics"])
        for vs in plan.variants:
            ref = runs.get(("exact", vs))
            if ref is None or name == "exact":
                continue
            g = metric_gap(runs[(name, vs)]["metrics"], ref["metrics"])
            g["decision_diff_between_runs"] = decision_difference(runs[(name, vs)]["cycles"], ref["cycles"])
            if vs == primary:
                entry["gap_vs_exact"] = g
            else:
                runs[(name, vs)]["metrics"]["gap_vs_exact"] = g
        if len(plan.variants) == 2:
            entry["velocity_truth"] = runs[(name, "truth")]["metrics"]
        comparison[name] = entry
    return jsonable(comparison)


def run_compare(profile: str | ReferenceProfile = "clutch-typical",
                controllers: Sequence[str] = ("explicit", "exact", "relay"), *,
                out_dir: str | Path, tree: str | Path | None = None,
                problem: ProblemConfig | str | Path | None = None, runtime: Any = None,
                seed: Optional[int] = None, velocity: str = "estimator",
                duration: Optional[float] = None, noise: bool = True, plant_seed: int = 0,
                controller_options: Optional[Mapping[str, Mapping[str, Any]]] = None,
                gap: bool = True, plot: bool = True) -> dict[str, Any]:
    """Run every controller on the same plant and profile; write and return the comparison.

    :param profile: built-in name, file, ``random`` (uses ``seed``), ``random:N`` or a profile.
    :param controllers: registry names (``explicit`` needs ``tree``, default ``trees/clutch.npz``).
    :param problem: problem config or its path (default ``configs/clutch.toml``).
    :param runtime: runtime config or its path (None: built-in defaults).
    :param velocity: ``estimator`` (deployed), ``truth`` (PlantTruth velocity) or ``both``.
    :param plant_seed: seed of the plant's sensor noise (the same for every controller).
    :param controller_options: ``{name: {option: value}}`` (``[controller.<name>]`` tables).
    :param gap: compare against the exact solver at the recorded states (needs partition_tools).
    Returns the ``comparison.json`` dictionary.
    """
    plan = _plan(profile, controllers, out_dir, tree, problem, runtime, seed, velocity, controller_options, gap)
    flow = plant_flow(plan.problem.plant)
    runs = {(name, vs): _run_one(plan, name, vs, flow, duration=duration, noise=noise, plant_seed=plant_seed)
            for name in plan.names for vs in plan.variants}
    comparison = _assemble(plan, runs)
    write_json(plan.out / "comparison.json", comparison)
    write_markdown(comparison, plan.out / "comparison.md", profile=plan.profile)
    if plot:
        _plot(plan, runs)
    return comparison


def _plot(plan: _Plan, runs: Mapping[tuple[str, str], dict]) -> None:
    primary = plan.variants[0]
    try:
        from .plots import plot_comparison

        plot_comparison({n: runs[(n, primary)] for n in plan.names}, plan.out / "comparison.png",
                        y_max=plan.problem.y_max,
                        title=f"{plan.profile.name}: {', '.join(plan.names)} ({primary} velocity)")
    except ImportError as exc:
        log.warning("no comparison figure (matplotlib missing: %s)", exc)
