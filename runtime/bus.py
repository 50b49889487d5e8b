"""Opening the CAN bus from python-can's command-line arguments.

Bus selection is python-can's own (``can.cli.add_bus_arguments``):
``-i/--interface``, ``-c/--channel``, ``-b/--bitrate``, ``--bus-kwargs`` ...;
what is not given comes from python-can's configuration
(``CAN_INTERFACE``/``CAN_CHANNEL``/``CAN_CONFIG`` environment, ``~/.canrc``,
``can.ini``). Failures become one-line errors (:class:`BusSetupError`,
:class:`qempc.cli.UsageError`).
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Optional

import can
import can.cli

from qempc.cli import UsageError

from .errors import BusSetupError

__all__ = ["add_bus_arguments", "bus_given", "open_bus", "bus_logger"]

_BUS_KEYS = ("channel", "interface", "bitrate", "fd", "data_bitrate", "timing", "bus_kwargs", "can_filters")


def add_bus_arguments(parser: argparse.ArgumentParser, title: str) -> None:
    """python-can's bus arguments in a group named ``title``."""
    can.cli.add_bus_arguments(parser, group_title=title)


def bus_given(args: argparse.Namespace) -> bool:
    """Whether any bus argument was given on the command line."""
    return any(k in args for k in _BUS_KEYS)


def open_bus(args: argparse.Namespace) -> can.BusABC:
    """The bus of the parsed arguments; :class:`BusSetupError` when it cannot be opened."""
    try:
        return can.cli.create_bus_from_namespace(args)
    except argparse.ArgumentError as exc:
        cause = exc.__cause__ if exc.__cause__ is not None else exc
        given = {k: getattr(args, k) for k in ("interface", "channel", "bitrate") if k in args}
        raise BusSetupError(f"cannot open the CAN bus {given or '(from python-can configuration)'}: "
                            f"{type(cause).__name__}: {cause}") from None


def bus_logger(path: Optional[Path]) -> Optional[can.Listener]:
    """python-can's ``Logger`` for ``path`` (format from the suffix), or None."""
    if path is None:
        return None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return can.Logger(str(path))
    except (ValueError, OSError) as exc:
        raise UsageError(f"--bus-log {path}: {exc}") from None
