"""``qempc-runtime``: the explicit MPC controller on a CAN bus (the vehicle side).

Subcommands (each a thin layer over a library function):

- ``run``: the controller alone (:class:`runtime.loop.ControlLoop`) on any
  python-can bus until ``--duration``, Ctrl-C or SIGTERM;
- ``check``: verify a tree artifact (default: the shipped one) against the problem configuration;
- ``files``: where the shipped configs and trees are, or (``--copy DIR``) a copy to edit.

While ``run`` runs, a status line a second on stderr (:class:`runtime.status.StatusLine`;
``--quiet``: none). SIGINT / SIGTERM end ``run``: the first stops the loop after
its cycle, the shutdown (failsafe valve, final status STOPPED, logs committed,
fsynced and closed) then runs to its end whatever else arrives: further
signals are only noted. The last line on stderr says how it ended and whether
the logs are complete, and is only printed once they are closed.

The runtime is clutch-specific where the CAN contract is (``dbc/clutch.dbc``:
ClutchPosition, ClutchPressure, ClutchReference in, ValveCommand out, so the
state x~ = [e, v, p_A, r]): a tree or problem file of another problem is
refused with a message that says so.

Bus selection is python-can's own (:mod:`runtime.bus`). Default config paths
come from :mod:`qempc.paths`. Exit status (:func:`qempc.cli.run_command`): 0
success (also a run ended by SIGINT / SIGTERM with complete logs), 1 runtime
failure (also: a log could not be written completely), 2 bad arguments, tree,
configuration or bus (one line on stderr, no traceback), 130 ``check`` / ``files``
interrupted.
"""
from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import shutil
import signal
import sys
from pathlib import Path
from typing import Any, Optional, Sequence

import qempc.paths
from qempc.cli import (EXIT_FAILURE, EXIT_OK, UsageError, add_verbosity, count, positive_float, run_command,
                       setup_logging)
from qempc.tomlconf import read_toml

from .bus import add_bus_arguments, bus_logger, open_bus
from .config import (ProblemConfig, RuntimeConfig, default_runtime_config_path, load_problem_config,
                     load_runtime_config)
from .errors import ArtifactMismatch, ConfigError

__all__ = ["main", "build_parser", "add_config_arguments", "add_tree_argument", "load_configs",
           "require_clutch"]

PROG = "qempc-runtime"
#: The problem the runtime's CAN contract is for, and its state.
CLUTCH, CLUTCH_STATE = "clutch", ["e", "v", "p_A", "r"]
_CONTRACT = ("qempc-runtime is clutch-specific: its CAN contract (dbc/clutch.dbc: ClutchPosition, "
             "ClutchPressure, ClutchReference in, ValveCommand out) gives the controller the clutch "
             "state x~ = [e, v, p_A, r] only")


def add_config_arguments(p: argparse.ArgumentParser) -> None:
    """``--config``, ``--runtime-config``, ``--controller`` and ``-v`` (shared with the test bench)."""
    g = p.add_argument_group("configuration")
    g.add_argument("--config", metavar="TOML", type=Path, default=None,
                   help="problem file: its [plant] and [problem] tables must match the tree (problem "
                        "hash, box X, levels, horizon); Ts, e_sat and the estimator's plant constants "
                        "come from it (default: configs/clutch.toml)")
    g.add_argument("--runtime-config", metavar="TOML", type=Path, default=None,
                   help="runtime settings: [controller], [predictor] (valve-delay compensation), "
                        "[failsafe], [loop], [watchdog], [estimator], [send], [rt], [log] (default: "
                        "configs/runtime.toml if it exists, else built-in defaults equal to that file)")
    g.add_argument("--controller", metavar="NAME", default=None,
                   help="controller by registry name (explicit, relay, exact, minlp: entry points of "
                        "the group qempc.controllers) or 'module:Class'; overrides [controller] name "
                        "(default: explicit)")
    add_verbosity(g)


