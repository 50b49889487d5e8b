"""``qempc-runtime`` for real users (issue 10 sections 2-3, issue 9 "Bad input"): the status line,
errors with the next step, ``check`` with the shipped tree or a tree of another problem,
``files``, bad files through the CLI, a true last line when a log could not be written."""
from __future__ import annotations

import argparse
import errno
import json
import os
import random

import can
import can.cli
import pytest

import qempc.cli
import qempc.paths
import qempc.logfiles
from dbc.codec import Fault
from runtime import cli
from runtime.cyclelog import COLUMNS
from runtime.status import StatusLine, fault_names
from support import ROOT, SHIPPED_TREE


def run_cli(capsys, *argv):
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def one_line_error(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("qempc-runtime: error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# ------------------------------------------------------------------------ check
def test_check_without_tree_uses_the_shipped_tree(capsys):
    code, out, err = run_cli(capsys, "check")
    assert code == 0, err
    info = json.loads(out)
    assert info["tree"] == str(qempc.paths.tree()) and info["regions"] > 1000


def test_check_takes_the_shipped_preview_tree_with_its_config(capsys):
    """The 5-entry clutch tree (x~ = [e, v, p_A, r, dr]) is the clutch's: checked against its
    config, refused against the constant-reference one by the hash, not as another problem."""
    tree, cfg = ROOT / "trees" / "clutch-preview.npz", ROOT / "configs" / "clutch-preview.toml"
    code, out, err = run_cli(capsys, "check", "--tree", str(tree), "--config", str(cfg))
    assert code == 0, err
    info = json.loads(out)
    assert info["matches"] == str(cfg) and info["regions"] > 10000
    code, out, err = run_cli(capsys, "check", "--tree", str(tree), "--config", str(ROOT / "configs" / "clutch.toml"))
    assert code == 2 and "problem hash" in one_line_error(err) and "clutch-specific" not in err


@pytest.fixture(scope="module")
def di_tree(tmp_path_factory):
    """The double-integrator tree, built through the partition CLI (small depth: ~1 s)."""
    from partition_tools.cli import main as partition_main

    out = tmp_path_factory.mktemp("di") / "di.npz"
    code = partition_main(["build", "--config", str(ROOT / "configs" / "double_integrator.toml"),
                           "--out", str(out), "--workers", "1", "--no-progress",
                           "--set", "builder.max_depth=6"])
    assert code == 0 and out.exists()
    return out


def test_check_of_a_tree_of_another_problem_points_to_the_contract_option(capsys, di_tree):
    code, _, err = run_cli(capsys, "check", "--tree", str(di_tree))
    line = one_line_error(err)
    assert code == 2
    assert "--contract" in line and "'double_integrator'" in line and "CAN contract" in line
    assert "e_sat" not in line
    # with the problem file of that problem (no e_sat in it) the same clear message
    code, _, err = run_cli(capsys, "check", "--tree", str(di_tree), "--config",
                           str(ROOT / "configs" / "double_integrator.toml"))
    line = one_line_error(err)
    assert code == 2 and "--contract" in line and "double_integrator" in line
    assert "e_sat" not in line


def test_run_refuses_a_tree_of_another_problem_before_opening_a_bus(capsys, di_tree):
    code, _, err = run_cli(capsys, "run", "--tree", str(di_tree), "-i", "virtual", "-c", "x", "--duration", "1")
    assert code == 2 and "--contract" in one_line_error(err)


def test_a_non_utf8_runtime_or_problem_config_is_one_line(capsys, tmp_path):
    bad = tmp_path / "latin1.toml"
    bad.write_bytes("# r\xe9glage\n[loop]\n".encode("latin-1"))
    code, _, err = run_cli(capsys, "run", "--tree", str(SHIPPED_TREE), "--runtime-config", str(bad),
                           "-i", "virtual", "-c", "x", "--duration", "1")
    line = one_line_error(err)
    assert code == 2 and str(bad) in line and "UTF-8" in line
    code, _, err = run_cli(capsys, "check", "--config", str(bad))
    assert code == 2 and str(bad) in one_line_error(err)


# ------------------------------------------------------------------------ files
def test_files_prints_and_copies_the_shipped_configs_and_trees(capsys, tmp_path):
    code, out, _ = run_cli(capsys, "files")
    assert code == 0
    assert f"configs: {qempc.paths.shipped_dir('configs')}" in out
    assert str(qempc.paths.shipped('trees', 'clutch.npz')) in out and "runtime.toml" in out
    dest = tmp_path / "mine"
    code, out, _ = run_cli(capsys, "files", "--copy", str(dest))
    assert code == 0 and "copied" in out
    assert (dest / "configs" / "runtime.toml").read_bytes() == qempc.paths.shipped("configs", "runtime.toml").read_bytes()
    assert (dest / "trees" / "clutch.npz").stat().st_size == qempc.paths.shipped("trees", "clutch.npz").stat().st_size
    (dest / "configs" / "runtime.toml").write_text("# edited\n")
    code, out, _ = run_cli(capsys, "files", "--copy", str(dest))
    assert "kept" in out and (dest / "configs" / "runtime.toml").read_text() == "# edited\n"
    code, out, _ = run_cli(capsys, "files", "--copy", str(dest), "--force")
    assert (dest / "configs" / "runtime.toml").read_text() != "# edited\n"


def test_files_lists_and_copies_the_dbc(capsys, tmp_path):
    import dbc

    code, out, _ = run_cli(capsys, "files")
    assert code == 0 and f"dbc: {dbc.DBC_PATH.parent}" in out and f"  {dbc.DBC_PATH}" in out
    code, out, _ = run_cli(capsys, "files", "--copy", str(tmp_path))
    assert code == 0 and (tmp_path / "dbc" / "clutch.dbc").read_bytes() == dbc.DBC_PATH.read_bytes()


# ------------------------------------------------------------------------ run without --tree
def test_the_tree_is_found_like_check_finds_it_when_the_controller_needs_one():
    assert cli.tree_for(None, "explicit") == qempc.paths.tree()
    assert cli.tree_for(None, "relay") is None
    assert cli.tree_for(ROOT / "x.npz", "relay") == ROOT / "x.npz"


def test_run_without_tree_uses_the_shipped_tree(capsys):
    code, out, err = run_cli(capsys, "run", "-i", "virtual", "-c", f"notree-{os.getpid()}", "--max-cycles", "3",
                             "--quiet")
    assert code == 0, err
    assert "(explicit)" in err and json.loads(out)["counters"]["cycles"] == 3


# ------------------------------------------------------------------------ bus errors
def test_no_socketcan_says_how_to_create_vcan0_or_which_interface_to_use(capsys, monkeypatch):
    def no_pf_can(args):
        err = argparse.ArgumentError(None, "cannot open")
        err.__cause__ = OSError(errno.EAFNOSUPPORT, "Address family not supported by protocol")
        raise err
    monkeypatch.setattr(can.cli, "create_bus_from_namespace", no_pf_can)
    code, _, err = run_cli(capsys, "run", "--tree", str(SHIPPED_TREE), "-i", "socketcan", "-c", "vcan0",
                           "--duration", "1")
    line = one_line_error(err)
    assert code == 2 and "Errno 97" in line
    assert qempc.cli.VCAN_SETUP in line and "-i udp_multicast" in line and "-i virtual" in line


def test_real_socketcan_failure_names_the_next_step(capsys):
    code, _, err = run_cli(capsys, "run", "--tree", str(SHIPPED_TREE), "-i", "socketcan", "-c", "qempcnodev0",
                           "--duration", "0.2")
    if code == 0:   # pragma: no cover - a machine with such a device
        pytest.skip("a SocketCAN device qempcnodev0 exists")
    line = one_line_error(err)
    assert code == 2 and ("vcan0" in line or "ip link" in line)


def test_no_bus_arguments_say_which_flags_or_files_choose_the_bus(capsys, monkeypatch, tmp_path):
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(can.util, "CONFIG_FILES", [str(tmp_path / "none.ini")])
    code, _, err = run_cli(capsys, "run", "--tree", str(SHIPPED_TREE), "--duration", "1")
    line = one_line_error(err)
    assert code == 2
    assert "-i/--interface" in line and "CAN_INTERFACE" in line and "none.ini" in line


# ------------------------------------------------------------------------ status line
class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


class Frame:
    def __init__(self, name):
        self.name = name


def _row(**kw):
    base = dict.fromkeys(COLUMNS, float("nan"))
    base.update(cycle=0, t=1.0, trigger=0, mode=0, faults=int(Fault.POSITION_TIMEOUT), u=2, leaf=-1)
    base.update(kw)
    return tuple(base[c] for c in COLUMNS)


def test_status_line_waits_for_position_then_reports_names_mm_rates_and_rejections():
    lines, clock = [], Clock()
    status = StatusLine(lines.append, channel="vcan0", interval=1.0, clock=clock, threaded=False)

    class Loop:
        class counters:
            cycles = 0
            send_failures = 0

        class decoder:
            rejections = {"bad_crc": 3, "wrong_sequence": 0}
    status.attach(Loop)
    clock.t = 0.5
    status.write(_row())
    assert lines == []                                       # not yet a second
    clock.t = 1.0
    Loop.counters.cycles = 100
    status.write(_row())
    assert lines[0].startswith("waiting for ClutchPosition on vcan0 | ")
    assert "INIT" in lines[0] and "valve HOLD" in lines[0] and "faults POSITION_TIMEOUT" in lines[0]
    assert "tx/s ValveCommand 100" in lines[0] and "rejected bad_crc 3" in lines[0]
    for _ in range(100):
        status.observe(Frame("ClutchPosition"))
    for _ in range(50):
        status.observe(Frame("ClutchPressure"))
    clock.t = 3.0
    Loop.counters.cycles = 300
    status.write(_row(mode=1, y=0.01234, r=0.012, u=3, faults=0))
    line = lines[-1]
    assert "waiting" not in line and "RUN" in line and "valve FILL" in line
    assert "y=12.34 mm" in line and "r=12.00 mm" in line and "faults none" in line
    assert "ClutchPosition 50" in line and "ClutchPressure 25" in line and "ValveCommand 100" in line
    assert fault_names(int(Fault.SEND_ERROR | Fault.DEADLINE_MISS)) == "SEND_ERROR, DEADLINE_MISS"


@pytest.mark.slow  # real time / signals: make test-slow (make test stays under 2 min)
def test_run_prints_a_status_line_and_quiet_turns_it_off(capsys):
    chan = f"st-{os.getpid()}-{random.randrange(1 << 30)}"
    code, out, err = run_cli(capsys, "run", "--tree", str(SHIPPED_TREE), "-i", "virtual", "-c", chan,
                             "--duration", "1.6")
    assert code == 0, err
    status = [ln for ln in err.splitlines() if "rx/s" in ln]
    assert status and status[0].startswith("qempc-runtime: waiting for ClutchPosition on ")
    assert "faults POSITION_TIMEOUT, PRESSURE_TIMEOUT, REFERENCE_TIMEOUT" in status[0]
    assert err.strip().splitlines()[-1].startswith("qempc-runtime: done (")
    code, out, err = run_cli(capsys, "run", "--tree", str(SHIPPED_TREE), "-i", "virtual", "-c", chan,
                             "--duration", "1.2", "--quiet")
    assert code == 0 and "rx/s" not in err


# ------------------------------------------------------------------------ a true last line
def test_a_log_that_could_not_be_written_is_said_and_fails_the_run(capsys, monkeypatch, tmp_path):
    calls = {"n": 0}

    def fills_up(fd, data):      # the disk fills after the files were created
        calls["n"] += 1
        if calls["n"] > 1:
            raise OSError(errno.ENOSPC, "No space left on device")
        return os.write(fd, data)
    monkeypatch.setattr(qempc.logfiles, "_write", fills_up)
    chan = f"full-{os.getpid()}-{random.randrange(1 << 30)}"
    code, out, err = run_cli(capsys, "run", "--tree", str(SHIPPED_TREE), "-i", "virtual", "-c", chan,
                             "--duration", "1.3", "--quiet", "--cycle-log", str(tmp_path / "c.csv"),
                             "--bus-log", str(tmp_path / "bus.log"))
    last = err.strip().splitlines()[-1]
    assert code == 1 and "INCOMPLETE" in last and "flushed and closed" not in last
    assert "No space left on device" in last
    summary = json.loads(out)
    assert summary["counters"]["cycles"] >= 100                 # the controller ran on
    assert summary["logs"]["cycle_log"]["dropped"] == summary["counters"]["cycles"]
    assert summary["logs"]["bus_log"]["dropped"] > 0
