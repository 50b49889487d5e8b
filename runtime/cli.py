"""``qempc-runtime``: the explicit MPC controller on a CAN bus (the vehicle side).

Subcommands (each a thin layer over a library function):

- ``run``: the controller alone (:class:`runtime.loop.ControlLoop`) on any
  python-can bus until ``--duration``, Ctrl-C or SIGTERM;
- ``check``: verify a tree artifact against the problem configuration.

Bus selection is python-can's own (:mod:`runtime.bus`). Default config paths
come from :mod:`qempc.paths`. Exit status (:func:`qempc.cli.run_command`): 0
success, 1 runtime failure, 2 bad arguments, tree, configuration or bus (one
line on stderr, no traceback), 130 interrupted.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path
from typing import Optional, Sequence

from qempc.cli import EXIT_OK, UsageError, add_verbosity, count, positive_float, run_command, setup_logging

from .bus import add_bus_arguments, bus_logger, open_bus
from .config import (ProblemConfig, RuntimeConfig, default_runtime_config_path, load_problem_config,
                     load_runtime_config)

__all__ = ["main", "build_parser", "add_config_arguments", "add_tree_argument", "load_configs"]

PROG = "qempc-runtime"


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


def add_tree_argument(p: argparse.ArgumentParser, required: bool) -> None:
    """``--tree NPZ``."""
    p.add_argument("--tree", metavar="NPZ", type=Path, required=required, default=None,
                   help="tree artifact (.npz) of the explicit controller, e.g. trees/clutch.npz; "
                        "schema, checksum and problem hash are verified, a mismatch refuses to start"
                        + ("" if required else " (needed by the explicit controller)"))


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
    run.add_argument("--duration", metavar="S", type=positive_float, default=None,
                     help="stop after this many seconds (default: until Ctrl-C / SIGTERM)")
    run.add_argument("--max-cycles", metavar="N", type=count, default=None,
                     help="stop after this many control cycles")
    run.add_argument("--bus-log", metavar="FILE", type=Path, default=None,
                     help="log every frame received and sent with python-can's Logger; the suffix "
                          "picks the format (.blf, .asc, .log, .csv, .trc, ...)")
    run.add_argument("--cycle-log", metavar="CSV", type=Path, default=None,
                     help="per-cycle record (x~, leaf, u, timings, mode, faults), rotated by size "
                          "([log] max_bytes, backups)")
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
    add_tree_argument(chk, required=True)
    chk.add_argument("--config", metavar="TOML", type=Path, default=None,
                     help="problem file (default: configs/clutch.toml)")
    add_verbosity(chk)
    chk.set_defaults(func=cmd_check)
    return parser


def cmd_run(args: argparse.Namespace) -> int:
    """``run``: the control loop on the bus until the end; prints its summary as JSON."""
    from .controllers import create_controller
    from .cyclelog import CycleLog
    from .loop import ControlLoop

    problem, runtime = load_configs(args)
    if args.rt is not None:
        runtime = runtime.replace(rt__enabled=args.rt)
    controller = create_controller(runtime.controller, problem, args.tree)
    with contextlib.ExitStack() as stack:
        bus = open_bus(args)
        stack.callback(bus.shutdown)
        cycle_log = None
        if args.cycle_log is not None:
            try:
                cycle_log = CycleLog(args.cycle_log, runtime.log.max_bytes, runtime.log.backups,
                                     runtime.log.flush_every)
            except OSError as exc:
                raise UsageError(f"--cycle-log {args.cycle_log}: {exc}") from None
        loop = ControlLoop(bus, controller, problem, runtime, cycle_log=cycle_log,
                           bus_log=bus_logger(args.bus_log))
        stack.callback(loop.close)
        print(f"{PROG}: controlling on {bus.channel_info} ({controller.name}); Ctrl-C to stop",
              file=sys.stderr)
        loop.run(duration=args.duration, max_cycles=args.max_cycles)
        summary = loop.summary()
    print(json.dumps(summary, indent=2, sort_keys=True))
    return EXIT_OK


def cmd_check(args: argparse.Namespace) -> int:
    """``check``: load and verify the tree; prints its header summary as JSON."""
    from .artifact import load_tree

    problem = load_problem_config(args.config)
    tree = load_tree(args.tree, problem)
    print(json.dumps({"tree": str(args.tree), "regions": tree.n_leaves, "depth": tree.depth,
                      "levels": tree.levels, "horizon": tree.horizon, "problem_hash": tree.problem_hash,
                      "settings_hash": tree.settings_hash,
                      "infeasible_regions": int((~tree.leaf_feasible).sum()),
                      "matches": str(problem.source)}, indent=2))
    return EXIT_OK


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of ``qempc-runtime``; returns the exit status."""
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    return run_command(PROG, args.func, args, interrupted="interrupted; logs were flushed and closed")
