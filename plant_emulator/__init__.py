"""Clutch plant emulator: physics of the electropneumatic clutch and its CAN plant node.

- :mod:`.params` (``ClutchParams``), :mod:`.physics` (full 5th-order and 3rd-order models;
  valve values from the DBC); :mod:`.predictor` (``ClutchPredictor``: the design model over
  the valve delay, entry point ``qempc.predictors`` ``clutch``);
- :mod:`.can_node` (``CanPlantNode``): a plant node on a CAN bus but its physics (the lockstep
  protocol, command reception, E2E, timeout, hold time, sequence failsafe, publication, faults);
  :mod:`.node` (``PlantNode``): the clutch on it; :mod:`.signal_node` (``SignalPlantNode``): any
  plant model behind a contract table; :mod:`.nodeconfig` (``NodeConfig``, ``[node]`` of
  ``configs/plant.toml``); :mod:`.faults` (``InjectedFault``, ``FaultInjector``);
- :mod:`.clock` (``LockstepClock``, ``RealtimeClock``): what drives the node;
- :mod:`.scenarios` (valve sequences, scripted commander, ``run_open_loop``, ``serve``),
  :mod:`.recorder`, :mod:`.plots`, :mod:`.cli` (``qempc-plant``);
- :mod:`.errors`: ``PlantEmulatorError`` and its subclasses (rooted in ``qempc.QempcError``).

Imports point one way, from the bottom up: ``errors``, ``_toml`` (TOML through
``qempc.tomlconf``) -> ``params`` -> ``physics`` -> ``predictor``; ``faults`` -> ``can_node``;
``faults`` -> ``nodeconfig`` -> ``node`` (on ``can_node``, ``params`` and ``physics``);
``signal_node`` on ``can_node``; ``clock`` needs only ``errors`` (it knows a node by the ``ClockedNode`` Protocol); ``recorder`` ->
``plots``; ``scenarios`` and ``cli`` on top. Of the project it uses ``qempc`` and ``dbc``
only. Submodules are imported on first use, so ``import plant_emulator`` loads nothing
else; the physics loads the DBC (cantools, python-can) for its valve values, never
matplotlib.
"""
from __future__ import annotations

import importlib

__all__ = ["ClutchParams", "ClutchPredictor", "CanPlantNode", "PlantNode", "SignalPlantNode", "NodeConfig",
           "InjectedFault", "FaultInjector", "LockstepClock", "RealtimeClock", "Recorder", "PlantEmulatorError"]

_LAZY = {
    "ClutchParams": "params", "ClutchPredictor": "predictor", "CanPlantNode": "can_node",
    "PlantNode": "node", "SignalPlantNode": "signal_node",
    "NodeConfig": "nodeconfig", "InjectedFault": "faults", "FaultInjector": "faults",
    "LockstepClock": "clock", "RealtimeClock": "clock", "Recorder": "recorder",
    "PlantEmulatorError": "errors",
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
