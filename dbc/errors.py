"""Exception hierarchy of the CAN contract (python-can style: one small tree).

``DbcError`` (a :class:`qempc.errors.QempcError`) > ``ContractError`` (the DBC
lacks what the codec needs), ``EncodeError`` (also a ``ValueError``) and
``FrameError`` (a received frame is rejected)::

    FrameError
    +-- UnknownFrameId     unknown_id
    +-- BadFrameType       error_frame / remote_frame / can_fd_frame
    +-- BadLength          bad_length
    +-- BadCrc             bad_crc
    +-- CounterError       (E2E profile 1 counter check, never raised itself)
    |   +-- RepeatedCounter    counter         the AliveCounter did not advance
    |   +-- WrongSequence      wrong_sequence  it jumped further than allowed
    |   +-- Resynchronising    sync            in sequence again, not yet trusted
    +-- SignalOutOfRange   out_of_range
    +-- AuthError          (SecOC: the authenticator rejected the frame, never raised itself)
        +-- NotSecured         not_secured      a secured message as a classical frame
        +-- BadMac             bad_mac          the authenticator (MAC) does not match
        +-- StaleFreshness     stale_freshness  the freshness value did not increase

Every ``FrameError`` carries a short ``reason`` (the key of
``FrameDecoder.rejections``, shown on the right), ``frame_id`` and ``name``. A
repeated counter keeps the reason ``counter`` it had before the profile 1 check.
``KeyFileError`` (also a :class:`qempc.errors.ConfigError`): a SecOC key file that cannot be used.
"""
from __future__ import annotations

from typing import Any

from qempc.errors import ConfigError, QempcError


class DbcError(QempcError):
    """Base class of every error of the ``dbc`` package."""


class ContractError(DbcError):
    """The database misses an attribute or E2E signal the contract requires."""


class EncodeError(DbcError, ValueError):
    """Signals cannot be encoded (unknown message/signal, value out of range)."""


class FrameError(DbcError):
    """A received CAN frame violates the contract and is rejected.

    Subclasses name their ``reason`` in the class statement
    (``class BadCrc(FrameError, reason="bad_crc")``); an instance may refine it.
    """

    reason = "frame_error"

    def __init_subclass__(cls, reason: str | None = None, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if reason is not None:
            cls.reason = reason

    def __init__(self, text: str, *, frame_id: int | None = None, name: str | None = None,
                 reason: str | None = None) -> None:
        super().__init__(text)
        self.frame_id = frame_id
        self.name = name
        if reason is not None:
            self.reason = reason


class UnknownFrameId(FrameError, reason="unknown_id"):
    """The arbitration id (or an extended id) is not in the database."""


class BadFrameType(FrameError, reason="bad_frame_type"):
    """Error, remote or CAN FD frame where a classical data frame is expected."""


class BadLength(FrameError, reason="bad_length"):
    """DLC / payload length differs from the message length in the database."""


class BadCrc(FrameError, reason="bad_crc"):
    """The E2E CRC does not match the payload and data id."""


class CounterError(FrameError, reason="counter"):
    """The AliveCounter check (E2E profile 1) rejected the frame; see the subclasses."""


class RepeatedCounter(CounterError, reason="counter"):
    """The AliveCounter equals the last one received: a repeated or frozen frame."""


class WrongSequence(CounterError, reason="wrong_sequence"):
    """The AliveCounter jumped by more than the allowed delta (lost frames, a replay,
    a second sender); the receiver resynchronises on this frame."""


class Resynchronising(CounterError, reason="sync"):
    """In sequence after a wrong sequence, but fewer than ``sync_frames`` frames yet."""


class SignalOutOfRange(FrameError, reason="out_of_range"):
    """A decoded signal lies outside the DBC minimum/maximum."""


class AuthError(FrameError, reason="auth"):
    """The SecOC authenticator rejected the frame (see the subclasses); the E2E check never saw it."""


class NotSecured(AuthError, reason="not_secured"):
    """A message that is authenticated (with keys) arrived as a classical, unauthenticated frame."""


class BadMac(AuthError, reason="bad_mac"):
    """The truncated MAC of the secured PDU does not match its data id, payload and freshness."""


class StaleFreshness(AuthError, reason="stale_freshness"):
    """The freshness value is not greater than the last accepted one (a replay or a reset sender)."""


class KeyFileError(DbcError, ConfigError):
    """A SecOC key file is missing, unreadable, readable by others or holds bad keys."""


class ContractTableError(DbcError, ConfigError):
    """A contract table (``*.contract.toml``) or its DBC cannot be used: one line naming the
    file, the table and the key (or the DBC's message and signal) that is wrong."""
