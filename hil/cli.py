"""``qempc-hil``: the test bench (plant emulator + runtime + TCU reference player).

Subcommands (each a thin layer over a library function):

- ``run``: one closed-loop run for a scripted reference profile
  (:func:`hil.run.run_hil`); writes the bus log, the cycle record,
  ``metrics.json`` and a Figure-2 style plot to ``--out``;
- ``compare``: several controllers (explicit, exact, relay, minlp) through the
  same lockstep run, compared (:func:`hil.compare.run_compare`);
- ``suite``: ``compare`` on several profiles, summarised against the exact
  NMPC over all of them (:func:`hil.suite.run_suite`);
- ``play``: the TCU reference player alone (for runs with separate processes),
  with a status line a second on stderr (profile, time, r, frames sent;
  ``--quiet``: none);
- ``metrics``: recompute ``metrics.json`` from a run directory's recordings;
- ``describe`` (also ``run --describe``): the columns of ``cycles.csv`` and
  ``truth.csv`` and the keys of ``metrics.json``, with units
  (:func:`hil.report.describe_outputs`).

``run`` uses an in-process ``virtual`` channel unless python-can bus arguments
are given (``-i socketcan -c vcan0``); ``play`` takes what is not given from
python-can's configuration. ``run`` and ``compare`` without ``--tree`` use the tree
:func:`qempc.paths.tree` finds (``./trees/clutch.npz`` if it exists, else the shipped
one) for a controller that needs one.

SIGINT / SIGTERM: ``run`` closes its files before it ends (:func:`hil.run.run_hil`),
``play`` stops the player (:func:`qempc.cli.run_stoppable`: the first signal stops
and says so, a second says "already stopping"). Exit status
(:func:`qempc.cli.run_command`): 0 success, 1 runtime failure, 2 bad arguments, tree,
configuration, profile or bus (one line on stderr, no traceback; ``--debug``: the
traceback too), 130 interrupted.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Optional, Sequence

from dbc.secoc import KEY_FILE_HELP, load_keys
from plant_emulator.faults import FAULT_KINDS
from qempc.cli import (EXIT_OK, HelpFormatter, UsageError, add_verbosity, count,
                       positive_float, run_command, run_stoppable, seed, setup_logging, stopped_status,
                       verbosity_anywhere)
from qempc.logfiles import BUS_LOG_SUFFIXES, check_distinct_logs
from qempc.signals import ignore_late_signals
from runtime.bus import add_bus_arguments, bus_given, open_bus
from runtime.cli import (CONFIG_FOUND, TREE_FOUND, add_config_arguments, add_tree_argument, load_configs,
                         require_clutch, tree_for)
from runtime.config import default_runtime_config_path, load_problem_config
from runtime.contract import REFERENCE

from .report import DEFAULT_NOISE_SEEDS
from .rig import CLOCKS, VELOCITY_SOURCES, player_horizon

from .player import DEFAULT_FOLLOW_TIMEOUT

if TYPE_CHECKING:
    from .player import ReferencePlayer

__all__ = ["main", "build_parser"]

PROG = "qempc-hil"
PROFILE_HELP = ("reference profile: clutch-typical (3 s: 1 mm, disengage to 20 mm in 0.2 s, hold, back to "
                "the 12 mm touch point, slow ramp to 2 mm), steps (4 s of steps across the range), "
                "random:N (seeded steps and ramps), or a .toml/.csv file of (t, r) breakpoints with "
                "optional step markers")
#: The fault kinds of ``--fault KIND:MESSAGE...`` (bias takes SIGNAL:VALUE too, delay SECONDS).
WINDOW_KINDS = tuple(k for k in FAULT_KINDS if k not in ("bias", "delay"))
FAULT_SPEC = (f"KIND:MESSAGE[:START[:STOP]] with KIND {', '.join(WINDOW_KINDS)}, "
              "bias:MESSAGE:SIGNAL:VALUE[:START[:STOP]] or delay:MESSAGE:SECONDS[:START[:STOP]]")


def _fault(text: str) -> dict:
    """argparse type of ``--fault``: :data:`FAULT_SPEC` -> the table of a
    :class:`plant_emulator.faults.InjectedFault`.

    >>> _fault("drop:ClutchPosition:1.0:1.2")
    {'kind': 'drop', 'message': 'ClutchPosition', 'start': 1.0, 'stop': 1.2}
    >>> _fault("delay:ClutchPosition:0.02:1.0")
    {'kind': 'delay', 'message': 'ClutchPosition', 'value': 0.02, 'start': 1.0}

    :raises argparse.ArgumentTypeError: not of that form, or an unknown kind
    """
    parts = text.split(":")
    if parts[0] not in FAULT_KINDS:
        raise argparse.ArgumentTypeError(f"fault {text!r}: unknown kind {parts[0]!r}; expected {FAULT_SPEC}")
    try:
        if parts[0] == "bias":
            if len(parts) < 4:
                raise ValueError
            out = {"kind": "bias", "message": parts[1], "signal": parts[2], "value": float(parts[3])}
            rest = parts[4:]
        elif parts[0] == "delay":
            if len(parts) < 3:
                raise ValueError
            out = {"kind": "delay", "message": parts[1], "value": float(parts[2])}
            rest = parts[3:]
        else:
            if len(parts) < 2:
                raise ValueError
            out = {"kind": parts[0], "message": parts[1]}
            rest = parts[2:]
        if len(rest) > 2:
            raise ValueError
        if rest:
            out["start"] = float(rest[0])
        if len(rest) > 1:
            out["stop"] = float(rest[1])
    except ValueError:
        raise argparse.ArgumentTypeError(f"fault {text!r}: expected {FAULT_SPEC}") from None
    return out


def _seed_list(text: str) -> list[int]:
    """argparse type of ``--plant-seeds``: comma-separated integers >= 0."""
    from .compare import parse_seeds
    from .errors import HilConfigError

    try:
        return parse_seeds(text)
    except HilConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--profile", metavar="NAME|FILE", default="clutch-typical", help=PROFILE_HELP)
    p.add_argument("--clock", choices=CLOCKS, default="lockstep",
                   help="lockstep: simulated time, deterministic and faster than real time; "
                        "realtime: 10 ms samples on absolute monotonic deadlines, real timing")
    p.add_argument("--out", metavar="DIR", type=Path, required=True,
                   help="output directory (created if missing)")
    p.add_argument("--duration", metavar="S", type=positive_float, default=None,
                   help="simulated seconds (default: the profile's duration)")
    p.add_argument("--plant-config", metavar="TOML", type=Path, default=None,
                   help="plant node settings: the [node] table (noise, seed, valve delay, hold "
                        "time, faults) of e.g. configs/plant.toml (default: built-in settings)")
    p.add_argument("--seed", type=seed, default=None, help="seed of the plant's sensor noise")
    p.add_argument("--no-noise", action="store_true", help="noise-free sensors (DBC quantization only)")
    p.add_argument("--fault", metavar="SPEC", type=_fault, action="append", default=[],
                   help=f"inject a plant fault, {FAULT_SPEC} (SI units, simulated seconds); "
                        "repeatable, e.g. --fault drop:ClutchPosition:1.0:1.2")
    p.add_argument("--velocity", choices=VELOCITY_SOURCES, default="estimator",
                   help="velocity given to the controller: the runtime's Kalman estimate, or (lockstep "
                        "only, for comparison) the plant's true velocity")
    p.add_argument("--bus-log", metavar="NAME", default="bus.blf",
                   help="file name (in --out) of the bus log (crash-safe, rotated); the suffix picks "
                        f"the format: {', '.join(BUS_LOG_SUFFIXES)}")
    p.add_argument("--no-plot", action="store_true", help="do not write the PNG plots")
    p.add_argument("--key-file", metavar="TOML", type=Path, default=None, help=KEY_FILE_HELP)


class _DescribeAction(argparse.Action):
    """``--describe``: print the output files' columns and metric keys with units, exit 0 (like ``--version``)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings=option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        from .report import describe_outputs

        sys.stdout.write(describe_outputs())
        parser.exit()


