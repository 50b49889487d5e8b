"""The runtime's logs: one clock, crash-safe commits, rotation, a full disk never stops control,
repeated signals never lose a log (issue 9 "No log lost", issue 10 section 4)."""
from __future__ import annotations

import errno
import json
import logging
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

import qempc.logfiles
from dbc.codec import Fault, FrameDecoder, FrameEncoder
from qempc.logfiles import BusLog, CommitFile, LogClock, read_bus_log, rotated_files
from runtime.config import RuntimeConfig, load_problem_config
from runtime.controllers import ExplicitController
from runtime.cyclelog import COLUMNS, CycleLog, load_cycle_record
from runtime.loop import ControlLoop
from support import CLUTCH_TOML, ROOT, SHIPPED_TREE, tiny_tree

TS = 0.01
P_HOLD = 3.0e5


def _msg(i: int, rx: bool = True, ts: float = 0.0) -> can.Message:
    return can.Message(arbitration_id=0x100 + i % 7, data=bytes([i % 256] * 8), is_extended_id=False,
                       is_rx=rx, timestamp=ts)


class FakeClock:
    """time.monotonic stand-in (seconds)."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _row(i):
    base = dict.fromkeys(COLUMNS, 0.0)
    base.update(cycle=i, t=TS * i, trigger=1, mode=1, u=2, leaf=3)
    return [base[c] for c in COLUMNS]


class DiskFull:
    """``qempc.logfiles._write`` replacement: ENOSPC while ``full`` is set."""

    def __init__(self) -> None:
        self.full = False
        self.calls = 0

    def __call__(self, fd, data):
        self.calls += 1
        if self.full:
            raise OSError(errno.ENOSPC, "No space left on device")
        return os.write(fd, data)


@pytest.fixture
def disk(monkeypatch):
    d = DiskFull()
    monkeypatch.setattr(qempc.logfiles, "_write", d)
    return d


# ------------------------------------------------------------------------ one clock
@pytest.mark.parametrize("suffix", [".blf", ".log", ".asc", ".csv"])
def test_bus_log_stamps_every_frame_from_one_clock_in_order(tmp_path, suffix):
    mono = FakeClock()
    clock = LogClock(wall=lambda: 1.7e9, monotonic=mono)
    log = BusLog(tmp_path / f"bus{suffix}", clock=clock)
    for i in range(30):      # the drivers' own stamps are garbage: 0, 1970, backwards
        mono.t += 0.001
        log.on_message_received(_msg(i, rx=i % 3 != 0, ts=[0.0, 5.0, -3.0][i % 3]))
    log.stop()
    msgs = list(can.LogReader(str(tmp_path / f"bus{suffix}")))
    assert len(msgs) == 30 and log.frames == 30 and log.complete
    ts = np.array([m.timestamp for m in msgs])
    if suffix != ".asc":     # ASC stores times relative to its start; the others absolute
        assert ts[0] == pytest.approx(1.7e9 + 0.001, abs=1e-3)
    assert np.all(np.diff(ts) >= 0) and ts[-1] - ts[0] == pytest.approx(0.029, abs=2e-3)
    if suffix != ".csv":     # python-can's CSV has no direction column
        assert [m.is_rx for m in msgs[:3]] == [False, True, True]


def test_offset_timestamps_for_simulated_time_are_absolute_and_never_go_back(tmp_path):
    clock = LogClock(wall=lambda: 1.7e9)
    log = BusLog(tmp_path / "bus.log", clock=clock, timestamps="offset")
    for t in (0.0, 0.01, 0.015, 0.012, 0.02):      # an arrival stamped after a later send
        log.on_message_received(_msg(1, ts=t))
    log.stop()
    ts = [m.timestamp - 1.7e9 for m in can.LogReader(str(tmp_path / "bus.log"))]
    assert ts == pytest.approx([0.0, 0.01, 0.015, 0.015, 0.02], abs=1e-6)


def test_own_frames_handed_back_by_the_bus_are_logged_once(tmp_path):
    log = BusLog(tmp_path / "bus.log", echoes=True)
    sent = _msg(1, rx=False)
    log.on_message_received(sent)
    echo = _msg(1, rx=True)
    log.on_message_received(echo)          # udp_multicast gives it back
    log.on_message_received(_msg(1, rx=True))   # the same bytes again: another node, kept
    log.on_message_received(_msg(2, rx=True))
    log.stop()
    msgs = list(can.LogReader(str(tmp_path / "bus.log")))
    assert [(m.arbitration_id, m.is_rx) for m in msgs] == [(0x101, False), (0x101, True), (0x102, True)]
    assert log.echoes_dropped == 1
    # without echoes every frame is logged
    plain = BusLog(tmp_path / "plain.log")
    for m in (sent, echo):
        plain.on_message_received(m)
    plain.stop()
    assert len(list(can.LogReader(str(tmp_path / "plain.log")))) == 2


def test_echoes_of_a_real_udp_multicast_bus(tmp_path):
    pytest.importorskip("msgpack")
    try:
        a = can.Bus(interface="udp_multicast", channel="239.74.163.91", port=43191)
    except Exception as exc:  # noqa: BLE001
        pytest.skip(f"multicast unavailable: {exc}")
    try:
        assert qempc.logfiles.bus_echoes(a)
        log = BusLog(tmp_path / "bus.log", echoes=qempc.logfiles.bus_echoes(a))
        for i in range(5):
            m = _msg(i, rx=False)
            a.send(m)
            log.on_message_received(m)
            back = a.recv(1.0)
            assert back is not None and bytes(back.data) == bytes(m.data)
            log.on_message_received(back)
        log.stop()
    finally:
        a.shutdown()
    msgs = list(can.LogReader(str(tmp_path / "bus.log")))
    assert len(msgs) == 5 and not any(m.is_rx for m in msgs) and log.echoes_dropped == 5


# ------------------------------------------------------------------------ bounded
@pytest.mark.parametrize("suffix", [".blf", ".log"])
def test_bus_log_rotates_keeps_backups_and_every_file_reads(tmp_path, suffix):
    def filled(name: str, backups: int) -> BusLog:
        mono = FakeClock()
        log = BusLog(tmp_path / name, max_bytes=4096, backups=backups, flush_interval=0.05,
                     clock=LogClock(monotonic=mono))
        for i in range(3000):       # 3 s of frames
            mono.t += 0.001
            log.on_message_received(_msg(i))
        log.stop()
        return log

    log = filled(f"bus{suffix}", 50)
    files = rotated_files(tmp_path / f"bus{suffix}")
    assert len(files) == log.rotations + 1 > 3
    for f in files:                       # each file self-contained, bounded by max_bytes + one commit
        assert f.stat().st_size < 4096 + 3000
        assert len(list(can.LogReader(str(f)))) > 0
    msgs = read_bus_log(tmp_path / f"bus{suffix}")
    assert [m.data[0] for m in msgs] == [i % 256 for i in range(3000)]     # nothing lost, in order

    filled(f"few{suffix}", 2)
    assert len(rotated_files(tmp_path / f"few{suffix}")) == 3              # the total is bounded
    assert read_bus_log(tmp_path / f"few{suffix}")[-1].data[0] == 2999 % 256


# ------------------------------------------------------------------------ disk full
def test_a_full_disk_drops_and_counts_bus_log_frames_and_the_file_stays_readable(tmp_path, disk, caplog):
    mono = FakeClock()
    log = BusLog(tmp_path / "bus.blf", flush_interval=0.1, clock=LogClock(monotonic=mono))
    with caplog.at_level(logging.WARNING, logger="qempc.logfiles"):
        for i in range(900):
            disk.full = 300 <= i < 600
            mono.t += 0.001
            log.on_message_received(_msg(i))      # never raises
        log.stop()
    assert not log.complete and log.write_errors >= 1 and "No space left" in log.last_error
    assert log.frames + log.dropped == 900 and 250 <= log.dropped <= 400
    msgs = list(can.LogReader(str(tmp_path / "bus.blf")))    # the file is whole: every container reads
    assert len(msgs) == log.frames
    got = {m.data[0] for m in msgs}
    assert {i % 256 for i in range(0, 290)} <= got and (899 % 256) in got
    assert any("cannot write the bus log" in r.message for r in caplog.records)
    assert any("writing again" in r.message for r in caplog.records)


def test_a_full_disk_drops_and_counts_cycle_rows_and_keeps_whole_lines(tmp_path, disk):
    log = CycleLog(tmp_path / "c.csv", flush_every=10)
    for i in range(100):
        disk.full = 30 <= i < 60
        log.write(_row(i))
    log.close()
    assert log.dropped == 30 and log.written == 70 and not log.complete
    rows = load_cycle_record(tmp_path / "c.csv")
    assert list(rows["cycle"]) == list(range(30)) + list(range(60, 100))
    assert (tmp_path / "c.csv").read_text().endswith("\n")


def test_commit_file_truncates_a_partial_write_back(tmp_path, monkeypatch):
    f = CommitFile(tmp_path / "x")
    f.write("good\n")
    f.commit()

    def half(fd, data):
        os.write(fd, bytes(data[:3]))      # a part reaches the disk, then it is full
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(qempc.logfiles, "_write", half)
    f.write("partial line\n")
    with pytest.raises(OSError):
        f.commit()
    monkeypatch.setattr(qempc.logfiles, "_write", os.write)
    f.write("next\n")
    f.close()
    assert (tmp_path / "x").read_text() == "good\nnext\n"


def _peer_frames(enc: FrameEncoder, y: float, r: float) -> list[can.Message]:
    return [enc.encode("ClutchReference", {"Reference": r}),
            enc.encode("ClutchPosition", {"Position": y}),
            enc.encode("ClutchPressure", {"PressureA": P_HOLD, "PressureB": 101300.0})]


def test_logging_never_stops_control_on_a_full_disk(tmp_path, disk, caplog):
    """Cycle log and bus log on a full disk: every cycle still sends its valve command."""
    problem = load_problem_config(CLUTCH_TOML)
    chan = f"logs-{os.getpid()}-{random.randrange(1 << 30)}"
    ctrl_bus = can.Bus(interface="virtual", channel=chan)
    plant = can.Bus(interface="virtual", channel=chan)
    enc = FrameEncoder()
    cycle_log = CycleLog(tmp_path / "cycles.csv", flush_every=5)
    bus_log = BusLog(tmp_path / "bus.log", flush_interval=0.0)
    loop = ControlLoop(ctrl_bus, ExplicitController(tiny_tree()), problem, RuntimeConfig(),
                       cycle_log=cycle_log, bus_log=bus_log, deadline_check=False)
    valves = []
    try:
        with caplog.at_level(logging.WARNING):
            for k in range(60):
                disk.full = k >= 10                     # the disk fills up after 10 cycles
                for m in _peer_frames(enc, 0.006, 0.010):
                    plant.send(m)
                row = loop.service(k * TS)
                assert row is not None and row.cycle == k
                while (m := plant.recv(0.0)) is not None:
                    if m.arbitration_id == 0x100:
                        valves.append(m)
            loop.close()
            while (m := plant.recv(0.0)) is not None:
                if m.arbitration_id == 0x100:
                    valves.append(m)
    finally:
        ctrl_bus.shutdown()
        plant.shutdown()
    assert len(valves) == 61                                  # 60 cycles + the final failsafe valve
    assert loop.counters.cycles == 60 and loop.counters.send_failures == 0
    logs = loop.summary()["logs"]
    assert logs["cycle_log"]["dropped"] == 50 and logs["cycle_log"]["written"] == 10
    assert logs["bus_log"]["dropped"] > 100 and not logs["bus_log"]["complete"]
    assert not loop.logs_complete()
    assert any("cannot write the record" in r.message for r in caplog.records)
    assert list(load_cycle_record(tmp_path / "cycles.csv")["cycle"]) == list(range(10))


def test_a_failing_log_sets_log_write_error_in_the_status_frames_while_it_lasts(tmp_path, disk):
    """The disk is full in cycles 10..29: the ControllerStatus frames say LOG_WRITE_ERROR while the
    logs drop records, and no longer once both write again."""
    problem = load_problem_config(CLUTCH_TOML)
    chan = f"logs3-{os.getpid()}-{random.randrange(1 << 30)}"
    ctrl_bus = can.Bus(interface="virtual", channel=chan)
    plant = can.Bus(interface="virtual", channel=chan)
    enc, dec = FrameEncoder(), FrameDecoder(max_delta_counter=15, sync_frames=0)
    cycle_log = CycleLog(tmp_path / "cycles.csv", flush_every=5)
    bus_log = BusLog(tmp_path / "bus.log", flush_interval=0.0)
    loop = ControlLoop(ctrl_bus, ExplicitController(tiny_tree()), problem, RuntimeConfig(),
                       cycle_log=cycle_log, bus_log=bus_log, deadline_check=False)
    rows, status = [], {}          # status: cycle -> FaultBits of its ControllerStatus pages
    try:
        for k in range(60):
            disk.full = 10 <= k < 30
            for m in _peer_frames(enc, 0.006, 0.010):
                plant.send(m)
            rows.append(loop.service(k * TS))
            while (m := plant.recv(0.0)) is not None:
                if m.arbitration_id == 0x300:
                    status.setdefault(k, []).append(int(dec.decode(m).signals["FaultBits"]))
        loop.close()
    finally:
        ctrl_bus.shutdown()
        plant.shutdown()
    flagged = [bool(r.faults & Fault.LOG_WRITE_ERROR) for r in rows]
    assert not any(flagged[:11])                   # the first failure is in cycle 10's record step
    assert all(flagged[15:30])                     # both logs failing
    assert not any(flagged[40:]) and not loop.log_fault()   # both write again
    assert [k for k, bits in status.items() if all(b & Fault.LOG_WRITE_ERROR for b in bits)] == \
        [k for k, f in enumerate(flagged) if f]    # the sent frames say the same
    assert not loop.logs_complete() and cycle_log.dropped > 0 and bus_log.dropped > 0


class RaisingFile:
    """A file object of a foreign bus logger whose writes fail (a full disk)."""

    def write(self, data):
        raise OSError(errno.ENOSPC, "No space left on device")

    def flush(self):
        pass

    def close(self):
        pass


def test_a_foreign_log_sink_that_raises_is_counted_not_fatal(tmp_path):
    problem = load_problem_config(CLUTCH_TOML)
    chan = f"logs2-{os.getpid()}-{random.randrange(1 << 30)}"
    ctrl_bus = can.Bus(interface="virtual", channel=chan)
    plant = can.Bus(interface="virtual", channel=chan)

    class Sink:
        def write(self, row):
            raise OSError(errno.ENOSPC, "No space left on device")

        def close(self):
            raise OSError(errno.ENOSPC, "No space left on device")

    logger = can.CanutilsLogWriter(RaisingFile())
    loop = ControlLoop(ctrl_bus, ExplicitController(tiny_tree()), problem, RuntimeConfig(),
                       cycle_log=Sink(), bus_log=logger, deadline_check=False)
    enc = FrameEncoder()
    rows = []
    try:
        for k in range(20):
            for m in _peer_frames(enc, 0.006, 0.010):
                plant.send(m)
            rows.append(loop.service(k * TS))
            assert rows[-1] is not None
        loop.close()
    finally:
        ctrl_bus.shutdown()
        plant.shutdown()
    assert loop.counters.cycles == 20
    assert loop.log_dropped["cycle log"] == 20 and loop.log_dropped["bus log"] >= 20 * 6
    # the sinks raise in the record step of every cycle: LOG_WRITE_ERROR from the next cycle on
    assert not rows[0].faults & Fault.LOG_WRITE_ERROR
    assert all(r.faults & Fault.LOG_WRITE_ERROR for r in rows[1:]) and loop.log_fault()
    assert loop.log_close_errors and not loop.logs_complete()


# ------------------------------------------------------------------------ processes
def _runtime_cmd(d: Path, channel: str, bus_log: str = "bus.blf") -> list[str]:
    return [sys.executable, "-m", "runtime", "run", "--tree", str(SHIPPED_TREE), "-i", "virtual", "-c", channel,
            "--cycle-log", str(d / "cycles.csv"), "--bus-log", str(d / bus_log), "--quiet"]


def _start(cmd: list[str]) -> tuple[subprocess.Popen, str]:
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "PYTHONFAULTHANDLER": "1"})
    first = ""
    while "controlling on" not in first:   # "controlling on ..." once the loop is about to run
        line = p.stderr.readline()
        assert line, f"the runtime ended before it started: {first}"
        first += line
    return p, first


def _signal_run(d: Path, rng: random.Random, channel: str) -> dict:
    """One run: start, wait a random time, send 2-5 SIGINT/SIGTERM at random spacing."""
    p, first = _start(_runtime_cmd(d, channel))
    try:
        time.sleep(rng.uniform(0.0, 1.2))
        n = rng.randint(2, 5)
        for _ in range(n):
            p.send_signal(rng.choice([signal.SIGINT, signal.SIGINT, signal.SIGTERM]))
            time.sleep(rng.choice([0.0, 0.0, 0.0005, 0.002, 0.01, 0.05]))
        try:
            out, err = p.communicate(timeout=20)
        except subprocess.TimeoutExpired:   # a hang: dump the stacks (faulthandler) before failing
            p.send_signal(signal.SIGABRT)
            out, err = p.communicate(timeout=20)
            pytest.fail(f"the runtime hung after {n} signals:\n{first}{err[-6000:]}")
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    rows = load_cycle_record(d / "cycles.csv")
    frames = list(can.LogReader(str(d / "bus.blf")))
    return {"rc": p.returncode, "out": out, "err": first + err, "rows": rows, "frames": frames}


def _check_signal_run(res: dict) -> None:
    err = res["err"]
    assert "Traceback" not in err and res["rc"] == 0, err
    last = err.strip().splitlines()[-1]
    assert "stopped by SIG" in last and "logs flushed and closed" in last, last
    summary = json.loads(res["out"])
    n = summary["counters"]["cycles"]
    cyc = res["rows"]["cycle"]
    assert list(cyc) == list(range(n))                       # every cycle's row, none lost
    assert f"cycles.csv ({n} rows)" in last
    frames = res["frames"]                                   # valve + 2 status pages per cycle + final 3
    assert sum(not m.is_rx for m in frames) == 3 * n + 3 == summary["logs"]["bus_log"]["frames"]
    ts = np.array([m.timestamp for m in frames])
    assert np.all(np.diff(ts) >= 0)


def _signal_runs(tmp_path: Path, runs: int, seed: int) -> None:
    rng = random.Random(seed)
    for i in range(runs):
        d = tmp_path / f"run{i}"
        _check_signal_run(_signal_run(d, rng, f"sig-{os.getpid()}-{seed}-{i}"))


def test_repeated_signals_during_shutdown_never_lose_a_log(tmp_path):
    _signal_runs(tmp_path, 1, seed=7)       # 20 more at random moments in make test-slow


@pytest.mark.slow
def test_repeated_signals_at_random_moments_20_runs(tmp_path):
    _signal_runs(tmp_path, 20, seed=11)


@pytest.mark.parametrize("suffix", [".blf", pytest.param(".log", marks=pytest.mark.slow)])
def test_after_sigkill_the_logs_hold_all_but_the_last_second(tmp_path, suffix):
    p, _ = _start(_runtime_cmd(tmp_path, f"kill-{os.getpid()}-{suffix[1:]}", bus_log=f"bus{suffix}"))
    time.sleep(2.5)
    t_kill = time.time()
    p.kill()
    p.communicate(timeout=30)
    assert p.returncode == -signal.SIGKILL
    frames = list(can.LogReader(str(tmp_path / f"bus{suffix}")))      # readable after a crash
    rows = load_cycle_record(tmp_path / "cycles.csv")
    assert len(rows["cycle"]) >= 100 and list(rows["cycle"]) == list(range(len(rows["cycle"])))
    assert len(frames) >= 3 * 100
    # committed every second: at most the last second is missing (+ a margin for a loaded machine)
    assert frames[-1].timestamp > t_kill - 1.0 - 0.7
    assert rows["wall"][-1] > t_kill - 1.0 - 0.7
    assert abs(frames[0].timestamp - rows["wall"][0]) < 0.5                # one clock, absolute