def add_tree_argument(p: argparse.ArgumentParser, required: bool, default_help: str = "") -> None:
    """``--tree NPZ``."""
    p.add_argument("--tree", metavar="NPZ", type=Path, required=required, default=None,
                   help="tree artifact (.npz) of the explicit controller, e.g. trees/clutch.npz; "
                        "schema, checksum and problem hash are verified, a mismatch refuses to start"
                        + (default_help or ("" if required else " (needed by the explicit controller)")))


def require_clutch(tree: Optional[Path], config: Optional[Path]) -> None:
    """Refuse a tree or problem file of another problem than the clutch, saying why.

    The tree's header names its problem (``problem.problem.name``) and state
    (``param_names``); the problem file its ``[problem] name``.
    """
    if config is not None and Path(config).is_file():
        data = read_toml(config, "problem config", error=ConfigError)
        problem = data.get("problem")
        name = problem.get("name") if isinstance(problem, dict) else None
        if isinstance(name, str) and name != CLUTCH:
            raise ConfigError(f"{config}: [problem] name = {name!r}: {_CONTRACT}; use a clutch problem "
                              f"file (default: {qempc.paths.config('clutch.toml')}); other problems' trees "
                              "are built, validated and exported with qempc-partition")
    if tree is None:
        return
    from .tree import TreeArtifact

    art = TreeArtifact.load(tree)
    definition = art.header.get("problem")
    table = definition.get("problem") if isinstance(definition, dict) else None
    name = table.get("name") if isinstance(table, dict) else None
    if (isinstance(name, str) and name != CLUTCH) or art.param_names != CLUTCH_STATE:
        raise ArtifactMismatch(
            f"{tree}: a tree of the problem {name or '(unnamed)'!r} (state {art.param_names}, levels "
            f"{art.levels}); {_CONTRACT}. Check or use this tree offline (qempc-partition inspect, "
            "validate, export-c)")


def load_configs(args: argparse.Namespace) -> tuple[ProblemConfig, RuntimeConfig]:
    """The problem and runtime configs of ``--config`` / ``--runtime-config`` / ``--controller``."""
    problem = load_problem_config(args.config)
    rt_path = getattr(args, "runtime_config", None) or default_runtime_config_path()
    runtime = load_runtime_config(rt_path)
    if getattr(args, "controller", None):
        runtime = runtime.replace(controller__name=args.controller)
    return problem, runtime


