"""Run metrics computed from the recorded data only (so anyone can re-check them).

Inputs: the per-cycle record (:func:`runtime.cyclelog.load_cycle_record`;
on the bench with the ``v_true`` / ``u_applied`` columns of
:mod:`hil.recorder`) and, in bench runs, the plant's ground-truth recording
(columns ``t, y, v, p_A, p_B, z, u_cmd, u_applied, w_v`` of
``plant_emulator.recorder``; :func:`hil.recorder.load_run`).

:func:`compute_metrics` returns the ``metrics.json`` dictionary:

- ``cycles``, ``duration_s`` (last minus first cycle time): every cycle of the
  record, all its rotated files (``cycles.N.csv``) included;
- ``record_complete``, ``cycles_missing``, ``truth_missing_s``: whether the
  files hold the whole run. Rotation keeps ``[log] backups`` files: cycles
  of deleted older files (the record starts after cycle 0) or rows dropped by
  write errors (gaps in ``cycle``) are counted in ``cycles_missing``, and a
  truth recording that starts after t = 0 misses ``truth_missing_s``; the
  other metrics then cover only what is on disk (a warning is logged);
- ``min_position_m`` / ``max_position_m`` and ``constraint_violations``: from
  the truth (full 5th-order model) when given, else from the measured
  position; a violation is a truth sample outside ``[y_min, y_max]``;
  ``time_above_y_max_s`` / ``time_below_y_min_s``: the time spent above
  ``y_max`` / below ``y_min``, the number of such samples times the sample
  interval (the truth's record interval, 1 ms; the cycle time Ts for the
  measured position);
- ``tracking_rms_m``, ``tracking_iae_m_s`` (sum of |r - y| Ts): reference
  and measured position of the triggered cycles;
- ``valve_switches`` (changes of the sent command), ``deadline_misses``,
  ``failsafe_cycles``, ``out_of_domain_cycles`` (Mode OUT_OF_DOMAIN: the
  move was overridden), ``off_domain_cycles`` (fault bit OUT_OF_DOMAIN: the
  state was off the controller's domain by more than the margin, whatever the
  action), ``infeasible_cycles``, ``clamped_cycles``, ``watchdog_cycles`` (cycles without trigger frame),
  ``lost_frames``;
- ``compute_time_us``, ``reaction_latency_ms``, ``period_jitter_ms``
  (|period - Ts|): each ``{p50, p99, max}``;
- ``velocity_estimate_rms_m_s`` / ``_max_abs_m_s`` / ``_bias_m_s`` (mean):
  the estimate minus PlantTruth.Velocity of the same sample, over the cycles
  where both exist and the controller was running (the closed-loop difference
  between estimated and true velocity; ``qempc-hil run --velocity truth``
  runs the same loop on the true velocity for comparison). A record without
  ``v_true`` (a vehicle run) has none.

NaN never reaches the JSON (``None`` instead).
"""
from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any, Mapping, Optional

import numpy as np

from dbc.codec import Fault
from runtime.contract import Mode
from runtime.cyclelog import record_gaps
from runtime.jsonsafe import jsonable, write_json
from runtime.stats import percentiles

__all__ = ["compute_metrics", "write_metrics"]

log = logging.getLogger(__name__)


def _rms(a: np.ndarray) -> Optional[float]:
    return float(np.sqrt(np.mean(a * a))) if a.size else None


def _col(rec: Mapping[str, np.ndarray], name: str) -> np.ndarray:
    return np.asarray(rec[name], dtype=float)


def _sample_interval(t: np.ndarray, default: float) -> float:
    dt = np.diff(t[np.isfinite(t)])
    dt = dt[dt > 0]
    return float(np.median(dt)) if dt.size else default


def _position(cycles: Mapping[str, np.ndarray], truth: Optional[Mapping[str, np.ndarray]],
              y_min: float, y_max: float, ts: float) -> dict[str, Any]:
    """Position range, constraint violations and time outside [y_min, y_max]
    (truth when given, else the measured position)."""
    if truth is not None and len(truth.get("y", ())) > 0:
        yf = _col(truth, "y")
        source, dt, n_truth = "truth", _sample_interval(_col(truth, "t"), ts), int(yf.size)
    else:
        y = _col(cycles, "y")
        yf = y[np.isfinite(y)]
        source, dt, n_truth = "measured", ts, 0
    above, below = int(np.count_nonzero(yf > y_max)), int(np.count_nonzero(yf < y_min))
    return {"position_source": source, "min_position_m": float(yf.min()) if yf.size else None,
            "max_position_m": float(yf.max()) if yf.size else None,
            "constraint_violations": above + below,
            "time_above_y_max_s": above * dt, "time_below_y_min_s": below * dt,
            "truth_samples": n_truth}


