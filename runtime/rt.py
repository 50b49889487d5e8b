"""Optional real-time settings of the control process (Linux).

:func:`apply_rt` applies what ``[rt]`` asks for and reports what it got:

- ``priority`` > 0: ``os.sched_setscheduler(0, SCHED_FIFO, priority)``;
- ``cpus``: ``os.sched_setaffinity(0, cpus)``;
- ``mlockall``: ``mlockall(MCL_CURRENT | MCL_FUTURE)`` through ctypes (no page
  faults in the loop);

Each setting that is refused (no permission: not root / no CAP_SYS_NICE,
RLIMIT_MEMLOCK, unsupported platform) is logged *once* per process as a
warning and the loop runs without it.

:class:`GcGuard` handles the garbage collector around the loop: ``freeze``
moves every object allocated during setup to the permanent generation
(``gc.freeze()``) and disables automatic collection, then
:meth:`GcGuard.idle` runs a young-generation collection in the slack time
after a cycle's frames are sent (generations 0 and 1, every ``idle_every`` cycles), so collection
pauses never fall between a sensor frame and the valve command. ``disable``
only disables automatic collection; ``keep`` changes nothing. Leaving the
guard restores the collector.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import os
from dataclasses import dataclass, field

from .config import RtSettings

__all__ = ["RtReport", "apply_rt", "GcGuard"]

log = logging.getLogger(__name__)

MCL_CURRENT = 1
MCL_FUTURE = 2

_warned: set[str] = set()


def _warn_once(key: str, text: str, *args) -> None:
    if key not in _warned:
        _warned.add(key)
        log.warning(text, *args)


@dataclass
class RtReport:
    """What :func:`apply_rt` achieved (``applied``) and what was refused (``refused``: reason)."""

    applied: list[str] = field(default_factory=list)
    refused: dict[str, str] = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"applied": list(self.applied), "refused": dict(self.refused)}


def _mlockall() -> None:
    libc_name = ctypes.util.find_library("c") or "libc.so.6"
    libc = ctypes.CDLL(libc_name, use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))


def apply_rt(settings: RtSettings) -> RtReport:
    """Apply the real-time settings that are enabled; never raises for refused ones."""
    report = RtReport()
    if not settings.enabled:
        return report
    if settings.priority > 0:
        try:
            policy = os.SCHED_FIFO  # type: ignore[attr-defined]
            os.sched_setscheduler(0, policy, os.sched_param(settings.priority))  # type: ignore[attr-defined]
            report.applied.append(f"SCHED_FIFO priority {settings.priority}")
        except (AttributeError, OSError) as exc:
            reason = getattr(exc, "strerror", None) or str(exc)
            report.refused["sched_fifo"] = reason
            _warn_once("sched", "real-time: SCHED_FIFO priority %d not set (%s); running with the "
                       "normal scheduler", settings.priority, reason)
    if settings.cpus:
        try:
            os.sched_setaffinity(0, set(settings.cpus))  # type: ignore[attr-defined]
            report.applied.append(f"CPU affinity {sorted(settings.cpus)}")
        except (AttributeError, OSError, ValueError) as exc:
            reason = getattr(exc, "strerror", None) or str(exc)
            report.refused["affinity"] = reason
            _warn_once("affinity", "real-time: CPU affinity %s not set (%s)", list(settings.cpus), reason)
    if settings.mlockall:
        try:
            _mlockall()
            report.applied.append("mlockall(MCL_CURRENT|MCL_FUTURE)")
        except (OSError, AttributeError) as exc:
            reason = getattr(exc, "strerror", None) or str(exc)
            report.refused["mlockall"] = reason
            _warn_once("mlock", "real-time: mlockall refused (%s); pages may fault in the loop", reason)
    if report.applied:
        log.info("real-time settings applied: %s", "; ".join(report.applied))
    return report


class GcGuard:
    """Garbage-collector handling around the loop (``mode``: freeze | disable | keep).

    >>> import gc
    >>> with GcGuard("disable") as guard:
    ...     gc.isenabled(), guard.active
    (False, True)

    :raises ValueError: an unknown ``mode``
    """

    def __init__(self, mode: str = "freeze", idle_every: int = 50) -> None:
        if mode not in ("freeze", "disable", "keep"):
            raise ValueError(f"gc mode {mode!r}")
        self.mode = mode
        self.idle_every = max(1, int(idle_every))
        self._was_enabled = gc.isenabled()
        self._count = 0
        self.collections = 0
        self.active = False
        self._depth = 0

    def __enter__(self) -> "GcGuard":
        """Enter (re-entrant: only the outermost enter/exit acts)."""
        self._depth += 1
        if self._depth > 1:
            return self
        self._was_enabled = gc.isenabled()
        if self.mode in ("freeze", "disable"):
            gc.collect()
            if self.mode == "freeze":
                gc.freeze()
            gc.disable()
        self.active = True
        return self

    def idle(self) -> None:
        """Call in slack time after each cycle: collects generations 0-1 every ``idle_every`` calls."""
        if self.mode != "freeze":
            return
        self._count += 1
        if self._count >= self.idle_every:
            self._count = 0
            gc.collect(1)
            self.collections += 1

    def __exit__(self, *exc) -> None:
        self._depth = max(0, self._depth - 1)
        if self._depth > 0 or not self.active:
            return
        self.active = False
        if self.mode == "freeze":
            gc.unfreeze()
        if self._was_enabled:
            gc.enable()
