"""Build checkpoints: the partition so far and the point cache in one plain ``.npz``.

Written atomically (``runtime.tree_io.atomic_savez``, no pickle): a JSON
``header`` (kind, version, the config's problem and settings hashes, waves,
elapsed time, statistics) plus the arrays of
:class:`~partition_tools.build_state.Nodes` and
:class:`~partition_tools.build_state.PointCache` and the list of open boxes.
A checkpoint is only resumed by a build of the same problem and settings.
"""
from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from runtime.errors import ArtifactError
from runtime.tree_io import atomic_savez, read_npz

from .errors import BuildError

__all__ = ["CHECKPOINT_KIND", "CHECKPOINT_VERSION", "write_checkpoint", "read_checkpoint",
           "default_checkpoint"]

CHECKPOINT_KIND = "qempc-build-checkpoint"
CHECKPOINT_VERSION = 1


def default_checkpoint(out: str | os.PathLike) -> Path:
    """``OUT.ckpt.npz`` next to the output artifact.

    >>> default_checkpoint("trees/clutch.npz").as_posix()
    'trees/clutch.ckpt.npz'
    """
    out = Path(out)
    name = out.name[:-4] if out.name.endswith(".npz") else out.name
    return out.with_name(name + ".ckpt.npz")


def write_checkpoint(path: str | os.PathLike, header: Mapping[str, Any],
                     arrays: Mapping[str, np.ndarray]) -> None:
    """Write ``header`` (completed with kind and version) and ``arrays`` atomically.

    :raises OSError: if the file cannot be written (no partial file is left).
    """
    hdr = {"kind": CHECKPOINT_KIND, "version": CHECKPOINT_VERSION, **header}
    payload = {"header": np.frombuffer(json.dumps(hdr, sort_keys=True).encode(), dtype=np.uint8)}
    payload.update(arrays)
    atomic_savez(Path(path), payload, compress=False)


def read_checkpoint(path: str | os.PathLike, problem_hash: str,
                    settings_hash: str) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(header, arrays) of a checkpoint written for this problem and these settings.

    :raises BuildError: (``cannot resume: ...``) for a missing or corrupt file,
        another kind or version, or another problem / settings hash.
    """
    try:
        data = read_npz(path, required=("header", "node_lo", "open", "cache_G"))
    except ArtifactError as exc:
        raise BuildError(f"cannot resume: {exc}") from exc
    try:
        hdr = json.loads(data["header"].tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BuildError(f"cannot resume: {path}: checkpoint header is not JSON") from exc
    if hdr.get("kind") != CHECKPOINT_KIND or hdr.get("version") != CHECKPOINT_VERSION:
        raise BuildError(f"cannot resume: {path} is not a version {CHECKPOINT_VERSION} build checkpoint")
    for key, mine in (("problem_hash", problem_hash), ("settings_hash", settings_hash)):
        if hdr.get(key) != mine:
            raise BuildError(f"cannot resume: {path} was written for another {key.split('_')[0]} "
                             f"({key} {str(hdr.get(key))[:12]}... != {mine[:12]}...); "
                             "delete it or build without --resume")
    return hdr, data
