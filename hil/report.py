"""``comparison.md``: the Markdown tables of a controller comparison.

:func:`write_markdown` writes the metric table (one column per controller),
the same for the runs with the true velocity (``--velocity both``) and the
overshoot / settling time of every reference move.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

from .profiles import ReferenceProfile

__all__ = ["write_markdown"]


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


def _moves_table(comparison: Mapping[str, Any], names: Sequence[str]) -> list[str]:
    """Overshoot and settling time of every reference move, one column per controller."""
    lines = ["", "## Reference moves (overshoot [mm] / settling time [s])", ""]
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
             "(hil/evaluation.py); closed-loop cost = sum over cycles of stage cost (28) on the "
             "measured y and the sent u. Runtime config "
             f"`{first.get('runtime_config', '?')}`: infeasible leaf -> {actions.get('infeasible', '?')}, "
             f"out of domain -> {actions.get('out_of_domain', '?')}.", ""]
    lines += _table(comparison, names)
    truth = {n: comparison[n]["velocity_truth"] for n in names if isinstance(comparison[n].get("velocity_truth"), dict)}
    if truth:
        lines += ["", "## Same runs with the velocity from PlantTruth (estimation error removed)", ""]
        lines += _table(truth, list(truth))
    lines += _moves_table(comparison, names)
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path
