"""The problem instances, and the dispatch of a config on its ``[problem] name``.

=====================  ==================================================  ============================
``[problem] name``     module                                              constructor
=====================  ==================================================  ============================
``clutch``             :mod:`partition_tools.problems.clutch`              :func:`clutch_problem`
``double_integrator``  :mod:`partition_tools.problems.double_integrator`   :func:`double_integrator_problem`
=====================  ==================================================  ============================

:func:`load_problem` (a TOML file), :func:`problem_from_config` (a parsed
config) and :func:`problem_of` (the runtime's ``ProblemConfig``) read the
``[plant]`` and ``[problem]`` tables once and hand them to
the instance named by ``[problem] name``; other tables ([tolerance],
[builder], ...) are ignored here. A new built-in instance is a module with a
``from_tables(tables) -> Problem`` function, listed in :data:`PROBLEMS`.

User-defined problems (no change to this package)
-------------------------------------------------
Instead of ``name``, ``[problem]`` may give ``model = "module:factory"``
(``module`` a dotted import path, ``factory`` an attribute of it, dotted
attributes allowed)::

    [problem]
    model = "tank:problem"     # examples/tank/tank.py, function problem
    Ts = 1.0
    ...

``factory(tables: ProblemTables) -> Problem`` is called exactly like the
built-in ``from_tables``: it reads its keys from ``tables.problem`` (the
``model`` key is already consumed) and ``tables.plant_table()``, and builds
the problem with :func:`~partition_tools.problem.make_problem`, its kernels
with :func:`~partition_tools.problem.module_kernels` (functions ``init``,
``step``, ... of its module) or :func:`~partition_tools.problem.compile_kernels`;
see ``examples/tank/tank.py``. The problem's ``name`` is the one the factory
gives (``spec["name"]``); ``name`` and ``model`` together are refused.

Where the module is found: the normal ``sys.path`` (installed packages,
``PYTHONPATH``, the current directory under ``python -m``) and then the
directory of the TOML file, which is put on ``sys.path`` (and on
``PYTHONPATH``, so worker processes find it too) when the config was read
from a file. A config without a file (a parsed dict, a tree header) only
sees ``sys.path``: pass ``--config`` or set ``PYTHONPATH``.

Every failure is a :class:`~partition_tools.errors.PartitionConfigError` naming the
file and key: module not importable, attribute missing or not callable,
factory raising, a result that is not a :class:`Problem`, a kernel with the
wrong number of arguments or that numba cannot compile with its signature.
"""
from __future__ import annotations

import dataclasses
import importlib
import os
import sys
from collections.abc import Callable, Mapping
from typing import Any

from runtime.config import ProblemConfig

from ..errors import PartitionConfigError
from ..problem import Problem, ProblemTables, read_problem_tables
from . import clutch, double_integrator
from .clutch import clutch_problem
from .double_integrator import DOUBLE_INTEGRATOR_CONFIG, double_integrator_problem

__all__ = ["PROBLEMS", "load_problem", "resolve_model", "problem_from_config", "problem_from_tables", "problem_of",
           "clutch_problem", "double_integrator_problem", "DOUBLE_INTEGRATOR_CONFIG"]

#: ``[problem] name`` -> ``from_tables`` of the instance.
PROBLEMS: dict[str, Callable[[ProblemTables], Problem]] = {
    clutch.NAME: clutch.from_tables,
    double_integrator.NAME: double_integrator.from_tables,
}


def _config_dir(source: str) -> str | None:
    """The directory of the config file ``source`` (None: not a file)."""
    if source and os.path.isfile(source):
        return os.path.dirname(os.path.abspath(source))
    return None


def _add_search_dir(directory: str) -> None:
    """Put ``directory`` on ``sys.path`` and ``PYTHONPATH`` (for worker processes)."""
    if directory not in sys.path:
        sys.path.insert(0, directory)
    parts = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    if directory not in parts:
        os.environ["PYTHONPATH"] = os.pathsep.join([directory, *parts])


