"""Constraint recovery: a state outside the feasible set is driven back into it.

The tree's infeasible leaves (and an online solver without a solution) say
"no move keeps y in [y_min, y_max] over the horizon"; the configured
``[controller] infeasible`` action (default HOLD) is right *inside* the limits
but wrong *outside* them: on the clutch, HOLD above y_max keeps the air in
chamber A and the piston stays above the limit (a 22 mm hold sat at 26 mm for
seconds with HOLD, issue 9). The recovery rule (``[recovery]``) replaces the
action by a valve state that is safe by construction:

===========================================  ===================================
measured y                                   valve command
===========================================  ===================================
decision infeasible, from a boundary leaf    **VENT**: the exhaust can only lower
or state off-domain, and y > y_max + margin  p_A, so the force balance moves the
                                             piston down (the spring pushes back)
decision infeasible, from a boundary leaf    **FILL**: the supply can only raise
or state off-domain, and y < y_min - margin  p_A, the piston moves up
any decision with FILL while y > y_max       HOLD (FILL is never sent above y_max)
otherwise                                    the decision / configured action
===========================================  ===================================

A boundary leaf of the tree (:data:`runtime.tree.LEAF_BOUNDARY`) has a move
checked only at its points where the problem is feasible; outside [y_min, y_max]
the state is not one of them, so the rule takes over as for an infeasible leaf.

The rule reads only the *measured* position (never the predicted state or the
velocity estimate), so it holds whatever the estimator does. ``margin``
(default 30 um, 6 x the position noise) keeps sensor noise at a limit (the
released end stop is y_min = 0) from switching it. A recovery cycle is
visible on the bus: Mode INFEASIBLE (infeasible decision) or OUT_OF_DOMAIN
(otherwise), never RUN, with the fault bits CONSTRAINT_RECOVERY (bit 11: the
rule overrode the valve command, any of the three rows above) and
OUT_OF_DOMAIN (y is outside the constraint set), and counted
(:attr:`Recovery.cycles`). It applies to every
cycle with a usable, plausible measurement, also to the settling cycles after
a start or a failsafe period (they need the estimator to settle, the rule does
not; it replaces the failsafe valve there too): not to failsafe cycles
(no usable measurement) or after a controller error.
"""
from __future__ import annotations

from typing import Optional

from dbc.codec import Fault

from .config import RecoverySettings
from .contract import Mode, Valve

__all__ = ["Recovery"]

_VENT, _HOLD, _FILL = int(Valve.VENT), int(Valve.HOLD), int(Valve.FILL)
_F_OOD = int(Fault.OUT_OF_DOMAIN)
_F_RECOVERY = int(Fault.CONSTRAINT_RECOVERY)


class Recovery:
    """The recovery rule of the module docstring.

    :param settings: ``[recovery]`` (``enabled``, ``margin``).
    :param y_min, y_max: the output constraint set (``[problem] y_min``, ``y_max``).
    :param above, below, instead_of_below: the levels of the table for another system than the
        clutch (its contract's ``[recovery]``): applied above y_max (VENT), below y_min (FILL),
        and sent instead of ``below`` above y_max (HOLD).
    """

    def __init__(self, settings: Optional[RecoverySettings], y_min: float, y_max: float, *,
                 above: int = _VENT, below: int = _FILL, instead_of_below: int = _HOLD) -> None:
        settings = settings if settings is not None else RecoverySettings()
        self.enabled = bool(settings.enabled)
        self.y_min, self.y_max = float(y_min), float(y_max)
        self.above, self.below, self.instead_of_below = int(above), int(below), int(instead_of_below)
        self.margin = float(settings.margin)
        #: cycles in which the rule set the valve command, in all and per kind: VENT above y_max,
        #: FILL below y_min, HOLD instead of a FILL above y_max
        self.cycles = 0
        self.vent_cycles = 0
        self.fill_cycles = 0
        self.no_fill_cycles = 0

    def apply(self, y: float, u: int, mode: int, faults: int, off_nominal: bool) -> tuple[int, int, int]:
        """(valve, mode, fault bits) after the rule, for the measured ``y`` [m] and the resolved
        ``u``, ``mode``, ``faults`` of a decision; ``off_nominal``: infeasible, from a boundary leaf
        or off-domain."""
        if not self.enabled or not y == y:      # NaN: nothing to recover from (no state)
            return u, mode, faults
        if y > self.y_max:
            if off_nominal and y > self.y_max + self.margin:
                self.vent_cycles += 1
                return self._recover(self.above, mode, faults)
            if u == self.below:
                self.no_fill_cycles += 1
                return self._recover(self.instead_of_below, mode, faults)
            return u, mode, faults
        if off_nominal and y < self.y_min - self.margin:
            self.fill_cycles += 1
            return self._recover(self.below, mode, faults)
        return u, mode, faults

    def _recover(self, u: int, mode: int, faults: int) -> tuple[int, int, int]:
        self.cycles += 1
        mode = Mode.INFEASIBLE if mode == Mode.INFEASIBLE else Mode.OUT_OF_DOMAIN
        return u, mode, faults | _F_OOD | _F_RECOVERY

    def summary(self) -> dict[str, int]:
        """Counters (JSON-able)."""
        return {"cycles": self.cycles, "vent_cycles": self.vent_cycles, "fill_cycles": self.fill_cycles,
                "no_fill_cycles": self.no_fill_cycles}
