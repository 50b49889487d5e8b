"""``qempc-runtime compare``: several controllers on the same plant and reference.

Every controller (``explicit`` tree, ``exact`` online NMPC, ``relay``,
``minlp``, or any registry name / ``module:Class``) is run through the same
harness, :func:`runtime.hil.run_hil` with the lockstep clock: the same
runtime loop, CAN contract (virtual bus), full 5th-order plant emulator,
sensor-noise seed and reference player. Deterministic and faster than real
time. Then each run is evaluated from its recorded data
(:mod:`runtime.evaluation`) and compared.

Output directory::

    DIR/<controller>/            one run_hil directory per controller (cycles.csv, truth.csv, ...)
    DIR/<controller>@truth/      the same with velocity from PlantTruth (--velocity truth|both)
    DIR/comparison.json          {controller: metrics}, see below
    DIR/comparison.md            the Markdown tables
    DIR/comparison.png           paper Figure 2: valve flow w_v(p_A, u) and position y vs time

``comparison.json`` is an object keyed by controller name. Each entry holds the
metrics of :func:`runtime.evaluation.evaluate_run` of the run with the
estimator's velocity (the deployed case; with ``--velocity truth`` only: the
truth run) - ``closed_loop_cost`` is the closed-loop sum of (28) -, plus:

- ``first_move_vs_exact``: :func:`runtime.evaluation.first_move_difference`
  of the run's recorded states against the exact solver
  (``partition_tools.solver.solve_points`` at each recorded x~; for ``exact``
  itself this is a consistency check and must be 0);
- ``open_loop_suboptimality`` (tree controllers): J(K_leaf, x~_k) - V*(x~_k)
  of the leaf sequence at the recorded states (mean, p99, max; relative mean);
- ``gap_vs_exact`` (every controller but ``exact`` when exact was run):
  :func:`runtime.evaluation.gap` of the two runs (closed-loop cost, RMS,
  IAE, air, switches: difference and relative difference) and
  ``decision_diff_between_runs`` (commands differing cycle by cycle; the runs'
  states diverge, so this mixes approximation and trajectory difference);
- ``velocity_truth`` (``--velocity both``): the same metrics for the run with
  the plant's true velocity, and its own ``gap_vs_exact`` - the estimator's
  share of the gap is the difference between the two;
- ``run_dir``, ``profile``, ``velocity_source``, ``describe`` (the controller's).

The random profile (``--profile random --seed N``) is generated here
(:func:`random_profile`): seeded steps and ramps over the whole reference range.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import time
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from .errors import ConfigError, ProfileError, QempcRuntimeError
from .profiles import ReferenceProfile, load_profile

__all__ = ["random_profile", "resolve_profile", "run_compare", "add_parser", "cmd_compare",
           "write_markdown", "plot_comparison"]

log = logging.getLogger(__name__)

_REPO = Path(__file__).resolve().parents[1]
DEFAULT_TREE = _REPO / "trees" / "clutch.npz"
DEFAULT_PROBLEM = _REPO / "configs" / "clutch.toml"

VELOCITY_SOURCES = ("estimator", "truth", "both")


# --------------------------------------------------------------------------- profiles
def random_profile(seed: int, *, duration: float = 4.0, r_min: float = 0.001, r_max: float = 0.023,
                   min_change: float = 0.002, hold: tuple[float, float] = (0.25, 0.6),
                   ramp: tuple[float, float] = (0.1, 0.5), p_step: float = 0.5) -> ReferenceProfile:
    """A seeded random sequence of reference steps and ramps over [r_min, r_max] [m].

    Starts at ``r_min`` (the engaged clutch, like ``clutch-typical``: the plant
    starts at rest at y = 0 with ambient pressure, and a first reference more
    than e_sat away makes P2 infeasible at the saturated error (30), so the
    runtime would HOLD there for ever); then repeatedly holds for U(hold) s and
    moves to a new random level at least ``min_change`` away, by a step
    (probability ``p_step``) or a ramp of U(ramp) s, until ``duration``.
    Same seed, same profile.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ProfileError(f"random profile: seed must be an integer >= 0, got {seed!r}")
    if not (0.0 < r_min < r_max) or not min_change < (r_max - r_min):
        raise ProfileError(f"random profile: bad range r_min={r_min}, r_max={r_max}, min_change={min_change}")
    rng = np.random.default_rng(int(seed))
    level = float(r_min)
    points: list[tuple] = [(0.0, level)]
    t = 0.0
    while True:
        t += float(rng.uniform(*hold))
        if t >= duration:
            break
        while True:
            new = float(rng.uniform(r_min, r_max))
            if abs(new - level) >= min_change:
                break
        if rng.random() < p_step:
            points.append((round(t, 4), new, "step"))
        else:
            points.append((round(t, 4), level))
            t += float(rng.uniform(*ramp))
            if t >= duration:
                t = duration
            points.append((round(t, 4), new))
        level = new
    return ReferenceProfile.from_breakpoints(f"random-{int(seed)}", points, duration=duration,
                                             source=f"random --seed {seed}")


