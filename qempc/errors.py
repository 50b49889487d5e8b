"""The root of every exception the project raises on purpose.

Each package keeps a small hierarchy of its own (python-can style) in its
``errors`` module, rooted here, so a caller can catch ``QempcError`` for
"anything qempc refused" and every CLI maps it to one line and its
``exit_status``: 2 (bad arguments, files or configuration) unless the class says
otherwise (a run that failed while it worked, such as a recording that could
not be written: 1).
"""
from __future__ import annotations


class QempcError(Exception):
    """Base class of every error raised on purpose by a qempc package."""

    #: the CLIs' exit status for this error (``qempc.cli.run_command``)
    exit_status: int = 2


class ConfigError(QempcError, ValueError):
    """A configuration file or value is missing, unreadable or invalid.

    Messages name the file, the table and the key, e.g.
    ``configs/clutch.toml: [problem] horizon: must be >= 1, got 0``. Each
    package subclasses it (``runtime.errors.RuntimeConfigError``, ...).
    """
