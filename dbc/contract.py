"""A CAN contract as configuration: the user's DBC and a contract table that maps it to a problem.

A contract table (``NAME.contract.toml``, read strictly: unknown keys are errors) says which
messages of a DBC the controller receives and sends and how their signals make the parameter
vector x~ of a problem and its command::

    [contract]
    dbc = "dc_motor.dbc"            # relative to this file; loaded with cantools, strict
    problem = "dc_motor"            # [problem] name of the trees it serves
    trigger = "MotorFeedback"       # the received message whose arrival starts a control cycle

    [receive.MotorFeedback]         # every message the controller reads
    timeout = 2                     # frames that may be missed before it is stale (cycle time:
                                    # the DBC's GenMsgCycleTime, or cycle_time [s] here)
    [receive.MotorReference]
    timeout = 5

    [parameters]                    # one entry per component of x~, in the problem's order
    e = { error = "MotorFeedback.Angle" }          # reference - signal
    omega = { derivative = "MotorFeedback.Angle", noise = 0.002, acceleration = 100.0 }
                                    # estimated from the signal (runtime filter: noise [rad] and
                                    # acceleration [rad/s^2], 1 sigma; acceleration required)
    r = { reference = true }                       # the reference signal
    # also: { signal = "Msg.Sig" } (the value itself), { hook = "module:function", unit = "m/s" } (user code; unit required)

    [reference]
    signal = "MotorReference.Reference"
    [output]
    signal = "MotorFeedback.Angle"  # y of the output constraints y_min <= y <= y_max
    [command]
    message = "MotorCommand"
    signal = "Drive"
    levels = { "-1" = "REVERSE", "0" = "BRAKE", "1" = "FORWARD" }  # level value -> choice or raw
    failsafe = "BRAKE"              # sent without a usable state
    [status]                        # optional: Mode, FaultBits and LeafIndex of the controller
    message = "MotorStatus"
    [plausibility]                  # physical range per received signal (SI); outside: failsafe
    "MotorFeedback.Angle" = [-0.5, 3.5]
    "MotorFeedback.Speed" = { range = [-12.0, 12.0], max_step = 3.0, frozen = 10 }
                                    # and/or the largest change per cycle, or N equal values in a row
    [recovery]                      # the level applied when the measured output leaves its bounds
    above_y_max = -1
    below_y_min = 1
    [plant]                         # the plant emulator's side: the model state each signal measures
    "MotorFeedback.Angle" = "theta"

E2E protection is the DBC's, by the convention of ``clutch.dbc`` (``Crc`` and ``AliveCounter``
signals, the ``E2EDataId`` attribute: :mod:`dbc.codec`). Units are the DBC's; a parameter's unit
must be the signal's (``error``, ``signal``, ``reference``) or the signal's per second
(``derivative``). Everything a contract table refers to is checked when it is loaded
(:func:`load_contract`) and against a problem when a tree meets it (:meth:`Contract.check_problem`):
each failure is one :class:`~dbc.errors.ContractTableError` naming the file, table and key.

>>> c = load_contract(CLUTCH_CONTRACT)
>>> c.trigger, [p.name for p in c.parameters], c.command.levels
('ClutchPosition', ['e', 'v', 'p_A', 'r'], {1: 1, 2: 2, 3: 3})
>>> c.receive["ClutchPressure"].cycle_time, c.receive["ClutchPressure"].timeout
(0.01, 1)
>>> c.check_problem("clutch", ["e", "v", "p_A", "r"], ["m", "m/s", "Pa", "m"], [1, 2, 3, 4])
Traceback (most recent call last):
...
dbc.errors.ContractTableError: .../clutch.contract.toml: [command] levels: level 4 of the problem (levels [1, 2, 3, 4]) has no command value
"""
from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional

import cantools
from cantools.database.can import Database, Message, Signal

from qempc.tomlconf import Table, read_toml

from . import _resource_path
from .codec import FrameDecoder
from .secoc import secoc_profiles
from .errors import ContractError, ContractTableError

