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
==========================================  ======  ==========================
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Callable
from typing import Any

from .errors import QempcError

EXIT_OK, EXIT_FAILURE, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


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


def _quiet_stdout() -> None:
    """stdout was closed by the reader (``| head``): send the rest to /dev/null."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())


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
    except Exception as exc:  # noqa: BLE001 - CLI boundary: one line, no traceback
        import can

        if isinstance(exc, can.CanError):
            print(f"{prog}: CAN error: {exc}", file=sys.stderr)
            return EXIT_FAILURE
        if isinstance(exc, OSError):
            print(f"{prog}: error: {type(exc).__name__}: {exc}", file=sys.stderr)
            return EXIT_FAILURE
        raise