def _add_run(sub) -> None:
    run = sub.add_parser(
        "run", allow_abbrev=False, help="closed loop with the plant emulator and a reference player",
        formatter_class=HelpFormatter,
        description="Test-bench run: the controller, the plant emulator (full 5th-order model) and a "
                    "TCU reference player on one bus (an in-process virtual channel unless bus "
                    "arguments are given, e.g. -i socketcan -c vcan0). Writes to --out: cycles.csv, "
                    "truth.csv, the bus log, metrics.json, summary.json, figure2.png (valve flow and "
                    "position vs time, paper Figure 2 style) and velocity.png. With --contract: your "
                    "own system's plant model behind its DBC, one directory per noise seed (cycles.csv, "
                    "truth.csv, bus.blf, summary.json) and metrics.json and tracking.png in --out.")
    run.add_argument("--describe", action=_DescribeAction,
                     help="print the columns of cycles.csv and truth.csv and the keys of metrics.json "
                          "with their units, and exit")
    add_tree_argument(run)
    _add_run_options(run)
    add_config_arguments(run)
    _add_contract_options(run)
    add_bus_arguments(run, "bus arguments (python-can; default: an in-process virtual channel)")
    run.set_defaults(func=cmd_run)


def _add_contract_options(run: argparse.ArgumentParser) -> None:
    g = run.add_argument_group(
        "a problem of your own (--contract)",
        "Your plant model behind your DBC: --config is the problem file ([problem] model = ...), --tree its "
        "tree, --profile a reference of qempc-partition simulate's form (step:T0=R0,..., ramp:..., const:R "
        "or a CSV) and --duration is required. Writes seed<N>/ (cycles.csv, truth.csv, bus.blf, "
        "summary.json) per noise seed, metrics.json and tracking.png.")
    g.add_argument("--contract", metavar="TOML", type=Path, default=None,
                   help="the contract table (NAME.contract.toml) of your DBC and problem")
    g.add_argument("--noise", metavar="NAME=STD,...", default=None,
                   help="sensor noise per design state (SI), on the signal that measures it ([plant] of the "
                        "contract), e.g. theta=0.002")
    g.add_argument("--noise-seeds", metavar="N", type=count, default=1,
                   help="runs with noise seeds --seed (default 0) .. --seed + N - 1")
    g.add_argument("--s0", metavar="NAME=VALUE,...", default=None,
                   help="initial design state (default: the centre of the problem's box)")


