"""Replay a recorded clutch HIL run through the C controller core and compare (issue 23).

``python ecu/qempc_replay.py RUN_DIR [--tree NPZ --config TOML --runtime-config TOML] [--lib SO | --build DIR]``

Reads the run's ``bus.blf`` (the plant node's bus log: every frame on the bus, the controller's
``ValveCommand`` and ``ControllerStatus`` included) and ``cycles.csv`` (the Python runtime's
record), and drives the C core (:mod:`qempc_core_py`) exactly as the lockstep rig drove the
Python loop (``hil.rig.Rig.controller_turn`` over ``runtime.schedule.TriggeredLoop.service``):
per sample k at t_k = k Ts, every frame the controller received (all but its own) at loop time
t_k, then a cycle if a trigger came or the watchdog deadline passed, else the same decision at
t_k + trigger_grace x Ts. Compared:

* every frame the C core would send with the controller's frames recorded in that sample, byte
  for byte (id, DLC, payload incl. AliveCounter and Crc). Status page 1's ComputeTime is not
  reproducible: the C core is given the recorded page's ComputeTime, so the page is compared as a
  whole (its Crc included);
* every cycle's record with ``cycles.csv``: t, trigger, y, e, v, p_A, p_B, r (r_N), leaf, depth,
  u, clamped, feasible, mode, faults, deadline_miss, lost, y_pred, e_pred, v_pred, p_A_pred
  (doubles bit for bit, NaN = NaN), and x~ = [e_pred, v_pred, p_A_pred, r (, r_N - r)];
* the loop's counters with ``summary.json`` (where the run wrote one);
* the frames of the shutdown (failsafe ValveCommand, final STOPPED status), which the plant's bus
  log does not hold, with what the Python codec encodes for them after the recorded frames.

Prints a JSON summary (cycles, frames, differences, the first differences) and exits 1 on any.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
for p in (HERE, ROOT):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

import qempc_core_py  # noqa: E402

#: the controller's transmit ids (ValveCommand, ControllerStatus)
VALVE_ID, STATUS_ID = 0x100, 0x300
FLOAT_COLUMNS = ("t", "y", "e", "v", "p_A", "p_B", "r", "r_N", "y_pred", "e_pred", "v_pred", "p_A_pred")
INT_COLUMNS = ("trigger", "leaf", "depth", "u", "clamped", "feasible", "mode", "faults", "deadline_miss", "lost")
_REC = {"t": "t", "y": "y", "e": "e", "v": "v", "p_A": "p_a", "p_B": "p_b", "r": "r", "r_N": "r_n",
        "y_pred": "y_pred", "e_pred": "e_pred", "v_pred": "v_pred", "p_A_pred": "p_a_pred", "trigger": "triggered",
        "leaf": "leaf", "depth": "depth", "u": "u", "clamped": "clamped", "feasible": "feasible", "mode": "mode",
        "faults": "faults", "deadline_miss": "miss", "lost": "lost"}
#: summary.json loop counters the C core keeps (C name -> Python name)
_COUNTERS = {"cycles": "cycles", "triggered_cycles": "triggered_cycles", "watchdog_cycles": "watchdog_cycles",
             "frames_received": "frames_received", "error_frames": "error_frames",
             "status_skipped": "status_skipped", "controller_errors": "controller_errors"}


def same_double(a: float, b: float) -> bool:
    """Bit-for-bit equality of two recorded doubles: NaN equals NaN, -0.0 differs from 0.0."""
    if a != a or b != b:
        return a != a and b != b
    return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)


def read_cycles(path: Path) -> list[dict[str, Any]]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    out = []
    for row in rows:
        r: dict[str, Any] = {}
        for k in FLOAT_COLUMNS:
            if k in row:
                r[k] = float(row[k])
        for k in INT_COLUMNS:
            if k in row:
                r[k] = int(float(row[k]))
        out.append(r)
    return out


class Differences:
    """The differences of a replay: their number and the first ``max_report`` of them."""

    def __init__(self, max_report: int = 20) -> None:
        self.count = 0
        self.first: list[list[Any]] = []
        self.max_report = max_report

    def __call__(self, *what: Any) -> None:
        self.count += 1
        if len(self.first) < self.max_report:
            self.first.append(list(what))


def compare_frames(diff: Differences, k: int, sent: Sequence[Any], recorded: Sequence[Any]) -> None:
    """Sample k's frames from the core against the recorded ones: their number, then id, DLC and data."""
    if len(sent) != len(recorded):
        diff("frames", k, len(sent), len(recorded))
    for i, (a, b) in enumerate(zip(sent, recorded)):
        if a.arbitration_id != b.arbitration_id or a.dlc != b.dlc or bytes(a.data) != bytes(b.data):
            diff("frame", k, i, f"{a.arbitration_id:03X}#{bytes(a.data).hex()}",
                 f"{b.arbitration_id:03X}#{bytes(b.data).hex()}")


