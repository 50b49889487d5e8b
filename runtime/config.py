"""Configuration of the runtime: the problem file and the runtime settings.

Two TOML files:

- the *problem* file (``configs/clutch.toml``): its raw ``[plant]`` and
  ``[problem]`` tables are hashed with :func:`runtime.tree.problem_hash` and
  compared with the tree artifact; from ``[problem]`` the runtime takes the
  sampling time ``Ts``, the error saturation ``e_sat`` (eq. (30)), the input
  levels and the box X; from ``[plant]`` the few constants the velocity
  estimator needs (M, A_A, P_0, K_l, L_l, M_l, D_v, F_C).
- the *runtime* file (``configs/runtime.toml``): controller, failsafe, loop,
  watchdog, estimator, send, real-time and log settings. Every key is
  optional (defaults below); unknown keys are errors so typos do not pass
  silently.

Valve and mode names are those of the DBC value tables (``VENT``, ``HOLD``,
``FILL``; ``INIT`` ... ``STOPPED``).
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from .errors import ConfigError

__all__ = [
    "ProblemConfig", "RuntimeConfig", "ControllerSettings", "FailsafeSettings", "LoopSettings",
    "WatchdogSettings", "EstimatorSettings", "SendSettings", "RtSettings", "LogSettings",
    "load_problem_config", "load_runtime_config", "read_toml", "valve_levels", "valve_value",
    "DEFAULT_PROBLEM_CONFIG", "DEFAULT_RUNTIME_CONFIG",
]

DEFAULT_PROBLEM_CONFIG = Path("configs/clutch.toml")
DEFAULT_RUNTIME_CONFIG = Path("configs/runtime.toml")

#: Fallback valve value table (the DBC's ValveCommand.ValveState choices are authoritative).
_VALVES_FALLBACK = {"VENT": 1, "HOLD": 2, "FILL": 3}


def valve_levels() -> dict[str, int]:
    """``{name: value}`` of the valve states, from the DBC value table of ``ValveCommand.ValveState``."""
    try:
        import dbc

        table = dbc.choices("ValveCommand", "ValveState")
        if table:
            return {k.upper(): int(v) for k, v in table.items()}
    except Exception:  # pragma: no cover - dbc always present in a full checkout
        pass
    return dict(_VALVES_FALLBACK)


def valve_value(name: str | int, where: str) -> int:
    """The valve value of a name (``"HOLD"``) or int; ConfigError naming ``where`` otherwise."""
    levels = valve_levels()
    if isinstance(name, bool):
        raise ConfigError(f"{where}: expected a valve name {sorted(levels)}, got {name!r}")
    if isinstance(name, int):
        if name in levels.values():
            return name
        raise ConfigError(f"{where}: valve value {name} is not one of {sorted(levels.values())}")
    if isinstance(name, str) and name.upper() in levels:
        return levels[name.upper()]
    raise ConfigError(f"{where}: expected a valve name {sorted(levels)}, got {name!r}")


def read_toml(path: str | Path, what: str = "config") -> dict:
    """Parse a TOML file; ConfigError naming the file on any problem."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: {what} file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: {what} path is a directory") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read {what}: {exc.strerror or exc}") from None


