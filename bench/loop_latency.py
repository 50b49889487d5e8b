"""Real-time HIL benchmark of the control loop: compute time, reaction latency, deadline misses.

A realtime-clock test-bench run (``hil.run.run_hil``: the runtime loop, the plant
emulator and the TCU reference player in one process on python-can's virtual
bus, each node with its own bus object) of ``--duration`` seconds (default 60)
with the clutch-typical profile repeated, then a micro-benchmark of the bare
tree lookup on the states the loop actually saw. Prints one JSON document:

- ``compute_time_us``: per cycle, state build (Kalman update, the valve-delay
  prediction of ``[predictor]``, x~, domain check) + tree lookup + mode
  resolution (the loop's own measurement); ``delay_compensation``: the
  predictor and delay used (None: off);
- ``lookup_us``: ``TreeArtifact.evaluate`` alone (median of repeated calls per
  recorded state - the state the controller was given, predicted over the
  valve delay when compensated -, then percentiles over the states);
- ``reaction_latency_ms``: ClutchPosition frame timestamp (virtual bus: the
  plant's send time) to the ValveCommand frame sent, which includes the frame
  transfer between threads, decoding every queued frame and waiting at most
  ``sync_wait`` for the same sample's pressure frame;
- ``period_jitter_ms``, ``deadline_misses`` (reaction later than
  ``[loop] reaction_deadline`` = 5 ms), ``watchdog_cycles``, ``failsafe_cycles``,
  the plant clock's overruns and whether the targets are met
  (lookup p99 < 50 us, reaction latency p99 < 1 ms, no deadline misses).

Usage: ``python bench/loop_latency.py [--duration 60] [--tree trees/clutch.npz] [--rt]``.
Without ``--tree`` it uses trees/clutch.npz when present, else a tiny test tree
(reported in the JSON). ``--rt`` applies the ``[rt]`` settings (SCHED_FIFO,
mlockall; refused ones are reported). Timing depends on the machine and its load.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Optional

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

TARGETS = {"lookup_p99_us": 50.0, "reaction_latency_p99_ms": 1.0, "deadline_misses": 0}


def repeated_profile(name: str, duration: float):
    """The built-in profile ``name`` repeated back to back until ``duration``."""
    from hil.profiles import ReferenceProfile, load_profile

    base = load_profile(name)
    points, t0 = [], 0.0
    while t0 < duration:
        steps = set(base.steps)
        seen_step = set()
        for t, r in zip(base.times, base.values):
            if t in steps and t not in seen_step:   # the first of the two points of a step
                seen_step.add(t)
                continue
            kind = "step" if t in steps or (t == 0.0 and t0 > 0.0) else "ramp"
            points.append((t0 + t, r, kind))
        t0 += base.duration
    pts = [p for p in points if p[0] <= duration]
    return ReferenceProfile.from_breakpoints(f"{name} x{int(np.ceil(duration / base.duration))}", pts,
                                             duration, source="bench")


def lookup_timing(tree, states: np.ndarray, repeat: int = 21) -> dict:
    import timeit

    ev = tree.evaluate
    per_state = []
    for x in states:
        xs = [float(v) for v in x]
        t = timeit.repeat(lambda: ev(xs), number=20, repeat=repeat)
        per_state.append(1e6 * float(np.median(t)) / 20)
    a = np.array(per_state)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max()),
            "states": int(a.size)}


def parse_args(argv=None) -> argparse.Namespace:
    """The command line of the benchmark (a note on stderr when shorter than 60 s)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=60.0, help="seconds of real-time HIL (default 60)")
    ap.add_argument("--tree", type=Path, default=None, help="tree artifact (default trees/clutch.npz)")
    ap.add_argument("--profile", default="clutch-typical", help="built-in profile to repeat")
    ap.add_argument("--out", type=Path, default=None, help="keep the run's files here (default: temp dir)")
    ap.add_argument("--rt", action="store_true", help="apply the [rt] real-time settings")
    ap.add_argument("--bus-log", default="bus.blf", help="bus log file name (default bus.blf)")
    args = ap.parse_args(argv)
    if args.duration < 60.0:
        print(f"note: --duration {args.duration} s is shorter than the 60 s of the benchmark", file=sys.stderr)
    return args


