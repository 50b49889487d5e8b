"""The bench's logs: the demo's bus log with absolute, non-decreasing timestamps; every log
rotated and the metrics counting every cycle across the rotated files (or saying what is
missing); ``qempc-hil metrics`` on a malformed or truncated record (issues 9 and 10)."""
from __future__ import annotations

import json
import subprocess
import sys
import time

import can
import numpy as np
import pytest

from hil.cli import main as hil_main
from hil.recorder import load_run
from hil.run import RunOptions, run_hil
from qempc.logfiles import read_bus_log, rotated_files
from runtime.config import RuntimeConfig
from support import CLUTCH_TOML, ROOT, SHIPPED_TREE



@pytest.mark.slow  # real time / signals: make test-slow (make test stays under 2 min)
def test_the_demo_bus_log_reads_in_order_near_the_wall_clock(tmp_path):
    """``make demo`` for 1 s: the bus log reads with can.LogReader and can.logconvert, its
    timestamps never go back and lie in the wall-clock interval of the run."""
    out = tmp_path / "demo"
    t_before = time.time()
    proc = subprocess.run([sys.executable, "-m", "hil", "run", "--tree", str(SHIPPED_TREE), "--profile",
                           "clutch-typical", "--clock", "realtime", "--duration", "1", "--out", str(out),
                           "--no-plot"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    t_after = time.time()
    assert proc.returncode == 0, proc.stderr
    logs = sorted(out.glob("bus.*"))
    assert len(logs) == 1
    frames = list(can.LogReader(str(logs[0])))
    assert len(frames) > 400                       # ~ 1 s of 4 plant frames + 1 command per 10 ms
    ts = np.array([m.timestamp for m in frames])
    assert np.all(np.diff(ts) >= 0)
    assert t_before - 1.0 < ts[0] and ts[-1] < t_after + 1.0      # absolute, not 1970
    assert 0.8 < ts[-1] - ts[0] < 2.0
    assert {m.is_rx for m in frames} == {True, False}             # what the plant sent and received
    asc = tmp_path / "bus.asc"
    conv = subprocess.run([sys.executable, "-m", "can.logconvert", str(logs[0]), str(asc)],
                          capture_output=True, text=True, timeout=120)
    assert conv.returncode == 0, conv.stderr
    assert len(list(can.LogReader(str(asc)))) == len(frames)


def test_lockstep_bus_log_is_absolute_simulated_time(tiny, tmp_path):
    t_before = time.time()
    run_hil(RunOptions(tree=tiny, profile="steps", out_dir=tmp_path, problem=CLUTCH_TOML, duration=1.0,
                       plot=False, bus_log="bus.log"))
    frames = list(can.LogReader(str(tmp_path / "bus.log")))
    ts = np.array([m.timestamp for m in frames])
    assert np.all(np.diff(ts) >= 0)
    assert ts[0] == pytest.approx(t_before, abs=5.0)
    assert ts[-1] - ts[0] == pytest.approx(1.0, abs=0.05)      # the simulated second


def _tiny_logs(backups: int) -> RuntimeConfig:
    return RuntimeConfig().replace(log__max_bytes=4096, log__backups=backups)


def test_every_log_rotates_and_the_metrics_count_every_cycle(tiny, tmp_path):
    res = run_hil(RunOptions(tree=tiny, profile="steps", out_dir=tmp_path, problem=CLUTCH_TOML, duration=2.0,
                             plot=False, runtime=_tiny_logs(1000), seed=1))
    for name, least in (("cycles.csv", 4), ("truth.csv", 4), ("bus.blf", 2)):
        files = rotated_files(tmp_path / name)    # the bus log rotates at its 1 s commits
        assert len(files) >= least, name
        assert all(f.stat().st_size < 4096 + 200_000 for f in files)
    m = res.metrics
    assert m["cycles"] == 201 and m["record_complete"] and m["cycles_missing"] == 0
    assert m["truth_samples"] == 2001 and m["truth_missing_s"] == 0.0
    cycles, truth = load_run(tmp_path)
    assert list(cycles["cycle"]) == list(range(201)) and truth["t"][0] == 0.0
    frames = read_bus_log(tmp_path / "bus.blf")
    # every frame over the rotated files: the plant's 3 per sample, the commands it received
    assert sum(not m.is_rx for m in frames) == 3 * 201 and sum(m.is_rx for m in frames) >= 201
    assert res.summary["logs"]["bus_log"]["rotations"] == len(rotated_files(tmp_path / "bus.blf")) - 1


def test_metrics_say_when_rotated_files_are_gone(tiny, tmp_path, caplog):
    res = run_hil(RunOptions(tree=tiny, profile="steps", out_dir=tmp_path, problem=CLUTCH_TOML, duration=2.0,
                             plot=False, runtime=_tiny_logs(1), seed=1))
    m = res.metrics
    assert len(rotated_files(tmp_path / "cycles.csv")) == 2
    assert not m["record_complete"] and m["cycles_missing"] > 0
    assert m["cycles"] + m["cycles_missing"] == 201               # what is there + what is gone = the run
    assert m["truth_missing_s"] > 0.5
    assert "incomplete" in caplog.text


# ------------------------------------------------------------------------ qempc-hil metrics on bad files
@pytest.fixture(scope="module")
def run_dir(tiny, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    run_hil(RunOptions(tree=tiny, profile="steps", out_dir=out, problem=CLUTCH_TOML, duration=0.5, plot=False))
    return out


def _metrics(capsys, d):
    code = hil_main(["metrics", str(d)])
    out, err = capsys.readouterr()
    return code, out, err


def _copy_run(run_dir, tmp_path, cycles_text: str | bytes):
    d = tmp_path / "bad"
    d.mkdir()
    (d / "truth.csv").write_bytes((run_dir / "truth.csv").read_bytes())
    data = cycles_text.encode() if isinstance(cycles_text, str) else cycles_text
    (d / "cycles.csv").write_bytes(data)
    return d


@pytest.mark.parametrize("damage, needle", [
    (lambda t: t[:20], "no header line"),                                     # cut inside the header
    (lambda t: t.replace("\n", "\nthis,is,not,a,row\n", 3), "line 2: 5 values"),   # garbage lines
    (lambda t: t.replace(",nan,", ",1e,", 1), "line 2"),                     # a bad number
    (lambda t: t.encode("utf-8")[:-3] + b"\xff\xfe\n", "not a text record"),  # binary garbage
])
def test_metrics_of_a_malformed_record_is_one_line(capsys, run_dir, tmp_path, damage, needle):
    d = _copy_run(run_dir, tmp_path, damage((run_dir / "cycles.csv").read_text()))
    code, out, err = _metrics(capsys, d)
    assert code == 2 and out == "" and "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("qempc-hil: error: ") and needle in lines[0], err


def test_metrics_of_a_record_cut_inside_its_last_line_skip_it(capsys, caplog, run_dir, tmp_path):
    text = (run_dir / "cycles.csv").read_text()
    d = _copy_run(run_dir, tmp_path, text[:-25])          # a crash mid-line
    code, out, err = _metrics(capsys, d)
    assert code == 0, err
    import json

    m = json.loads(out)
    assert m["cycles"] == text.count("\n") - 2              # header and the cut row are not cycles
    assert "incomplete" in caplog.text


@pytest.mark.slow  # real time / signals: make test-slow (make test stays under 2 min)
def test_repeated_ctrl_c_of_a_realtime_bench_run_closes_every_log(tmp_path):
    import signal as sig

    out = tmp_path / "rt"
    p = subprocess.Popen([sys.executable, "-m", "hil", "run", "--tree", str(SHIPPED_TREE), "--profile",
                          "clutch-typical", "--clock", "realtime", "--duration", "20", "--out", str(out)],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not (out / "cycles.csv").exists() or (out / "cycles.csv").stat().st_size < 20_000:
            assert p.poll() is None and time.monotonic() < deadline, p.communicate()[1]
            time.sleep(0.05)                         # running: > 1 s of cycles committed
        for s in (sig.SIGINT, sig.SIGINT, sig.SIGTERM, sig.SIGINT):
            p.send_signal(s)
            time.sleep(0.003)
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 130 and "Traceback" not in err, err
    assert err.strip().splitlines()[-1] == "qempc-hil: interrupted; the files of the run so far were closed"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] and summary["stopped_by"] == "SIGINT"
    n = summary["loop"]["counters"]["cycles"]
    cycles, truth = load_run(out)
    assert 100 <= len(cycles["cycle"]) == n < 2000                  # every cycle run, on disk
    assert all(log["complete"] for log in summary["logs"].values())
    frames = list(can.LogReader(str(out / "bus.blf")))
    assert len(frames) == summary["logs"]["bus_log"]["frames"] >= 3 * n
    assert json.loads((out / "metrics.json").read_text())["cycles"] == n
