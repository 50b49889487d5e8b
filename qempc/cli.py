"""What the three command-line tools share: argument types, exit codes and
the mapping of errors to one line on stderr and an exit status.

Each CLI (``qempc-plant``, ``qempc-partition``, ``qempc-runtime``) builds its
own argparse parser with subcommands that are thin layers over library
functions, and ends in :func:`run_command`:

==========================================  ======  ==========================
raised                                      status  printed
==========================================  ======  ==========================
nothing                                     0       what the command prints
``QempcError`` (bad file, config, argument) 2 [*]_  ``prog: error: <message>``
``can.CanError`` (the bus failed)           1       ``prog: CAN error: ...``
``OSError``                                 1       ``prog: error: ...``
``KeyboardInterrupt``                       130     the command's stop message
``BrokenPipeError`` (``prog ... | head``)   0       nothing
``ModuleNotFoundError`` of an extra         2       ``prog: error: ...`` + the pip command
==========================================  ======  ==========================

.. [*] the error class's ``exit_status`` (:class:`qempc.errors.QempcError`): 2, or 1 for a
   run that failed while it worked (``plant_emulator.errors.RecordingError``).

With ``--debug`` (:func:`add_verbosity` adds it next to ``-v``) an error prints its full
traceback, causes and contexts included, before the same line; the exit status stays.
Library code keeps the cause of an error it translates (``raise ... from exc``); only a
CLI drops it (``from None``), and ``--debug`` shows it again.

:class:`HelpFormatter` is the one help formatter of every CLI: descriptions kept as
written, and ``(default: ...)`` added to an option's help by argparse.

A CAN bus that cannot be opened gets the next step from :func:`bus_hint`
(no SocketCAN: how to create vcan0 or which interface needs none; no such or a
down device) and :func:`no_bus_hint` (no bus given: which flags, environment
variables or python-can config files choose it); both CLIs that open a bus use them.
"""
from __future__ import annotations

import argparse
import logging
import os
import re
import sys
import textwrap
import traceback
from collections.abc import Callable
from importlib import metadata
from typing import Any

from .errors import QempcError

EXIT_OK, EXIT_FAILURE, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130

#: How to get a virtual SocketCAN bus (Linux, root).
VCAN_SETUP = "sudo modprobe vcan; sudo ip link add dev vcan0 type vcan; sudo ip link set up vcan0"
#: The interfaces that need no SocketCAN.
NO_SOCKETCAN = ("-i virtual (plant and controller in one process) or -i udp_multicast "
                "(separate processes on this machine; needs msgpack: pip install 'qempc[multicast]')")


