"""Exception hierarchy of ``partition_tools`` (python-can style: one small tree).

``PartitionToolsError`` is the base of everything this package raises on
purpose; messages name the file, table and key (or argument) that is wrong.
"""
from __future__ import annotations


class PartitionToolsError(Exception):
    """Base class of every error raised by ``partition_tools``."""


class ConfigError(PartitionToolsError, ValueError):
    """A problem/builder configuration value is missing, unknown or invalid.

    The message names the file (when known), the table and the key, e.g.
    ``configs/clutch.toml: [problem] horizon: must be an integer >= 1, got 0``.
    """


class SolverError(PartitionToolsError, ValueError):
    """Bad arguments to the NIP solver / Procedure 2 (shapes, unknown levels)."""


class BuildError(PartitionToolsError):
    """The partition build (Algorithm 1) could not proceed."""