def resolve_model(model: Any, tables: ProblemTables) -> Callable[[ProblemTables], Problem]:
    """The factory named by ``[problem] model = "module:attr"`` (see the module doc).

    :raises PartitionConfigError: if ``model`` is not ``"module:attr"``, the module cannot be
        imported, or the attribute is missing or not callable.
    """
    t = tables.problem
    if not isinstance(model, str) or model.count(":") != 1:
        raise t.err("model", f"must be a string \"module:factory\" (e.g. \"tank:problem\"), got {model!r}")
    mod_name, attr = (part.strip() for part in model.split(":"))
    if not mod_name or not attr:
        raise t.err("model", f"must be \"module:factory\" with both parts non-empty, got {model!r}")
    try:
        module = importlib.import_module(mod_name)
    except ModuleNotFoundError as exc:
        directory = _config_dir(tables.source)
        if exc.name is None or mod_name.split(".")[0] != exc.name.split(".")[0] or directory is None:
            raise t.err("model", f"cannot import module {mod_name!r}: {exc}" + (
                "" if directory else " (not on sys.path; set PYTHONPATH or pass the TOML file)")) from exc
        _add_search_dir(directory)
        try:
            module = importlib.import_module(mod_name)
        except Exception as exc2:
            raise t.err("model", f"cannot import module {mod_name!r} (searched sys.path and {directory}): "
                                 f"{type(exc2).__name__}: {exc2}") from exc2
    except Exception as exc:
        raise t.err("model", f"importing module {mod_name!r} failed: {type(exc).__name__}: {exc}") from exc
    obj: Any = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise t.err("model", f"module {mod_name!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise t.err("model", f"{model!r} is not callable (a {type(obj).__name__}); it must be a function "
                             "factory(tables) -> Problem")
    return obj


def _user_problem(tables: ProblemTables) -> Problem:
    t = tables.problem
    model = t.raw("model")
    if t.has("name"):
        raise t.err("name", "give either name (a built-in problem) or model (a user factory), not both")
    factory = resolve_model(model, tables)
    try:
        problem = factory(tables)
    except PartitionConfigError as exc:
        if str(exc).startswith(f"{tables.source}:"):
            raise
        raise t.err("model", f"factory {model!r}: {exc}") from exc  # e.g. a kernel that does not compile
    except Exception as exc:
        raise t.err("model", f"factory {model!r} raised {type(exc).__name__}: {exc}") from exc
    if not isinstance(problem, Problem):
        raise t.err("model", f"factory {model!r} returned {type(problem).__name__}, not a "
                             "partition_tools.problem.Problem")
    if not isinstance(problem.name, str) or not problem.name:
        raise t.err("model", f"factory {model!r} returned a Problem without a name")
    if problem.spec.get("model") != model:  # the resolved definition names its factory
        problem = dataclasses.replace(problem, spec={**problem.spec, "model": model})
    return problem


def problem_from_tables(tables: ProblemTables) -> Problem:
    """The problem of ``[problem] name`` (built-in) or ``[problem] model`` (user factory).

    :raises PartitionConfigError: for a missing or unknown ``name``, both ``name`` and ``model``,
        a factory that cannot be resolved or fails, or a bad key of the problem's tables.
    """
    if tables.problem.has("model"):
        return _user_problem(tables)
    name = tables.problem.raw("name", None)
    known = ", ".join(sorted(PROBLEMS))
    if name is None:
        raise tables.problem.err("name", f"missing required key (one of {known}), or model = \"module:factory\"")
    if not isinstance(name, str) or name not in PROBLEMS:
        raise tables.problem.err("name", f"unknown problem {name!r} (known: {known})")
    return PROBLEMS[name](tables)


def problem_from_config(config: Mapping[str, Any], source: str = "<config>") -> Problem:
    """Build the problem named by ``config["problem"]["name"]`` from a parsed config dict.

    :raises PartitionConfigError: as :func:`problem_from_tables`, or if ``[problem]`` is missing.
    """
    return problem_from_tables(read_problem_tables(config, source))


def problem_of(config: ProblemConfig) -> Problem:
    """The problem of the runtime's problem config: its raw ``[plant]`` and ``[problem]`` tables
    (those the tree's problem hash covers), errors naming its file."""
    return problem_from_config({"plant": dict(config.plant), "problem": dict(config.problem)}, config.source)


def load_problem(path: str | os.PathLike) -> Problem:
    """Load the problem of a TOML file with ``[plant]`` and ``[problem]`` tables.

    :raises PartitionConfigError: naming the file, table and key, for a file that cannot be
        read or a problem that cannot be built (:func:`problem_from_tables`).
    """
    return problem_from_tables(read_problem_tables(path))