__all__ = ["Contract", "SignalRef", "Received", "Parameter", "Command", "StatusMessage", "Plausible", "load_contract",
           "CLUTCH_CONTRACT", "SOURCES", "MODES"]

#: The clutch's contract table (package data): ``clutch.dbc`` as one instance of this mechanism.
CLUTCH_CONTRACT: Path = _resource_path("clutch.contract.toml")

#: How a component of x~ is obtained (the key of its ``[parameters]`` entry).
SOURCES = ("signal", "error", "derivative", "reference", "hook")
#: Mode names a status message's ``Mode`` signal must have as choices (the clutch's ControllerStatus).
MODES = ("INIT", "RUN", "FAILSAFE", "OUT_OF_DOMAIN", "INFEASIBLE", "STOPPED")
_HOOK = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$")
_E2E_SIGNALS = frozenset(("Crc", "AliveCounter"))


@dataclass(frozen=True)
class SignalRef:
    """``message.signal`` of the DBC, with its unit (``""`` when the DBC gives none)."""

    message: str
    signal: str
    unit: str

    def __str__(self) -> str:
        return f"{self.message}.{self.signal}"


@dataclass(frozen=True)
class Received:
    """A message the controller receives: cycle time [s], frames it may miss, trigger or not."""

    name: str
    frame_id: int
    cycle_time: float
    timeout: int
    trigger: bool


@dataclass(frozen=True)
class Parameter:
    """One component of x~: its name, unit and source (:data:`SOURCES`)."""

    name: str
    source: str
    unit: str
    signal: Optional[SignalRef] = None
    hook: Optional[str] = None
    #: the derivative filter: measurement noise [signal unit] and acceleration [unit/s^2] (1 sigma)
    noise: float = 0.0
    acceleration: float = 0.0


@dataclass(frozen=True)
class Plausible:
    """The ``[plausibility]`` of one signal: its range [lo, hi] (SI); optionally the largest change
    per cycle since the last plausible value (``max_step``, >= 0) and how many frames in a row may
    carry the same value before it counts as a frozen sensor (``frozen``, >= 2; the value of a noisy
    sensor changes from frame to frame)."""

    lo: float
    hi: float
    max_step: Optional[float] = None
    frozen: Optional[int] = None


@dataclass(frozen=True)
class Command:
    """The command message: its signal and the raw value sent for each input level."""

    message: str
    signal: str
    frame_id: int
    #: level value -> raw signal value
    levels: dict[int, int]
    #: the level sent without a usable state (and at shutdown)
    failsafe: int


@dataclass(frozen=True)
class StatusMessage:
    """The controller's status message: Mode (choices :data:`MODES`), fault bits, leaf index."""

    message: str
    mode: str
    faults: Optional[str]
    leaf: Optional[str]
    #: mode name -> raw value (the DBC's choices)
    modes: dict[str, int]
    #: fault name -> bit, from the ``bitN NAME`` list in the fault signal's comment
    fault_bits: dict[str, int]
    #: the leaf value sent when no leaf was evaluated (the signal's maximum)
    no_leaf: int