class _Table:
    """Strict typed reader of one TOML table (errors name file, table and key)."""

    def __init__(self, data: Any, table: str, source: str) -> None:
        if data is None:
            data = {}
        if not isinstance(data, Mapping):
            raise ConfigError(f"{source}: [{table}] must be a table")
        self.data = dict(data)
        self.table = table
        self.source = source
        self.used: set[str] = set()

    def where(self, key: str) -> str:
        return f"{self.source}: [{self.table}] {key}"

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = None) -> Any:
        self.used.add(key)
        return self.data.get(key, default)

    def number(self, key: str, default: float, *, lo: float | None = None,
               hi: float | None = None, lo_open: bool = False) -> float:
        value = self.raw(key, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{self.where(key)}: expected a finite number, got {value!r}")
        value = float(value)
        if lo is not None and (value < lo or (lo_open and value == lo)):
            raise ConfigError(f"{self.where(key)}: must be {'>' if lo_open else '>='} {lo}, got {value}")
        if hi is not None and value > hi:
            raise ConfigError(f"{self.where(key)}: must be <= {hi}, got {value}")
        return value

    def integer(self, key: str, default: int, *, lo: int | None = None, hi: int | None = None) -> int:
        value = self.raw(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{self.where(key)}: expected an integer, got {value!r}")
        if lo is not None and value < lo:
            raise ConfigError(f"{self.where(key)}: must be >= {lo}, got {value}")
        if hi is not None and value > hi:
            raise ConfigError(f"{self.where(key)}: must be <= {hi}, got {value}")
        return int(value)

    def boolean(self, key: str, default: bool) -> bool:
        value = self.raw(key, default)
        if not isinstance(value, bool):
            raise ConfigError(f"{self.where(key)}: expected true or false, got {value!r}")
        return value

    def string(self, key: str, default: str, choices: tuple[str, ...] | None = None,
               upper: bool = False) -> str:
        value = self.raw(key, default)
        if not isinstance(value, str) or not value:
            raise ConfigError(f"{self.where(key)}: expected a non-empty string, got {value!r}")
        if upper:
            value = value.upper()
        if choices is not None and value not in choices:
            raise ConfigError(f"{self.where(key)}: expected one of {', '.join(choices)}, got {value!r}")
        return value

    def int_list(self, key: str, default: list[int]) -> list[int]:
        value = self.raw(key, default)
        if not isinstance(value, list) or any(isinstance(v, bool) or not isinstance(v, int) for v in value):
            raise ConfigError(f"{self.where(key)}: expected a list of integers, got {value!r}")
        return [int(v) for v in value]

    def table_value(self, key: str) -> dict:
        value = self.raw(key, {})
        if not isinstance(value, Mapping):
            raise ConfigError(f"{self.where(key)}: must be a table")
        return dict(value)

    def finish(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise ConfigError(f"{self.source}: [{self.table}] unknown key(s): {', '.join(unknown)}")


# ---------------------------------------------------------------------------
# problem file ([plant] + [problem] of configs/clutch.toml)
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class ProblemConfig:
    """What the runtime needs from the problem file, plus its raw tables for the hash."""

    source: str
    plant: dict
    problem: dict
    Ts: float
    e_sat: float
    levels: tuple[int, ...]
    box_lo: tuple[float, ...]
    box_hi: tuple[float, ...]
    y_min: float
    y_max: float

    def problem_hash(self) -> str:
        """``runtime.tree.problem_hash(plant, problem)`` of the raw tables."""
        from .tree import problem_hash

        return problem_hash(self.plant, self.problem)

    def plant_value(self, name: str, default: float) -> float:
        """A numeric ``[plant]`` constant (the plant emulator's defaults when the key is absent)."""
        value = self.plant.get(name, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{self.source}: [plant] {name}: expected a finite number, got {value!r}")
        return float(value)


def _vector(data: Mapping, key: str, n: int, source: str) -> tuple[float, ...]:
    value = data.get(key)
    if (not isinstance(value, list) or len(value) != n
            or any(isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in value)):
        raise ConfigError(f"{source}: [problem] {key}: expected {n} finite numbers, got {value!r}")
    return tuple(float(v) for v in value)


def load_problem_config(path: str | Path = DEFAULT_PROBLEM_CONFIG) -> ProblemConfig:
    """Read the problem file (``[plant]`` and ``[problem]`` tables are required)."""
    source = str(path)
    data = read_toml(path, "problem config")
    plant = data.get("plant")
    problem = data.get("problem")
    if not isinstance(plant, dict):
        raise ConfigError(f"{source}: missing [plant] table")
    if not isinstance(problem, dict):
        raise ConfigError(f"{source}: missing [problem] table")

    def num(key: str, lo_open: float | None = None) -> float:
        value = problem.get(key)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{source}: [problem] {key}: expected a finite number, got {value!r}")
        if lo_open is not None and not value > lo_open:
            raise ConfigError(f"{source}: [problem] {key}: must be > {lo_open}, got {value!r}")
        return float(value)

    ts = num("Ts", 0.0)
    e_sat = num("e_sat", 0.0)
    levels = problem.get("levels")
    if (not isinstance(levels, list) or not levels
            or any(isinstance(v, bool) or not isinstance(v, int) for v in levels)):
        raise ConfigError(f"{source}: [problem] levels: expected a list of integers, got {levels!r}")
    box_lo = _vector(problem, "box_lo", 4, source)
    box_hi = _vector(problem, "box_hi", 4, source)
    for i, (lo, hi) in enumerate(zip(box_lo, box_hi)):
        if not lo < hi:
            raise ConfigError(f"{source}: [problem] box_lo[{i}] = {lo} must be < box_hi[{i}] = {hi}")
    y_min = num("y_min")
    y_max = num("y_max")
    if not y_min < y_max:
        raise ConfigError(f"{source}: [problem] y_min = {y_min} must be < y_max = {y_max}")
    return ProblemConfig(source=source, plant=dict(plant), problem=dict(problem), Ts=ts, e_sat=e_sat,
                         levels=tuple(int(v) for v in levels), box_lo=box_lo, box_hi=box_hi,
                         y_min=y_min, y_max=y_max)


# ---------------------------------------------------------------------------
# runtime file (configs/runtime.toml)
# ---------------------------------------------------------------------------
#: Actions for out-of-domain states and infeasible leaves: a valve name, or
#: ``LEAF`` (apply the leaf's first move anyway; for out-of-domain: the leaf of the clamped state).
ACTIONS = ("HOLD", "VENT", "FILL", "LEAF")


@dataclass(frozen=True)
class ControllerSettings:
    """``[controller]``: which controller, and what to do off the nominal path.

    ``name``: registry name (``explicit``, ``relay``, ``exact``, ``minlp``) or
    ``"module:Class"``. ``out_of_domain`` / ``infeasible``: ``HOLD`` | ``VENT``
    | ``FILL`` | ``LEAF``. ``domain_margin``: a state outside the tree's box by
    at most this fraction of the box width (per dimension) is clamped into the
    box and controlled normally (flagged ``clamped``); further out it is
    OUT_OF_DOMAIN. (e is saturated to +-e_sat before, so it never is.)
    ``options``: per-controller sub-tables ``[controller.<name>]`` (e.g.
    ``[controller.relay]``); the selected controller gets its own table.
    """

    name: str = "explicit"
    out_of_domain: str = "HOLD"
    infeasible: str = "HOLD"
    domain_margin: float = 0.05
    options: dict = field(default_factory=dict)


@dataclass(frozen=True)
class FailsafeSettings:
    """``[failsafe]``: ``valve`` sent on any watchdog failure; ``resume_cycles``:
    consecutive healthy cycles (estimator settling) before control resumes."""

    valve: str = "HOLD"
    resume_cycles: int = 2


@dataclass(frozen=True)
class LoopSettings:
    """``[loop]``: frame-triggered schedule with a deadline watchdog.

    Each cycle is triggered by the arrival of a valid ``trigger`` frame
    (``ClutchPosition``). When none arrives within ``trigger_grace`` x Ts
    after it was due (last trigger + Ts), the watchdog runs the cycle itself
    on absolute deadlines of the monotonic clock (last trigger + Ts + grace,
    then every Ts). ``sync_wait``: after the trigger, wait at most this long
    [s] for the same sample's ``ClutchPressure`` frame if it has not arrived
    yet (0: never wait). ``reaction_deadline``: a valve command sent later than
    this [s] after its trigger frame was received counts as a deadline miss.
    """

    trigger: str = "ClutchPosition"
    trigger_grace: float = 0.5
    sync_wait: float = 0.0005
    reaction_deadline: float = 0.005
    status: bool = True


@dataclass(frozen=True)
class WatchdogSettings:
    """``[watchdog]``: per message, how many consecutive frames may be missing
    (``n``); a message is stale when its latest valid frame is older than
    ``(n + trigger_grace) x cycle_time`` (cycle time from the DBC). Position 0:
    the first missing position frame means failsafe at that cycle's deadline;
    with n > 0 the loop coasts on the estimator's extrapolation meanwhile."""

    timeouts: dict = field(default_factory=lambda: {"ClutchPosition": 0, "ClutchPressure": 1,
                                                    "ClutchReference": 2})


@dataclass(frozen=True)
class EstimatorSettings:
    """``[estimator]``: the velocity Kalman filter (see :mod:`runtime.estimator`).

    ``model``: ``pressure`` (model-aided: measured p_A and y give the force,
    the filter estimates y, v and a lumped disturbance acceleration) or
    ``kinematic`` (constant-acceleration model with random-walk acceleration,
    position only). ``position_noise``: std of the position measurement [m];
    ``disturbance_noise``: random-walk intensity of the disturbance /
    acceleration state [m/s^2 per sqrt(s)]; ``friction_smoothing``: stick band
    [m/s] of the Karnopp friction of the pressure model (below it the piston is
    taken as sticking while the net force is below F_C).
    """

    model: str = "pressure"
    position_noise: float = 5.0e-6
    disturbance_noise: float = 100.0
    friction_smoothing: float = 0.03
    initial_velocity_std: float = 0.05
    initial_disturbance_std: float = 50.0


@dataclass(frozen=True)
class SendSettings:
    """``[send]``: a failing ``bus.send`` is retried ``retries`` times after
    ``backoff`` [s] (doubled each retry, never past the reaction deadline);
    the status frame is then skipped for up to ``max_skip_cycles`` cycles
    (doubling while failures persist) so the valve command keeps priority."""

    retries: int = 2
    backoff: float = 0.0002
    timeout: float = 0.0
    max_skip_cycles: int = 16


@dataclass(frozen=True)
class RtSettings:
    """``[rt]``: optional real-time settings (:mod:`runtime.rt`).

    ``enabled``: apply the OS settings at all (they need privileges);
    ``priority``: SCHED_FIFO priority (0: keep the normal scheduler); ``cpus``:
    CPU affinity (empty: keep); ``mlockall``: lock current and future pages.
    ``gc`` (applies whenever the loop runs, also without ``enabled``):
    ``freeze`` (gc.freeze() + disable in the loop, collection of the young
    generations in slack time), ``disable`` or ``keep``."""

    enabled: bool = False
    priority: int = 80
    cpus: tuple[int, ...] = ()
    mlockall: bool = True
    gc: str = "freeze"


@dataclass(frozen=True)
class LogSettings:
    """``[log]``: size-based rotation of the per-cycle CSV record (``max_bytes``
    per file, ``backups`` rotated files kept) and its flush interval in cycles."""

    max_bytes: int = 50_000_000
    backups: int = 20
    flush_every: int = 100


@dataclass(frozen=True)
class RuntimeConfig:
    """All runtime settings (``configs/runtime.toml``)."""

    source: str = "<defaults>"
    controller: ControllerSettings = field(default_factory=ControllerSettings)
    failsafe: FailsafeSettings = field(default_factory=FailsafeSettings)
    loop: LoopSettings = field(default_factory=LoopSettings)
    watchdog: WatchdogSettings = field(default_factory=WatchdogSettings)
    estimator: EstimatorSettings = field(default_factory=EstimatorSettings)
    send: SendSettings = field(default_factory=SendSettings)
    rt: RtSettings = field(default_factory=RtSettings)
    log: LogSettings = field(default_factory=LogSettings)

    def replace(self, **sections: Any) -> "RuntimeConfig":
        """A copy with whole sections, or ``section__key=value`` fields, replaced."""
        direct = {k: v for k, v in sections.items() if "__" not in k}
        cfg = dataclasses.replace(self, **direct)
        for key, value in sections.items():
            if "__" in key:
                sec, name = key.split("__", 1)
                cfg = dataclasses.replace(cfg, **{sec: dataclasses.replace(getattr(cfg, sec), **{name: value})})
        return cfg

    @property
    def failsafe_valve(self) -> int:
        return valve_value(self.failsafe.valve, "[failsafe] valve")


_SECTIONS = ("controller", "failsafe", "loop", "watchdog", "estimator", "send", "rt", "log")


def runtime_config_from_mapping(data: Mapping[str, Any], source: str = "<mapping>") -> RuntimeConfig:
    """Validate a parsed runtime TOML document (see the dataclasses for the keys)."""
    unknown = sorted(set(data) - set(_SECTIONS))
    if unknown:
        raise ConfigError(f"{source}: unknown table(s): {', '.join(unknown)} (known: {', '.join(_SECTIONS)})")
    d = RuntimeConfig()

    t = _Table(data.get("controller"), "controller", source)
    dc = d.controller
    controller = ControllerSettings(
        name=t.string("name", dc.name),
        out_of_domain=t.string("out_of_domain", dc.out_of_domain, ACTIONS, upper=True),
        infeasible=t.string("infeasible", dc.infeasible, ACTIONS, upper=True),
        domain_margin=t.number("domain_margin", dc.domain_margin, lo=0.0, hi=1.0),
        options={key: t.table_value(key) for key in list(t.data) if isinstance(t.data[key], Mapping)},
    )
    t.finish()

    t = _Table(data.get("failsafe"), "failsafe", source)
    failsafe = FailsafeSettings(
        valve=t.string("valve", d.failsafe.valve, ("HOLD", "VENT", "FILL"), upper=True),
        resume_cycles=t.integer("resume_cycles", d.failsafe.resume_cycles, lo=0, hi=1000),
    )
    t.finish()

    t = _Table(data.get("loop"), "loop", source)
    dl = d.loop
    loop = LoopSettings(
        trigger=t.string("trigger", dl.trigger, ("ClutchPosition",)),
        trigger_grace=t.number("trigger_grace", dl.trigger_grace, lo=0.05, hi=0.95),
        sync_wait=t.number("sync_wait", dl.sync_wait, lo=0.0, hi=0.005),
        reaction_deadline=t.number("reaction_deadline", dl.reaction_deadline, lo=0.0, lo_open=True),
        status=t.boolean("status", dl.status),
    )
    t.finish()

    t = _Table(data.get("watchdog"), "watchdog", source)
    timeouts = dict(d.watchdog.timeouts)
    for name in list(t.data):
        if name not in timeouts:
            raise ConfigError(f"{source}: [watchdog] {name}: unknown message "
                              f"(known: {', '.join(sorted(timeouts))})")
        timeouts[name] = t.integer(name, timeouts[name], lo=0, hi=1000)
    t.finish()
    watchdog = WatchdogSettings(timeouts=timeouts)

    t = _Table(data.get("estimator"), "estimator", source)
    de = d.estimator
    estimator = EstimatorSettings(
        model=t.string("model", de.model, ("pressure", "kinematic")),
        position_noise=t.number("position_noise", de.position_noise, lo=0.0, lo_open=True),
        disturbance_noise=t.number("disturbance_noise", de.disturbance_noise, lo=0.0, lo_open=True),
        friction_smoothing=t.number("friction_smoothing", de.friction_smoothing, lo=0.0, lo_open=True),
        initial_velocity_std=t.number("initial_velocity_std", de.initial_velocity_std, lo=0.0, lo_open=True),
        initial_disturbance_std=t.number("initial_disturbance_std", de.initial_disturbance_std, lo=0.0,
                                         lo_open=True),
    )
    t.finish()

    t = _Table(data.get("send"), "send", source)
    ds = d.send
    send = SendSettings(
        retries=t.integer("retries", ds.retries, lo=0, hi=10),
        backoff=t.number("backoff", ds.backoff, lo=0.0, hi=0.01),
        timeout=t.number("timeout", ds.timeout, lo=0.0, hi=0.01),
        max_skip_cycles=t.integer("max_skip_cycles", ds.max_skip_cycles, lo=0, hi=10000),
    )
    t.finish()

    t = _Table(data.get("rt"), "rt", source)
    dr = d.rt
    rt = RtSettings(
        enabled=t.boolean("enabled", dr.enabled),
        priority=t.integer("priority", dr.priority, lo=0, hi=99),
        cpus=tuple(t.int_list("cpus", list(dr.cpus))),
        mlockall=t.boolean("mlockall", dr.mlockall),
        gc=t.string("gc", dr.gc, ("freeze", "disable", "keep")),
    )
    t.finish()

    t = _Table(data.get("log"), "log", source)
    dg = d.log
    log = LogSettings(
        max_bytes=t.integer("max_bytes", dg.max_bytes, lo=4096),
        backups=t.integer("backups", dg.backups, lo=0, hi=100000),
        flush_every=t.integer("flush_every", dg.flush_every, lo=1),
    )
    t.finish()

    return RuntimeConfig(source=source, controller=controller, failsafe=failsafe, loop=loop,
                         watchdog=watchdog, estimator=estimator, send=send, rt=rt, log=log)


def load_runtime_config(path: str | Path | None = DEFAULT_RUNTIME_CONFIG) -> RuntimeConfig:
    """Read the runtime file; ``None`` gives the defaults."""
    if path is None:
        return RuntimeConfig()
    return runtime_config_from_mapping(read_toml(path, "runtime config"), str(path))
