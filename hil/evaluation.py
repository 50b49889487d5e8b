"""Evaluation of a closed-loop run, from its recorded data only.

Everything here is computed from the per-cycle record (``cycles.csv``) and
the plant's ground-truth recording (``truth.csv``: the full 5th-order model
at its record rate, columns ``t, y, v, p_A, p_B, z, u_cmd, u_applied, w_v``;
both read with :func:`hil.recorder.load_run`), so anyone can recompute the
numbers of a ``qempc-hil compare`` run from its directory. The cost (28) is
the problem's (:meth:`partition_tools.problem.Problem.stage_cost`: the kernels
of :mod:`partition_tools.problems.clutch`, the cost the solver and the tree
use), *passed in* as the problem.

Definitions
-----------
Closed-loop cost (``closed_loop_cost``): the stage cost (28) summed along the
run, evaluated on what the plant did rather than on a prediction::

    J_cl = sum_k [ Q ((y_k - r_k) / r_k)^2 + R (w_v(p_A,k, u_k) / w_span)^2 ]

over every cycle k of the record with finite ``y_k``, ``p_A,k`` and
``r_k > 0``, where ``y_k`` is the measured position of the full-model plant
received in cycle k (column ``y``), ``p_A,k`` the measured chamber-A pressure
of the same sample (column ``p_A``), ``r_k`` the reference of the cycle
(column ``r``), ``u_k`` the valve command sent in cycle k (column ``u``: the
state the plant applies over the following sample, after its switching
delay; failsafe/HOLD commands included; a value other than VENT/FILL has
w_v = 0), ``w_v`` the valve flow (22)-(24) and ``w_span = w_max - w_min =
rho_0 (C_v,in + C_v,out) P_S``. Q, R and w_span are the problem's. The model
state and parameters of cycle k are the record's columns named like the
problem's (:attr:`~partition_tools.problem.Problem.state_names`, ``param_names``:
``y, v, p_A`` and ``e, v, p_A, r``). There is no terminal term. With reference preview
(``[problem] preview``, x~ = [e, v, p_A, r, dr]) the cost is the same sum, charged
against the recorded r(t) of each sample whatever the controller knew in
advance (r_N is not used), by the stage cost of the problem's constant-reference
form (:func:`constant_reference_problem`: the same tables without ``preview``),
so runs with and without preview are comparable. ``closed_loop_cost_per_sample`` is J_cl divided by the number of
cycles summed. ``closed_loop_cost_after_startup`` is the same sum over the
cycles with loop time ``t >= STARTUP_S`` (0.1 s) only: the first cycles (the
settling cycles at y = 0 with r = 1 mm, then the lift-off) cost the same for
every controller and are about half of the total on ``clutch-typical``.
Both use the *measured* y and p_A (columns ``y``, ``p_A``), also when the
controller decided at a state predicted over the valve delay.

Air consumption (``air_supply_kg``; ``supply_air_g`` the same in g): mass through the supply valve, the
integral of the truth's ``w_v`` over the truth intervals whose
``u_applied`` is FILL, rectangle rule with the value at the start of each
interval (``sum w_v[i] (t[i+1] - t[i])``). ``air_exhaust_kg`` likewise for
VENT (positive number).

Reference moves (``steps``): from the recorded reference. A move is a maximal
run of cycles in which r changed by more than ``r_tol`` from the previous
cycle (runs separated by at most ``merge_gap`` unchanged cycles are merged;
a single changed cycle is a ``step``, a longer run a ``ramp``). Its window
runs from the move's start to the next move's start (or the end of the run).
Per move, with ``s = sign(r_to - r_from)`` and the truth position (full model;
the measured one without truth) in the part of the window after the move
ended: ``overshoot_m = max(0, max s (y - r_to))`` and ``overshoot_pct`` the
same in percent of |r_to - r_from|; ``settling_time_s``: time from the move's
*start* until y enters and then stays in the band ``|y - r_to| <=
max(settle_rel |r_to - r_from|, settle_abs)`` up to the end of the window
(``None``: not settled within the window). With reference preview
(``[problem] preview``: controllers may see a move N Ts before it starts) the
window of a move ends N Ts (:func:`preview_lookahead`) before the next move's
start, so motion ahead of the next move is neither overshoot nor "not settled" of
this one; motion ahead of this move (before its start) is not measured either:
overshoot counts from the move's end, settling from its start.

First-move difference (:func:`first_move_difference`): over the cycles in
which the controller was consulted and its move applied (mode RUN - with the
explicit controller's ``CLAMP`` that includes states off its box -, or
INFEASIBLE: the controller had no feasible move and the runtime applied its
``infeasible`` action - that applied command is what is compared), the
fraction whose recorded command differs from the exact optimum's first move
u*_0(x~_k) at the *same* state x~_k = [e, v, p_A, r] the controller was given
(:func:`states`: the state predicted over the valve delay when the loop
compensated it, else the measured one; the caller supplies u*_0; cycles where
P2 itself is infeasible at x~_k are excluded and counted). Failsafe, init and
out-of-domain (overridden) cycles are not compared.
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from partition_tools.problem import Problem
from partition_tools.problems import problem_from_config
from runtime.config import parameter_names
from runtime.contract import Mode, Valve
from runtime.cyclelog import controller_state
from runtime.stats import percentiles

from .metrics import compute_metrics

__all__ = ["closed_loop_cost", "air_consumption", "reference_moves", "step_metrics",
           "first_move_difference", "run_rows", "states", "evaluate_run", "gap", "decision_difference",
           "STARTUP_S", "constant_reference_problem", "preview_lookahead"]

VENT, FILL = int(Valve.VENT), int(Valve.FILL)

#: Start-up excluded from ``closed_loop_cost_after_startup`` [s of loop time].
STARTUP_S = 0.1

#: Settling band: max(SETTLE_REL * |step|, SETTLE_ABS).
SETTLE_REL = 0.05
SETTLE_ABS = 2.0e-4


def _col(rec: Mapping[str, np.ndarray], name: str) -> np.ndarray:
    return np.asarray(rec[name], dtype=float)


def _columns(cycles: Mapping[str, np.ndarray], names: Sequence[str]) -> np.ndarray:
    """The columns ``names`` of the record as rows, shape (cycles, len(names)), C-contiguous float64."""
    return np.ascontiguousarray(np.column_stack([_col(cycles, n) for n in names]))


#: Problems built by :func:`constant_reference_problem`, by the hash of the preview problem.
_CONSTANT_FORMS: dict[str, Problem] = {}


def constant_reference_problem(problem: Problem) -> Problem:
    """The constant-reference form of ``problem``: ``problem`` itself without ``[problem] preview``,
    else the problem rebuilt from the same raw tables without ``preview`` (and ``preview_samples``) and the box of
    x~ without its last entry (r_N, :func:`runtime.config.parameter_names`). Its stage cost is
    cost (28) against the reference of the sample; cached per problem hash.

    :raises partition_tools.errors.PartitionConfigError: the tables do not build without preview.
    """
    if problem.spec.get("preview", "none") == "none":
        return problem
    key = problem.hash()
    if key not in _CONSTANT_FORMS:
        table = dict(problem.raw["problem"])
        table.pop("preview", None)
        table.pop("preview_samples", None)
        n = len(parameter_names("none"))
        for name in ("box_lo", "box_hi"):
            table[name] = list(table[name])[:n]
        _CONSTANT_FORMS[key] = problem_from_config({"plant": dict(problem.raw["plant"]), "problem": table},
                                                   f"{problem.name} without preview")
    return _CONSTANT_FORMS[key]


def closed_loop_cost(cycles: Mapping[str, np.ndarray], problem: Problem) -> tuple[float, np.ndarray]:
    """J_cl of the module doc and the per-cycle stage costs (NaN for cycles not summed).

    Charged against the recorded r(t) of each cycle whatever the controller knew in advance:
    with a preview problem, by its :func:`constant_reference_problem`.
    """
    problem = constant_reference_problem(problem)
    y, r, p_a, u = _col(cycles, "y"), _col(cycles, "r"), _col(cycles, "p_A"), _col(cycles, "u")
    S, X = _columns(cycles, problem.state_names), _columns(cycles, problem.param_names)
    stage = np.full(y.shape, np.nan)
    ok = np.isfinite(y) & np.isfinite(r) & (r > 0) & np.isfinite(p_a)
    for k in np.flatnonzero(ok):
        uk = int(u[k]) if np.isfinite(u[k]) else 0
        stage[k] = problem.stage_cost(S[k], uk, X[k])
    return float(np.nansum(stage)), stage


def air_consumption(truth: Optional[Mapping[str, np.ndarray]]) -> dict[str, Optional[float]]:
    """``{air_supply_kg, air_exhaust_kg}`` from the truth recording (None without truth)."""
    if truth is None or len(truth.get("t", ())) < 2 or "w_v" not in truth:
        return {"air_supply_kg": None, "air_exhaust_kg": None}
    t, w, ua = _col(truth, "t"), _col(truth, "w_v"), _col(truth, "u_applied")
    dt = np.diff(t)
    w0, u0 = w[:-1], ua[:-1]
    fill = u0 == FILL
    vent = u0 == VENT
    return {"air_supply_kg": float(np.sum(w0[fill] * dt[fill])),
            "air_exhaust_kg": float(-np.sum(w0[vent] * dt[vent]))}


def reference_moves(r: np.ndarray, *, r_tol: float = 1e-7, merge_gap: int = 2) -> list[tuple[int, int]]:
    """(first, last) cycle indices of every reference move (see the module doc)."""
    r = np.asarray(r, dtype=float)
    if r.size < 2:
        return []
    changed = np.zeros(r.shape, dtype=bool)
    d = np.abs(np.diff(r))
    changed[1:] = np.isfinite(d) & (d > r_tol)
    idx = np.flatnonzero(changed)
    moves: list[list[int]] = []
    for i in idx:
        if moves and i - moves[-1][1] <= merge_gap + 1:
            moves[-1][1] = int(i)
        else:
            moves.append([int(i), int(i)])
    return [(a, b) for a, b in moves]


def preview_lookahead(problem: Problem) -> float:
    """How far ahead the controllers of a run of ``problem`` may see the reference [s]: L Ts
    (``[problem] preview_samples``, default the horizon N) with ``[problem] preview``, else 0."""
    if problem.spec.get("preview", "none") == "none":
        return 0.0
    return problem.spec.get("preview_samples", problem.horizon) * problem.Ts


def step_metrics(cycles: Mapping[str, np.ndarray], truth: Optional[Mapping[str, np.ndarray]] = None, *,
                 settle_rel: float = SETTLE_REL, settle_abs: float = SETTLE_ABS,
                 lookahead: float = 0.0) -> list[dict[str, Any]]:
    """Overshoot and settling time of every reference move (see the module doc); with reference
    preview (``lookahead`` > 0 s: :func:`preview_lookahead`) a move's window ends ``lookahead``
    before the next move starts, where a controller may begin to anticipate it."""
    t, r = _col(cycles, "t"), _col(cycles, "r")
    if truth is not None and len(truth.get("t", ())) > 0:
        ty, yy = _col(truth, "t"), _col(truth, "y")
    else:
        ty, yy = t, _col(cycles, "y")
    moves = reference_moves(r)
    out = []
    for j, (a, b) in enumerate(moves):
        r_from = float(r[a - 1]) if a > 0 else float(r[a])
        r_to = float(r[b])
        size = abs(r_to - r_from)
        s = 1.0 if r_to >= r_from else -1.0
        t_start, t_end = float(t[a]), float(t[b])
        t_next = float(t[moves[j + 1][0]]) - lookahead if j + 1 < len(moves) else float(t[-1]) + 1e-9
        after = (ty >= t_end) & (ty < t_next) & np.isfinite(yy)
        band = max(settle_rel * size, settle_abs)
        entry: dict[str, Any] = {"t_start_s": t_start, "t_end_s": t_end, "kind": "step" if a == b else "ramp",
                                 "r_from_m": r_from, "r_to_m": r_to, "band_m": band,
                                 "overshoot_m": None, "overshoot_pct": None, "settling_time_s": None}
        if np.any(after):
            dev = s * (yy[after] - r_to)
            ov = max(0.0, float(np.max(dev)))
            entry["overshoot_m"] = ov
            entry["overshoot_pct"] = 100.0 * ov / size if size > 0 else None
            win = (ty >= t_start) & (ty < t_next) & np.isfinite(yy)
            tw, yw = ty[win], yy[win]
            outside = np.abs(yw - r_to) > band
            if not outside[-1]:
                last_out = np.flatnonzero(outside)
                if last_out.size == 0:
                    entry["settling_time_s"] = 0.0 if tw[0] >= t_end else float(tw[0] - t_start)
                else:
                    k = int(last_out[-1]) + 1
                    entry["settling_time_s"] = float(tw[k] - t_start)
        out.append(entry)
    return out


def first_move_difference(cycles: Mapping[str, np.ndarray], exact_first_move: np.ndarray,
                          rows: Optional[np.ndarray] = None) -> dict[str, Any]:
    """Fraction of cycles whose command differs from u*_0 at the same recorded state.

    ``exact_first_move[i]``: u*_0 at the state of cycle ``rows[i]`` (0 where P2 is
    infeasible there); ``rows`` default: :func:`run_rows`.

    :raises ValueError: if ``exact_first_move`` does not have one value per row.
    """
    if rows is None:
        rows = run_rows(cycles)
    u = _col(cycles, "u")[rows]
    ue = np.asarray(exact_first_move, dtype=float)
    if ue.shape != u.shape:
        raise ValueError(f"exact_first_move: expected {u.shape[0]} values, got {ue.shape}")
    feasible = ue > 0
    n = int(np.count_nonzero(feasible))
    diff = int(np.count_nonzero(feasible & (u != ue)))
    return {"first_move_diff_fraction": (diff / n) if n else None, "first_move_diff_samples": diff,
            "first_move_compared_samples": n,
            "exact_infeasible_samples": int(np.count_nonzero(~feasible))}


def run_rows(cycles: Mapping[str, np.ndarray]) -> np.ndarray:
    """Indices of the cycles whose applied command is the controller's (mode RUN or INFEASIBLE, finite x~)."""
    mode = _col(cycles, "mode")
    ok = (mode == Mode.RUN) | (mode == Mode.INFEASIBLE)
    ok &= np.all(np.isfinite(controller_state(cycles)), axis=1)
    return np.flatnonzero(ok)


