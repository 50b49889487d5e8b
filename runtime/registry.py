"""Plug-ins found by name: the one registry helper of the runtime (controllers, predictors).

Like python-can's interface registry (``can.interfaces.BACKENDS`` and the entry-point
group ``can.interface``): a :class:`Registry` maps a *name* to a ``"module:attr"``
target, from the entry points of its group (each installed package registers its own
plug-ins, the runtime names none of them), from names added at run time
(:meth:`Registry.register`, which take precedence), or the target given directly as
``"module:attr"``. The target is imported only when selected (:meth:`Registry.load`);
an optional dependency that is missing is named with the extra that installs it.
"""
from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from importlib import metadata
from typing import Any, Optional

from qempc.cli import extra_providing
from qempc.errors import QempcError

__all__ = ["Registry"]


def _import_target(name: str, target: str, dist: Optional[metadata.Distribution], *, kind: str,
                  error: type[QempcError], fix: str = "") -> Any:
    """The object ``"module:attr"`` of a registry entry ``name``, imported now.

    :raises QempcError: (``error``) naming the extra to install when the missing module is an
        optional dependency of ``dist``, else the module that cannot be imported and ``fix``
    """
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        extra = extra_providing(dist, getattr(exc, "name", None) or "")
        if extra is not None:
            raise error(f"{kind} {name!r} needs the optional package {exc.name!r}, "
                        f"which is not installed: pip install '{extra}'") from exc
        raise error(f"{kind} {name!r}: cannot import {module_name} ({exc}){fix}") from exc
    try:
        return getattr(module, attr)
    except AttributeError as exc:
        raise error(f"{kind} {name!r}: {module_name} has no {attr}{fix}") from exc


class Registry:
    """Named plug-ins of one entry-point group.

    :param group: the entry-point group (``qempc.controllers``, ``qempc.predictors``).
    :param kind: how messages name an entry (``"controller"``, ``"[predictor]"``).
    :param error: the error class raised for every failure.
    :param unknown: the message for a name that is neither known nor ``"module:attr"``, from the
        name and :meth:`known`.
    :param fix: appended to an import failure's message (what to do about it).
    """

    def __init__(self, group: str, kind: str, error: type[QempcError],
                 unknown: Callable[[str, Mapping[str, str]], str], fix: str = "") -> None:
        self.group = group
        self.kind = kind
        self.error = error
        self._unknown = unknown
        self._fix = fix
        self._registered: dict[str, str] = {}

    def entry_points(self) -> dict[str, metadata.EntryPoint]:
        """The installed entry points of :attr:`group` by name."""
        return {ep.name: ep for ep in metadata.entry_points(group=self.group)}

    def register(self, name: str, target: str) -> None:
        """Add (or replace) ``name -> "module:attr"`` for this process (before the entry points).

        :raises QempcError: (:attr:`error`) ``target`` is not ``"module:attr"``
        """
        if ":" not in target:
            raise self.error(f"{self.kind} target {target!r} must be 'module:Class'")
        self._registered[name] = target

    def known(self) -> dict[str, str]:
        """Every selectable name -> ``"module:attr"`` (entry points, then registered names), sorted."""
        out = {name: ep.value for name, ep in self.entry_points().items()}
        out.update(self._registered)
        return dict(sorted(out.items()))

    def load(self, name: str, check: Callable[[Any], Optional[str]] = lambda obj: None) -> Any:
        """The object of a name or ``"module:attr"``, imported now.

        ``check(obj)`` returns what is wrong with it (None: fine), e.g. ``"is not a Controller"``.

        :raises QempcError: (:attr:`error`) unknown name, import failure or a failed ``check``
        """
        entry = None if name in self._registered else self.entry_points().get(name)
        target = entry.value if entry is not None else self._registered.get(name, name)
        if ":" not in target:
            raise self.error(self._unknown(name, self.known()))
        obj = _import_target(name, target, entry.dist if entry is not None else None, kind=self.kind,
                            error=self.error, fix=self._fix)
        problem = check(obj)
        if problem is not None:
            raise self.error(f"{self.kind} {name!r}: {target} {problem}")
        return obj