def drive_samples(core: Any, rx: dict[int, list], tx_rec: dict[int, list], last: int, ts: float, grace: float,
                  diff: Differences, cycle: Callable[[float, bool, list], list]) -> tuple[list, int, int]:
    """Drive a core as ``hil.rig.BenchRig.controller_turn`` drives the Python loop: per sample t_k = k Ts
    the frames the controller received, then a cycle (``cycle(t, triggered, recorded frames)``) if one
    is due, else the same at t_k + grace; each sample's sent frames compared with the recorded ones.
    Returns (the cycles' records, frames sent, frames recorded). ``core``: ``receive``, ``due``,
    ``record`` and the due codes NONE 0, TRIGGERED 1 (``qempc_schedule.h``)."""
    records: list = []
    frames_c = frames_py = 0
    for k in range(last + 1):
        t = k * ts
        for m in rx.get(k, ()):
            core.receive(m, t)
        recorded = tx_rec.get(k, [])
        sent: list = []
        due = core.due(t)
        if due == qempc_core_py.NONE:
            t = t + grace
            due = core.due(t)
        if due != qempc_core_py.NONE:
            sent = cycle(t, due == qempc_core_py.TRIGGERED, recorded)
            records.append(core.record())
        frames_c += len(sent)
        frames_py += len(recorded)
        compare_frames(diff, k, sent, recorded)
    return records, frames_c, frames_py


def read_bus(path: Path, ts: float, own: Sequence[int] = (VALVE_ID, STATUS_ID)
             ) -> tuple[dict[int, list], dict[int, list], int]:
    """The frames the controller received and sent (ids ``own``), by sample index (and the last sample)."""
    from qempc.logfiles import read_bus_log

    if not Path(path).is_file():
        raise ValueError(f"{path}: no such bus log (a run directory of qempc-hil run holds bus.blf)")
    msgs = read_bus_log(path)
    if not msgs:
        raise ValueError(f"{path}: no frames")
    if any(m.is_fd for m in msgs):
        raise ValueError(f"{path}: recorded with a SecOC key file (CAN FD secured frames); the C core has no "
                         "SecOC: replay a run without --key-file")
    t_off = min(m.timestamp for m in msgs)
    rx: dict[int, list] = {}
    tx: dict[int, list] = {}
    last = 0
    for m in msgs:
        k = int(math.floor((m.timestamp - t_off) / ts + 0.25))
        mine = m.is_rx and m.arbitration_id in own and not m.is_extended_id
        (tx if mine else rx).setdefault(k, []).append(m)
        if not m.is_rx:
            last = max(last, k)
    return rx, tx, last


def _compute_of(status_frames: list) -> float:
    """ComputeTime [s] of the recorded status page 1 (raw x 1e-6), 0 when there is none."""
    for m in status_frames:
        if m.arbitration_id == STATUS_ID and len(m.data) == 8 and (m.data[1] >> 4) & 1:
            return (m.data[4] | (m.data[5] << 8)) * 1e-6
    return 0.0


