"""The controller's view of the plant: latest valid frames, the extended state, modes.

- :class:`FrameStore` keeps, per message, the *latest valid* decoded frame and
  when it was received on the loop clock (older queued frames are replaced,
  never used).
- :class:`StateBuilder` makes x~ = [e, v, p_A, r] (with a reference preview,
  ``[problem] preview``: x~ = [e, v, p_A, r, dr], dr = r_N - r) with e = r - y saturated to
  +-e_sat (eq. (30)) and, for a controller with a domain, says whether x~ lies
  outside it by more than the configured margin (out of domain). A controller
  without a domain (``domain`` None: the online exact/MINLP solvers, the relay)
  is never out of domain.
- :class:`PreviewInput` gives r_N, the reference at the horizon's end, for a problem
  with preview: ``ReferenceAhead`` of the latest valid ``ClutchPreview``, or r itself
  (the constant-reference behaviour, counted, fault bit PREVIEW_FALLBACK) when that
  frame is missing, stale, implausible or of another ``PreviewHorizon``.
- :func:`resolve` turns a :class:`~runtime.controllers.Decision` into the
  valve command, mode and fault bits, applying the configured actions for
  out-of-domain states (``CLAMP``: the controller's own move at the clamped
  state, Mode RUN, fault bit OUT_OF_DOMAIN; or a valve state with Mode
  OUT_OF_DOMAIN) and infeasible decisions. Outside [y_min, y_max] the loop
  then applies the constraint recovery (:mod:`runtime.recovery`: VENT above
  y_max, FILL below y_min, never FILL above y_max).
- :class:`DecisionPipeline` is **the valve decision, in one place and in order**:
  the controller's decision, :func:`resolve`, the settling cycles after a start or
  a failsafe period, then the constraint recovery (:class:`runtime.recovery.Recovery`).
  The loop asks it once per cycle (:meth:`DecisionPipeline.decide`, or
  :meth:`DecisionPipeline.fail_safe` when there is no usable state).
- modes (:class:`runtime.contract.Mode`) and fault bits (``dbc.codec.Fault``)
  come from the DBC, so names and numbers are the contract's.
"""
from __future__ import annotations

import collections
import logging
import math
from typing import TYPE_CHECKING, Any, Optional, Sequence
from dataclasses import dataclass

import dbc
from dbc.codec import DecodedFrame, Fault

from .contract import PREVIEW, REFERENCE, TRAJECTORY_MESSAGE, Mode, valve_levels
from .controllers import Controller, Decision
from .recovery import Recovery

if TYPE_CHECKING:
    from .config import RuntimeConfig

__all__ = ["FrameStore", "StateBuilder", "Actions", "resolve", "action_value", "ACTION_LEAF", "ACTION_CLAMP",
           "DecisionPipeline", "ValveChoice",
           "PreviewInput", "TrajectoryInput", "PREVIEW_FALLBACKS"]

log = logging.getLogger(__name__)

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

    def build(self, y: float, v: float, p_a: float, r: float,
              r_n: Optional[float | Sequence[float]] = None) -> tuple[list[float], bool]:
        """(x~, out_of_domain); x~ = [e, v, p_A, r], plus dr = r_N - r when ``r_n`` is given, or
        dr_k = r_k - r for each entry of a sequence ``r_n`` (each checked where the domain has an
        entry for it); out_of_domain is always False without a domain."""
        e = r - y
        es = self.e_sat
        if e > es:
            e = es
        elif e < -es:
            e = -es
        xt = [e, v, p_a, r]
        olo, ohi = self.outer_lo, self.outer_hi
        if r_n is not None:
            outside = False
            for k, r_k in enumerate((r_n,) if isinstance(r_n, (int, float)) else r_n, 4):
                dr = r_k - r
                xt.append(dr)
                outside = outside or (olo is not None and len(olo) > k and not olo[k] <= dr <= ohi[k])
            if outside:
                return xt, True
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


#: Why a cycle of a problem with preview used r_N = r: no ClutchPreview yet, the latest one
#: older than its timeout, its ReferenceAhead outside the reference range, its PreviewHorizon
#: not the problem's N x Ts.
PREVIEW_FALLBACKS = ("missing", "stale", "implausible", "horizon")


