"""qempc-partition: the whole pipeline through the CLI on the small instance, and its errors."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from partition_tools.cli import main
from runtime.tree import TreeArtifact

from support import ROOT
DI_CONFIG = ROOT / "configs" / "double_integrator.toml"


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "di.npz"
    rc = main(["build", "--config", str(DI_CONFIG), "--out", str(out), "--workers", "2", "--no-progress",
               "--set", "tolerance.eps_a=0.02", "--set", "builder.max_depth=12"])
    assert rc == 0
    return out


def test_build_writes_artifact_and_removes_checkpoint(built, capsys):
    tree = TreeArtifact.load(built)
    assert tree.settings["tolerance"]["eps_a"] == 0.02 and tree.settings["builder"]["max_depth"] == 12
    assert tree.depth <= 12 and tree.n_leaves > 20
    assert not built.with_name("di.ckpt.npz").exists()


def test_inspect_json(built, capsys):
    assert main(["inspect", str(built), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    for key in ("regions", "depth", "feasible_regions", "infeasible_regions", "eps_histogram", "size_bytes",
                "build_time_s", "settings"):
        assert key in s
    tree = TreeArtifact.load(built)
    assert s["regions"] == tree.n_leaves and s["depth"] == tree.depth
    assert s["feasible_regions"] + s["infeasible_regions"] == s["regions"]
    assert s["size_bytes"] == built.stat().st_size
    assert sum(b["count"] for b in s["eps_histogram"]) == s["feasible_regions"]
    assert main(["inspect", str(built)]) == 0
    assert "regions" in capsys.readouterr().out


def test_validate_json(built, capsys):
    assert main(["validate", str(built), "--samples", "10", "--workers", "1",
                 "--config", str(ROOT / "configs" / "clutch.toml")]) == 2  # another problem
    assert "problem hash" in capsys.readouterr().err
    assert main(["validate", str(built), "--samples", "400", "--json", "--workers", "1"]) == 0
    res = json.loads(capsys.readouterr().out)
    for key in ("samples", "feasible_points", "feasible_fraction", "within_tolerance_fraction",
                "leaf_feasible_fraction", "first_move_equal_fraction", "compressed",
                "error_quantiles", "worst_points"):
        assert key in res
    assert res["samples"] == 400
    assert 0.5 < res["feasible_fraction"] <= 1.0
    assert 0.0 < res["within_tolerance_fraction"] <= res["feasible_fraction"]
    assert res["error_quantiles"]["q50"] <= res["error_quantiles"]["max"]


def test_plot_and_export_c(built, tmp_path, capsys):
    png = tmp_path / "slice.png"
    assert main(["plot", str(built), "--out", str(png)]) == 0  # a 2-D tree: nothing to fix
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["export-c", str(built), "--out", str(tmp_path / "c")]) == 0
    src = (tmp_path / "c" / "qempc_tree.c").read_text()
    assert "qempc_tree_lookup" in src


def test_errors_exit_2_without_traceback(built, tmp_path, capsys):
    cases = [
        ["inspect", str(tmp_path / "missing.npz")],
        ["build", "--config", str(tmp_path / "none.toml"), "--out", str(tmp_path / "x.npz")],
        ["build", "--config", str(DI_CONFIG), "--out", str(tmp_path / "x.npz"), "--set", "builder.split_rule='x'"],
        ["build", "--config", str(DI_CONFIG), "--out", str(tmp_path / "x.npz"), "--set", "nonsense"],
        ["plot", str(built), "--slice", "w=1", "--out", str(tmp_path / "p.png")],
        ["plot", str(built), "--slice", "v=9", "--out", str(tmp_path / "p.png")],
    ]
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(built.read_bytes()[:200])
    cases.append(["validate", str(corrupt)])
    for argv in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("qempc-partition: error: ") and "Traceback" not in err, (argv, err)
    bad = tmp_path / "bad.toml"
    bad.write_text((DI_CONFIG.read_text()).replace("max_depth = 14", "max_depth = -1"))
    assert main(["build", "--config", str(bad), "--out", str(tmp_path / "x.npz")]) == 2
    assert "max_depth" in capsys.readouterr().err


def test_help_documents_every_subcommand():
    out = subprocess.run([sys.executable, "-m", "partition_tools", "--help"], capture_output=True, text=True,
                         check=True).stdout
    for cmd in ("build", "inspect", "validate", "compress", "plot", "export-c"):
        assert cmd in out
    out = subprocess.run([sys.executable, "-m", "partition_tools", "build", "--help"], capture_output=True,
                         text=True, check=True).stdout
    for opt in ("--config", "--out", "--workers", "--resume", "--checkpoint", "--set"):
        assert opt in out


def test_closed_pipe_ends_quietly():
    """``qempc-partition inspect TREE | head -1``: the reader is gone, no traceback, status 0."""
    proc = subprocess.Popen([sys.executable, "-m", "partition_tools", "inspect", str(ROOT / "trees" / "clutch.npz")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT)
    proc.stdout.close()  # before the command writes anything
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 0, err
    assert err == ""


@pytest.mark.parametrize("argv", [
    ["build", "--config", str(DI_CONFIG), "--out", "x.npz", "--workers", "0"],
    ["build", "--config", str(DI_CONFIG), "--out", "x.npz", "--wave-size", "-3"],
    ["validate", "tree.npz", "--samples", "0"],
    ["validate", "tree.npz", "--seed", "-1"],
])
def test_bad_numbers_are_usage_errors(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert "must be >=" in capsys.readouterr().err


def test_verbosity_option(built, capsys):
    assert main(["-v", "inspect", str(built), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["regions"] > 0


def test_build_compress_writes_the_compressed_tree_and_keeps_the_full_one(tmp_path, built):
    out = tmp_path / "di.npz"
    rc = main(["build", "--config", str(DI_CONFIG), "--out", str(out), "--workers", "1", "--no-progress",
               "--compress", "--set", "tolerance.eps_a=0.02", "--set", "builder.max_depth=12"])
    assert rc == 0
    full, small = TreeArtifact.load(tmp_path / "di-full.npz"), TreeArtifact.load(out)
    plain = TreeArtifact.load(built)   # the same partition as without --compress
    for name in ("split_dim", "split_value", "left", "right", "leaf_u", "leaf_sequence", "leaf_feasible"):
        assert np.array_equal(getattr(full, name), getattr(plain, name)), name
    assert small.n_leaves < full.n_leaves and small.depth <= full.depth
    assert small.stats["compressed"]["from_checksum"] == full.checksum
    rng = np.random.default_rng(0)
    X = full.box_lo + rng.random((2000, full.box_lo.size)) * (full.box_hi - full.box_lo)
    a, b = full.evaluate_many(X), small.evaluate_many(X)
    assert np.array_equal(full.leaf_u[a], small.leaf_u[b])
    assert np.array_equal(full.leaf_feasible[a], small.leaf_feasible[b])


@pytest.mark.slow
def test_build_on_a_local_dask_cluster_of_worker_processes_gives_the_same_tree(tmp_path, built):
    pytest.importorskip("dask.distributed")
    out = tmp_path / "di.npz"
    rc = main(["build", "--config", str(DI_CONFIG), "--out", str(out), "--scheduler", "local:2",
               "--no-progress", "--set", "tolerance.eps_a=0.02", "--set", "builder.max_depth=12"])
    assert rc == 0
    a, b = TreeArtifact.load(out), TreeArtifact.load(built)
    for name in ("split_dim", "split_value", "left", "right", "leaf_u", "leaf_sequence", "leaf_feasible"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_build_with_a_bad_scheduler_is_a_one_line_error(tmp_path, capsys):
    rc = main(["build", "--config", str(DI_CONFIG), "--out", str(tmp_path / "x.npz"), "--scheduler", "local:0",
               "--no-progress"])
    assert rc == 2 and "local:N" in capsys.readouterr().err