def _loop_counters(run_dir: Path) -> dict:
    path = Path(run_dir) / "summary.json"
    if not path.exists():
        return {}
    return json.loads(path.read_text()).get("loop", {}).get("counters", {})


def expected_close(tx_rec: dict[int, list], faults: int, cfg: Any, counters_py: dict) -> list:
    """What the Python loop's close() sends after the recorded frames (TriggeredLoop.close): the
    failsafe ValveCommand and both ControllerStatus pages with Mode STOPPED, encoded by the
    Python codec with the AliveCounters continuing after the last recorded ones (the plant's bus
    log ends before them)."""
    import dbc
    from dbc.codec import FrameEncoder
    from runtime.contract import STATUS, VALVE, Mode
    from runtime.sender import _clutch_status

    db = dbc.load_database()
    last = {VALVE_ID: -1, STATUS_ID: -1}
    for k in sorted(tx_rec):
        for m in tx_rec[k]:
            last[m.arbitration_id] = int(db.decode_message(m.arbitration_id, m.data, decode_choices=False)["AliveCounter"])
    enc = FrameEncoder()
    valve = enc.encode(VALVE, {"ValveState": cfg.failsafe_valve}, counter=(last[VALVE_ID] + 1) % 16)
    if not cfg.loop.status:
        return [valve]
    sig = _clutch_status(int(Mode.STOPPED), faults, -1, 0.0, int(counters_py.get("deadline_misses", 0)))
    common = {"Mode": sig["Mode"], "FaultBits": sig["FaultBits"]}
    p0 = enc.encode(STATUS, {"StatusPage": 0, **common, "LeafIndex": sig["LeafIndex"]},
                    counter=(last[STATUS_ID] + 1) % 16)
    p1 = enc.encode(STATUS, {"StatusPage": 1, **common, "ComputeTime": sig["ComputeTime"],
                             "DeadlineMisses": sig["DeadlineMisses"]})
    return [valve, p0, p1]


def replay(run_dir: Path, lib: Path, config: Optional[Path] = None, runtime_config: Optional[Path] = None,
           max_report: int = 20) -> dict[str, Any]:
    """Replay one run through the core library ``lib``; the summary (``differences`` 0: equal)."""
    from runtime.config import load_problem_config, load_runtime_config

    run_dir = Path(run_dir)
    prob = load_problem_config(config)
    cfg = load_runtime_config(runtime_config if runtime_config is not None else ROOT / "configs" / "runtime.toml")
    ts = prob.Ts
    grace = cfg.loop.trigger_grace * ts
    rx, tx_rec, last = read_bus(run_dir / "bus.blf", ts)
    rows = read_cycles(run_dir / "cycles.csv")
    core = qempc_core_py.QempcCore(lib, deadline_check=False)
    diff = Differences(max_report)

    records, frames_c, frames_py = drive_samples(
        core, rx, tx_rec, last, ts, grace, diff,
        lambda t, triggered, recorded: core.cycle(t, triggered, _compute_of(recorded)))
    if len(records) != len(rows):
        diff("cycles", len(records), len(rows))
    preview = prob.has_preview
    for i, (rec, row) in enumerate(zip(records, rows)):
        for col, want in row.items():
            got = getattr(rec, _REC[col])
            if col in FLOAT_COLUMNS:
                if not same_double(float(got), want):
                    diff("cycle", i, col, repr(float(got)), repr(want))
            elif int(got) != want:
                diff("cycle", i, col, int(got), want)
        if rec.n_xt:
            xt = [row["e_pred"], row["v_pred"], row["p_A_pred"], row["r"]]
            if preview:
                xt.append(row["r_N"] - row["r"])
            if rec.n_xt != len(xt):
                diff("cycle", i, "n_xt", rec.n_xt, len(xt))
            for j, want in enumerate(xt[:rec.n_xt]):
                if not same_double(rec.xt[j], want):
                    diff("cycle", i, f"xt[{j}]", repr(rec.xt[j]), repr(want))
        elif not math.isnan(row.get("e_pred", math.nan)):
            diff("cycle", i, "no state in C", row["e_pred"])
    counters = core.counters()
    summary_path = run_dir / "summary.json"
    compared_counters = 0
    if summary_path.exists():
        loop = json.loads(summary_path.read_text()).get("loop", {}).get("counters", {})
        for cname, pname in _COUNTERS.items():
            if pname in loop:
                compared_counters += 1
                if counters[cname] != loop[pname]:
                    diff("counter", pname, counters[cname], loop[pname])
    closing = core.close()
    expected = expected_close(tx_rec, rows[-1]["faults"] if rows else 0, cfg, counters_py=_loop_counters(run_dir))
    for i, (a, b) in enumerate(zip(closing, expected)):
        if a.arbitration_id != b.arbitration_id or bytes(a.data) != bytes(b.data):
            diff("close", i, f"{a.arbitration_id:03X}#{bytes(a.data).hex()}", f"{b.arbitration_id:03X}#{bytes(b.data).hex()}")
    if len(closing) != len(expected):
        diff("close frames", len(closing), len(expected))
    modes = sorted({int(r["mode"]) for r in rows})
    fault_or = 0
    for r in rows:
        fault_or |= int(r["faults"])
    return {"run": str(run_dir), "samples": last + 1, "cycles": len(records), "cycles_recorded": len(rows),
            "watchdog_cycles": counters["watchdog_cycles"], "frames": frames_c, "frames_recorded": frames_py,
            "frames_received": counters["frames_received"], "counters_compared": compared_counters,
            "failsafe_cycles": sum(1 for r in rows if int(r["mode"]) == 2), "modes": modes,
            "fault_bits": f"0x{fault_or:04X}", "differences": diff.count, "first_differences": diff.first}