@dataclass(frozen=True)
class Contract:
    """A loaded, checked contract table (see the module docstring)."""

    path: Path
    db: Database
    problem: str
    trigger: str
    receive: dict[str, Received]
    parameters: tuple[Parameter, ...]
    reference: SignalRef
    output: SignalRef
    command: Command
    status: Optional[StatusMessage]
    plausibility: dict[SignalRef, Plausible]
    recovery: dict[str, int]
    #: plant side: signal -> the model state it measures
    plant: dict[SignalRef, str] = field(default_factory=dict)

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameters)

    @property
    def sensor_messages(self) -> tuple[str, ...]:
        """The received messages the plant sends: those whose DBC senders are not the reference's
        (the reference generator's node, e.g. a TCU, sends the reference and its preview)."""
        ref_senders = set(self.db.get_message_by_name(self.reference.message).senders)
        return tuple(n for n in self.receive
                     if not set(self.db.get_message_by_name(n).senders) & ref_senders)

    def where(self, table: str, key: str = "") -> str:
        return f"{self.path}: [{table}]" + (f" {key}" if key else "")

    def err(self, table: str, key: str, text: str) -> ContractTableError:
        return ContractTableError(f"{self.where(table, key)}: {text}")

    def check_problem(self, name: str, param_names: list[str] | tuple[str, ...],
                      param_units: list[str] | tuple[str, ...], levels: list[int] | tuple[int, ...]) -> None:
        """The contract serves this problem: its name, x~ (names, order and units) and input levels.

        :raises ContractTableError: naming the file, table and key that does not match.
        """
        if name != self.problem:
            raise self.err("contract", "problem", f"the contract is for problem {self.problem!r}, "
                                                  f"the tree's problem is {name!r}")
        names = list(self.parameter_names)
        if names != list(param_names):
            missing = [n for n in param_names if n not in names]
            if missing:
                raise self.err("parameters", missing[0], f"no source for the problem's parameter "
                                                         f"{missing[0]!r} (x~ = [{', '.join(param_names)}])")
            extra = [n for n in names if n not in param_names]
            if extra:
                raise self.err("parameters", extra[0], f"the problem has no parameter {extra[0]!r} "
                                                       f"(x~ = [{', '.join(param_names)}])")
            raise self.err("parameters", "", f"order [{', '.join(names)}] is not the problem's "
                                             f"[{', '.join(param_names)}]")
        for p, unit in zip(self.parameters, param_units):
            if _unit(p.unit) != _unit(unit):
                raise self.err("parameters", p.name, f"unit mismatch: the problem's {p.name} is in "
                                                     f"{_unit_text(unit)}, its source {_source_text(p)} "
                                                     f"gives {_unit_text(p.unit)}")
        missing_levels = [u for u in levels if u not in self.command.levels]
        if missing_levels:
            raise self.err("command", "levels", f"level {missing_levels[0]} of the problem "
                                                f"(levels {list(levels)}) has no command value")
        extra_levels = [u for u in self.command.levels if u not in levels]
        if extra_levels:
            raise self.err("command", "levels", f"level {extra_levels[0]} is not a level of the problem "
                                                f"(levels {list(levels)})")
        for key, level in self.recovery.items():
            if level not in levels:
                raise self.err("recovery", key, f"level {level} is not a level of the problem ({list(levels)})")

    def check_plant(self, state_names: list[str] | tuple[str, ...]) -> None:
        """Every sensor signal is mapped to a state the plant model measures.

        :raises ContractTableError: naming the ``[plant]`` key that is wrong or missing.
        """
        for ref, state in self.plant.items():
            if state not in state_names:
                raise self.err("plant", f'"{ref}"', f"the plant measures no state {state!r} "
                                                    f"(its states: {', '.join(state_names)})")
        for name in self.sensor_messages:
            for sig in self.db.get_message_by_name(name).signals:
                ref = SignalRef(name, sig.name, sig.unit or "")
                if sig.name not in _E2E_SIGNALS and ref not in self.plant:
                    raise self.err("plant", f'"{ref}"', "missing: the plant emulator has no source for this "
                                                        "signal of a sensor message")


def _unit(unit: str) -> str:
    return unit.replace(" ", "")


def _unit_text(unit: str) -> str:
    return repr(unit) if unit else "no unit"


def _source_text(p: Parameter) -> str:
    """``derivative MotorFeedback.Angle``, ``hook 'module:function'`` (for messages)."""
    return f"hook {p.hook!r}" if p.source == "hook" else f"{p.source} {p.signal}"


# -- loading ------------------------------------------------------------------------------

