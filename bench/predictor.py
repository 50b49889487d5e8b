"""Accuracy and cost of the cheap valve-delay predictor (issue 23 item 2) against today's.

Offline: every recorded state ``(y, v, p_A)`` of ``cycles.csv`` files (e.g. of a ``qempc-hil
suite`` directory), predicted over the valve delay with each valve command (VENT, HOLD, FILL) by
today's predictor (event-aware RK4, 0.25 ms sub-steps) and by a candidate scheme; reports the
error (max, p99, mean) per state component, and the model evaluations per prediction.

Closed loop: ``--suites BASE CHEAP`` reads two ``qempc-hil suite`` directories (same profiles,
seeds and controller) and prints the cost ratio CHEAP / BASE per profile (mean [min, max] over
seeds), the geometric mean and the constraint violations.

    .venv/bin/python bench/predictor.py --cycles 'tmp/pred/base_A/*/explicit/seed0/cycles.csv'
    .venv/bin/python bench/predictor.py --suites tmp/pred/base_A tmp/pred/ros4_2_A
"""
from __future__ import annotations

import argparse
import csv
import glob
import json
import math
import os
import sys
from typing import Callable

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from plant_emulator.params import I_SIGM, ClutchParams  # noqa: E402
from plant_emulator.physics import FILL, FRICTION_REFINE, HOLD, VENT, _simplified_rk4  # noqa: E402
from plant_emulator.predictor import ClutchPredictor, _ros4  # noqa: E402

COMMANDS = (("VENT", VENT), ("HOLD", HOLD), ("FILL", FILL))


def load_states(patterns: list[str]) -> np.ndarray:
    """The finite ``(y, v, p_A)`` rows of every cycles.csv matching ``patterns``, shape (n, 3)."""
    rows = []
    for pattern in patterns:
        for path in sorted(glob.glob(pattern)):
            with open(path, newline="") as fh:
                for r in csv.DictReader(fh):
                    rows.append((float(r["y"]), float(r["v"]), float(r["p_A"])))
    states = np.array(rows, dtype=float).reshape(-1, 3)
    return states[np.isfinite(states).all(axis=1)]


def rk4_evaluations(y: float, v: float, p_a: float, u: int, duration: float, n_sub: int,
                    prm: np.ndarray) -> int:
    """Model evaluations of today's event-aware RK4 (mirrors ``simplified_step``'s refinement)."""
    h = duration / n_sub
    sig = float(prm[I_SIGM])
    evals = 0
    for _ in range(n_sub):
        y1, v1, p1 = _simplified_rk4(y, v, p_a, u, h, prm)
        evals += 4
        lo, hi = min(v, v1), max(v, v1)
        if hi - lo > 0.5 * sig and hi > -2.0 * sig and lo < 2.0 * sig:
            for _ in range(FRICTION_REFINE):
                y, v, p_a = _simplified_rk4(y, v, p_a, u, h / FRICTION_REFINE, prm)
            evals += 4 * FRICTION_REFINE
        else:
            y, v, p_a = y1, v1, p1
    return evals


def ros4_evaluations(y: float, v: float, p_a: float, u: int, duration: float, n_sub: int,
                     prm: np.ndarray, refine: int) -> int:
    """Model evaluations of ``ros4_step`` (3 per step, each step with one Jacobian)."""
    h = duration / n_sub
    sig = float(prm[I_SIGM])
    steps, refined = 0, False
    for _ in range(n_sub):
        y1, v1, p1 = _ros4(y, v, p_a, u, h, prm)
        steps += 1
        lo, hi = min(v, v1), max(v, v1)
        if refine > 1 and not refined and hi - lo > 0.5 * sig and hi > -2.0 * sig and lo < 2.0 * sig:
            refined = True
            for _ in range(refine):
                y, v, p_a = _ros4(y, v, p_a, u, h / refine, prm)
            steps += refine
        else:
            y, v, p_a = y1, v1, p1
    return 3 * steps


def predict_all(fn: Callable, states: np.ndarray, duration: float) -> np.ndarray:
    """Predictions of ``fn`` for every state and command, shape (n, 3 commands, 3)."""
    out = np.empty((len(states), len(COMMANDS), 3))
    for i, (y, v, p) in enumerate(states):
        for j, (_, u) in enumerate(COMMANDS):
            out[i, j] = fn(y, v, p, u, duration)
    return out


