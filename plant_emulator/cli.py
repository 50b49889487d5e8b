"""``qempc-plant``: the clutch plant emulator on a CAN bus.

Subcommands (thin layers over :mod:`plant_emulator.scenarios`):

- ``run --scenario open-loop``: the plant plus a scripted valve commander on the
  same bus; writes the ground-truth recording, the bus log, a plot and a
  summary into ``--out`` and prints where they are.
- ``serve``: the plant alone on a bus for an external controller, until
  ``--duration`` or Ctrl-C / SIGTERM; a status line a second on stderr
  (:class:`plant_emulator.status.StatusLine`; ``--quiet``: none).

The files (``truth.csv`` and the bus log) are crash-safe and rotated, as the
runtime's: committed every ``[log] flush_every`` samples, rotated at ``[log]
max_bytes`` keeping ``[log] backups`` files (``--node-config``'s ``[log]`` table).
SIGINT/SIGTERM: the first stops after the current sample and says so, a second
one only says "already stopping" (:func:`qempc.signals.graceful_stop`).

Bus selection is python-can's own (``can.cli.add_bus_arguments``): ``-i/--interface``,
``-c/--channel``, ``--bitrate``, ``--bus-kwargs`` ...; what is not given comes
from python-can's configuration (``CAN_INTERFACE`` / ``CAN_CHANNEL`` /
``CAN_CONFIG`` environment, a config file of ``can.util.CONFIG_FILES`` such as
``~/.canrc``). A bus that cannot be
opened is one line naming the next step (:func:`bus_hint`): no bus given, no
SocketCAN (Errno 97: how to create vcan0, or ``-i virtual`` / ``-i udp_multicast``),
no such device.

Argument types, logging and the mapping of errors to exit status are
:mod:`qempc.cli`'s. Exit status: 0 success, 1 runtime failure (CAN, OS, a
recording that cannot be written), 2 bad arguments, files or configuration, 130
interrupted before its end (``run``, ``serve --duration``; for ``serve`` without
``--duration`` Ctrl-C is the normal end: :func:`qempc.cli.stopped_status`).
"""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

import can
import can.cli

from dbc.secoc import KEY_FILE_HELP, check_fd_bus_log, load_keys
from qempc.cli import (EXIT_OK, NO_SOCKETCAN, VCAN_SETUP,  # noqa: F401
                       HelpFormatter, UsageError, add_verbosity, bus_configured, bus_hint, no_bus_hint,
                       non_negative_float, positive_float, run_command, seed, setup_logging, stopped_status,
                       verbosity_anywhere)
from qempc.logfiles import BUS_LOG_SUFFIXES, check_bus_log_file_name
from qempc.signals import graceful_stop

from .clock import Clock, LockstepClock, RealtimeClock
from .nodeconfig import NodeConfig
from .params import ClutchParams
from .scenarios import BUILTIN_SEQUENCES, RunResult, load_sequence, run_open_loop, serve
from .status import StatusLine

PROG = "qempc-plant"

