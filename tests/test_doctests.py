"""The examples in the docstrings run, and say what they show.

Every module listed here has doctests on its public entry points (short,
deterministic, no tree build); each is run with the standard library's
:mod:`doctest`. A module is listed only if it has examples, and the test
fails if it has none (``attempted > 0``), so an example cannot disappear
silently. Add a module here when you give it doctests.
"""
from __future__ import annotations

import doctest
import importlib
import io

import pytest

#: Modules whose docstrings hold examples.
MODULES = (
    "dbc",
    "dbc.codec",
    "dbc.contract",
    "qempc.tomlconf",
    "qempc.cli",
    "qempc.paths",
    "qempc.logfiles",
    "plant_emulator.params",
    "plant_emulator.physics",
    "plant_emulator.scenarios",
    "plant_emulator.clock",
    "plant_emulator.faults",
    "runtime.contract",
    "runtime.derivative",
    "runtime.signal_loop",
    "runtime.stats",
    "runtime.cyclelog",
    "runtime.status",
    "runtime.rt",
    "hil.profiles",
    "hil.report",
    "hil.cli",
    "partition_tools.points",
    "partition_tools.algorithm",
    "partition_tools.build_config",
    "partition_tools.checkpoint",
    "partition_tools.plot",
    "partition_tools.simulate",
    "partition_tools.simulate_plot",
)

OPTIONS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE


@pytest.mark.parametrize("name", MODULES)
def test_doctests(name: str) -> None:
    module = importlib.import_module(name)
    out = io.StringIO()
    runner = doctest.DocTestRunner(optionflags=OPTIONS, verbose=False)
    for test in doctest.DocTestFinder().find(module, name):
        runner.run(test, out=out.write)
    result = runner.summarize(verbose=False)
    assert result.attempted > 0, f"{name} has no doctests: add some or drop it from MODULES"
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples of {name} failed:\n{out.getvalue()}"
