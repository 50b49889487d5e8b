"""The CAN contract of qempc: ``clutch.dbc`` and small accessors to it.

The DBC is the only place where frame ids, scaling, ranges, cycle times,
counters, E2E data ids, the receivers' allowed counter jumps and the SecOC
freshness and MAC lengths of the authenticated messages are defined;
:mod:`dbc.codec` encodes/decodes with them (:mod:`dbc.secoc` authenticates).
"""
from __future__ import annotations

import atexit
import contextlib
import functools
from importlib import resources
from pathlib import Path

import cantools
from cantools.database.can import Database, Message

from .errors import ContractError

__all__ = ["DBC_PATH", "load_database", "message", "cycle_time", "data_id", "max_delta_counter",
           "secoc_lengths", "choices"]

#: Message attribute holding the 16-bit E2E data id.
DATA_ID_ATTRIBUTE = "E2EDataId"
#: Message attribute holding the largest AliveCounter delta a receiver accepts (E2E profile 1).
MAX_DELTA_ATTRIBUTE = "E2EMaxDeltaCounter"
#: ``E2EMaxDeltaCounter`` of a message without the attribute: at most 1 lost frame between two.
DEFAULT_MAX_DELTA_COUNTER = 2
#: Message attributes (AUTOSAR SecOC names) of an authenticated message: the freshness value
#: and the truncated MAC sent in its secured PDU, in bits (0 or absent: not authenticated).
FRESHNESS_ATTRIBUTE = "SecOCFreshnessValueTxLength"
MAC_ATTRIBUTE = "SecOCAuthInfoTxLength"


def _resource_path(filename: str) -> Path:
    """Filesystem path of package data (extracted for the rare zipped install)."""
    ref = resources.files(__name__).joinpath(filename)
    if isinstance(ref, Path):
        return ref
    stack = contextlib.ExitStack()
    atexit.register(stack.close)
    return stack.enter_context(resources.as_file(ref))


#: Path of ``clutch.dbc`` (package data, found via importlib.resources).
DBC_PATH: Path = _resource_path("clutch.dbc")


@functools.cache
def load_database() -> Database:
    """The contract database, loaded once with ``strict=True`` (shared, do not mutate).

    :raises cantools.database.UnsupportedDatabaseFormatError: if ``clutch.dbc``
        does not parse (a broken install).

    >>> db = load_database()
    >>> db is load_database()
    True
    >>> hex(db.get_message_by_name("ValveCommand").frame_id)
    '0x100'
    """
    db = cantools.database.load_file(str(DBC_PATH), strict=True)
    assert isinstance(db, Database)
    return db


def message(name: str | Message, db: Database | None = None) -> Message:
    """Message object by name (a ``Message`` is returned as is).

    :raises ContractError: if ``name`` is not a message of the database.
    """
    if isinstance(name, Message):
        return name
    try:
        return (db if db is not None else load_database()).get_message_by_name(name)
    except KeyError as exc:
        raise ContractError(f"message {name!r} is not in the database") from exc


def cycle_time(name: str | Message, db: Database | None = None) -> float:
    """Cycle time of a message in seconds (attribute ``GenMsgCycleTime``, ms).

    :raises ContractError: if the message is unknown or has no ``GenMsgCycleTime``.

    >>> cycle_time("ValveCommand")
    0.01
    """
    msg = message(name, db)
    if not msg.cycle_time:
        raise ContractError(f"message {msg.name!r} has no GenMsgCycleTime")
    return msg.cycle_time / 1000.0


def _int_attribute(msg: Message, attribute: str, lo: int, hi: int, default: int | None) -> int:
    """Integer message attribute in [lo, hi]; ``default`` when unset (None: required)."""
    attrs = msg.dbc.attributes if msg.dbc is not None else {}
    if attribute not in attrs:
        if default is None:
            raise ContractError(f"message {msg.name!r} has no {attribute} attribute")
        return default
    value = int(attrs[attribute].value)
    if not lo <= value <= hi:
        raise ContractError(f"message {msg.name!r}: {attribute} {value} is not in {lo}..{hi}")
    return value


def data_id(name: str | Message, db: Database | None = None) -> int:
    """16-bit E2E data id of a message (attribute ``E2EDataId``, must be set explicitly).

    :raises ContractError: if the message is unknown, lacks the attribute or it
        is not in 0..0xFFFF.
    """
    return _int_attribute(message(name, db), DATA_ID_ATTRIBUTE, 0, 0xFFFF, None)


def max_delta_counter(name: str | Message, db: Database | None = None) -> int:
    """Largest accepted AliveCounter delta of a message (attribute ``E2EMaxDeltaCounter``,
    1..15; default :data:`DEFAULT_MAX_DELTA_COUNTER`).

    :raises ContractError: if the message is unknown or the attribute is not in 1..15.

    >>> max_delta_counter("ValveCommand")
    2
    """
    return _int_attribute(message(name, db), MAX_DELTA_ATTRIBUTE, 1, 15, DEFAULT_MAX_DELTA_COUNTER)


def secoc_lengths(name: str | Message, db: Database | None = None) -> tuple[int, int]:
    """``(freshness bits, MAC bits)`` of a message's secured PDU (attributes
    ``SecOCFreshnessValueTxLength`` and ``SecOCAuthInfoTxLength``; ``(0, 0)``: not authenticated).

    :raises ContractError: if the message is unknown or an attribute is out of its range.

    >>> secoc_lengths("ClutchPressure"), secoc_lengths("PlantTruth")
    ((32, 64), (0, 0))
    """
    msg = message(name, db)
    return (_int_attribute(msg, FRESHNESS_ATTRIBUTE, 0, 64, 0), _int_attribute(msg, MAC_ATTRIBUTE, 0, 256, 0))


def choices(name: str | Message, signal: str, db: Database | None = None) -> dict[str, int]:
    """Value table of a signal as ``{choice name: raw value}``.

    :raises ContractError: if the message is unknown or has no signal ``signal``.

    >>> choices("ValveCommand", "ValveState")
    {'VENT': 1, 'HOLD': 2, 'FILL': 3}
    >>> choices("ValveCommand", "Valve")
    Traceback (most recent call last):
    ...
    dbc.errors.ContractError: message 'ValveCommand' has no signal 'Valve'
    """
    msg = message(name, db)
    try:
        sig = msg.get_signal_by_name(signal)
    except KeyError as exc:
        raise ContractError(f"message {msg.name!r} has no signal {signal!r}") from exc
    return {str(label): int(value) for value, label in (sig.choices or {}).items()}
