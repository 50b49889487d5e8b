"""What the three command-line tools share: argument types, exit codes and
the mapping of errors to one line on stderr and an exit status.

Each CLI (``qempc-plant``, ``qempc-partition``, ``qempc-runtime``) builds its
own argparse parser with subcommands that are thin layers over library
functions, and ends in :func:`run_command`:

==========================================  ======  ==========================
raised                                      status  printed
==========================================  ======  ==========================
nothing                                     0       what the command prints
``QempcError`` (bad file, config, argument) 2       ``prog: error: <message>``
``can.CanError`` (the bus failed)           1       ``prog: CAN error: ...``
``OSError``                                 1       ``prog: error: ...``
``KeyboardInterrupt``                       130     the command's stop message
``BrokenPipeError`` (``prog ... | head``)   0       nothing
``ModuleNotFoundError`` of an extra         2       ``prog: error: ...`` + the pip command
==========================================  ======  ==========================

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


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    value = _number(text)
    if not 0.0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def non_negative_float(text: str) -> float:
    """argparse type: a finite number >= 0."""
    value = _number(text)
    if not 0.0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return value


def int_at_least(lo: int) -> Callable[[str], int]:
    """argparse type: an integer >= ``lo``."""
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
    """``-v`` (info) / ``-vv`` (debug); warnings only by default."""
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log output (-v info, -vv debug)")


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


def run_command(prog: str, command: Callable[[Any], int | None], args: Any,
                interrupted: str = "interrupted") -> int:
    """Run ``command(args)`` and map its outcome to an exit status (table above)."""
    try:
        return int(command(args) or EXIT_OK)
    except QempcError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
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
        print(f"{prog}: error: this needs {exc.name}, an optional package: pip install '{extra}'",
              file=sys.stderr)
        return EXIT_USAGE
    except Exception as exc:  # noqa: BLE001 - CLI boundary: one line, no traceback
        import can

        if isinstance(exc, can.CanError):
            print(f"{prog}: CAN error: {exc}", file=sys.stderr)
            return EXIT_FAILURE
        if isinstance(exc, OSError):
            print(f"{prog}: error: {type(exc).__name__}: {exc}", file=sys.stderr)
            return EXIT_FAILURE
        raise