def resolve_tree(tree: Optional[Path], out: Path) -> Optional[tuple[Path, str]]:
    """(tree path, note for the JSON): ``tree``, else trees/clutch.npz, else a tiny test tree written to
    ``out``; None (after an error message) when the given ``tree`` does not exist."""
    tree_path = tree or (ROOT / "trees" / "clutch.npz")
    tree_note = str(tree_path)
    if not tree_path.exists():
        if tree is not None:
            print(f"error: {tree_path}: no such file", file=sys.stderr)
            return None
        from support import write_tiny_tree

        tree_path = write_tiny_tree(out / "tiny-tree.npz")
        tree_note = "tiny test tree (trees/clutch.npz not built yet)"
    return tree_path, tree_note


def recorded_states(cycles) -> np.ndarray:
    """The controller states of the cycles with a leaf (at most 2000, evenly spread)."""
    from runtime.cyclelog import controller_state

    x = controller_state(cycles)
    ok = np.all(np.isfinite(x), axis=1) & (cycles["leaf"] >= 0)
    states = x[ok]
    if len(states) > 2000:
        states = states[np.linspace(0, len(states) - 1, 2000).astype(int)]
    return states


def main(argv=None) -> int:
    """Run the benchmark and print its JSON document; 2 when the given tree does not exist."""
    args = parse_args(argv)

    from hil.run import RunOptions, run_hil
    from runtime.config import load_problem_config, load_runtime_config
    from runtime.cyclelog import load_cycle_record
    from runtime.tree import TreeArtifact

    problem = load_problem_config(ROOT / "configs" / "clutch.toml")
    runtime = load_runtime_config(ROOT / "configs" / "runtime.toml")
    if args.rt:
        runtime = runtime.replace(rt__enabled=True)
    tmp = None
    out = args.out
    if out is None:
        tmp = tempfile.TemporaryDirectory(prefix="qempc-bench-")
        out = Path(tmp.name)
    resolved = resolve_tree(args.tree, out)
    if resolved is None:
        return 2
    tree_path, tree_note = resolved

    profile = repeated_profile(args.profile, args.duration)
    wall0 = time.perf_counter()
    res = run_hil(RunOptions(tree=tree_path, profile=profile, out_dir=out, clock="realtime", problem=problem,
                             runtime=runtime, bus_log=args.bus_log, plot=False))
    wall = time.perf_counter() - wall0
    cycles = load_cycle_record(out / "cycles.csv")
    tree = TreeArtifact.load(tree_path)
    lookup = lookup_timing(tree, recorded_states(cycles))
    print(json.dumps(result_document(res, wall, tree, tree_note, lookup), indent=2))
    if tmp is not None:
        tmp.cleanup()
    return 0


def result_document(res, wall: float, tree, tree_note: str, lookup: dict) -> dict[str, Any]:
    """The JSON document of the benchmark from the run's result, its wall time and the lookup timing."""
    m = res.metrics
    clock = res.summary.get("clock", {})
    return {
        "benchmark": "loop_latency",
        "duration_s": m["duration_s"],
        "wall_time_s": wall,
        "cycles": m["cycles"],
        "tree": tree_note,
        "regions": tree.n_leaves,
        "depth": tree.depth,
        "compute_time_us": m["compute_time_us"],
        "delay_compensation": res.summary["loop"].get("delay_compensation"),
        "lookup_us": lookup,
        "reaction_latency_ms": m["reaction_latency_ms"],
        "period_jitter_ms": m["period_jitter_ms"],
        "deadline_misses": m["deadline_misses"],
        "watchdog_cycles": m["watchdog_cycles"],
        "failsafe_cycles": m["failsafe_cycles"],
        "plant_overruns": clock.get("overruns"),
        "plant_max_lateness_ms": None if clock.get("max_lateness") is None else 1e3 * clock["max_lateness"],
        "tracking_rms_m": m["tracking_rms_m"],
        "constraint_violations": m["constraint_violations"],
        "rt": res.summary["loop"].get("rt"),
        "targets": TARGETS,
        "met": {
            "lookup_p99_us": lookup["p99"] < TARGETS["lookup_p99_us"],
            "compute_p99_us": (m["compute_time_us"]["p99"] or 0.0) < TARGETS["lookup_p99_us"],
            "reaction_latency_p99_ms": (m["reaction_latency_ms"]["p99"] or 1e9) < TARGETS["reaction_latency_p99_ms"],
            "deadline_misses": m["deadline_misses"] == TARGETS["deadline_misses"],
        },
        "platform": {"python": platform.python_version(), "machine": platform.machine(),
                     "cpus": os.cpu_count(), "load_avg": os.getloadavg() if hasattr(os, "getloadavg") else None},
    }


if __name__ == "__main__":
    sys.exit(main())