def load_contract(path: str | os.PathLike) -> Contract:
    """Read and check a contract table and its DBC.

    :raises ContractTableError: naming the file, table and key for anything that is wrong (a DBC
        that does not parse, an unknown message or signal, a level without a value, ...).
    """
    path = Path(path)
    raw = read_toml(path, "contract table", ContractTableError)
    src = str(path)
    for table in raw:
        if table not in _TABLES:
            raise ContractTableError(f"{src}: unknown table [{table}] (tables: {', '.join(_TABLES)})")
    head = Table(raw.get("contract"), "contract", src, ContractTableError)
    db = _load_dbc(path.parent / head.string("dbc"), head.where("dbc"))
    loader = _Loader(src, db)
    problem = head.string("problem")
    trigger = head.string("trigger")
    head.finish()
    receive = loader.receive(raw.get("receive"), trigger, head.where("trigger"))
    reference = loader.received_signal(raw.get("reference"), "reference", receive)
    output = loader.received_signal(raw.get("output"), "output", receive)
    parameters = loader.parameters(raw.get("parameters"), receive, reference)
    command = loader.command(raw.get("command"), receive)
    recovery = loader.recovery(raw.get("recovery"), command)
    contract = Contract(
        path=path, db=db, problem=problem, trigger=trigger, receive=receive,
        parameters=parameters,
        reference=reference, output=output,
        command=command,
        status=loader.status(raw.get("status"), receive, command) if "status" in raw else None,
        plausibility=loader.plausibility(raw.get("plausibility"), receive),
        recovery=recovery,
        plant=loader.plant(raw.get("plant"), receive, reference))
    return contract


_TABLES = ("contract", "receive", "parameters", "reference", "output", "command", "status",
           "plausibility", "recovery", "plant")


def _load_dbc(path: Path, where: str) -> Database:
    """The DBC (strict), checked for what the codec needs (E2E signals and data ids, SecOC lengths)."""
    if not path.is_file():
        raise ContractTableError(f"{where}: DBC file {str(path)!r} not found")
    try:
        db = cantools.database.load_file(str(path), strict=True)
    except Exception as exc:   # cantools raises several types for a broken DBC
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        wrapped = re.fullmatch(r'DBC: "(.*)"', first)
        first = wrapped.group(1) if wrapped else first
        raise ContractTableError(f"{where}: DBC {str(path)!r} does not parse: {first}") from exc
    if not isinstance(db, Database) or not db.messages:
        raise ContractTableError(f"{where}: {str(path)!r} holds no CAN messages")
    try:
        FrameDecoder(db)
        secoc_profiles(db)     # authenticated messages: whole bytes, a CAN FD length
    except (ContractError, ValueError) as exc:
        raise ContractTableError(f"{where}: DBC {str(path)!r}: {exc}") from exc
    return db


