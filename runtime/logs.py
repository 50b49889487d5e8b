"""Transitional name of :mod:`qempc.logfiles` (issue 19: one logging layer for every node).

The log clock, the crash-safe rotated files, the bus log and the CSV log moved to
:mod:`qempc.logfiles`. This module holds no code: importing it gives that module
itself (so ``runtime.logs.BusLog`` and a monkeypatched ``runtime.logs._write`` are the
layer's). Delete it once the last importers (``runtime/bus.py``, ``runtime/cli.py``,
``tests/test_runtime_cli.py``, ``tests/test_multicast.py``) import ``qempc.logfiles``.
"""
import sys

from qempc import logfiles as _logfiles

sys.modules[__name__] = _logfiles