def accuracy(patterns: list[str], schemes: list[tuple[str, int, int | None]]) -> None:
    """Print the prediction error of each ``(scheme, substeps, refine)`` against today's predictor."""
    params = ClutchParams()
    states = load_states(patterns)
    duration = params.valve_delay
    ref_pred = ClutchPredictor(params)
    print(f"{len(states)} recorded states x {len(COMMANDS)} commands, prediction over {duration * 1e3:g} ms")
    ref = predict_all(ref_pred.predict, states, duration)
    prm = params.as_array()
    n_ref = ref_pred.substeps(duration)
    evals = np.array([[rk4_evaluations(y, v, p, u, duration, n_ref, prm) for _, u in COMMANDS]
                      for y, v, p in states])
    print(f"today's rk4 ({n_ref} sub-steps, event refinement): model evaluations per prediction "
          f"mean {evals.mean():.1f}, max {evals.max()}, refined in {np.mean(evals > 4 * n_ref):.1%}")
    print("| scheme | sub-steps | refine | model evaluations | cmd | y max / p99 [um] | v max / p99 [mm/s] | p_A max / p99 [Pa] |")
    print("|---|---|---|---|---|---|---|---|")
    for scheme, n, refine in schemes:
        pred = ClutchPredictor(params, scheme=scheme, substeps=n, refine=refine)
        got = predict_all(pred.predict, states, duration)
        err = np.abs(got - ref)
        if scheme == "ros4":
            def count(y, v, p, u):
                return ros4_evaluations(y, v, p, u, duration, n, prm, pred.refine)
        else:
            def count(y, v, p, u):
                return rk4_evaluations(y, v, p, u, duration, n, prm)
        evs = np.array([[count(y, v, p, u) for _, u in COMMANDS] for y, v, p in states])
        ev = f"{evs.mean():.1f} (max {evs.max()})"
        for j, (name, _) in enumerate(list(COMMANDS) + [("all", None)]):
            e = err if name == "all" else err[:, j:j + 1]
            cells = []
            for k, scale in ((0, 1e6), (1, 1e3), (2, 1.0)):
                c = e[:, :, k].ravel() * scale
                cells.append(f"{c.max():.3g} / {np.percentile(c, 99):.3g}")
            print(f"| {scheme} | {n} | {'-' if refine is None else refine} | {ev} | {name} | " + " | ".join(cells) + " |")


def _per_seed(suite: str) -> dict[str, list[dict]]:
    with open(os.path.join(suite, "suite.json")) as fh:
        profiles = json.load(fh)["profiles"]
    out = {}
    for name in profiles:
        with open(os.path.join(suite, name.replace(":", "-"), "comparison.json")) as fh:
            out[name] = json.load(fh)["explicit"]["per_seed"]
    return out


def closed_loop(base: str, cheap: str) -> None:
    """Print the closed-loop cost ratio cheap / base per profile and seed summary."""
    b, c = _per_seed(base), _per_seed(cheap)
    print("| profile | cost ratio mean [min, max] | violations base / cheap | switches base / cheap |")
    print("|---|---|---|---|")
    logs = []
    for name in b:
        ratios = [cs["closed_loop_cost"] / bs["closed_loop_cost"] for bs, cs in zip(b[name], c[name])]
        vb = sum(s["constraint_violations"] for s in b[name])
        vc = sum(s["constraint_violations"] for s in c[name])
        sb = np.mean([s["valve_switches"] for s in b[name]])
        sc = np.mean([s["valve_switches"] for s in c[name]])
        logs.extend(math.log(r) for r in ratios)
        print(f"| {name} | {np.mean(ratios):.4f} [{min(ratios):.4f}, {max(ratios):.4f}] | {vb} / {vc} | "
              f"{sb:.1f} / {sc:.1f} |")
    print(f"geometric mean over profiles and seeds: {math.exp(np.mean(logs)):.4f} ({len(logs)} runs), "
          f"best run {math.exp(min(logs)):.4f}, worst run {math.exp(max(logs)):.4f}")


def main(argv: list[str] | None = None) -> int:
    """Command line (see the module doc)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", nargs="*", default=[], help="glob(s) of cycles.csv files")
    ap.add_argument("--schemes", default="ros4:1:0,ros4:2:0,ros4:1:2,ros4:2:2,ros4:2:4,ros4:3:4,rk4:5",
                    help="comma-separated scheme:substeps[:refine] candidates")
    ap.add_argument("--suites", nargs=2, metavar=("BASE", "CHEAP"), help="two qempc-hil suite directories")
    args = ap.parse_args(argv)
    if args.cycles:
        schemes = []
        for item in args.schemes.split(","):
            parts = item.split(":")
            schemes.append((parts[0], int(parts[1]), int(parts[2]) if len(parts) > 2 else None))
        accuracy(args.cycles, schemes)
    if args.suites:
        closed_loop(*args.suites)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