class PreviewInput:
    """r_N of a problem with preview: ``ReferenceAhead`` of the latest valid ``ClutchPreview``
    (E2E checked by the codec), or r (the constant reference over the horizon) when it is
    missing, stale, implausible or of another horizon (:data:`PREVIEW_FALLBACKS`).

    :param horizon: the problem's preview horizon N x Ts [s].
    :param missed: consecutive preview frames that may be missing (``[watchdog] ClutchPreview``):
        the frame is stale when older than ``(missed + grace) x cycle_time`` (as every message).
    :param grace: ``[loop] trigger_grace`` [fraction of a cycle].
    :raises dbc.ContractError: the DBC lacks ``ClutchPreview`` or its cycle time.
    """

    #: the message the preview comes in, and its signals: the values and the horizon (or step)
    message, values, spacing = PREVIEW, ("ReferenceAhead",), "PreviewHorizon"

    def __init__(self, horizon: float, missed: int, grace: float) -> None:
        self.horizon = float(horizon)
        #: what :attr:`spacing` must say (the horizon; a trajectory's step)
        self.expected = self.horizon
        self.limit = (int(missed) + float(grace)) * dbc.cycle_time(self.message) + 1e-9
        msg = dbc.message(self.message)
        ref = msg.get_signal_by_name(self.values[0])
        self.r_lo, self.r_hi = float(ref.minimum), float(ref.maximum)
        #: half the resolution of the spacing signal: a value further off is another horizon
        self.tolerance = 0.5 * float(msg.get_signal_by_name(self.spacing).scale)
        #: fallback cycles by reason, and cycles with a previewed r_N
        self.fallbacks: collections.Counter[str] = collections.Counter()
        self.previewed = 0
        self._last: Optional[str] = "start"

    @property
    def fallback_cycles(self) -> int:
        """Cycles that used r_N = r."""
        return sum(self.fallbacks.values())

    def value(self, store: FrameStore, now: float, r: float) -> tuple[Any, bool]:
        """(r_N, fell back) at loop time ``now`` for the cycle's reference ``r`` [m] (a trajectory:
        the tuple r_1..r_N)."""
        frame = store.get(self.message)
        reason = self._reason(frame, store.age(self.message, now))
        if reason != self._last:
            self._transition(reason)
        if reason is None:
            self.previewed += 1
            return self._read(frame), False
        self.fallbacks[reason] += 1
        return self._read(None, r), True

    def _read(self, frame: Optional[DecodedFrame], r: float = math.nan) -> Any:
        """The preview's value(s) of ``frame``; without one, the constant reference r."""
        return r if frame is None else frame.signals[self.values[0]]

    def _reason(self, frame: Optional[DecodedFrame], age: float) -> Optional[str]:
        """Why the latest preview is not used (None: it is)."""
        if frame is None:
            return "missing"
        if age > self.limit:
            return "stale"
        if not all(math.isfinite(frame.signals[n]) and self.r_lo <= frame.signals[n] <= self.r_hi
                   for n in self.values):
            return "implausible"
        if abs(frame.signals[self.spacing] - self.expected) > self.tolerance:
            return "horizon"
        return None

    def _transition(self, reason: Optional[str]) -> None:
        if reason is None:
            log.info("%s used (%d value(s), %s %.3f s)", self.message, len(self.values), self.spacing,
                     self.expected)
        else:
            log.warning("%s not usable (%s): the constant reference, fault bit PREVIEW_FALLBACK",
                        self.message, reason)
        self._last = reason

    def summary(self) -> dict[str, Any]:
        """Previewed and fallback cycles (by reason), the horizon and the timeout (JSON-able)."""
        return {"horizon_s": self.horizon, "timeout_s": self.limit, "previewed_cycles": self.previewed,
                "fallback_cycles": self.fallback_cycles,
                "fallbacks": {k: int(self.fallbacks[k]) for k in PREVIEW_FALLBACKS}}