class _Loader:
    """The table readers of :func:`load_contract` (each check names its file, table and key)."""

    def __init__(self, source: str, db: Database) -> None:
        self.source = source
        self.db = db

    def table(self, data: Any, name: str) -> Table:
        return Table(data, name, self.source, ContractTableError)

    def message(self, t: Table, key: str, name: Any) -> Message:
        if not isinstance(name, str) or not name:
            raise t.err(key, f"expected a message name, got {name!r}")
        try:
            return self.db.get_message_by_name(name)
        except KeyError:
            known = ", ".join(m.name for m in self.db.messages)
            raise t.err(key, f"unknown message {name!r} (the DBC has: {known})") from None

    def signal(self, t: Table, key: str, text: Any, receive: Mapping[str, Received] | None) -> SignalRef:
        """``"Message.Signal"`` of a message (of a received one when ``receive`` is given)."""
        if not isinstance(text, str) or text.count(".") != 1:
            raise t.err(key, f"expected \"Message.Signal\", got {text!r}")
        mname, sname = text.split(".")
        msg = self.message(t, key, mname)
        if receive is not None and mname not in receive:
            raise t.err(key, f"message {mname!r} is not received (add a [receive.{mname}] table)")
        sig = _signal(msg, sname)
        if sig is None or sname in _E2E_SIGNALS:
            known = ", ".join(s.name for s in msg.signals if s.name not in _E2E_SIGNALS)
            raise t.err(key, f"message {mname!r} has no signal {sname!r} (signals: {known})")
        return SignalRef(mname, sname, sig.unit or "")

    def receive(self, data: Any, trigger: str, trigger_where: str) -> dict[str, Received]:
        top = self.table(data, "receive")
        if not top.data:
            raise top.err("", "no message: at least the trigger message must be received")
        out: dict[str, Received] = {}
        for name in list(top.data):
            t = self.table(top.table_value(name), f"receive.{name}")
            msg = self.message(top, name, name)
            dbc_cycle = (msg.cycle_time or 0) / 1000.0
            if not t.has("cycle_time") and dbc_cycle <= 0:
                raise t.err("cycle_time", f"{name} has no GenMsgCycleTime in the DBC: give cycle_time [s]")
            cycle = t.number("cycle_time", lo=0.0, lo_open=True) if t.has("cycle_time") else dbc_cycle
            if t.has("cycle_time") and dbc_cycle > 0 and abs(cycle - dbc_cycle) > 1e-12:
                raise t.err("cycle_time", f"{cycle} s contradicts the DBC's GenMsgCycleTime of {name} "
                                          f"({dbc_cycle} s)")
            out[name] = Received(name, msg.frame_id, cycle, t.integer("timeout", 2, lo=0, hi=1000),
                                 name == trigger)
            t.finish()
        if trigger not in out:
            raise ContractTableError(f"{trigger_where}: {trigger!r} is not a received message "
                                     f"([receive] has {', '.join(out)})")
        return out

    def received_signal(self, data: Any, table: str, receive: Mapping[str, Received]) -> SignalRef:
        t = self.table(data, table)
        ref = self.signal(t, "signal", t.raw("signal"), receive)
        t.finish()
        return ref

    def parameters(self, data: Any, receive: Mapping[str, Received], reference: SignalRef) -> tuple[Parameter, ...]:
        top = self.table(data, "parameters")
        if not top.data:
            raise top.err("", "no parameter: one entry per component of x~")
        out = []
        for name in list(top.data):
            value = top.raw(name)
            if not isinstance(value, Mapping):
                raise top.err(name, f"expected an inline table such as {{ signal = \"Msg.Sig\" }}, got {value!r}")
            t = self.table(value, f"parameters.{name}")
            kinds = [k for k in SOURCES if t.has(k)]
            if len(kinds) != 1:
                raise top.err(name, f"expected exactly one source of {', '.join(SOURCES)}, got "
                                    f"{', '.join(kinds) or 'none'}")
            out.append(self._parameter(t, name, kinds[0], receive, reference))
            t.finish()
        return tuple(out)

    def _parameter(self, t: Table, name: str, kind: str, receive: Mapping[str, Received],
                   reference: SignalRef) -> Parameter:
        where = f"[parameters] {name}"
        if kind == "reference":
            if t.raw("reference") is not True:
                raise t.err("reference", "expected true")
            return Parameter(name, kind, reference.unit, reference)
        if kind == "hook":
            hook = t.raw("hook")
            if not isinstance(hook, str) or not _HOOK.match(hook):
                raise t.err("hook", f"expected \"module:function\", got {hook!r}")
            if not t.has("unit"):
                raise t.err("unit", 'missing: give the unit of the hook\'s value (unit = "m/s"; "" for none)')
            unit = t.raw("unit")
            if not isinstance(unit, str):
                raise t.err("unit", f"expected a string, got {unit!r}")
            return Parameter(name, kind, unit, hook=hook)
        ref = self.signal(t, kind, t.raw(kind), receive)
        if kind == "error" and _unit(ref.unit) != _unit(reference.unit):
            raise ContractTableError(f"{self.source}: {where}: unit mismatch: {ref} is in {ref.unit!r}, "
                                     f"the reference {reference} in {reference.unit!r}")
        if kind == "derivative":
            unit = f"{ref.unit}/s" if ref.unit else "1/s"
            return Parameter(name, kind, unit, ref, noise=t.number("noise", 0.0, lo=0.0),
                             acceleration=t.number("acceleration", lo=0.0, lo_open=True))
        return Parameter(name, kind, ref.unit, ref)

    def command(self, data: Any, receive: Mapping[str, Received]) -> Command:
        t = self.table(data, "command")
        msg = self.message(t, "message", t.raw("message"))
        if msg.name in receive:
            raise t.err("message", f"{msg.name!r} is also a received message (duplicate mapping)")
        sname = t.string("signal")
        sig = _signal(msg, sname)
        if sig is None or sname in _E2E_SIGNALS:
            raise t.err("signal", f"message {msg.name!r} has no signal {sname!r}")
        levels_raw = t.table_value("levels")
        if not levels_raw:
            raise t.err("levels", "no level: give the value sent for each input level")
        levels: dict[int, int] = {}
        for key, value in levels_raw.items():
            try:
                level = int(key)
            except ValueError:
                raise t.err("levels", f"key {key!r} is not an integer level value") from None
            levels[level] = _raw_value(t, f"levels.{key}", sig, msg, value)
        seen: dict[int, int] = {}
        for level, raw in levels.items():
            if raw in seen:
                raise t.err("levels", f"levels {seen[raw]} and {level} send the same value {raw} "
                                      f"(duplicate mapping)")
            seen[raw] = level
        failsafe = t.raw("failsafe")
        failsafe_raw = _raw_value(t, "failsafe", sig, msg, failsafe)
        if failsafe_raw not in seen:
            raise t.err("failsafe", f"{failsafe!r} (raw value {failsafe_raw}) is not the value of a level "
                                    f"(levels {sorted(levels)} send {sorted(seen)})")
        t.finish()
        return Command(msg.name, sname, msg.frame_id, levels, seen[failsafe_raw])

    def status(self, data: Any, receive: Mapping[str, Received], command: Command) -> StatusMessage:
        t = self.table(data, "status")
        msg = self.message(t, "message", t.raw("message"))
        if msg.name in receive:
            raise t.err("message", f"{msg.name!r} is also a received message (duplicate mapping)")
        if msg.name == command.message:
            raise t.err("message", f"{msg.name!r} is already the command message (duplicate mapping)")
        mode = t.string("mode", "Mode")
        faults = t.string("faults", "FaultBits")
        leaf = t.string("leaf", "LeafIndex")
        for key, sname in (("faults", faults), ("leaf", leaf)):
            if t.has(key) and (_signal(msg, sname) is None or sname in _E2E_SIGNALS):
                raise t.err(key, f"message {msg.name!r} has no signal {sname!r} (signals: "
                                 f"{', '.join(s.name for s in msg.signals if s.name not in _E2E_SIGNALS)})")
        t.finish()
        sig = _signal(msg, mode)
        if sig is None or mode in _E2E_SIGNALS:
            raise t.err("mode", f"message {msg.name!r} has no signal {mode!r}")
        modes = {str(label).upper(): int(v) for v, label in (sig.choices or {}).items()}
        missing = [m for m in MODES if m not in modes]
        if missing:
            raise t.err("mode", f"{msg.name}.{mode} has no choice {missing[0]} (its value table needs "
                                f"{', '.join(MODES)})")
        fsig, lsig = _signal(msg, faults), _signal(msg, leaf)
        bits = {name: int(bit) for bit, name in re.findall(r"\bbit(\d+)\s+([A-Z][A-Z0-9_]*)",
                                                         (fsig.comment if fsig is not None else "") or "")}
        no_leaf = int(lsig.maximum) if lsig is not None and lsig.maximum is not None else 0
        return StatusMessage(msg.name, mode, faults if fsig is not None else None,
                             leaf if lsig is not None else None, modes, bits, no_leaf)

    def plausibility(self, data: Any, receive: Mapping[str, Received]) -> dict[SignalRef, Plausible]:
        t = self.table(data, "plausibility")
        out = {}
        for key in list(t.data):
            ref = self.signal(t, f'"{key}"', key, receive)
            value = t.raw(key)
            if isinstance(value, dict):
                out[ref] = self._plausible_table(t, key, ref, value)
            else:
                out[ref] = Plausible(*self._range(t, f'"{key}"', ref, value))
        return out

    @staticmethod
    def _range(t: Table, where: str, ref: SignalRef, value: Any) -> tuple[float, float]:
        if not isinstance(value, list) or len(value) != 2 or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value):
            raise t.err(where, f"expected [lo, hi] (two finite numbers{' in ' + repr(ref.unit) if ref.unit else ''}), "
                               f"got {value!r}")
        lo, hi = float(value[0]), float(value[1])
        if not lo < hi:
            raise t.err(where, f"expected [lo, hi] with lo < hi, got [{lo}, {hi}]")
        return lo, hi

    def _plausible_table(self, t: Table, key: str, ref: SignalRef, value: dict) -> Plausible:
        """``{ range = [lo, hi], max_step = S, frozen = N }`` (range required)."""
        where = f'"{key}"'
        unknown = sorted(set(value) - {"range", "max_step", "frozen"})
        if unknown:
            raise t.err(where, f"unknown key(s) {', '.join(unknown)} (expected range, max_step, frozen)")
        if "range" not in value:
            raise t.err(where, "a table needs range = [lo, hi]")
        lo, hi = self._range(t, f"{where}.range", ref, value["range"])
        step = value.get("max_step")
        if step is not None and not (isinstance(step, (int, float)) and not isinstance(step, bool)
                                     and math.isfinite(step) and step >= 0):
            raise t.err(f"{where}.max_step", f"expected a change per cycle >= 0{' in ' + repr(ref.unit) if ref.unit else ''}, "
                                              f"got {step!r}")
        frozen = value.get("frozen")
        if frozen is not None and not (isinstance(frozen, int) and not isinstance(frozen, bool) and frozen >= 2):
            raise t.err(f"{where}.frozen", f"expected a number of frames >= 2, got {frozen!r}")
        return Plausible(lo, hi, None if step is None else float(step), frozen)

    def recovery(self, data: Any, command: Command) -> dict[str, int]:
        t = self.table(data, "recovery")
        out = {key: t.integer(key) for key in ("above_y_max", "below_y_min") if t.has(key)}
        t.finish()
        for key, level in out.items():
            if level not in command.levels:
                raise t.err(key, f"level {level} has no command value ([command] levels: "
                                 f"{', '.join(map(str, command.levels))})")
        return out

    def plant(self, data: Any, receive: Mapping[str, Received], reference: SignalRef) -> dict[SignalRef, str]:
        t = self.table(data, "plant")
        out = {}
        for key in list(t.data):
            ref = self.signal(t, f'"{key}"', key, receive)
            if set(self.db.get_message_by_name(ref.message).senders) & \
                    set(self.db.get_message_by_name(reference.message).senders):
                raise t.err(f'"{key}"', f"{ref.message} is sent by the reference's node, not by the plant")
            out[ref] = t.string(key)
        return out


