"""Plot of a ground-truth recording: position, pressures and valve states vs time (PNG).

matplotlib is optional (``tools`` extra) and imported only here, with the Agg
backend (no display needed); without it the plot is skipped with a warning (the
data files are written all the same), as ``qempc-hil run`` does.
"""
from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Mapping, Optional

import numpy as np

import dbc

from .errors import RecordingError
from .recorder import load_recording

log = logging.getLogger(__name__)


def plot_recording(recording: str | os.PathLike | Mapping[str, np.ndarray], png: str | os.PathLike,
                   title: Optional[str] = None) -> Optional[Path]:
    """Write a 3-panel PNG (position [mm], p_A/p_B [bar], commanded/applied valve) and return its path;
    None (and a warning) without matplotlib.

    :raises RecordingError: if the recording lacks a column or the PNG cannot be written.
    """
    data = load_recording(recording) if isinstance(recording, (str, os.PathLike)) else recording
    missing = [c for c in ("t", "y", "p_A", "p_B", "u_cmd", "u_applied") if c not in data]
    if missing:
        raise RecordingError(f"recording lacks column(s) {', '.join(missing)}")
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - depends on extras
        log.warning("no plot (matplotlib missing, the 'tools' extra: %s)", exc)
        return None

    t = np.asarray(data["t"])
    fig, (ax_y, ax_p, ax_u) = plt.subplots(3, 1, sharex=True, figsize=(8, 7),
                                           gridspec_kw={"height_ratios": [3, 3, 1.4]})
    ax_y.plot(t, 1e3 * np.asarray(data["y"]), color="C0", label="y")
    ax_y.set_ylabel("position [mm]")
    ax_y.grid(True, alpha=0.3)
    ax_y.legend(loc="upper right")
    ax_p.plot(t, 1e-5 * np.asarray(data["p_A"]), color="C1", label="p_A")
    ax_p.plot(t, 1e-5 * np.asarray(data["p_B"]), color="C2", label="p_B")
    ax_p.set_ylabel("pressure [bar abs]")
    ax_p.grid(True, alpha=0.3)
    ax_p.legend(loc="upper right")
    ax_u.step(t, data["u_cmd"], where="post", color="C3", label="commanded")
    ax_u.step(t, data["u_applied"], where="post", color="k", linestyle="--", label="applied")
    valves = sorted(dbc.choices("PlantTruth", "AppliedValve").items(), key=lambda item: item[1])
    ax_u.set_yticks([value for _, value in valves], [name for name, _ in valves])
    ax_u.set_ylim(valves[0][1] - 0.4, valves[-1][1] + 0.4)
    ax_u.set_xlabel("time [s]")
    ax_u.grid(True, alpha=0.3)
    ax_u.legend(loc="upper right", fontsize="small")
    if title:
        ax_y.set_title(title)
    fig.tight_layout()
    out = Path(png)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=110)
    except OSError as exc:
        raise RecordingError(f"{out}: cannot write plot: {exc}") from exc
    finally:
        plt.close(fig)
    return out
