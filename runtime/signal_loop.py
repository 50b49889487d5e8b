"""The control loop of any problem, driven by its CAN contract table (:mod:`dbc.contract`).

:class:`SignalLoop` runs the schedule of :class:`runtime.schedule.TriggeredLoop` (a cycle per
frame of the contract's ``trigger`` message, deadline watchdog, lockstep ``service`` or real-time
``run``) over the user's DBC. One cycle:

1. **read inputs**: the freshness of every ``[receive]`` message (``timeout`` frames of its cycle
   time may be missed; stale: failsafe), the codec's rejections (CRC, AliveCounter, range: fault
   bits), the E2E sequence of every received stream (REPEATED / WRONG_SEQUENCE / SYNC: failsafe in
   that cycle), the ``[plausibility]`` range of every listed signal (outside: failsafe,
   SENSOR_IMPLAUSIBLE, or REFERENCE_IMPLAUSIBLE for the reference);
2. **build x~** from the ``[parameters]`` sources, in the problem's order: a signal's value, the
   reference minus a signal (``error``), a signal's rate (``derivative``:
   :class:`runtime.derivative.DerivativeFilter`, updated with every new trigger sample), the
   reference, or a user hook (``module:function`` called as ``function(values, t)`` with
   ``values`` = ``{"Msg.Sig": latest value}``; a class is instantiated once and its instances
   called); outside the controller's box: OUT_OF_DOMAIN;
3. **decide**: the decision pipeline of the clutch's loop (:class:`runtime.state.DecisionPipeline`:
   the controller, out-of-domain and infeasible actions, settling, the recovery of the contract's
   ``[recovery]`` levels on the measured ``[output]`` signal outside [y_min, y_max]);
4. **actuate**: the ``[command]`` frame (the raw value of the level), then the ``[status]`` frame
   (Mode and fault bits mapped by name to the DBC's value table and ``bitN NAME`` list; a timeout
   of any message is ``MESSAGE_TIMEOUT`` where the DBC has no per-message bit);
5. **record**: the bus log and a cycle row (:func:`columns`).

The problem's facts come from the tree's header (``Ts``, ``y_min``, ``y_max``, levels, names and
units of x~), checked against the contract (:meth:`dbc.contract.Contract.check_problem`) before the
loop starts. Everything the clutch's loop adds on top (pressure-model Kalman filter, valve-delay
prediction, model plausibility, reference preview) is clutch physics and stays in
:class:`runtime.loop.ControlLoop`.
"""
from __future__ import annotations

import importlib
import logging
import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Optional

import can

from dbc.codec import DecodedFrame, Fault, FrameDecoder, FrameEncoder, FrameError
from dbc.contract import Contract, Parameter, Plausible, SignalRef
from qempc.logsinks import FrameSink

from .config import RuntimeConfig
from .contract import Mode
from .controllers import Controller
from .derivative import DerivativeFilter
from .errors import RuntimeConfigError
from .schedule import ScheduleCounters, TriggeredLoop
from .sender import CommandLink, Sender
from .state import ACTION_CLAMP, Actions, DecisionPipeline, FrameStore
from .stats import RunningStats
from .tree import TreeArtifact
from .watchdog import E2EWatch, MessageWatchdog, RejectionWatch

__all__ = ["SignalLoop", "SignalCounters", "ProblemFacts", "columns", "INTEGER_COLUMNS", "problem_facts",
           "contract_link"]

log = logging.getLogger(__name__)

