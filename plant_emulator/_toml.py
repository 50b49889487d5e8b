"""The plant emulator's TOML files, read through :mod:`qempc.tomlconf` (the one strict reader).

:func:`read_table` gives one table of a config file as a :class:`qempc.tomlconf.Table`
(optionally refusing a file of the wrong kind); :func:`dataclass_from_table`
builds a validated settings dataclass from it; :class:`RootTable` reads the top
level of a file that has no table of its own (a valve sequence).
"""
from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping, Sequence
from typing import TypeVar

from qempc.errors import ConfigError
from qempc.tomlconf import Table, read_toml

T = TypeVar("T")


def is_finite_number(value: object) -> bool:
    """An int or float (not a bool), neither NaN nor infinite."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def read_table(path: str | os.PathLike, table: str, what: str, error: type[ConfigError], *,
               allowed: Sequence[str] | None = None) -> Table:
    """The ``[table]`` of the TOML file ``path``; every error is ``error`` naming the file.

    :raises ConfigError: (``error``) if the file cannot be read or parsed, the
        table is not a table, or (``allowed``) ``[table]`` is missing or another
        table is present.

    ``allowed=None``: a missing table reads as empty (defaults), other tables are
    ignored. Otherwise the file must hold ``[table]`` and no top-level entry
    outside ``allowed``, so that the wrong kind of file (e.g. ``runtime.toml``
    given as the plant config) is refused instead of read as defaults.
    """
    data = read_toml(path, what, error=error)
    source = str(path)
    if allowed is not None:
        if table not in data:
            raise error(f"{source}: no [{table}] table: not a {what} file")
        unknown = sorted(set(data) - set(allowed))
        if unknown:
            raise error(f"{source}: unknown table(s) {', '.join(unknown)} in a {what} file "
                        f"(expected {', '.join(allowed)})")
    return Table(data.get(table), table, source, error=error)


def dataclass_from_table(cls: type[T], table: Table) -> T:
    """``cls(**values)`` of the fields present in ``table`` (missing: defaults, unknown keys refused).

    ``cls`` validates in ``__post_init__``, raising ``table.error`` with messages
    starting with the field name; they get the file and table prefixed here
    (``"<file>: [<table>] <field>: ..."``).

    :raises ConfigError: (``table.error``) for an unknown key or a value ``cls`` refuses.
    """
    values = {f.name: table.raw(f.name) for f in dataclasses.fields(cls) if table.has(f.name)}
    table.finish()
    try:
        return cls(**values)
    except table.error as exc:
        raise table.error(f"{table.source}: [{table.table}] {exc}") from exc


class RootTable(Table):
    """A :class:`qempc.tomlconf.Table` over the top level of a file: messages name file and key."""

    def __init__(self, data: Mapping[str, object], source: str, error: type[ConfigError]) -> None:
        super().__init__(data, "", source, error=error)

    def where(self, key: str) -> str:
        """``"<source>: <key>"`` (the top level has no table name)."""
        return f"{self.source}: {key}"

    def finish(self) -> None:
        """Refuse top-level keys no getter asked for."""
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise self.error(f"{self.source}: unknown key(s): {', '.join(unknown)}")
