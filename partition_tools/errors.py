"""Exception hierarchy of ``partition_tools`` (python-can style: one small tree).

``PartitionToolsError`` (a :class:`qempc.errors.QempcError`) is the base of
everything this package raises on purpose; messages name the file, table and
key (or argument) that is wrong. Every CLI maps a ``QempcError`` to one line
on stderr and exit status 2.

- ``PartitionConfigError``: a problem / builder setting (also a ``qempc`` ``ConfigError``
  and a ``ValueError``);
- ``SolverError``: bad arguments to the NIP solver or Procedures 1-3 (also a ``ValueError``);
- ``BuildError``: the partition build cannot proceed (workers, checkpoints);
- ``ExportError``: a tree cannot be exported as C (prefix, sizes).
"""
from __future__ import annotations

from qempc.errors import ConfigError as _QempcConfigError
from qempc.errors import QempcError


class PartitionToolsError(QempcError):
    """Base class of every error raised by ``partition_tools``."""


class PartitionConfigError(PartitionToolsError, _QempcConfigError):
    """A problem/builder configuration value is missing, unknown or invalid.

    The message names the file (when known), the table and the key, e.g.
    ``configs/clutch.toml: [problem] horizon: must be >= 1, got 0``.
    """


class SolverError(PartitionToolsError, ValueError):
    """Bad arguments to the NIP solver / Procedures 1-3 (shapes, boxes, unknown levels)."""


class BuildError(PartitionToolsError):
    """The partition build (Algorithm 1) could not proceed."""


class ExportError(PartitionToolsError, ValueError):
    """A tree cannot be written as C source (bad identifier, values too large)."""
