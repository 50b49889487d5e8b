"""Replay a recorded contract-table HIL run through the C signal core and compare (issue 23).

``python ecu/qempc_sig_replay.py RUN_DIR [RUN_DIR ...] --contract TOML --tree NPZ [--runtime-config TOML]
[--lib SO | --build DIR]``

Reads a ``qempc-hil run --contract`` seed directory: ``bus.blf`` (the plant node's bus log: every
frame on the bus, the controller's command and status frames included), ``cycles.csv`` (the Python
:class:`runtime.signal_loop.SignalLoop`'s record) and ``summary.json``, and drives the C core
(:mod:`qempc_sig_py`) as the lockstep rig drove the Python loop (``hil.rig.BenchRig.controller_turn``
over ``TriggeredLoop.service``): per sample k at t_k = k Ts, every frame the controller received
(all but its own) at loop time t_k, then a cycle if a trigger came or the watchdog deadline
passed, else the same at t_k + trigger_grace x Ts. Compared:

* every frame the C core sends with the controller's frames recorded in that sample, byte for byte
  (id, DLC, payload incl. AliveCounter and Crc; the contract's status has no timing field);
* every cycle with ``cycles.csv``: t, trigger, y, r, x~, leaf, depth, u, clamped, feasible, mode,
  faults, deadline_miss, lost (doubles bit for bit, NaN = NaN);
* the loop's counters, the watchdog's timeouts and the decoder's rejections with ``summary.json``;
* the shutdown frames (failsafe command, final STOPPED status), which the plant's bus log does not
  hold, with what the Python codec encodes for them after the recorded frames.

Prints a JSON summary and exits 1 on any difference.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path
from typing import Any, Optional, Sequence

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
for _p in (HERE, ROOT):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

import qempc_sig_py  # noqa: E402
from qempc_replay import Differences, drive_samples, read_bus, report_replays, same_double  # noqa: E402

INT_COLUMNS = ("trigger", "leaf", "depth", "u", "clamped", "feasible", "mode", "faults", "deadline_miss", "lost")
_REC = {"t": "t", "y": "y", "r": "r", "trigger": "triggered", "leaf": "leaf", "depth": "depth", "u": "u",
        "clamped": "clamped", "feasible": "feasible", "mode": "mode", "faults": "faults", "deadline_miss": "miss",
        "lost": "lost"}
#: summary.json loop counters the C core keeps (all of SignalCounters but recv_errors, sync_timeouts,
#: send_* of a bus that never fails are kept too; hook_errors: hooks are refused)
COUNTERS = ("cycles", "triggered_cycles", "watchdog_cycles", "deadline_misses", "failsafe_cycles",
            "frames_received", "error_frames", "send_errors", "send_retries", "send_failures", "status_skipped",
            "superseded_trigger_frames", "lost_trigger_frames", "controller_errors", "sequence_failsafe_cycles",
            "implausible_cycles", "out_of_domain_cycles", "recovery_cycles")


def read_cycles(path: Path, param_names: Sequence[str]) -> list[dict[str, Any]]:
    floats = ("t", "y", "r", *(f"x_{n}" for n in param_names))
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    out = []
    for row in rows:
        r: dict[str, Any] = {k: float(row[k]) for k in floats}
        r.update({k: int(float(row[k])) for k in INT_COLUMNS})
        out.append(r)
    return out


def expected_close(contract: Any, tx_rec: dict[int, list], faults: int, status_on: bool) -> list:
    """What SignalLoop.close() sends after the recorded frames: the failsafe command and the
    STOPPED status, encoded by the Python codec with the AliveCounters after the last recorded ones."""
    from dbc.codec import FrameEncoder
    from runtime.contract import Mode
    from runtime.signal_loop import contract_link

    db = contract.db
    link = contract_link(contract)
    ids = {db.get_message_by_name(link.command).frame_id: -1}
    if link.status is not None:
        ids[db.get_message_by_name(link.status).frame_id] = -1
    for k in sorted(tx_rec):
        for m in tx_rec[k]:
            decoded = db.decode_message(m.arbitration_id, m.data, decode_choices=False)
            ids[m.arbitration_id] = int(decoded["AliveCounter"])
    enc = FrameEncoder(db)
    cmd_id = db.get_message_by_name(link.command).frame_id
    out = [enc.encode(link.command, {link.signal: link.values[contract.command.failsafe]},
                      counter=(ids[cmd_id] + 1) % 16)]
    if status_on and link.status is not None:
        st_id = db.get_message_by_name(link.status).frame_id
        sig = link.status_signals(int(Mode.STOPPED), faults, -1, 0.0, 0)
        out.append(enc.encode(link.status, sig, counter=(ids[st_id] + 1) % 16))
    return out


def replay(run_dir: Path, lib: Path, contract_path: Path, tree_path: Path, runtime_config: Optional[Path] = None,
           max_report: int = 20) -> dict[str, Any]:
    """Replay one seed directory through the core library ``lib``; the summary (``differences`` 0: equal)."""
    import qempc_gen_sup
    from dbc.contract import load_contract
    from runtime.config import load_runtime_config
    from runtime.signal_loop import problem_facts
    from runtime.tree import TreeArtifact

    run_dir = Path(run_dir)
    contract = load_contract(contract_path)
    facts = problem_facts(TreeArtifact.load(tree_path))
    cfg = load_runtime_config(runtime_config)
    ts = facts.ts
    grace = cfg.loop.trigger_grace * ts
    db = contract.db
    own = (db.get_message_by_name(contract.command.message).frame_id,) + (
        (db.get_message_by_name(contract.status.message).frame_id,) if contract.status is not None else ())
    rx, tx_rec, last = read_bus(run_dir / "bus.blf", ts, own)
    rows = read_cycles(run_dir / "cycles.csv", facts.param_names)
    core = qempc_sig_py.SigCore(lib, deadline_check=False)
    diff = Differences(max_report)

    records, frames_c, frames_py = drive_samples(core, rx, tx_rec, last, ts, grace, diff,
                                                 lambda t, triggered, _recorded: core.cycle(t, triggered))
    if len(records) != len(rows):
        diff("cycles", len(records), len(rows))
    for i, (rec, row) in enumerate(zip(records, rows)):
        for col, attr in _REC.items():
            got, want = getattr(rec, attr), row[col]
            if col in INT_COLUMNS:
                if int(got) != want:
                    diff("cycle", i, col, int(got), want)
            elif not same_double(float(got), want):
                diff("cycle", i, col, repr(float(got)), repr(want))
        for j, name in enumerate(facts.param_names):
            if not same_double(rec.xt[j], row[f"x_{name}"]):
                diff("cycle", i, f"x_{name}", repr(rec.xt[j]), repr(row[f"x_{name}"]))
    counters = core.counters()
    compared = 0
    summary_path = run_dir / "summary.json"
    if summary_path.exists():
        loop = json.loads(summary_path.read_text()).get("loop", {})
        for name in COUNTERS:
            if name in loop.get("counters", {}):
                compared += 1
                if counters[name] != loop["counters"][name]:
                    diff("counter", name, counters[name], loop["counters"][name])
        timeouts = {n: counters["timeouts"][i] for i, n in enumerate(contract.receive) if counters["timeouts"][i]}
        compared += 1
        if timeouts != loop.get("timeouts", {}):
            diff("timeouts", timeouts, loop.get("timeouts"))
        reasons = qempc_gen_sup.rx_reasons()
        rej = {r: n for r, n in zip(reasons, core.rejections(len(reasons))) if n and r != "accepted"}
        compared += 1
        if rej != loop.get("rejections", {}):
            diff("rejections", rej, loop.get("rejections"))
        rc = loop.get("recovery", {})
        for cname, pname in (("recovery_vent_cycles", "vent_cycles"), ("recovery_fill_cycles", "fill_cycles"),
                             ("recovery_no_fill_cycles", "no_fill_cycles")):
            if pname in rc:
                compared += 1
                if counters[cname] != rc[pname]:
                    diff("recovery", pname, counters[cname], rc[pname])
    closing = core.close()
    status_on = bool(core.params.get("STATUS_ENABLED", 0))
    expected = expected_close(contract, tx_rec, rows[-1]["faults"] if rows else 0, status_on)
    if len(closing) != len(expected):
        diff("close frames", len(closing), len(expected))
    for i, (a, b) in enumerate(zip(closing, expected)):
        if a.arbitration_id != b.arbitration_id or bytes(a.data) != bytes(b.data):
            diff("close", i, f"{a.arbitration_id:03X}#{bytes(a.data).hex()}",
                 f"{b.arbitration_id:03X}#{bytes(b.data).hex()}")
    fault_or = 0
    for r in rows:
        fault_or |= int(r["faults"])
    return {"run": str(run_dir), "samples": last + 1, "cycles": len(records), "cycles_recorded": len(rows),
            "watchdog_cycles": counters["watchdog_cycles"], "failsafe_cycles": counters["failsafe_cycles"],
            "frames": frames_c, "frames_recorded": frames_py, "frames_received": counters["frames_received"],
            "counters_compared": compared, "modes": sorted({int(r["mode"]) for r in rows}),
            "fault_bits": f"0x{fault_or:04X}", "differences": diff.count, "first_differences": diff.first}


def build_library(out: Path, contract: Path, tree: Path, runtime_config: Optional[Path] = None,
                  layout: str = "standard") -> Path:
    """Generate and build the signal core for these files (no warning gates)."""
    import qempc_gen_sig

    return qempc_gen_sig.build(qempc_gen_sig.generate(out, contract, tree, runtime_config, layout))


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="qempc_sig_replay", description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dirs", nargs="+", type=Path, metavar="RUN_DIR", help="seed directory (bus.blf, cycles.csv)")
    ap.add_argument("--contract", type=Path, default=ROOT / "examples" / "dc_motor" / "dc_motor.contract.toml")
    ap.add_argument("--tree", type=Path, default=ROOT / "examples" / "dc_motor" / "dc_motor.npz")
    ap.add_argument("--runtime-config", type=Path, default=None, help="runtime file (default: the defaults)")
    ap.add_argument("--layout", choices=("standard", "compact"), default="standard")
    ap.add_argument("--lib", type=Path, default=None, help="a built libqempc_sig.so (of the same files)")
    ap.add_argument("--build", type=Path, default=ROOT / "build" / "ecu-sig-replay", help="build directory")
    args = ap.parse_args(argv)
    lib = args.lib or build_library(args.build, args.contract, args.tree, args.runtime_config, args.layout)
    return report_replays("qempc_sig_replay", lambda d: replay(d, lib, args.contract, args.tree, args.runtime_config),
                          args.run_dirs)


if __name__ == "__main__":
    sys.exit(main())
