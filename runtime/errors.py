"""Exception hierarchy of the runtime (python-can style: one small tree).

``QempcRuntimeError`` (a :class:`qempc.errors.QempcError`) is the base of
everything the runtime raises on bad input::

    QempcError
    +-- QempcRuntimeError
        +-- ArtifactError           missing/corrupt tree artifact
        |   +-- ArtifactMismatch    a valid artifact of another problem (hash, box, levels)
        |   +-- SignatureError      unsigned / untrusted / forged signature, unusable key file
        +-- RuntimeConfigError (+ qempc ConfigError)   a runtime or problem setting
        |   +-- ControllerError     unknown controller name, cannot be loaded or built
        +-- BusSetupError           the CAN bus cannot be opened with the given arguments
        +-- RecordError             a recorded log (cycle CSV, ...) is missing or malformed

Messages name the field, file or frame that is wrong; the CLI turns each into
one line on stderr and exit status 2 (:func:`qempc.cli.run_command`).
"""
from __future__ import annotations

from qempc.errors import ConfigError as _QempcConfigError
from qempc.errors import QempcError

__all__ = ["QempcRuntimeError", "ArtifactError", "ArtifactMismatch", "SignatureError", "RuntimeConfigError",
           "ControllerError", "BusSetupError", "RecordError"]


class QempcRuntimeError(QempcError):
    """Base class of every error the runtime raises."""


class ArtifactError(QempcRuntimeError):
    """A tree artifact is missing, corrupt, truncated or of the wrong schema."""


class ArtifactMismatch(ArtifactError):
    """A valid artifact that does not belong to the configured problem (hash, box, levels)."""


class SignatureError(ArtifactError):
    """A tree is unsigned where a signature is required, signed by a key that is not trusted, or
    its signature does not verify; or a key file cannot be used."""


class RuntimeConfigError(QempcRuntimeError, _QempcConfigError):
    """A runtime or problem configuration value is missing or invalid."""


class ControllerError(RuntimeConfigError):
    """A controller name is unknown or its implementation cannot be loaded/built."""


class BusSetupError(QempcRuntimeError):
    """The CAN bus cannot be opened with the given python-can arguments."""


class RecordError(QempcRuntimeError):
    """A recorded log (cycle record, recording) is missing, truncated or malformed."""