def _add_compare(sub) -> None:
    p = sub.add_parser(
        "compare", allow_abbrev=False, help="run several controllers on the same plant and reference",
        formatter_class=HelpFormatter,
        description="Run each controller (explicit tree, exact online NMPC, relay baseline, minlp) "
                    "through the same lockstep runs (runtime loop, CAN contract, full 5th-order plant) on "
                    "several plant sensor-noise seeds (every controller on every seed) and compare "
                    "metrics computed from the recorded data: mean, min and max over the seeds. Writes "
                    "DIR/comparison.json, DIR/comparison.md, DIR/comparison.png (paper Figure 2 of the "
                    "first seed: explicit red, exact blue, reference black, relay green, minlp magenta) "
                    "and one run directory per controller and seed (DIR/<controller>/seed<S>).")
    p.add_argument("--profile", metavar="NAME|FILE|random", default="clutch-typical",
                   help="clutch-typical, steps, a .toml/.csv file, or random (seeded steps and ramps "
                        "over the reference range, see --seed)")
    p.add_argument("--seed", type=seed, default=1, help="seed of the random profile")
    _add_comparison_options(p, velocity_default="both")
    p.set_defaults(func=cmd_compare)


def _add_suite(sub) -> None:
    p = sub.add_parser(
        "suite", allow_abbrev=False, help="compare controllers over several reference profiles",
        formatter_class=HelpFormatter,
        description="Run the comparison of 'compare' on every profile of a list (same controllers, runtime "
                    "rules and noise seeds) and summarise each controller against a reference controller "
                    "over all of them: per profile the cost, cost after start-up and valve switches as "
                    "ratios to the reference; over the profiles their geometric mean and worst, how many "
                    "profiles are within 3 % of the reference and below the relay. Writes DIR/<profile>/ "
                    "(each a 'compare' directory), DIR/suite.json and DIR/suite.md.")
    p.add_argument("--profiles", metavar="LIST", default="clutch-typical,steps,random:1-6",
                   help="comma-separated profiles as for compare --profile; random:A-B is random:A ... "
                        "random:B")
    p.add_argument("--reference", metavar="NAME", default="exact",
                   help="the controller the ratios are taken against")
    _add_comparison_options(p, velocity_default="estimator")
    p.set_defaults(func=cmd_suite)