_NAN = math.nan
_F_SENSOR_TIMEOUT = int(Fault.POSITION_TIMEOUT)
_F_REF_TIMEOUT = int(Fault.REFERENCE_TIMEOUT)
_TIMEOUT_BITS = _F_SENSOR_TIMEOUT | _F_REF_TIMEOUT
_F_COUNTER = int(Fault.COUNTER_ERROR)
_F_IMPLAUSIBLE = int(Fault.SENSOR_IMPLAUSIBLE)
_F_REF_IMPLAUSIBLE = int(Fault.REFERENCE_IMPLAUSIBLE)
_F_SEND = int(Fault.SEND_ERROR)
_F_MISS = int(Fault.DEADLINE_MISS)
_F_LOG = int(Fault.LOG_WRITE_ERROR)
#: runtime fault names a DBC may list under one name of its own
_ALIASES = {"POSITION_TIMEOUT": "MESSAGE_TIMEOUT", "PRESSURE_TIMEOUT": "MESSAGE_TIMEOUT",
            "REFERENCE_TIMEOUT": "MESSAGE_TIMEOUT"}


@dataclass(frozen=True)
class ProblemFacts:
    """What the loop needs of the problem, from the tree's header."""

    name: str
    ts: float
    y_min: float
    y_max: float
    levels: tuple[int, ...]
    no_move: int
    param_names: tuple[str, ...]
    param_units: tuple[str, ...]


def problem_facts(tree: TreeArtifact) -> ProblemFacts:
    """The problem of a tree: its name (``[problem] name``, or the module of ``model``), Ts, the
    output bounds, levels and x~.

    :raises RuntimeConfigError: if the header lacks Ts or the output bounds.
    """
    table = (tree.header.get("problem") or {}).get("problem") or {}
    name = table.get("name") or str(table.get("model", "")).split(":")[0]
    try:
        ts, y_min, y_max = float(table["Ts"]), float(table["y_min"]), float(table["y_max"])
    except (KeyError, TypeError, ValueError) as exc:
        raise RuntimeConfigError(f"the tree's problem header has no usable Ts, y_min, y_max: {exc}") from None
    return ProblemFacts(name, ts, y_min, y_max, tuple(tree.levels), tree.no_move,
                        tuple(tree.param_names), tuple(tree.param_units))


