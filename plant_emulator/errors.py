"""Exception hierarchy of the plant emulator (python-can style: one small tree).

``PlantEmulatorError`` is the base of everything the CAN plant node, its
scenarios and recordings raise on bad input. The physical parameter set keeps
its own :class:`plant_emulator.params.ParameterError` (a ``ValueError``).
Messages name the file, field or frame that is wrong.
"""
from __future__ import annotations


class PlantEmulatorError(Exception):
    """Base class of the plant emulator's errors."""


class PlantConfigError(PlantEmulatorError, ValueError):
    """A node setting (``configs/plant.toml`` or a mapping) is missing, unknown or invalid."""


class ScenarioError(PlantEmulatorError, ValueError):
    """A valve sequence (built-in name or CSV/TOML file) is unknown or malformed."""


class RecordingError(PlantEmulatorError):
    """A ground-truth recording cannot be written or read back."""
