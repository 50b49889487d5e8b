"""Exception hierarchy of the runtime (python-can style: one small tree).

``QempcRuntimeError`` is the base of everything the runtime raises on bad
input:

- ``ArtifactError`` (missing/corrupt artifact) > ``ArtifactMismatch`` (a valid
  artifact of another problem: hash, box, levels);
- ``ConfigError`` (a runtime or problem setting) > ``ControllerError`` (unknown
  controller name, cannot be loaded), ``ProfileError`` (a reference profile);
- ``BusSetupError``: the CAN bus cannot be opened with the given arguments;
- ``HilError``: the hardware-in-the-loop harness cannot be set up.

Messages name the field, file or frame that is wrong. The CLI turns every
``QempcRuntimeError`` into one line on stderr and exit status 2.
"""
from __future__ import annotations


class QempcRuntimeError(Exception):
    """Base class of every error the runtime raises."""


class ArtifactError(QempcRuntimeError):
    """A tree artifact is missing, corrupt, truncated or of the wrong schema."""


class ArtifactMismatch(ArtifactError):
    """A valid artifact that does not belong to the configured problem (hash, box, levels)."""


class ConfigError(QempcRuntimeError):
    """A runtime configuration value is missing or invalid."""


class ControllerError(ConfigError):
    """A controller name is unknown or its implementation cannot be loaded/built."""


class ProfileError(ConfigError):
    """A reference profile (built-in name, CSV or TOML file) is unknown or malformed."""


class BusSetupError(QempcRuntimeError):
    """The CAN bus cannot be opened with the given python-can arguments."""


class HilError(QempcRuntimeError):
    """The hardware-in-the-loop harness cannot be set up (plant emulator missing, bad setting)."""
