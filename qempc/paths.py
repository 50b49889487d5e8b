"""Where the shipped configs and trees are: the one place that finds them.

A name without a directory (``"clutch.toml"``) is looked up in ``./configs``
(a user's edited copy in the working directory) first, then in the files
shipped with the package. An explicit path is used as given.

The shipped files are package data (``qempc.configs``, ``qempc.trees``, mapped
onto the checkout's ``configs/`` and ``trees/`` in ``pyproject.toml``), so an
installed copy finds them through :mod:`importlib.resources` from any directory.
"""
from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

_ROOT = Path(__file__).resolve().parents[1]
KINDS = ("configs", "trees")


def shipped_dir(kind: str) -> Path:
    """The shipped ``configs`` or ``trees`` directory (checkout or installed package).

    >>> shipped_dir("trees").name
    'trees'

    :raises ValueError: ``kind`` is not one of :data:`KINDS`
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
    checkout = _ROOT / kind
    if checkout.is_dir():
        return checkout
    return Path(str(resources.files(f"qempc.{kind}").joinpath("")))


def shipped(kind: str, name: str) -> Path:
    """The shipped file ``name`` of ``kind`` (it may not exist).

    >>> shipped("configs", "clutch.toml").is_file()
    True

    :raises ValueError: ``kind`` is not one of :data:`KINDS`
    """
    return shipped_dir(kind) / name


def find(kind: str, name: str | os.PathLike) -> Path:
    """``./<kind>/<name>`` if it exists, else the shipped file (an explicit path as given).

    >>> find("configs", "clutch.toml") in (Path("configs/clutch.toml"), shipped("configs", "clutch.toml"))
    True
    >>> find("configs", "./mine.toml").as_posix()            # a path: used as given
    'mine.toml'

    :raises ValueError: ``kind`` is not one of :data:`KINDS`
    """
    path = Path(name)
    if os.sep in str(name) or (os.altsep and os.altsep in str(name)):   # "./x.toml", "dir/x.toml"
        return path
    local = Path(kind) / path
    return local if local.exists() else shipped(kind, path.name)


def config(name: str | os.PathLike = "clutch.toml") -> Path:
    """A config file: ``./configs/<name>`` if it exists, else the shipped one.

    >>> config("runtime.toml").name
    'runtime.toml'
    """
    return find("configs", name)


def tree(name: str | os.PathLike = "clutch.npz") -> Path:
    """A tree artifact: ``./trees/<name>`` if it exists, else the shipped one; ``tree()`` is
    the clutch partition (what ``qempc-runtime check`` and ``run`` use without ``--tree``).

    >>> tree().name
    'clutch.npz'
    """
    return find("trees", name)
