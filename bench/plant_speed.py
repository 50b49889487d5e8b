"""Speed of the clutch physics, compiled (numba) and plain Python; prints JSON.

- full model: real-time factor (simulated s per wall s) of ``full_advance``
  (RK4, dt = DT_FULL) driven in 1 ms chunks, like the plant node, over a mixed
  FILL/HOLD/VENT sequence, after warm-up; target >= 100.
- 3rd-order model: ``simplified_step`` calls (one Ts = 0.01 s, 20 sub-steps)
  per second from random states of the design box with random valve states.

The plain-Python numbers come from a subprocess with QEMPC_NO_JIT=1.

    .venv/bin/python bench/plant_speed.py [--sim-seconds 10] [--plain-sim-seconds 10]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np

#: A mixed valve pattern (u, duration) of 0.96 s that keeps the piston at 8-16 mm.
PATTERN = ([(3, 0.02), (2, 0.03)] * 2 + [(1, 0.05), (2, 0.02)] * 2) * 4


def full_model_rtf(sim_seconds: float, chunk: float, repeat: int) -> float:
    """Best real-time factor of ``full_advance`` over ``sim_seconds`` in ``chunk`` calls."""
    from plant_emulator import physics as ph
    from plant_emulator.params import ClutchParams

    params = ClutchParams()
    prm = params.as_array()
    y0 = 0.008
    x0 = np.array([y0, 0.0, params.P_0 + ph.clutch_load(y0, prm) / params.A_A, params.P_0, 0.0])
    chunks: list[int] = []
    while len(chunks) * chunk < sim_seconds - 1e-9:
        for u, d in PATTERN:
            chunks.extend([u] * round(d / chunk))
    chunks = chunks[:round(sim_seconds / chunk)]
    x = x0.copy()
    ph.full_advance(x, 3, chunk, ph.DT_FULL, prm)  # warm-up (compile or load the cache)
    best = float("inf")
    for _ in range(repeat):
        x = x0.copy()
        t = time.perf_counter()
        for u in chunks:
            ph.full_advance(x, u, chunk, ph.DT_FULL, prm)
        best = min(best, time.perf_counter() - t)
    assert 0.0 < x[0] < params.y_stop_max, "the pattern should keep the piston inside the stroke"
    return len(chunks) * chunk / best


def simplified_steps_per_s(n_steps: int, repeat: int) -> float:
    """Best ``simplified_step`` calls per second (Ts = 0.01 s, 20 sub-steps)."""
    from plant_emulator import physics as ph
    from plant_emulator.params import ClutchParams

    params = ClutchParams()
    prm = params.as_array()
    rng = np.random.default_rng(0)
    y = (rng.uniform(0.0001, 0.024, n_steps) - rng.uniform(-0.005, 0.005, n_steps)).tolist()
    v = rng.uniform(-0.05, 0.15, n_steps).tolist()
    p = rng.uniform(params.P_0, params.P_S, n_steps).tolist()
    u = rng.integers(1, 4, n_steps).tolist()
    ph.simplified_step(y[0], v[0], p[0], u[0], 0.01, 20, prm)  # warm-up
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        for i in range(n_steps):
            ph.simplified_step(y[i], v[i], p[i], u[i], 0.01, 20, prm)
        best = min(best, time.perf_counter() - t)
    return n_steps / best


def measure(sim_seconds: float, n_steps: int, repeat: int) -> dict:
    """Both numbers in this process (compiled unless QEMPC_NO_JIT=1)."""
    from plant_emulator import _jit

    return {"jit": _jit.HAVE_NUMBA, "simulated_s": sim_seconds,
            "full_rtf": full_model_rtf(sim_seconds, 1e-3, repeat),
            "full_rtf_10ms_chunks": full_model_rtf(sim_seconds, 1e-2, repeat),
            "simplified_steps": n_steps, "simplified_steps_per_s": simplified_steps_per_s(n_steps, repeat)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim-seconds", type=float, default=10.0, help="simulated time, compiled full model")
    ap.add_argument("--plain-sim-seconds", type=float, default=10.0, help="simulated time, plain Python")
    ap.add_argument("--steps", type=int, default=20000, help="simplified steps, compiled")
    ap.add_argument("--plain-steps", type=int, default=2000, help="simplified steps, plain Python")
    ap.add_argument("--repeat", type=int, default=3, help="repetitions (best is reported)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(measure(args.sim_seconds, args.steps, args.repeat)))
        return 0
    from plant_emulator import physics as ph

    compiled = measure(args.sim_seconds, args.steps, args.repeat)
    proc = subprocess.run([sys.executable, __file__, "--worker", "--sim-seconds", str(args.plain_sim_seconds),
                           "--steps", str(args.plain_steps), "--repeat", "1"],
                          env=dict(os.environ, QEMPC_NO_JIT="1"), capture_output=True, text=True, check=True)
    plain = json.loads(proc.stdout)
    try:
        import numba
        numba_version = numba.__version__
    except ImportError:  # pragma: no cover
        numba_version = None
    report = {
        "full_model": {
            "dt": ph.DT_FULL, "chunk_s": 1e-3,
            "compiled_rtf": round(compiled["full_rtf"], 1),
            "compiled_rtf_10ms_chunks": round(compiled["full_rtf_10ms_chunks"], 1),
            "compiled_simulated_s": compiled["simulated_s"],
            "plain_rtf": round(plain["full_rtf"], 2),
            "plain_simulated_s": plain["simulated_s"],
            "speedup": round(compiled["full_rtf"] / plain["full_rtf"], 1),
            "target_rtf": 100.0,
            "meets_target": compiled["full_rtf"] >= 100.0,
        },
        "simplified_model": {
            "ts": 0.01, "n_sub": 20,
            "compiled_steps_per_s": round(compiled["simplified_steps_per_s"]),
            "plain_steps_per_s": round(plain["simplified_steps_per_s"]),
            "speedup": round(compiled["simplified_steps_per_s"] / plain["simplified_steps_per_s"], 1),
        },
        "compiled_jit": compiled["jit"], "plain_jit": plain["jit"],
        "numba": numba_version, "python": platform.python_version(), "machine": platform.machine(),
        "cpus": os.cpu_count(),
    }
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
