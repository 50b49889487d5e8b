"""The controller's view of the plant: latest valid frames, the extended state, modes.

- :class:`FrameStore` keeps, per message, the *latest valid* decoded frame and
  when it was received on the loop clock (older queued frames are replaced,
  never used).
- :class:`StateBuilder` makes x~ = [e, v, p_A, r] with e = r - y saturated to
  +-e_sat (eq. (30)) and says whether x~ lies outside the controller's box by
  more than the configured margin (OUT_OF_DOMAIN).
- :func:`resolve` turns a :class:`~runtime.controllers.Decision` into the
  valve command, mode and fault bits, applying the configured actions for
  out-of-domain states and infeasible leaves.
- modes (:class:`runtime.contract.Mode`) and fault bits (``dbc.codec.Fault``)
  come from the DBC, so names and numbers are the contract's.
"""
from __future__ import annotations

import math
from typing import Optional, Sequence

from dbc.codec import DecodedFrame, Fault

from .contract import Mode, valve_levels

__all__ = ["FrameStore", "StateBuilder", "resolve", "action_value", "ACTION_LEAF"]

#: Action value meaning "apply the leaf's move anyway".
ACTION_LEAF = -1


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
    :param box: (lo, hi) the controller is valid on (4 entries each).
    :param margin: fraction of each box width by which x~ may lie outside the
        box and still be controlled (it is clamped by the controller).
    """

    def __init__(self, e_sat: float, box: tuple[Sequence[float], Sequence[float]], margin: float) -> None:
        self.e_sat = float(e_sat)
        lo, hi = box
        self.lo = [float(v) for v in lo]
        self.hi = [float(v) for v in hi]
        widths = [h - low for low, h in zip(self.lo, self.hi)]
        self.outer_lo = [low - margin * w for low, w in zip(self.lo, widths)]
        self.outer_hi = [h + margin * w for h, w in zip(self.hi, widths)]

    def build(self, y: float, v: float, p_a: float, r: float) -> tuple[list[float], bool]:
        """(x~, out_of_domain)."""
        e = r - y
        es = self.e_sat
        if e > es:
            e = es
        elif e < -es:
            e = -es
        xt = [e, v, p_a, r]
        olo, ohi = self.outer_lo, self.outer_hi
        ood = not (olo[0] <= e <= ohi[0] and olo[1] <= v <= ohi[1]
                   and olo[2] <= p_a <= ohi[2] and olo[3] <= r <= ohi[3])
        return xt, ood

    def outside(self, xt: Sequence[float]) -> list[int]:
        """Indices of the entries of x~ outside the box plus margin (for messages)."""
        return [i for i, v in enumerate(xt) if not self.outer_lo[i] <= v <= self.outer_hi[i]]


def action_value(name: str) -> int:
    """Valve value of a configured action name, or :data:`ACTION_LEAF`."""
    if name.upper() == "LEAF":
        return ACTION_LEAF
    return valve_levels()[name.upper()]


def resolve(decision, out_of_domain: bool, ood_action: int, infeasible_action: int,
            hold: int) -> tuple[int, int, int]:
    """(valve command, mode, fault bits) for a decision of a healthy cycle."""
    if out_of_domain:
        u = decision.u if ood_action == ACTION_LEAF else ood_action
        if u == 0:
            u = hold
        return u, Mode.OUT_OF_DOMAIN, int(Fault.OUT_OF_DOMAIN)
    if not decision.feasible:
        u = decision.u if infeasible_action == ACTION_LEAF else infeasible_action
        if u == 0:
            u = hold
        return u, Mode.INFEASIBLE, int(Fault.INFEASIBLE_LEAF)
    return decision.u, Mode.RUN, 0
