"""Exception hierarchy of the plant emulator (python-can style: one small tree).

``PlantEmulatorError`` (a :class:`qempc.errors.QempcError`) is the base of
everything the plant emulator raises on bad input. The configuration errors
are also :class:`qempc.errors.ConfigError` (hence ``ValueError``)::

    QempcError
    +-- PlantEmulatorError
        +-- ParameterError    (+ ConfigError)  clutch parameters (ClutchParams, [plant])
        +-- PlantConfigError  (+ ConfigError)  node settings (NodeConfig, [node], faults)
        +-- ScenarioError     (+ ConfigError)  valve sequences (built-in name, CSV/TOML file)
        +-- RecordingError                     a recording, bus log or plot cannot be written/read

Messages name the file, table, key or frame that is wrong.
"""
from __future__ import annotations

from qempc.errors import ConfigError, QempcError

__all__ = ["PlantEmulatorError", "ParameterError", "PlantConfigError", "ScenarioError",
           "RecordingError"]


class PlantEmulatorError(QempcError):
    """Base class of the plant emulator's errors."""


class ParameterError(PlantEmulatorError, ConfigError):
    """A clutch parameter is missing, unknown or physically invalid."""


class PlantConfigError(PlantEmulatorError, ConfigError):
    """A node setting (``configs/plant.toml`` or a mapping) is missing, unknown or invalid."""


class ScenarioError(PlantEmulatorError, ConfigError):
    """A valve sequence (built-in name or CSV/TOML file) is unknown or malformed."""


class RecordingError(PlantEmulatorError):
    """A ground-truth recording, bus log or plot cannot be written or read back (the
    run itself failed: exit status 1)."""

    exit_status = 1
