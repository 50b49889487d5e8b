"""Opening the CAN bus from python-can's command-line arguments, and the bus log.

Bus selection is python-can's own (``can.cli.add_bus_arguments``):
``-i/--interface``, ``-c/--channel``, ``-b/--bitrate``, ``--bus-kwargs`` ...;
what is not given comes from python-can's configuration
(``CAN_INTERFACE``/``CAN_CHANNEL``/``CAN_CONFIG`` environment, then the files of
``can.util.CONFIG_FILES``: ``~/can.conf``, ``/etc/can.conf``, ``~/.can``, ``~/.canrc``
on Linux; ``can.ini`` only on Windows). Failures become one-line errors with the next step
(:class:`BusSetupError`, :class:`qempc.cli.UsageError`; hints from
:func:`qempc.cli.bus_hint` / :func:`qempc.cli.no_bus_hint`).

:func:`bus_logger` makes the crash-safe, rotated bus log
(:class:`qempc.logfiles.BusLog`).
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Optional

import can
import can.cli

from qempc.cli import UsageError, bus_configured, bus_hint, no_bus_hint
from qempc.logfiles import BusLog, LogClock, bus_echoes

from .errors import BusSetupError

__all__ = ["add_bus_arguments", "bus_given", "open_bus", "bus_logger", "bus_configured"]

_BUS_KEYS = ("channel", "interface", "bitrate", "fd", "data_bitrate", "timing", "bus_kwargs", "can_filters")


def add_bus_arguments(parser: argparse.ArgumentParser, title: str) -> None:
    """python-can's bus arguments in a group named ``title``."""
    can.cli.add_bus_arguments(parser, group_title=title)


def bus_given(args: argparse.Namespace) -> bool:
    """Whether any bus argument was given on the command line."""
    return any(k in args for k in _BUS_KEYS)


def open_bus(args: argparse.Namespace) -> can.BusABC:
    """The bus of the parsed arguments (python-can's ``create_bus_from_namespace``).

    :raises qempc.cli.UsageError: no bus is chosen anywhere (arguments, environment, config files)
    :raises runtime.errors.BusSetupError: the bus cannot be opened (the message gives the next step)
    """
    if not bus_configured(args):
        raise UsageError(f"no CAN bus given: {no_bus_hint()}")
    given = {k: getattr(args, k) for k in ("interface", "channel", "bitrate") if k in args}
    try:
        return can.cli.create_bus_from_namespace(args)
    except argparse.ArgumentError as exc:
        cause: BaseException = exc.__cause__ if exc.__cause__ is not None else exc
    except (can.CanError, OSError, ImportError, ValueError) as exc:
        cause = exc
    hint = bus_hint(cause, given.get("channel"))
    raise BusSetupError(f"cannot open the CAN bus {given or '(from python-can configuration)'}: "
                        f"{type(cause).__name__}: {cause}" + (f". {hint}" if hint else "")) from cause


def bus_logger(path: Optional[Path], *, max_bytes: int = 50_000_000, backups: int = 20,
               flush_interval: float = 1.0, clock: Optional[LogClock] = None,
               bus: Any = None) -> Optional[BusLog]:
    """The bus log for ``path`` (format from the suffix; None: no log). ``bus``: the bus it logs,
    to know whether it hands our own frames back (udp_multicast).

    :raises qempc.cli.UsageError: an unknown suffix or a file that cannot be opened
    """
    if path is None:
        return None
    try:
        return BusLog(path, max_bytes=max_bytes, backups=backups, flush_interval=flush_interval,
                      clock=clock, echoes=bus is not None and bus_echoes(bus))
    except (ValueError, OSError) as exc:
        raise UsageError(f"--bus-log {path}: {exc}") from exc