def build_parser() -> argparse.ArgumentParser:
    """The ``qempc-runtime`` argument parser."""
    parser = argparse.ArgumentParser(
        prog=PROG, allow_abbrev=False,
        description="Explicit approximate MPC of the electropneumatic clutch on a CAN bus: "
                    "ClutchPosition/ClutchPressure/ClutchReference in, ValveCommand and "
                    "ControllerStatus out, every 10 ms.",
        epilog="Example: qempc-runtime run --tree trees/clutch.npz -i socketcan -c can0")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    run = sub.add_parser(
        "run", allow_abbrev=False, help="run the controller alone on a CAN bus",
        description="Run the controller on a CAN bus until --duration, Ctrl-C or SIGTERM. Each cycle "
                    "is triggered by a valid ClutchPosition frame, with a deadline watchdog that "
                    "sends the failsafe valve state when frames stop. On exit the valves go to the "
                    "failsafe state, a final ControllerStatus (Mode STOPPED) is sent and the logs "
                    "are flushed and closed. Prints counters and timing percentiles as JSON.")
    add_tree_argument(run, required=False)
    run.add_argument("-q", "--quiet", action="store_true",
                     help="no status line (by default one a second on stderr: mode, y and r in mm, valve, "
                          "frame rates per message, rejected frames by reason, faults)")
    run.add_argument("--duration", metavar="S", type=positive_float, default=None,
                     help="stop after this many seconds (default: until Ctrl-C / SIGTERM)")
    run.add_argument("--max-cycles", metavar="N", type=count, default=None,
                     help="stop after this many control cycles")
    run.add_argument("--bus-log", metavar="FILE", type=Path, default=None,
                     help="log every frame received and sent (python-can's writers; the suffix picks "
                          "the format: .log (can-utils text), .blf, .asc, .csv, .trc), one clock for "
                          "all timestamps, committed every [log] flush_every cycles (1 s: a crash loses "
                          "at most that), rotated by size ([log] max_bytes, backups)")
    run.add_argument("--cycle-log", metavar="CSV", type=Path, default=None,
                     help="per-cycle record (x~, leaf, u, timings, mode, faults), committed every "
                          "[log] flush_every cycles, rotated by size ([log] max_bytes, backups)")
    run.add_argument("--rt", dest="rt", action="store_true", default=None,
                     help="apply the [rt] real-time settings (SCHED_FIFO priority, CPU affinity, "
                          "mlockall) even if [rt] enabled = false; refused settings are warned about once "
                          "and the loop runs without them ([rt] gc applies in any case)")
    run.add_argument("--no-rt", dest="rt", action="store_false", help="do not apply [rt] settings")
    add_config_arguments(run)
    add_bus_arguments(run, "bus arguments (python-can; missing values come from CAN_INTERFACE/CAN_CHANNEL "
                           "or the python-can config file)")
    run.set_defaults(func=cmd_run)

    chk = sub.add_parser(
        "check", allow_abbrev=False, help="verify a tree artifact against the problem configuration",
        description="Load a tree (schema, checksum, shapes) and compare it with the problem file "
                    "(problem hash, box X, levels, horizon); prints its header summary as JSON. "
                    "Exit status 2 with the differences when it does not match.")
    add_tree_argument(chk, required=False, default_help=" (default: the shipped tree, "
                                                        f"{qempc.paths.tree()})")
    chk.add_argument("--config", metavar="TOML", type=Path, default=None,
                     help="problem file (default: configs/clutch.toml)")
    add_verbosity(chk)
    chk.set_defaults(func=cmd_check)

    fil = sub.add_parser(
        "files", allow_abbrev=False, help="where the shipped configs and trees are, or copy them out",
        description="Print where the shipped configuration files and tree artifacts are (package data "
                    "of an installed copy, or the checkout). With --copy DIR, copy them to DIR/configs "
                    "and DIR/trees for editing: run from DIR, ./configs and ./trees are found first "
                    "(or name the files with --config / --runtime-config / --tree).")
    fil.add_argument("--copy", metavar="DIR", type=Path, default=None,
                     help="copy the shipped files here (existing files are kept unless --force)")
    fil.add_argument("--force", action="store_true", help="with --copy: overwrite existing files")
    add_verbosity(fil)
    fil.set_defaults(func=cmd_files)
    return parser


class _StopSignals:
    """SIGINT/SIGTERM of ``run``: the first stops the loop after its cycle; later ones are only noted.

    Installed before anything is opened and never raising, so no signal can cut the
    shutdown (closing the logs); the handler writes with ``os.write`` (no Python stream
    it might re-enter).
    """

    def __init__(self) -> None:
        self.hits: list[int] = []
        self.loop: Any = None
        #: True for ``run``: signals only stop the loop (set once the command is known)
        self.deferred = True
        #: the shutdown is over (logs closed): later signals are silent
        self.finished = False
        self._count = itertools.count()
        self._previous: dict = {}

    def install(self) -> "_StopSignals":
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._previous[sig] = signal.signal(sig, self._handler)
            except ValueError:  # not the main thread: the caller handles signals
                pass
        return self

    def restore(self) -> None:
        for sig, old in self._previous.items():
            signal.signal(sig, old)
        self._previous.clear()

    @property
    def name(self) -> str:
        return signal.Signals(self.hits[0]).name if self.hits else ""

    def _handler(self, signum: int, frame: object) -> None:  # noqa: ARG002
        # next() is one C call: a handler nested in this one (a signal right after) gets
        # another number, so exactly one run is the first, whatever the interleaving
        n = next(self._count)
        self.hits.append(signum)
        if not self.deferred:        # a command without a loop to stop: interrupt it
            raise KeyboardInterrupt
        if n == 0 and self.loop is not None:
            # the first only: a handler run inside this one's Event.set() would deadlock
            self.loop.stop()
        if n == 1 and not self.finished:
            _say(f"{signal.Signals(signum).name} again: already stopping; the shutdown (failsafe valve, "
                 "final status, closing the logs) runs to its end")


