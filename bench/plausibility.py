"""Model-based plausibility (issue 22, item 4): detection times of sensor faults and false alarms.

Closed loop on the test bench (``hil.run.run_hil``: full plant, runtime loop, shipped tree,
lockstep, virtual bus). Faults are injected into the position the *runtime* receives: a bus
proxy between the virtual bus and the control loop re-encodes every ``ClutchPosition`` frame
(same AliveCounter, valid CRC) with a transformed ``Position`` from the onset on:

``freeze``  the value at the onset, for ever;
``toggle``  the value at the onset plus 0 / 1 LSB (1 um) alternating (a frozen sensor whose
            lowest bit still moves, which the bit-exact stuck check cannot see);
``drift``   the true reading plus ``rate x (t - onset)`` (default 1 mm/s).

Prints one JSON document:

- ``detection``: per fault kind, per run (profile, onset, seed): the detection time [s] (the first
  cycle with ``SENSOR_IMPLAUSIBLE`` at or after the onset; None: not detected in the run), the check
  that fired (``summary.plausibility``) and the position error |y_measured - y_true| at detection;
  and per kind the mean / min / max of the detected times and the number not detected;
- ``false_alarms``: per controller and profile set (``suite``: clutch-typical, steps, random:1-12;
  ``held_out``: random:25-36), runs over noise seeds, cycles, runs with any SENSOR_IMPLAUSIBLE
  (or any plausibility count), the largest residuals (force [N], pressure [Pa]) and CUSUMs seen.

Usage: ``python bench/plausibility.py [--controllers explicit,relay] [--seeds 0-4] [--quick]
[--model-pressure]`` (``--quick``: fewer profiles and onsets; ``--model-pressure``: with the
pressure residual, ``[plausibility] model_pressure = true``). A full run (2 controllers x 26 profiles x 5 seeds plus
the fault runs) takes about 10 minutes on one core.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
from pathlib import Path
from typing import Any, Callable, Optional

import can
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import dbc  # noqa: E402
from dbc.codec import Fault, FrameEncoder  # noqa: E402
from hil.recorder import load_run  # noqa: E402
from hil.rig import virtual_bus_factory  # noqa: E402
from hil.run import RunOptions, run_hil  # noqa: E402
from runtime.config import RuntimeConfig  # noqa: E402

__all__ = ["SensorFault", "FaultyBus", "run", "detection", "false_alarms", "SUITE", "HELD_OUT", "main"]

TREE = ROOT / "trees" / "clutch.npz"
PROBLEM = ROOT / "configs" / "clutch.toml"
POSITION = "ClutchPosition"
LSB = float(dbc.message(POSITION).get_signal_by_name("Position").scale)
F_SENSOR = int(Fault.SENSOR_IMPLAUSIBLE)
SUITE = ["clutch-typical", "steps"] + [f"random:{k}" for k in range(1, 13)]
HELD_OUT = [f"random:{k}" for k in range(25, 37)]
#: (profile, onsets [s]): on ramps, holds high and low, right after steps
ONSETS = {"clutch-typical": (0.35, 0.8, 1.25, 1.5, 1.9, 2.3),
          "steps": (0.45, 1.05, 1.6, 2.05, 3.05, 3.6),
          "random:25": (0.5, 1.5, 2.5)}


class SensorFault:
    """A fault on the position the runtime receives, from ``onset`` [s] (sample time)."""

    def __init__(self, kind: str, onset: float, rate: float = 1e-3) -> None:
        if kind not in ("freeze", "toggle", "drift"):
            raise ValueError(f"unknown sensor fault {kind!r}")
        self.kind, self.onset, self.rate = kind, float(onset), float(rate)
        self._y0: Optional[float] = None

    def __call__(self, t: float, k: int, y: float) -> float:
        """The position [m] the runtime gets for the true reading ``y`` of sample ``k`` at ``t``."""
        if t < self.onset - 1e-9:
            return y
        if self._y0 is None:
            self._y0 = y
        if self.kind == "freeze":
            return self._y0
        if self.kind == "toggle":
            return self._y0 + (LSB if k % 2 else 0.0)
        return y + self.rate * (t - self.onset)


class FaultyBus:
    """The control loop's bus with ``ClutchPosition`` frames rewritten by ``fault`` (everything
    else passes; the frame keeps its AliveCounter and gets a valid CRC)."""

    def __init__(self, bus: can.BusABC, fault: Callable[[float, int, float], float], ts: float) -> None:
        self._bus, self._fault, self._ts = bus, fault, ts
        self._msg = dbc.message(POSITION)
        self._enc = FrameEncoder()
        self._k = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._bus, name)

    def recv(self, timeout: Optional[float] = None) -> Optional[can.Message]:
        msg = self._bus.recv(timeout)
        if msg is None or msg.is_error_frame or msg.arbitration_id != self._msg.frame_id:
            return msg
        k, self._k = self._k, self._k + 1
        sig = self._msg.decode(bytes(msg.data), decode_choices=False)
        y = self._fault(k * self._ts, k, float(sig["Position"]))
        out = self._enc.encode(POSITION, {"Position": y}, counter=int(sig["AliveCounter"]))
        out.timestamp = msg.timestamp
        return out


def run(profile: str, seed: int, controller: str = "explicit", fault: Optional[SensorFault] = None,
        runtime: Any = None, duration: Optional[float] = None) -> dict[str, Any]:
    """One closed-loop run; the cycle record, the truth at the cycle times and the loop summary."""
    make = virtual_bus_factory()
    opened = [0]

    def factory() -> can.BusABC:
        opened[0] += 1
        bus = make()        # the rig opens plant, controller, TCU in this order
        return FaultyBus(bus, fault, 0.01) if (fault is not None and opened[0] == 2) else bus

    with tempfile.TemporaryDirectory() as d:
        res = run_hil(RunOptions(tree=TREE, profile=profile, out_dir=d, problem=PROBLEM, runtime=runtime,
                                 controller=controller, seed=seed, plot=False, duration=duration,
                                 bus_factory=factory if fault is not None else None, lockstep_wait=0.0))
        cycles, truth = load_run(d)
    y_true = np.interp(cycles["t"], truth["t"], truth["y"])
    return {"cycles": cycles, "y_true": y_true, "loop": res.summary["loop"], "metrics": res.metrics}


def detection(out: dict[str, Any], onset: float) -> dict[str, Any]:
    """Detection time after ``onset`` of a run with a fault, the check and the error then."""
    c = out["cycles"]
    hit = np.flatnonzero((c["t"] >= onset - 1e-9) & (c["faults"].astype(int) & F_SENSOR > 0))
    checks = {k: v for k, v in out["loop"]["plausibility"].items() if v}
    if hit.size == 0:
        err = np.abs(c["y"] - out["y_true"])
        return {"detected_s": None, "checks": checks, "max_error_mm": float(1e3 * np.nanmax(err))}
    i = int(hit[0])
    return {"detected_s": round(float(c["t"][i] - onset), 4), "checks": checks,
            "error_at_detection_mm": round(float(1e3 * abs(c["y"][i - 1] - out["y_true"][i - 1])), 3)
            if i > 0 else 0.0}


def false_alarms(profiles: list[str], seeds: list[int], controller: str, runtime: Any = None) -> dict[str, Any]:
    """Runs without a fault: runs and cycles with SENSOR_IMPLAUSIBLE, the largest residual."""
    runs = alarmed = cycles = 0
    peak = cusum_peak = p_peak = p_cusum_peak = 0.0
    where: list[str] = []
    for prof in profiles:
        for seed in seeds:
            out = run(prof, seed, controller, runtime=runtime)
            c = out["cycles"]
            runs += 1
            cycles += len(c["t"])
            bad = int(np.count_nonzero(c["faults"].astype(int) & F_SENSOR)) + sum(out["loop"]["plausibility"].values())
            if bad:
                alarmed += 1
                where.append(f"{prof}/seed{seed}")
            r = out["loop"]["model_residual"]
            peak = max(peak, r["residual_peak_N"])
            cusum_peak = max(cusum_peak, r["cusum_peak_Ns"])
            p_peak = max(p_peak, r["pressure_residual_peak_Pa"])
            p_cusum_peak = max(p_cusum_peak, r["pressure_cusum_peak_Pas"])
    return {"runs": runs, "cycles": cycles, "runs_with_alarm": alarmed, "alarmed": where,
            "residual_peak_N": round(peak, 1), "cusum_peak_Ns": round(cusum_peak, 3),
            "pressure_residual_peak_Pa": round(p_peak, 1), "pressure_cusum_peak_Pas": round(p_cusum_peak, 3)}


def _seeds(spec: str) -> list[int]:
    lo, _, hi = spec.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controllers", default="explicit,relay")
    ap.add_argument("--seeds", default="0-4", help="noise seeds of the false-alarm runs (e.g. 0-4)")
    ap.add_argument("--fault-seeds", default="0-1")
    ap.add_argument("--quick", action="store_true", help="fewer profiles and onsets")
    ap.add_argument("--no-false-alarms", action="store_true")
    ap.add_argument("--no-detection", action="store_true")
    ap.add_argument("--model-pressure", action="store_true",
                    help="[plausibility] model_pressure = true (the pressure residual too)")
    args = ap.parse_args(argv)
    runtime = RuntimeConfig().replace(plausibility__model_pressure=True) if args.model_pressure else None
    logging.disable(logging.WARNING)
    seeds, fseeds = _seeds(args.seeds), _seeds(args.fault_seeds)
    doc: dict[str, Any] = {"model_pressure": bool(args.model_pressure), "detection": {}, "false_alarms": {}}
    onsets = {k: v[:2] for k, v in ONSETS.items()} if args.quick else ONSETS
    if not args.no_detection:
        for kind in ("freeze", "toggle", "drift"):
            rows = []
            for prof, times in onsets.items():
                for onset in times:
                    for seed in fseeds:
                        res = detection(run(prof, seed, "explicit", SensorFault(kind, onset), runtime), onset)
                        rows.append({"profile": prof, "onset_s": onset, "seed": seed, **res})
            det = [r["detected_s"] for r in rows if r["detected_s"] is not None]
            doc["detection"][kind] = {
                "runs": len(rows), "not_detected": len(rows) - len(det),
                "mean_s": round(float(np.mean(det)), 4) if det else None,
                "min_s": min(det) if det else None, "max_s": max(det) if det else None, "rows": rows}
    if not args.no_false_alarms:
        sets = {"suite": SUITE[:3] if args.quick else SUITE, "held_out": HELD_OUT[:2] if args.quick else HELD_OUT}
        for ctrl in args.controllers.split(","):
            doc["false_alarms"][ctrl] = {name: false_alarms(profs, seeds, ctrl, runtime) for name, profs in sets.items()}
    print(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