def _add_comparison_options(p: argparse.ArgumentParser, velocity_default: str) -> None:
    """The options ``compare`` and ``suite`` share (controllers, files, seeds, options)."""
    from runtime.controllers import known_controllers

    p.add_argument("--controllers", metavar="LIST", default="explicit,exact,relay",
                   help=f"comma-separated controller names ({', '.join(known_controllers())})")
    p.add_argument("--out", metavar="DIR", type=Path, required=True, help="output directory")
    p.add_argument("--tree", metavar="NPZ", type=Path, default=None,
                   help=f"tree artifact of the explicit controller (default: {TREE_FOUND})")
    p.add_argument("--config", metavar="TOML", type=Path, default=None,
                   help=f"problem file (default: {CONFIG_FOUND})")
    p.add_argument("--runtime-config", metavar="TOML", type=Path, default=None,
                   help="runtime settings, incl. [controller.relay] etc. (default: ./configs/runtime.toml "
                        "if it exists, else the shipped one)")
    p.add_argument("--velocity", choices=VELOCITY_SOURCES + ("both",), default=velocity_default,
                   help="velocity given to the controllers: estimator (deployed), truth (PlantTruth, "
                        "test bench only) or both (two runs each)")
    p.add_argument("--duration", metavar="S", type=positive_float, default=None,
                   help="simulated seconds (default: the profile's duration)")
    seeds = p.add_mutually_exclusive_group()
    seeds.add_argument("--noise-seeds", metavar="N", type=count, default=DEFAULT_NOISE_SEEDS,
                       help="run every controller on the plant sensor-noise seeds 0..N-1 (--plant-seeds "
                            "wins)")
    seeds.add_argument("--plant-seeds", metavar="LIST", type=_seed_list, default=None,
                       help="run every controller on these plant sensor-noise seeds, e.g. 0,1,2")
    p.add_argument("--no-noise", action="store_true", help="noise-free sensors")
    p.add_argument("--option", metavar="NAME.KEY=VALUE", action="append", default=[],
                   help="controller option, e.g. relay.t_lead=0.02 or minlp.time_limit=2 (repeatable)")
    p.add_argument("--no-gap", action="store_true",
                   help="do not solve the exact problem at the recorded states (first-move difference)")
    p.add_argument("--no-plot", action="store_true", help="no comparison.png")
    p.add_argument("--key-file", metavar="TOML", type=Path, default=None, help=KEY_FILE_HELP)
    add_verbosity(p)


def _add_play_and_metrics(sub) -> None:
    play = sub.add_parser(
        "play", allow_abbrev=False,
        help="play a reference profile as the TCU (ClutchReference and ClutchPreview frames)",
        formatter_class=HelpFormatter,
        description="Send ClutchReference = r(t) of a profile every 10 ms on absolute deadlines "
                    "(the TCU side of a run with separate processes), each followed by "
                    "ClutchPreview = r(t + N Ts) with the horizon N x Ts of --config's problem, "
                    "until the profile ends (or --duration), Ctrl-C or SIGTERM. With --follow on "
                    "the plant's time instead: r(0) at once, then r(t_k+1) for each plant sample k "
                    "once the controller answered it (for qempc-plant serve --clock lockstep "
                    "--wait-for ClutchReference: deterministic across processes).")
    play.add_argument("--profile", metavar="NAME|FILE", default="clutch-typical",
                      help="built-in profile name or .toml/.csv file")
    play.add_argument("--duration", metavar="S", type=positive_float, default=None,
                      help="seconds to play (default: the profile's duration, with --follow until "
                           "Ctrl-C / SIGTERM; the last value is held)")
    play.add_argument("--follow", action="store_true",
                      help="play on the plant's time: count its samples by its PlantTruth frames (the "
                           "first is sample 0, AliveCounter jumps count lost frames) and send r(t_k+1) "
                           "when the controller answered sample k (a ValveCommand) or after "
                           "--follow-timeout; start it after a lockstep plant that waits for it")
    play.add_argument("--follow-timeout", metavar="S", type=positive_float, default=DEFAULT_FOLLOW_TIMEOUT,
                      help="with --follow: wall seconds to wait for the controller's answer to a sample "
                           "(a dropped or rejected trigger frame has none) before the next reference")
    play.add_argument("--fault", metavar="SPEC", type=_fault, action="append", default=[],
                      help=f"inject a fault on the player's frames ({REFERENCE} or ClutchPreview), "
                           f"{FAULT_SPEC} (profile seconds); repeatable, e.g. "
                           f"--fault drop:{REFERENCE}:1.0:1.3")
    play.add_argument("--config", metavar="TOML", type=Path, default=None,
                      help="problem file: ClutchPreview = r(t + N Ts) with its horizon N x Ts "
                           f"(default: {CONFIG_FOUND})")
    play.add_argument("--key-file", metavar="TOML", type=Path, default=None, help=KEY_FILE_HELP)
    play.add_argument("-q", "--quiet", action="store_true",
                      help="no status line (by default one line a second on stderr: profile, time, "
                           "reference r in mm, frames sent)")
    add_verbosity(play)
    add_bus_arguments(play, "bus arguments (python-can; missing values come from CAN_INTERFACE/CAN_CHANNEL "
                            "or the python-can config file)")
    play.set_defaults(func=cmd_play)

    met = sub.add_parser(
        "metrics", allow_abbrev=False, help="recompute metrics.json from a run directory",
        formatter_class=HelpFormatter,
        description="Recompute the metrics of a run from its recorded data only (cycles.csv and, "
                    "if present, truth.csv) and print them (and write them with --write).")
    met.add_argument("dir", metavar="DIR", type=Path, help="run directory (the --out of run)")
    met.add_argument("--write", action="store_true", help="also write DIR/metrics.json")
    met.add_argument("--truth", metavar="CSV", type=Path, default=None,
                     help="plant ground-truth recording (default: DIR/truth.csv if present), e.g. the "
                          "truth.csv of 'qempc-plant serve --out'")
    met.add_argument("--config", metavar="TOML", type=Path, default=None,
                     help=f"problem file for Ts and [y_min, y_max] (default: {CONFIG_FOUND})")
    add_verbosity(met)
    met.set_defaults(func=cmd_metrics)

    desc = sub.add_parser(
        "describe", allow_abbrev=False, help="the columns of cycles.csv / truth.csv and the metrics.json keys",
        formatter_class=HelpFormatter,
        description="Print the columns of a run's cycles.csv (runtime.cyclelog.COLUMNS and the bench's "
                    "PlantTruth columns) and truth.csv and the keys of metrics.json, each with its unit "
                    "(the same as 'run --describe').")
    add_verbosity(desc)
    desc.set_defaults(func=cmd_describe)


