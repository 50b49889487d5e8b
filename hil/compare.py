"""The one comparison pipeline: several controllers on the same plant and reference, several noise seeds.

Every controller (``explicit`` tree, ``exact`` online NMPC, ``relay``,
``minlp``, or any registered name / ``module:Class``) is run through the same
bench, :func:`hil.run.run_hil` with the lockstep clock: the same runtime
loop (domain rules, valve-delay compensation: ``[controller]``,
``[predictor]`` of the runtime config), CAN contract (virtual bus), full
5th-order plant emulator and reference player - once per plant sensor-noise
seed (``noise_seeds``: seeds 0..N-1, default 5; or an explicit
``plant_seeds`` list), every controller on every seed. Deterministic and
faster than real time. Then each run is evaluated from its recorded data
(:mod:`hil.evaluation`), and the runs of a controller are aggregated over the
seeds: one seed is one sample of the sensor noise, and a single seed can be
any controller's lucky one.

Output directory::

    DIR/<controller>/seed<S>/        one run directory per controller and seed (cycles.csv, truth.csv, ...)
    DIR/<controller>@truth/seed<S>/  the same with velocity from PlantTruth (--velocity truth|both)
    DIR/comparison.json              {controller: metrics}, see below
    DIR/comparison.md                the Markdown tables, mean [min, max] over the seeds (:mod:`hil.report`)
    DIR/comparison.png               paper Figure 2 of the first seed's runs: valve flow and position vs time

``comparison.json`` is an object keyed by controller name. Each entry
aggregates the metrics of :func:`hil.evaluation.evaluate_run` of that
controller's runs with the estimator's velocity (the deployed case; with
``--velocity truth`` only: the truth runs) over the seeds:

- ``closed_loop_cost`` (the closed-loop sum of (28); the **mean** over the
  seeds), ``closed_loop_cost_min`` / ``_max``; the same for
  ``closed_loop_cost_after_startup`` (cycles with t >= 0.1 s only),
  ``valve_switches`` and ``supply_air_g``;
- every other number of :func:`~hil.evaluation.evaluate_run` is the mean over
  the seeds, except the counts (:data:`SUM_KEYS`: ``constraint_violations``,
  ``out_of_domain_cycles``, ...: **summed** over the seeds), the extremes
  (:data:`MAX_KEYS` / :data:`MIN_KEYS`, e.g. ``max_position_m``: the largest
  of any seed) and the timing percentiles (``compute_time_us``, ...: of the
  pooled cycles of all seeds); ``steps`` (per reference move) is the first
  seed's;
- ``seeds``: the seeds used; ``per_seed``: a list with each seed's own full
  metrics (and ``seed``, ``run_dir``, its ``gap_vs_exact``);
- ``first_move_vs_exact``: :func:`hil.evaluation.first_move_difference` of the
  runs' recorded states (the state the controller was given: predicted over
  the valve delay where the loop compensated it) against the exact solver
  (:mod:`hil.exact`), counts summed over the seeds (for ``exact`` itself this
  is a consistency check and must be 0);
- ``open_loop_suboptimality`` (controllers that need a tree,
  :attr:`runtime.controllers.Controller.requires_tree`): J(K_leaf, x~_k) - V*(x~_k)
  of the leaf sequence at the recorded states (pooled over the seeds);
- ``gap_vs_exact`` (every controller but ``exact`` when exact was run):
  :func:`hil.evaluation.gap` of the seed means (closed-loop cost, after
  start-up, RMS, IAE, air, switches: difference and relative difference),
  ``closed_loop_cost_rel_per_seed`` (the same seed's exact run as reference)
  and ``decision_diff_between_runs`` (commands differing cycle by cycle, mean
  over the seeds; the runs' states diverge, so this mixes approximation and
  trajectory difference);
- ``velocity_truth`` (``--velocity both``): the same aggregate for the runs
  with the plant's true velocity, with its own ``gap_vs_exact`` - the
  estimator's share of the gap is the difference between the two;
- ``profile``, ``velocity_source``, ``describe`` (the controller's),
  ``runtime_config``, ``runtime_actions``, ``delay_compensation``.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import numpy as np

import qempc.paths
from partition_tools.problem import Problem
from partition_tools.problems import problem_of
from runtime.config import ProblemConfig, RuntimeConfig, load_problem_config, load_runtime_config
from runtime.controllers import controller_class
from runtime.jsonsafe import jsonable, write_json
from runtime.stats import percentiles

from .errors import HilConfigError
from .evaluation import decision_difference, evaluate_run, first_move_difference, run_rows, states
from .evaluation import gap as metric_gap
from .exact import ExactReference
from .profiles import ReferenceProfile, resolve_profile
from .recorder import load_run
from .report import DEFAULT_NOISE_SEEDS, write_markdown
from .rig import RunOptions
from .run import run_hil

__all__ = ["run_compare", "parse_options", "parse_seeds", "resolve_seeds", "aggregate_runs",
           "VELOCITY_CHOICES", "DEFAULT_NOISE_SEEDS", "SUM_KEYS", "MAX_KEYS", "MIN_KEYS", "SPREAD_KEYS",
           "GAP_KEYS"]

log = logging.getLogger(__name__)

#: ``--velocity`` of the comparison: the run modes of :data:`hil.rig.VELOCITY_SOURCES`, or both.
VELOCITY_CHOICES = ("estimator", "truth", "both")
#: Metrics summed over the seeds (counts).
SUM_KEYS = ("constraint_violations", "out_of_domain_cycles", "off_domain_cycles", "infeasible_cycles",
            "clamped_cycles", "failsafe_cycles", "deadline_misses", "watchdog_cycles", "lost_frames",
            "unsettled_moves", "closed_loop_cost_samples", "velocity_estimate_samples", "truth_samples")
#: Metrics whose largest / smallest value over the seeds is kept (extremes).
MAX_KEYS = ("max_position_m", "tracking_max_abs_m", "velocity_estimate_max_abs_m_s")
MIN_KEYS = ("min_position_m",)
#: Metrics that also get ``<key>_min`` / ``<key>_max`` over the seeds.
SPREAD_KEYS = ("closed_loop_cost", "closed_loop_cost_after_startup", "valve_switches", "supply_air_g",
               "time_above_y_max_s")
#: Metrics compared by :func:`hil.evaluation.gap` in ``gap_vs_exact``.
GAP_KEYS = ("closed_loop_cost", "closed_loop_cost_after_startup", "tracking_rms_m", "tracking_iae_m_s",
            "air_supply_kg", "valve_switches")
#: Timing percentiles recomputed from the pooled cycles of all seeds: metric -> (column, scale, rows).
_POOLED = {"compute_time_us": ("compute_us", "all"), "reaction_latency_ms": ("latency_ms", "triggered"),
           "period_jitter_ms": ("period_ms", "jitter")}
#: Kept from the first seed's run (the same for every seed, or per-move detail).
_FIRST = ("cycles", "duration_s", "profile", "velocity_source", "describe", "runtime_config",
          "runtime_actions", "delay_compensation", "controller", "position_source", "startup_s", "steps")


def parse_options(items: Sequence[str]) -> dict[str, dict]:
    """``NAME.KEY=VALUE`` (VALUE as JSON, else a string) -> {NAME: {KEY: VALUE}}.

    :raises HilConfigError: for an item that is not ``NAME.KEY=VALUE``.
    """
    out: dict[str, dict] = {}
    for item in items:
        key, sep, value = item.partition("=")
        name, dot, opt = key.partition(".")
        if not sep or not dot or not name or not opt:
            raise HilConfigError(f"--option {item!r}: expected CONTROLLER.KEY=VALUE, e.g. relay.t_lead=0.02")
        try:
            parsed = json.loads(value)
        except json.JSONDecodeError:
            parsed = value
        out.setdefault(name, {})[opt] = parsed
    return out


def parse_seeds(text: str) -> list[int]:
    """``"0,1,2"`` -> [0, 1, 2] (integers >= 0, no repeats).

    :raises HilConfigError: for a part that is not an integer, an empty list, a seed < 0 or a repeat.
    """
    try:
        seeds = [int(part) for part in text.split(",") if part.strip()]
    except ValueError as exc:
        raise HilConfigError(f"plant seeds {text!r}: expected comma-separated integers >= 0, e.g. 0,1,2") from exc
    return resolve_seeds(plant_seeds=seeds)


def resolve_seeds(noise_seeds: Optional[int] = DEFAULT_NOISE_SEEDS,
                  plant_seeds: Optional[Sequence[int] | int] = None) -> list[int]:
    """The plant noise seeds: ``plant_seeds`` if given (an int is one seed), else 0..noise_seeds-1.

    :raises HilConfigError: for an empty or repeating ``plant_seeds``, a seed that is not an
        integer >= 0, or ``noise_seeds`` not an integer >= 1.
    """
    if plant_seeds is not None:
        seeds = [plant_seeds] if isinstance(plant_seeds, int) else list(plant_seeds)
        if not seeds:
            raise HilConfigError("plant seeds: the list is empty")
        for s in seeds:
            if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or s < 0:
                raise HilConfigError(f"plant seeds: {s!r} is not an integer >= 0")
        if len(set(seeds)) != len(seeds):
            raise HilConfigError(f"plant seeds given twice: {seeds}")
        return [int(s) for s in seeds]
    if isinstance(noise_seeds, bool) or not isinstance(noise_seeds, (int, np.integer)) or noise_seeds < 1:
        raise HilConfigError(f"noise seeds: expected an integer >= 1, got {noise_seeds!r}")
    return list(range(int(noise_seeds)))


@dataclass
class _Plan:
    """What every run of a comparison shares."""

    names: list[str]
    variants: list[str]
    seeds: list[int]
    profile: ReferenceProfile
    problem: ProblemConfig
    runtime: RuntimeConfig
    tree: Path
    out: Path
    #: P2 of the problem file (partition_tools): the cost (28) of the evaluation
    nip: Problem
    exact: Optional[ExactReference]
    #: the controllers whose class says ``requires_tree`` (they get :attr:`tree`)
    tree_users: frozenset[str]
    #: SecOC key file of every run (None: classic frames)
    key_file: Optional[Path] = None


def _with_options(rcfg: RuntimeConfig, controller_options: Optional[Mapping[str, Mapping[str, Any]]]
                  ) -> RuntimeConfig:
    if not controller_options:
        return rcfg
    opts = {k: dict(v) for k, v in rcfg.controller.options.items()}
    for k, v in controller_options.items():
        opts.setdefault(k, {}).update(v)
    return rcfg.replace(controller=dataclasses.replace(rcfg.controller, options=opts))


def _plan(profile: Any, controllers: Sequence[str], out_dir: Any, tree: Any, problem: Any, runtime: Any,
          seed: Optional[int], velocity: str, controller_options: Any, with_exact: bool,
          seeds: list[int]) -> _Plan:
    if velocity not in VELOCITY_CHOICES:
        raise HilConfigError(f"velocity must be one of {', '.join(VELOCITY_CHOICES)}, got {velocity!r}")
    names = [c.strip() for c in controllers if c.strip()]
    if not names:
        raise HilConfigError("no controllers given")
    if len(set(names)) != len(names):
        raise HilConfigError(f"controllers given twice: {names}")
    prof = resolve_profile(profile, seed, None)
    prob = problem if isinstance(problem, ProblemConfig) else load_problem_config(problem)
    rcfg = runtime if isinstance(runtime, RuntimeConfig) else load_runtime_config(runtime)
    tree_path = Path(tree) if tree is not None else qempc.paths.tree()
    tree_users = frozenset(n for n in names if controller_class(n).requires_tree)
    if tree_users and not tree_path.exists():
        raise HilConfigError(f"{tree_path}: tree artifact not found (the {', '.join(sorted(tree_users))} "
                          f"controller needs one; build it with qempc-partition build or pass --tree)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    variants = {"estimator": ["estimator"], "truth": ["truth"], "both": ["estimator", "truth"]}[velocity]
    nip = problem_of(prob)
    return _Plan(names, variants, seeds, prof, prob, _with_options(rcfg, controller_options), tree_path, out,
                 nip, ExactReference(nip) if with_exact else None, tree_users)


def run_dir(out: Path, name: str, velocity: str, seed: int) -> Path:
    """``out/<name>[@truth]/seed<seed>``: where one run of a comparison is written."""
    return Path(out) / (name if velocity == "estimator" else f"{name}@truth") / f"seed{seed}"


def _run_one(plan: _Plan, name: str, velocity: str, seed: int, *, duration: Optional[float],
             noise: bool) -> dict[str, Any]:
    """One lockstep run of one controller on one noise seed, evaluated: ``{metrics, cycles, truth}``."""
    uses_tree = name in plan.tree_users
    rcfg = plan.runtime
    rdir = run_dir(plan.out, name, velocity, seed)
    t0 = time.perf_counter()
    res = run_hil(RunOptions(tree=plan.tree if uses_tree else None, profile=plan.profile,
                             out_dir=rdir, clock="lockstep", problem=plan.problem, runtime=rcfg, controller=name,
                             seed=seed, noise=noise, duration=duration, velocity=velocity, plot=False,
                             key_file=plan.key_file))
    wall = time.perf_counter() - t0
    cycles, truth = load_run(rdir)
    ev = evaluate_run(cycles, truth, problem=plan.nip, controller=name)
    loop = res.summary.get("loop") or {}
    ev.update({"seed": seed, "run_dir": str(rdir), "profile": plan.profile.name, "velocity_source": velocity,
               "describe": res.summary.get("controller"), "run_wall_time_s": wall,
               "runtime_config": rcfg.source,
               "runtime_actions": {"infeasible": rcfg.controller.infeasible,
                                   "out_of_domain": rcfg.controller.out_of_domain,
                                   "domain": "none" if loop.get("domain") is None else "box"},
               "delay_compensation": loop.get("delay_compensation")})
    if plan.exact is not None:
        _against_exact(plan, name, cycles, ev)
    log.info("compare: %s (%s velocity, seed %d) done in %.1f s: J_cl = %.4g", name, velocity, seed, wall,
             ev["closed_loop_cost"])
    return {"metrics": ev, "cycles": cycles, "truth": truth}


def _against_exact(plan: _Plan, name: str, cycles: Mapping[str, np.ndarray], ev: dict[str, Any]) -> None:
    """``first_move_vs_exact`` (and the tree's ``open_loop_suboptimality``) at the recorded states;
    skipped (no key, a warning) when the record lacks entries of x~ (r_N of a preview problem)."""
    rows = run_rows(cycles)
    X = states(cycles, rows)
    if X.shape[1] != plan.nip.n_params:
        log.warning("compare: %s: the cycle record has %d entries of x~, the problem %d (%s): "
                    "no first-move difference", name, X.shape[1], plan.nip.n_params, ", ".join(plan.nip.param_names))
        return
    u0, V = plan.exact.first_moves(X)
    ev["first_move_vs_exact"] = first_move_difference(cycles, u0, rows)
    if name in plan.tree_users:
        ev["open_loop_suboptimality"] = plan.exact.open_loop_suboptimality(plan.tree, cycles, rows, X, V)


# ---------------------------------------------------------------------------- aggregation
def _number(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)


def _finite(values: Sequence[Any]) -> list[float]:
    return [float(v) for v in values if _number(v) and math.isfinite(float(v))]


def _pooled_timing(records: Sequence[Mapping[str, np.ndarray]], column: str, rows: str, ts: float) -> dict:
    parts = []
    for c in records:
        a = np.asarray(c[column], dtype=float)
        if rows == "triggered":
            a = a[np.asarray(c["trigger"]) == 1]
        elif rows == "jitter":
            a = np.abs(a - 1e3 * ts)
        parts.append(a)
    return percentiles(np.concatenate(parts) if parts else np.empty(0))


def _pooled_first_moves(items: Sequence[Optional[Mapping[str, Any]]]) -> Optional[dict]:
    items = [i for i in items if i]
    if not items:
        return None
    keys = ("first_move_diff_samples", "first_move_compared_samples", "exact_infeasible_samples")
    out = {k: int(sum(i[k] for i in items)) for k in keys}
    n = out["first_move_compared_samples"]
    out["first_move_diff_fraction"] = out["first_move_diff_samples"] / n if n else None
    return out


def _pooled_suboptimality(items: Sequence[Optional[Mapping[str, Any]]]) -> Optional[dict]:
    items = [i for i in items if i]
    if not items:
        return None
    n = sum(i["samples"] for i in items)
    return {"mean": sum(i["mean"] * i["samples"] for i in items) / n,
            "relative_mean": sum(i["relative_mean"] * i["samples"] for i in items) / n,
            "max": max(i["max"] for i in items), "p99_max_over_seeds": max(i["p99"] for i in items),
            "samples": int(n)}


def aggregate_runs(per_seed: Sequence[Mapping[str, Any]], records: Sequence[Mapping[str, np.ndarray]],
                   ts: float) -> dict[str, Any]:
    """One controller's entry of ``comparison.json`` from its runs on the seeds (module doc).

    ``per_seed``: the metrics of each run (with ``seed``); ``records``: their cycle records
    (for the pooled timing percentiles).

    :raises ValueError: if ``per_seed`` is empty.
    """
    if not per_seed:
        raise ValueError("aggregate_runs: no runs")
    first = per_seed[0]
    out: dict[str, Any] = {}
    keys = list(dict.fromkeys(k for m in per_seed for k in m))
    for key in keys:
        values = [m.get(key) for m in per_seed]
        if key in ("seed", "run_dir", "gap_vs_exact", "velocity_truth"):
            continue
        if key in _FIRST:
            out[key] = first.get(key)
        elif key in _POOLED:
            out[key] = _pooled_timing(records, *_POOLED[key], ts)
        elif key == "first_move_vs_exact":
            out[key] = _pooled_first_moves(values)
        elif key == "open_loop_suboptimality":
            out[key] = _pooled_suboptimality(values)
        elif key == "leaf_depth":
            depth = [np.asarray(c["depth"], dtype=float)[np.asarray(c["leaf"]) >= 0] for c in records]
            d = np.concatenate(depth) if depth else np.empty(0)
            out[key] = {**percentiles(d), "mean": float(np.mean(d))} if d.size else None
        elif all(v is None or _number(v) for v in values):
            nums = _finite(values)
            if not nums:
                out[key] = None
            elif key in SUM_KEYS:
                out[key] = int(sum(nums)) if all(float(v).is_integer() for v in nums) else float(sum(nums))
            elif key in MAX_KEYS:
                out[key] = max(nums)
            elif key in MIN_KEYS:
                out[key] = min(nums)
            else:
                out[key] = float(np.mean(nums))
            if key in SPREAD_KEYS:
                out[f"{key}_min"] = min(nums) if nums else None
                out[f"{key}_max"] = max(nums) if nums else None
        else:
            out[key] = first.get(key)
    out["seeds"] = [int(m["seed"]) for m in per_seed]
    out["steps_seed"] = out["seeds"][0]
    out["per_seed"] = [dict(m) for m in per_seed]
    return out


def _gap(entry: Mapping[str, Any], ref: Mapping[str, Any], runs: Sequence[dict], ref_runs: Sequence[dict]
         ) -> dict[str, Any]:
    """``gap_vs_exact`` of an aggregated entry (the seed means) plus the per-seed relative costs."""
    g = metric_gap(entry, ref, GAP_KEYS)
    per_seed = [metric_gap(r["metrics"], e["metrics"], GAP_KEYS) for r, e in zip(runs, ref_runs)]
    diffs = [decision_difference(r["cycles"], e["cycles"]) for r, e in zip(runs, ref_runs)]
    g["closed_loop_cost_rel_per_seed"] = [p["closed_loop_cost"]["rel"] for p in per_seed]
    g["closed_loop_cost_after_startup_rel_per_seed"] = [p["closed_loop_cost_after_startup"]["rel"]
                                                        for p in per_seed]
    rels = _finite(g["closed_loop_cost_rel_per_seed"])
    g["closed_loop_cost_rel_min"] = min(rels) if rels else None
    g["closed_loop_cost_rel_max"] = max(rels) if rels else None
    g["seeds_better_than_exact"] = sum(1 for r in rels if r < 0)
    finite_diffs = _finite(diffs)
    g["decision_diff_between_runs"] = float(np.mean(finite_diffs)) if finite_diffs else None
    for p, d in zip(per_seed, diffs):
        p["decision_diff_between_runs"] = d
    g["_per_seed"] = per_seed
    return g


def _assemble(plan: _Plan, runs: Mapping[tuple[str, str, int], dict]) -> dict[str, Any]:
    """``comparison.json``: each controller's runs aggregated over the seeds, with the gaps to exact's."""
    entries: dict[tuple[str, str], dict] = {}
    for name in plan.names:
        for vs in plan.variants:
            rs = [runs[(name, vs, s)] for s in plan.seeds]
            entries[(name, vs)] = aggregate_runs([r["metrics"] for r in rs], [r["cycles"] for r in rs],
                                                 plan.problem.Ts)
    for vs in plan.variants:
        if "exact" not in plan.names:
            continue
        ref_runs = [runs[("exact", vs, s)] for s in plan.seeds]
        for name in plan.names:
            if name == "exact":
                continue
            entry = entries[(name, vs)]
            g = _gap(entry, entries[("exact", vs)], [runs[(name, vs, s)] for s in plan.seeds], ref_runs)
            for item, pg in zip(entry["per_seed"], g.pop("_per_seed")):
                item["gap_vs_exact"] = pg
            entry["gap_vs_exact"] = g
    primary = plan.variants[0]
    comparison: dict[str, Any] = {}
    for name in plan.names:
        entry = entries[(name, primary)]
        if len(plan.variants) == 2:
            entry["velocity_truth"] = entries[(name, "truth")]
        comparison[name] = entry
    return jsonable(comparison)


def run_compare(profile: str | ReferenceProfile = "clutch-typical",
                controllers: Sequence[str] = ("explicit", "exact", "relay"), *,
                out_dir: str | Path, tree: str | Path | None = None,
                problem: ProblemConfig | str | Path | None = None, runtime: Any = None,
                seed: Optional[int] = None, velocity: str = "estimator",
                duration: Optional[float] = None, noise: bool = True,
                noise_seeds: int = DEFAULT_NOISE_SEEDS, plant_seeds: Optional[Sequence[int] | int] = None,
                controller_options: Optional[Mapping[str, Mapping[str, Any]]] = None,
                gap: bool = True, plot: bool = True, key_file: str | Path | None = None) -> dict[str, Any]:
    """Run every controller on the same plant and profile, on every noise seed; write and return the comparison.

    :param profile: built-in name, file, ``random`` (uses ``seed``), ``random:N`` or a profile.
    :param controllers: registry names (those that need a tree, like ``explicit``, get ``tree``,
        default ``trees/clutch.npz``).
    :param problem: problem config or its path (default ``configs/clutch.toml``).
    :param runtime: runtime config or its path (None: built-in defaults).
    :param seed: seed of the ``random`` profile (not of the noise).
    :param velocity: ``estimator`` (deployed), ``truth`` (PlantTruth velocity) or ``both``.
    :param noise_seeds: run on the plant sensor-noise seeds 0..noise_seeds-1 (default 5) ...
    :param plant_seeds: ... or on these seeds (a list, or one int); the same seeds for every controller.
        With ``noise=False`` the seeds change nothing: only the first one is run.
    :param controller_options: ``{name: {option: value}}`` (``[controller.<name>]`` tables).
    :param gap: compare against the exact solver at the recorded states (needs partition_tools).
    :param key_file: SecOC key file: every run with authenticated frames (:mod:`dbc.secoc`).
    Returns the ``comparison.json`` dictionary.

    :raises HilConfigError: for bad seeds, velocity or controller list, a missing tree, or a
        profile that does not resolve (:class:`~hil.errors.ProfileError`), before anything runs.
    :raises RuntimeConfigError: if the problem or runtime config is invalid.
    :raises ArtifactError: if a tree cannot be read or does not match the problem.
    :raises HilError: if a run fails (:func:`hil.run.run_hil`).
    :raises KeyboardInterrupt: if SIGINT/SIGTERM stopped a run (:func:`hil.run.run_hil`).
    """
    seeds = resolve_seeds(noise_seeds, plant_seeds)
    if not noise and len(seeds) > 1:
        log.info("compare: noise-free sensors, the seeds change nothing: seed %d only", seeds[0])
        seeds = seeds[:1]
    plan = _plan(profile, controllers, out_dir, tree, problem, runtime, seed, velocity, controller_options, gap,
                 seeds)
    plan.key_file = None if key_file is None else Path(key_file)
    runs = {(name, vs, s): _run_one(plan, name, vs, s, duration=duration, noise=noise)
            for name in plan.names for vs in plan.variants for s in plan.seeds}
    comparison = _assemble(plan, runs)
    write_json(plan.out / "comparison.json", comparison)
    write_markdown(comparison, plan.out / "comparison.md", profile=plan.profile)
    if plot:
        _plot(plan, runs)
    return comparison


def _plot(plan: _Plan, runs: Mapping[tuple[str, str, int], dict]) -> None:
    primary, s0 = plan.variants[0], plan.seeds[0]
    try:
        from .plots import plot_comparison

        plot_comparison({n: runs[(n, primary, s0)] for n in plan.names}, plan.out / "comparison.png",
                        y_max=plan.problem.y_max,
                        title=f"{plan.profile.name}: {', '.join(plan.names)} ({primary} velocity, "
                              f"noise seed {s0})")
    except ImportError as exc:
        log.warning("no comparison figure (matplotlib missing: %s)", exc)
