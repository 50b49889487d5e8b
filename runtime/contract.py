"""The facts of the CAN contract the runtime uses, taken from the DBC once.

- message names of the loop (:data:`POSITION`, :data:`PRESSURE`,
  :data:`REFERENCE`, :data:`PREVIEW`, :data:`VALVE`, :data:`STATUS`);
- :class:`Valve` (``ValveCommand.ValveState``: VENT, HOLD, FILL) and
  :class:`Mode` (``ControllerStatus.Mode``: INIT, RUN, FAILSAFE,
  OUT_OF_DOMAIN, INFEASIBLE, STOPPED): ``IntEnum`` s built from the DBC value
  tables, so names and numbers are the contract's and nowhere else;
- :data:`NO_LEAF_RAW`: the ``LeafIndex`` sent when no leaf was evaluated.

>>> [(v.name, int(v)) for v in Valve]
[('VENT', 1), ('HOLD', 2), ('FILL', 3)]
>>> Mode(2).name, Mode.RUN == 1
('FAILSAFE', True)
"""
from __future__ import annotations

import enum

import dbc

__all__ = ["POSITION", "PRESSURE", "REFERENCE", "PREVIEW", "TRAJECTORY_MESSAGE", "PREVIEW_MESSAGES", "VALVE", "STATUS", "Valve", "Mode", "NO_LEAF_RAW",
           "valve_levels", "valve_value"]

POSITION, PRESSURE, REFERENCE = "ClutchPosition", "ClutchPressure", "ClutchReference"
VALVE, STATUS = "ValveCommand", "ControllerStatus"
#: The reference preview (``ReferenceAhead`` = r(t + ``PreviewHorizon``)), used only by a
#: problem with ``[problem] preview``.
PREVIEW = "ClutchPreview"
#: The reference trajectory (``Reference1..10`` = r(t + k ``TrajectoryStep``), CAN FD), used only by a
#: problem with ``[problem] preview = "trajectory"``.
TRAJECTORY_MESSAGE = "ClutchTrajectory"
#: The preview messages: supervised by the preview's own input (a fallback, never a failsafe).
PREVIEW_MESSAGES = (PREVIEW, TRAJECTORY_MESSAGE)

#: ControllerStatus.LeafIndex when no leaf was evaluated (all 24 bits set).
NO_LEAF_RAW = 16777215


def _enum(name: str, message: str, signal: str) -> type[enum.IntEnum]:
    table = dbc.choices(message, signal)
    members = {label.upper(): value for label, value in sorted(table.items(), key=lambda kv: kv[1])}
    return enum.IntEnum(name, members, module=__name__)


#: Valve states of ``ValveCommand.ValveState``: VENT, HOLD, FILL.
Valve = _enum("Valve", VALVE, "ValveState")

#: Controller mode (``ControllerStatus.Mode``): INIT, RUN, FAILSAFE, OUT_OF_DOMAIN, INFEASIBLE, STOPPED.
Mode = _enum("Mode", STATUS, "Mode")


def valve_levels() -> dict[str, int]:
    """``{name: value}`` of the valve states (the DBC value table of ``ValveCommand.ValveState``).

    >>> valve_levels()
    {'VENT': 1, 'HOLD': 2, 'FILL': 3}
    """
    return {v.name: int(v) for v in Valve}


def valve_value(name: str | int, where: str) -> int:
    """The valve value of a name (``"HOLD"``, any case) or int.

    :raises runtime.errors.RuntimeConfigError: naming ``where`` for anything that is
        not a valve state (a bool, another int, another name).

    >>> valve_value("hold", "[failsafe] valve"), valve_value(3, "[failsafe] valve")
    (2, 3)
    >>> valve_value(7, "[failsafe] valve")
    Traceback (most recent call last):
    ...
    runtime.errors.RuntimeConfigError: [failsafe] valve: valve value 7 is not one of [1, 2, 3]
    """
    from .errors import RuntimeConfigError

    levels = valve_levels()
    if isinstance(name, bool):
        raise RuntimeConfigError(f"{where}: expected a valve name {sorted(levels)}, got {name!r}")
    if isinstance(name, int):
        if name in levels.values():
            return name
        raise RuntimeConfigError(f"{where}: valve value {name} is not one of {sorted(levels.values())}")
    if isinstance(name, str) and name.upper() in levels:
        return levels[name.upper()]
    raise RuntimeConfigError(f"{where}: expected a valve name {sorted(levels)}, got {name!r}")
