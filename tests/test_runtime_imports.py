"""Dependency direction: the runtime never imports the plant emulator or the partition tools.

Each check runs in a fresh interpreter and inspects ``sys.modules`` after the import.
``runtime.hil`` is the documented exception, and even it imports the emulator only
when :func:`runtime.hil.run_hil` runs.
"""
from __future__ import annotations

import subprocess
import sys

import pytest

from test_runtime_support import ROOT

FORBIDDEN = ("plant_emulator", "partition_tools")
HEAVY = ("numba", "scipy", "matplotlib", "casadi", "dask", "tqdm")


def _loaded_after(statement: str) -> set[str]:
    code = (f"import sys\n{statement}\n"
            "print(' '.join(sorted({m.split('.')[0] for m in sys.modules})))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                         check=True)
    return set(out.stdout.split())


@pytest.mark.parametrize("module", ["runtime", "runtime.controllers", "runtime.loop", "runtime.cli",
                                    "runtime.estimator", "runtime.hil", "runtime.tree", "runtime.relay"])
def test_runtime_modules_do_not_import_emulator_or_tools(module):
    loaded = _loaded_after(f"import {module}")
    assert not loaded & set(FORBIDDEN), f"{module} imported {sorted(loaded & set(FORBIDDEN))}"
    assert not loaded & set(HEAVY), f"{module} imported {sorted(loaded & set(HEAVY))}"


def test_building_a_loop_and_parsing_the_cli_stays_clean():
    loaded = _loaded_after(
        "import can, runtime.cli as cli, runtime.loop as L, runtime.controllers as C, runtime.config as K\n"
        "cli.build_parser().parse_args(['run', '--tree', 'x.npz', '-i', 'virtual'])\n"
        "import sys; sys.path.insert(0, 'tests')\n"
        "from test_runtime_support import tiny_tree\n"
        "bus = can.Bus(interface='virtual', channel='imports')\n"
        "loop = L.ControlLoop(bus, C.ExplicitController(tiny_tree()), K.load_problem_config('configs/clutch.toml'))\n"
        "loop.service(0.0); loop.service(0.02); loop.close(); bus.shutdown()")
    assert not loaded & set(FORBIDDEN + HEAVY), sorted(loaded & set(FORBIDDEN + HEAVY))
