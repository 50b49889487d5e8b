"""Exception hierarchy of the test bench (python-can style: one small tree).

::

    QempcError
    +-- HilError                 the bench cannot be set up or run (buses, output directory)
        +-- HilConfigError (+ qempc ConfigError)   a bench setting or option
            +-- ProfileError     a reference profile (built-in name, CSV or TOML file)

Errors of the packages the bench drives (``runtime``, ``plant_emulator``,
``partition_tools``) pass through unchanged; every one is a ``QempcError``,
which the CLI turns into one line on stderr and exit status 2.
"""
from __future__ import annotations

from qempc.errors import ConfigError as _QempcConfigError
from qempc.errors import QempcError

__all__ = ["HilError", "HilConfigError", "ProfileError"]


class HilError(QempcError):
    """The test bench cannot be set up or run."""


class HilConfigError(HilError, _QempcConfigError):
    """A bench setting (clock, velocity source, controllers, duration, option) is invalid."""


class ProfileError(HilConfigError):
    """A reference profile (built-in name, CSV or TOML file) is unknown or malformed."""