def columns(param_names: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """The cycle record's columns: x~ as ``x_<name>`` (the simulator's record's names) between the
    measured y, r and the decision.

    >>> columns(("e", "omega", "r"))[4:9]
    ('y', 'r', 'x_e', 'x_omega', 'x_r')
    """
    return ("cycle", "t", "wall", "trigger", "y", "r", *(f"x_{n}" for n in param_names), "leaf", "depth", "u", "clamped",
            "feasible", "mode", "faults", "compute_us", "latency_ms", "period_ms", "deadline_miss", "lost")


#: columns written as integers
INTEGER_COLUMNS = ("cycle", "trigger", "leaf", "depth", "u", "clamped", "feasible", "mode", "faults",
                   "deadline_miss", "lost")


def _status_mapper(contract: Contract) -> Optional[Callable[[int, int, int, float, int], dict]]:
    """The status message's signals from the runtime's mode and fault bits (by name)."""
    st = contract.status
    if st is None:
        return None
    modes = {int(m): st.modes[m.name] for m in Mode}
    bit_map = []
    for f in Fault:
        name = f.name if f.name in st.fault_bits else _ALIASES.get(f.name)
        if name in st.fault_bits:
            bit_map.append((int(f), 1 << st.fault_bits[name]))
    no_leaf = st.no_leaf

    def signals(mode: int, faults: int, leaf: int, compute: float, misses: int) -> dict:
        out: dict[str, Any] = {st.mode: modes.get(int(mode), modes[int(Mode.FAILSAFE)])}
        if st.faults is not None:
            value = 0
            for bit, dbc_bit in bit_map:     # several runtime faults may share one DBC bit
                if faults & bit:
                    value |= dbc_bit
            out[st.faults] = value
        if st.leaf is not None:
            out[st.leaf] = no_leaf if leaf < 0 else min(int(leaf), no_leaf - 1)
        return out

    return signals


def contract_link(contract: Contract) -> CommandLink:
    """The :class:`runtime.sender.CommandLink` of a contract: its command and status messages."""
    c = contract.command
    return CommandLink(c.message, c.signal, dict(c.levels),
                       contract.status.message if contract.status is not None else None,
                       _status_mapper(contract))


@dataclass
class SignalCounters(ScheduleCounters):
    """Counters of a run (all since start): :class:`runtime.schedule.ScheduleCounters` and these."""

    superseded_trigger_frames: int = 0
    lost_trigger_frames: int = 0
    #: cycles without a state because a user hook raised (also counted in ``controller_errors``)
    hook_errors: int = 0
    out_of_domain_cycles: int = 0


class SignalCheck:
    """One ``[plausibility]`` entry (:class:`dbc.contract.Plausible`) and what it remembers: the last
    plausible value and the input cycle it came in (``max_step``), the value of the latest new frame
    and how often it repeated (``frozen``). :meth:`passes` on every cycle that has inputs,
    :meth:`accept` on those whose every check passed."""

    __slots__ = ("ref", "key", "p", "bit", "good", "good_cycle", "last", "last_update", "same")

    def __init__(self, ref: SignalRef, p: Plausible, bit: int) -> None:
        self.ref, self.key, self.p, self.bit = ref, str(ref), p, bit
        self.good, self.good_cycle = _NAN, 0
        self.last, self.last_update, self.same = _NAN, 0, 0

    def passes(self, v: float, update: int, k: int) -> bool:
        """Whether value ``v`` (the message's ``update``-th frame) is plausible in input cycle ``k``."""
        p = self.p
        if not p.lo <= v <= p.hi:
            return False
        if p.max_step is not None and self.good == self.good and abs(v - self.good) > p.max_step * (k - self.good_cycle):
            return False
        return not (p.frozen is not None and update != self.last_update and v == self.last
                    and self.same + 2 >= p.frozen)

    def accept(self, v: float, update: int, k: int) -> None:
        """``v`` was used in input cycle ``k``."""
        self.good, self.good_cycle = v, k
        if update != self.last_update:
            self.same = self.same + 1 if v == self.last else 0
            self.last, self.last_update = v, update


def _load_hook(p: Parameter, source: str) -> Callable[[Mapping[str, float], float], float]:
    """The hook of a ``{ hook = "module:function" }`` parameter (a class: one instance)."""
    module, _, attr = str(p.hook).partition(":")
    try:
        target = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise RuntimeConfigError(f"{source}: [parameters] {p.name}: hook {p.hook!r} cannot be loaded: "
                                 f"{exc}") from None
    if isinstance(target, type):
        target = target()
    if not callable(target):
        raise RuntimeConfigError(f"{source}: [parameters] {p.name}: hook {p.hook!r} is not callable")
    return target


class SignalLoop(TriggeredLoop):
    """The contract-driven control loop (see the module docstring).

    :param bus: any python-can bus (not owned).
    :param controller: the controller (e.g. :class:`runtime.controllers.ExplicitController`).
    :param contract: the loaded contract table.
    :param problem: the problem's facts (:func:`problem_facts` of the tree).
    :param config: runtime settings (``[loop]``, ``[send]``, ``[failsafe] resume_cycles``,
        ``[recovery]``, ``[controller] out_of_domain``, ``[rt]``); the clutch-only sections are not used.
    :param cycle_log: optional sink of the cycle rows (a :class:`runtime.cyclelog.CycleLog` of
        :func:`columns`); ``bus_log``: optional sink of every frame (as :class:`runtime.loop.ControlLoop`).
    :param keys: SecOC keys for the contract's authenticated messages (None: classical frames).
    :raises dbc.errors.ContractTableError: if the contract does not serve the problem.
    :raises RuntimeConfigError: for a hook that cannot be loaded.
    """

    def __init__(self, bus: can.BusABC, controller: Controller, contract: Contract, problem: ProblemFacts,
                 config: Optional[RuntimeConfig] = None, *, cycle_log: Optional[Any] = None,
                 bus_log: Optional[FrameSink | can.Listener] = None, clock: Callable[[], float] = time.monotonic,
                 keys: Any = None, deadline_check: bool = True) -> None:
        contract.check_problem(problem.name, problem.param_names, problem.param_units, problem.levels)
        self.bus = bus
        self.controller = controller
        self.contract = contract
        self.problem = problem
        self.config = cfg = config if config is not None else RuntimeConfig()
        self.clock = clock
        self.ts = problem.ts
        self.deadline_check = bool(deadline_check)
        self.reaction_deadline = cfg.loop.reaction_deadline
        self._init_schedule(cycle_log, bus_log)
        self.counters = SignalCounters()
        self.failsafe_valve = contract.command.failsafe
        self.encoder = FrameEncoder(contract.db, keys=keys)
        self.decoder = FrameDecoder(contract.db, keys=keys)
        self._build_supervision(cfg)
        self.compute_us = RunningStats()
        self.latency_ms = RunningStats()
        self.jitter_ms = RunningStats()
        self.mode = int(Mode.INIT)
        self.faults = 0
        self._t0: Optional[float] = None
        self._last_cycle_t: Optional[float] = None
        self._steps = 0
        self._lost = 0
        self._trigger_stamp = _NAN

    def _build_supervision(self, cfg: RuntimeConfig) -> None:
        c = self.contract
        self.sender = Sender(self.bus, self.encoder, cfg.send, self.counters, self.failsafe_valve,
                             cfg.loop.status, log_tx=self._log_tx, link=contract_link(c))
        self.store = FrameStore()
        sensors = set(c.sensor_messages)
        self.watchdog = MessageWatchdog(
            {n: r.timeout for n, r in c.receive.items()}, cfg.loop.trigger_grace, self.decoder,
            cycle_times={n: r.cycle_time for n, r in c.receive.items()},
            bits={n: _F_SENSOR_TIMEOUT if n in sensors else _F_REF_TIMEOUT for n in c.receive})
        self.rejects = RejectionWatch(self.decoder)
        self.e2e = E2EWatch(self.decoder, tuple(c.receive), tuple(c.receive))
        self._sync_names = frozenset(n for n in sensors if n != c.trigger)
        self._pending_sync: set[str] = set()
        self.domain = self.controller.domain
        recovery = c.recovery
        actions = Actions(failsafe=c.command.failsafe, hold=c.command.failsafe, out_of_domain=ACTION_CLAMP,
                          infeasible=c.command.failsafe,
                          above_y_max=recovery.get("above_y_max", c.command.failsafe),
                          below_y_min=recovery.get("below_y_min", c.command.failsafe),
                          no_move=self.problem.no_move)
        self.decision = DecisionPipeline(self.controller, cfg, self.problem, actions)
        self.recovery = self.decision.recovery
        self.filters = {p.name: DerivativeFilter(self.ts, noise=p.noise, acceleration=p.acceleration)
                        for p in c.parameters if p.source == "derivative"}
        self.hooks = {p.name: _load_hook(p, str(c.path)) for p in c.parameters if p.source == "hook"}
        self._checks = [SignalCheck(ref, p, _F_REF_IMPLAUSIBLE if ref == c.reference else _F_IMPLAUSIBLE)
                        for ref, p in c.plausibility.items()]
        self._input_cycles = 0

    def _describe_start(self) -> str:
        return (f"{self.controller.describe()}, contract {self.contract.path}, Ts = {1e3 * self.ts:.1f} ms, "
                f"failsafe level {self.failsafe_valve}")

    # ------------------------------------------------------------------ receive
    def _handle(self, msg: can.Message, now: float) -> bool:
        self.counters.frames_received += 1
        self._log_rx(msg)
        if msg.is_error_frame:
            self.counters.error_frames += 1
            return False
        try:
            frame = self.decoder.decode(msg)
        except FrameError:
            return False
        if frame.name not in self.contract.receive:
            return False
        self.store.put(frame, now)
        return self._note(frame, msg, now)

    def _note(self, frame: DecodedFrame, msg: can.Message, now: float) -> bool:
        """Trigger and sync bookkeeping of a stored frame; True for a new trigger frame."""
        if frame.name == self.contract.trigger:
            if self._trigger_new:
                self.counters.superseded_trigger_frames += 1
            self._trigger_new = True
            self._steps += 1 + frame.lost
            self._lost += frame.lost
            self.counters.lost_trigger_frames += frame.lost
            self._trigger_stamp = msg.timestamp
            self._trigger_rx = now
            self._pending_sync = set(self._sync_names)
            self._synced = not self._pending_sync
            return True
        if frame.name in self._pending_sync:
            self._pending_sync.discard(frame.name)
            self._synced = not self._pending_sync
        return False

    # ------------------------------------------------------------------ the cycle
    def cycle(self, now: float, triggered: bool) -> tuple:
        """One control cycle at loop time ``now``; its record row (:func:`columns`)."""
        t_start = time.perf_counter()
        if self._t0 is None:
            self._t0 = now
        faults, values = self._read_inputs(now, triggered)
        steps, lost = self._steps, self._lost
        self._trigger_new = False
        self._steps = self._lost = 0
        xt = None if values is None else self._build_state(values, now, triggered, steps)
        if xt is None:
            u, mode, starts = self.decision.fail_safe()
            if starts:
                log.warning("failsafe: level %s (faults 0x%04X)", u, faults)
            for f in self.filters.values():
                f.reset()
            d = None
        else:
            ood = self._outside(xt)
            y = values[str(self.contract.output)] if triggered else _NAN
            d, u, mode, bits = self.decision.decide(xt, ood, y)
            faults |= bits
            self.counters.controller_errors = self.decision.controller_errors + self.counters.hook_errors
            self.counters.recovery_cycles = self.recovery.cycles
            self.counters.out_of_domain_cycles += int(ood)
        compute = time.perf_counter() - t_start
        faults, latency, miss = self._actuate(u, int(mode), faults, d, compute, triggered)
        return self._record(now, triggered, values, xt, d, u, int(mode), faults, compute, latency, miss, lost)

    def _read_inputs(self, now: float, triggered: bool) -> tuple[int, Optional[dict[str, float]]]:
        """Fault bits and the latest value of every received signal (None: no usable inputs)."""
        faults = self.watchdog.check(self.store, now) | self.rejects.check()
        k = self._input_cycles
        self._input_cycles += 1
        broken = self.e2e.check()
        if self.sender.take_failure():
            faults |= _F_SEND
        if self.log_fault():
            faults |= _F_LOG
        if broken:
            self.counters.sequence_failsafe_cycles += 1
            return faults | _F_COUNTER, None
        if faults & _TIMEOUT_BITS:
            return faults, None
        values = {f"{name}.{sig}": float(v) for name, frame in self.store.frames.items()
                  if name in self.contract.receive for sig, v in frame.signals.items()}
        updates = self.store.updates
        for check in self._checks:
            if not check.passes(values.get(check.key, _NAN), updates.get(check.ref.message, 0), k):
                self.counters.implausible_cycles += 1
                return faults | check.bit, None
        for check in self._checks:
            check.accept(values[check.key], updates[check.ref.message], k)
        return faults, values

    def _build_state(self, values: dict[str, float], now: float, triggered: bool, steps: int) -> Optional[list[float]]:
        """x~ from the parameter sources (None: a rate is not known yet, or a hook failed)."""
        r = values[str(self.contract.reference)]
        xt = []
        for p in self.contract.parameters:
            if p.source == "reference":
                xt.append(r)
            elif p.source == "signal":
                xt.append(values[str(p.signal)])
            elif p.source == "error":
                xt.append(r - values[str(p.signal)])
            elif p.source == "derivative":
                f = self.filters[p.name]
                if triggered:
                    f.update(values[str(p.signal)], steps)
                if not f.valid:
                    return None
                xt.append(f.v)
            else:
                xt.append(self._call_hook(p.name, values, now))
        return None if any(x != x for x in xt) else xt

    def _call_hook(self, name: str, values: Mapping[str, float], now: float) -> float:
        try:
            return float(self.hooks[name](values, now - (self._t0 or 0.0)))
        except Exception as exc:   # a user hook must not stop the commands: no state this cycle
            n = self.counters.hook_errors = self.counters.hook_errors + 1
            self.counters.controller_errors = self.decision.controller_errors + n
            if n == 1 or n % 1000 == 0:
                log.error("hook of %s failed (%d so far): %r", name, n, exc)
            return _NAN

    def _outside(self, xt: list[float]) -> bool:
        if self.domain is None:
            return False
        lo, hi = self.domain
        return any(not a <= x <= b for x, a, b in zip(xt, lo, hi))

    def _actuate(self, u: int, mode: int, faults: int, d: Any, compute: float,
                 triggered: bool) -> tuple[int, float, int]:
        sent = self.sender.send_command(u)
        if self.sender.take_failure():
            faults |= _F_SEND
        latency = sent - self._trigger_stamp if triggered and sent is not None else _NAN
        miss = int(triggered and self.deadline_check and (sent is None or latency > self.reaction_deadline))
        if miss:
            self.counters.deadline_misses += 1
            faults |= _F_MISS
        if mode == Mode.FAILSAFE:
            self.counters.failsafe_cycles += 1
        self.sender.send_status(mode, faults, -1 if d is None else d.leaf, compute)
        self.mode, self.faults = mode, faults
        return faults, latency, miss

    def _record(self, now: float, triggered: bool, values: Optional[dict[str, float]], xt: Optional[list[float]],
                d: Any, u: int, mode: int, faults: int, compute: float, latency: float, miss: int,
                lost: int) -> tuple:
        self._flush_bus_log()
        period = (now - self._last_cycle_t) if self._last_cycle_t is not None else _NAN
        self._last_cycle_t = now
        n = self.counters
        n.cycles += 1
        if triggered:
            n.triggered_cycles += 1
            self.latency_ms.add(1e3 * latency)
        else:
            n.watchdog_cycles += 1
        self.compute_us.add(1e6 * compute)
        if period == period:
            self.jitter_ms.add(1e3 * abs(period - self.ts))
        c = self.contract
        y = values.get(str(c.output), _NAN) if values is not None else _NAN
        r = values.get(str(c.reference), _NAN) if values is not None else _NAN
        xs = xt if xt is not None else [_NAN] * len(c.parameters)
        leaf, depth, clamped, feasible = (d.leaf, d.depth, int(d.clamped), int(d.feasible)) if d is not None \
            else (-1, 0, 0, 0)
        row = (n.cycles - 1, now - self._t0, time.time(), int(triggered), y, r, *xs, leaf, depth, int(u), clamped,
               feasible, mode, faults, 1e6 * compute, 1e3 * latency,
               1e3 * period if period == period else _NAN, miss, lost)
        self._write_row(row)
        return row

    def summary(self) -> dict[str, Any]:
        """Counters, rejections, E2E outcomes and timing percentiles (JSON-able)."""
        return {
            "contract": str(self.contract.path),
            "counters": self.counters.as_dict(),
            "rejections": dict(self.decoder.rejections),
            "timeouts": dict(self.watchdog.timeouts),
            "e2e": self.e2e.summary(),
            "recovery": self.recovery.summary(),
            "compute_time_us": self.compute_us.summary(),
            "reaction_latency_ms": self.latency_ms.summary(),
            "period_jitter_ms": self.jitter_ms.summary(),
            "mode": int(self.mode),
            "logs": self.log_stats(),
        }

