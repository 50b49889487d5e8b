"""The one strict TOML reader of the project.

``read_toml`` parses a file and turns every way it can fail (missing,
a directory, too large, not UTF-8, invalid TOML, unreadable) into one ``ConfigError``
naming the file. The bytes come from :func:`read_text`, the one reader of every
text file the project is given (configs, profiles, records): at most ``max_bytes``
are read (``/dev/zero`` or a huge file is refused, memory never grows with the
input) and any encoding but UTF-8 (Latin-1, UTF-16, binary) is one error naming
the file and the first bad byte. ``Table`` reads one table with typed getters whose errors
name the file, table and key, and ``finish`` refuses unknown keys, so a typo
never falls back to a default silently.

Every package passes its own ``ConfigError`` subclass as ``error`` so callers
catch the package's error class.
"""
from __future__ import annotations

import math
import os
import stat
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from .errors import ConfigError, QempcError

#: Largest config or profile file read [bytes] (the shipped configs are a few kB).
MAX_TEXT_BYTES = 16 * 2 ** 20

REQUIRED: Any = object()
"""Default marker: the key must be present."""


def read_toml(path: str | os.PathLike, what: str = "config",
              error: type[ConfigError] = ConfigError) -> dict[str, Any]:
    """Parse the TOML file ``path``; ``error`` naming the file on any failure.

    :param what: what the file is, for the messages (``"config"``, ``"plant config"``).
    :param error: the package's :class:`ConfigError` subclass to raise.
    :raises ConfigError: (``error``) if the file is missing, a directory, larger than
        :data:`MAX_TEXT_BYTES`, not UTF-8, not valid TOML or unreadable (:func:`read_text`);
        the message starts with the path.

    >>> import pathlib, tempfile
    >>> tmp = tempfile.TemporaryDirectory()
    >>> path = pathlib.Path(tmp.name) / "demo.toml"
    >>> _ = path.write_text('[problem]\\nhorizon = 4\\nts = 0.01\\n')
    >>> read_toml(path)
    {'problem': {'horizon': 4, 'ts': 0.01}}
    >>> read_toml(path.with_name("missing.toml"))
    Traceback (most recent call last):
    ...
    qempc.errors.ConfigError: .../missing.toml: config file not found
    >>> tmp.cleanup()
    """
    path = Path(path)
    text = read_text(path, what, error, hint="TOML files must be UTF-8")
    try:
        return tomllib.loads(text)
    except ValueError as exc:        # TOMLDecodeError, or an integer of more than 4300 digits
        raise error(f"{path}: invalid TOML: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from exc
    except RecursionError as exc:
        raise error(f"{path}: invalid TOML: nested too deeply") from exc
    except MemoryError as exc:
        raise error(f"{path}: invalid TOML: too large to parse") from exc


def _utf16(data: bytes) -> bool:
    """The bytes look like UTF-16 (a byte order mark, or NUL every other byte of ASCII text)."""
    if data[:2] in (b"\xff\xfe", b"\xfe\xff"):
        return True
    head = data[:200]
    return len(head) >= 4 and (head[1::2].count(0) > 0.4 * len(head[1::2])
                               or head[0::2].count(0) > 0.4 * len(head[0::2]))


def read_text(path: str | os.PathLike, what: str = "config", error: type[QempcError] = ConfigError, *,
              max_bytes: int = MAX_TEXT_BYTES, regular: bool = False, hint: str = "") -> str:
    """The UTF-8 text of the file ``path``, read with a size limit; ``error`` naming the file on any failure.

    At most ``max_bytes`` + 1 bytes are read, so a device (``/dev/zero``), a pipe that never
    ends or a huge file costs no more memory than that; a UTF-8 byte order mark is dropped.

    :param what: what the file is, for the messages (``"config"``, ``"profile"``).
    :param error: the package's error class to raise (a :class:`~qempc.errors.QempcError`).
    :param regular: refuse anything but a regular file (records: never a device or a pipe).
    :param hint: what the message of a file that is not UTF-8 adds (default: ``<what> files must be UTF-8``).
    :raises QempcError: (``error``) if the file is missing, a directory, not a regular file
        (``regular``), larger than ``max_bytes``, not UTF-8 text or unreadable; the message
        starts with the path and is one line.

    >>> import pathlib, tempfile
    >>> tmp = tempfile.TemporaryDirectory()
    >>> path = pathlib.Path(tmp.name) / "p.csv"
    >>> _ = path.write_bytes(b"t,r\\n# Kupplung \\xf6\\n")    # Latin-1
    >>> read_text(path, "profile")
    Traceback (most recent call last):
    ...
    qempc.errors.ConfigError: .../p.csv: not UTF-8 text (byte 15: 0xf6); profile files must be UTF-8
    >>> read_text("/dev/zero", max_bytes=1000)
    Traceback (most recent call last):
    ...
    qempc.errors.ConfigError: /dev/zero: config file is larger than 1000 bytes (the limit)
    >>> tmp.cleanup()
    """
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            if regular and not stat.S_ISREG(os.fstat(fh.fileno()).st_mode):
                raise error(f"{path}: {what} is not a regular file")
            data = _read_limited(fh, max_bytes + 1)
    except FileNotFoundError as exc:
        raise error(f"{path}: {what} file not found") from exc
    except IsADirectoryError as exc:
        raise error(f"{path}: {what} path is a directory") from exc
    except OSError as exc:
        raise error(f"{path}: cannot read {what}: {exc.strerror or exc}") from exc
    except MemoryError as exc:
        raise error(f"{path}: {what} file too large to read") from exc
    if len(data) > max_bytes:
        raise error(f"{path}: {what} file is larger than {max_bytes} bytes (the limit)")
    if data.startswith(b"\xef\xbb\xbf"):
        data = data[3:]
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        kind = "not UTF-8 text but UTF-16" if _utf16(data) else "not UTF-8 text"
        raise error(f"{path}: {kind} (byte {exc.start}: 0x{data[exc.start]:02x}); {hint or what + ' files must be UTF-8'}"
                    ) from exc


#: bytes read per call by :func:`read_text` (a limit of 1 GiB is never allocated at once)
_CHUNK = 1 << 20


def _read_limited(fh: Any, limit: int) -> bytes:
    """At most ``limit`` bytes of ``fh``, read in chunks so that memory follows the file's
    size, not the limit."""
    parts, n = [], 0
    while n < limit:
        chunk = fh.read(min(_CHUNK, limit - n))
        if not chunk:
            break
        parts.append(chunk)
        n += len(chunk)
    return b"".join(parts)


def _is_number(value: object) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float))