def build_parser() -> argparse.ArgumentParser:
    """The ``qempc-hil`` argument parser."""
    parser = argparse.ArgumentParser(
        prog=PROG, allow_abbrev=False, formatter_class=HelpFormatter,
        description="Test bench of the explicit MPC: the runtime, the plant emulator and a TCU "
                    "reference player on one CAN bus; runs, comparisons and their metrics.",
        epilog="examples:\n"
               "  qempc-hil run --profile clutch-typical --clock realtime --out out/demo\n"
               "  qempc-hil compare --profile steps --out out/compare")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_run(sub)
    _add_compare(sub)
    _add_suite(sub)
    _add_play_and_metrics(sub)
    return verbosity_anywhere(parser)


# --------------------------------------------------------------------------- commands
def _fmt(v: Optional[float], fmt: str, scale: float = 1.0) -> str:
    return "n/a" if v is None else format(scale * v, fmt)


def _print_run(result) -> None:
    m = result.metrics
    lat, comp = m["reaction_latency_ms"], m["compute_time_us"]
    print(f"{m['profile']} ({m['clock']}, {m['controller']}): {m['cycles']} cycles, "
          f"{m['duration_s']:.2f} s")
    print(f"position {_fmt(m['min_position_m'], '.3f', 1e3)} .. {_fmt(m['max_position_m'], '.3f', 1e3)} mm, "
          f"constraint violations {m['constraint_violations']} ({_fmt(m.get('time_above_y_max_s'), '.1f', 1e3)} ms "
          f"above y_max, {_fmt(m.get('time_below_y_min_s'), '.1f', 1e3)} ms below y_min), tracking RMS "
          f"{_fmt(m['tracking_rms_m'], '.3f', 1e3)} mm, valve switches {m['valve_switches']}")
    print(f"failsafe cycles {m['failsafe_cycles']}, deadline misses {m['deadline_misses']}, "
          f"compute p99 {_fmt(comp['p99'], '.1f')} us, reaction latency p99 {_fmt(lat['p99'], '.3f')} ms, "
          f"velocity estimate RMS {_fmt(m['velocity_estimate_rms_m_s'], '.4f')} m/s")
    for label, key in (("metrics", "metrics"), ("plot", "plot"), ("velocity plot", "velocity_plot"),
                       ("cycle record", "cycles"), ("truth", "truth"), ("bus log", "bus_log"),
                       ("summary", "summary")):
        if key in result.files:
            print(f"{label + ':':15s}{result.files[key]}")