def _tracking(cycles: Mapping[str, np.ndarray], trig: np.ndarray, ts: float) -> dict[str, Any]:
    y, r = _col(cycles, "y"), _col(cycles, "r")
    err = (r - y)[trig & np.isfinite(y) & np.isfinite(r)]
    return {"tracking_rms_m": _rms(err), "tracking_iae_m_s": float(np.sum(np.abs(err)) * ts),
            "tracking_max_abs_m": float(np.max(np.abs(err))) if err.size else None}


def _counts(cycles: Mapping[str, np.ndarray], trig: np.ndarray, mode: np.ndarray) -> dict[str, Any]:
    u = _col(cycles, "u")
    uf = u[np.isfinite(u)]
    return {"valve_switches": int(np.count_nonzero(np.diff(uf) != 0)) if uf.size > 1 else 0,
            "deadline_misses": int(np.nansum(cycles["deadline_miss"])),
            "failsafe_cycles": int(np.count_nonzero(mode == Mode.FAILSAFE)),
            "out_of_domain_cycles": int(np.count_nonzero(mode == Mode.OUT_OF_DOMAIN)),
            "off_domain_cycles": int(np.count_nonzero(
                (np.nan_to_num(_col(cycles, "faults")).astype(np.int64) & int(Fault.OUT_OF_DOMAIN)) != 0)),
            "infeasible_cycles": int(np.count_nonzero(mode == Mode.INFEASIBLE)),
            "clamped_cycles": int(np.nansum(cycles["clamped"])),
            "watchdog_cycles": int(np.count_nonzero(~trig)),
            "lost_frames": int(np.nansum(cycles["lost"]))}


def _timing(cycles: Mapping[str, np.ndarray], trig: np.ndarray, ts: float) -> dict[str, Any]:
    return {"compute_time_us": percentiles(cycles["compute_us"]),
            "reaction_latency_ms": percentiles(_col(cycles, "latency_ms")[trig]),
            "period_jitter_ms": percentiles(np.abs(_col(cycles, "period_ms") - 1e3 * ts))}


def _velocity_estimate(cycles: Mapping[str, np.ndarray], mode: np.ndarray) -> dict[str, Any]:
    """The estimate minus the true velocity over the running cycles (none without ``v_true``)."""
    v = _col(cycles, "v")
    vt = _col(cycles, "v_true") if "v_true" in cycles else np.full(v.shape, np.nan)
    running = np.isin(mode, (int(Mode.RUN), int(Mode.OUT_OF_DOMAIN), int(Mode.INFEASIBLE)))
    dv = (v - vt)[running & np.isfinite(v) & np.isfinite(vt)]
    return {"velocity_estimate_rms_m_s": _rms(dv),
            "velocity_estimate_max_abs_m_s": float(np.max(np.abs(dv))) if dv.size else None,
            "velocity_estimate_bias_m_s": float(np.mean(dv)) if dv.size else None,
            "velocity_estimate_samples": int(dv.size)}


def _completeness(cycles: Mapping[str, np.ndarray], truth: Optional[Mapping[str, np.ndarray]]
                  ) -> dict[str, Any]:
    """Whether the record holds the whole run (module doc)."""
    gaps = record_gaps(dict(cycles))
    missing = gaps["first_cycle"] + gaps["missing_cycles"]
    truth_missing = 0.0
    if truth is not None and len(truth.get("t", ())) > 0:
        t = _col(truth, "t")
        dt = _sample_interval(t, 1e-3)
        truth_missing = float(t[0]) if t[0] > 0.5 * dt else 0.0
    complete = missing == 0 and truth_missing == 0.0
    if not complete:
        log.warning("the record is incomplete: %d cycles missing (older rotated files deleted or rows "
                    "dropped), truth starts %.3f s late; the metrics cover the rest", missing, truth_missing)
    return {"record_complete": complete, "cycles_missing": missing, "truth_missing_s": truth_missing}


def compute_metrics(cycles: Mapping[str, np.ndarray], truth: Optional[Mapping[str, np.ndarray]] = None,
                    *, ts: float = 0.01, y_min: float = 0.0, y_max: float = 0.025) -> dict[str, Any]:
    """The metrics dictionary (module doc) from a cycle record and an optional truth recording."""
    n = int(len(cycles["cycle"]))
    t = _col(cycles, "t")
    mode = _col(cycles, "mode")
    trig = _col(cycles, "trigger") == 1
    out: dict[str, Any] = {"cycles": n, "duration_s": float(t[-1] - t[0]) if n else 0.0}
    out.update(_completeness(cycles, truth))
    out.update(_position(cycles, truth, y_min, y_max, ts))
    out.update(_tracking(cycles, trig, ts))
    out.update(_counts(cycles, trig, mode))
    out.update(_timing(cycles, trig, ts))
    out.update(_velocity_estimate(cycles, mode))
    return jsonable(out)


def write_metrics(metrics: Mapping[str, Any], path: str | os.PathLike) -> Path:
    """Write ``metrics.json`` (sorted keys, no NaN)."""
    return write_json(path, dict(metrics))
