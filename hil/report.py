"""``comparison.md``: the Markdown tables of a controller comparison over several noise seeds.

:func:`write_markdown` writes the metric table (one column per controller;
each cell the aggregate of :func:`hil.compare.aggregate_runs` - the mean over
the seeds, a sum for counts, pooled percentiles for timings - followed by
``[min, max]`` over the seeds where there is more than one), the same for the
runs with the true velocity (``--velocity both``) and the overshoot / settling
time of every reference move of the first seed's runs.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

from .profiles import ReferenceProfile

__all__ = ["write_markdown", "cell"]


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
    ``spread`` the ``[min, max]`` of the same path over the entry's ``per_seed`` runs (2 seeds or more)."""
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
