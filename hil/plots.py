"""Plots of a closed-loop run: the paper's Figure 2 and what the valves did (PNG).

:func:`closed_loop_figure` stacks, over one time axis [s]:

1. position y [mm] with the reference r and the constraint y_max (the paper's
   Figure 2, right);
2. the valve mass flow w_v(p_A, u) into chamber A [g/s] (Figure 2, left);
3. the chamber pressure p_A [bar abs];
4. one valve panel per controller: the command sent (VENT / HOLD / FILL, a
   step plot with named ticks);
5. the controller mode (INIT, RUN, FAILSAFE, ...; names and values of the
   DBC via :class:`runtime.contract.Mode`), one step line per controller.

The legend (controllers, reference, y_max) sits outside the data, right of the
position panel. Inputs are the recorded data: the cycle record (t, r, u, mode,
measured y and p_A) and, in bench runs, the plant's truth recording (y, p_A
and w_v of the full model at its record rate), which is drawn where present.
Without a truth recording the flow is taken from ``flow(p_A, u)`` if given.
:func:`plot_figure2` writes one run (``qempc-hil run``), :func:`plot_comparison`
several controllers in the paper's colours (:data:`COLOURS`; ``qempc-hil
compare``); any other controller gets the next colour of :data:`DEFAULT_CYCLE`
and its own name as label (:func:`controller_colours`), so a new controller
needs no entry here.

matplotlib (``tools`` extra) is imported only inside the functions, with the
Agg backend.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, NamedTuple, Optional, Sequence

import numpy as np

from runtime.contract import Mode, Valve

__all__ = ["plot_figure2", "plot_velocity", "plot_figure2_compare", "plot_comparison", "closed_loop_figure",
           "comparison_traces", "controller_colours", "Trace", "COLOURS", "DEFAULT_CYCLE", "PANEL_LABELS"]

#: Colours of Figure 2 of the paper: explicit red, exact blue (reference black); relay green, minlp magenta.
COLOURS = {"explicit": "r", "exact": "b", "relay": "g", "minlp": "m"}

#: Colours of any other controller, in turn: matplotlib's default cycle without its blue, green and red
#: (C0, C2, C3: too close to exact, relay and explicit).
DEFAULT_CYCLE = ("C1", "C9", "C5", "C4", "C8", "C6", "C7")

#: y-labels of the panels of :func:`closed_loop_figure` (the valve panels add the controller's name).
PANEL_LABELS = {"position": "clutch actuator\nposition y [mm]", "flow": "valve flow\n$w_v(p_A, u)$ [g/s]",
                "pressure": "chamber pressure\n$p_A$ [bar abs]", "valve": "valve", "mode": "controller\nmode"}


class Trace(NamedTuple):
    """One controller's run for :func:`closed_loop_figure`."""

    name: str
    colour: str
    cycles: Mapping[str, np.ndarray]
    truth: Optional[Mapping[str, np.ndarray]] = None


def controller_colours(names: Iterable[str]) -> dict[str, str]:
    """Colour per controller name: :data:`COLOURS`, else the next of :data:`DEFAULT_CYCLE` (in turn)."""
    out: dict[str, str] = {}
    n_other = 0
    for name in names:
        if name in out:
            continue
        if name in COLOURS:
            out[name] = COLOURS[name]
        else:
            out[name] = DEFAULT_CYCLE[n_other % len(DEFAULT_CYCLE)]
            n_other += 1
    return out


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, png: str | os.PathLike) -> Path:
    """Lay out (unless the figure has a layout engine), write the PNG (creating its folder), close
    the figure; return the path."""
    if fig.get_layout_engine() is None:
        fig.tight_layout()
    out = Path(png)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.savefig(out, dpi=110)
    finally:
        plt.close(fig)
    return out


def _arr(rec: Mapping[str, Any], key: str) -> np.ndarray:
    return np.asarray(rec[key], dtype=float)


def _has(truth: Optional[Mapping[str, Any]], key: str) -> bool:
    return truth is not None and key in truth and len(truth[key]) > 0


def _flow_of(trace: Trace, flow: Optional[Callable[[float, int], float]]):
    """(t, w_v [kg/s], step?) of a trace: the truth's flow, else ``flow(p_A, u)`` per cycle, else None."""
    if _has(trace.truth, "w_v"):
        return _arr(trace.truth, "t"), _arr(trace.truth, "w_v"), False
    if flow is not None:
        c = trace.cycles
        w = [flow(pa, int(u)) if np.isfinite(pa) and np.isfinite(u) else np.nan
             for pa, u in zip(_arr(c, "p_A"), _arr(c, "u"))]
        return _arr(c, "t"), np.asarray(w, dtype=float), True
    return None


