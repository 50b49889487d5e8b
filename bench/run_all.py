"""Every benchmark of the project in one run; prints one JSON document and writes bench/results.json.

Sections (all in one process tree, one after the other so they do not compete
for the CPU; short settings by default, ``--full`` for the benchmarks' own
defaults):

- ``plant_speed``, ``nip_speed``, ``loop_latency``: the other benchmarks of
  ``bench/``, run as subprocesses with short arguments; their JSON documents
  are included verbatim (``nip_speed`` has Procedure 2 per box and the exact
  solver per point on random states, ``plant_speed`` the plant real-time
  factor, ``loop_latency`` the real-time HIL loop compute time, reaction
  latency and deadline misses);
- ``closed_loop``: lockstep HIL of explicit, exact and relay on
  ``clutch-typical`` through ``hil.compare.run_compare`` (same plant and
  loop, noise seeds 0..``--noise-seeds``-1, default 1: this section times
  the controllers; ``qempc-hil compare`` evaluates them on 5 seeds):
  each controller's per-cycle compute time as the loop measured it (pooled
  over the seeds), the wall time of a run and its real-time factor, and the
  closed-loop cost (mean over the seeds);
- ``decision_time``: side by side on the *same* states (the x~ the exact
  controller's HIL run recorded), per decision: the tree lookup
  (``TreeArtifact.evaluate`` and the whole ``ExplicitController.decide``,
  median of repeated calls per state), the exact online NMPC
  (``ExactController.decide`` in record order - at the recorded states the
  controller was given, predicted over the valve delay -, i.e. warm-started with the
  shifted previous optimum as in closed loop, and cold ``solve_points``), the
  relay, and the online MINLP (CasADi + Bonmin) on ``--minlp-states`` states
  spread evenly over the record, with its optimality gap against the exact
  optimum and its failures;
  ``ratios`` gives the speed-ups (e.g. ``exact_vs_lookup_p50``); beside the lookup,
  the lookup as the runtime did it before 2026-12-20 (``lookup_clamp_then_descend_us``,
  :func:`clamp_then_descend`), so its speed-up is measured in one run; the lookup and
  the cold exact solve are also timed on as many states drawn uniformly from X
  (``random_box_states``: the solver's effort depends on the state);
- ``quick_build``: a coarse partition build (Algorithm 1, one worker):
  wall time, regions, depth.

Usage::

    .venv/bin/python bench/run_all.py [--out bench/results.json] [--tree trees/clutch.npz]
        [--loop-seconds 10] [--minlp-states 15] [--no-minlp] [--noise-seeds 1] [--full]

Timings depend on the machine and its load (``load_average`` is recorded at
start and end).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path
from typing import Any, Optional

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
CONFIG = ROOT / "configs" / "clutch.toml"
RUNTIME = ROOT / "configs" / "runtime.toml"


def pct(values, scale: float = 1.0) -> dict[str, Optional[float]]:
    a = np.asarray(values, dtype=float) * scale
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"p50": None, "p99": None, "max": None, "mean": None, "n": 0}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "mean": float(a.mean()), "n": int(a.size)}


def ratio(a: Optional[float], b: Optional[float]) -> Optional[float]:
    if a is None or b is None or not b > 0:
        return None
    return float(a / b)


def run_sub(name: str, args: list[str], timeout: float) -> dict[str, Any]:
    """Run ``bench/<name>.py args`` and return its JSON document (or the error)."""
    cmd = [sys.executable, str(ROOT / "bench" / f"{name}.py"), *args]
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    except subprocess.TimeoutExpired:
        return {"error": f"timeout after {timeout} s", "command": cmd}
    wall = time.perf_counter() - t0
    out = proc.stdout.strip()
    try:
        doc = json.loads(out[out.index("{"):]) if "{" in out else None
    except json.JSONDecodeError:
        doc = None
    if proc.returncode != 0 or doc is None:
        return {"error": f"exit status {proc.returncode}", "command": cmd,
                "stderr_tail": proc.stderr.strip().splitlines()[-5:], "wall_s": wall}
    return {"result": doc, "command": " ".join(cmd[1:]), "wall_s": wall}


def time_calls(fn, X: np.ndarray, repeat: int) -> np.ndarray:
    """Per state: the median over ``repeat`` calls of fn(x) [s] (after one warm-up pass)."""
    perf = time.perf_counter_ns
    out = np.empty(len(X))
    rows = [list(map(float, x)) for x in X]
    for x in rows:
        fn(x)
    buf = np.empty(repeat)
    for i, x in enumerate(rows):
        for j in range(repeat):
            t0 = perf()
            fn(x)
            buf[j] = perf() - t0
        out[i] = np.median(buf) * 1e-9
    return out


def clamp_then_descend(tree) -> Any:
    """The lookup as the runtime did it until 2026-12-20 (clamp x into X, then one list per
    array per level): timed beside ``tree.evaluate`` in the same run, so the speed-up is a
    ratio that does not depend on the machine's speed that day (the 2026-12-15 run measured
    this implementation at p50 1.23 us on the closed-loop states)."""
    dim, val = tree.split_dim.tolist(), tree.split_value.tolist()
    lft, rgt = tree.left.tolist(), tree.right.tolist()
    lo, hi = tree.box_lo.tolist(), tree.box_hi.tolist()
    n = len(lo)
    coords = tree.coordinates  # a tree with coordinates: then z = T(x), as the runtime does

    def evaluate(x):
        xs = [float(v) for v in x]
        clamped = False
        for k in range(n):
            v = xs[k]
            if not lo[k] <= v <= hi[k]:
                xs[k] = lo[k] if v < lo[k] else hi[k]
                clamped = True
        if coords is not None:
            xs = coords.forward(xs)
        i = 0
        d = dim[0]
        while d >= 0:
            i = lft[i] if xs[d] <= val[i] else rgt[i]
            d = dim[i]
        return lft[i], clamped
    return evaluate


def quick_build(depth: int) -> tuple[dict, Path]:
    from partition_tools.builder import build

    with open(CONFIG, "rb") as fh:
        cfg = tomllib.load(fh)
    cfg["tolerance"] = {"eps_a": 0.05, "eps_r": 0.5}
    cfg["builder"] = {"max_depth": depth, "min_size": 0.125}
    out = Path(tempfile.mkdtemp(prefix="qempc-bench-")) / "quick.npz"
    t0 = time.perf_counter()
    tree = build(cfg, out=out, workers=1, progress=False)
    wall = time.perf_counter() - t0
    feas = np.asarray(tree.leaf_feasible)
    return {"wall_s": wall, "regions": int(tree.n_leaves), "depth": int(tree.depth),
            "feasible_regions": int(feas.sum()), "settings": {"tolerance": cfg["tolerance"],
                                                              "builder": cfg["builder"]}}, out


def decision_timing(tree_path: Path, X: np.ndarray, repeat: int, minlp_states: int,
                    minlp_time_limit: float) -> dict[str, Any]:
    """Per decision on the same states X: tree lookup, explicit/relay/exact decide, MINLP; and the ratios."""
    from partition_tools.problems import load_problem
    from runtime.controllers import ExplicitController
    from runtime.tree import TreeArtifact

    problem = load_problem(CONFIG)
    tree = TreeArtifact.load(tree_path)
    explicit = ExplicitController(tree)
    baseline = clamp_then_descend(tree)
    if [baseline(x) for x in X] != [tree.evaluate(x) for x in X]:
        raise AssertionError("the baseline lookup disagrees with TreeArtifact.evaluate")
    res: dict[str, Any] = {"states": int(len(X)), "tree": str(tree_path), "tree_regions": int(tree.n_leaves),
                           "tree_depth": int(tree.depth)}
    res.update(_lookup_and_relay_times(tree, baseline, explicit, X, repeat))
    exact, V = _exact_times(problem, X)
    res.update(exact)
    # the same comparison on states drawn uniformly from the box X (harder for the solver)
    res["random_box_states"] = _random_box_times(problem, tree, baseline, len(X), repeat)
    mres = None
    if minlp_states > 0:
        sel = np.unique(np.linspace(0, len(X) - 1, min(minlp_states, len(X))).round().astype(int))
        mres = minlp_timing(problem, X[sel], V[sel], minlp_time_limit)
        res["minlp"] = mres
    r = _decision_ratios(res)
    if mres and mres.get("solve_time_s"):
        r["minlp_vs_exact_p50"] = ratio(mres["solve_time_s"]["p50"] * 1e6, res["exact_decide_us"]["p50"])
        r["minlp_vs_lookup_p50"] = ratio(mres["solve_time_s"]["p50"] * 1e6, res["lookup_us"]["p50"])
    res["ratios"] = r
    res["target_lookup_1000x_faster_than_exact_p50"] = (r["exact_vs_lookup_p50"] or 0) >= 1000
    return res


def _lookup_and_relay_times(tree, baseline, explicit, X: np.ndarray, repeat: int) -> dict[str, Any]:
    """Percentiles [us] of the tree lookup (and its old version), ExplicitController and relay decide."""
    from runtime.config import load_problem_config
    from runtime.controllers import ControllerContext
    from runtime.relay import RelayController

    lookup = time_calls(tree.evaluate, X, repeat)
    lookup_base = time_calls(baseline, X, repeat)
    decide = time_calls(explicit.decide, X, repeat)
    relay = RelayController.from_config(ControllerContext(problem=load_problem_config(CONFIG)))  # with its guard
    t_relay = time_calls(relay.decide, X, repeat)
    return {"lookup_us": pct(lookup, 1e6), "lookup_clamp_then_descend_us": pct(lookup_base, 1e6),
            "explicit_decide_us": pct(decide, 1e6), "relay_decide_us": pct(t_relay, 1e6)}


def _exact_times(problem, X: np.ndarray) -> tuple[dict[str, Any], np.ndarray]:
    """Percentiles of ExactController.decide in record order (warm) and of cold solves; and V* at X."""
    from partition_tools.exact_controller import ExactController
    from partition_tools.solver import solve_points

    exact = ExactController(problem)
    t_exact = np.empty(len(X))
    nodes = np.empty(len(X))
    perf = time.perf_counter
    for i, x in enumerate(X):  # record order: the closed-loop warm start
        t0 = perf()
        exact.decide(x)
        t_exact[i] = perf() - t0
        nodes[i] = exact.last_nodes
    t_cold = np.empty(len(X))
    V = np.empty(len(X))
    for i, x in enumerate(X):
        t0 = perf()
        sol = solve_points(problem, x[None, :])
        t_cold[i] = perf() - t0
        V[i] = sol.V[0]
    return {"exact_decide_us": pct(t_exact, 1e6), "exact_nodes": pct(nodes),
            "exact_cold_us": pct(t_cold, 1e6)}, V


def _random_box_times(problem, tree, baseline, n: int, repeat: int) -> dict[str, Any]:
    """Lookup (both versions) and cold exact solve [us] on n states drawn uniformly from X (seed 0)."""
    from partition_tools.solver import solve_points

    R = problem.random_points(n, 0)
    lookup_r = time_calls(tree.evaluate, R, repeat)
    lookup_r_base = time_calls(baseline, R, repeat)
    t_r = np.empty(len(R))
    perf = time.perf_counter
    for i, x in enumerate(R):
        t0 = perf()
        solve_points(problem, x[None, :])
        t_r[i] = perf() - t0
    return {"lookup_us": pct(lookup_r, 1e6), "lookup_clamp_then_descend_us": pct(lookup_r_base, 1e6),
            "exact_cold_us": pct(t_r, 1e6)}


def _decision_ratios(res: dict[str, Any]) -> dict[str, Optional[float]]:
    """The speed-ups of the ``decision_time`` section (without the MINLP's)."""
    rb = res["random_box_states"]
    return {
        "exact_vs_lookup_p50": ratio(res["exact_decide_us"]["p50"], res["lookup_us"]["p50"]),
        "exact_vs_lookup_mean": ratio(res["exact_decide_us"]["mean"], res["lookup_us"]["mean"]),
        "exact_vs_lookup_p99": ratio(res["exact_decide_us"]["p99"], res["lookup_us"]["p99"]),
        "exact_vs_explicit_decide_p50": ratio(res["exact_decide_us"]["p50"], res["explicit_decide_us"]["p50"]),
        "exact_cold_vs_warm_p50": ratio(res["exact_cold_us"]["p50"], res["exact_decide_us"]["p50"]),
        "relay_vs_lookup_p50": ratio(res["relay_decide_us"]["p50"], res["lookup_us"]["p50"]),
        "clamp_then_descend_vs_lookup_p50": ratio(res["lookup_clamp_then_descend_us"]["p50"],
                                                  res["lookup_us"]["p50"]),
        "random_box_clamp_then_descend_vs_lookup_p50": ratio(rb["lookup_clamp_then_descend_us"]["p50"],
                                                             rb["lookup_us"]["p50"]),
        "random_box_exact_vs_lookup_p50": ratio(rb["exact_cold_us"]["p50"], rb["lookup_us"]["p50"]),
        "random_box_exact_vs_lookup_mean": ratio(rb["exact_cold_us"]["mean"], rb["lookup_us"]["mean"]),
    }


def minlp_timing(problem, X: np.ndarray, V: np.ndarray, time_limit: float) -> dict[str, Any]:
    try:
        import casadi  # noqa: F401
    except ImportError as exc:
        return {"skipped": f"casadi not installed ({exc})"}
    from partition_tools.minlp_controller import MinlpController

    t0 = time.perf_counter()
    c = MinlpController(problem, time_limit=time_limit)
    setup = time.perf_counter() - t0
    times, gaps, rel = [], [], []
    failures = limit_hits = infeasible = optimal = 0
    for x, v in zip(X, V):
        res = c.solve(x, None if c._prev is None else np.concatenate([c._prev[1:], c._prev[-1:]]))
        c._prev = res.sequence if res.success else None
        times.append(res.solve_time)
        if not math.isfinite(v):
            infeasible += 1  # P2 infeasible: nothing to find
            continue
        if not res.success or not res.feasible:
            failures += 1
            continue
        limit_hits += int(res.limit_hit)
        gaps.append(res.cost - v)
        rel.append((res.cost - v) / max(v, 1e-12))
        optimal += int(res.cost <= v * (1 + 1e-9) + 1e-12)
    return {"setup_s": setup, "compiled_library": str(c.compiled_library) if c.compiled_library else None,
            "time_limit_s": time_limit, "states": int(len(X)), "solve_time_s": pct(times),
            "p2_infeasible_states": infeasible, "failures": failures, "limit_hits": limit_hits,
            "found_exact_optimum": optimal, "gap_abs": pct(gaps), "gap_rel": pct(rel)}


def closed_loop(tree_path: Path, noise_seeds: int = 1) -> tuple[dict[str, Any], np.ndarray]:
    from hil.compare import run_compare, run_dir
    from hil.evaluation import run_rows, states
    from runtime.cyclelog import load_cycle_record

    out = Path(tempfile.mkdtemp(prefix="qempc-bench-compare-"))
    comp = run_compare("clutch-typical", ["explicit", "exact", "relay"], out_dir=out, tree=tree_path,
                       problem=CONFIG, runtime=RUNTIME if RUNTIME.exists() else None,
                       velocity="estimator", gap=False, plot=False, noise_seeds=noise_seeds)
    res = {}
    for name, m in comp.items():
        res[name] = {"compute_time_us": m["compute_time_us"], "run_wall_time_s": m["run_wall_time_s"],
                     "real_time_factor": m["duration_s"] / m["run_wall_time_s"],
                     "closed_loop_cost": m["closed_loop_cost"], "closed_loop_cost_min": m["closed_loop_cost_min"],
                     "closed_loop_cost_max": m["closed_loop_cost_max"],
                     "closed_loop_cost_after_startup": m["closed_loop_cost_after_startup"],
                     "delay_compensation": m.get("delay_compensation"), "seeds": m["seeds"],
                     "cycles": m["cycles"]}
    res["ratios"] = {
        "exact_vs_explicit_compute_p50": ratio(res["exact"]["compute_time_us"]["p50"],
                                               res["explicit"]["compute_time_us"]["p50"]),
        "exact_vs_explicit_compute_p99": ratio(res["exact"]["compute_time_us"]["p99"],
                                               res["explicit"]["compute_time_us"]["p99"]),
    }
    cycles = load_cycle_record(run_dir(out, "exact", "estimator", comp["exact"]["seeds"][0]) / "cycles.csv")
    return res, states(cycles, run_rows(cycles))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results.json")
    ap.add_argument("--tree", type=Path, default=None,
                    help="tree for lookup/closed loop (default trees/clutch.npz, else the quick build)")
    ap.add_argument("--loop-seconds", type=float, default=10.0, help="real-time HIL seconds of loop_latency")
    ap.add_argument("--repeat", type=int, default=200, help="calls per state for the lookup/relay timing")
    ap.add_argument("--minlp-states", type=int, default=15, help="states for the MINLP timing (0: skip)")
    ap.add_argument("--minlp-time-limit", type=float, default=5.0)
    ap.add_argument("--no-minlp", action="store_true")
    ap.add_argument("--build-depth", type=int, default=7, help="max_depth of the quick build")
    ap.add_argument("--full", action="store_true", help="the sub-benchmarks' own default settings")
    ap.add_argument("--skip", default="", help="comma-separated sections to skip")
    ap.add_argument("--noise-seeds", type=int, default=1,
                    help="plant noise seeds 0..N-1 of the closed_loop section (default 1: it times the "
                         "controllers; qempc-hil compare evaluates them on 5)")
    args = ap.parse_args(argv)
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}

    doc: dict[str, Any] = {"host": {"python": platform.python_version(), "machine": platform.machine(),
                                    "cpus": os.cpu_count(), "load_average_start": list(os.getloadavg())},
                           "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
    t_all = time.perf_counter()
    short = not args.full
    if "plant_speed" not in skip:
        doc["plant_speed"] = run_sub("plant_speed", ["--sim-seconds", "3", "--plain-sim-seconds", "0.3",
                                                     "--steps", "5000", "--plain-steps", "300", "--repeat", "2"]
                                     if short else [], 1800)
    if "nip_speed" not in skip:
        doc["nip_speed"] = run_sub("nip_speed", ["--points", "200", "--enum-points", "5", "--boxes", "30"]
                                   if short else [], 3600)
    quick_tree = None
    if "quick_build" not in skip or (args.tree is None and not (ROOT / "trees" / "clutch.npz").exists()):
        doc["quick_build"], quick_tree = quick_build(args.build_depth)
    tree_path = args.tree or (ROOT / "trees" / "clutch.npz")
    if not tree_path.exists():
        tree_path = quick_tree
        doc["tree_note"] = "trees/clutch.npz not built: the quick-build tree is used for lookup and closed loop"
    doc["tree"] = str(tree_path)
    if "loop_latency" not in skip:
        doc["loop_latency"] = run_sub("loop_latency", ["--duration", str(args.loop_seconds), "--tree", str(tree_path)]
                                      if short else ["--tree", str(tree_path)], 3600)
    X = None
    if "closed_loop" not in skip:
        doc["closed_loop"], X = closed_loop(tree_path, max(1, args.noise_seeds))
    if "decision_time" not in skip:
        if X is None or len(X) == 0:
            from partition_tools.problems import load_problem

            X = load_problem(CONFIG).random_points(300, 0)
        n_minlp = 0 if args.no_minlp else args.minlp_states
        doc["decision_time"] = decision_timing(tree_path, X, args.repeat, n_minlp, args.minlp_time_limit)
    doc["host"]["load_average_end"] = list(os.getloadavg())
    doc["wall_s"] = time.perf_counter() - t_all
    text = json.dumps(doc, indent=2, sort_keys=False, default=str)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