def _add_common(p: argparse.ArgumentParser, default_clock: str) -> None:
    """The plant, clock, output and bus options of ``run`` and ``serve``."""
    g = p.add_argument_group("plant")
    g.add_argument("--config", metavar="TOML", type=Path, default=None,
                   help="clutch parameters: the [plant] table of this TOML file, e.g. "
                        "configs/clutch.toml; a file without [plant] is refused "
                        "(default: the built-in parameter set, equal to that file)")
    g.add_argument("--node-config", metavar="TOML", type=Path, default=None,
                   help="node settings: the [node] table (noise, seed, valve delay, hold time, "
                        "command timeout, faults, ...) and the [log] table (rotation and commit interval "
                        "of the files) of this TOML file, e.g. configs/plant.toml; a file "
                        "without [node] or with other tables is refused (default: built-in settings, "
                        "equal to that file)")
    g.add_argument("--seed", type=seed, default=None,
                   help="seed of the sensor noise (overrides the node config)")
    g.add_argument("--no-noise", action="store_true",
                   help="publish noise-free sensor values (quantized by the DBC only)")
    g.add_argument("--valve-delay", metavar="S", type=non_negative_float, default=None,
                   help="valve switching delay in s (overrides both configs; default 0.005)")
    g.add_argument("--hold-time", metavar="S", type=positive_float, default=None,
                   help="keep the last valid valve state this long without valid commands, "
                        "then close both valves (overrides the node config; default 0.05)")
    g.add_argument("--clock", choices=("lockstep", "realtime"), default=default_clock,
                   help="lockstep: simulated time advances one 10 ms sample per ValveCommand answer "
                        "(deterministic, faster than real time); realtime: samples on absolute "
                        "time.monotonic deadlines (HIL with a separate controller)")
    g.add_argument("--answer-timeout", metavar="S", type=non_negative_float, default=None,
                   help="lockstep clock: wall seconds to wait for each ValveCommand answer "
                        "(0: do not wait; default from the node config, 1.0)")
    g.add_argument("--bus-log", metavar="NAME", default="bus.blf",
                   help="file name (in --out) of the bus log (crash-safe, rotated); the suffix picks "
                        f"the format: {', '.join(BUS_LOG_SUFFIXES)} (not .gz: it cannot be committed "
                        "piecewise)")
    g.add_argument("--no-plot", action="store_true", help="do not write plot.png")
    g.add_argument("--key-file", metavar="TOML", type=Path, default=None, help=KEY_FILE_HELP)
    add_verbosity(p)
    can.cli.add_bus_arguments(p, group_title="bus arguments (python-can; missing values come "
                                             "from CAN_INTERFACE/CAN_CHANNEL or the python-can config file)")


def build_parser() -> argparse.ArgumentParser:
    """The ``qempc-plant`` parser with its ``run`` and ``serve`` subcommands."""
    parser = argparse.ArgumentParser(
        prog=PROG, allow_abbrev=False, formatter_class=HelpFormatter,
        description="Electropneumatic clutch plant emulator on a CAN bus (full 5th-order model, "
                    "DBC contract: ValveCommand in; ClutchPosition, ClutchPressure, PlantTruth out).",
        epilog="Examples: qempc-plant run --scenario open-loop --sequence stroke --out out/stroke "
               "--interface virtual;  qempc-plant serve --interface socketcan --channel vcan0 "
               "--out out/hil")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    run = sub.add_parser(
        "run", allow_abbrev=False, formatter_class=HelpFormatter, help="run a scenario (plant + scripted commander on one bus), write files to --out",
        description="Run the plant with a scripted valve commander on the same bus (any "
                    "python-can bus, e.g. --interface virtual), then write truth.csv (ground truth), the "
                    "bus log, plot.png and summary.json into --out.")
    run.add_argument("--scenario", choices=("open-loop",), default="open-loop",
                     help="open-loop: valve commands from a script, no feedback")
    run.add_argument("--sequence", metavar="NAME|FILE", default="fill-hold-vent",
                     help="valve script: a built-in name (" + ", ".join(BUILTIN_SEQUENCES) + ") or a "
                          ".csv file of 'time,valve' rows / a .toml file of [[step]] time/valve tables; "
                          "valve 1|2|3 or VENT|HOLD|FILL")
    run.add_argument("--duration", metavar="S", type=positive_float, default=None,
                     help="simulated seconds (default: the sequence's duration, 2 s for the built-ins)")
    run.add_argument("--out", metavar="DIR", type=Path, required=True,
                     help="output directory (created if missing). Without bus arguments and without "
                          "python-can configuration, run uses a private virtual bus")
    _add_common(run, "lockstep")

    srv = sub.add_parser(
        "serve", allow_abbrev=False, formatter_class=HelpFormatter, help="run the plant alone on a bus for an external controller (until Ctrl-C)",
        description="Run the plant alone on a bus for an external controller until --duration or "
                    "Ctrl-C/SIGTERM; with --out also record (truth.csv, bus log, plot, summary).")
    srv.add_argument("--duration", metavar="S", type=positive_float, default=None,
                     help="simulated seconds (default: until Ctrl-C / SIGTERM)")
    srv.add_argument("--out", metavar="DIR", type=Path, default=None,
                     help="output directory for the recording and bus log (default: record nothing)")
    srv.add_argument("--wait-for", metavar="MESSAGE", default=None,
                     help="lockstep clock: before publishing each sample (sample 0 included) also wait "
                          "for a frame of this message of another node, e.g. ClutchReference from "
                          "qempc-hil play --follow (the reference of the sample: deterministic across "
                          "processes); before sample 0 until it comes, then up to --wait-timeout; the "
                          "plant then receives only ValveCommand and this message (bus filter) "
                          "(default: publish on the answer alone)")
    srv.add_argument("--wait-timeout", metavar="S", type=positive_float, default=None,
                     help="with --wait-for: wall seconds to wait for its frame after the answer "
                          "(default: the answer timeout)")
    srv.add_argument("-q", "--quiet", action="store_true",
                     help="no status line (by default one line a second on stderr: valve, y, p_A, "
                          "frame rates per message, rejected frames by reason)")
    _add_common(srv, "realtime")
    return verbosity_anywhere(parser)


