"""``qempc-runtime``: the explicit MPC controller on a CAN bus (the vehicle side).

Subcommands (each a thin layer over a library function):

- ``run``: the controller alone (:class:`runtime.loop.ControlLoop`) on any
  python-can bus until ``--duration``, Ctrl-C or SIGTERM;
- ``check``: verify a tree artifact (default: the shipped one) against the problem configuration;
- ``files``: where the shipped configs, trees and the DBC are, or (``--copy DIR``) a copy to edit;
- ``keygen``: a new SecOC key file (:mod:`dbc.secoc`) for one session, for ``run --key-file``
  and the other nodes' ``--key-file`` (mode 0600, never inside the checkout).

``run --key-file FILE`` signs ValveCommand and ControllerStatus and requires authenticated
ClutchPosition, ClutchPressure, ClutchReference (and ClutchPreview) frames (AUTH_ERROR, the
frame dropped, otherwise); without it the frames are the classical ones.

``check`` and ``run`` with ``--trusted-key PUB`` (repeatable) accept only a tree signed by one
of these Ed25519 keys (:mod:`runtime.signing`; an unsigned, foreign-signed or altered tree is
refused in one line).

``run`` without ``--tree`` uses the tree :func:`qempc.paths.tree` finds (``./trees/clutch.npz``
if it exists, else the shipped one) when its controller needs one, as ``check`` does.

While ``run`` runs, a status line a second on stderr (:class:`runtime.status.StatusLine`;
``--quiet``: none). SIGINT / SIGTERM end ``run`` the way of every qempc CLI
(:func:`qempc.signals.graceful_stop`): the first stops the loop after its cycle and
says so, the shutdown (failsafe valve, final status STOPPED, logs committed,
fsynced and closed) then runs to its end whatever else arrives: a second signal
says "already stopping", later ones are only noted. The last line on stderr says
how it ended and whether the logs are complete, and is only printed once they are
closed. ``check`` and ``files`` keep Python's Ctrl-C (status 130).

Without ``--contract`` the runtime is the clutch's (``dbc/clutch.dbc``: ClutchPosition,
ClutchPressure, ClutchReference in, ValveCommand out, so the state x~ = [e, v, p_A, r],
:class:`runtime.loop.ControlLoop`): a tree or problem file of another problem is refused with a
message that says so. ``run --contract NAME.contract.toml --tree T`` runs a problem of your own
over its own DBC (:mod:`dbc.contract`, :class:`runtime.signal_loop.SignalLoop`), ``check
--contract`` checks the tree against the contract table.

Bus selection is python-can's own (:mod:`runtime.bus`). Default config paths
come from :mod:`qempc.paths`. Exit status (:func:`qempc.cli.run_command`): 0
success (also a run without ``--duration`` / ``--max-cycles`` ended by SIGINT / SIGTERM
with complete logs: Ctrl-C is its normal end; with them, 130: :func:`qempc.cli.stopped_status`), 1 runtime
failure (also: a log could not be written completely), 2 bad arguments, tree,
configuration or bus (one line on stderr, no traceback; ``--debug``: the traceback
too), 130 ``check`` / ``files`` interrupted.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import sys
from pathlib import Path
from typing import Any, Optional, Sequence

import dbc
import qempc.paths
from dbc.secoc import KEY_FILE_HELP, KeyRing, check_fd_bus_log, load_keys
from qempc.cli import (EXIT_FAILURE, EXIT_OK, HelpFormatter, UsageError, add_verbosity, count, positive_float,
                       run_command, run_stoppable, setup_logging, stopped_status, verbosity_anywhere)
from qempc.logfiles import BUS_LOG_SUFFIXES
from qempc.signals import StopRequest, ignore_late_signals
from qempc.tomlconf import read_toml

from .bus import add_bus_arguments, bus_logger, open_bus
from .config import (ProblemConfig, RuntimeConfig, check_runtime_with_problem, default_runtime_config_path,
                     load_problem_config, load_runtime_config, parameter_names)
from .errors import ArtifactMismatch, RuntimeConfigError
from .signing import trusted_keys

__all__ = ["main", "build_parser", "add_config_arguments", "add_tree_argument", "load_configs",
           "require_clutch", "tree_for", "TREE_FOUND", "CONFIG_FOUND"]

PROG = "qempc-runtime"
#: The problem the runtime's CAN contract is for, and its states (without and with preview).
CLUTCH = "clutch"
CLUTCH_STATES = [list(parameter_names(mode)) for mode in ("none", "linear")]
_CONTRACT = ("without --contract the runtime runs the clutch's CAN contract (dbc/clutch.dbc: ClutchPosition, "
             "ClutchPressure, ClutchReference (and ClutchPreview) in, ValveCommand out), which gives the controller "
             "the clutch state x~ = [e, v, p_A, r] or, with [problem] preview, [e, v, p_A, r, dr] only; a problem "
             "of your own runs with --contract NAME.contract.toml (its DBC and signal mapping) and its --tree")
#: Where a file is looked for when its option is not given (:mod:`qempc.paths`).
CONFIG_FOUND = "./configs/clutch.toml if it exists, else the shipped one"
TREE_FOUND = f"./trees/clutch.npz if it exists, else the shipped tree ({qempc.paths.shipped('trees', 'clutch.npz')})"
#: What ``run`` says on the first and on a second stop signal.
STOPPING = "stopping after the current cycle"
AGAIN = "the shutdown (failsafe valve, final status, closing the logs) runs to its end"


def add_config_arguments(p: argparse.ArgumentParser) -> None:
    """``--config``, ``--runtime-config``, ``--controller``, ``-v`` and ``--debug`` (shared with
    the test bench)."""
    from .controllers import ENTRY_POINT_GROUP, known_controllers

    g = p.add_argument_group("configuration")
    g.add_argument("--config", metavar="TOML", type=Path, default=None,
                   help="problem file: its [plant] and [problem] tables must match the tree (problem "
                        "hash, box X, levels, horizon); Ts, e_sat and the estimator's plant constants "
                        f"come from it (default: {CONFIG_FOUND})")
    g.add_argument("--runtime-config", metavar="TOML", type=Path, default=None,
                   help="runtime settings: [controller], [predictor] (valve-delay compensation), "
                        "[failsafe], [loop], [watchdog], [estimator], [send], [rt], [log] (default: "
                        "./configs/runtime.toml if it exists, else the shipped one)")
    g.add_argument("--controller", metavar="NAME", default=None,
                   help=f"controller by registry name ({', '.join(known_controllers())}: entry points of "
                        f"the group {ENTRY_POINT_GROUP}) or 'module:Class'; overrides [controller] name "
                        "of the runtime settings")
    add_verbosity(g)


def add_tree_argument(p: argparse.ArgumentParser) -> None:
    """``--tree NPZ``: given, or the one :func:`qempc.paths.tree` finds (:func:`tree_for`)."""
    p.add_argument("--tree", metavar="NPZ", type=Path, default=None,
                   help="tree artifact (.npz) of the explicit controller; schema, checksum and problem "
                        "hash are verified, a mismatch refuses to start (default, for a controller "
                        f"that needs a tree: {TREE_FOUND})")


TRUSTED_KEY_HELP = ("refuse a tree that is not signed by this Ed25519 public key (qempc-partition keygen / sign; "
                    "repeatable: any of them; needs PyNaCl, pip install 'qempc[signing]')")


def add_contract_argument(p: argparse.ArgumentParser) -> None:
    """``--contract``: the contract table of a problem of your own (:mod:`dbc.contract`)."""
    p.add_argument("--contract", metavar="TOML", type=Path, default=None,
                   help="the CAN contract table (NAME.contract.toml: your DBC, its messages, the sources of "
                        "x~, the command levels) of a problem of your own; the tree (--tree, required) must be "
                        "of the problem it names. Without it: the clutch's contract (dbc/clutch.dbc)")


def add_trusted_key_argument(p: argparse.ArgumentParser) -> None:
    """``--trusted-key PUB`` (repeatable): only trees signed by one of these keys are used."""
    p.add_argument("--trusted-key", metavar="PUB", type=Path, action="append", default=None,
                   help=TRUSTED_KEY_HELP)


def tree_for(tree: Optional[Path], controller: str) -> Optional[Path]:
    """``tree`` if given, else :func:`qempc.paths.tree` when ``controller`` needs a tree, else None.

    :raises runtime.errors.ControllerError: ``controller`` is not a known name or ``module:Class``
    """
    from .controllers import controller_class

    if tree is not None:
        return tree
    return qempc.paths.tree() if controller_class(controller).requires_tree else None


def require_clutch(tree: Optional[Path], config: Optional[Path]) -> None:
    """Refuse a tree or problem file of another problem than the clutch, saying why.

    The tree's header names its problem (``problem.problem.name``) and state
    (``param_names``); the problem file its ``[problem] name``.

    :raises runtime.errors.RuntimeConfigError: the problem file is of another problem (or unreadable)
    :raises runtime.errors.ArtifactMismatch: the tree is of another problem
    :raises runtime.errors.ArtifactError: the tree cannot be loaded
    """
    if config is not None and Path(config).is_file():
        data = read_toml(config, "problem config", error=RuntimeConfigError)
        problem = data.get("problem")
        name = problem.get("name") if isinstance(problem, dict) else None
        model = problem.get("model") if isinstance(problem, dict) else None
        what = f"name = {name!r}" if isinstance(name, str) and name != CLUTCH else (
            f"model = {model!r} (a problem of your own)" if isinstance(model, str) else None)
        if what is not None:
            raise RuntimeConfigError(f"{config}: [problem] {what}: {_CONTRACT}; use a clutch problem "
                              f"file (default: {qempc.paths.config('clutch.toml')}); other problems' trees "
                              "are built, validated, simulated (qempc-partition simulate) and exported with "
                              "qempc-partition")
    if tree is None:
        return
    from .tree import TreeArtifact

    art = TreeArtifact.load(tree)
    definition = art.header.get("problem")
    table = definition.get("problem") if isinstance(definition, dict) else None
    name = table.get("name") if isinstance(table, dict) else None
    if (isinstance(name, str) and name != CLUTCH) or art.param_names not in CLUTCH_STATES:
        raise ArtifactMismatch(
            f"{tree}: a tree of the problem {name or '(unnamed)'!r} (state {art.param_names}, levels "
            f"{art.levels}); {_CONTRACT}. Check or use this tree offline (qempc-partition inspect, "
            "validate, export-c)")


def load_configs(args: argparse.Namespace) -> tuple[ProblemConfig, RuntimeConfig]:
    """The problem and runtime configs of ``--config`` / ``--runtime-config`` / ``--controller``.

    :raises runtime.errors.RuntimeConfigError: a file cannot be read or has a wrong value
    """
    problem = load_problem_config(args.config)
    rt_path = getattr(args, "runtime_config", None) or default_runtime_config_path()
    runtime = load_runtime_config(rt_path)
    if getattr(args, "controller", None):
        runtime = runtime.replace(controller__name=args.controller)
    check_runtime_with_problem(runtime, problem)
    return problem, runtime


def build_parser() -> argparse.ArgumentParser:
    """The ``qempc-runtime`` argument parser."""
    parser = argparse.ArgumentParser(
        prog=PROG, allow_abbrev=False, formatter_class=HelpFormatter,
        description="Explicit approximate MPC of the electropneumatic clutch on a CAN bus: "
                    "ClutchPosition/ClutchPressure/ClutchReference in, ValveCommand and "
                    "ControllerStatus out, every 10 ms.",
        epilog="Example: qempc-runtime run -i socketcan -c can0 (the tree: --tree, ./trees/clutch.npz "
               "or the shipped one)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_run(sub)
    _add_check(sub)
    _add_files(sub)
    _add_keygen(sub)
    return verbosity_anywhere(parser)


def _add_run(sub: argparse._SubParsersAction) -> None:
    run = sub.add_parser(
        "run", allow_abbrev=False, help="run the controller alone on a CAN bus", formatter_class=HelpFormatter,
        description="Run the controller on a CAN bus until --duration, Ctrl-C or SIGTERM. Each cycle "
                    "is triggered by a valid ClutchPosition frame, with a deadline watchdog that "
                    "sends the failsafe valve state when frames stop. On exit the valves go to the "
                    "failsafe state, a final ControllerStatus (Mode STOPPED) is sent and the logs "
                    "are flushed and closed. Prints counters and timing percentiles as JSON. With "
                    "--contract the same for your own system: the contract table names the trigger "
                    "message, the command and status messages and the failsafe level.")
    add_tree_argument(run)
    run.add_argument("-q", "--quiet", action="store_true",
                     help="no status line (by default one a second on stderr: mode, y and r in mm, valve, "
                          "frame rates per message, rejected frames by reason, faults)")
    run.add_argument("--duration", metavar="S", type=positive_float, default=None,
                     help="stop after this many seconds (default: until Ctrl-C / SIGTERM)")
    run.add_argument("--max-cycles", metavar="N", type=count, default=None,
                     help="stop after this many control cycles")
    _add_log_arguments(run)
    run.add_argument("--rt", dest="rt", action="store_true", default=None,
                     help="apply the [rt] real-time settings (SCHED_FIFO priority, CPU affinity, "
                          "mlockall) even if [rt] enabled = false; refused settings are warned about once "
                          "and the loop runs without them ([rt] gc applies in any case)")
    run.add_argument("--no-rt", dest="rt", action="store_false", default=None, help="do not apply [rt] settings")
    run.add_argument("--key-file", metavar="TOML", type=Path, default=None, help=KEY_FILE_HELP)
    add_trusted_key_argument(run)
    add_contract_argument(run)
    add_config_arguments(run)
    add_bus_arguments(run, "bus arguments (python-can; missing values come from CAN_INTERFACE/CAN_CHANNEL "
                           "or the python-can config file)")
    run.set_defaults(func=cmd_run)


def _add_log_arguments(run: argparse.ArgumentParser) -> None:
    run.add_argument("--bus-log", metavar="FILE", type=Path, default=None,
                     help="log every frame received and sent (python-can's writers; the suffix picks "
                          f"the format: {', '.join(BUS_LOG_SUFFIXES)}), one clock for "
                          "all timestamps, committed every [log] flush_every cycles (1 s: a crash loses "
                          "at most that), rotated by size ([log] max_bytes, backups)")
    run.add_argument("--cycle-log", metavar="CSV", type=Path, default=None,
                     help="per-cycle record (x~, leaf, u, timings, mode, faults), committed every "
                          "[log] flush_every cycles, rotated by size ([log] max_bytes, backups)")


def _add_check(sub: argparse._SubParsersAction) -> None:
    chk = sub.add_parser(
        "check", allow_abbrev=False, help="verify a tree artifact against the problem configuration",
        formatter_class=HelpFormatter,
        description="Load a tree (schema, checksum, shapes) and compare it with the problem file "
                    "(problem hash, box X, levels, horizon); prints its header summary as JSON. "
                    "Exit status 2 with the differences when it does not match.")
    chk.add_argument("--tree", metavar="NPZ", type=Path, default=None,
                     help=f"tree artifact (.npz) (default: {TREE_FOUND})")
    chk.add_argument("--config", metavar="TOML", type=Path, default=None,
                     help=f"problem file (default: {CONFIG_FOUND})")
    add_contract_argument(chk)
    add_trusted_key_argument(chk)
    add_verbosity(chk)
    chk.set_defaults(func=cmd_check)


def _add_files(sub: argparse._SubParsersAction) -> None:
    fil = sub.add_parser(
        "files", allow_abbrev=False, help="where the shipped configs, trees and DBC are, or copy them out",
        formatter_class=HelpFormatter,
        description="Print where the shipped configuration files, tree artifacts and the CAN contract "
                    f"({dbc.DBC_PATH.name}) are (package data of an installed copy, or the checkout). With "
                    "--copy DIR, copy them to DIR/configs, DIR/trees and DIR/dbc for editing: run from "
                    "DIR, ./configs and ./trees are found first by run, check and qempc-hil (or name the "
                    "files with --config / --runtime-config / --tree). The DBC copy is for reading and "
                    "for other tools (cantools dump DIR/dbc/clutch.dbc): the runtime always uses its own.")
    fil.add_argument("--copy", metavar="DIR", type=Path, default=None,
                     help="copy the shipped files here (existing files are kept unless --force)")
    fil.add_argument("--force", action="store_true", help="with --copy: overwrite existing files")
    add_verbosity(fil)
    fil.set_defaults(func=cmd_files)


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


def _add_keygen(sub: argparse._SubParsersAction) -> None:
    gen = sub.add_parser(
        "keygen", allow_abbrev=False, help="write a new SecOC key file for one session",
        formatter_class=HelpFormatter,
        description="Write a new key file: one random 256-bit HMAC-SHA256 key (Python's secrets) per "
                    "message the DBC authenticates, readable by its owner only (mode 0600). Give the "
                    "same file to every node of the session (--key-file of qempc-runtime run, qempc-plant, "
                    "qempc-hil run / play) and a new one to every session: frames of an old session "
                    "then never authenticate. Keep it outside the repository and the configs.")
    gen.add_argument("--out", metavar="FILE", type=Path, required=True, help="the key file to write")
    gen.add_argument("--force", action="store_true", help="overwrite an existing file")
    gen.add_argument("--contract", metavar="TOML", type=Path, default=None,
                     help="keys for the authenticated messages of this contract table's DBC (default: the "
                          "clutch contract, clutch.dbc)")
    add_verbosity(gen)
    gen.set_defaults(func=cmd_keygen)


def cmd_keygen(args: argparse.Namespace) -> int:
    """``keygen``: a new key file; prints its path and the messages it has keys for.

    :raises dbc.errors.ContractTableError: a bad ``--contract``
    :raises dbc.errors.KeyFileError: the file exists (without ``--force``), lies in the checkout
        or cannot be written
    """
    from dbc.contract import load_contract

    keys = KeyRing.generate(load_contract(args.contract).db if args.contract is not None else None)
    path = keys.write(args.out, force=args.force)
    print(json.dumps({"key_file": str(path), "messages": list(keys.names)}))
    return EXIT_OK


def cmd_run(args: argparse.Namespace) -> int:
    """``run``: the control loop on the bus until the end; prints its summary as JSON.

    ``args.stop`` is the :class:`qempc.signals.StopRequest` of :func:`qempc.cli.run_stoppable`
    (None: no signal handling, e.g. a caller in another thread).

    :raises qempc.errors.QempcError: a bad tree, configuration, log path or bus (before the loop runs)
    """
    from .controllers import create_controller

    stop: Optional[StopRequest] = getattr(args, "stop", None)
    if args.contract is not None:
        return _run_contract(args, stop)
    require_clutch(None, args.config)
    problem, runtime = load_configs(args)
    tree = tree_for(args.tree, runtime.controller.name)
    require_clutch(tree, None)
    if args.rt is not None:
        runtime = runtime.replace(rt__enabled=args.rt)
    keys = load_keys(args.key_file)
    controller = create_controller(runtime.controller, problem, tree, trusted_keys(args.trusted_key))
    with contextlib.ExitStack() as stack:
        loop, cycle_log, bus_log = _open_loop(args, stack, controller, problem, runtime, keys)
        summary = _run_loop(loop, controller, stop, args)
    return _report_run(loop, summary, cycle_log, bus_log, stop, args)


def _run_loop(loop: Any, controller: Any, stop: Optional[StopRequest], args: argparse.Namespace) -> dict:
    """Run an opened loop to its end; its summary."""
    if stop is not None:
        stop.bind(loop.stop)   # a signal during the setup: the loop ends at once
    print(f"{PROG}: controlling on {loop.bus.channel_info} ({controller.name}); Ctrl-C to stop",
          file=sys.stderr, flush=True)
    loop.run(duration=args.duration, max_cycles=args.max_cycles, handle_signals=False)
    loop.close()
    return loop.summary()


def _report_run(loop: Any, summary: dict, cycle_log: Any, bus_log: Any, stop: Optional[StopRequest],
                args: argparse.Namespace) -> int:
    """Print the summary and how the run ended; the exit status."""
    if stop is not None:
        stop.finish()
    complete, report = _log_report(loop, cycle_log, bus_log)
    how = f"stopped by {stop.name}" if stop is not None and stop.requested else \
        f"done ({loop.counters.cycles} cycles)"
    print(json.dumps(summary, indent=2, sort_keys=True), flush=True)
    print(f"{PROG}: {how}; {report}", file=sys.stderr, flush=True)
    if not complete:
        return EXIT_FAILURE
    bounded = args.duration is not None or args.max_cycles is not None
    return stopped_status(stop is not None and stop.requested, bounded)


def _open_loop(args: argparse.Namespace, stack: contextlib.ExitStack, controller: Any, problem: ProblemConfig,
               runtime: RuntimeConfig, keys: Optional[KeyRing] = None) -> tuple[Any, Any, Any]:
    """(loop, cycle log, bus log) on the opened bus, each closed by ``stack`` (``keys``: SecOC).

    :raises qempc.cli.UsageError: a log cannot be opened, or both logs name the same file
    :raises runtime.errors.BusSetupError: the bus cannot be opened
    """
    from dbc.codec import FrameDecoder, FrameEncoder
    from qempc.logfiles import bus_echoes, check_distinct_logs

    from .contract import STATUS, VALVE
    from .cyclelog import columns
    from .loop import ControlLoop
    from .status import StatusLine

    lc = runtime.log
    try:
        check_distinct_logs({"--cycle-log": args.cycle_log, "--bus-log": args.bus_log})
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    _secured(args, keys)
    bus = open_bus(args)
    stack.callback(bus.shutdown)
    cycle_log, bus_log = _open_logs(args, stack, bus, lc, problem.Ts, {"columns": columns(problem.has_preview,
                                                                               problem.horizon if problem.trajectory else 0)})
    own = (VALVE, STATUS) if bus_echoes(bus) else ()
    status = None if args.quiet else StatusLine(_status_writer, cycle_log, str(bus.channel_info), ignore=own)
    loop = ControlLoop(bus, controller, problem, runtime, cycle_log=status or cycle_log, bus_log=bus_log,
                       frame_tap=None if status is None else status.observe,
                       encoder=FrameEncoder(keys=keys), decoder=FrameDecoder(keys=keys))
    if status is not None:
        status.attach(loop)
    stack.callback(loop.close)
    return loop, cycle_log, bus_log


def _secured(args: argparse.Namespace, keys: Optional[KeyRing]) -> None:
    """With SecOC keys: a bus log format that holds CAN FD frames, and an FD bus (python-can's --fd).

    :raises qempc.cli.UsageError: the bus log's format cannot hold CAN FD frames
    """
    if keys is None:
        return
    if args.bus_log is not None:
        try:
            check_fd_bus_log(args.bus_log)
        except ValueError as exc:
            raise UsageError(f"--bus-log {args.bus_log}: {exc}") from None
    args.fd = True      # the secured PDUs are CAN FD frames


def _contract_and_tree(args: argparse.Namespace) -> tuple[Any, Any, Any]:
    """(contract, tree, problem facts) of ``--contract`` and ``--tree``, checked against each other.

    :raises qempc.cli.UsageError: no ``--tree``
    :raises dbc.errors.ContractTableError: the contract is bad or does not serve the tree's problem
    """
    from dbc.contract import load_contract

    from .signal_loop import problem_facts
    from .tree import TreeArtifact

    if args.tree is None:
        raise UsageError("--contract needs --tree: the tree of the contract's problem")
    contract = load_contract(args.contract)
    tree = TreeArtifact.load(args.tree, trusted_keys(args.trusted_key))
    facts = problem_facts(tree)
    contract.check_problem(facts.name, facts.param_names, facts.param_units, facts.levels)
    return contract, tree, facts


def _run_contract(args: argparse.Namespace, stop: Optional[StopRequest]) -> int:
    """``run --contract``: the contract-driven loop (:class:`runtime.signal_loop.SignalLoop`)."""
    from qempc.logfiles import check_distinct_logs

    from .controllers import ExplicitController
    from .signal_loop import INTEGER_COLUMNS, SignalLoop, columns

    contract, tree, facts = _contract_and_tree(args)
    keys = load_keys(args.key_file, contract.db)
    runtime = load_runtime_config(args.runtime_config)
    if args.rt is not None:
        runtime = runtime.replace(rt__enabled=args.rt)
    lc = runtime.log
    try:
        check_distinct_logs({"--cycle-log": args.cycle_log, "--bus-log": args.bus_log})
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    controller = ExplicitController(tree)
    _secured(args, keys)
    with contextlib.ExitStack() as stack:
        bus = open_bus(args)
        stack.callback(bus.shutdown)
        cycle_log, bus_log = _open_logs(args, stack, bus, lc, facts.ts,
                                        {"columns": columns(facts.param_names), "integer": INTEGER_COLUMNS})
        loop = SignalLoop(bus, controller, contract, facts, runtime, cycle_log=cycle_log, bus_log=bus_log,
                          keys=keys)
        stack.callback(loop.close)
        summary = _run_loop(loop, controller, stop, args)
    return _report_run(loop, summary, cycle_log, bus_log, stop, args)


def _open_logs(args: argparse.Namespace, stack: contextlib.ExitStack, bus: Any, lc: Any, ts: float,
               record: dict) -> tuple[Any, Any]:
    """(cycle log, bus log) of ``--cycle-log`` / ``--bus-log`` (None where not given), closed by
    ``stack``; ``record``: the cycle log's columns (and integer columns).

    :raises qempc.cli.UsageError: the cycle log cannot be opened
    """
    from qempc.logfiles import LogClock

    from .cyclelog import CycleLog

    cycle_log = None
    if args.cycle_log is not None:
        try:
            cycle_log = CycleLog(args.cycle_log, lc.max_bytes, lc.backups, lc.flush_every, **record)
        except OSError as exc:
            raise UsageError(f"--cycle-log {args.cycle_log}: {exc}") from None
        stack.callback(cycle_log.close)
    bus_log = bus_logger(args.bus_log, max_bytes=lc.max_bytes, backups=lc.backups,
                         flush_interval=lc.flush_every * ts, clock=LogClock(), bus=bus)
    if bus_log is not None:
        stack.callback(bus_log.stop)
    return cycle_log, bus_log


def cmd_check(args: argparse.Namespace) -> int:
    """``check``: load and verify the tree (default: the shipped one) against the problem file, or
    (``--contract``) against a contract table; prints its header summary as JSON."""
    from .artifact import load_tree

    if args.contract is not None:
        contract, tree, facts = _contract_and_tree(args)
        print(json.dumps({"tree": str(args.tree), "contract": str(contract.path), "problem": facts.name,
                          "regions": tree.n_leaves, "depth": tree.depth, "levels": tree.levels,
                          "parameters": {p.name: p.source for p in contract.parameters},
                          "command": {"message": contract.command.message, "levels": contract.command.levels},
                          "signature_verified": tree.signed_by is not None}, indent=2))
        return EXIT_OK
    tree_path = args.tree if args.tree is not None else qempc.paths.tree()
    require_clutch(tree_path, args.config)
    problem = load_problem_config(args.config)
    tree = load_tree(tree_path, problem, trusted_keys(args.trusted_key))
    print(json.dumps({"tree": str(tree_path), "regions": tree.n_leaves, "depth": tree.depth,
                      "levels": tree.levels, "horizon": tree.horizon, "problem_hash": tree.problem_hash,
                      "settings_hash": tree.settings_hash,
                      "infeasible_regions": int((~tree.leaf_feasible).sum()),
                      "matches": str(problem.source),
                      "signature": None if tree.signature is None else tree.signature.key_id,
                      "signature_verified": tree.signed_by is not None}, indent=2))
    return EXIT_OK


def _shipped_files() -> dict[str, tuple[Path, list[Path]]]:
    """What ``files`` lists and copies: kind (configs, trees, dbc) -> (directory, files)."""
    out = {}
    for kind in qempc.paths.KINDS:
        where = qempc.paths.shipped_dir(kind)
        out[kind] = where, sorted(p for p in where.iterdir() if p.is_file() and not p.name.startswith(("_", ".")))
    out["dbc"] = dbc.DBC_PATH.parent, [dbc.DBC_PATH]
    return out


def cmd_files(args: argparse.Namespace) -> int:
    """``files``: print the shipped configs, trees and DBC, or copy them to ``--copy DIR``.

    :raises qempc.cli.UsageError: ``--copy`` names a file that is not a directory
    """
    files = _shipped_files()
    if args.copy is None:
        for kind, (where, paths) in files.items():
            print(f"{kind}: {where}")
            for path in paths:
                print(f"  {path}")
        return EXIT_OK
    dest = args.copy
    if dest.exists() and not dest.is_dir():
        raise UsageError(f"--copy {dest}: exists and is not a directory")
    copied, kept = [], []
    for kind, (_, paths) in files.items():
        (dest / kind).mkdir(parents=True, exist_ok=True)
        for src in paths:
            out = dest / kind / src.name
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
          f"--tree {dest / 'trees' / 'clutch.npz'}; {dest / 'dbc' / dbc.DBC_PATH.name} is the CAN contract "
          "to read (cantools dump), the runtime uses its own")
    return EXIT_OK


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of ``qempc-runtime``; returns the exit status.

    ``run`` handles SIGINT/SIGTERM with :func:`qempc.cli.run_stoppable` (installed before
    anything is opened); ``check`` and ``files`` keep Python's Ctrl-C. Called as the console
    script (``argv`` None) the stop signals are ignored once the command has returned (its
    last line is out), so a late Ctrl-C cannot turn a clean end into a traceback or exit -2
    during interpreter exit; called with ``argv`` (in-process) the previous handlers are
    restored.
    """
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    try:
        if args.command == "run":
            return run_stoppable(PROG, cmd_run, args, console=argv is None, stopping=STOPPING, again=AGAIN)
        return run_command(PROG, args.func, args)
    finally:
        if argv is None:
            ignore_late_signals()
