"""Signed tree artifacts: Ed25519 over the artifact checksum (PyNaCl, ``pip install 'qempc[signing]'``).

The checksum of a tree file (:func:`runtime.hashing.artifact_checksum`, sha256 over the
header and every array) detects damage, not forgery: anyone who edits a tree can
recompute it. A signature can only be made with the builder's secret key. It signs
``b"qempc-tree-signature-v1\\n" + checksum`` (64 hex digits) and is stored in the same
``.npz`` as the array ``signature`` (the JSON text of :class:`TreeSignature`), which the
checksum does not cover; the tree itself is unchanged by signing.

A runtime given trusted public keys (:class:`TrustedKeys`) refuses a tree that is
unsigned, signed by another key, or whose signature does not verify
(:class:`SignatureError`); without trusted keys a signature is reported, not checked.

Key files are one line of text (lines starting with ``#`` are comments)::

    ed25519-secret-key <64 hex digits: the 32-byte seed>     (mode 0600, never in the repository)
    ed25519-public-key <64 hex digits>

:func:`generate_key_pair` writes both. PyNaCl is imported only when a key is used, so a
runtime that trusts no key installs without it.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import stat
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from qempc.tomlconf import read_text

from .errors import SignatureError

__all__ = ["SignatureError", "TreeSignature", "TrustedKeys", "SigningKey", "generate_key_pair",
           "trusted_keys", "signed_message", "key_id"]

SCHEME = "ed25519"
_CONTEXT = b"qempc-tree-signature-v1\n"
_SECRET, _PUBLIC = "ed25519-secret-key", "ed25519-public-key"
_KEY_FILE_BYTES = 4096
_HEX64 = re.compile(r"[0-9a-f]{64}")


def _nacl_signing() -> Any:
    try:
        import nacl.signing
    except ImportError as exc:
        raise SignatureError("signed trees need PyNaCl: pip install 'qempc[signing]'") from exc
    return nacl.signing


def signed_message(checksum: str) -> bytes:
    """The bytes a tree signature signs: a context line and the artifact checksum."""
    return _CONTEXT + checksum.encode("ascii")


def key_id(public: bytes) -> str:
    """Short name of a public key: the first 8 bytes of its sha256, in hex."""
    return hashlib.sha256(public).hexdigest()[:16]


def _read_key(path: str | os.PathLike, kind: str) -> bytes:
    """The 32 key bytes of a key file of ``kind`` (module docstring)."""
    text = read_text(path, "key file", SignatureError, max_bytes=_KEY_FILE_BYTES, regular=True)
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if len(lines) != 1:
        raise SignatureError(f"{path}: a key file has one line '<kind> <64 hex digits>', found {len(lines)}")
    parts = lines[0].split()
    if len(parts) != 2 or parts[0] not in (_SECRET, _PUBLIC):
        raise SignatureError(f"{path}: expected '{kind} <64 hex digits>', got {lines[0][:40]!r}")
    if parts[0] != kind:
        raise SignatureError(f"{path}: is an {parts[0]} file, expected an {kind} file")
    if not _HEX64.fullmatch(parts[1]):
        raise SignatureError(f"{path}: the key must be 64 lowercase hex digits (32 bytes)")
    return bytes.fromhex(parts[1])


class SigningKey:
    """An Ed25519 secret key from its key file (refused if group or others may read it)."""

    def __init__(self, path: str | os.PathLike) -> None:
        p = Path(path)
        seed = _read_key(p, _SECRET)
        mode = p.stat().st_mode
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise SignatureError(f"{path}: secret key file is accessible by group or others "
                                 f"(mode {stat.S_IMODE(mode):04o}); chmod 600 it")
        self._key = _nacl_signing().SigningKey(seed)
        self.public = bytes(self._key.verify_key)
        self.key_id = key_id(self.public)

    def sign(self, checksum: str) -> "TreeSignature":
        """The signature of a tree with this artifact checksum."""
        sig = self._key.sign(signed_message(checksum)).signature
        return TreeSignature(scheme=SCHEME, key_id=self.key_id, signature=bytes(sig).hex())


@dataclass(frozen=True)
class TreeSignature:
    """The ``signature`` array of a tree file: scheme, signer's key id, signature (hex)."""

    scheme: str
    key_id: str
    signature: str

    def to_array(self) -> np.ndarray:
        text = json.dumps({"scheme": self.scheme, "key_id": self.key_id, "signature": self.signature},
                          sort_keys=True)
        return np.frombuffer(text.encode("ascii"), dtype=np.uint8)

    @classmethod
    def from_array(cls, arr: np.ndarray, source: str) -> "TreeSignature":
        """Parse the array strictly.

        :raises SignatureError: for anything but the JSON object this class writes.
        """
        if arr.dtype != np.uint8 or arr.ndim != 1 or arr.size > 1024:
            raise SignatureError(f"{source}: 'signature' must be a 1-D uint8 array of at most 1024 bytes")
        try:
            obj = json.loads(arr.tobytes().decode("ascii"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise SignatureError(f"{source}: 'signature' is not valid JSON ({exc})") from exc
        if not isinstance(obj, dict) or set(obj) != {"scheme", "key_id", "signature"} \
                or not all(isinstance(v, str) for v in obj.values()):
            raise SignatureError(f"{source}: 'signature' must hold the string fields scheme, key_id, signature")
        if obj["scheme"] != SCHEME:
            raise SignatureError(f"{source}: signature scheme {obj['scheme']!r} is not {SCHEME!r}")
        if not re.fullmatch(r"[0-9a-f]{128}", obj["signature"]) or not re.fullmatch(r"[0-9a-f]{16}",
                                                                                       obj["key_id"]):
            raise SignatureError(f"{source}: signature must be 128 and key_id 16 lowercase hex digits")
        return cls(**obj)


class TrustedKeys:
    """The public keys a runtime accepts tree signatures from.

    :raises SignatureError: for no key, a key file that cannot be used, or twice the same key.
    """

    def __init__(self, paths: Iterable[str | os.PathLike]) -> None:
        self._keys: dict[str, bytes] = {}
        for path in paths:
            public = _read_key(path, _PUBLIC)
            kid = key_id(public)
            if kid in self._keys:
                raise SignatureError(f"{path}: the same public key is given twice")
            self._keys[kid] = public
        if not self._keys:
            raise SignatureError("trusted keys: no key file given")

    @property
    def key_ids(self) -> list[str]:
        return sorted(self._keys)

    def verify(self, signature: TreeSignature | None, checksum: str, source: str) -> str:
        """The key id that signed the tree with this checksum.

        :raises SignatureError: if the tree is unsigned, signed by a key not trusted, or the
            signature does not verify (the tree was altered after signing, or forged).
        """
        if signature is None:
            raise SignatureError(f"{source}: the tree is not signed; a signature by a trusted key "
                                 f"({', '.join(self.key_ids)}) is required (qempc-partition sign)")
        public = self._keys.get(signature.key_id)
        if public is None:
            raise SignatureError(f"{source}: signed by key {signature.key_id}, which is not a trusted key "
                                 f"({', '.join(self.key_ids)})")
        signing = _nacl_signing()
        from nacl.exceptions import BadSignatureError
        try:
            signing.VerifyKey(public).verify(signed_message(checksum), bytes.fromhex(signature.signature))
        except BadSignatureError as exc:
            raise SignatureError(f"{source}: the signature by key {signature.key_id} does not verify "
                                 "(the tree was altered after signing, or the signature is forged)") from exc
        return signature.key_id


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(text)


def generate_key_pair(secret_path: str | os.PathLike, public_path: str | os.PathLike | None = None
                      ) -> tuple[Path, Path, str]:
    """Write a new key pair: the secret key (mode 0600, never overwritten) and the public key
    (default: the secret path with ``.pub``); returns both paths and the key id.

    :raises SignatureError: if the secret key file exists or cannot be written.
    """
    secret = Path(secret_path)
    public = Path(public_path) if public_path is not None else secret.with_name(secret.name + ".pub")
    key = _nacl_signing().SigningKey.generate()
    pub = bytes(key.verify_key)
    kid = key_id(pub)
    try:
        _write_private(secret, f"# qempc tree signing key {kid}: keep it secret\n{_SECRET} {bytes(key).hex()}\n")
        public.write_text(f"# qempc tree signing public key {kid}\n{_PUBLIC} {pub.hex()}\n")
    except FileExistsError as exc:
        raise SignatureError(f"{secret}: exists; a key pair is never overwritten") from exc
    except OSError as exc:
        raise SignatureError(f"{exc.filename}: cannot write ({exc.strerror})") from exc
    return secret, public, kid


def trusted_keys(paths: Sequence[str | os.PathLike] | None) -> TrustedKeys | None:
    """:class:`TrustedKeys` of the given files, or None for none given."""
    return TrustedKeys(paths) if paths else None
