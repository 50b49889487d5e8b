"""Scripted valve sequences and the small commander that plays them over CAN.

A :class:`ValveSequence` is a list of (time, valve) rows: the valve of a row
applies from its time until the next row (HOLD before the first row). Built-in
sequences (:data:`BUILTIN_SEQUENCES`): ``fill-hold-vent`` (a partial stroke,
hold, release), ``stroke`` (fills until the upper end stop, then vents back),
``pulses`` (short FILL pulses, then short VENT pulses). Files:

- CSV: one ``time,valve`` row per line, an optional header line, ``#`` comments;
  valve as 1/2/3 or VENT/HOLD/FILL.
- TOML: optional ``duration = <s>`` and ``[[step]]`` tables with ``time`` and ``valve``.

:class:`ScriptedCommander` sends the sequence as ``ValveCommand`` frames (through
the DBC codec) on its own bus, either on demand (``send_command(t)``, the
lockstep answer) or periodically in a thread (``start_periodic``).
"""
from __future__ import annotations

import bisect
import contextlib
import csv
import io
import json
import logging
import threading
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Protocol

import can

import dbc
from dbc.codec import FrameEncoder
from dbc.secoc import KeyRing
from qempc.tomlconf import Table, read_text, read_toml

from ._toml import RootTable
from .clock import Clock, LockstepClock, PeriodicTimer, SampleCallback
from .errors import ScenarioError
from .faults import FaultInjector, InjectedFault
from .node import PlantNode
from .nodeconfig import NodeConfig
from .params import ClutchParams
from .physics import FILL, HOLD, VENT
from .plots import plot_recording
from .recorder import open_run_logs

log = logging.getLogger(__name__)

VALVE_NAMES = {"VENT": VENT, "HOLD": HOLD, "FILL": FILL}


@dataclass(frozen=True)
class ValveSequence:
    """Piecewise-constant valve command: ``valves[i]`` from ``times[i]`` on [s].

    :raises ScenarioError: for no rows, a negative or non-increasing time, a
        valve other than VENT/HOLD/FILL or a duration <= 0.

    >>> seq = ValveSequence.from_rows("demo", [(0.1, FILL), (0.2, HOLD), (0.8, VENT)])
    >>> seq.duration, [seq.valve_at(t) for t in (0.0, 0.15, 0.5, 1.0)]  # HOLD before row 1
    (1.3, [2, 3, 2, 1])
    >>> ValveSequence.from_rows("demo", [(0.0, FILL), (0.1, 5)])
    Traceback (most recent call last):
    ...
    plant_emulator.errors.ScenarioError: demo: row 2: valve must be 1 VENT, 2 HOLD or 3 FILL, got 5
    """

    name: str
    times: tuple[float, ...]
    valves: tuple[int, ...]
    duration: float

    def __post_init__(self) -> None:
        if len(self.times) != len(self.valves) or not self.times:
            raise ScenarioError(f"{self.name}: needs at least one (time, valve) row")
        for i, (t, u) in enumerate(zip(self.times, self.valves)):
            if not t >= 0.0:
                raise ScenarioError(f"{self.name}: row {i + 1}: time must be >= 0 s, got {t!r}")
            if u not in (VENT, HOLD, FILL):
                raise ScenarioError(f"{self.name}: row {i + 1}: valve must be 1 VENT, 2 HOLD or 3 FILL, got {u!r}")
            if i and not t > self.times[i - 1]:
                raise ScenarioError(f"{self.name}: row {i + 1}: times must increase ({t} after {self.times[i - 1]})")
        if not self.duration > 0.0:
            raise ScenarioError(f"{self.name}: duration must be > 0 s, got {self.duration!r}")

    @classmethod
    def from_rows(cls, name: str, rows: Iterable[tuple[float, int]],
                  duration: Optional[float] = None) -> "ValveSequence":
        """From (time, valve) rows; duration defaults to the last time + 0.5 s.

        :raises ScenarioError: as the constructor.
        """
        rows = list(rows)
        times = tuple(float(t) for t, _ in rows)
        valves = tuple(int(u) for _, u in rows)
        if duration is None:
            duration = (times[-1] if times else 0.0) + 0.5
        return cls(name, times, valves, float(duration))

    def valve_at(self, t: float) -> int:
        """The commanded valve at time t [s] (HOLD before the first row)."""
        i = bisect.bisect_right(self.times, t + 1e-9) - 1
        return HOLD if i < 0 else self.valves[i]