class Table:
    """Strict typed reader of one TOML table.

    ``data`` is the parsed table (``None`` reads as empty), ``table`` its
    name as written in messages (``"problem"`` -> ``[problem]``), ``source``
    the file or ``"<config>"``. Every getter raises ``error`` (the package's
    :class:`ConfigError` subclass) naming source, table and key.

    :raises ConfigError: (``error``) if ``data`` is not a table.

    >>> t = Table({"horizon": 4, "ts": 0.01, "horizn": 5}, "problem", "demo.toml")
    >>> t.integer("horizon", lo=1), t.number("ts", lo=0.0, lo_open=True)
    (4, 0.01)
    >>> t.string("solver", "bnb", choices=("bnb", "enum"))  # absent: the default
    'bnb'
    >>> t.finish()  # a typo is an error, not a silent default
    Traceback (most recent call last):
    ...
    qempc.errors.ConfigError: demo.toml: [problem] unknown key(s): horizn
    >>> Table({"ts": -1.0}, "problem", "demo.toml").number("ts", lo=0.0, lo_open=True)
    Traceback (most recent call last):
    ...
    qempc.errors.ConfigError: demo.toml: [problem] ts: must be > 0.0, got -1.0
    """

    def __init__(self, data: object, table: str, source: str,
                 error: type[ConfigError] = ConfigError) -> None:
        self.error = error
        if data is None:
            data = {}
        if not isinstance(data, Mapping):
            raise error(f"{source}: [{table}] must be a table")
        self.data = dict(data)
        self.table = table
        self.source = source
        self.used: set[str] = set()

    def where(self, key: str) -> str:
        """``"<source>: [<table>] <key>"`` for messages."""
        return f"{self.source}: [{self.table}] {key}"

    def err(self, key: str, msg: str) -> ConfigError:
        """The package's ``ConfigError`` for ``key``."""
        return self.error(f"{self.where(key)}: {msg}")

    def has(self, key: str) -> bool:
        """True if ``key`` is in the table (it is not marked as used)."""
        return key in self.data

    def raw(self, key: str, default: Any = REQUIRED) -> Any:
        """The value as parsed (``default`` when absent; REQUIRED: an error).

        :raises ConfigError: if ``key`` is absent and ``default`` is REQUIRED.
        """
        self.used.add(key)
        if key not in self.data:
            if default is REQUIRED:
                raise self.err(key, "missing required key")
            return default
        return self.data[key]

    def number(self, key: str, default: Any = REQUIRED, *, lo: float | None = None,
               hi: float | None = None, lo_open: bool = False, hi_open: bool = False,
               allow_inf: bool = False) -> float:
        """A float in [lo, hi] (open ends with ``lo_open`` / ``hi_open``).

        :raises ConfigError: if the key is missing (no default), not a finite
            number (infinity only with ``allow_inf``) or outside the bounds.
        """
        value = self.raw(key, default)
        if not _is_number(value) or math.isnan(value) or (math.isinf(value) and not allow_inf):
            raise self.err(key, f"expected a finite number, got {value!r}")
        value = float(value)
        if lo is not None and (value < lo or (lo_open and value == lo)):
            raise self.err(key, f"must be {'>' if lo_open else '>='} {lo}, got {value!r}")
        if hi is not None and (value > hi or (hi_open and value == hi)):
            raise self.err(key, f"must be {'<' if hi_open else '<='} {hi}, got {value!r}")
        return value

    def integer(self, key: str, default: Any = REQUIRED, *, lo: int | None = None,
                hi: int | None = None) -> int:
        """An integer in [lo, hi].

        :raises ConfigError: if the key is missing (no default), not an integer
            (a bool is not) or outside the bounds.
        """
        value = self.raw(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.err(key, f"expected an integer, got {value!r}")
        if lo is not None and value < lo:
            raise self.err(key, f"must be >= {lo}, got {value!r}")
        if hi is not None and value > hi:
            raise self.err(key, f"must be <= {hi}, got {value!r}")
        return int(value)

    def boolean(self, key: str, default: Any = REQUIRED) -> bool:
        """A bool (``true``/``false``).

        :raises ConfigError: if the key is missing (no default) or not a bool.
        """
        value = self.raw(key, default)
        if not isinstance(value, bool):
            raise self.err(key, f"expected true or false, got {value!r}")
        return value

    def string(self, key: str, default: Any = REQUIRED, *, choices: tuple[str, ...] | None = None,
               upper: bool = False) -> str:
        """A non-empty string, optionally upper-cased and one of ``choices``.

        :raises ConfigError: if the key is missing (no default), not a non-empty
            string or not one of ``choices``.
        """
        value = self.raw(key, default)
        if not isinstance(value, str) or not value:
            raise self.err(key, f"expected a non-empty string, got {value!r}")
        if upper:
            value = value.upper()
        if choices is not None and value not in choices:
            raise self.err(key, f"expected one of {', '.join(choices)}, got {value!r}")
        return value

    def vector(self, key: str, length: int | None = None, default: Any = REQUIRED) -> list[float]:
        """A list of finite numbers (of ``length`` entries when given).

        :raises ConfigError: if the key is missing (no default), not a list of
            ``length`` entries or an entry is not a finite number.
        """
        value = self.raw(key, default)
        if not isinstance(value, (list, tuple)) or (length is not None and len(value) != length):
            what = f"{length} numbers" if length is not None else "numbers"
            raise self.err(key, f"expected a list of {what}, got {value!r}")
        for i, item in enumerate(value):
            if not _is_number(item) or not math.isfinite(item):
                raise self.err(key, f"entry {i}: expected a finite number, got {item!r}")
        return [float(v) for v in value]

    def int_list(self, key: str, default: Any = REQUIRED, *, nonempty: bool = False,
                 distinct: bool = False, lo: int | None = None, hi: int | None = None) -> list[int]:
        """A list of integers, each in [lo, hi].

        :raises ConfigError: if the key is missing (no default), not a list of
            integers, empty with ``nonempty``, an entry is out of bounds or
            repeated with ``distinct``.
        """
        value = self.raw(key, default)
        if not isinstance(value, (list, tuple)) or any(isinstance(v, bool) or not isinstance(v, int)
                                                        for v in value):
            raise self.err(key, f"expected a list of integers, got {value!r}")
        if nonempty and not value:
            raise self.err(key, "expected a non-empty list of integers, got []")
        for item in value:
            if (lo is not None and item < lo) or (hi is not None and item > hi):
                raise self.err(key, f"entries must be integers in [{lo}, {hi}], got {item!r}")
        if distinct and len(set(value)) != len(value):
            raise self.err(key, f"entries must be distinct, got {value!r}")
        return [int(v) for v in value]

    def table_value(self, key: str) -> dict[str, Any]:
        """A sub-table (empty when absent).

        :raises ConfigError: if the value is not a table.
        """
        value = self.raw(key, {})
        if not isinstance(value, Mapping):
            raise self.err(key, "must be a table")
        return dict(value)

    def finish(self) -> None:
        """Refuse keys no getter asked for (typos).

        :raises ConfigError: naming every unknown key.
        """
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise self.error(f"{self.source}: [{self.table}] unknown key(s): {', '.join(unknown)}")
