"""Settings of the CAN plant node: :class:`NodeConfig` (``[node]``) and :class:`LogSettings` (``[log]``).

``configs/plant.toml`` holds ``[node]`` (with ``[node.initial]`` and
``[[node.faults]]``) and ``[log]`` (rotation and commit interval of ``truth.csv``
and the bus log: the keys of the runtime's ``[log]``), every value equal to the
built-in default. Files are read through :mod:`qempc.tomlconf`; errors name the
file, the table and the key.
"""
from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Optional

import dbc
from qempc.tomlconf import Table

from ._toml import dataclass_from_table, is_finite_number, read_table
from .errors import PlantConfigError
from .faults import InjectedFault

__all__ = ["NodeConfig", "LogSettings", "PUBLISHED", "STATE_NAMES"]

#: Messages the node publishes by default.
PUBLISHED: tuple[str, ...] = ("ClutchPosition", "ClutchPressure", "PlantTruth")
#: Names of the full-model state ``[y, v, p_A, p_B, z]`` (keys of ``initial``).
STATE_NAMES: tuple[str, ...] = ("y", "v", "p_A", "p_B", "z")

#: Numeric settings: name -> (may be None, must be > 0 rather than >= 0).
_NUMBERS: dict[str, tuple[bool, bool]] = {
    "dt": (False, True), "sample_time": (True, True), "record_period": (True, True),
    "position_noise": (False, False), "pressure_noise": (False, False),
    "valve_delay": (True, False), "hold_time": (False, True), "command_timeout": (True, True),
    "log_interval": (False, False), "answer_timeout": (False, False), "late_tolerance": (True, False),
}


@dataclass(frozen=True)
class LogSettings:
    """``[log]`` of the plant: the files of ``qempc-plant run/serve --out`` (``truth.csv`` and the
    bus log), crash-safe and rotated like the runtime's logs (same keys as its ``[log]``).

    :param max_bytes: rotate a file when it reaches this size (>= 4096).
    :param backups: rotated files kept per log (0 .. 100000).
    :param flush_every: commit both files every this many samples (>= 1; 100 = 1 s at 10 ms):
        what a crash can lose at most.
    """

    max_bytes: int = 50_000_000
    backups: int = 20
    flush_every: int = 100

    def __post_init__(self) -> None:
        for name, lo, hi in (("max_bytes", 4096, None), ("backups", 0, 100000), ("flush_every", 1, None)):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < lo or \
                    (hi is not None and value > hi):
                bounds = f">= {lo}" if hi is None else f"in {lo} .. {hi}"
                raise PlantConfigError(f"{name}: must be an integer {bounds}, got {value!r}")

    @classmethod
    def from_table(cls, table: Table) -> "LogSettings":
        """From a :class:`qempc.tomlconf.Table` (missing keys: defaults); errors name file, table, key.

        :raises ConfigError: (``table.error``) for an unknown key or an invalid value.
        """
        return dataclass_from_table(cls, table)


