"""Authenticated frames of the contract (AUTOSAR SecOC style), on when the nodes have a key file.

The contract (``clutch.dbc``) says which messages are authenticated and how: a message whose
attributes ``SecOCFreshnessValueTxLength`` (F bits) and ``SecOCAuthInfoTxLength`` (M bits) are
greater than 0 is, with keys, sent as a CAN FD frame of the same id carrying the *secured PDU*::

    authentic PDU (the classical 8-byte frame: Crc, AliveCounter, signals; unchanged)
    || freshness value (F/8 bytes, little-endian, sent in full)
    || MAC = HMAC-SHA256(key of the message, data id || authentic PDU || freshness)[:M/8]

(data id: ``E2EDataId``, low byte first). With F = 32 and M = 64 that is 8 + 4 + 8 = 20 bytes,
a valid CAN FD length. The freshness value is a per-message counter of the sender: 1 for the
first frame of a session, +1 per frame; :class:`SecOCReceiver` accepts a frame only if its MAC
matches and its freshness value is strictly greater than the last one it accepted, so every
frame authenticates once. A key file holds the keys of one session: a new session (a restart
of the nodes) uses a new key file (:meth:`KeyRing.generate`), so frames recorded in an earlier
session never authenticate (docs/can.md says why and what a restart does).

Security level: a forged frame passes with probability 2^-M per attempt (2^-64 here); the
truncation is the standard HMAC one (the leftmost bytes, RFC 2104 section 5).

Key file (TOML, at most :data:`MAX_KEY_FILE_BYTES`, never readable by group or others, never
inside the project's checkout)::

    format = "qempc-secoc-keys/1"
    [keys]
    ValveCommand = "<hex, 32..128 digits: 128..512 bit>"
    ...                       # one distinct key per authenticated message, no other names
"""
from __future__ import annotations

import hashlib
import hmac
import logging
import os
import secrets
import stat
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import can.util
from cantools.database.can import Database

from qempc.tomlconf import read_toml

from . import data_id as _data_id
from . import load_database, secoc_lengths
from .errors import BadLength, BadMac, ContractError, EncodeError, KeyFileError, NotSecured, StaleFreshness

__all__ = ["SecOCProfile", "secoc_profiles", "KeyRing", "SecOCTransmitter", "SecOCReceiver",
           "KEY_FILE_FORMAT", "MIN_KEY_BYTES", "MAX_KEY_BYTES", "MAX_KEY_FILE_BYTES", "MAC_ALGORITHM",
           "KEY_FILE_HELP", "load_keys", "NO_FD_LOG_SUFFIXES", "check_fd_bus_log"]

log = logging.getLogger(__name__)

MAC_ALGORITHM = "HMAC-SHA256"
#: Shortest and longest key [bytes]: 128 bit, and the SHA-256 block size (longer keys are hashed).
MIN_KEY_BYTES, MAX_KEY_BYTES = 16, 64
#: Length of the keys :meth:`KeyRing.generate` makes [bytes] (256 bit).
GENERATED_KEY_BYTES = 32
#: The ``format`` line of a key file.
KEY_FILE_FORMAT = "qempc-secoc-keys/1"
#: Largest key file read [bytes].
MAX_KEY_FILE_BYTES = 64 * 1024
_VALID_FD_LENGTHS = frozenset(can.util.dlc2len(d) for d in range(16))


@dataclass(frozen=True)
class SecOCProfile:
    """How one message is authenticated (from its DBC attributes)."""

    name: str
    frame_id: int
    data_id: int
    pdu_length: int          # the authentic PDU [bytes]: the classical frame
    freshness_bits: int
    mac_bits: int

    @property
    def freshness_bytes(self) -> int:
        return self.freshness_bits // 8

    @property
    def mac_bytes(self) -> int:
        return self.mac_bits // 8

    @property
    def secured_length(self) -> int:
        """Bytes of the secured PDU (the CAN FD frame's data)."""
        return self.pdu_length + self.freshness_bytes + self.mac_bytes

    @property
    def max_freshness(self) -> int:
        return (1 << self.freshness_bits) - 1

    def mac(self, key: bytes, authentic: bytes, freshness: bytes) -> bytes:
        """The truncated MAC of an authentic PDU and its freshness value (bytes)."""
        data = self.data_id.to_bytes(2, "little") + authentic + freshness
        return hmac.digest(key, data, "sha256")[:self.mac_bytes]