def _seq(name: str, duration: float, rows: Sequence[tuple[float, int]]) -> ValveSequence:
    return ValveSequence.from_rows(name, rows, duration)


def _pulses() -> ValveSequence:
    rows: list[tuple[float, int]] = [(0.0, HOLD)]
    for i in range(6):
        rows += [(round(0.1 + 0.1 * i, 6), FILL), (round(0.12 + 0.1 * i, 6), HOLD)]
    for i in range(6):
        rows += [(round(0.8 + 0.1 * i, 6), VENT), (round(0.815 + 0.1 * i, 6), HOLD)]
    return _seq("pulses", 2.0, rows)


#: Built-in sequences by name (each 2 s, starting from the released clutch).
BUILTIN_SEQUENCES: dict[str, ValveSequence] = {
    # FILL 100 ms: about 11 mm; HOLD; VENT 400 ms: back to the released stop
    "fill-hold-vent": _seq("fill-hold-vent", 2.0,
                           [(0.0, HOLD), (0.1, FILL), (0.2, HOLD), (0.8, VENT), (1.2, HOLD)]),
    # FILL 500 ms: the piston reaches the upper end stop (30 mm); HOLD; VENT to the released stop
    "stroke": _seq("stroke", 2.0, [(0.0, HOLD), (0.1, FILL), (0.6, HOLD), (0.9, VENT)]),
    # six 20 ms FILL pulses, then six 15 ms VENT pulses
    "pulses": _pulses(),
}


def _parse_valve(value: object, where: str) -> int:
    if isinstance(value, bool):
        raise ScenarioError(f"{where}: valve must be 1/2/3 or VENT/HOLD/FILL, got {value!r}")
    if isinstance(value, int):
        u = value
    elif isinstance(value, float) and value.is_integer():
        u = int(value)
    elif isinstance(value, str):
        text = value.strip()
        if text.upper() in VALVE_NAMES:
            return VALVE_NAMES[text.upper()]
        try:
            u = int(text)
        except ValueError as exc:
            raise ScenarioError(f"{where}: valve must be 1/2/3 or VENT/HOLD/FILL, got {value!r}") from exc
    else:
        raise ScenarioError(f"{where}: valve must be 1/2/3 or VENT/HOLD/FILL, got {value!r}")
    if u not in (VENT, HOLD, FILL):
        raise ScenarioError(f"{where}: valve must be 1/2/3 or VENT/HOLD/FILL, got {value!r}")
    return u


def _parse_time(value: object, where: str) -> float:
    if isinstance(value, bool):
        raise ScenarioError(f"{where}: time must be a number of seconds, got {value!r}")
    try:
        t = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise ScenarioError(f"{where}: time must be a number of seconds, got {value!r}") from exc
    if not t >= 0.0 or t == float("inf"):
        raise ScenarioError(f"{where}: time must be a finite number >= 0 s, got {value!r}")
    return t


