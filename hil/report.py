"""``comparison.md``: the Markdown tables of a controller comparison over several noise seeds.

:func:`write_markdown` writes the metric table (one column per controller;
each cell the aggregate of :func:`hil.compare.aggregate_runs` - the mean over
the seeds, a sum for counts, pooled percentiles for timings - followed by
``[min, max]`` over the seeds where there is more than one), the same for the
runs with the true velocity (``--velocity both``) and the overshoot / settling
time of every reference move of the first seed's runs.

:func:`describe_outputs` is ``qempc-hil describe`` (and ``run --describe``):
the columns of a run's ``cycles.csv`` (:data:`runtime.cyclelog.COLUMNS` and the
bench's :data:`hil.recorder.TRUTH_COLUMNS`) and ``truth.csv``
(:data:`plant_emulator.recorder.COLUMNS`) and the keys of ``metrics.json``,
each with its unit and meaning (:data:`CYCLE_COLUMN_UNITS`,
:data:`TRUTH_COLUMN_UNITS`, :data:`METRIC_UNITS`). The column names come from
those modules; a column without an entry here is listed as undocumented.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import dbc
from dbc.codec import Fault
from plant_emulator.recorder import COLUMNS as TRUTH_FILE_COLUMNS
from runtime.contract import Mode, Valve

from .profiles import ReferenceProfile
from .recorder import COLUMNS as CYCLE_COLUMNS

__all__ = ["DEFAULT_NOISE_SEEDS", "write_markdown", "cell", "describe_outputs", "CYCLE_COLUMN_UNITS",
           "TRUTH_COLUMN_UNITS", "METRIC_UNITS"]

#: Plant noise seeds of a comparison unless told otherwise (seeds 0..4); here, in a module
#: light to import, for ``qempc-hil``'s help (:mod:`hil.compare` re-exports it).
DEFAULT_NOISE_SEEDS = 5


#: Rows of the Markdown table: (label, key path, scale, format, per-seed spread shown).
_ROWS: tuple[tuple[str, tuple, float, str, bool], ...] = (
    ("closed-loop cost (28), sum", ("closed_loop_cost",), 1.0, "{:.4f}", True),
    ("closed-loop cost after start-up (t >= 0.1 s)", ("closed_loop_cost_after_startup",), 1.0, "{:.4f}", True),
    ("tracking RMS [mm]", ("tracking_rms_m",), 1e3, "{:.3f}", True),
    ("tracking IAE [mm s]", ("tracking_iae_m_s",), 1e3, "{:.3f}", True),
    ("max overshoot [mm]", ("max_overshoot_m",), 1e3, "{:.3f}", True),
    ("mean settling time [s]", ("mean_settling_time_s",), 1.0, "{:.3f}", True),
    ("moves not settled (sum)", ("unsettled_moves",), 1.0, "{:.0f}", False),
    ("constraint violations (truth samples, sum)", ("constraint_violations",), 1.0, "{:.0f}", False),
    ("time above y_max / below y_min [ms] (mean)", (("time_above_y_max_s",), ("time_below_y_min_s",)),
     1e3, "{:.1f}", False),
    ("min / max position [mm] (over all seeds)", (("min_position_m",), ("max_position_m",)), 1e3, "{:.3f}",
     False),
    ("valve switches", ("valve_switches",), 1.0, "{:.1f}", True),
    ("supply air [g]", ("supply_air_g",), 1.0, "{:.3f}", True),
    ("compute time p50 / p99 / max [us] (pooled)", (("compute_time_us", "p50"), ("compute_time_us", "p99"),
                                                    ("compute_time_us", "max")), 1.0, "{:.1f}", False),
    ("leaf depth p50 / max", (("leaf_depth", "p50"), ("leaf_depth", "max")), 1.0, "{:.0f}", False),
    ("first move differs from exact (same state, pooled)",
     ("first_move_vs_exact", "first_move_diff_fraction"), 100.0, "{:.1f} %", True),
    ("closed-loop cost vs exact (of the means)", ("gap_vs_exact", "closed_loop_cost", "rel"), 100.0,
     "{:+.2f} %", True),
    ("cost after start-up vs exact (of the means)", ("gap_vs_exact", "closed_loop_cost_after_startup", "rel"),
     100.0, "{:+.2f} %", True),
    ("seeds with a lower cost than exact", ("gap_vs_exact", "seeds_better_than_exact"), 1.0, "{:.0f}", False),
    ("tracking RMS vs exact", ("gap_vs_exact", "tracking_rms_m", "rel"), 100.0, "{:+.2f} %", True),
    ("commands differ from exact's run", ("gap_vs_exact", "decision_diff_between_runs"), 100.0, "{:.1f} %",
     True),
    ("infeasible / out-of-domain / off-box / failsafe cycles (sum)",
     (("infeasible_cycles",), ("out_of_domain_cycles",), ("off_domain_cycles",), ("failsafe_cycles",)),
     1.0, "{:.0f}", False),
)


def _get(d: Mapping[str, Any], path: tuple) -> Any:
    cur: Any = d
    for k in path:
        if not isinstance(cur, Mapping) or k not in cur:
            return None
        cur = cur[k]
    return cur


def _num(v: Any) -> Optional[float]:
    if v is None or isinstance(v, (dict, list, bool, str)):
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def cell(entry: Mapping[str, Any], path: tuple, scale: float = 1.0, fmt: str = "{:.4f}",
         spread: bool = True) -> str:
    """One table cell: the entry's value at ``path`` (several paths: joined by " / "), and with
    ``spread`` the ``[min, max]`` of the same path over the entry's ``per_seed`` runs (2 seeds or more).

    >>> entry = {"rms": 0.002, "per_seed": [{"rms": 0.001}, {"rms": 0.003}]}
    >>> cell(entry, ("rms",), 1e3, "{:.1f}")
    '2.0 [1.0, 3.0]'
    >>> cell(entry, ("missing",))
    '-'
    """
    paths = path if path and isinstance(path[0], tuple) else (path,)
    parts = []
    for p in paths:
        v = _num(_get(entry, p))
        parts.append("-" if v is None else fmt.format(v * scale))
    text = " / ".join(parts)
    per_seed = entry.get("per_seed") or []
    if spread and len(paths) == 1 and len(per_seed) > 1:
        vals = [x for x in (_num(_get(m, paths[0])) for m in per_seed) if x is not None]
        if vals:
            text += f" [{fmt.format(min(vals) * scale)}, {fmt.format(max(vals) * scale)}]"
    return text


def _table(comparison: Mapping[str, Any], names: Sequence[str]) -> list[str]:
    lines = ["| metric | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for label, path, scale, fmt, spread in _ROWS:
        lines.append(f"| {label} | " + " | ".join(cell(comparison[n], path, scale, fmt, spread) for n in names)
                     + " |")
    return lines


def _moves_table(comparison: Mapping[str, Any], names: Sequence[str]) -> list[str]:
    """Overshoot and settling time of every reference move (first seed), one column per controller."""
    first = next(iter(comparison.values()))
    seed = first.get("steps_seed")
    lines = ["", f"## Reference moves (overshoot [mm] / settling time [s]; noise seed {seed})", ""]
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
    return lines


def _setup_line(first: Mapping[str, Any]) -> str:
    actions = first.get("runtime_actions") or {}
    dc = first.get("delay_compensation")
    comp = ("off" if not dc else f"{dc.get('predictor')} over {1e3 * float(dc.get('delay_s', 0.0)):.1f} ms")
    return (f"Runtime config `{first.get('runtime_config', '?')}`: infeasible leaf -> "
            f"{actions.get('infeasible', '?')}, off the explicit controller's box -> "
            f"{actions.get('out_of_domain', '?')} (the online controllers and the relay have no domain); "
            f"valve-delay compensation ([predictor]) {comp} for the model-based controllers, never for "
            "the relay.")


def write_markdown(comparison: Mapping[str, Any], path: str | Path, *,
                   profile: Optional[ReferenceProfile] = None) -> Path:
    """``comparison.md``: the metric table (+ truth-velocity table, per-move table)."""
    names = list(comparison)
    first = next(iter(comparison.values()))
    pname = profile.name if profile is not None else first.get("profile", "?")
    seeds = first.get("seeds") or []
    comp_line = "; ".join(
        f"{n}: {'off' if not comparison[n].get('delay_compensation') else 'on'}" for n in names)
    lines = [f"# Controller comparison: profile `{pname}`", "",
             f"Lockstep HIL (full 5th-order plant, CAN contract), every controller on the plant sensor-noise "
             f"seeds {', '.join(str(s) for s in seeds)} ({len(seeds)} runs each), velocity from the "
             f"{first.get('velocity_source', 'estimator')}. Each cell: the mean over the seeds "
             "[min, max over the seeds]; counts are sums over the seeds, timings pooled percentiles. "
             "Metrics from the recorded data (hil/evaluation.py); closed-loop cost = sum over cycles of "
             "stage cost (28) on the measured y, p_A and the sent u.", "",
             _setup_line(first) + f" Delay compensation per controller: {comp_line}.", ""]
    lines += _table(comparison, names)
    truth = {n: comparison[n]["velocity_truth"] for n in names if isinstance(comparison[n].get("velocity_truth"), dict)}
    if truth:
        lines += ["", "## Same runs with the velocity from PlantTruth (estimation error removed)", ""]
        lines += _table(truth, list(truth))
    lines += _moves_table(comparison, names)
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path


# --------------------------------------------------------------------------- describe
def _named(enum_cls, extra: str = "") -> str:
    return ", ".join(f"{int(m)} {m.name}" for m in enum_cls) + extra


#: ``PlantTruth.AppliedValve`` (0 CLOSED, 1 VENT, 2 HOLD, 3 FILL), from the DBC.
_APPLIED = ", ".join(f"{v} {k}" for k, v in sorted(dbc.choices("PlantTruth", "AppliedValve").items(),
                                                   key=lambda kv: kv[1]))


def _cycle_units() -> dict[str, tuple[str, str]]:
    """(unit, meaning) of the cycle-record columns (names and values of the DBC where they are codes)."""
    faults = ", ".join(f"{int(f)} {f.name}" for f in Fault)
    return {
        "cycle": ("-", "cycle index (0, 1, ...)"),
        "t": ("s", "loop clock at the cycle start, since the loop started"),
        "wall": ("s", "wall-clock time at the cycle start (Unix time, time.time())"),
        "trigger": ("0/1", "1: triggered by a ClutchPosition frame, 0: run by the deadline watchdog"),
        "y": ("m", "measured position"),
        "e": ("m", "e = r - y (saturated to the tree's box), of the measured state x~"),
        "v": ("m/s", "velocity estimate (Kalman filter; the true velocity with --velocity truth)"),
        "p_A": ("Pa", "measured chamber A pressure (absolute)"),
        "p_B": ("Pa", "measured chamber B pressure (absolute)"),
        "r": ("m", "reference (ClutchReference)"),
        "r_N": ("m", "previewed reference r(t + N Ts) the controller got (preview problems only; "
                     "r on a fallback)"),
        "leaf": ("-", "leaf evaluated (-1: none)"),
        "depth": ("-", "comparisons made in the tree lookup"),
        "u": ("valve", "valve command sent: " + _named(Valve)),
        "clamped": ("0/1", "x~ had to be clamped into the tree's box"),
        "feasible": ("0/1", "the leaf is feasible"),
        "mode": ("mode", "ControllerStatus.Mode: " + _named(Mode)),
        "faults": ("bits", "ControllerStatus.FaultBits, the sum of: " + faults),
        "compute_us": ("us", "state build + lookup time"),
        "latency_ms": ("ms", "trigger frame received -> ValveCommand sent"),
        "period_ms": ("ms", "time since the previous cycle start"),
        "deadline_miss": ("0/1", "this cycle missed its reaction deadline"),
        "lost": ("frames", "position frames lost (AliveCounter jumps) since the previous cycle"),
        "y_pred": ("m", "position predicted over the valve delay (NaN without delay compensation)"),
        "e_pred": ("m", "r - y_pred (saturated): the e the controller got with delay compensation"),
        "v_pred": ("m/s", "velocity predicted over the valve delay"),
        "p_A_pred": ("Pa", "chamber A pressure predicted over the valve delay"),
        "v_true": ("m/s", "PlantTruth.Velocity of the same sample (test bench only; NaN: none)"),
        "u_applied": ("valve", f"PlantTruth.AppliedValve of the same sample ({_APPLIED}; -1: none)"),
    }


#: ``cycles.csv`` column -> (unit, meaning) (code values and names from the DBC).
CYCLE_COLUMN_UNITS: dict[str, tuple[str, str]] = _cycle_units()

#: ``truth.csv`` (the plant's 1 kHz ground truth) column -> (unit, meaning).
TRUTH_COLUMN_UNITS: dict[str, tuple[str, str]] = {
    "t": ("s", "simulated time"),
    "y": ("m", "position (full 5th-order model)"),
    "v": ("m/s", "velocity"),
    "p_A": ("Pa", "chamber A pressure (absolute)"),
    "p_B": ("Pa", "chamber B pressure (absolute)"),
    "z": ("m", "LuGre friction state"),
    "u_cmd": ("valve", "last valid commanded valve (0 before the first valid command)"),
    "u_applied": ("valve", f"valve state acting on the plant ({_APPLIED})"),
    "w_v": ("kg/s", "valve mass flow into chamber A"),
}

_P = "{p50, p99, max}"
#: ``metrics.json`` key -> (unit, meaning) (:func:`hil.metrics.compute_metrics` and ``qempc-hil run``).
METRIC_UNITS: dict[str, tuple[str, str]] = {
    "cycles": ("-", "cycles recorded"),
    "duration_s": ("s", "last minus first cycle time"),
    "record_complete": ("bool", "the files hold every cycle and all the truth of the run (rotated "
                                "files included); false: see cycles_missing / truth_missing_s"),
    "cycles_missing": ("cycles", "cycles not on disk: older rotated files deleted ([log] backups) or "
                                 "rows dropped by write errors"),
    "truth_missing_s": ("s", "time at the start of the run missing from the truth recording"),
    "position_source": ("text", "'truth' (full model, 1 kHz) or 'measured': source of the position metrics"),
    "min_position_m": ("m", "minimum position"),
    "max_position_m": ("m", "maximum position"),
    "constraint_violations": ("samples", "position samples outside [y_min, y_max]"),
    "time_above_y_max_s": ("s", "time spent above y_max"),
    "time_below_y_min_s": ("s", "time spent below y_min"),
    "truth_samples": ("samples", "samples of the truth recording (0: none)"),
    "tracking_rms_m": ("m", "RMS of r - y over the triggered cycles"),
    "tracking_iae_m_s": ("m s", "sum of |r - y| Ts"),
    "tracking_max_abs_m": ("m", "maximum |r - y|"),
    "valve_switches": ("-", "changes of the sent valve command"),
    "deadline_misses": ("cycles", "cycles that missed their reaction deadline"),
    "failsafe_cycles": ("cycles", "cycles in Mode FAILSAFE"),
    "out_of_domain_cycles": ("cycles", "cycles in Mode OUT_OF_DOMAIN (the move was overridden)"),
    "off_domain_cycles": ("cycles", "cycles with fault bit OUT_OF_DOMAIN (state off the domain by more than "
                                    "the margin)"),
    "infeasible_cycles": ("cycles", "cycles in Mode INFEASIBLE"),
    "clamped_cycles": ("cycles", "cycles whose state was clamped into the tree's box"),
    "watchdog_cycles": ("cycles", "cycles run by the deadline watchdog (no trigger frame)"),
    "lost_frames": ("frames", "position frames lost (AliveCounter jumps)"),
    "compute_time_us": ("us", f"state build + lookup time, {_P}"),
    "reaction_latency_ms": ("ms", f"trigger frame received -> ValveCommand sent, {_P}"),
    "period_jitter_ms": ("ms", f"|cycle period - Ts|, {_P}"),
    "velocity_estimate_rms_m_s": ("m/s", "RMS of the velocity estimate minus PlantTruth.Velocity"),
    "velocity_estimate_max_abs_m_s": ("m/s", "maximum |estimate - true velocity|"),
    "velocity_estimate_bias_m_s": ("m/s", "mean of estimate - true velocity"),
    "velocity_estimate_samples": ("cycles", "cycles with both an estimate and the true velocity"),
    "profile": ("text", "reference profile name"),
    "clock": ("text", "lockstep or realtime"),
    "controller": ("text", "controller name (explicit, exact, relay, minlp, ...)"),
    "velocity_source": ("text", "estimator or truth: the velocity given to the controller"),
}


def _rows(names: Sequence[str], units: Mapping[str, tuple[str, str]]) -> list[str]:
    width = max(len(n) for n in names)
    uwidth = max(len(units.get(n, ("?", ""))[0]) for n in names)
    return [f"  {n:<{width}}  {units[n][0]:<{uwidth}}  {units[n][1]}" if n in units
            else f"  {n:<{width}}  {'?':<{uwidth}}  (undocumented)" for n in names]


def describe_outputs() -> str:
    """The text of ``qempc-hil describe``: the files' columns and the metric keys, with units."""
    lines = ["cycles.csv: one row per control cycle (runtime.cyclelog.COLUMNS, then the bench's PlantTruth "
             "columns); SI units, NaN where not available", *_rows(CYCLE_COLUMNS, CYCLE_COLUMN_UNITS), "",
             "truth.csv: the plant's ground truth at its record rate (1 kHz by default; "
             "plant_emulator.recorder.COLUMNS)",
             *_rows(TRUTH_FILE_COLUMNS, TRUTH_COLUMN_UNITS), "",
             "metrics.json: computed from the recorded data only (qempc-hil metrics DIR recomputes it); "
             "null where not available", *_rows(list(METRIC_UNITS), METRIC_UNITS)]
    return "\n".join(lines) + "\n"
