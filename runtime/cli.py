"""``qempc-runtime``: the explicit MPC controller on a CAN bus, and its HIL harness.

Subcommands (each a thin layer over a library function):

- ``run``: the controller alone (:class:`runtime.loop.ControlLoop`) on any
  python-can bus until ``--duration``, Ctrl-C or SIGTERM;
- ``hil``: controller + plant emulator + TCU reference player for a scripted
  reference profile (:func:`runtime.hil.run_hil`); writes the bus log, the
  cycle record, ``metrics.json`` and a Figure-2 style plot to ``--out``;
- ``compare``: several controllers (explicit, exact, relay, minlp) through the
  same lockstep HIL, compared (:mod:`runtime.compare`, registered here);
- ``play``: the TCU reference player alone (for HIL with separate processes);
- ``metrics``: recompute ``metrics.json`` from a run directory's recordings;
- ``check``: verify a tree artifact against the problem configuration.

Bus selection is python-can's own (``can.cli.add_bus_arguments``):
``-i/--interface``, ``-c/--channel``, ``-b/--bitrate``, ``--bus-kwargs`` ...;
for ``run``/``play`` what is not given comes from python-can's configuration
(``CAN_INTERFACE``/``CAN_CHANNEL``/``CAN_CONFIG`` environment, ``~/.canrc``,
``can.ini``); ``hil`` uses an in-process ``virtual`` channel unless bus
arguments are given.

Exit status: 0 success, 1 runtime failure, 2 bad arguments, tree, configuration,
profile or bus (one line on stderr, no traceback), 130 ``hil`` interrupted.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Optional, Sequence

EXIT_OK, EXIT_FAILURE, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
_BUS_KEYS = ("channel", "interface", "bitrate", "fd", "data_bitrate", "timing", "bus_kwargs", "can_filters")
_REPO = Path(__file__).resolve().parents[1]


class _UsageError(Exception):
    """Printed as one line, exit status 2."""


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0.0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def _int_at_least(lo: int):
    """argparse type: an integer >= lo."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {text!r}")
        return value
    return parse


_count = _int_at_least(1)
_seed = _int_at_least(0)


def _fault(text: str) -> dict:
    """KIND:MESSAGE[:START[:STOP]] or bias:MESSAGE:SIGNAL:VALUE[:START[:STOP]]."""
    parts = text.split(":")
    try:
        if parts[0] == "bias":
            if len(parts) < 4:
                raise ValueError
            out = {"kind": "bias", "message": parts[1], "signal": parts[2], "value": float(parts[3])}
            rest = parts[4:]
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
        raise argparse.ArgumentTypeError(
            f"fault {text!r}: expected KIND:MESSAGE[:START[:STOP]] (kinds drop, corrupt_crc, "
            "repeat_counter, wrong_length) or bias:MESSAGE:SIGNAL:VALUE[:START[:STOP]]") from None
    return out


