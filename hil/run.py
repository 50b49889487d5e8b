"""One bench run: options -> rig -> driver -> recorded files -> metrics, summary, plots.

:func:`run_hil` is the whole of ``qempc-hil run``::

    setup = Setup.from_options(options)         # configs, profile, plant, controller
    with Rig(setup, files, ...) as rig:         # plant + loop + TCU on one bus
        clock = driver(options.clock).run(rig)  # lockstep or realtime
    metrics = compute_metrics(*load_run(out))   # from the recorded files only

Output directory: ``cycles.csv`` (cycle record with PlantTruth joined),
``truth.csv`` (plant ground truth, full model at 1 kHz), the bus log
(``bus.blf`` by default; every frame the plant sent or received, absolute
timestamps from one clock, :mod:`qempc.logfiles`), ``metrics.json``,
``summary.json``, ``figure2.png`` (paper Figure 2 style) and ``velocity.png``.
Every log is committed every second and rotated at ``[log] max_bytes``
(``cycles.1.csv``, ``truth.1.csv``, ``bus.1.blf``, ...); the metrics count the
cycles of all rotated files and say when some are gone (``record_complete``).

Signals: called in the main thread, :func:`run_hil` handles SIGINT/SIGTERM
itself while it runs (:func:`qempc.signals.graceful_stop`): the first ends the run
after the current sample and says so (the files hold what was run, the summary says
``interrupted``); a second one only says "already stopping", so nothing can cut the
closing of the logs; KeyboardInterrupt is raised only after that (see :func:`run_hil`).
"""
from __future__ import annotations

import logging
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from qempc.signals import graceful_stop
from runtime.jsonsafe import write_json

from .drivers import driver
from .errors import HilError
from .metrics import compute_metrics, write_metrics
from .recorder import load_run
from .rig import Rig, RunOptions, Setup

__all__ = ["HilResult", "RunOptions", "run_hil"]

log = logging.getLogger(__name__)


@dataclass
class HilResult:
    """What :func:`run_hil` wrote (paths) and computed (metrics, summary)."""

    out_dir: Path
    metrics: dict
    summary: dict
    files: dict = field(default_factory=dict)

    @property
    def metrics_file(self) -> Path:
        return self.files["metrics"]

    @property
    def plot(self) -> Optional[Path]:
        return self.files.get("plot")


def _output_files(out: Path, bus_log: str) -> dict[str, Path]:
    if out.exists() and not out.is_dir():
        raise HilError(f"{out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    return {"cycles": out / "cycles.csv", "truth": out / "truth.csv", "bus_log": out / bus_log,
            "metrics": out / "metrics.json", "summary": out / "summary.json"}


def _drive(setup: Setup, options: RunOptions, files: dict[str, Path],
           stop_event: Optional[threading.Event]) -> dict[str, Any]:
    """Build the rig, run the driver of the clock; the nodes' statistics (rig closed)."""
    stats: dict[str, Any] = {"interrupted": False}
    wall0 = time.perf_counter()
    with Rig(setup, files, bus_factory=options.bus_factory, velocity=options.velocity,
             realtime=options.clock == "realtime", lockstep_wait=options.lockstep_wait) as rig:
        try:
            stats["clock"] = driver(options.clock).run(rig, stop_event)
            stats["interrupted"] = bool(stats["clock"].get("stopped")) and \
                rig.loop.counters.cycles < setup.samples
        except KeyboardInterrupt:
            stats["interrupted"] = True
        rig.loop.close()
        stats["signals"] = list(rig.loop.stop_signals)   # those the realtime loop's handler took
        stats["wall_time_s"] = time.perf_counter() - wall0
        stats.update(rig.summary())
    stats["logs"] = rig.log_stats()   # every bus, log and recording is closed and flushed here
    return stats


def _plots(setup: Setup, options: RunOptions, cycles: dict, truth: Optional[dict], metrics: dict,
           out: Path, files: dict[str, Path]) -> None:
    try:
        from .plots import plot_figure2, plot_velocity

        name = setup.profile.name
        files["plot"] = plot_figure2(cycles, out / "figure2.png", truth=truth, y_max=setup.problem.y_max,
                                     title=f"{name} ({options.clock}, {setup.runtime.controller.name})")
        if metrics.get("velocity_estimate_samples"):
            files["velocity_plot"] = plot_velocity(cycles, out / "velocity.png",
                                                   title=f"velocity estimate, {name}")
    except ImportError as exc:
        log.warning("no plot (matplotlib missing: %s)", exc)


def run_hil(options: RunOptions, stop_event: Optional[threading.Event] = None) -> HilResult:
    """Run the closed loop for a reference profile and write everything to ``options.out_dir``.

    ``stop_event`` ends the run early (the files hold what was run). In the main thread
    SIGINT/SIGTERM end it the same way (module docstring); then, once every file is
    closed and ``metrics.json`` / ``summary.json`` are written (no plots), KeyboardInterrupt
    is raised so a caller (``qempc-hil run``, a comparison of many runs) stops too, unless
    the caller gave its own ``stop_event`` (then it gets the result, ``interrupted``).

    :raises KeyboardInterrupt: after SIGINT/SIGTERM stopped the run, when no ``stop_event`` was given.
    :raises HilConfigError: for bad options, profile or duration (:meth:`Setup.from_options`).
    :raises RuntimeConfigError: if the problem or runtime config or the controller is invalid.
    :raises ArtifactError: if the controller's tree cannot be read or does not match.
    :raises HilError: if the rig cannot be built (recorder, bus log, sample time) or the plant failed.
    """
    own = stop_event is None
    stop_event = threading.Event() if own else stop_event
    try:
        with graceful_stop(stop_event.set, prog="qempc-hil", stopping="stopping after the current cycle",
                           again="the logs are being closed, not cut") as stop:
            hits = stop.signals
            result = _run_hil(options, stop_event, hits)
    finally:
        if own:
            stop_event.set()   # releases the realtime driver's watcher thread
    if hits and own:
        raise KeyboardInterrupt
    return result


def _run_hil(options: RunOptions, stop_event: threading.Event, hits: list[int]) -> HilResult:
    setup = Setup.from_options(options)
    out = Path(options.out_dir)
    files = _output_files(out, options.bus_log)
    stats = _drive(setup, options, files, stop_event)
    hits[:0] = stats.pop("signals", [])
    if hits:
        stats["interrupted"] = True
        stats["stopped_by"] = signal.Signals(hits[0]).name

    cycles, truth = load_run(out)
    prob = setup.problem
    metrics = compute_metrics(cycles, truth, ts=prob.Ts, y_min=prob.y_min, y_max=prob.y_max)
    metrics.update({"profile": setup.profile.name, "clock": options.clock,
                    "controller": setup.runtime.controller.name, "velocity_source": options.velocity})
    write_metrics(metrics, files["metrics"])
    summary = {"profile": setup.profile.as_dict(), "controller": setup.controller.describe(),
               "clock": options.clock, **stats, "files": {k: str(v) for k, v in files.items()}}
    write_json(files["summary"], summary)
    if options.plot and not hits:
        _plots(setup, options, cycles, truth, metrics, out, files)
    return HilResult(out_dir=out, metrics=metrics, summary=summary, files=files)