def _load_configs(args: argparse.Namespace) -> tuple[ClutchParams, NodeConfig]:
    """Clutch parameters and node settings from the files given (strict) and the overrides."""
    params = ClutchParams.from_toml(args.config, strict=True) if args.config is not None else ClutchParams()
    config = (NodeConfig.from_toml(args.node_config, strict=True) if args.node_config is not None
              else NodeConfig())
    changes: dict[str, object] = {}
    if args.seed is not None:
        changes["seed"] = args.seed
    if args.no_noise:
        changes.update(position_noise=0.0, pressure_noise=0.0)
    if args.valve_delay is not None:
        changes["valve_delay"] = args.valve_delay
    if args.hold_time is not None:
        changes["hold_time"] = args.hold_time
    if args.answer_timeout is not None:
        changes["answer_timeout"] = args.answer_timeout
    return params, (config.replace(**changes) if changes else config)


def _check_bus_log_name(name: str) -> None:
    """Refuse a ``--bus-log`` that is not a plain file name of an offered format
    (:func:`qempc.logfiles.check_bus_log_file_name`, the rule of every node)."""
    try:
        check_bus_log_file_name(name)
    except ValueError as exc:
        raise UsageError(f"--bus-log {name!r}: {exc}") from exc


def _make_clock(args: argparse.Namespace, config: NodeConfig) -> Clock:
    wait_for = getattr(args, "wait_for", None)
    if wait_for is None and getattr(args, "wait_timeout", None) is not None:
        raise UsageError("--wait-timeout: only with --wait-for")
    if wait_for is not None:
        if args.clock != "lockstep":
            raise UsageError("--wait-for: only with --clock lockstep (the real-time clock waits for nobody)")
        import dbc

        others = [m.name for m in dbc.load_database().messages if "PLANT" not in m.senders]
        if wait_for not in others:
            raise UsageError(f"--wait-for {wait_for!r}: not a message of another node; one of {', '.join(others)}")
    if args.clock == "lockstep":
        if wait_for is None:
            return LockstepClock(answer_timeout=config.answer_timeout)
        return LockstepClock(answer_timeout=config.answer_timeout, wait_for=wait_for,
                             wait_timeout=args.wait_timeout)
    return RealtimeClock(late_tolerance=config.late_tolerance)


def _open_bus(args: argparse.Namespace, stack: contextlib.ExitStack) -> can.BusABC:
    """The python-can bus of the bus arguments, shut down when ``stack`` closes."""
    try:
        bus = can.cli.create_bus_from_namespace(args)
    except argparse.ArgumentError as exc:
        cause = exc.__cause__ if exc.__cause__ is not None else exc
        given = {k: getattr(args, k) for k in ("interface", "channel", "bitrate") if k in args}
        hint = bus_hint(cause, given.get("channel"))
        raise UsageError(f"cannot open the CAN bus {given or '(from python-can configuration)'}: "
                          f"{type(cause).__name__}: {cause}" + (f". {hint}" if hint else "")) from None
    stack.callback(bus.shutdown)
    return bus


_bus_configured = bus_configured


def _default_to_virtual(args: argparse.Namespace) -> None:
    """``run`` is self-contained: without any bus configuration use a private virtual channel."""
    if _bus_configured(args):
        return
    args.interface = "virtual"
    if "channel" not in args:
        args.channel = f"qempc-plant-{os.getpid()}"
    print(f"{PROG}: no CAN bus configured: using python-can's virtual interface "
          f"(channel {args.channel})", file=sys.stderr)