def states(cycles: Mapping[str, np.ndarray], rows: Optional[np.ndarray] = None) -> np.ndarray:
    """The x~ = [e, v, p_A, r] the controller was given in the given cycles, shape (P, 4)
    (:func:`runtime.cyclelog.controller_state`: predicted over the valve delay, or measured)."""
    if rows is None:
        rows = run_rows(cycles)
    return controller_state(cycles)[rows]


def evaluate_run(cycles: Mapping[str, np.ndarray], truth: Optional[Mapping[str, np.ndarray]], *,
                 problem: Problem, controller: str = "") -> dict[str, Any]:
    """Every metric of one run: :func:`hil.metrics.compute_metrics` plus the ones above.

    Adds ``closed_loop_cost`` (+ ``_per_sample``, ``_samples``),
    ``closed_loop_cost_after_startup`` (cycles with t >= :data:`STARTUP_S`), ``air_supply_kg``,
    ``supply_air_g``, ``air_exhaust_kg``, ``steps`` (per move), ``max_overshoot_m``,
    ``mean_settling_time_s``, ``unsettled_moves``, and ``leaf_depth`` ({p50, p99,
    max, mean} of the comparisons made, cycles with a leaf) for tree controllers.
    """
    out = compute_metrics(cycles, truth, ts=problem.Ts, y_min=problem.y_min, y_max=problem.y_max)
    J, stage = closed_loop_cost(cycles, problem)
    n = int(np.count_nonzero(np.isfinite(stage)))
    out["closed_loop_cost"] = J
    out["closed_loop_cost_samples"] = n
    out["closed_loop_cost_per_sample"] = J / n if n else None
    after = _col(cycles, "t") >= STARTUP_S - 1e-9
    out["closed_loop_cost_after_startup"] = float(np.nansum(stage[after]))
    out["startup_s"] = STARTUP_S
    out.update(air_consumption(truth))
    out["supply_air_g"] = None if out["air_supply_kg"] is None else 1e3 * out["air_supply_kg"]
    steps = step_metrics(cycles, truth, lookahead=preview_lookahead(problem))
    out["steps"] = steps
    ov = [s["overshoot_m"] for s in steps if s["overshoot_m"] is not None]
    st = [s["settling_time_s"] for s in steps if s["settling_time_s"] is not None]
    out["max_overshoot_m"] = max(ov) if ov else None
    out["mean_settling_time_s"] = float(np.mean(st)) if st else None
    out["unsettled_moves"] = sum(1 for s in steps if s["settling_time_s"] is None)
    leaf = _col(cycles, "leaf")
    has_leaf = leaf >= 0
    if np.any(has_leaf):
        depth = _col(cycles, "depth")[has_leaf]
        out["leaf_depth"] = {**percentiles(depth), "mean": float(np.mean(depth))}
    if controller:
        out["controller"] = controller
    return out