def secoc_profiles(db: Database | None = None) -> dict[str, SecOCProfile]:
    """``{message: profile}`` of the messages the contract authenticates.

    :raises ContractError: for lengths that are not whole bytes, a MAC shorter than 32 bit,
        a freshness value shorter than 8 bit or a secured PDU that is no CAN FD length.
    """
    db = db if db is not None else load_database()
    out = {}
    for msg in db.messages:
        fv, mac = secoc_lengths(msg, db)
        if fv == 0 and mac == 0:
            continue
        if fv % 8 or mac % 8 or fv < 8 or mac < 32:
            raise ContractError(f"message {msg.name!r}: SecOC freshness {fv} bit / MAC {mac} bit must be "
                                "whole bytes, the freshness >= 8 bit and the MAC >= 32 bit")
        prof = SecOCProfile(msg.name, msg.frame_id, _data_id(msg, db), msg.length, fv, mac)
        if prof.secured_length not in _VALID_FD_LENGTHS:
            raise ContractError(f"message {msg.name!r}: secured PDU of {prof.secured_length} bytes is not a "
                                f"CAN FD frame length ({sorted(_VALID_FD_LENGTHS)})")
        out[msg.name] = prof
    return out


def _project_root() -> Path | None:
    """The project's checkout (a key file must never be inside it), None for an installed copy."""
    root = Path(__file__).resolve().parents[1]
    return root if (root / ".git").exists() or (root / "pyproject.toml").is_file() else None


def _check_location(path: Path) -> None:
    root = _project_root()
    if root is not None and path.resolve().is_relative_to(root):
        raise KeyFileError(f"{path}: key file inside the project's checkout {root}: keep keys out of the "
                           "repository (and out of the configs)")