@dataclass(frozen=True)
class NodeConfig:
    """Settings of the plant node (``[node]`` of ``configs/plant.toml``); SI units.

    :param dt: internal integration step of the full model [s].
    :param sample_time: base period [s]; None: the shortest cycle time of the
        published messages (10 ms). Every cycle time must be a multiple of it.
    :param record_period: ground-truth row period [s], divides sample_time; None: sample_time.
    :param seed: seed of the sensor noise (None: not reproducible).
    :param position_noise: standard deviation of the position sensor noise [m].
    :param pressure_noise: standard deviation of the pressure sensor noise [Pa].
    :param valve_delay: command-to-valve delay [s]; None: ``ClutchParams.valve_delay``.
    :param hold_time: after the last valid command the last valve state is kept
        this long, then both valves close [s]; must exceed the valve delay.
    :param command_timeout: a command is missing (counted as ``timeout``) when
        no valid one arrived for this long [s]; None: 2.5 ValveCommand cycles.
    :param publish: messages to publish (subset of :data:`PUBLISHED`).
    :param log_interval: at most one warning per reason per this many simulated seconds.
    :param answer_timeout: lockstep clock: wall seconds to wait for each answer.
    :param late_tolerance: realtime clock: lateness counted as overrun [s]; None: Ts/10.
    :param initial: initial state ``{"y", "v", "p_A", "p_B", "z"}``; missing
        entries: released clutch at rest at ambient pressure.
    :param faults: injected faults on the published frames (:class:`InjectedFault`
        or mappings of its fields).
    :param log: the ``[log]`` table of the file (:class:`LogSettings`; not a ``[node]`` key).
    """

    dt: float = 1e-4
    sample_time: Optional[float] = None
    record_period: Optional[float] = 1e-3
    seed: Optional[int] = 0
    position_noise: float = 5e-6
    pressure_noise: float = 200.0
    valve_delay: Optional[float] = None
    hold_time: float = 0.05
    command_timeout: Optional[float] = None
    publish: tuple[str, ...] = PUBLISHED
    log_interval: float = 1.0
    answer_timeout: float = 1.0
    late_tolerance: Optional[float] = None
    initial: Mapping[str, float] = field(default_factory=dict)
    faults: tuple[InjectedFault, ...] = ()
    log: LogSettings = field(default_factory=LogSettings)

    def __post_init__(self) -> None:
        for name, (optional, positive) in _NUMBERS.items():
            self._check_number(name, optional, positive)
        if self.seed is not None and (not isinstance(self.seed, int) or isinstance(self.seed, bool)
                                      or self.seed < 0):
            raise PlantConfigError(f"seed: must be an integer >= 0 or absent, got {self.seed!r}")
        self._check_publish()
        self._check_initial()
        self._check_faults()
        if not isinstance(self.log, LogSettings):
            raise PlantConfigError(f"log: the [log] table of the file, not a [node] key, got {self.log!r}")

    def sample_period(self) -> float:
        """The base period [s]: ``sample_time``, or the shortest DBC cycle time of the published
        messages (the ValveCommand cycle when none is published)."""
        if self.sample_time is not None:
            return self.sample_time
        return min((dbc.cycle_time(name) for name in self.publish), default=dbc.cycle_time("ValveCommand"))

    def rows_per_sample(self) -> int:
        """Ground-truth rows recorded per sample (``sample_period / record_period``, at least 1)."""
        rp = self.record_period if self.record_period is not None else self.sample_period()
        return max(1, round(self.sample_period() / rp))

    def _check_number(self, name: str, optional: bool, positive: bool) -> None:
        value = getattr(self, name)
        if value is None and optional:
            return
        if not is_finite_number(value):
            raise PlantConfigError(f"{name}: must be a finite number, got {value!r}")
        if (value <= 0.0) if positive else (value < 0.0):
            raise PlantConfigError(f"{name}: must be {'>' if positive else '>='} 0, got {value!r}")
        object.__setattr__(self, name, float(value))

    def _check_publish(self) -> None:
        publish = tuple(self.publish) if not isinstance(self.publish, str) else (self.publish,)
        bad = [m for m in publish if m not in PUBLISHED]
        if bad or len(set(publish)) != len(publish):
            raise PlantConfigError(f"publish: messages must be distinct names of {', '.join(PUBLISHED)}, "
                                   f"got {list(publish)!r}")
        object.__setattr__(self, "publish", publish)

    def _check_initial(self) -> None:
        if not isinstance(self.initial, Mapping):
            raise PlantConfigError(f"initial: must be a table, got {self.initial!r}")
        unknown = sorted(set(self.initial) - set(STATE_NAMES))
        if unknown:
            raise PlantConfigError(f"initial: unknown state(s) {', '.join(unknown)} "
                                   f"(expected {', '.join(STATE_NAMES)})")
        for key, value in self.initial.items():
            if not is_finite_number(value):
                raise PlantConfigError(f"initial.{key}: must be a finite number, got {value!r}")
        object.__setattr__(self, "initial", dict(self.initial))

    def _check_faults(self) -> None:
        if not isinstance(self.faults, (list, tuple)):
            raise PlantConfigError(f"faults: must be a list of tables, got {self.faults!r}")
        faults = tuple(f if isinstance(f, InjectedFault) else InjectedFault.from_mapping(f, f"faults[{i}]")
                       for i, f in enumerate(self.faults))
        object.__setattr__(self, "faults", faults)

    def replace(self, **changes: Any) -> "NodeConfig":
        """A copy with some settings changed (validated again)."""
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_table(cls, table: Table) -> "NodeConfig":
        """From a :class:`qempc.tomlconf.Table` (missing keys: defaults); errors name file, table, key.

        :raises ConfigError: (``table.error``) for an unknown key or an invalid value.
        """
        return dataclass_from_table(cls, table)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], source: str = "<config>") -> "NodeConfig":
        """From a mapping of field names (``faults``: list of tables).

        :raises PlantConfigError: for an unknown key or an invalid value.
        """
        return cls.from_table(Table(values, "node", source, error=PlantConfigError))

    @classmethod
    def from_toml(cls, path: str | os.PathLike, table: str = "node", *,
                  strict: bool = False) -> "NodeConfig":
        """Load ``[node]`` (with ``[node.initial]`` and ``[[node.faults]]``) of a TOML file.

        ``strict=False``: a missing table reads as the defaults. ``strict=True``
        (what ``qempc-plant --node-config`` uses): the file must hold ``[node]``
        and nothing but ``[log]``, so that the wrong kind of file is refused. The
        ``[log]`` table (if any) becomes :attr:`log`.

        :raises PlantConfigError: if the file cannot be read or parsed, for a missing ``[node]`` or
            another table (``strict``), an unknown key or an invalid value (named).
        """
        allowed = (table, "log") if strict else None
        config = cls.from_table(read_table(path, table, "plant node config", PlantConfigError,
                                           allowed=allowed))
        logs = read_table(path, "log", "plant node config", PlantConfigError)
        return config.replace(log=LogSettings.from_table(logs))
