"""Plots of a closed-loop run in the style of the paper's Figure 2 (PNG).

Left: valve mass flow w_v(p_A, u) into chamber A vs time; right: position y
with the reference r vs time (and the constraint y_max). Inputs are the
recorded data: the cycle record (r, u, p_A, measured y) and, in bench runs,
the plant's truth recording (y and w_v of the full model at its record rate).
Without a truth recording the flow is taken from ``flow(p_A, u)`` if given,
else only the position panel has data. :func:`plot_comparison` overlays
several controllers in the paper's colours (:data:`COLOURS`).

matplotlib (``tools`` extra) is imported only inside the functions, with the
Agg backend.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable, Mapping, Optional

import numpy as np

__all__ = ["plot_figure2", "plot_velocity", "plot_figure2_compare", "plot_comparison", "COLOURS"]

#: Colours of Figure 2 of the paper: explicit red, exact blue (reference black); relay green, minlp magenta.
COLOURS = {"explicit": "r", "exact": "b", "relay": "g", "minlp": "m"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, png: str | os.PathLike) -> Path:
    """Lay out, write the PNG (creating its folder), close the figure; return the path."""
    fig.tight_layout()
    out = Path(png)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.savefig(out, dpi=110)
    finally:
        plt.close(fig)
    return out


def _label_figure2(ax_w, ax_y) -> None:
    """Axis labels of the two Figure-2 panels (flow, position)."""
    ax_w.set_xlabel("time [s]")
    ax_w.set_ylabel("valve flow $w_v(p_A, u)$ [g/s]")
    ax_y.set_xlabel("time [s]")
    ax_y.set_ylabel("clutch actuator position y [mm]")


def plot_figure2(cycles: Mapping[str, np.ndarray], png: str | os.PathLike, *,
                 truth: Optional[Mapping[str, np.ndarray]] = None,
                 flow: Optional[Callable[[float, int], float]] = None,
                 y_max: float = 0.025, title: Optional[str] = None, label: str = "explicit QNMPC") -> Path:
    """Write the two-panel figure and return its path."""
    plt = _plt()
    t = np.asarray(cycles["t"], dtype=float)
    r = np.asarray(cycles["r"], dtype=float)
    fig, (ax_w, ax_y) = plt.subplots(1, 2, figsize=(11, 4.2))
    if truth is not None and len(truth.get("t", ())) and "w_v" in truth:
        ax_w.plot(truth["t"], 1e3 * np.asarray(truth["w_v"]), color="r", lw=1.0, label=label)
        tt, yy = np.asarray(truth["t"]), np.asarray(truth["y"])
    else:
        if flow is not None:
            w = [flow(pa, int(u)) if np.isfinite(pa) else np.nan
                 for pa, u in zip(cycles["p_A"], cycles["u"])]
            ax_w.step(t, 1e3 * np.asarray(w), where="post", color="r", lw=1.0, label=label)
        tt, yy = t, np.asarray(cycles["y"], dtype=float)
    _label_figure2(ax_w, ax_y)
    ax_w.grid(True, alpha=0.3)
    ax_w.legend(loc="upper right", fontsize="small")
    ax_y.plot(tt, 1e3 * yy, color="r", lw=1.2, label=label)
    ax_y.step(t, 1e3 * r, where="post", color="k", lw=1.0, label="reference r")
    ax_y.axhline(1e3 * y_max, color="0.5", ls="--", lw=0.8, label="$y_{max}$")
    ax_y.grid(True, alpha=0.3)
    ax_y.legend(loc="best", fontsize="small")
    if title:
        fig.suptitle(title)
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
    """Figure 2 with several controllers overlaid: ``runs[name] = (cycles, truth)``."""
    plt = _plt()
    colours = dict(colours or {})
    fig, (ax_w, ax_y) = plt.subplots(1, 2, figsize=(11, 4.2))
    ref_drawn = False
    for i, (name, (cycles, truth)) in enumerate(runs.items()):
        colour = colours.get(name, f"C{i + 2}")
        if truth is not None and len(truth.get("t", ())):
            ax_w.plot(truth["t"], 1e3 * np.asarray(truth["w_v"]), color=colour, lw=0.9, label=name)
            ax_y.plot(truth["t"], 1e3 * np.asarray(truth["y"]), color=colour, lw=1.1, label=name)
        else:
            ax_y.plot(cycles["t"], 1e3 * np.asarray(cycles["y"]), color=colour, lw=1.1, label=name)
        if not ref_drawn:
            ax_y.step(cycles["t"], 1e3 * np.asarray(cycles["r"]), where="post", color="k", lw=1.0,
                      label="reference r")
            ref_drawn = True
    ax_y.axhline(1e3 * y_max, color="0.5", ls="--", lw=0.8, label="$y_{max}$")
    _label_figure2(ax_w, ax_y)
    for ax in (ax_w, ax_y):
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize="small")
    if title:
        fig.suptitle(title)
    return _save(plt, fig, png)


def plot_comparison(runs: Mapping[str, Mapping[str, Any]], png: str | Path, *, y_max: float = 0.025,
                    title: Optional[str] = None) -> Path:
    """Paper Figure 2 with several controllers (:func:`plot_figure2_compare`).

    ``runs``: ``{name: {"cycles": record, "truth": truth}}``; colours of
    :data:`COLOURS` (explicit red, exact blue, relay green, minlp magenta;
    reference black). ``exact`` is drawn first so that the explicit
    controller's red line lies on top of it, as in the paper.
    """
    order = sorted(runs, key=lambda n: {"exact": 0, "relay": 1, "minlp": 2, "explicit": 3}.get(n, 4))
    return plot_figure2_compare({n: (runs[n]["cycles"], runs[n].get("truth")) for n in order}, png,
                                colours=COLOURS, y_max=y_max, title=title)