class KeyRing:
    """The keys of one session: one per authenticated message of the contract.

    :raises KeyFileError: for a key of an unknown or unauthenticated message, a missing key,
        a key outside :data:`MIN_KEY_BYTES` .. :data:`MAX_KEY_BYTES` or two equal keys.
    """

    def __init__(self, keys: Mapping[str, bytes], db: Database | None = None,
                 source: str = "keys") -> None:
        self.db = db if db is not None else load_database()
        self.profiles = secoc_profiles(self.db)
        self.source = source
        names = {m.name for m in self.db.messages}
        unknown = sorted(set(keys) - names)
        if unknown:
            raise KeyFileError(f"{source}: unknown message(s) {', '.join(unknown)}; authenticated: "
                               f"{', '.join(sorted(self.profiles))}")
        plain = sorted(set(keys) - set(self.profiles))
        if plain:
            raise KeyFileError(f"{source}: {', '.join(plain)} not authenticated by the contract (no SecOC "
                               f"attributes); authenticated: {', '.join(sorted(self.profiles))}")
        missing = sorted(set(self.profiles) - set(keys))
        if missing:
            raise KeyFileError(f"{source}: no key for {', '.join(missing)} (every authenticated message "
                               "needs one, else it could be sent unauthenticated)")
        for name, key in keys.items():
            if not MIN_KEY_BYTES <= len(key) <= MAX_KEY_BYTES:
                raise KeyFileError(f"{source}: key of {name}: {8 * len(key)} bit, must be "
                                   f"{8 * MIN_KEY_BYTES}..{8 * MAX_KEY_BYTES} bit")
        if len(set(keys.values())) != len(keys):
            raise KeyFileError(f"{source}: two messages share a key (each message needs its own)")
        self._keys = {name: bytes(key) for name, key in keys.items()}

    def key(self, name: str) -> bytes:
        """The key of message ``name``.

        :raises KeyError: if ``name`` is not an authenticated message.
        """
        return self._keys[name]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(sorted(self._keys))

    def __repr__(self) -> str:   # never the keys themselves
        return f"KeyRing({self.source!r}, {len(self._keys)} keys)"

    @classmethod
    def generate(cls, db: Database | None = None) -> "KeyRing":
        """New random keys (``secrets``, 256 bit each) for every authenticated message."""
        db = db if db is not None else load_database()
        return cls({name: secrets.token_bytes(GENERATED_KEY_BYTES) for name in secoc_profiles(db)}, db,
                   source="generated keys")

    @classmethod
    def from_file(cls, path: str | os.PathLike, db: Database | None = None) -> "KeyRing":
        """Read a key file (format: the module docstring).

        :raises KeyFileError: a missing, unreadable, too large, non-UTF-8 or invalid TOML file, one
            that is not a regular file or is readable by group or others, one inside the project's checkout, a wrong ``format``,
            a missing ``[keys]`` table, other keys, a key that is not a hex string, or the errors
            of :class:`KeyRing`. The message is one line and starts with the path.
        """
        path = Path(path)
        _check_location(path)
        try:
            mode = path.stat().st_mode
        except OSError:
            mode = None     # read_toml says what is wrong with the path
        if mode is not None and not stat.S_ISDIR(mode):
            if not stat.S_ISREG(mode):
                raise KeyFileError(f"{path}: key file is not a regular file")
            if mode & 0o077:
                raise KeyFileError(f"{path}: key file is readable or writable by group or others "
                                   f"(mode {stat.S_IMODE(mode):04o}); chmod 600 it")
            if path.stat().st_size > MAX_KEY_FILE_BYTES:
                raise KeyFileError(f"{path}: key file is larger than {MAX_KEY_FILE_BYTES} bytes (the limit)")
        doc = read_toml(path, "key", KeyFileError)   # itself limited to qempc.tomlconf.MAX_TEXT_BYTES
        extra = sorted(set(doc) - {"format", "keys"})
        if extra:
            raise KeyFileError(f"{path}: unknown key(s) {', '.join(extra)} (expected format and [keys])")
        if doc.get("format") != KEY_FILE_FORMAT:
            raise KeyFileError(f"{path}: format must be {KEY_FILE_FORMAT!r}, got {doc.get('format')!r}")
        table = doc.get("keys")
        if not isinstance(table, dict):
            raise KeyFileError(f"{path}: no [keys] table")
        keys = {}
        for name, value in table.items():
            if not isinstance(value, str):
                raise KeyFileError(f"{path}: [keys] {name}: must be a hex string")
            try:
                keys[name] = bytes.fromhex(value)
            except ValueError:
                raise KeyFileError(f"{path}: [keys] {name}: not a hex string") from None
        return cls(keys, db, source=str(path))

    def write(self, path: str | os.PathLike, force: bool = False) -> Path:
        """Write the keys as a key file readable by its owner only (mode 0600).

        :raises KeyFileError: if the file exists (unless ``force``), lies inside the project's
            checkout or cannot be written.
        """
        path = Path(path)
        _check_location(path)
        lines = [f"# qempc SecOC keys (HMAC-SHA256), one per authenticated message: {', '.join(self.names)}.",
                 "# Secret. Valid for ONE session: generate a new file for every start of the nodes.",
                 f'format = "{KEY_FILE_FORMAT}"', "", "[keys]"]
        lines += [f'{name} = "{self._keys[name].hex()}"' for name in self.names]
        flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if force else os.O_EXCL)
        try:
            fd = os.open(path, flags, 0o600)
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                os.fchmod(fh.fileno(), 0o600)
                fh.write("\n".join(lines) + "\n")
        except FileExistsError:
            raise KeyFileError(f"{path}: exists (give --force to overwrite it)") from None
        except OSError as exc:
            raise KeyFileError(f"{path}: cannot write the key file: {exc.strerror or exc}") from None
        return path


class SecOCTransmitter:
    """The sending side: freshness counters per message, :meth:`protect` builds secured PDUs."""

    def __init__(self, keys: KeyRing) -> None:
        self.keys = keys
        self.profiles = keys.profiles
        #: the freshness value of the last frame sent, per message (0: none yet)
        self.freshness: dict[str, int] = dict.fromkeys(self.profiles, 0)

    def protect(self, name: str, authentic: bytes) -> bytes:
        """The secured PDU of an authentic PDU of message ``name`` (advances its freshness).

        :raises EncodeError: if the freshness counter is exhausted (a new key file is needed).
        """
        prof = self.profiles[name]
        fv = self.freshness[name] + 1
        if fv > prof.max_freshness:
            raise EncodeError(f"{name}: SecOC freshness value exhausted after {prof.max_freshness} frames; "
                              "start a new session with a new key file")
        self.freshness[name] = fv
        fresh = fv.to_bytes(prof.freshness_bytes, "little")
        return authentic + fresh + prof.mac(self.keys.key(name), authentic, fresh)