def _interrupted(args: argparse.Namespace) -> int:
    raise KeyboardInterrupt


def _say(text: str) -> None:
    """One line on stderr, safe in a signal handler."""
    try:
        os.write(2, f"{PROG}: {text}\n".encode())
    except OSError:
        pass


def _status_writer(line: str) -> None:
    print(f"{PROG}: {line}", file=sys.stderr, flush=True)


def _log_report(loop: Any, cycle_log: Any, bus_log: Any) -> tuple[bool, str]:
    """(complete, what the logs hold) after :meth:`ControlLoop.close`."""
    parts = []
    for sink, unit in ((cycle_log, "rows"), (bus_log, "frames")):
        if sink is None:
            continue
        st = sink.stats()
        kept = st.get("written", st.get("frames"))
        text = f"{st['path']} ({kept} {unit}"
        if st.get("rotations"):
            text += f", {st['files']} files"
        if st.get("dropped"):
            text += f", {st['dropped']} dropped: {st.get('last_error')}"
        parts.append(text + ")")
    complete = loop.logs_complete()
    if loop.log_close_errors:
        parts += loop.log_close_errors
    if not parts:
        return complete, "no logs (neither --cycle-log nor --bus-log given)"
    if complete:
        return True, "logs flushed and closed: " + ", ".join(parts)
    return False, "the logs are INCOMPLETE (records were dropped or a log could not be closed): " + \
        ", ".join(parts)


def cmd_run(args: argparse.Namespace) -> int:
    """``run``: the control loop on the bus until the end; prints its summary as JSON."""
    from .controllers import create_controller
    from .cyclelog import CycleLog
    from .contract import STATUS, VALVE
    from .logs import LogClock, bus_echoes
    from .loop import ControlLoop
    from .status import StatusLine

    signals: _StopSignals = args.signals
    require_clutch(args.tree, args.config)
    problem, runtime = load_configs(args)
    if args.rt is not None:
        runtime = runtime.replace(rt__enabled=args.rt)
    controller = create_controller(runtime.controller, problem, args.tree)
    lc = runtime.log
    clock = LogClock()
    with contextlib.ExitStack() as stack:
        bus = open_bus(args)
        stack.callback(bus.shutdown)
        cycle_log = None
        if args.cycle_log is not None:
            try:
                cycle_log = CycleLog(args.cycle_log, lc.max_bytes, lc.backups, lc.flush_every)
            except OSError as exc:
                raise UsageError(f"--cycle-log {args.cycle_log}: {exc}") from None
            stack.callback(cycle_log.close)
        bus_log = bus_logger(args.bus_log, max_bytes=lc.max_bytes, backups=lc.backups,
                             flush_interval=lc.flush_every * problem.Ts, clock=clock, bus=bus)
        if bus_log is not None:
            stack.callback(bus_log.stop)
        own = (VALVE, STATUS) if bus_echoes(bus) else ()
        status = None if args.quiet else StatusLine(_status_writer, cycle_log, str(bus.channel_info), ignore=own)
        loop = ControlLoop(bus, controller, problem, runtime, cycle_log=status or cycle_log, bus_log=bus_log,
                           frame_tap=None if status is None else status.observe)
        if status is not None:
            status.attach(loop)
        stack.callback(loop.close)
        signals.loop = loop
        if signals.hits:
            loop.stop()
        print(f"{PROG}: controlling on {bus.channel_info} ({controller.name}); Ctrl-C to stop",
              file=sys.stderr, flush=True)
        loop.run(duration=args.duration, max_cycles=args.max_cycles, handle_signals=False)
        loop.close()
        summary = loop.summary()
    signals.finished = True
    complete, report = _log_report(loop, cycle_log, bus_log)
    how = f"stopped by {signals.name}" if signals.hits else f"done ({loop.counters.cycles} cycles)"
    print(json.dumps(summary, indent=2, sort_keys=True), flush=True)
    print(f"{PROG}: {how}; {report}", file=sys.stderr, flush=True)
    return EXIT_OK if complete else EXIT_FAILURE


