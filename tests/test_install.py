"""A vehicle install: ``pip install <checkout>`` (no extras) in a fresh venv, used from a
directory outside the checkout (the shipped configs and tree are package data)."""
from __future__ import annotations

import json
import subprocess
import venv
from pathlib import Path

import pytest

from support import ROOT
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def vehicle_env(tmp_path_factory) -> Path:
    env = tmp_path_factory.mktemp("vehicle") / "venv"
    venv.create(env, with_pip=True)
    py = env / "bin" / "python"
    proc = subprocess.run([str(py), "-m", "pip", "install", "--quiet", str(ROOT)], capture_output=True,
                          text=True, timeout=900)
    if proc.returncode != 0:
        pytest.skip(f"pip install failed (no package index?): {proc.stderr[-300:]}")
    return env


def _run(env: Path, cwd: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(env / "bin" / args[0]), *args[1:]], cwd=cwd, capture_output=True,
                          text=True, timeout=300)


def test_the_vehicle_install_has_no_offline_extras(vehicle_env, tmp_path):
    out = subprocess.run([str(vehicle_env / "bin" / "python"), "-c",
                          "import importlib.util as u; print([m for m in ('numba', 'scipy', 'matplotlib') "
                          "if u.find_spec(m)])"], capture_output=True, text=True, cwd=tmp_path)
    assert out.stdout.strip() == "[]"


def test_check_and_a_3_s_bench_run_work_outside_the_checkout(vehicle_env, tmp_path):
    files = _run(vehicle_env, tmp_path, "python", "-c", "import qempc.paths as p; print(p.tree())")
    tree = Path(files.stdout.strip())
    assert tree.is_file() and ROOT not in tree.parents
    check = _run(vehicle_env, tmp_path, "qempc-runtime", "check", "--tree", str(tree))
    assert check.returncode == 0, check.stderr
    assert json.loads(check.stdout)["regions"] > 1000
    run = _run(vehicle_env, tmp_path, "qempc-hil", "run", "--profile", "clutch-typical",   # the shipped tree
               "--duration", "3", "--clock", "lockstep", "--out", str(tmp_path / "run"))
    assert run.returncode == 0, run.stderr
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["cycles"] == 301 and metrics["constraint_violations"] == 0


def test_files_lists_and_copies_the_installed_dbc(vehicle_env, tmp_path):
    files = _run(vehicle_env, tmp_path, "qempc-runtime", "files")
    dbc_line = [ln for ln in files.stdout.splitlines() if ln.strip().endswith("clutch.dbc")]
    assert files.returncode == 0 and len(dbc_line) == 1 and ROOT not in Path(dbc_line[0].strip()).parents
    copy = _run(vehicle_env, tmp_path, "qempc-runtime", "files", "--copy", str(tmp_path / "mine"))
    assert copy.returncode == 0, copy.stderr
    assert (tmp_path / "mine" / "dbc" / "clutch.dbc").read_bytes() == (ROOT / "dbc" / "clutch.dbc").read_bytes()


def test_offline_commands_name_the_extra_to_install(vehicle_env, tmp_path):
    build = _run(vehicle_env, tmp_path, "qempc-partition", "build", "--config", "clutch.toml",
                 "--out", str(tmp_path / "t.npz"))
    assert build.returncode != 0
    assert "qempc[tools]" in build.stderr and "Traceback" not in build.stderr
    assert len(build.stderr.strip().splitlines()) <= 2