class SecOCReceiver:
    """The receiving side: verifies secured PDUs; the last accepted freshness value per message."""

    def __init__(self, keys: KeyRing) -> None:
        self.keys = keys
        self.profiles = keys.profiles
        #: the freshness value of the last frame accepted, per message (0: none yet)
        self.freshness: dict[str, int] = dict.fromkeys(self.profiles, 0)

    def verify(self, name: str, data: bytes, is_fd: bool, dlc: int) -> bytes:
        """The authentic PDU of an authenticated frame of message ``name``.

        :raises NotSecured: a classical frame (not CAN FD).
        :raises BadLength: a CAN FD frame of another length than the secured PDU's.
        :raises BadMac: the MAC does not match.
        :raises StaleFreshness: the freshness value is not above the last accepted one.
        """
        prof = self.profiles[name]
        ctx = {"frame_id": prof.frame_id, "name": name}
        where = f"{name} (0x{prof.frame_id:03X})"
        if not is_fd:
            raise NotSecured(f"{where}: classical frame of an authenticated message (a CAN FD frame of "
                             f"{prof.secured_length} bytes is required)", **ctx)
        if len(data) != prof.secured_length or dlc != prof.secured_length:
            raise BadLength(f"{where}: secured PDU of {prof.secured_length} bytes expected, got dlc {dlc} "
                            f"with {len(data)} data bytes", **ctx)
        n, f = prof.pdu_length, prof.pdu_length + prof.freshness_bytes
        authentic, fresh, mac = data[:n], data[n:f], data[f:]
        if not hmac.compare_digest(mac, prof.mac(self.keys.key(name), authentic, fresh)):
            raise BadMac(f"{where}: authenticator does not match", **ctx)
        fv = int.from_bytes(fresh, "little")
        last = self.freshness[name]
        if fv <= last:
            raise StaleFreshness(f"{where}: freshness value {fv} not above the last accepted {last}", **ctx)
        self.freshness[name] = fv
        return authentic


#: The help of every CLI's ``--key-file`` option.
KEY_FILE_HELP = ("SecOC key file of this session (TOML, mode 0600, outside the repository; make one with "
                 "'qempc-runtime keygen --out FILE [--contract TOML]', a new one per session): "
                 "authenticated frames (CAN FD: freshness value and truncated HMAC-SHA256 MAC, the "
                 "lengths the DBC gives) are sent and required for every message the DBC authenticates "
                 "(default: none, classical frames as without authentication)")


def load_keys(path: str | os.PathLike | None, db: Database | None = None) -> KeyRing | None:
    """The keys of a key file given on a command line for the messages of ``db`` (default
    ``clutch.dbc``; None: no key file, no authentication).

    :raises KeyFileError: as :meth:`KeyRing.from_file`.
    """
    return None if path is None else KeyRing.from_file(path, db)


#: Bus log suffixes whose python-can writer cannot write CAN FD frames (TRCWriter drops them
#: with a warning); CSV keeps the data but not the FD flag.
NO_FD_LOG_SUFFIXES = frozenset({".trc"})


def check_fd_bus_log(name: str | os.PathLike, what: str = "authenticated messages (--key-file)") -> None:
    """Refuse a bus log format that cannot hold the CAN FD frames of a run (``what`` sends them:
    the secured frames of a keyed run, or ``ClutchTrajectory``).

    :raises ValueError: for a suffix of :data:`NO_FD_LOG_SUFFIXES`.
    """
    suffix = Path(name).suffix.lower()
    if suffix in NO_FD_LOG_SUFFIXES:
        raise ValueError(f"the {suffix} writer cannot log the CAN FD frames of {what}; use .blf, .asc or .log")
