"""Valve-delay compensation: the design model run ahead over the valve switching delay.

A command sent now acts ``valve_delay`` s later; until then the valves do what
the command in flight (the last ``ValveCommand`` sent) says. The runtime
therefore predicts the state ``valve_delay`` ahead with that command and looks
the controller up at the predicted state (issue 11, option "delay compensation
in the runtime", identical for every controller).

:class:`ClutchPredictor` is that prediction for the clutch: the 3rd-order design
model :func:`plant_emulator.physics.simplified_step` (the model the partition
tools design with, not a copy of it), which has no end stops of its own. The
runtime loads it by name from the entry-point group ``qempc.predictors``
(``clutch = "plant_emulator.predictor:ClutchPredictor"``), so it never imports
this package; the interface it relies on is ``from_plant_table``, ``predict``
and ``valve_delay``.

Without numba the physics runs as plain Python (:mod:`plant_emulator._jit`);
with numba it is compiled (or loaded from numba's cache) when the predictor is
built, not in the first control cycle.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from qempc.tomlconf import Table

from .errors import ParameterError
from .params import ClutchParams
from .physics import HOLD, simplified_step

__all__ = ["ClutchPredictor", "MAX_SUBSTEP"]

#: Longest RK4 sub-step of a prediction [s]: a 5 ms delay is integrated in 20 sub-steps
#: (the design model's own sub-step is Ts / substeps = 0.5 ms; a prediction is short, so finer).
MAX_SUBSTEP = 0.25e-3


class ClutchPredictor:
    """Predicts the clutch's design-model state ``(y, v, p_A)`` over a valve delay.

    :param params: the clutch parameters (``[plant]`` of the problem file).
    :param max_substep: longest sub-step [s] (default :data:`MAX_SUBSTEP`).
    :raises ParameterError: unless ``max_substep`` is a finite number > 0.
    """

    def __init__(self, params: ClutchParams, max_substep: float = MAX_SUBSTEP) -> None:
        if not (isinstance(max_substep, (int, float)) and 0.0 < max_substep < math.inf):
            raise ParameterError(f"max_substep: must be a finite number > 0 s, got {max_substep!r}")
        self.params = params
        self.max_substep = float(max_substep)
        self._prm = params.as_array()
        # compile (numba) or load the cached machine code now, not in the first control cycle
        simplified_step(params.y_stop_min, 0.0, params.P_0, HOLD, self.max_substep, 1, self._prm)

    @classmethod
    def from_plant_table(cls, plant: Mapping[str, Any], source: str = "<problem>") -> "ClutchPredictor":
        """From the ``[plant]`` table of a problem file (missing keys: defaults).

        Validated as :meth:`ClutchParams.from_toml` validates the table: unknown
        keys, wrong types and physically invalid values raise
        :class:`~plant_emulator.errors.ParameterError` naming ``source``, the table and the key.
        """
        return cls(ClutchParams.from_table(Table(plant, "plant", source, error=ParameterError)))

    @property
    def valve_delay(self) -> float:
        """The valve switching delay [s] (``[plant] valve_delay``): how far to predict."""
        return self.params.valve_delay

    def substeps(self, duration: float) -> int:
        """Sub-steps of a prediction over ``duration`` s: each at most ``max_substep``."""
        return max(1, math.ceil(duration / self.max_substep - 1e-9))

    def predict(self, y: float, v: float, p_a: float, u: int,
                duration: float) -> tuple[float, float, float]:
        """``(y, v, p_A)`` after ``duration`` s with valve state ``u`` (VENT/HOLD/FILL).

        Exactly ``simplified_step(y, v, p_a, u, duration, substeps(duration), prm)``;
        ``duration <= 0`` (or NaN) returns the input unchanged.

        :raises ValueError: if ``duration`` is +inf.
        """
        if not duration > 0.0:
            return float(y), float(v), float(p_a)
        if duration == math.inf:
            raise ValueError("predict: duration must be finite")
        y1, v1, p1 = simplified_step(float(y), float(v), float(p_a), int(u), float(duration),
                                     self.substeps(duration), self._prm)
        return float(y1), float(v1), float(p1)

    def __repr__(self) -> str:
        return f"ClutchPredictor(valve_delay={self.valve_delay}, max_substep={self.max_substep})"