def cmd_run(args: argparse.Namespace) -> int:
    """``run``: one closed-loop run; prints its key figures and where the files are."""
    from .run import RunOptions, run_hil

    if args.contract is not None:
        return _run_contract(args)
    require_clutch(None, args.config)
    problem, runtime = load_configs(args)
    tree = tree_for(args.tree, runtime.controller.name)
    require_clutch(tree, None)
    if args.out.exists() and not args.out.is_dir():
        raise UsageError(f"--out {args.out}: exists and is not a directory")
    try:
        check_distinct_logs({"--bus-log": args.out / args.bus_log, "cycles.csv": args.out / "cycles.csv",
                             "truth.csv": args.out / "truth.csv"})
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    factory = (lambda: open_bus(args)) if bus_given(args) else None
    if factory is not None and args.key_file is not None:
        args.fd = True      # the secured PDUs are CAN FD frames (python-can's --fd)
    result = run_hil(RunOptions(
        tree=tree, profile=args.profile, out_dir=args.out, clock=args.clock, problem=problem,
        runtime=runtime, bus_factory=factory, node_config=args.plant_config, seed=args.seed,
        noise=not args.no_noise, faults=tuple(args.fault), velocity=args.velocity, duration=args.duration,
        bus_log=args.bus_log, plot=not args.no_plot, key_file=args.key_file))
    _print_run(result)
    status = stopped_status(bool(result.summary.get("interrupted")), bounded=True)   # a profile's end
    if status != EXIT_OK:
        print(f"{PROG}: interrupted; the files hold what was run", file=sys.stderr)
    return status


def _run_contract(args: argparse.Namespace) -> int:
    """``run --contract``: a problem of your own over its contract, each noise seed."""
    from partition_tools.cli import named_values, state_values
    from partition_tools.problems import load_problem

    from .contract_run import ContractRunOptions, run_contract_hil

    if args.config is None or args.tree is None or args.duration is None:
        raise UsageError("--contract needs --config (the problem file), --tree and --duration")
    problem = load_problem(args.config)
    noise = named_values(args.noise, "--noise", problem.state_names) if args.noise else {}
    if args.noise_seeds > 1 and not noise:
        raise UsageError("--noise-seeds > 1 needs --noise NAME=STD,... (without noise every seed is the same run)")
    first = args.seed if args.seed is not None else 0
    factory = (lambda: open_bus(args)) if bus_given(args) else None
    if factory is not None and args.key_file is not None:
        args.fd = True      # the secured PDUs are CAN FD frames
    report = run_contract_hil(ContractRunOptions(
        contract=args.contract, config=args.config, tree=args.tree, profile=args.profile, duration=args.duration,
        out_dir=args.out, clock=args.clock, seeds=tuple(range(first, first + args.noise_seeds)), noise=noise,
        s0=state_values(args.s0, "--s0", problem) if args.s0 else None,
        faults=tuple(args.fault), runtime=args.runtime_config, bus_factory=factory, plot=not args.no_plot,
        key_file=args.key_file))
    m = report["metrics"]
    print(f"{report['problem']} over CAN ({args.clock}), {len(m['seeds'])} seed(s) {m['seeds']}, profile {args.profile}")
    for key in ("cost", "violations", "switches", "rms_error", "max_abs_error"):
        print(f"  {key:14s} {m['mean'][key]:.6g} [{m['min'][key]:.6g}, {m['max'][key]:.6g}]")
    print(f"  failsafe cycles {sum(report['failsafe_cycles'].values())}, deadline misses "
          f"{sum(report['deadline_misses'].values())}")
    print(f"wrote {args.out / 'metrics.json'}" + (f", {report['figure']}" if report.get("figure") else ""))
    status = stopped_status(bool(report["interrupted"]), bounded=True)   # the duration's end
    if status != EXIT_OK:
        print(f"{PROG}: interrupted; the files hold what was run", file=sys.stderr)
    return status


def _comparison_kwargs(args: argparse.Namespace) -> dict:
    """The keyword arguments of :func:`hil.compare.run_compare` from the shared options."""
    from .compare import parse_options

    require_clutch(args.tree, args.config)
    return dict(tree=args.tree, problem=args.config, runtime=args.runtime_config or default_runtime_config_path(),
                velocity=args.velocity, duration=args.duration, noise=not args.no_noise,
                noise_seeds=args.noise_seeds or DEFAULT_NOISE_SEEDS, plant_seeds=args.plant_seeds,
                controller_options=parse_options(args.option), gap=not args.no_gap, plot=not args.no_plot,
                key_file=args.key_file)


def cmd_suite(args: argparse.Namespace) -> int:
    """``suite``: run every profile, then print the summary as JSON."""
    from .suite import parse_profiles, run_suite

    controllers = args.controllers.split(",")
    versus = "relay" if "relay" in (c.strip() for c in controllers) else None
    result = run_suite(parse_profiles(args.profiles), controllers, out_dir=args.out,
                       reference=args.reference, versus=versus, **_comparison_kwargs(args))
    print(json.dumps({"out": str(args.out), "seeds": result["seeds"], "summary": result["summary"]},
                     indent=2, sort_keys=True))
    return EXIT_OK