def _load_csv(path: Path) -> ValveSequence:
    rows: list[tuple[float, int]] = []
    text = read_text(path, "valve sequence", ScenarioError)   # size limit, UTF-8 or one error
    try:
        for lineno, fields in enumerate(csv.reader(io.StringIO(text, newline="")), start=1):
            fields = [f.strip() for f in fields]
            if not fields or not any(fields) or fields[0].startswith("#"):
                continue
            where = f"{path}:{lineno}"
            if len(fields) < 2:
                raise ScenarioError(f"{where}: expected 'time,valve', got {','.join(fields)!r}")
            if not rows and fields[0].lower() in ("time", "t", "time_s", "t_s"):
                continue  # header
            rows.append((_parse_time(fields[0], where), _parse_valve(fields[1], where)))
    except csv.Error as exc:
        raise ScenarioError(f"{path}: cannot read valve sequence: {exc}") from exc
    if not rows:
        raise ScenarioError(f"{path}: no (time, valve) rows")
    return ValveSequence.from_rows(path.name, rows)


def _load_toml(path: Path) -> ValveSequence:
    top = RootTable(read_toml(path, "valve sequence", error=ScenarioError), str(path), ScenarioError)
    steps = top.raw("step", None)
    duration = top.raw("duration", None)
    name = top.raw("name", path.name)
    top.finish()
    if not isinstance(steps, list) or not steps:
        raise ScenarioError(f"{path}: needs [[step]] tables with time and valve")
    rows = []
    for i, step in enumerate(steps, start=1):
        t = Table(step, f"step {i}", str(path), error=ScenarioError)
        where = f"{path}: [step {i}]"
        rows.append((_parse_time(t.raw("time"), where), _parse_valve(t.raw("valve"), where)))
        t.finish()
    if duration is not None:
        duration = _parse_time(duration, f"{path}: duration")
    return ValveSequence.from_rows(str(name), rows, duration)


def load_sequence(spec: str | Path) -> ValveSequence:
    """A built-in sequence by name, or a ``.csv`` / ``.toml`` file of (time, valve) rows.

    :raises ScenarioError: for an unknown name that is no file, another suffix,
        an unreadable file or a malformed row (naming file and line).

    >>> load_sequence("stroke").valve_at(0.3) == FILL
    True
    >>> load_sequence("no-such-sequence")
    Traceback (most recent call last):
    ...
    plant_emulator.errors.ScenarioError: unknown valve sequence 'no-such-sequence': not a built-in (...) and no such file
    """
    if isinstance(spec, str) and spec in BUILTIN_SEQUENCES:
        return BUILTIN_SEQUENCES[spec]
    path = Path(spec)
    if not path.is_file():
        raise ScenarioError(f"unknown valve sequence {str(spec)!r}: not a built-in "
                            f"({', '.join(BUILTIN_SEQUENCES)}) and no such file")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return _load_csv(path)
    if suffix == ".toml":
        return _load_toml(path)
    raise ScenarioError(f"{path}: valve sequence files must end in .csv or .toml")