def resolve_profile(spec: str | ReferenceProfile, seed: Optional[int] = None,
                    duration: Optional[float] = None) -> ReferenceProfile:
    """A profile from a built-in name, a file, ``random`` (with ``seed``) or ``random:N``."""
    if isinstance(spec, ReferenceProfile):
        return spec
    s = str(spec)
    if s == "random" or s.startswith("random:"):
        if s.startswith("random:"):
            try:
                seed = int(s.split(":", 1)[1])
            except ValueError:
                raise ProfileError(f"profile {s!r}: expected random:SEED with an integer seed") from None
        kw = {} if duration is None else {"duration": float(duration)}
        return random_profile(1 if seed is None else int(seed), **kw)
    return load_profile(s)


# --------------------------------------------------------------------------- helpers
def _plant_flow(plant: Mapping[str, Any]):
    """``flow(p_A, u)`` = the plant emulator's w_v (22)-(24) (imported lazily: harness only)."""
    from plant_emulator.params import ClutchParams
    from plant_emulator.physics import valve_flow

    prm = ClutchParams.from_mapping(plant).as_array()
    return lambda p_a, u: float(valve_flow(float(p_a), int(u), prm))


def _exact_tools(problem_cfg):
    """(problem, solve_points, evaluate_sequence) of partition_tools, or None if not installed."""
    try:
        from partition_tools.problem import problem_from_config
        from partition_tools.solver import evaluate_sequence, solve_points
    except ImportError as exc:
        log.warning("partition_tools not importable (%s): no comparison against the exact solver", exc)
        return None
    problem = problem_from_config({"plant": dict(problem_cfg.plant), "problem": dict(problem_cfg.problem)})
    return problem, solve_points, evaluate_sequence


