"""Benchmark of the exact NIP solver and Procedure 2 on the clutch problem; prints JSON.

* a calibration of the model step time (start and end of the run) and the
  load average: on a shared machine divide times by the step time to compare;
* per-point solve time of ``solve_points`` (one call per point, so the Python
  call overhead is included) over ``--points`` random points of X (seeded), and
  the batch throughput with 1 and 2 threads;
* full enumeration (``enumerate_all``, all 3^10 sequences) on the first
  ``--enum-points`` of those points, and the ratio to the branch and bound on
  the same points;
* Procedure 2 per box on ``--boxes`` random small boxes whose 25 Procedure-1
  points (centre, 16 vertices, 8 facet centres) are all feasible, exact and
  with ``gap_limit = P * eps_bar`` (eps_bar = max(0.001, 0.02 min V*)); and the
  point solve time of those points warm-started from the box centre's optimum.

Usage: ``python bench/nip_speed.py [--config configs/clutch.toml] [--points 1000] ...``
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from partition_tools.points import box_points as procedure1_points  # noqa: E402
from partition_tools.problems import load_problem  # noqa: E402
from partition_tools.solver import (enumerate_all, evaluate_sequences, procedure2,  # noqa: E402
                                    procedure3, solve_points, warmup)


def stats_ms(seconds) -> dict:
    a = np.asarray(seconds, dtype=float) * 1e3
    if a.size == 0:
        return {}
    return {"median": round(float(np.median(a)), 4), "p95": round(float(np.percentile(a, 95)), 4),
            "max": round(float(a.max()), 4), "mean": round(float(a.mean()), 4), "n": int(a.size)}


def time_each(problem, X, warm=None):
    times, nodes, feas = [], [], []
    for p in range(X.shape[0]):
        w = None if warm is None else warm[p:p + 1]
        t0 = time.perf_counter()
        s = solve_points(problem, X[p:p + 1], warm=w)
        times.append(time.perf_counter() - t0)
        nodes.append(int(s.nodes[0]))
        feas.append(bool(s.feasible[0]))
    return np.array(times), np.array(nodes), np.array(feas)


def step_time_us(problem, rng) -> float:
    """Calibration: wall time of one model step (plus cost terms) right now, in us."""
    X = problem.random_points(300, rng)
    K = np.repeat(problem.levels[:, None], problem.horizon, axis=1)
    evaluate_sequences(problem, K, X[:2])
    t0 = time.perf_counter()
    evaluate_sequences(problem, K, X)
    return (time.perf_counter() - t0) / (K.shape[0] * X.shape[0] * problem.horizon) * 1e6


#: Box sizes of the Procedure 2 section, as fractions of X per dimension.
BOX_FRACTIONS = [1 / 8, 1 / 16, 1 / 32, 1 / 64, 1 / 128]


def parse_args(argv=None) -> argparse.Namespace:
    """The command line of the benchmark."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "clutch.toml"))
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--enum-points", type=int, default=50)
    ap.add_argument("--boxes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    return ap.parse_args(argv)


def batch_throughput(problem, X: np.ndarray) -> tuple[dict, Any]:
    """ms per point of one ``solve_points`` call on all of X with 1 and 2 threads; and the last solution."""
    batch = {}
    for threads in (1, 2):
        t0 = time.perf_counter()
        sb = solve_points(problem, X, threads=threads)
        batch[f"threads_{threads}"] = round((time.perf_counter() - t0) / X.shape[0] * 1e3, 4)
    return batch, sb


def enumeration(problem, X: np.ndarray, sb, m: int) -> tuple[np.ndarray, list, bool]:
    """Times and nodes of ``enumerate_all`` on the first m points; whether it agrees with ``sb``."""
    t_enum = []
    n_enum = []
    agree = True
    for p in range(m):
        t0 = time.perf_counter()
        e = enumerate_all(problem, X[p:p + 1])
        t_enum.append(time.perf_counter() - t0)
        n_enum.append(int(e.nodes[0]))
        agree &= bool(e.feasible[0] == sb.feasible[p] and (not e.feasible[0] or e.V[0] == sb.V[p])
                      and np.array_equal(e.U[0], sb.U[p]))
    return np.array(t_enum), n_enum, agree


def procedure2_boxes(problem, rng: np.random.Generator, n_boxes: int) -> dict[str, Any]:
    """Procedure 2 (exact and with the gap limit) and the point solves on random small feasible boxes."""
    W = problem.box_hi - problem.box_lo
    acc = {"boxes": 0, "t_p2": [], "t_p2_lim": [], "n_p2": [], "statuses": {}, "fast": 0,
          "t_warm_pts": [], "t_cold_pts": []}
    attempts = 0
    while acc["boxes"] < n_boxes and attempts < 20 * n_boxes:
        attempts += 1
        size = W * rng.choice(BOX_FRACTIONS)
        lo = problem.box_lo + rng.random(W.size) * (W - size)
        Xb = procedure1_points(lo, lo + size)
        # point solves warm-started from the centre (the builder's situation)
        tc, _, _ = time_each(problem, Xb)
        centre = solve_points(problem, Xb[:1])
        s = solve_points(problem, Xb)
        if not s.feasible.all():
            continue
        tw, _, _ = time_each(problem, Xb[1:], warm=np.repeat(centre.U, Xb.shape[0] - 1, axis=0))
        acc["t_cold_pts"].extend(tc[1:])
        acc["t_warm_pts"].extend(tw)
        acc["boxes"] += 1
        _procedure2_box(problem, Xb, s, acc)
    return acc


def _procedure2_box(problem, Xb: np.ndarray, s, acc: dict[str, Any]) -> None:
    """Time Procedure 2 on one box, exact and with ``gap_limit = P * eps_bar``, into ``acc``."""
    eps_bar = max(0.001, 0.02 * float(s.V.min()))
    t0 = time.perf_counter()
    r = procedure2(problem, Xb, s.V, U=s.U)
    acc["t_p2"].append(time.perf_counter() - t0)
    acc["n_p2"].append(r.nodes)
    acc["fast"] += int(r.nodes == Xb.shape[0] * problem.horizon and r.gap == 0.0)
    t0 = time.perf_counter()
    rl = procedure2(problem, Xb, s.V, U=s.U, gap_limit=Xb.shape[0] * eps_bar)
    acc["t_p2_lim"].append(time.perf_counter() - t0)
    acc["statuses"][rl.status] = acc["statuses"].get(rl.status, 0) + 1
    # the limited run takes Algorithm 1's decision (eps_0 <= eps_bar ?) identically
    assert (procedure3(r.J, s.V) <= eps_bar) == (procedure3(rl.J, s.V) <= eps_bar)


def nip_section(X: np.ndarray, t_bnb: np.ndarray, n_bnb: np.ndarray, f_bnb: np.ndarray,
                batch: dict) -> dict[str, Any]:
    """The ``nip`` section of the report: branch and bound per point and in batch."""
    return {
        "points": int(X.shape[0]),
        "feasible_fraction": round(float(f_bnb.mean()), 4),
        "per_point_ms": stats_ms(t_bnb),
        "per_point_ms_feasible": stats_ms(t_bnb[f_bnb]),
        "per_point_ms_infeasible": stats_ms(t_bnb[~f_bnb]),
        "nodes_all": {"median": float(np.median(n_bnb)), "mean": round(float(n_bnb.mean()), 1)},
        "nodes_feasible": {"median": float(np.median(n_bnb[f_bnb])),
                           "p95": float(np.percentile(n_bnb[f_bnb], 95)),
                           "max": int(n_bnb.max())},
        "batch_ms_per_point": batch,
        "target_median_ms": 1.0,
        "meets_target": bool(np.median(t_bnb) * 1e3 <= 1.0),
    }


def enumeration_section(m: int, t_enum: np.ndarray, n_enum: list, agree: bool,
                        t_bnb: np.ndarray) -> dict[str, Any]:
    """The ``enumeration`` section of the report, with the ratio to the branch and bound."""
    med_bnb_subset = float(np.median(t_bnb[:m]))
    return {
        "points": m,
        "per_point_ms": stats_ms(t_enum),
        "nodes_median": float(np.median(n_enum)),
        "agrees_with_bnb": bool(agree),
        "bnb_per_point_ms_same_points": stats_ms(t_bnb[:m]),
        "ratio_median_enum_over_bnb": round(float(np.median(t_enum)) / med_bnb_subset, 1),
        "ratio_total_enum_over_bnb": round(float(t_enum.sum() / t_bnb[:m].sum()), 1),
    }


def procedure2_section(problem, p2: dict[str, Any]) -> dict[str, Any]:
    """The ``procedure2`` section of the report."""
    n = (problem.box_hi - problem.box_lo).size
    return {
        "boxes": p2["boxes"], "points_per_box": 1 + 2 ** n + 2 * n,
        "box_fractions_of_X": BOX_FRACTIONS,
        "per_box_ms_exact": stats_ms(p2["t_p2"]),
        "fast_path_fraction": round(p2["fast"] / max(p2["boxes"], 1), 3),
        "nodes_exact_median": float(np.median(p2["n_p2"])) if p2["n_p2"] else None,
        "per_box_ms_gap_limit": stats_ms(p2["t_p2_lim"]),
        "gap_limit_status_counts": p2["statuses"],
        "point_solve_ms_cold": stats_ms(p2["t_cold_pts"]),
        "point_solve_ms_warm_from_centre": stats_ms(p2["t_warm_pts"]),
    }


def main(argv=None) -> dict:
    """Run the benchmark, print its JSON document and return it."""
    args = parse_args(argv)
    problem = load_problem(args.config)
    t0 = time.perf_counter()
    warmup(problem)
    t_warm = time.perf_counter() - t0
    rng = np.random.default_rng(args.seed)
    X = problem.random_points(args.points, rng)
    step_us = [step_time_us(problem, np.random.default_rng(1))]
    t_bnb, n_bnb, f_bnb = time_each(problem, X)  # branch and bound, one call per point
    batch, sb = batch_throughput(problem, X)
    m = min(args.enum_points, X.shape[0])
    t_enum, n_enum, agree = enumeration(problem, X, sb, m)
    p2 = procedure2_boxes(problem, rng, args.boxes)
    step_us.append(step_time_us(problem, np.random.default_rng(1)))
    out = {
        "benchmark": "nip_speed",
        "problem": problem.name, "problem_hash": problem.hash(), "horizon": problem.horizon,
        "levels": problem.levels.tolist(), "seed": args.seed,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "numba": __import__("numba").__version__},
        "warmup_s": round(t_warm, 3),
        "model_step_us_start_end": [round(x, 3) for x in step_us],
        "load_average_1min": round(os.getloadavg()[0], 2),
        "nip": nip_section(X, t_bnb, n_bnb, f_bnb, batch),
        "enumeration": enumeration_section(m, t_enum, n_enum, agree, t_bnb),
        "procedure2": procedure2_section(problem, p2),
    }
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
