"""Run metrics computed from the recorded data only (so anyone can re-check them).

Inputs: the per-cycle record (:func:`runtime.cyclelog.load_cycle_record`) and,
in HIL runs, the plant's ground-truth recording (columns ``t, y, v, p_A, p_B,
z, u_cmd, u_applied, w_v`` of ``plant_emulator.recorder``; read here with
:func:`load_truth` without importing the emulator).

:func:`compute_metrics` returns the ``metrics.json`` dictionary:

- ``cycles``, ``duration_s`` (last minus first cycle time);
- ``min_position_m`` / ``max_position_m`` and ``constraint_violations``: from
  the truth (full 5th-order model) when given, else from the measured
  position; a violation is a truth sample outside ``[y_min, y_max]``;
- ``tracking_rms_m``, ``tracking_iae_m_s`` (sum of |r - y| Ts): reference
  and measured position of the triggered cycles;
- ``valve_switches`` (changes of the sent command), ``deadline_misses``,
  ``failsafe_cycles``, ``out_of_domain_cycles``, ``infeasible_cycles``,
  ``clamped_cycles``, ``watchdog_cycles`` (cycles without trigger frame),
  ``lost_frames``;
- ``compute_time_us``, ``reaction_latency_ms``, ``period_jitter_ms``
  (|period - Ts|): each ``{p50, p99, max}``;
- ``velocity_estimate_rms_m_s`` / ``_max_abs_m_s`` / ``_bias_m_s`` (mean):
  the estimate minus PlantTruth.Velocity of the same sample, over the cycles
  where both exist and the controller was running (the closed-loop difference
  between estimated and true velocity; ``qempc-runtime hil --velocity truth``
  runs the same loop on the true velocity for comparison).

NaN never reaches the JSON (``None`` instead).
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Mapping, Optional

import numpy as np

__all__ = ["compute_metrics", "percentiles", "load_truth", "write_metrics", "MODE_RUN",
           "MODE_FAILSAFE", "MODE_OUT_OF_DOMAIN", "MODE_INFEASIBLE"]

# ControllerStatus.Mode values of the DBC (checked against runtime.state.Mode in the tests)
MODE_INIT, MODE_RUN, MODE_FAILSAFE, MODE_OUT_OF_DOMAIN, MODE_INFEASIBLE, MODE_STOPPED = range(6)


def percentiles(values: Any) -> dict[str, Optional[float]]:
    """``{p50, p99, max}`` of the finite values (None when there are none)."""
    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"p50": None, "p99": None, "max": None}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}


def load_truth(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """A ground-truth recording (``.csv`` with a header row, or ``.npz``) as ``{column: array}``."""
    path = Path(path)
    if path.suffix.lower() == ".npz":
        with np.load(path, allow_pickle=False) as npz:
            return {k: np.asarray(npz[k], dtype=float) for k in npz.files}
    with open(path, newline="") as fh:
        header = fh.readline().strip().split(",")
        rows = [ln.split(",") for ln in fh.read().splitlines() if ln.strip()]
    arr = np.array(rows, dtype=float) if rows else np.empty((0, len(header)))
    return {name: arr[:, i] for i, name in enumerate(header)}


def _rms(a: np.ndarray) -> Optional[float]:
    return float(np.sqrt(np.mean(a * a))) if a.size else None


def compute_metrics(cycles: Mapping[str, np.ndarray], truth: Optional[Mapping[str, np.ndarray]] = None,
                    *, ts: float = 0.01, y_min: float = 0.0, y_max: float = 0.025) -> dict[str, Any]:
    """The metrics dictionary from a cycle record and an optional truth recording."""
    n = int(len(cycles["cycle"]))
    t = np.asarray(cycles["t"], dtype=float)
    mode = np.asarray(cycles["mode"], dtype=float)
    trig = np.asarray(cycles["trigger"], dtype=float) == 1
    y = np.asarray(cycles["y"], dtype=float)
    r = np.asarray(cycles["r"], dtype=float)
    u = np.asarray(cycles["u"], dtype=float)
    out: dict[str, Any] = {"cycles": n, "duration_s": float(t[-1] - t[0]) if n else 0.0}

    if truth is not None and len(truth.get("y", ())) > 0:
        yt = np.asarray(truth["y"], dtype=float)
        out["position_source"] = "truth"
        out["min_position_m"] = float(np.min(yt))
        out["max_position_m"] = float(np.max(yt))
        out["constraint_violations"] = int(np.count_nonzero((yt < y_min) | (yt > y_max)))
        out["truth_samples"] = int(yt.size)
    else:
        yf = y[np.isfinite(y)]
        out["position_source"] = "measured"
        out["min_position_m"] = float(yf.min()) if yf.size else None
        out["max_position_m"] = float(yf.max()) if yf.size else None
        out["constraint_violations"] = int(np.count_nonzero((yf < y_min) | (yf > y_max)))
        out["truth_samples"] = 0

    ok = trig & np.isfinite(y) & np.isfinite(r)
    err = (r - y)[ok]
    out["tracking_rms_m"] = _rms(err)
    out["tracking_iae_m_s"] = float(np.sum(np.abs(err)) * ts)
    out["tracking_max_abs_m"] = float(np.max(np.abs(err))) if err.size else None

    uf = u[np.isfinite(u)]
    out["valve_switches"] = int(np.count_nonzero(np.diff(uf) != 0)) if uf.size > 1 else 0
    out["deadline_misses"] = int(np.nansum(cycles["deadline_miss"]))
    out["failsafe_cycles"] = int(np.count_nonzero(mode == MODE_FAILSAFE))
    out["out_of_domain_cycles"] = int(np.count_nonzero(mode == MODE_OUT_OF_DOMAIN))
    out["infeasible_cycles"] = int(np.count_nonzero(mode == MODE_INFEASIBLE))
    out["clamped_cycles"] = int(np.nansum(cycles["clamped"]))
    out["watchdog_cycles"] = int(np.count_nonzero(~trig))
    out["lost_frames"] = int(np.nansum(cycles["lost"]))

    out["compute_time_us"] = percentiles(cycles["compute_us"])
    out["reaction_latency_ms"] = percentiles(np.asarray(cycles["latency_ms"], dtype=float)[trig])
    period = np.asarray(cycles["period_ms"], dtype=float)
    out["period_jitter_ms"] = percentiles(np.abs(period - 1e3 * ts))

    v = np.asarray(cycles["v"], dtype=float)
    vt = np.asarray(cycles["v_true"], dtype=float)
    running = np.isin(mode, (MODE_RUN, MODE_OUT_OF_DOMAIN, MODE_INFEASIBLE))
    sel = running & np.isfinite(v) & np.isfinite(vt)
    dv = (v - vt)[sel]
    out["velocity_estimate_rms_m_s"] = _rms(dv)
    out["velocity_estimate_max_abs_m_s"] = float(np.max(np.abs(dv))) if dv.size else None
    out["velocity_estimate_bias_m_s"] = float(np.mean(dv)) if dv.size else None
    out["velocity_estimate_samples"] = int(dv.size)
    return _clean(out)


def _clean(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_metrics(metrics: Mapping[str, Any], path: str | os.PathLike) -> Path:
    """Write ``metrics.json`` (sorted keys, no NaN)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
        json.dump(_clean(dict(metrics)), fh, indent=2, sort_keys=True, allow_nan=False)
        fh.write("\n")
    return path


class RunningStats:
    """Percentiles of a per-cycle quantity during a run (p50/p99/max).

    Keeps every value up to ``capacity`` (default about 2.8 h at 100 Hz), then
    a uniform reservoir sample of that size; ``max`` and ``count`` stay exact.
    """

    __slots__ = ("capacity", "values", "count", "max", "_rng")

    def __init__(self, capacity: int = 1_000_000) -> None:
        from array import array

        self.capacity = int(capacity)
        self.values = array("d")
        self.count = 0
        self.max = -math.inf
        self._rng = None

    def add(self, value: float) -> None:
        if value != value:  # NaN
            return
        self.count += 1
        if value > self.max:
            self.max = value
        if len(self.values) < self.capacity:
            self.values.append(value)
            return
        if self._rng is None:
            import random

            self._rng = random.Random(0)
        j = self._rng.randrange(self.count)
        if j < self.capacity:
            self.values[j] = value

    def summary(self) -> dict[str, Optional[float]]:
        if not self.count:
            return {"p50": None, "p99": None, "max": None}
        out = percentiles(np.frombuffer(self.values, dtype=float))
        out["max"] = float(self.max)
        return out