class UsageError(QempcError):
    """A command-line argument (or combination) is invalid."""


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The help formatter of every qempc CLI (``formatter_class=HelpFormatter``).

    Descriptions and epilogs keep their line breaks (each line wrapped to the terminal,
    indented lines such as examples as written), and argparse adds ``(default: VALUE)``
    to an option's help, once, when the default is worth saying: not when the help
    already says one (``%(default)s`` or ``(default``), not for a flag (``-v``,
    ``--quiet``) and not for a default of None (not given: the help says what that
    means), an empty string or an empty list (a repeatable option).

    >>> p = argparse.ArgumentParser(prog="demo", formatter_class=HelpFormatter)
    >>> _ = p.add_argument("--samples", type=int, default=100, help="how many")
    >>> _ = p.add_argument("--out", default=None, help="where (default: stdout)")
    >>> text = p.format_help()
    >>> "how many (default: 100)" in text, "(default: None)" in text
    (True, False)
    """

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text, default = action.help or "", action.default
        if ("%(default)" in text or "(default" in text or action.nargs == 0 or default is None
                or default is argparse.SUPPRESS or (isinstance(default, (list, str)) and not default)):
            return action.help
        return super()._get_help_string(action)

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        out = []
        for line in text.splitlines():
            if not line.strip() or line.startswith((" ", "\t")):
                out.append(indent + line if line.strip() else "")
            else:
                out.append(textwrap.fill(line, width, initial_indent=indent, subsequent_indent=indent))
        return "\n".join(out)


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0.

    >>> positive_float("0.5")
    0.5
    >>> positive_float("0")
    Traceback (most recent call last):
    argparse.ArgumentTypeError: must be a finite number > 0, got '0'

    :raises argparse.ArgumentTypeError: not a number, not finite or not > 0
    """
    value = _number(text)
    if not 0.0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def non_negative_float(text: str) -> float:
    """argparse type: a finite number >= 0.

    >>> non_negative_float("0")
    0.0

    :raises argparse.ArgumentTypeError: not a number, not finite or negative
    """
    value = _number(text)
    if not 0.0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return value


def int_at_least(lo: int) -> Callable[[str], int]:
    """argparse type: an integer >= ``lo`` (:data:`count`: >= 1, :data:`seed`: >= 0).

    >>> int_at_least(1)("3")
    3
    >>> count("0")
    Traceback (most recent call last):
    argparse.ArgumentTypeError: must be >= 1, got '0'

    The returned function raises :class:`argparse.ArgumentTypeError` for text that is
    not an integer or is below ``lo``.
    """
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {text!r}")
        return value
    parse.__name__ = f"integer>={lo}"
    return parse


count = int_at_least(1)
seed = int_at_least(0)


def add_verbosity(parser: argparse.ArgumentParser) -> None:
    """``-v`` (info) / ``-vv`` (debug), warnings only by default; ``--debug``: an error
    prints its full traceback (:func:`run_command`)."""
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log output (-v info, -vv debug)")
    parser.add_argument("--debug", action="store_true",
                        help="on an error, print its full traceback (causes included) before the "
                             "one-line message; the exit status is the same")


def verbosity_anywhere(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Make ``-v`` and ``--debug`` work before and after the subcommand (``qempc-x --debug run``
    and ``qempc-x run --debug``): the top parser gets them with their defaults, every subcommand
    with ``argparse.SUPPRESS`` ones, so a value given before the subcommand is kept; returns
    ``parser``.

    >>> p = argparse.ArgumentParser(prog="x")
    >>> sub = p.add_subparsers(dest="command")
    >>> add_verbosity(sub.add_parser("run"))
    >>> p = verbosity_anywhere(p)
    >>> p.parse_args(["--debug", "run"]).debug, p.parse_args(["run", "--debug"]).debug
    (True, True)
    >>> p.parse_args(["run"]).debug, p.parse_args(["-v", "run", "-v"]).verbose
    (False, 1)
    """
    if not any("--debug" in a.option_strings for a in parser._actions):
        add_verbosity(parser)
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sp in action.choices.values():
                if not any("--debug" in a.option_strings for a in sp._actions):
                    add_verbosity(sp)
                for a in sp._actions:
                    if a.dest in ("verbose", "debug"):
                        a.default = argparse.SUPPRESS
    return parser


def setup_logging(verbose: int) -> None:
    """Log to stderr at the level ``-v`` asked for."""
    level = (logging.WARNING, logging.INFO, logging.DEBUG)[min(max(verbose, 0), 2)]
    logging.basicConfig(level=level, stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s")


def bus_hint(cause: BaseException, channel: object = None) -> str:
    """The next step for a bus that could not be opened ("" when there is none to give)."""
    import errno

    import can

    if isinstance(cause, can.CanInterfaceNotImplementedError) and "No interface" in str(cause):
        return no_bus_hint()
    if isinstance(cause, ImportError) or "msgpack" in str(cause):
        return "the udp_multicast interface needs msgpack: pip install 'qempc[multicast]' (or pip install msgpack)"
    if not isinstance(cause, OSError):
        return ""
    if cause.errno == errno.EAFNOSUPPORT:
        return (f"SocketCAN is not available on this system (no PF_CAN sockets: a kernel without the "
                f"can modules, or a container). Create a virtual SocketCAN bus: {VCAN_SETUP}; "
                f"or use {NO_SOCKETCAN}")
    if cause.errno == errno.ENODEV:
        return (f"there is no CAN network device {channel!r}: for a virtual one: {VCAN_SETUP}; "
                f"list the devices with 'ip link show type can' / 'ip link show type vcan'")
    if cause.errno == errno.ENETDOWN:
        return f"the CAN network device {channel!r} is down: sudo ip link set up {channel}"
    return ""


def no_bus_hint() -> str:
    """Which flags, environment variables or python-can config files choose the bus."""
    import can.util

    files = ", ".join(getattr(can.util, "CONFIG_FILES", ["~/.canrc"]))
    return ("choose the bus with -i/--interface and -c/--channel (e.g. -i socketcan -c vcan0, or "
            f"{NO_SOCKETCAN}), or set CAN_INTERFACE and CAN_CHANNEL, or put interface = ... and "
            f"channel = ... in the [default] section of a python-can config file ({files}, "
            "or the file named by CAN_CONFIG)")


def bus_configured(args: argparse.Namespace) -> bool:
    """An interface is given by the arguments, the environment or a python-can config file."""
    if "interface" in args and getattr(args, "interface", None):
        return True
    import can
    import can.util

    try:
        can.util.load_config()
        return True
    except can.CanInterfaceNotImplementedError:
        return False


def _quiet_stdout() -> None:
    """stdout was closed by the reader (``| head``): send the rest to /dev/null."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())


def extra_providing(dist: "metadata.Distribution | None", missing: str) -> str | None:
    """``"dist[extra]"`` whose requirements provide the top-level module ``missing``, if any
    (read from the installed package's metadata, so it follows ``pyproject.toml``)."""
    if dist is None or not missing:
        return None
    wanted = missing.split(".")[0].lower().replace("-", "_")
    for req in dist.requires or ():
        spec, _, marker = req.partition(";")
        name = re.match(r"\s*([A-Za-z0-9_.\-]+)", spec)
        extra = re.search(r"extra\s*==\s*[\"']([^\"']+)[\"']", marker)
        if name and extra and name.group(1).lower().replace("-", "_") == wanted:
            return f"{dist.metadata['Name']}[{extra.group(1)}]"
    return None


def missing_extra(exc: ModuleNotFoundError) -> str | None:
    """``"qempc[extra]"`` that installs the module ``exc`` misses (None: not an optional package)."""
    try:
        dist = metadata.distribution("qempc")
    except metadata.PackageNotFoundError:
        return None
    return extra_providing(dist, exc.name or "")


def print_traceback(exc: BaseException) -> None:
    """The full traceback of ``exc`` on stderr, with every cause and context, also those a
    ``raise ... from None`` hid."""
    seen: set[int] = set()
    cur: BaseException | None = exc
    while cur is not None and id(cur) not in seen:
        seen.add(id(cur))
        cur.__suppress_context__ = False
        cur = cur.__cause__ or cur.__context__
    traceback.print_exception(type(exc), exc, exc.__traceback__, file=sys.stderr)


def run_command(prog: str, command: Callable[[Any], int | None], args: Any,
                interrupted: str = "interrupted") -> int:
    """Run ``command(args)`` and map its outcome to an exit status (table above); with
    ``args.debug`` (``--debug``) an error's full traceback comes before its line.

    :raises Exception: what the table does not map (a bug: Python prints its traceback),
        including a ``ModuleNotFoundError`` of a module that no extra provides
    """
    try:
        return int(command(args) or EXIT_OK)
    except QempcError as exc:
        return _report(prog, args, exc, f"error: {exc}", exc.exit_status)
    except KeyboardInterrupt:
        print(f"{prog}: {interrupted}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        _quiet_stdout()
        return EXIT_OK
    except ModuleNotFoundError as exc:
        extra = missing_extra(exc)
        if extra is None:
            raise
        return _report(prog, args, exc, f"error: this needs {exc.name}, an optional package: "
                                        f"pip install '{extra}'", EXIT_USAGE)
    except Exception as exc:  # noqa: BLE001 - CLI boundary: one line, no traceback
        import can

        if isinstance(exc, can.CanError):
            return _report(prog, args, exc, f"CAN error: {exc}", EXIT_FAILURE)
        if isinstance(exc, OSError):
            return _report(prog, args, exc, f"error: {type(exc).__name__}: {exc}", EXIT_FAILURE)
        raise


def stopped_status(requested: bool, bounded: bool) -> int:
    """The exit status of a command a stop signal may have ended: the one rule of every CLI.

    A signal that cut a command with an end of its own (a profile: ``qempc-hil run`` and
    ``play``; a valve sequence; a ``--duration`` or ``--max-cycles``) gives ``EXIT_INTERRUPTED``
    (130); for a command that runs until it is stopped (``qempc-runtime run``, ``qempc-plant
    serve`` without them) the signal is its normal end: ``EXIT_OK``.

    >>> stopped_status(True, bounded=True), stopped_status(True, bounded=False), stopped_status(False, True)
    (130, 0, 0)
    """
    return EXIT_INTERRUPTED if requested and bounded else EXIT_OK


def run_stoppable(prog: str, command: Callable[[Any], int | None], args: Any, *, console: bool,
                  stopping: str = "stopping", again: str = "", interrupted: str = "interrupted") -> int:
    """:func:`run_command` of a long-running command that SIGINT/SIGTERM stop cleanly.

    The handlers of :func:`qempc.signals.graceful_stop` are installed around the whole
    command, whose :class:`~qempc.signals.StopRequest` is ``args.stop`` (the command binds
    its stop action with ``args.stop.bind(...)``). For a console script (``console``) the
    signals are ignored first, so what ``graceful_stop`` restores when the command has
    returned is "ignored": a late Ctrl-C cannot turn a clean end into a traceback.
    """
    from .signals import graceful_stop, ignore_late_signals

    if console:
        ignore_late_signals()
    with graceful_stop(prog=prog, stopping=stopping, again=again) as stop:
        args.stop = stop
        return run_command(prog, command, args, interrupted)


def _report(prog: str, args: Any, exc: BaseException, line: str, status: int) -> int:
    """Print the error's line (after its full traceback with ``--debug``); return ``status``."""
    if getattr(args, "debug", False):
        print_traceback(exc)
    print(f"{prog}: {line}", file=sys.stderr)
    return status
