"""Exception hierarchy of the runtime (python-can style: one small tree)."""
from __future__ import annotations


class QempcRuntimeError(Exception):
    """Base class of every error the runtime raises."""


class ArtifactError(QempcRuntimeError):
    """A tree artifact is missing, corrupt, truncated or of the wrong schema."""


class ArtifactMismatch(ArtifactError):
    """A valid artifact that does not belong to the configured problem (hash, box, levels)."""


class ConfigError(QempcRuntimeError):
    """A runtime configuration value is missing or invalid."""
