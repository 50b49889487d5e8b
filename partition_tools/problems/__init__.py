"""The problem instances, and the dispatch of a config on its ``[problem] name``.

=====================  ==================================================  ============================
``[problem] name``     module                                              constructor
=====================  ==================================================  ============================
``clutch``             :mod:`partition_tools.problems.clutch`              :func:`clutch_problem`
``double_integrator``  :mod:`partition_tools.problems.double_integrator`   :func:`double_integrator_problem`
=====================  ==================================================  ============================

:func:`load_problem` (a TOML file) and :func:`problem_from_config` (a parsed
config) read the ``[plant]`` and ``[problem]`` tables once and hand them to
the instance named by ``[problem] name``; other tables ([tolerance],
[builder], ...) are ignored here. A new instance is a module with a
``from_tables(tables) -> Problem`` function, listed in :data:`PROBLEMS`.
"""
from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from typing import Any

from ..problem import Problem, ProblemTables, read_problem_tables
from . import clutch, double_integrator
from .clutch import clutch_problem
from .double_integrator import DOUBLE_INTEGRATOR_CONFIG, double_integrator_problem

__all__ = ["PROBLEMS", "load_problem", "problem_from_config", "problem_from_tables",
           "clutch_problem", "double_integrator_problem", "DOUBLE_INTEGRATOR_CONFIG"]

#: ``[problem] name`` -> ``from_tables`` of the instance.
PROBLEMS: dict[str, Callable[[ProblemTables], Problem]] = {
    clutch.NAME: clutch.from_tables,
    double_integrator.NAME: double_integrator.from_tables,
}


def problem_from_tables(tables: ProblemTables) -> Problem:
    """The problem named by ``[problem] name`` of tables read by ``read_problem_tables``."""
    name = tables.problem.raw("name", None)
    known = ", ".join(sorted(PROBLEMS))
    if name is None:
        raise tables.problem.err("name", f"missing required key (one of {known})")
    if not isinstance(name, str) or name not in PROBLEMS:
        raise tables.problem.err("name", f"unknown problem {name!r} (known: {known})")
    return PROBLEMS[name](tables)


def problem_from_config(config: Mapping[str, Any], source: str = "<config>") -> Problem:
    """Build the problem named by ``config["problem"]["name"]`` from a parsed config dict."""
    return problem_from_tables(read_problem_tables(config, source))


def load_problem(path: str | os.PathLike) -> Problem:
    """Load the problem of a TOML file with ``[plant]`` and ``[problem]`` tables.

    Errors raise :class:`~partition_tools.errors.ConfigError` naming the file,
    table and key.
    """
    return problem_from_tables(read_problem_tables(path))
