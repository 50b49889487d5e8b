"""Where the shipped configs and trees are: the one place that finds them.

A name without a directory (``"clutch.toml"``) is looked up in ``./configs``
(a user's edited copy in the working directory) first, then in the files
shipped with the package. An explicit path is used as given.
"""
from __future__ import annotations

import os
from pathlib import Path

_ROOT = Path(__file__).resolve().parents[1]


def shipped_dir(kind: str) -> Path:
    """The shipped ``configs`` or ``trees`` directory."""
    if kind not in ("configs", "trees"):
        raise ValueError(f"kind must be 'configs' or 'trees', got {kind!r}")
    return _ROOT / kind


def shipped(kind: str, name: str) -> Path:
    """The shipped file ``name`` of ``kind`` (it may not exist)."""
    return shipped_dir(kind) / name


def find(kind: str, name: str | os.PathLike) -> Path:
    """``./<kind>/<name>`` if it exists, else the shipped file (an explicit path as given)."""
    path = Path(name)
    if path.parent != Path("."):
        return path
    local = Path(kind) / path
    return local if local.exists() else shipped(kind, path.name)


def config(name: str | os.PathLike = "clutch.toml") -> Path:
    """A config file: ``config("runtime.toml")``."""
    return find("configs", name)


def tree(name: str | os.PathLike = "clutch.npz") -> Path:
    """A tree artifact: ``tree()`` is the shipped clutch partition."""
    return find("trees", name)
