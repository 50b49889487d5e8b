"""What a partition build depends on: the four raw tables of a config.

A :class:`BuildConfig` holds the ``[plant]``, ``[problem]``, ``[tolerance]``
and ``[builder]`` tables as written (their hashes are the artifact's
``problem_hash`` and ``settings_hash``) and makes the :class:`Problem` and the
Algorithm 1 :class:`~partition_tools.algorithm.Settings` from them.
"""
from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from qempc.tomlconf import read_toml
from runtime.hashing import problem_hash, settings_hash

from .algorithm import Settings
from .errors import PartitionConfigError
from .problem import Problem, read_problem_tables
from .problems import problem_from_tables

__all__ = ["BuildConfig", "load_build_config", "TABLES"]

#: The tables of a build config, in file order.
TABLES = ("plant", "problem", "tolerance", "builder")


@dataclass(frozen=True)
class BuildConfig:
    """The four raw TOML tables a build depends on (``source``: the file, for messages)."""

    plant: dict
    problem: dict
    tolerance: dict
    builder: dict
    source: str = "<config>"

    @classmethod
    def from_mapping(cls, cfg: Mapping[str, Any], source: str = "<config>") -> "BuildConfig":
        """From a parsed config (other tables are ignored).

        :raises PartitionConfigError: naming ``source`` if ``[problem]`` is missing or a
            build table is not a table.

        >>> cfg = BuildConfig.from_mapping({"problem": {"horizon": 3}, "notes": {}}, "demo.toml")
        >>> cfg.problem, cfg.builder, cfg.source
        ({'horizon': 3}, {}, 'demo.toml')
        >>> BuildConfig.from_mapping({"plant": {}}, "demo.toml")
        Traceback (most recent call last):
        ...
        partition_tools.errors.PartitionConfigError: demo.toml: missing table [problem]
        """
        for key in TABLES:
            if key in cfg and not isinstance(cfg[key], Mapping):
                raise PartitionConfigError(f"{source}: [{key}] must be a table")
        if "problem" not in cfg:
            raise PartitionConfigError(f"{source}: missing table [problem]")
        return cls(plant=dict(cfg.get("plant", {})), problem=dict(cfg["problem"]),
                   tolerance=dict(cfg.get("tolerance", {})), builder=dict(cfg.get("builder", {})),
                   source=source)

    @classmethod
    def from_toml(cls, path: str | os.PathLike) -> "BuildConfig":
        """From a TOML file.

        :raises PartitionConfigError: naming the file if it is missing, not valid TOML or
            lacks ``[problem]``.
        """
        return cls.from_mapping(read_toml(path, "config", error=PartitionConfigError), str(path))

    def replace(self, **tables: Mapping[str, Any]) -> "BuildConfig":
        """A copy with some tables replaced (e.g. a sub-box or a coarser tolerance)."""
        d = {"plant": self.plant, "problem": self.problem, "tolerance": self.tolerance,
             "builder": self.builder}
        d.update({k: dict(v) for k, v in tables.items()})
        return BuildConfig(source=self.source, **d)

    @property
    def problem_tables(self) -> dict:
        """``{"plant": ..., "problem": ...}`` (what the workers rebuild the problem from)."""
        return {"plant": dict(self.plant), "problem": dict(self.problem)}

    @property
    def problem_hash(self) -> str:
        """sha256 of ``[plant]`` and ``[problem]`` (:func:`runtime.hashing.problem_hash`)."""
        return problem_hash(self.plant, self.problem)

    @property
    def settings_hash(self) -> str:
        """sha256 of ``[tolerance]`` and ``[builder]`` (:func:`runtime.hashing.settings_hash`)."""
        return settings_hash(self.tolerance, self.builder)

    def make_problem(self) -> Problem:
        """The problem of ``[plant]`` and ``[problem]``.

        :raises PartitionConfigError: naming ``source``, table and key of an invalid setting.
        """
        return problem_from_tables(read_problem_tables(self.problem_tables, self.source))

    def make_settings(self, n_dim: int) -> Settings:
        """The Algorithm 1 settings of ``[tolerance]`` and ``[builder]``.

        :raises PartitionConfigError: naming ``source``, table and key of an invalid setting.
        """
        return Settings.from_tables(self.tolerance, self.builder, n_dim, self.source)


def load_build_config(path: str | os.PathLike) -> BuildConfig:
    """Read a TOML config with [plant], [problem], [tolerance] and [builder] tables.

    :raises PartitionConfigError: as :meth:`BuildConfig.from_toml`.
    """
    return BuildConfig.from_toml(path)