def _label_panels(axes, ax_valves, ax_y, ax_w, ax_p, ax_mode, traces, y_max: Optional[float],
                  t_end: float) -> None:
    """Axis labels, ticks, limits, grid and the legend (outside the data) of the closed-loop figure."""
    if y_max is not None:
        ax_y.axhline(1e3 * y_max, color="0.5", ls="--", lw=0.8, label="$y_{max}$")
    ax_y.set_ylabel(PANEL_LABELS["position"])
    ax_w.set_ylabel(PANEL_LABELS["flow"])
    ax_p.set_ylabel(PANEL_LABELS["pressure"])
    ax_mode.set_yticks([int(m) for m in Mode], [m.name for m in Mode], fontsize="small")
    ax_mode.set_ylim(min(Mode) - 0.5, max(Mode) + 0.5)
    ax_mode.invert_yaxis()  # INIT, RUN at the top: the normal modes first
    ax_mode.set_ylabel(PANEL_LABELS["mode"])
    ax_mode.set_xlabel("time [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.tick_params(labelsize="small")
    for ax in ax_valves:
        ax.grid(True, axis="y", alpha=0.3)
    if t_end > 0:
        ax_mode.set_xlim(0.0, t_end)
    handles, labels = ax_y.get_legend_handles_labels()
    names = {tr.name for tr in traces}  # the controllers first, then the reference and y_max
    order = sorted(range(len(labels)), key=lambda j: (labels[j] not in names, j))
    ax_y.legend([handles[j] for j in order], [labels[j] for j in order], loc="upper left",
                bbox_to_anchor=(1.01, 1.0), fontsize="small", borderaxespad=0.0)


def closed_loop_figure(traces: Sequence[Trace], *, y_max: Optional[float] = 0.025,
                       flow: Optional[Callable[[float, int], float]] = None,
                       title: Optional[str] = None):
    """The closed-loop figure of one or more runs (module docstring); returns the matplotlib Figure.

    The reference r is drawn once (the first trace's); the truth (full model) gives y, p_A and
    w_v where present, else the measured y and p_A of the cycle record. Lines are drawn in
    the order of ``traces`` (the last on top).

    :raises ValueError: if ``traces`` is empty.
    """
    plt = _plt()
    traces = list(traces)
    if not traces:
        raise ValueError("closed_loop_figure: no runs to draw")
    k = len(traces)
    fig, panels = _figure_panels(plt, k)
    t_end = 0.0
    for i, tr in enumerate(traces):
        t = _arr(tr.cycles, "t")
        if t.size:
            t_end = max(t_end, float(np.nanmax(t)))
        _draw_trace(panels, tr, t, i, k, flow)
    _label_panels(panels.axes, panels.valves, panels.y, panels.w, panels.p, panels.mode, traces, y_max, t_end)
    fig.align_ylabels([panels.y, panels.w, panels.p, panels.mode])
    if title:
        fig.suptitle(title)
    return fig


class _Panels(NamedTuple):
    """The axes of :func:`closed_loop_figure`: all, position, flow, pressure, one valve panel each, mode."""

    axes: Any
    y: Any
    w: Any
    p: Any
    valves: list
    mode: Any


def _figure_panels(plt, k: int) -> tuple[Any, _Panels]:
    """The figure and its panels for ``k`` controllers (position, flow, pressure, k valves, mode)."""
    heights = [3.0, 1.5, 1.5] + [0.75] * k + [1.5]
    fig, axes = plt.subplots(len(heights), 1, sharex=True, figsize=(11, 1.5 + 0.75 * sum(heights)),
                             gridspec_kw={"height_ratios": heights}, layout="constrained")
    return fig, _Panels(axes, axes[0], axes[1], axes[2], list(axes[3:3 + k]), axes[-1])


def _draw_trace(panels: _Panels, tr: Trace, t: np.ndarray, i: int, k: int,
                flow: Optional[Callable[[float, int], float]]) -> None:
    """Draw the ``i``-th of ``k`` runs (cycle times ``t``) into the panels, in its colour and with its name."""
    c = tr.cycles
    ax_y, ax_w, ax_p, ax_mode = panels.y, panels.w, panels.p, panels.mode
    # position
    if _has(tr.truth, "y"):
        ax_y.plot(_arr(tr.truth, "t"), 1e3 * _arr(tr.truth, "y"), color=tr.colour, lw=1.1, label=tr.name)
    else:
        ax_y.plot(t, 1e3 * _arr(c, "y"), color=tr.colour, lw=1.1, label=tr.name)
    if i == 0:
        ax_y.step(t, 1e3 * _arr(c, "r"), where="post", color="k", lw=1.0, label="reference r",
                  zorder=1.5)
    # valve flow
    fl = _flow_of(tr, flow)
    if fl is not None:
        tf, w, step = fl
        (ax_w.step if step else ax_w.plot)(tf, 1e3 * w, color=tr.colour, lw=0.9,
                                           **({"where": "post"} if step else {}))
    # chamber pressure
    if _has(tr.truth, "p_A"):
        ax_p.plot(_arr(tr.truth, "t"), 1e-5 * _arr(tr.truth, "p_A"), color=tr.colour, lw=0.9)
    else:
        ax_p.plot(t, 1e-5 * _arr(c, "p_A"), color=tr.colour, lw=0.9)
    # valve command sent
    ax_v = panels.valves[i]
    ax_v.step(t, _arr(c, "u"), where="post", color=tr.colour, lw=0.9)
    ax_v.set_yticks([int(v) for v in Valve], [v.name for v in Valve])
    ax_v.set_ylim(min(Valve) - 0.45, max(Valve) + 0.45)
    ax_v.set_ylabel(f"{PANEL_LABELS['valve']}\n{tr.name}", color=tr.colour, rotation=0, ha="right",
                    va="center", fontsize="small")
    # mode, offset a little per controller so that equal modes stay visible
    offset = 0.0 if k == 1 else 0.24 * (i / (k - 1) - 0.5)
    ax_mode.step(t, _arr(c, "mode") + offset, where="post", color=tr.colour, lw=1.0)


def plot_figure2(cycles: Mapping[str, np.ndarray], png: str | os.PathLike, *,
                 truth: Optional[Mapping[str, np.ndarray]] = None,
                 flow: Optional[Callable[[float, int], float]] = None,
                 y_max: float = 0.025, title: Optional[str] = None, label: str = "explicit QNMPC",
                 colour: str = "r") -> Path:
    """Write the closed-loop figure of one run (:func:`closed_loop_figure`) and return its path."""
    plt = _plt()
    fig = closed_loop_figure([Trace(label, colour, cycles, truth)], y_max=y_max, flow=flow, title=title)
    return _save(plt, fig, png)


def plot_velocity(cycles: Mapping[str, np.ndarray], png: str | os.PathLike,
                  title: Optional[str] = None) -> Path:
    """Estimated vs true velocity (PlantTruth) and their difference vs time."""
    plt = _plt()
    t = np.asarray(cycles["t"], dtype=float)
    v = np.asarray(cycles["v"], dtype=float)
    vt = np.asarray(cycles["v_true"], dtype=float)
    fig, (ax, ax_d) = plt.subplots(2, 1, sharex=True, figsize=(8, 5),
                                   gridspec_kw={"height_ratios": [2, 1]})
    ax.plot(t, vt, color="k", lw=1.0, label="true (PlantTruth)")
    ax.plot(t, v, color="r", lw=1.0, ls="--", label="Kalman estimate")
    ax.set_ylabel("velocity [m/s]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize="small")
    ax_d.plot(t, v - vt, color="C0", lw=0.8)
    ax_d.set_ylabel("estimate - true [m/s]")
    ax_d.set_xlabel("time [s]")
    ax_d.grid(True, alpha=0.3)
    if title:
        ax.set_title(title)
    return _save(plt, fig, png)


def plot_figure2_compare(runs: Mapping[str, tuple], png: str | os.PathLike, *,
                         colours: Optional[Mapping[str, str]] = None, y_max: float = 0.025,
                         title: Optional[str] = None) -> Path:
    """The closed-loop figure with several controllers overlaid: ``runs[name] = (cycles, truth)``.

    :raises ValueError: if ``runs`` is empty.
    """
    plt = _plt()
    colours = {**controller_colours(runs), **(colours or {})}
    traces = [Trace(name, colours[name], cycles, truth) for name, (cycles, truth) in runs.items()]
    fig = closed_loop_figure(traces, y_max=y_max, title=title)
    return _save(plt, fig, png)


#: Drawing order of :func:`plot_comparison`: the explicit controller's red line on top.
_DRAW_ORDER = {"exact": 0, "relay": 1, "minlp": 2, "explicit": 3}


def comparison_traces(runs: Mapping[str, Mapping[str, Any]]) -> list[Trace]:
    """The :class:`Trace` s of :func:`plot_comparison` (:func:`controller_colours`, drawing order)."""
    order = sorted(runs, key=lambda n: _DRAW_ORDER.get(n, 4))
    colours = controller_colours(order)
    return [Trace(n, colours[n], runs[n]["cycles"], runs[n].get("truth")) for n in order]


def plot_comparison(runs: Mapping[str, Mapping[str, Any]], png: str | Path, *, y_max: float = 0.025,
                    title: Optional[str] = None) -> Path:
    """The closed-loop figure of several controllers (:func:`closed_loop_figure`).

    ``runs``: ``{name: {"cycles": record, "truth": truth}}``; colours of
    :data:`COLOURS` (explicit red, exact blue, relay green, minlp magenta;
    reference black), any other controller the next of :data:`DEFAULT_CYCLE`
    and its name as label. ``exact`` is drawn first so that the explicit
    controller's red line lies on top of it, as in the paper.

    :raises ValueError: if ``runs`` is empty.
    """
    plt = _plt()
    fig = closed_loop_figure(comparison_traces(runs), y_max=y_max, title=title)
    return _save(plt, fig, png)