def _rel(a: Optional[float], b: Optional[float]) -> Optional[float]:
    if a is None or b is None or not math.isfinite(a) or not math.isfinite(b) or b == 0:
        return None
    return (a - b) / abs(b)


def gap(a: Mapping[str, Any], b: Mapping[str, Any],
        keys: Sequence[str] = ("closed_loop_cost", "tracking_rms_m", "tracking_iae_m_s",
                               "air_supply_kg", "valve_switches")) -> dict[str, Any]:
    """Differences ``a - b`` and relative differences ``(a - b)/|b|`` of some metrics of two runs."""
    out: dict[str, Any] = {}
    for k in keys:
        va, vb = a.get(k), b.get(k)
        if va is None or vb is None:
            out[k] = {"diff": None, "rel": None}
            continue
        out[k] = {"diff": float(va) - float(vb), "rel": _rel(float(va), float(vb))}
    return out


def decision_difference(a: Mapping[str, np.ndarray], b: Mapping[str, np.ndarray]) -> Optional[float]:
    """Fraction of cycles (aligned by index) where two *runs* sent different commands.

    The runs' states diverge, so this mixes approximation error and trajectory
    difference; :func:`first_move_difference` (same state) isolates the former.
    """
    ua, ub = _col(a, "u"), _col(b, "u")
    n = min(ua.size, ub.size)
    if n == 0:
        return None
    return float(np.count_nonzero(ua[:n] != ub[:n]) / n)