def _add_configs(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("configuration")
    g.add_argument("--config", metavar="TOML", type=Path, default=None,
                   help="problem file: its [plant] and [problem] tables must match the tree (problem "
                        "hash, box X, levels, horizon); Ts, e_sat and the estimator's plant constants "
                        "come from it (default: configs/clutch.toml)")
    g.add_argument("--runtime-config", metavar="TOML", type=Path, default=None,
                   help="runtime settings: [controller], [failsafe], [loop], [watchdog], [estimator], "
                        "[send], [rt], [log] (default: configs/runtime.toml if it exists, else built-in "
                        "defaults equal to that file)")
    g.add_argument("--controller", metavar="NAME", default=None,
                   help="controller by registry name (explicit, relay, exact, minlp) or 'module:Class'; "
                        "overrides [controller] name (default: explicit)")
    g.add_argument("-v", "--verbose", action="count", default=0,
                   help="more log output on stderr (-v info, -vv debug)")


def _add_tree(p: argparse.ArgumentParser, required: bool) -> None:
    p.add_argument("--tree", metavar="NPZ", type=Path, required=required, default=None,
                   help="tree artifact (.npz) of the explicit controller, e.g. trees/clutch.npz; "
                        "schema, checksum and problem hash are verified, a mismatch refuses to start"
                        + ("" if required else " (needed by the explicit controller)"))


def _add_bus(p: argparse.ArgumentParser, title: str) -> None:
    import can.cli

    can.cli.add_bus_arguments(p, group_title=title)


def _add_hil_options(p: argparse.ArgumentParser, out_help: str = "output directory (created if missing)") -> None:
    p.add_argument("--profile", metavar="NAME|FILE", default="clutch-typical",
                   help="reference profile: clutch-typical (3 s: 1 mm, disengage to 20 mm in 0.2 s, "
                        "hold, back to the 12 mm touch point, slow ramp to 2 mm) or steps (4 s of "
                        "steps across the range), or a .toml/.csv file of (t, r) breakpoints with "
                        "optional step markers (default: clutch-typical)")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep",
                   help="lockstep: simulated time, deterministic and faster than real time; "
                        "realtime: 10 ms samples on absolute monotonic deadlines, real timing "
                        "(default: lockstep)")
    p.add_argument("--out", metavar="DIR", type=Path, required=True,
                   help=out_help)
    p.add_argument("--duration", metavar="S", type=_positive, default=None,
                   help="simulated seconds (default: the profile's duration)")
    p.add_argument("--plant-config", metavar="TOML", type=Path, default=None,
                   help="plant node settings: the [node] table (noise, seed, valve delay, hold "
                        "time, faults) of e.g. configs/plant.toml (default: built-in settings)")
    p.add_argument("--seed", type=_seed, default=None, help="seed of the plant's sensor noise")
    p.add_argument("--no-noise", action="store_true", help="noise-free sensors (DBC quantization only)")
    p.add_argument("--fault", metavar="SPEC", type=_fault, action="append", default=[],
                   help="inject a plant fault, KIND:MESSAGE[:START[:STOP]] with KIND drop, "
                        "corrupt_crc, repeat_counter or wrong_length, or "
                        "bias:MESSAGE:SIGNAL:VALUE[:START[:STOP]] (SI units, simulated seconds); "
                        "repeatable, e.g. --fault drop:ClutchPosition:1.0:1.2")
    p.add_argument("--velocity", choices=("estimate", "truth"), default="estimate",
                   help="velocity given to the controller: the Kalman estimate, or (lockstep only, "
                        "for comparison) the plant's true velocity (default: estimate)")
    p.add_argument("--bus-log", metavar="NAME", default="bus.blf",
                   help="file name (in --out) of the bus log; the suffix picks the format "
                        "(.blf, .asc, .log, ...) (default: bus.blf)")
    p.add_argument("--no-plot", action="store_true", help="do not write the PNG plots")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="qempc-runtime", allow_abbrev=False,
        description="Explicit approximate MPC of the electropneumatic clutch on a CAN bus: "
                    "ClutchPosition/ClutchPressure/ClutchReference in, ValveCommand and "
                    "ControllerStatus out, every 10 ms.",
        epilog="Examples: qempc-runtime run --tree trees/clutch.npz -i socketcan -c can0;  "
               "qempc-runtime hil --tree trees/clutch.npz --profile clutch-typical --clock lockstep "
               "--out out/hil")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    run = sub.add_parser(
        "run", allow_abbrev=False, help="run the controller alone on a CAN bus",
        description="Run the controller on a CAN bus until --duration, Ctrl-C or SIGTERM. Each cycle "
                    "is triggered by a valid ClutchPosition frame, with a deadline watchdog that "
                    "sends the failsafe valve state when frames stop. On exit the valves go to the "
                    "failsafe state, a final ControllerStatus (Mode STOPPED) is sent and the logs "
                    "are flushed and closed. Prints counters and timing percentiles as JSON.")
    _add_tree(run, required=False)
    run.add_argument("--duration", metavar="S", type=_positive, default=None,
                     help="stop after this many seconds (default: until Ctrl-C / SIGTERM)")
    run.add_argument("--max-cycles", metavar="N", type=_count, default=None,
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
    _add_configs(run)
    _add_bus(run, "bus arguments (python-can; missing values come from CAN_INTERFACE/CAN_CHANNEL "
                  "or the python-can config file)")

    hil = sub.add_parser(
        "hil", allow_abbrev=False, help="closed loop with the plant emulator and a reference player",
        description="Hardware-in-the-loop run: the controller, the plant emulator (full 5th-order "
                    "model) and a TCU reference player on one bus (an in-process virtual channel "
                    "unless bus arguments are given, e.g. -i socketcan -c vcan0). Writes to --out: "
                    "cycles.csv, truth.csv, the bus log, metrics.json, summary.json, figure2.png "
                    "(valve flow and position vs time, paper Figure 2 style) and velocity.png.")
    _add_tree(hil, required=False)
    _add_hil_options(hil)
    _add_configs(hil)
    _add_bus(hil, "bus arguments (python-can; default: an in-process virtual channel)")

    # ``compare`` is owned by runtime/compare.py (several controllers, evaluation against the
    # exact solver); it registers its own sub-parser with a ``func`` default
    try:
        from .compare import add_parser as add_compare_parser
    except ImportError as exc:  # pragma: no cover - only while runtime/compare.py is broken
        logging.getLogger(__name__).warning("compare subcommand unavailable: %s", exc)
    else:
        add_compare_parser(sub)

    play = sub.add_parser(
        "play", allow_abbrev=False, help="play a reference profile as the TCU (ClutchReference frames)",
        description="Send ClutchReference = r(t) of a profile every 10 ms on absolute deadlines "
                    "(the TCU side of a HIL run with separate processes), until the profile ends "
                    "(or --duration), Ctrl-C or SIGTERM.")
    play.add_argument("--profile", metavar="NAME|FILE", default="clutch-typical",
                      help="built-in profile name or .toml/.csv file (default: clutch-typical)")
    play.add_argument("--duration", metavar="S", type=_positive, default=None,
                      help="seconds to play (default: the profile's duration; the last value is held)")
    play.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    _add_bus(play, "bus arguments (python-can; missing values come from CAN_INTERFACE/CAN_CHANNEL "
                   "or the python-can config file)")

    met = sub.add_parser(
        "metrics", allow_abbrev=False, help="recompute metrics.json from a run directory",
        description="Recompute the metrics of a run from its recorded data only (cycles.csv and, "
                    "if present, truth.csv) and print them (and write them with --write).")
    met.add_argument("dir", metavar="DIR", type=Path, help="run directory (the --out of hil)")
    met.add_argument("--write", action="store_true", help="also write DIR/metrics.json")
    met.add_argument("--truth", metavar="CSV", type=Path, default=None,
                     help="plant ground-truth recording (default: DIR/truth.csv if present), e.g. the "
                          "truth.csv of 'qempc-plant serve --out'")
    met.add_argument("--config", metavar="TOML", type=Path, default=None,
                     help="problem file for Ts and [y_min, y_max] (default: configs/clutch.toml)")

    chk = sub.add_parser(
        "check", allow_abbrev=False, help="verify a tree artifact against the problem configuration",
        description="Load a tree (schema, checksum, shapes) and compare it with the problem file "
                    "(problem hash, box X, levels, horizon); prints its header summary as JSON. "
                    "Exit status 2 with the differences when it does not match.")
    _add_tree(chk, required=True)
    chk.add_argument("--config", metavar="TOML", type=Path, default=None,
                     help="problem file (default: configs/clutch.toml)")
    return parser


# --------------------------------------------------------------------------- helpers
def _default(path: Optional[Path], name: str, required: bool = True) -> Optional[Path]:
    """The given path, or configs/<name> of the working directory, or of the source tree."""
    if path is not None:
        return path
    for candidate in (Path("configs") / name, _REPO / "configs" / name):
        if candidate.is_file():
            return candidate
    if required:
        raise _UsageError(f"configs/{name} not found (give it with the option)")
    return None


def _configs(args):
    from .config import load_problem_config, load_runtime_config

    problem = load_problem_config(_default(args.config, "clutch.toml"))
    runtime = load_runtime_config(_default(getattr(args, "runtime_config", None), "runtime.toml",
                                           required=False))
    if getattr(args, "controller", None):
        runtime = runtime.replace(controller__name=args.controller)
    return problem, runtime


def _bus_given(args) -> bool:
    return any(k in args for k in _BUS_KEYS)


def _open_bus(args):
    import can.cli

    from .errors import BusSetupError

    try:
        return can.cli.create_bus_from_namespace(args)
    except argparse.ArgumentError as exc:
        cause = exc.__cause__ if exc.__cause__ is not None else exc
        given = {k: getattr(args, k) for k in ("interface", "channel", "bitrate") if k in args}
        raise BusSetupError(f"cannot open the CAN bus {given or '(from python-can configuration)'}: "
                            f"{type(cause).__name__}: {cause}") from None


def _bus_logger(path: Optional[Path]):
    if path is None:
        return None
    import can

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return can.Logger(str(path))
    except (ValueError, OSError) as exc:
        raise _UsageError(f"--bus-log {path}: {exc}") from None


# --------------------------------------------------------------------------- commands
def _cmd_run(args) -> int:
    import contextlib

    from .controllers import create_controller
    from .cyclelog import CycleLog
    from .loop import ControlLoop

    problem, runtime = _configs(args)
    if args.rt is not None:
        runtime = runtime.replace(rt__enabled=args.rt)
    controller = create_controller(runtime.controller, problem, args.tree)
    with contextlib.ExitStack() as stack:
        bus = _open_bus(args)
        stack.callback(bus.shutdown)
        cycle_log = None
        if args.cycle_log is not None:
            try:
                cycle_log = CycleLog(args.cycle_log, runtime.log.max_bytes, runtime.log.backups,
                                     runtime.log.flush_every)
            except OSError as exc:
                raise _UsageError(f"--cycle-log {args.cycle_log}: {exc}") from None
        loop = ControlLoop(bus, controller, problem, runtime, cycle_log=cycle_log,
                           bus_log=_bus_logger(args.bus_log))
        stack.callback(loop.close)
        print(f"qempc-runtime: controlling on {bus.channel_info} ({controller.name}); Ctrl-C to stop",
              file=sys.stderr)
        loop.run(duration=args.duration, max_cycles=args.max_cycles)
        summary = loop.summary()
    print(json.dumps(summary, indent=2, sort_keys=True))
    return EXIT_OK


def _cmd_hil(args) -> int:
    from .hil import run_hil

    problem, runtime = _configs(args)
    result = run_hil(args.tree, args.profile, out_dir=args.out, **_hil_kwargs(args, problem, runtime))
    m = result.metrics
    lat, comp = m["reaction_latency_ms"], m["compute_time_us"]

    def num(v, fmt, scale=1.0):
        return "n/a" if v is None else format(scale * v, fmt)

    print(f"{m['profile']} ({m['clock']}, {m['controller']}): {m['cycles']} cycles, "
          f"{m['duration_s']:.2f} s")
    print(f"position {num(m['min_position_m'], '.3f', 1e3)} .. {num(m['max_position_m'], '.3f', 1e3)} mm, "
          f"constraint violations {m['constraint_violations']}, tracking RMS "
          f"{num(m['tracking_rms_m'], '.3f', 1e3)} mm, valve switches {m['valve_switches']}")
    print(f"failsafe cycles {m['failsafe_cycles']}, deadline misses {m['deadline_misses']}, "
          f"compute p99 {num(comp['p99'], '.1f')} us, reaction latency p99 {num(lat['p99'], '.3f')} ms, "
          f"velocity estimate RMS {num(m['velocity_estimate_rms_m_s'], '.4f')} m/s")
    for label, key in (("metrics", "metrics"), ("plot", "plot"), ("velocity plot", "velocity_plot"),
                       ("cycle record", "cycles"), ("truth", "truth"), ("bus log", "bus_log"),
                       ("summary", "summary")):
        if key in result.files:
            print(f"{label + ':':15s}{result.files[key]}")
    if result.summary.get("interrupted"):
        print("qempc-runtime: interrupted; the files hold what was run", file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_OK


def _hil_kwargs(args, problem, runtime) -> dict:
    factory = None
    if _bus_given(args):
        def factory():
            return _open_bus(args)
    if args.out.exists() and not args.out.is_dir():
        raise _UsageError(f"--out {args.out}: exists and is not a directory")
    return dict(clock=args.clock, problem=problem, runtime=runtime, bus_factory=factory,
                node_config=args.plant_config, seed=args.seed, noise=not args.no_noise, faults=args.fault,
                velocity=args.velocity, duration=args.duration, bus_log=args.bus_log, plot=not args.no_plot)


def _cmd_play(args) -> int:
    import signal
    import threading

    from .hil import ReferencePlayer
    from .profiles import load_profile

    profile = load_profile(args.profile)
    duration = profile.duration if args.duration is None else args.duration
    bus = _open_bus(args)
    done = threading.Event()
    previous = {}

    def handler(signum, frame):  # noqa: ARG001
        done.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, handler)
    try:
        player = ReferencePlayer(bus, profile)
        thread = player.start(duration)
        while thread.is_alive() and not done.is_set():
            thread.join(0.05)
        player.stop()
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
        bus.shutdown()
    print(json.dumps({"profile": profile.name, "sent": player.sent, "send_errors": player.send_errors}))
    return EXIT_OK


def _cmd_metrics(args) -> int:
    from .config import load_problem_config
    from .cyclelog import load_cycle_record
    from .metrics import compute_metrics, load_truth, write_metrics

    problem = load_problem_config(_default(args.config, "clutch.toml"))
    cycles_path = args.dir / "cycles.csv"
    if not cycles_path.exists():
        raise _UsageError(f"{cycles_path}: no cycle record")
    truth_path = args.truth if args.truth is not None else args.dir / "truth.csv"
    if args.truth is not None and not truth_path.exists():
        raise _UsageError(f"--truth {truth_path}: no such file")
    truth = load_truth(truth_path) if truth_path.exists() else None
    metrics = compute_metrics(load_cycle_record(cycles_path), truth, ts=problem.Ts, y_min=problem.y_min,
                              y_max=problem.y_max)
    if args.write:
        old = {}
        if (args.dir / "metrics.json").exists():
            old = json.loads((args.dir / "metrics.json").read_text())
        write_metrics({**{k: v for k, v in old.items() if k not in metrics}, **metrics},
                      args.dir / "metrics.json")
    print(json.dumps(metrics, indent=2, sort_keys=True))
    return EXIT_OK


def _cmd_check(args) -> int:
    from .config import load_problem_config
    from .controllers import load_tree

    problem = load_problem_config(_default(args.config, "clutch.toml"))
    tree = load_tree(args.tree, problem)
    print(json.dumps({"tree": str(args.tree), "regions": tree.n_leaves, "depth": tree.depth,
                      "levels": tree.levels, "horizon": tree.horizon, "problem_hash": tree.problem_hash,
                      "settings_hash": tree.settings_hash,
                      "infeasible_regions": int((~tree.leaf_feasible).sum()),
                      "matches": str(problem.source)}, indent=2))
    return EXIT_OK


_COMMANDS = {"run": _cmd_run, "hil": _cmd_hil, "play": _cmd_play, "metrics": _cmd_metrics,
             "check": _cmd_check}


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of ``qempc-runtime``; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=(logging.WARNING, logging.INFO, logging.DEBUG)[min(getattr(args, "verbose", 0), 2)],
                        format="%(levelname)s %(name)s: %(message)s")
    from .errors import QempcRuntimeError

    try:
        command = _COMMANDS.get(args.command) or args.func   # compare: runtime.compare.cmd_compare
        return command(args)
    except (_UsageError, QempcRuntimeError) as exc:
        print(f"qempc-runtime: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("qempc-runtime: interrupted; logs were flushed and closed", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # stdout closed early (e.g. piped into head): not an error of ours
        import os

        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_OK
    except Exception as exc:  # noqa: BLE001 - CLI boundary: one line, no traceback
        import can

        if isinstance(exc, can.CanError):
            print(f"qempc-runtime: CAN error: {exc}", file=sys.stderr)
            return EXIT_FAILURE
        if isinstance(exc, OSError):
            print(f"qempc-runtime: error: {type(exc).__name__}: {exc}", file=sys.stderr)
            return EXIT_FAILURE
        raise


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
