"""[problem] model = "module:factory": a user-defined problem (examples/tank) through the CLI."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from partition_tools.errors import PartitionConfigError
from partition_tools.problem import Problem
from partition_tools.problems import load_problem

from support import ROOT
TANK = ROOT / "examples" / "tank" / "tank.toml"


def cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = str(ROOT)  # the package only; tank.py is found next to tank.toml
    return subprocess.run([sys.executable, "-m", "partition_tools", *args], capture_output=True, text=True,
                          cwd=cwd or ROOT, env=env, timeout=300)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    d = tmp_path_factory.mktemp("tank")
    out = d / "tank.npz"
    r = cli("build", "--config", str(TANK), "--out", str(out), "--workers", "1", "--no-progress", cwd=d)
    assert r.returncode == 0, r.stderr
    return out


def test_load_problem_from_toml_directory():
    p = load_problem(TANK)
    assert isinstance(p, Problem) and p.name == "tank" and p.spec["model"] == "tank:problem"
    assert p.param_names == ("h", "r") and p.levels.tolist() == [0, 1] and p.horizon == 6


def test_build_inspect_validate_export(built, tmp_path):
    r = cli("inspect", str(built), "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["regions"] > 1 and s["depth"] <= 10
    r = cli("validate", str(built), "--samples", "200", "--json", "--workers", "1", "--config", str(TANK))
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["samples"] == 200
    assert res["leaf_feasible_fraction"] == 1.0  # every feasible point lies in a K_0-feasible region
    assert res["points_in_feasible_leaves_K0_infeasible"] == 0
    assert res["within_tolerance_fraction"] > 0.9
    out = tmp_path / "c"
    r = cli("export-c", str(built), "--out", str(out))
    assert r.returncode == 0, r.stderr
    c_files = list(out.glob("*.c"))
    assert c_files
    if shutil.which("gcc"):
        g = subprocess.run(["gcc", "-std=c99", "-c", str(c_files[0]), "-o", str(tmp_path / "t.o")],
                           capture_output=True, text=True)
        assert g.returncode == 0, g.stderr


BAD_FACTORIES = '''
from partition_tools.problem import make_problem, compile_kernels
not_callable = 3
def wrong_type(tables):
    return {"name": "x"}
def bad_kernel(tables):
    import tank
    def step(s, u, theta, s_out):
        s_out[0] = s.nonexistent_attribute
    return compile_kernels(init=tank.init, step=step, stage_state=tank.stage_state,
                           stage_input=tank.stage_input, terminal=tank.terminal, output=tank.output,
                           reference=tank.reference)
def bad_arity(tables):
    import tank
    return compile_kernels(init=tank.init, step=lambda s, u: None, stage_state=tank.stage_state,
                           stage_input=tank.stage_input, terminal=tank.terminal, output=tank.output,
                           reference=tank.reference)
'''


@pytest.mark.parametrize("model, needle", [
    ("no_such_module_xyz:problem", "cannot import module 'no_such_module_xyz'"),
    pytest.param("tank:no_such_factory", "has no attribute 'no_such_factory'", marks=pytest.mark.slow),
    ("badfac:not_callable", "is not callable"),
    pytest.param("badfac:wrong_type", "returned dict, not a partition_tools.problem.Problem", marks=pytest.mark.slow),
    ("badfac:bad_kernel", "kernel 'step'"),
    pytest.param("badfac:bad_arity", "kernel 'step'", marks=pytest.mark.slow),
    pytest.param("tank", "must be a string \"module:factory\"", marks=pytest.mark.slow),
])
def test_bad_model_is_one_line_config_error(tmp_path, model, needle):
    shutil.copy(TANK.with_name("tank.py"), tmp_path / "tank.py")
    (tmp_path / "badfac.py").write_text(BAD_FACTORIES)
    cfg = tmp_path / "bad.toml"
    cfg.write_text(TANK.read_text().replace('model = "tank:problem"', f'model = "{model}"'))
    r = cli("build", "--config", str(cfg), "--out", str(tmp_path / "x.npz"), "--workers", "1", "--no-progress")
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "[problem] model" in lines[0], r.stderr
    with pytest.raises(PartitionConfigError):
        load_problem(cfg)


def test_name_and_model_together_refused(tmp_path):
    cfg = tmp_path / "t.toml"
    shutil.copy(TANK.with_name("tank.py"), tmp_path / "tank.py")
    cfg.write_text(TANK.read_text().replace('model = "tank:problem"', 'model = "tank:problem"\nname = "tank"'))
    with pytest.raises(PartitionConfigError, match="either name"):
        load_problem(cfg)
