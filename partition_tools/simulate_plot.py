"""The closed-loop figure of :mod:`partition_tools.simulate` (paper Figure 2 style), any problem.

Panels, time on the shared x axis:

1. the output y of every run against the reference r, with the bounds y_min / y_max dashed;
2. the input levels applied (a step plot, ticks named by :func:`partition_tools.plot.level_names`:
   VENT/HOLD/FILL for the clutch's valve levels, ``u=<value>`` otherwise);
3. one panel per design-model state (``Problem.state_names``): the true state of every run and,
   thin and light, the first run's measured state (with noise).

Names and units are the problem's: a state's unit is that of the parameter of the same name,
the output's that of ``r`` (or ``e``); m, m/s and Pa are drawn as mm, mm/s and bar
(:func:`partition_tools.plot.display_unit`). The exact NMPC is blue and the explicit
controller red, as in the paper; other controllers take matplotlib's next colours.
matplotlib (``tools`` extra) is imported only inside :func:`plot_simulation`.

>>> output_unit(("h", "r"), ("m", "m"), ("h",)), state_units(("e", "v"), ("m", "m/s"), ("y", "v"))
('m', ('', 'm/s'))
"""
from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from .plot import display_unit, level_names, save_figure
from .problem import Problem
from .simulate import SimulationResult

__all__ = ["plot_simulation", "output_unit", "state_units", "COLOURS"]

#: The paper's colours: exact NMPC blue, explicit approximate MPC red.
COLOURS = {"exact": "tab:blue", "explicit": "tab:red"}
_OTHERS = ("tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:gray", "tab:olive", "tab:cyan")


def state_units(param_names: Sequence[str], param_units: Sequence[str], state_names: Sequence[str]) -> tuple:
    """The unit of each model state: that of the parameter with the same name, else ``""``."""
    by_name = dict(zip(param_names, param_units))
    return tuple(by_name.get(n, "") for n in state_names)


def output_unit(param_names: Sequence[str], param_units: Sequence[str], state_names: Sequence[str]) -> str:
    """The output's unit: that of the parameter ``r``, else ``e``, else of the first state, else ``""``."""
    by_name = dict(zip(param_names, param_units))
    for name in ("r", "e"):
        if name in by_name:
            return by_name[name]
    return state_units(param_names, param_units, state_names[:1])[0] if state_names else ""


def _label(name: str, unit: str) -> tuple[str, float]:
    shown, factor = display_unit(unit)
    return (f"{name} [{shown}]" if shown else name), factor


def plot_simulation(results: Mapping[str, SimulationResult], problem: Problem, out: str | os.PathLike, *,
                    title: str | None = None, dpi: int = 120) -> Path:
    """Draw the runs (controller name -> result, usually the same seed of each) into ``out``.

    :raises ValueError: for no runs.
    """
    if not results:
        raise ValueError("plot_simulation: no runs to draw")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results)
    colours, others = {}, iter(_OTHERS)
    for n in names:
        colours[n] = COLOURS.get(n) or next(others, "black")
    y_label, fy = _label("y", output_unit(problem.param_names, problem.param_units, problem.state_names))
    units = state_units(problem.param_names, problem.param_units, problem.state_names)
    n_state = problem.n_state
    fig, axes = plt.subplots(2 + n_state, 1, sharex=True, figsize=(10, 2.2 * (2 + n_state) + 0.6),
                             gridspec_kw={"height_ratios": [2.0, 1.0] + [1.2] * n_state})
    ax_y, ax_u = axes[0], axes[1]
    first = results[names[0]]
    ax_y.step(first.t, fy * first.r, where="post", color="black", lw=1.0, ls="--", label="reference r")
    for n in names:
        res = results[n]
        ax_y.plot(res.t, fy * res.y, color=colours[n], lw=1.2, label=f"{n} (cost {res.metrics.cost:.4g})")
        ax_u.step(res.t, res.u, where="post", color=colours[n], lw=1.0, label=n)
    for bound in (problem.y_min, problem.y_max):
        if np.isfinite(bound):
            ax_y.axhline(fy * bound, color="gray", lw=0.8, ls=":")
    ax_y.set_ylabel(y_label)
    ax_y.legend(loc="best", fontsize="small")
    ticks = level_names(problem.levels.tolist())
    ax_u.set_yticks(list(ticks), list(ticks.values()))
    lo, hi = min(ticks), max(ticks)
    pad = 0.15 * max(hi - lo, 1)
    ax_u.set_ylim(lo - pad, hi + pad)
    ax_u.set_ylabel("input")
    for i, ax in enumerate(axes[2:]):
        label, f = _label(problem.state_names[i], units[i])
        if np.any(first.s_meas[:, i] != first.s[:, i]):
            ax.plot(first.t, f * first.s_meas[:, i], color=colours[names[0]], lw=0.6, alpha=0.35,
                    label=f"{names[0]} measured")
        for n in names:
            res = results[n]
            ax.plot(res.t, f * res.s[:, i], color=colours[n], lw=1.0, label=n)
        ax.set_ylabel(label)
        if i == 0 and np.any(first.s_meas[:, i] != first.s[:, i]):
            ax.legend(loc="best", fontsize="small")
    axes[-1].set_xlabel("t [s]")
    seed = first.seed
    fig.suptitle(title or f"{problem.name}: closed loop ({first.model} model, seed {seed})")
    fig.tight_layout()
    return save_figure(plt, fig, out, dpi)