class TrajectoryInput(PreviewInput):
    """r_1..r_N of a problem with a trajectory preview: ``Reference1..N`` of the latest valid
    ``ClutchTrajectory`` (E2E checked by the codec), or r at every instant when it is missing,
    stale, implausible (a value outside the Reference signals' range) or of another
    ``TrajectoryStep`` (:data:`PREVIEW_FALLBACKS`: ``horizon``).

    :param ts: the problem's sampling time (the step the trajectory must have) [s].
    :param points: N, the instants the problem previews (at most the message's 10).
    :param missed: as :class:`PreviewInput` (``[watchdog] ClutchTrajectory``).
    :raises dbc.ContractError: the DBC lacks ``ClutchTrajectory``.
    :raises ValueError: N larger than the message carries.
    """

    message, spacing = TRAJECTORY_MESSAGE, "TrajectoryStep"

    def __init__(self, ts: float, points: int, missed: int, grace: float) -> None:
        carried = sum(1 for s in dbc.message(TRAJECTORY_MESSAGE).signals if s.name.startswith("Reference"))
        if not 1 <= int(points) <= carried:
            raise ValueError(f"{TRAJECTORY_MESSAGE} carries {carried} instants, the problem previews {points}")
        self.values = tuple(f"Reference{k}" for k in range(1, int(points) + 1))
        super().__init__(float(ts) * int(points), missed, grace)
        self.expected = float(ts)

    def _read(self, frame: Optional[DecodedFrame], r: float = math.nan) -> tuple[float, ...]:
        return (r,) * len(self.values) if frame is None else tuple(frame.signals[n] for n in self.values)


def action_value(name: str) -> int:
    """Valve value of a configured action name, :data:`ACTION_LEAF` or :data:`ACTION_CLAMP`."""
    key = name.upper()
    if key == "LEAF":
        return ACTION_LEAF
    if key == "CLAMP":
        return ACTION_CLAMP
    return valve_levels()[key]


def resolve(decision, out_of_domain: bool, ood_action: int, infeasible_action: int,
            hold: int, no_move: int = 0) -> tuple[int, int, int]:
    """(valve command, mode, fault bits) for a decision of a healthy cycle.

    Out of domain with a valve action: that valve, Mode OUT_OF_DOMAIN. Out of
    domain with :data:`ACTION_CLAMP` (or the older :data:`ACTION_LEAF`): the
    decision is used as if in the domain (it was taken at the clamped state) and
    only the fault bit OUT_OF_DOMAIN is added. Then an infeasible decision gets
    the infeasible action (Mode INFEASIBLE), a feasible one its move (Mode RUN);
    ``hold`` replaces a move that is the tree's ``no_move`` marker.
    """
    faults = 0
    if out_of_domain:
        if ood_action not in (ACTION_CLAMP, ACTION_LEAF):
            return ood_action, Mode.OUT_OF_DOMAIN, _F_OOD
        faults = _F_OOD
    if not decision.feasible:
        u = decision.u if infeasible_action == ACTION_LEAF else infeasible_action
        if u == no_move:
            u = hold
        return u, Mode.INFEASIBLE, _F_INFEASIBLE | faults
    u = decision.u
    if u == no_move:
        u = hold
    return u, Mode.RUN, faults


@dataclass(frozen=True)
class Actions:
    """The levels the decision pipeline applies besides the controller's moves: without a usable
    state (``failsafe``), for a move that is the tree's ``no_move`` marker and instead of
    ``below_y_min`` above y_max (``hold``), out of the domain and for an infeasible decision (a
    level, :data:`ACTION_CLAMP` or :data:`ACTION_LEAF`), and the recovery's levels."""

    failsafe: int
    hold: int
    out_of_domain: int
    infeasible: int
    above_y_max: int
    below_y_min: int
    no_move: int = 0

    @classmethod
    def from_config(cls, config: "RuntimeConfig") -> "Actions":
        """The clutch's: ``[failsafe] valve``, HOLD, ``[controller] out_of_domain`` and
        ``infeasible``, VENT above y_max and FILL below y_min."""
        return cls(config.failsafe_valve, action_value("HOLD"), action_value(config.controller.out_of_domain),
                   action_value(config.controller.infeasible), action_value("VENT"), action_value("FILL"))


#: ``(decision, valve command, mode, fault bits)`` of one cycle's valve decision.
ValveChoice = tuple[Decision, int, int, int]