def cmd_compare(args: argparse.Namespace) -> int:
    """``compare``: run, then print a short JSON summary."""
    from .compare import run_compare

    comparison = run_compare(args.profile, args.controllers.split(","), out_dir=args.out, seed=args.seed,
                             **_comparison_kwargs(args))
    keys = ("closed_loop_cost", "closed_loop_cost_min", "closed_loop_cost_max",
            "closed_loop_cost_after_startup", "closed_loop_cost_after_startup_min",
            "closed_loop_cost_after_startup_max", "tracking_rms_m", "constraint_violations",
            "valve_switches", "supply_air_g", "max_position_m", "time_above_y_max_s", "seeds")
    summary = {n: {k: m.get(k) for k in keys} for n, m in comparison.items()}
    for n, m in comparison.items():
        if "gap_vs_exact" in m:
            summary[n]["closed_loop_cost_vs_exact_rel"] = m["gap_vs_exact"]["closed_loop_cost"]["rel"]
        if m.get("first_move_vs_exact"):
            summary[n]["first_move_diff_fraction"] = m["first_move_vs_exact"]["first_move_diff_fraction"]
    print(json.dumps({"out": str(args.out), "summary": summary}, indent=2, sort_keys=True))
    return EXIT_OK


#: Wall seconds between two status lines of ``play``.
STATUS_INTERVAL = 1.0


def play_status(player, t: float, duration: float) -> str:
    """The status line of ``play`` at ``t`` seconds since the start: profile, time, r, frames sent."""
    line = (f"{player.profile.name}  t={t:.2f} / {duration:.2f} s  r={1e3 * player.profile.value(t):.2f} mm  "
            f"sent {player.sent} {REFERENCE}")
    if player.send_errors:
        line += f", send errors {player.send_errors}"
    return f"{line} on {getattr(player.bus, 'channel_info', 'the bus')}"


def follow_status(player, duration: Optional[float]) -> str:
    """The status line of ``play --follow``: profile, plant sample and its time, r, frames sent."""
    k = max(player.plant_sample, 0)
    t = k * player.period
    end = "" if duration is None else f" / {duration:.2f}"
    line = (f"{player.profile.name}  following: plant sample {player.plant_sample} (t={t:.2f}{end} s)  "
            f"r={1e3 * player.profile.value(t):.2f} mm  sent {player.sent} {REFERENCE}")
    if player.unanswered:
        line += f", unanswered samples {player.unanswered}"
    if player.send_errors:
        line += f", send errors {player.send_errors}"
    return f"{line} on {getattr(player.bus, 'channel_info', 'the bus')}"


def cmd_play(args: argparse.Namespace) -> int:
    """``play``: the reference player on the bus until the profile ends, Ctrl-C or SIGTERM.

    :raises hil.errors.ProfileError: an unknown profile or a bad profile file
    :raises runtime.errors.BusSetupError: the bus cannot be opened
    """
    from .player import ReferencePlayer
    from .profiles import resolve_profile

    from plant_emulator.faults import InjectedFault

    from .rig import TCU_MESSAGES

    stop = getattr(args, "stop", None)
    profile = resolve_profile(args.profile)
    follow = getattr(args, "follow", False)
    duration = (None if follow else profile.duration) if args.duration is None else args.duration
    faults = []
    for i, spec in enumerate(getattr(args, "fault", [])):
        if spec["message"] not in TCU_MESSAGES:
            raise UsageError(f"--fault {spec['kind']}:{spec['message']}: the player sends only "
                             f"{', '.join(TCU_MESSAGES)}")
        faults.append(InjectedFault.from_mapping(spec, f"--fault[{i}]"))
    keys = load_keys(args.key_file)
    problem = load_problem_config(args.config)
    if keys is not None or problem.trajectory:
        args.fd = True      # the secured PDUs and ClutchTrajectory are CAN FD frames (python-can's --fd)
    bus = open_bus(args)
    try:
        player = ReferencePlayer(bus, profile, preview_horizon=player_horizon(problem), keys=keys, faults=faults,
                                 trajectory_step=problem.Ts if problem.trajectory else None)
        if stop is not None:
            stop.bind(player.request_stop)
        if follow:
            _play(player, duration, args.quiet, follow_timeout=args.follow_timeout)
        else:
            _play(player, duration, args.quiet)
    finally:
        bus.shutdown()
    if stop is not None:
        stop.finish()
    result = {"profile": profile.name, "sent": player.sent, "send_errors": player.send_errors}
    if follow:
        result.update(plant_samples=player.plant_sample + 1, plant_frames_lost=player.plant_frames_lost,
                      unanswered=player.unanswered, rx_errors=player.rx_errors)
    if faults:
        result["faults_applied"] = {f"{k}:{m}": n for (k, m), n in player.faults.applied.items()}
    print(json.dumps(result))
    # the profile's end, or --duration; following without --duration: the signal is the normal end
    return stopped_status(stop is not None and stop.requested, bounded=duration is not None)