class ScriptedCommander:
    """Plays a :class:`ValveSequence` as ``ValveCommand`` frames on ``bus``.

    :param bus: its own python-can bus (on the node's channel).
    :param sequence: the valve script.
    :param faults: optional :class:`plant_emulator.faults.InjectedFault` s applied to
        the commands it sends (e.g. ``corrupt_crc`` on ``ValveCommand``), to test
        the node's handling of invalid commands.
    :param encoder: a :class:`dbc.codec.FrameEncoder` (default: a new one).

    ``send_command(t)`` sends the command for time t (used as the lockstep
    answer: ``LockstepClock.run(node, d, on_sample=commander.send_command)``);
    ``start_periodic(duration)`` sends every ValveCommand cycle time on absolute
    deadlines in a daemon thread (for the realtime clock). Frames received on
    its bus are discarded (the commander is open loop).
    """

    def __init__(self, bus: can.BusABC, sequence: ValveSequence, *,
                 faults: Sequence[InjectedFault] = (), encoder: Optional[FrameEncoder] = None) -> None:
        self.bus = bus
        self.sequence = sequence
        self.encoder = encoder if encoder is not None else FrameEncoder()
        self.faults = FaultInjector(faults)
        self.period = dbc.cycle_time("ValveCommand")
        self.sent = 0
        self.send_errors = 0
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None

    def _drain(self) -> None:
        while self.bus.recv(timeout=0.0) is not None:
            pass

    def send_command(self, t: float) -> Optional[can.Message]:
        """Send the command of the sequence at time t [s]; returns the frame sent (None: dropped by a fault)."""
        self._drain()
        out = self.faults.encode(self.encoder, "ValveCommand", {"ValveState": self.sequence.valve_at(t)}, t)
        if out is None:
            return None
        out.timestamp = t
        out.is_rx = False
        try:
            self.bus.send(out)
        except can.CanError as exc:
            self.send_errors += 1
            log.warning("commander: send failed at t = %.3f s: %s", t, exc)
            return None
        self.sent += 1
        return out

    def start_periodic(self, duration: Optional[float] = None) -> threading.Thread:
        """Send every cycle time (first at once) until ``duration`` s or :meth:`stop`, in a thread."""
        def loop() -> None:
            timer = PeriodicTimer(self.period)
            k = 0
            while not self._stop.is_set() and (duration is None or k * self.period <= duration + 1e-9):
                self.send_command(k * self.period)
                k = timer.wait(self._stop)

        self._thread = threading.Thread(target=loop, name="qempc-commander", daemon=True)
        self._thread.start()
        return self._thread

    @property
    def periodic(self) -> bool:
        """True once :meth:`start_periodic` was called."""
        return self._thread is not None

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the periodic thread (if any) and wait for it."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)


# --------------------------------------------------------------------------- runs

@dataclass
class RunResult:
    """Outputs of :func:`run_open_loop` / :func:`serve`: file paths (None: not written) and counters."""

    recording: Optional[Path]
    bus_log: Optional[Path]
    plot: Optional[Path]
    summary_file: Optional[Path]
    summary: dict


def _write_summary(path: Path, summary: dict) -> Path:
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    tmp.replace(path)
    return path


class NodeMonitor(Protocol):
    """Watches a running node (e.g. :class:`plant_emulator.status.StatusLine`)."""

    def attach(self, node: PlantNode) -> None: ...

    def __call__(self, t: float) -> None: ...


def _with_monitor(on_sample: Optional[SampleCallback], monitor: NodeMonitor) -> SampleCallback:
    """``on_sample`` (if any), then the monitor, after every sample."""
    def both(t: float) -> None:
        if on_sample is not None:
            on_sample(t)
        monitor(t)
    return both


def _run_node(node_bus: can.BusABC, clock: Clock, duration: Optional[float], out_dir: Optional[Path], *,
              params: Optional[ClutchParams] = None, config: Optional[NodeConfig] = None,
              recording: str = "truth.csv", bus_log: str = "bus.blf",
              on_sample: Optional[SampleCallback] = None, extra: Optional[Callable[[], dict]] = None,
              plot_title: Optional[str] = None, plot: bool = True,
              monitor: Optional[NodeMonitor] = None, keys: Optional[KeyRing] = None) -> RunResult:
    """Run a PlantNode on ``node_bus`` with ``clock``; recording, bus log and plot in out_dir
    (``keys``: SecOC keys of the session, None: classical frames).

    ``extra()`` returns more summary entries (called after the run); ``monitor``
    is attached to the node and called after every sample.
    """
    rec_path = log_path = png_path = sum_path = None
    with contextlib.ExitStack() as stack:
        recorder = logger = None
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
            rec_path, log_path = out_dir / recording, out_dir / bus_log
            recorder, logger = open_run_logs(stack, rec_path, log_path, config or NodeConfig(), node_bus)
        node = PlantNode(node_bus, params, config, recorder=recorder, bus_log=logger, keys=keys)
        if monitor is not None:
            monitor.attach(node)
            on_sample = _with_monitor(on_sample, monitor)
        stats = clock.run(node, duration, on_sample)
        summary = {"node": node.summary(), "clock": stats.as_dict(), **(extra() if extra else {})}
    # recorder and bus log are flushed and closed here, on every exit path
    if out_dir is not None:
        if plot and rec_path is not None:
            png_path = plot_recording(rec_path, out_dir / "plot.png", title=plot_title)
        summary["files"] = {"recording": str(rec_path), "bus_log": str(log_path),
                            "plot": str(png_path) if png_path else None}
        sum_path = _write_summary(out_dir / "summary.json", summary)
    return RunResult(rec_path, log_path, png_path, sum_path, summary)