def _status_to_stderr(line: str) -> None:
    print(f"{PROG}: {line}", file=sys.stderr, flush=True)


def _print_result(result: RunResult, wall: float) -> None:
    node, clk = result.summary["node"], result.summary["clock"]
    print(f"simulated {clk['sim_time']:.3f} s in {clk['wall_time']:.3f} s wall ({clk['clock']} clock, "
          f"{clk['samples']} samples); {wall:.2f} s with setup, files and plot")
    print(f"frames sent: {node['frames_sent']}; valid commands: {node['commands_valid']}; "
          f"rejections: {node['rejections'] or 'none'}; failsafe closes: {node['failsafe_entries']}")
    if clk.get("overruns"):
        print(f"overruns: {clk['overruns']} (worst {1e3 * clk['max_lateness']:.2f} ms late)")
    if clk.get("answer_timeouts"):
        print(f"lockstep answer timeouts: {clk['answer_timeouts']}")
    if node.get("rx_errors"):
        print(f"receive errors (counted, skipped): {node['rx_errors']}")
    for label, path in (("recording", result.recording), ("bus log", result.bus_log),
                        ("plot", result.plot), ("summary", result.summary_file)):
        if path is not None:
            print(f"{label + ':':11s}{path}")


def _run(args: argparse.Namespace) -> int:
    """``run`` / ``serve``: check everything given, open the bus(es), run, print where the files are."""
    params, config = _load_configs(args)
    sequence = load_sequence(args.sequence) if args.command == "run" else None
    if args.out is not None and args.out.exists() and not args.out.is_dir():
        raise UsageError(f"--out {args.out}: exists and is not a directory")
    _check_bus_log_name(args.bus_log)
    keys = load_keys(args.key_file)
    if keys is not None:
        try:
            check_fd_bus_log(args.bus_log)
        except ValueError as exc:
            raise UsageError(f"--bus-log {args.bus_log!r}: {exc}") from None
    clock = _make_clock(args, config)

    if args.command == "run":
        _default_to_virtual(args)
    elif not _bus_configured(args):
        raise UsageError(f"cannot open the CAN bus: no interface given; {no_bus_hint()}")
    if keys is not None:
        args.fd = True      # the secured PDUs are CAN FD frames (python-can's --fd)
    with contextlib.ExitStack() as stack:
        node_bus = _open_bus(args, stack)
        wait_for = getattr(args, "wait_for", None)
        if wait_for is not None:
            # a slow plant (an emulated machine) must not fall behind on frames it ignores: with a
            # backlog the socket drops frames, the awaited one among them
            import dbc

            node_bus.set_filters([{"can_id": dbc.message(name).frame_id, "can_mask": 0x7FF, "extended": False}
                                  for name in ("ValveCommand", wait_for)])
        stop = stack.enter_context(graceful_stop(clock.stop, prog=PROG,
                                                 stopping="stopping after the current sample"))
        wall0 = time.perf_counter()
        if args.command == "run":
            commander_bus = _open_bus(args, stack)
            result = run_open_loop(node_bus, commander_bus, sequence, clock, args.out, args.duration,
                                   params=params, config=config, bus_log=args.bus_log,
                                   plot=not args.no_plot, keys=keys)
        else:
            print(f"{PROG}: serving the plant on {node_bus.channel_info} "
                  f"({args.clock} clock); Ctrl-C to stop", file=sys.stderr)
            status = None if args.quiet else StatusLine(_status_to_stderr)
            result = serve(node_bus, clock, args.duration, args.out, params=params, config=config,
                           bus_log=args.bus_log, plot=not args.no_plot, monitor=status, keys=keys)
        wall = time.perf_counter() - wall0
    _print_result(result, wall)
    status = stopped_status(stop.requested, bounded=args.command == "run" or args.duration is not None)
    if status != EXIT_OK:
        print(f"{PROG}: interrupted; files hold what was simulated", file=sys.stderr)
    return status


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of ``qempc-plant``; returns the exit status."""
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    return run_command(PROG, _run, args,
                       interrupted="aborted; recording and bus log were flushed and closed")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
