"""Exception hierarchy of the CAN contract (python-can style: one small tree).

``DbcError`` > ``ContractError`` (the DBC lacks what the codec needs),
``EncodeError`` (also a ``ValueError``) and ``FrameError`` (a received frame is
rejected) > ``UnknownFrameId``, ``BadFrameType``, ``BadLength``, ``BadCrc``,
``CounterError``, ``SignalOutOfRange``. Every ``FrameError`` carries a short
``reason`` (the key of ``FrameDecoder.rejections``), ``frame_id`` and ``name``.
"""
from __future__ import annotations


class DbcError(Exception):
    """Base class of every error of the ``dbc`` package."""


class ContractError(DbcError):
    """The database misses an attribute or E2E signal the contract requires."""


class EncodeError(DbcError, ValueError):
    """Signals cannot be encoded (unknown message/signal, value out of range)."""


class FrameError(DbcError):
    """A received CAN frame violates the contract and is rejected."""

    reason = "frame_error"

    def __init__(self, text: str, *, frame_id: int | None = None, name: str | None = None,
                 reason: str | None = None) -> None:
        super().__init__(text)
        self.frame_id = frame_id
        self.name = name
        if reason is not None:
            self.reason = reason


class UnknownFrameId(FrameError):
    """The arbitration id (or an extended id) is not in the database."""

    reason = "unknown_id"


class BadFrameType(FrameError):
    """Error, remote or CAN FD frame where a classical data frame is expected."""

    reason = "bad_frame_type"


class BadLength(FrameError):
    """DLC / payload length differs from the message length in the database."""

    reason = "bad_length"


class BadCrc(FrameError):
    """The E2E CRC does not match the payload and data id."""

    reason = "bad_crc"


class CounterError(FrameError):
    """AliveCounter repeated (or jumped further than the allowed gap)."""

    reason = "counter"


class SignalOutOfRange(FrameError):
    """A decoded signal lies outside the DBC minimum/maximum."""

    reason = "out_of_range"
