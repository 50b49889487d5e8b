"""Plant, runtime and reference player as three processes over python-can's ``udp_multicast``
(no SocketCAN needed; issue 10 section 2): the loop closes, the position follows the reference.

Skipped only where multicast is unavailable (msgpack missing or the socket cannot be opened).
"""
from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from runtime.cyclelog import load_cycle_record
from runtime.contract import Mode
from qempc.logfiles import read_bus_log
from support import ROOT, SHIPPED_TREE


@pytest.fixture
def group():
    """A multicast group and port of this test only (other runs on the machine do not interfere)."""
    pytest.importorskip("msgpack", reason="udp_multicast needs msgpack (pip install 'qempc[multicast]')")
    import can

    rng = random.Random(os.getpid() ^ time.time_ns())
    channel, port = f"239.74.{rng.randrange(1, 255)}.{rng.randrange(1, 255)}", rng.randrange(43200, 43999)
    try:
        bus = can.Bus(interface="udp_multicast", channel=channel, port=port)
    except Exception as exc:  # noqa: BLE001 - any reason multicast cannot be used here
        pytest.skip(f"udp_multicast unavailable: {type(exc).__name__}: {exc}")
    bus.shutdown()
    return ["-i", "udp_multicast", "-c", channel, "--bus-kwargs", f"port={port}"]


def _spawn(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _wait_for(p: subprocess.Popen, needle: str) -> str:
    seen = []
    while True:
        line = p.stderr.readline()
        if not line:
            raise AssertionError(f"process ended before {needle!r}: {''.join(seen)}")
        seen.append(line)
        if needle in line:
            return "".join(seen)


@pytest.mark.slow
def test_plant_runtime_and_player_close_the_loop_over_udp_multicast(group, tmp_path):
    procs = []
    try:
        plant = _spawn(["plant_emulator", "serve", *group, "--duration", "6", "--out", str(tmp_path / "plant"),
                        "--quiet", "--no-plot"])
        procs.append(plant)
        ctrl = _spawn(["runtime", "run", "--tree", str(SHIPPED_TREE), *group, "--duration", "5",
                       "--cycle-log", str(tmp_path / "cycles.csv"), "--bus-log", str(tmp_path / "bus.log")])
        procs.append(ctrl)
        _wait_for(plant, "serving the plant")
        _wait_for(ctrl, "controlling on")
        play = subprocess.run([sys.executable, "-m", "hil", "play", *group, "--profile", "clutch-typical",
                               "--duration", "2.5"], cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert play.returncode == 0, play.stderr
        assert json.loads(play.stdout.strip().splitlines()[-1])["sent"] > 200
        out, err = ctrl.communicate(timeout=60)
        assert ctrl.returncode == 0, err
        plant.send_signal(signal.SIGINT)
        plant.communicate(timeout=60)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    rec = load_cycle_record(tmp_path / "cycles.csv")
    mode, y, r = rec["mode"], rec["y"], rec["r"]
    run = mode == Mode.RUN
    assert run.sum() >= 100                                     # >= 1 s of control
    # the clutch-typical profile goes to 20 mm in 0.2 s and holds: the position follows
    hold = run & (np.abs(r - 0.020) < 1e-4)
    assert hold.sum() >= 30
    assert np.max(y[hold]) > 0.018
    assert np.median(np.abs(r - y)[hold][-20:]) < 1.5e-3
    # the runtime's own frames came back (multicast) and are logged once
    summary = json.loads(out)
    bus = summary["logs"]["bus_log"]
    assert bus["echoes_not_logged"] >= 3 * 100 and bus["complete"]
    frames = read_bus_log(tmp_path / "bus.log")
    assert sum(not m.is_rx for m in frames) == bus["frames"] - sum(m.is_rx for m in frames)
    sent = [m for m in frames if not m.is_rx and m.arbitration_id == 0x100]
    echoed = [m for m in frames if m.is_rx and m.arbitration_id == 0x100]
    assert len(sent) == summary["counters"]["cycles"] + 1 and echoed == []
    ts = np.array([m.timestamp for m in frames])
    assert np.all(np.diff(ts) >= 0)
