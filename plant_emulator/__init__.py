"""Clutch plant emulator: physics of the electropneumatic clutch and its CAN plant node.

- :mod:`.params` (``ClutchParams``), :mod:`.physics` (full 5th-order and 3rd-order models);
- :mod:`.node` (``PlantNode``, ``NodeConfig``, ``InjectedFault``): the plant on a CAN bus;
- :mod:`.clock` (``LockstepClock``, ``RealtimeClock``): what drives the node;
- :mod:`.scenarios` (valve sequences, scripted commander, ``run_open_loop``, ``serve``),
  :mod:`.recorder`, :mod:`.plots`, :mod:`.cli` (``qempc-plant``).

Submodules are imported on first use so that importing the physics does not load
python-can, cantools or matplotlib.
"""
from __future__ import annotations

import importlib

__all__ = ["ClutchParams", "PlantNode", "NodeConfig", "InjectedFault", "LockstepClock",
           "RealtimeClock", "Recorder"]

_LAZY = {
    "ClutchParams": "params", "PlantNode": "node", "NodeConfig": "node", "InjectedFault": "node",
    "LockstepClock": "clock", "RealtimeClock": "clock", "Recorder": "recorder",
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
