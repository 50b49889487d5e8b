"""File I/O of the tree artifact: ``.npz`` written atomically, read without pickle.

:func:`atomic_savez` / :func:`read_npz` are the generic pair (also used for the
offline checkpoints); :func:`write_tree_file` / :func:`read_tree_file` add the
artifact's ``header`` and ``checksum`` arrays, and :func:`decode_header` parses
the header JSON. Every failure is an :class:`~runtime.errors.ArtifactError`
naming the file. numpy, the standard library and :mod:`qempc` only.
"""
from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ArtifactError
from .hashing import artifact_checksum
from .tree_checks import MAX_HEADER_DEPTH

__all__ = ["atomic_savez", "read_npz", "write_tree_file", "read_tree_file", "decode_header"]


def atomic_savez(path: Path, payload: Mapping[str, np.ndarray], compress: bool = True) -> None:
    """np.savez(_compressed) to ``path`` via a temporary file in the same directory + rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            (np.savez_compressed if compress else np.savez)(fh, **payload)
            fh.flush()
            os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the usual file mode
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def _check_npz_file(p: Path, src: str) -> None:
    """An existing regular file that starts like a zip archive."""
    if not p.exists():
        raise ArtifactError(f"{src}: no such file")
    if not p.is_file():
        raise ArtifactError(f"{src}: not a regular file")
    try:
        with open(p, "rb") as fh:
            magic = fh.read(4)
    except OSError as exc:
        raise ArtifactError(f"{src}: cannot read ({exc.strerror})") from exc
    if magic != b"PK\x03\x04":
        raise ArtifactError(f"{src}: not an npz archive" + (" (empty file)" if not magic else ""))


def read_npz(path: str | os.PathLike, required: Sequence[str] = ()) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` (no pickle).

    :raises ArtifactError: for a missing, unreadable, non-npz, corrupt or pickled file, or a
        missing ``required`` array.
    """
    src = str(path)
    p = Path(path)
    _check_npz_file(p, src)
    out: dict[str, np.ndarray] = {}
    try:
        with np.load(p, allow_pickle=False) as npz:
            for name in npz.files:
                out[name] = npz[name]
    except ValueError as exc:
        if "pickle" in str(exc).lower():
            raise ArtifactError(f"{src}: contains pickled objects (refused)") from exc
        raise ArtifactError(f"{src}: truncated or corrupt npz archive ({exc})") from exc
    except Exception as exc:  # zipfile.BadZipFile, zlib.error, EOFError, CRC errors
        raise ArtifactError(f"{src}: truncated or corrupt npz archive ({type(exc).__name__}: {exc})") from exc
    missing = [k for k in required if k not in out]
    if missing:
        raise ArtifactError(f"{src}: missing array(s) {', '.join(missing)}")
    return out


#: arrays of a tree file outside the checksum: the checksum itself and the signature over it
UNCHECKED = ("checksum", "signature")


def write_tree_file(path: str | os.PathLike, header_bytes: bytes, arrays: Mapping[str, np.ndarray],
                    signature: np.ndarray | None = None) -> Path:
    """Write the arrays, the header bytes, their checksum and the ``signature`` array (if any)
    atomically; returns the path."""
    path = Path(path)
    payload = dict(arrays)
    payload["header"] = np.frombuffer(header_bytes, dtype=np.uint8)
    payload["checksum"] = np.frombuffer(artifact_checksum(header_bytes, arrays).encode("ascii"), dtype=np.uint8)
    if signature is not None:
        payload["signature"] = signature
    atomic_savez(path, payload)
    return path


def read_tree_file(path: str | os.PathLike, required: Sequence[str]
                   ) -> tuple[dict[str, np.ndarray], bytes, np.ndarray, np.ndarray | None]:
    """(arrays, header bytes, stored checksum array, signature array or None) of an artifact
    file with the ``required`` arrays.

    :raises ArtifactError: as :func:`read_npz`, or if ``header`` is not a 1-D uint8 array.
    """
    data = read_npz(path, required=tuple(required) + ("header", "checksum"))
    header = data.pop("header")
    if header.dtype != np.uint8 or header.ndim != 1:
        raise ArtifactError(f"{path}: 'header' must be a 1-D uint8 array")
    checksum = data.pop("checksum")
    return data, header.tobytes(), checksum, data.pop("signature", None)


def decode_header(header_bytes: bytes, src: str) -> dict[str, Any]:
    """The header JSON object of an artifact file.

    :raises ArtifactError: if the header is not valid JSON, nests too deeply or is not an object.
    """
    try:
        header = json.loads(header_bytes.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ArtifactError(f"{src}: header is not valid JSON ({exc})") from exc
    except RecursionError as exc:
        raise ArtifactError(f"{src}: header JSON nests too deeply (more than "
                            f"{MAX_HEADER_DEPTH} levels allowed)") from exc
    if not isinstance(header, dict):
        raise ArtifactError(f"{src}: header is not a JSON object")
    return header