def cmd_check(args: argparse.Namespace) -> int:
    """``check``: load and verify the tree (default: the shipped one); prints its header summary as JSON."""
    from .artifact import load_tree

    tree_path = args.tree if args.tree is not None else qempc.paths.tree()
    require_clutch(tree_path, args.config)
    problem = load_problem_config(args.config)
    tree = load_tree(tree_path, problem)
    print(json.dumps({"tree": str(tree_path), "regions": tree.n_leaves, "depth": tree.depth,
                      "levels": tree.levels, "horizon": tree.horizon, "problem_hash": tree.problem_hash,
                      "settings_hash": tree.settings_hash,
                      "infeasible_regions": int((~tree.leaf_feasible).sum()),
                      "matches": str(problem.source)}, indent=2))
    return EXIT_OK


def cmd_files(args: argparse.Namespace) -> int:
    """``files``: print the shipped configs and trees, or copy them to ``--copy DIR``."""
    kinds = {kind: qempc.paths.shipped_dir(kind) for kind in qempc.paths.KINDS}
    if args.copy is None:
        for kind, where in kinds.items():
            names = sorted(p.name for p in where.iterdir() if p.is_file() and not p.name.startswith(("_", ".")))
            print(f"{kind}: {where}")
            for name in names:
                print(f"  {where / name}")
        return EXIT_OK
    dest = args.copy
    if dest.exists() and not dest.is_dir():
        raise UsageError(f"--copy {dest}: exists and is not a directory")
    copied, kept = [], []
    for kind, where in kinds.items():
        target = dest / kind
        target.mkdir(parents=True, exist_ok=True)
        for src in sorted(where.iterdir()):
            if not src.is_file() or src.name.startswith(("_", ".")):
                continue
            out = target / src.name
            if out.exists() and not args.force:
                kept.append(out)
                continue
            shutil.copyfile(src, out)
            copied.append(out)
    for out in copied:
        print(f"copied {out}")
    for out in kept:
        print(f"kept   {out} (exists; --force overwrites)")
    print(f"edit them, then run from {dest} (./configs and ./trees are found first) or name them, e.g. "
          f"--config {dest / 'configs' / 'clutch.toml'} --runtime-config {dest / 'configs' / 'runtime.toml'} "
          f"--tree {dest / 'trees' / 'clutch.npz'}")
    return EXIT_OK


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of ``qempc-runtime``; returns the exit status.

    The stop-signal handler is installed first (before arguments are parsed and anything
    is opened). Called as the console script (``argv`` None) SIGINT/SIGTERM are ignored
    once the command has returned (its last line is out), so a late Ctrl-C cannot turn a
    clean end into a traceback or exit -2 during interpreter exit; called with ``argv``
    (in-process) the previous handlers are restored.
    """
    signals = _StopSignals().install()
    try:
        args = build_parser().parse_args(argv)
        args.signals = signals
        setup_logging(args.verbose)
        if args.command != "run":
            signals.deferred = False
            if signals.hits:
                return run_command(PROG, _interrupted, args)
        return run_command(PROG, args.func, args, interrupted="interrupted")
    finally:
        if argv is not None:
            signals.restore()
        else:   # the process ends now: a late signal must not kill it (-2) during interpreter exit
            for sig in (signal.SIGINT, signal.SIGTERM):
                with contextlib.suppress(ValueError):
                    signal.signal(sig, signal.SIG_IGN)