def exact_first_moves(tools, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(u*_0 (P,), V* (P,)) of P2 at the rows of X, 0 / inf where infeasible.

    Solved point by point in record order with the previous optimum shifted as
    warm start (speed only: the optimum does not depend on it).
    """
    problem, solve_points, _ = tools
    u0 = np.zeros(len(X), dtype=np.int64)
    V = np.full(len(X), np.inf)
    prev = None
    for i, x in enumerate(X):
        warm = None if prev is None else np.concatenate([prev[1:], prev[-1:]])[None, :]
        sol = solve_points(problem, x[None, :], warm)
        if sol.feasible[0]:
            prev = sol.U[0].copy()
            u0[i] = int(sol.U[0, 0])
            V[i] = float(sol.V[0])
        else:
            prev = None
    return u0, V


def _open_loop_suboptimality(tools, tree_path: Path, cycles, rows, X, V) -> Optional[dict]:
    from .tree import TreeArtifact

    _, _, evaluate_sequence = tools
    tree = TreeArtifact.load(tree_path)
    problem = tools[0]
    leaf = np.asarray(cycles["leaf"], dtype=float)[rows].astype(np.int64)
    J = np.full(len(rows), np.nan)
    for lf in np.unique(leaf[leaf >= 0]):
        sel = np.flatnonzero(leaf == lf)
        if not tree.leaf_feasible[lf]:
            continue
        Jl, _ = evaluate_sequence(problem, tree.leaf_sequence[lf].astype(np.int64), X[sel])
        J[sel] = Jl
    ok = np.isfinite(J) & np.isfinite(V)
    if not np.any(ok):
        return None
    d = J[ok] - V[ok]
    rel = d / np.maximum(V[ok], 1e-12)
    return {"mean": float(np.mean(d)), "p99": float(np.percentile(d, 99)), "max": float(np.max(d)),
            "relative_mean": float(np.mean(rel)), "samples": int(ok.sum())}


def _parse_options(items: Sequence[str]) -> dict[str, dict]:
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


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


# --------------------------------------------------------------------------- the runner
def run_compare(profile: str | ReferenceProfile = "clutch-typical",
                controllers: Sequence[str] = ("explicit", "exact", "relay"), *,
                out_dir: str | Path, tree: str | Path | None = None,
                problem: str | Path = DEFAULT_PROBLEM, runtime: Any = None,
                seed: Optional[int] = None, velocity_source: str = "estimator",
                duration: Optional[float] = None, noise: bool = True, plant_seed: int = 0,
                controller_options: Optional[Mapping[str, Mapping[str, Any]]] = None,
                gap: bool = True, plot: bool = True) -> dict[str, Any]:
    """Run every controller on the same plant and profile; write and return the comparison.

    :param profile: built-in name, file, ``random`` (uses ``seed``), ``random:N`` or a profile.
    :param controllers: registry names (``explicit`` needs ``tree``, default ``trees/clutch.npz``).
    :param velocity_source: ``estimator`` (deployed), ``truth`` (PlantTruth velocity) or ``both``.
    :param plant_seed: seed of the plant's sensor noise (the same for every controller).
    :param controller_options: ``{name: {option: value}}`` (``[controller.<name>]`` tables).
    :param gap: compare against the exact solver at the recorded states (needs partition_tools).
    Returns the ``comparison.json`` dictionary.
    """
    from .config import ProblemConfig, RuntimeConfig, load_problem_config, load_runtime_config
    from .cyclelog import load_cycle_record
    from .evaluation import (decision_difference, evaluate_run, first_move_difference, gap as run_gap,
                             run_rows, states)
    from .hil import run_hil
    from .metrics import load_truth

    if velocity_source == "estimate":
        velocity_source = "estimator"
    if velocity_source not in VELOCITY_SOURCES:
        raise ConfigError(f"velocity_source must be one of {', '.join(VELOCITY_SOURCES)}, got {velocity_source!r}")
    names = [c.strip() for c in controllers if c.strip()]
    if not names:
        raise ConfigError("no controllers given")
    if len(set(names)) != len(names):
        raise ConfigError(f"controllers given twice: {names}")
    prof = resolve_profile(profile, seed, None)
    prob = problem if isinstance(problem, ProblemConfig) else load_problem_config(problem)
    rcfg = runtime if isinstance(runtime, RuntimeConfig) else load_runtime_config(runtime)
    if controller_options:
        opts = {k: dict(v) for k, v in rcfg.controller.options.items()}
        for k, v in controller_options.items():
            opts.setdefault(k, {}).update(v)
        rcfg = rcfg.replace(controller=dataclasses.replace(rcfg.controller, options=opts))
    tree_path = Path(tree) if tree is not None else DEFAULT_TREE
    if "explicit" in names and not tree_path.exists():
        raise ConfigError(f"{tree_path}: tree artifact not found (the explicit controller needs one; "
                          "build it with qempc-partition build or pass --tree)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    flow = _plant_flow(prob.plant)
    Q, R = float(prob.problem.get("Q", 1.0)), float(prob.problem.get("R", 0.1))
    tools = _exact_tools(prob) if gap else None

    variants = {"estimator": ["estimator"], "truth": ["truth"], "both": ["estimator", "truth"]}[velocity_source]
    runs: dict[tuple[str, str], dict] = {}
    for name in names:
        for vs in variants:
            run_dir = out / (name if vs == "estimator" else f"{name}@truth")
            t0 = time.perf_counter()
            res = run_hil(tree_path if name == "explicit" else None, prof, out_dir=run_dir,
                          clock="lockstep", problem=prob, runtime=rcfg, controller=name,
                          seed=plant_seed, noise=noise, duration=duration,
                          velocity="truth" if vs == "truth" else "estimate", plot=False)
            wall = time.perf_counter() - t0
            cycles = load_cycle_record(res.files["cycles"])
            truth = load_truth(res.files["truth"])
            ev = evaluate_run(cycles, truth, flow=flow, plant=prob.plant, ts=prob.Ts, Q=Q, R=R,
                              y_min=prob.y_min, y_max=prob.y_max, controller=name)
            ev.update({"run_dir": str(run_dir), "profile": prof.name,
                       "velocity_source": vs, "describe": res.summary.get("controller"),
                       "run_wall_time_s": wall, "runtime_config": rcfg.source,
                       "runtime_actions": {"infeasible": rcfg.controller.infeasible,
                                           "out_of_domain": rcfg.controller.out_of_domain}})
            if tools is not None:
                rows = run_rows(cycles)
                X = states(cycles, rows)
                u0, V = exact_first_moves(tools, X)
                ev["first_move_vs_exact"] = first_move_difference(cycles, u0, rows)
                if name == "explicit":
                    ev["open_loop_suboptimality"] = _open_loop_suboptimality(tools, tree_path, cycles, rows, X, V)
            runs[(name, vs)] = {"metrics": ev, "cycles": cycles, "truth": truth}
            log.info("compare: %s (%s velocity) done in %.1f s: J_cl = %.4g", name, vs, wall,
                     ev["closed_loop_cost"])

    primary = variants[0]
    comparison: dict[str, Any] = {}
    for name in names:
        entry = dict(runs[(name, primary)]["metrics"])
        for vs in variants:
            ref = runs.get(("exact", vs))
            if ref is None or name == "exact":
                continue
            g = run_gap(runs[(name, vs)]["metrics"], ref["metrics"])
            g["decision_diff_between_runs"] = decision_difference(runs[(name, vs)]["cycles"], ref["cycles"])
            if vs == primary:
                entry["gap_vs_exact"] = g
            else:
                runs[(name, vs)]["metrics"]["gap_vs_exact"] = g
        if len(variants) == 2:
            entry["velocity_truth"] = runs[(name, "truth")]["metrics"]
        comparison[name] = entry
    comparison = _jsonable(comparison)
    (out / "comparison.json").write_text(json.dumps(comparison, indent=2, sort_keys=True, allow_nan=False) + "\n")
    write_markdown(comparison, out / "comparison.md", profile=prof)
    if plot:
        try:
            plot_comparison({n: runs[(n, primary)] for n in names}, out / "comparison.png",
                            y_max=prob.y_max, title=f"{prof.name}: {', '.join(names)} ({primary} velocity)")
        except ImportError as exc:
            log.warning("no comparison figure (matplotlib missing: %s)", exc)
    return comparison


# --------------------------------------------------------------------------- outputs
#: Rows of the Markdown table: (label, key path, scale, format).
_ROWS: tuple[tuple[str, tuple, float, str], ...] = (
    ("closed-loop cost (28), sum", ("closed_loop_cost",), 1.0, "{:.4f}"),
    ("tracking RMS [mm]", ("tracking_rms_m",), 1e3, "{:.3f}"),
    ("tracking IAE [mm s]", ("tracking_iae_m_s",), 1e3, "{:.3f}"),
    ("max overshoot [mm]", ("max_overshoot_m",), 1e3, "{:.3f}"),
    ("mean settling time [s]", ("mean_settling_time_s",), 1.0, "{:.3f}"),
    ("moves not settled", ("unsettled_moves",), 1.0, "{:.0f}"),
    ("constraint violations (truth samples)", ("constraint_violations",), 1.0, "{:.0f}"),
    ("min / max position [mm]", (("min_position_m",), ("max_position_m",)), 1e3, "{:.3f}"),
    ("valve switches", ("valve_switches",), 1.0, "{:.0f}"),
    ("air through supply valve [g]", ("air_supply_kg",), 1e3, "{:.3f}"),
    ("compute time p50 / p99 / max [us]", (("compute_time_us", "p50"), ("compute_time_us", "p99"),
                                           ("compute_time_us", "max")), 1.0, "{:.1f}"),
    ("leaf depth p50 / max", (("leaf_depth", "p50"), ("leaf_depth", "max")), 1.0, "{:.0f}"),
    ("first move differs from exact (same state)", ("first_move_vs_exact", "first_move_diff_fraction"),
     100.0, "{:.1f} %"),
    ("closed-loop cost vs exact", ("gap_vs_exact", "closed_loop_cost", "rel"), 100.0, "{:+.2f} %"),
    ("tracking RMS vs exact", ("gap_vs_exact", "tracking_rms_m", "rel"), 100.0, "{:+.2f} %"),
    ("commands differ from exact's run", ("gap_vs_exact", "decision_diff_between_runs"), 100.0, "{:.1f} %"),
    ("infeasible / out-of-domain / failsafe cycles",
     (("infeasible_cycles",), ("out_of_domain_cycles",), ("failsafe_cycles",)), 1.0, "{:.0f}"),
)


def _get(d: Mapping[str, Any], path: tuple) -> Any:
    cur: Any = d
    for k in path:
        if not isinstance(cur, Mapping) or k not in cur:
            return None
        cur = cur[k]
    return cur


def _cell(d: Mapping[str, Any], path: tuple, scale: float, fmt: str) -> str:
    paths = path if path and isinstance(path[0], tuple) else (path,)
    parts = []
    for p in paths:
        v = _get(d, p)
        parts.append("-" if v is None or isinstance(v, (dict, list)) else fmt.format(float(v) * scale))
    return " / ".join(parts)


def _table(comparison: Mapping[str, Any], names: Sequence[str]) -> list[str]:
    lines = ["| metric | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for label, path, scale, fmt in _ROWS:
        lines.append(f"| {label} | " + " | ".join(_cell(comparison[n], path, scale, fmt) for n in names) + " |")
    return lines


def write_markdown(comparison: Mapping[str, Any], path: str | Path, *,
                   profile: Optional[ReferenceProfile] = None) -> Path:
    """``comparison.md``: the metric table (+ truth-velocity table, per-move table)."""
    names = list(comparison)
    pname = profile.name if profile is not None else next(iter(comparison.values())).get("profile", "?")
    first = next(iter(comparison.values()))
    actions = first.get("runtime_actions") or {}
    lines = [f"# Controller comparison: profile `{pname}`", "",
             f"Lockstep HIL (full 5th-order plant, CAN contract, same noise seed), velocity from the "
             f"{first.get('velocity_source', 'estimator')}. Metrics from the recorded data "
             "(runtime/evaluation.py); closed-loop cost = sum over cycles of stage cost (28) on the "
             "measured y and the sent u. Runtime config "
             f"`{first.get('runtime_config', '?')}`: infeasible leaf -> {actions.get('infeasible', '?')}, "
             f"out of domain -> {actions.get('out_of_domain', '?')}.", ""]
    lines += _table(comparison, names)
    truth = {n: comparison[n]["velocity_truth"] for n in names if isinstance(comparison[n].get("velocity_truth"), dict)}
    if truth:
        lines += ["", "## Same runs with the velocity from PlantTruth (estimation error removed)", ""]
        lines += _table(truth, list(truth))
    lines += ["", "## Reference moves (overshoot [mm] / settling time [s])", ""]
    moves = [comparison[n].get("steps") or [] for n in names]
    n_moves = max((len(m) for m in moves), default=0)
    lines.append("| move | " + " | ".join(names) + " |")
    lines.append("|---|" + "---|" * len(names))
    for j in range(n_moves):
        ref = next((m[j] for m in moves if len(m) > j), None)
        if ref is None:
            continue
        label = (f"{ref['t_start_s']:.2f} s {ref['kind']} {1e3 * ref['r_from_m']:.1f} -> "
                 f"{1e3 * ref['r_to_m']:.1f} mm")
        cells = []
        for m in moves:
            if len(m) <= j:
                cells.append("-")
                continue
            ov, st = m[j]["overshoot_m"], m[j]["settling_time_s"]
            cells.append(f"{'-' if ov is None else f'{1e3 * ov:.3f}'} / {'n.s.' if st is None else f'{st:.3f}'}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path


def plot_comparison(runs: Mapping[str, Mapping[str, Any]], png: str | Path, *, y_max: float = 0.025,
                    title: Optional[str] = None) -> Path:
    """Paper Figure 2 with several controllers (:func:`runtime.plots.plot_figure2_compare`).

    ``runs``: ``{name: {"cycles": record, "truth": truth}}``; colours of
    ``runtime.hil.COLOURS`` (explicit red, exact blue, relay green, minlp
    magenta; reference black). ``exact`` is drawn first so that the explicit
    controller's red line lies on top of it, as in the paper.
    """
    from .hil import COLOURS
    from .plots import plot_figure2_compare

    order = sorted(runs, key=lambda n: {"exact": 0, "relay": 1, "minlp": 2, "explicit": 3}.get(n, 4))
    return plot_figure2_compare({n: (runs[n]["cycles"], runs[n].get("truth")) for n in order}, png,
                                colours=COLOURS, y_max=y_max, title=title)


# --------------------------------------------------------------------------- CLI
def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``compare`` subcommand to ``qempc-runtime``'s subparsers (sets ``func``)."""
    p = subparsers.add_parser(
        "compare", allow_abbrev=False, help="run several controllers on the same plant and reference",
        description="Run each controller (explicit tree, exact online NMPC, relay baseline, minlp) "
                    "through the same lockstep HIL (runtime loop, CAN contract, full 5th-order plant, "
                    "same noise seed) and compare metrics computed from the recorded data. Writes "
                    "DIR/comparison.json, DIR/comparison.md, DIR/comparison.png (paper Figure 2: "
                    "explicit red, exact blue, reference black, relay green, minlp magenta) and one run directory "
                    "per controller.")
    p.add_argument("--profile", metavar="NAME|FILE|random", default="clutch-typical",
                   help="clutch-typical, steps, a .toml/.csv file, or random (seeded steps and ramps "
                        "over the reference range, see --seed) (default: clutch-typical)")
    p.add_argument("--seed", type=int, default=1, help="seed of the random profile (default: 1)")
    p.add_argument("--controllers", metavar="LIST", default="explicit,exact,relay",
                   help="comma-separated controller names (default: explicit,exact,relay)")
    p.add_argument("--out", metavar="DIR", type=Path, required=True, help="output directory")
    p.add_argument("--tree", metavar="NPZ", type=Path, default=None,
                   help="tree artifact of the explicit controller (default: trees/clutch.npz)")
    p.add_argument("--config", metavar="TOML", type=Path, default=None,
                   help="problem file (default: configs/clutch.toml)")
    p.add_argument("--runtime-config", metavar="TOML", type=Path, default=None,
                   help="runtime settings, incl. [controller.relay] etc. (default: configs/runtime.toml "
                        "if it exists)")
    p.add_argument("--velocity", choices=VELOCITY_SOURCES, default="both",
                   help="velocity given to the controllers: estimator (deployed), truth (PlantTruth, "
                        "HIL evaluation only) or both (two runs each; default)")
    p.add_argument("--duration", metavar="S", type=float, default=None,
                   help="simulated seconds (default: the profile's duration)")
    p.add_argument("--plant-seed", type=int, default=0, help="seed of the plant's sensor noise (default: 0)")
    p.add_argument("--no-noise", action="store_true", help="noise-free sensors")
    p.add_argument("--option", metavar="NAME.KEY=VALUE", action="append", default=[],
                   help="controller option, e.g. relay.t_lead=0.02 or minlp.time_limit=2 (repeatable)")
    p.add_argument("--no-gap", action="store_true",
                   help="do not solve the exact problem at the recorded states (first-move difference)")
    p.add_argument("--no-plot", action="store_true", help="no comparison.png")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    p.set_defaults(func=cmd_compare)
    return p


def cmd_compare(args: argparse.Namespace) -> int:
    """The ``compare`` command: run, then print a short JSON summary."""
    runtime_cfg = args.runtime_config
    if runtime_cfg is None and (_REPO / "configs" / "runtime.toml").exists():
        runtime_cfg = _REPO / "configs" / "runtime.toml"
    comparison = run_compare(
        args.profile, args.controllers.split(","), out_dir=args.out, tree=args.tree,
        problem=args.config or DEFAULT_PROBLEM, runtime=runtime_cfg, seed=args.seed,
        velocity_source=args.velocity, duration=args.duration, noise=not args.no_noise,
        plant_seed=args.plant_seed, controller_options=_parse_options(args.option),
        gap=not args.no_gap, plot=not args.no_plot)
    keys = ("closed_loop_cost", "tracking_rms_m", "constraint_violations", "valve_switches", "air_supply_kg")
    summary = {n: {k: m.get(k) for k in keys} for n, m in comparison.items()}
    for n, m in comparison.items():
        if "gap_vs_exact" in m:
            summary[n]["closed_loop_cost_vs_exact_rel"] = m["gap_vs_exact"]["closed_loop_cost"]["rel"]
        if "first_move_vs_exact" in m:
            summary[n]["first_move_diff_fraction"] = m["first_move_vs_exact"]["first_move_diff_fraction"]
    print(json.dumps({"out": str(args.out), "summary": summary}, indent=2, sort_keys=True))
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Standalone entry (``python -m runtime.compare``) until the lead wires ``compare`` into the CLI."""
    import sys

    parser = argparse.ArgumentParser(prog="qempc-runtime", allow_abbrev=False)
    sub = parser.add_subparsers(dest="command", required=True)
    add_parser(sub)
    args = parser.parse_args(["compare", *(sys.argv[1:] if argv is None else argv)])
    logging.basicConfig(level=(logging.WARNING, logging.INFO, logging.DEBUG)[min(args.verbose, 2)],
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except QempcRuntimeError as exc:
        print(f"qempc-runtime: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