class DecisionPipeline:
    """The valve decision of a cycle with a usable state, in this order (the one place):

    1. **decide**: ``controller.decide(x~)`` (the controller is reset first when control
       resumes after a failsafe period); a controller that raises gives the failsafe valve,
       Mode FAILSAFE, and the settling starts again (steps 2-4 are skipped);
    2. **resolve**: the configured out-of-domain / infeasible actions (:func:`resolve`);
    3. **settle**: for ``[failsafe] resume_cycles`` cycles after a start or a failsafe
       period the move is not applied: the failsafe valve, Mode INIT before control ever
       ran, FAILSAFE after;
    4. **recover**: the constraint recovery on the *measured* y (:class:`runtime.recovery.Recovery`),
       also in the settling cycles.

    :param controller: the controller.
    :param config: ``[failsafe]``, ``[controller]`` actions and ``[recovery]``.
    :param problem: the problem config (the constraint set of the recovery: ``y_min``, ``y_max``).
    :param actions: the levels applied besides the controller's moves (default: the clutch's,
        :meth:`Actions.from_config`).
    """

    def __init__(self, controller: Controller, config: "RuntimeConfig", problem: Any,
                 actions: Optional["Actions"] = None) -> None:
        a = actions if actions is not None else Actions.from_config(config)
        self.controller = controller
        self.failsafe_valve = a.failsafe
        self.resume_cycles = config.failsafe.resume_cycles
        self.hold = a.hold
        self.no_move = a.no_move
        self.ood_action = a.out_of_domain
        self.infeasible_action = a.infeasible
        self.recovery = Recovery(config.recovery, problem.y_min, problem.y_max, above=a.above_y_max,
                                 below=a.below_y_min, instead_of_below=a.hold)
        #: settling cycles left before the controller's move is applied
        self.resume = self.resume_cycles
        #: in a failsafe period (or before the first applied move): reset the controller on resuming
        self.in_failsafe = True
        #: a controller move was ever applied (the failsafe mode is INIT before, FAILSAFE after)
        self.ever_ran = False
        self.controller_errors = 0
        self.last_decision: Optional[Decision] = None

    def decide(self, xt: list[float], out_of_domain: bool, y_measured: float) -> ValveChoice:
        """Steps 1-4 for x~ ``xt`` (``out_of_domain`` from the state builder) and the measured
        position ``y_measured`` [m] (NaN: none this cycle, e.g. coasting)."""
        choice = self._ask_controller(xt, out_of_domain)
        d, u, mode, faults = choice if choice is not None else self._controller_failed()
        self.last_decision = d
        if self.resume > 0:    # 3. settling after a failsafe period: the move is not applied yet
            self.resume -= 1
            u = self.failsafe_valve
            mode = Mode.FAILSAFE if self.ever_ran else Mode.INIT
        else:
            self.in_failsafe = False
            self.ever_ran = True
        if choice is not None:   # 4. the recovery (not after a controller error)
            boundary = getattr(d, "boundary", False)   # a plug-in's decision may not have the field
            u, mode, bits = self.recovery.apply(y_measured, u, mode, 0,
                                                out_of_domain or not d.feasible or boundary)
            faults |= bits
        return d, u, mode, faults

    def _ask_controller(self, xt: list[float], out_of_domain: bool) -> Optional[ValveChoice]:
        """Steps 1-2; None: the controller raised."""
        try:
            if self.in_failsafe and self.resume == self.resume_cycles:
                self.controller.reset()
            d = self.controller.decide(xt)
            u, mode, faults = resolve(d, out_of_domain, self.ood_action, self.infeasible_action, self.hold,
                                      self.no_move)
            return d, u, mode, faults
        except Exception as exc:  # a controller bug must not stop the valve commands
            n = self.controller_errors = self.controller_errors + 1
            if n == 1 or n % 1000 == 0:
                log.error("controller %s failed (%d so far): %r; failsafe valve", self.controller.name, n, exc)
            return None

    def _controller_failed(self) -> ValveChoice:
        """The failsafe valve; settle, and reset the controller, as after any failsafe period."""
        self.in_failsafe = True
        self.resume = self.resume_cycles + 1   # (+1: decide counts this cycle down already)
        return Decision(self.failsafe_valve, -1, 0, False, False), self.failsafe_valve, Mode.FAILSAFE, 0

    def fail_safe(self) -> tuple[int, int, bool]:
        """No usable state: (failsafe valve, mode, whether this starts a failsafe period); control
        resumes after the settling cycles."""
        starts = not self.in_failsafe
        self.in_failsafe = True
        self.resume = self.resume_cycles
        return self.failsafe_valve, (Mode.FAILSAFE if self.ever_ran else Mode.INIT), starts

    def settle_again(self) -> None:
        """The state was reset (the estimator): settle again before the next move, controller reset."""
        self.resume = max(self.resume, self.resume_cycles)
        self.in_failsafe = True