def _play(player: "ReferencePlayer", duration: Optional[float], quiet: bool,
          follow_timeout: Optional[float] = None) -> None:
    """Run the player to its end (or a stop request), with a status line a second unless ``quiet``;
    with ``follow_timeout`` on the plant's time (:meth:`ReferencePlayer.follow`)."""
    t0 = time.monotonic()
    if follow_timeout is None:
        thread = player.start(duration)
    else:
        thread = player.start_following(duration, follow_timeout)
    next_status = t0 + STATUS_INTERVAL
    while thread.is_alive():
        thread.join(0.05)
        now = time.monotonic()
        if not quiet and now >= next_status and thread.is_alive():
            if follow_timeout is None:
                line = play_status(player, min(now - t0, duration), duration)
            else:
                line = follow_status(player, duration)
            print(line, file=sys.stderr, flush=True)
            while next_status <= now:
                next_status += STATUS_INTERVAL
    player.stop()


def _old_metrics(path: Path) -> dict:
    """The metrics a ``metrics.json`` holds (read with the size limit; HilError if it is not JSON)."""
    from qempc.tomlconf import read_text

    from .errors import HilError

    try:
        old = json.loads(read_text(path, "metrics", HilError))
    except ValueError as exc:
        raise HilError(f"{path}: not a metrics file (invalid JSON: {exc})") from exc
    if not isinstance(old, dict):
        raise HilError(f"{path}: not a metrics file (not a JSON object)")
    return old


def cmd_metrics(args: argparse.Namespace) -> int:
    """``metrics``: recompute (and with ``--write`` store) the metrics of a run directory; a record
    whose cycle numbers repeat or go back is refused, one cut off before the run's end (its
    ``summary.json``) is not complete (:func:`hil.recorder.check_against_summary`)."""
    from .metrics import compute_metrics, write_metrics
    from .recorder import check_against_summary, load_run

    problem = load_problem_config(args.config)
    if not (args.dir / "cycles.csv").exists():
        raise UsageError(f"{args.dir / 'cycles.csv'}: no cycle record")
    if args.truth is not None and not args.truth.exists():
        raise UsageError(f"--truth {args.truth}: no such file")
    cycles, truth = load_run(args.dir, args.truth)
    metrics = check_against_summary(args.dir, cycles, compute_metrics(
        cycles, truth, ts=problem.Ts, y_min=problem.y_min, y_max=problem.y_max))
    if args.write:
        old = {}
        if (args.dir / "metrics.json").exists():
            old = _old_metrics(args.dir / "metrics.json")
        write_metrics({**{k: v for k, v in old.items() if k not in metrics}, **metrics},
                      args.dir / "metrics.json")
    print(json.dumps(metrics, indent=2, sort_keys=True))
    return EXIT_OK


def cmd_describe(args: argparse.Namespace) -> int:  # noqa: ARG001
    """``describe``: the output files' columns and the metric keys, with units."""
    from .report import describe_outputs

    sys.stdout.write(describe_outputs())
    return EXIT_OK


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of ``qempc-hil``; returns the exit status.

    A run interrupted by Ctrl-C closes its files before the interrupt reaches here
    (:func:`hil.run.run_hil`). Called as the console script (``argv`` None), SIGINT and
    SIGTERM are ignored once the command has returned, so a late Ctrl-C cannot turn a
    clean end into a traceback or exit -2 during interpreter exit.
    """
    try:
        args = build_parser().parse_args(argv)
        setup_logging(args.verbose)
        if args.command == "play":
            return run_stoppable(PROG, cmd_play, args, console=argv is None, stopping="stopping the player")
        return run_command(PROG, args.func, args,
                           interrupted="interrupted; the files of the run so far were closed")
    finally:
        if argv is None:
            ignore_late_signals()