def build_library(out: Path, tree: Path, config: Optional[Path], runtime_config: Optional[Path],
                  layout: str = "standard") -> Path:
    """Generate and build the core for these files (no warning gates)."""
    import qempc_gen_core

    src = qempc_gen_core.generate(out, tree, config, runtime_config, layout)
    return qempc_gen_core.build(src)


def report_replays(prog: str, replay_one: Callable[[Path], dict[str, Any]], run_dirs: Sequence[Path]) -> int:
    """The replay commands' tail: replay every run, print the result (one run's, or all with their
    totals) as JSON; exit status 0 equal, 1 differences, 2 a run that cannot be replayed (one line)."""
    try:
        results = [replay_one(d) for d in run_dirs]
    except (OSError, ValueError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    total = sum(r["differences"] for r in results)
    out: Any = results[0] if len(results) == 1 else {
        "runs": results, "cycles": sum(r["cycles"] for r in results), "frames": sum(r["frames"] for r in results),
        "differences": total}
    print(json.dumps(out, indent=2))
    return 1 if total else 0


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="qempc_replay", description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dirs", nargs="+", type=Path, metavar="RUN_DIR", help="HIL run directory (bus.blf, cycles.csv)")
    ap.add_argument("--tree", type=Path, default=ROOT / "trees" / "clutch.npz")
    ap.add_argument("--config", type=Path, default=None, help="problem file (default configs/clutch.toml)")
    ap.add_argument("--runtime-config", type=Path, default=None, help="runtime file (default configs/runtime.toml)")
    ap.add_argument("--layout", choices=("standard", "compact"), default="standard")
    ap.add_argument("--lib", type=Path, default=None, help="a built libqempc_core.so (of the same files)")
    ap.add_argument("--build", type=Path, default=ROOT / "build" / "ecu-replay", help="build directory")
    args = ap.parse_args(argv)
    lib = args.lib or build_library(args.build, args.tree, args.config, args.runtime_config, args.layout)
    return report_replays("qempc_replay", lambda d: replay(d, lib, args.config, args.runtime_config), args.run_dirs)


if __name__ == "__main__":
    sys.exit(main())
