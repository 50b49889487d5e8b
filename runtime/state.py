"""The controller's view of the plant: latest valid frames, the extended state, modes.

- :class:`FrameStore` keeps, per message, the *latest valid* decoded frame and
  when it was received on the loop clock (older queued frames are replaced,
  never used).
- :class:`StateBuilder` makes x~ = [e, v, p_A, r] with e = r - y saturated to
  +-e_sat (eq. (30)) and, for a controller with a domain, says whether x~ lies
  outside it by more than the configured margin (out of domain). A controller
  without a domain (``domain`` None: the online exact/MINLP solvers, the relay)
  is never out of domain.
- :func:`resolve` turns a :class:`~runtime.controllers.Decision` into the
  valve command, mode and fault bits, applying the configured actions for
  out-of-domain states (``CLAMP``: the controller's own move at the clamped
  state, Mode RUN, fault bit OUT_OF_DOMAIN; or a valve state with Mode
  OUT_OF_DOMAIN) and infeasible decisions. Outside [y_min, y_max] the loop
  then applies the constraint recovery (:mod:`runtime.recovery`: VENT above
  y_max, FILL below y_min, never FILL above y_max).
- modes (:class:`runtime.contract.Mode`) and fault bits (``dbc.codec.Fault``)
  come from the DBC, so names and numbers are the contract's.
"""
from __future__ import annotations

import math
from typing import Optional, Sequence

from dbc.codec import DecodedFrame, Fault

from .contract import Mode, valve_levels

__all__ = ["FrameStore", "StateBuilder", "resolve", "action_value", "ACTION_LEAF", "ACTION_CLAMP"]

#: Action value meaning "apply the leaf's move anyway" (``[controller] infeasible = "LEAF"``).
ACTION_LEAF = -1
#: Action value meaning "the controller's move at the state clamped into its domain"
#: (``[controller] out_of_domain = "CLAMP"``).
ACTION_CLAMP = -2
_F_OOD = int(Fault.OUT_OF_DOMAIN)
_F_INFEASIBLE = int(Fault.INFEASIBLE_LEAF)


class FrameStore:
    """Latest valid frame per message, with its receive time on the loop clock."""

    __slots__ = ("frames", "rx_time", "updates")

    def __init__(self) -> None:
        self.frames: dict[str, DecodedFrame] = {}
        self.rx_time: dict[str, float] = {}
        #: count of accepted frames per message since start
        self.updates: dict[str, int] = {}

    def put(self, frame: DecodedFrame, now: float) -> None:
        """Keep ``frame`` as the latest of its message, received at loop time ``now``."""
        name = frame.name
        self.frames[name] = frame
        self.rx_time[name] = now
        self.updates[name] = self.updates.get(name, 0) + 1

    def get(self, name: str) -> Optional[DecodedFrame]:
        """The latest valid frame of ``name`` (None if none)."""
        return self.frames.get(name)

    def age(self, name: str, now: float) -> float:
        """Seconds since the latest valid frame of ``name`` (inf if none yet)."""
        t = self.rx_time.get(name)
        return math.inf if t is None else now - t

    def value(self, name: str, signal: str) -> float:
        """A signal of the latest valid frame of ``name``."""
        return self.frames[name].signals[signal]

    def drop(self, name: str) -> None:
        """Forget a message (after a timeout its last value must not be reused)."""
        self.frames.pop(name, None)
        self.rx_time.pop(name, None)


class StateBuilder:
    """x~ = [e, v, p_A, r] with the saturation (30) and the domain check.

    :param e_sat: error saturation [m] (``[problem] e_sat``).
    :param domain: (lo, hi) the controller is valid on (4 entries each), or None:
        the controller has no domain and a state is never out of domain.
    :param margin: fraction of each box width by which x~ may lie outside the
        domain and still count as inside (the controller clamps it).
    """

    def __init__(self, e_sat: float, domain: Optional[tuple[Sequence[float], Sequence[float]]],
                 margin: float) -> None:
        self.e_sat = float(e_sat)
        self.domain = domain
        if domain is None:
            self.lo = self.hi = self.outer_lo = self.outer_hi = None
            return
        lo, hi = domain
        self.lo = [float(v) for v in lo]
        self.hi = [float(v) for v in hi]
        widths = [h - low for low, h in zip(self.lo, self.hi)]
        self.outer_lo = [low - margin * w for low, w in zip(self.lo, widths)]
        self.outer_hi = [h + margin * w for h, w in zip(self.hi, widths)]

    def build(self, y: float, v: float, p_a: float, r: float) -> tuple[list[float], bool]:
        """(x~, out_of_domain); out_of_domain is always False without a domain."""
        e = r - y
        es = self.e_sat
        if e > es:
            e = es
        elif e < -es:
            e = -es
        xt = [e, v, p_a, r]
        olo, ohi = self.outer_lo, self.outer_hi
        if olo is None:
            return xt, False
        ood = not (olo[0] <= e <= ohi[0] and olo[1] <= v <= ohi[1]
                   and olo[2] <= p_a <= ohi[2] and olo[3] <= r <= ohi[3])
        return xt, ood

    def outside(self, xt: Sequence[float]) -> list[int]:
        """Indices of the entries of x~ outside the domain plus margin (for messages; [] without one)."""
        if self.outer_lo is None:
            return []
        return [i for i, v in enumerate(xt) if not self.outer_lo[i] <= v <= self.outer_hi[i]]


def action_value(name: str) -> int:
    """Valve value of a configured action name, :data:`ACTION_LEAF` or :data:`ACTION_CLAMP`."""
    key = name.upper()
    if key == "LEAF":
        return ACTION_LEAF
    if key == "CLAMP":
        return ACTION_CLAMP
    return valve_levels()[key]


def resolve(decision, out_of_domain: bool, ood_action: int, infeasible_action: int,
            hold: int) -> tuple[int, int, int]:
    """(valve command, mode, fault bits) for a decision of a healthy cycle.

    Out of domain with a valve action: that valve, Mode OUT_OF_DOMAIN. Out of
    domain with :data:`ACTION_CLAMP` (or the older :data:`ACTION_LEAF`): the
    decision is used as if in the domain (it was taken at the clamped state) and
    only the fault bit OUT_OF_DOMAIN is added. Then an infeasible decision gets
    the infeasible action (Mode INFEASIBLE), a feasible one its move (Mode RUN).
    """
    faults = 0
    if out_of_domain:
        if ood_action not in (ACTION_CLAMP, ACTION_LEAF):
            return ood_action, Mode.OUT_OF_DOMAIN, _F_OOD
        faults = _F_OOD
    if not decision.feasible:
        u = decision.u if infeasible_action == ACTION_LEAF else infeasible_action
        if u == 0:
            u = hold
        return u, Mode.INFEASIBLE, _F_INFEASIBLE | faults
    u = decision.u
    if u == 0:
        u = hold
    return u, Mode.RUN, faults