def _signal(msg: Message, name: str) -> Optional[Signal]:
    try:
        return msg.get_signal_by_name(name)
    except KeyError:
        return None


def _raw_value(t: Table, key: str, sig: Signal, msg: Message, value: Any) -> int:
    """The raw value of a choice name or integer for the command signal."""
    choices = {str(label).upper(): int(v) for v, label in (sig.choices or {}).items()}
    if isinstance(value, str):
        if value.upper() not in choices:
            raise t.err(key, f"{value!r} is not a choice of {msg.name}.{sig.name} "
                             f"({', '.join(choices) or 'it has no value table'})")
        return choices[value.upper()]
    if isinstance(value, bool) or not isinstance(value, int):
        raise t.err(key, f"expected a choice name or an integer raw value, got {value!r}")
    lo = 0 if not sig.is_signed else -(1 << (sig.length - 1))
    hi = (1 << sig.length) - 1 if not sig.is_signed else (1 << (sig.length - 1)) - 1
    if not lo <= value <= hi:
        raise t.err(key, f"raw value {value} does not fit {msg.name}.{sig.name} ({sig.length} bits)")
    phys = value * sig.scale + sig.offset
    if (sig.minimum is not None and phys < sig.minimum) or (sig.maximum is not None and phys > sig.maximum):
        raise t.err(key, f"raw value {value} is outside the DBC range of {msg.name}.{sig.name} "
                         f"[{sig.minimum}|{sig.maximum}]")
    return value