def run_open_loop(node_bus: can.BusABC, commander_bus: can.BusABC, sequence: ValveSequence,
                  clock: Clock, out_dir: str | Path, duration: Optional[float] = None, *,
                  params: Optional[ClutchParams] = None, config: Optional[NodeConfig] = None,
                  bus_log: str = "bus.blf", plot: bool = True, keys: Optional[KeyRing] = None) -> RunResult:
    """The open-loop scenario: a :class:`ScriptedCommander` on ``commander_bus``
    plays ``sequence`` to a :class:`PlantNode` on ``node_bus`` (same channel).

    Lockstep clock: the commander answers each published sample in-process.
    Realtime clock: the commander sends every ValveCommand cycle on absolute
    deadlines in a thread. Writes ``truth.csv``, the bus log (``bus_log``, format
    by suffix: .blf/.asc/.log/...), ``plot.png`` and ``summary.json`` into out_dir.
    ``duration`` defaults to the sequence's duration. With ``keys`` (SecOC) the commander
    signs its commands and the plant verifies them and signs its frames.

    :raises RecordingError: if the bus log cannot be opened or the recording
        cannot be written.
    :raises PlantConfigError: for a negative ``duration``.
    """
    duration = sequence.duration if duration is None else duration
    commander = ScriptedCommander(commander_bus, sequence, encoder=FrameEncoder(keys=keys))
    lockstep = isinstance(clock, LockstepClock)

    def start_with_sample_0(t: float) -> None:
        if not commander.periodic:    # realtime: start sending when the plant publishes t = 0
            commander.start_periodic(duration)

    try:
        result = _run_node(node_bus, clock, duration, Path(out_dir), params=params, config=config,
                           bus_log=bus_log, keys=keys,
                           on_sample=commander.send_command if lockstep else start_with_sample_0,
                           plot=plot, plot_title=f"open loop: {sequence.name} ({clock.name} clock)",
                           extra=lambda: {"scenario": "open-loop", "sequence": sequence.name,
                                          "duration": duration,
                                          "commander": {"sent": commander.sent,
                                                        "send_errors": commander.send_errors}})
    finally:
        commander.stop()
    return result


def serve(node_bus: can.BusABC, clock: Clock, duration: Optional[float] = None,
          out_dir: Optional[str | Path] = None, *, params: Optional[ClutchParams] = None,
          config: Optional[NodeConfig] = None, bus_log: str = "bus.blf", plot: bool = True,
          monitor: Optional[NodeMonitor] = None, keys: Optional[KeyRing] = None) -> RunResult:
    """Run the plant alone on ``node_bus`` for an external controller (until
    ``duration`` or ``clock.stop()``); with ``out_dir`` also record as :func:`run_open_loop`;
    ``monitor`` (e.g. a :class:`plant_emulator.status.StatusLine`) watches the node;
    ``keys``: SecOC keys of the session (None: classical frames).

    :raises RecordingError: as :func:`run_open_loop`.
    :raises PlantConfigError: for a negative ``duration``.
    """
    return _run_node(node_bus, clock, duration, Path(out_dir) if out_dir is not None else None,
                     params=params, config=config, bus_log=bus_log, plot=plot, monitor=monitor, keys=keys,
                     plot_title=f"plant served ({clock.name} clock)", extra=lambda: {"scenario": "serve"})
