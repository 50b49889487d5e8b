"""What authenticated frames (SecOC, :mod:`dbc.secoc`) cost: bytes per frame and Python time.

For every message the contract authenticates, side by side in one run and interleaved
frame by frame (so machine load hits both alike):

- ``bytes``: the frame's data without keys (the classical frame) and with keys (the secured
  PDU: authentic PDU + freshness value + truncated MAC), and the extra bytes;
- ``encode_us`` / ``decode_us``: one ``FrameEncoder.encode`` / ``FrameDecoder.decode`` without
  keys and with keys (the whole codec: scaling, CRC, AliveCounter, E2E check, plus signing /
  verifying), median and p99 over ``--frames`` frames;
- ``sign_us`` / ``verify_us``: the SecOC step alone (``SecOCTransmitter.protect`` /
  ``SecOCReceiver.verify`` of a ready authentic PDU), median and p99.

Usage: ``python bench/secoc.py [--frames 20000]``; prints one JSON document. Timing depends
on the machine and its load (``time.perf_counter_ns`` around each call).
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import dbc  # noqa: E402
from dbc.codec import FrameDecoder, FrameEncoder  # noqa: E402
from dbc.secoc import MAC_ALGORITHM, KeyRing, SecOCReceiver, SecOCTransmitter, secoc_profiles  # noqa: E402

#: A valid signal set per authenticated message (mid-range values).
SIGNALS: dict[str, dict[str, Any]] = {
    "ValveCommand": {"ValveState": 3},
    "ClutchPosition": {"Position": 0.012},
    "ClutchPressure": {"PressureA": 350000.0, "PressureB": 101300.0},
    "ClutchReference": {"Reference": 0.015},
    "ClutchPreview": {"ReferenceAhead": 0.016, "PreviewHorizon": 0.1},
    "ControllerStatus": {"StatusPage": 0, "Mode": 1, "FaultBits": 0, "LeafIndex": 17},
}


def _stats(ns: list[int]) -> dict[str, float]:
    us = np.asarray(ns, dtype=np.float64) / 1e3
    return {"median": round(float(np.median(us)), 3), "p99": round(float(np.percentile(us, 99)), 3)}


def _timed(fn: Callable[[], Any], out: list[int]) -> Any:
    t0 = time.perf_counter_ns()
    result = fn()
    out.append(time.perf_counter_ns() - t0)
    return result


def bench_message(name: str, keys: KeyRing, frames: int) -> dict[str, Any]:
    """Encode/decode without and with keys, sign/verify alone, interleaved per frame."""
    plain_enc, plain_dec = FrameEncoder(), FrameDecoder()
    sec_enc, sec_dec = FrameEncoder(keys=keys), FrameDecoder(keys=keys)
    tx, rx = SecOCTransmitter(keys), SecOCReceiver(keys)
    signals = SIGNALS[name]
    times: dict[str, list[int]] = {k: [] for k in ("encode_plain", "encode_secured", "decode_plain",
                                                   "decode_secured", "sign", "verify")}
    plain = secured = None
    for _ in range(frames):
        plain = _timed(lambda: plain_enc.encode(name, signals), times["encode_plain"])
        secured = _timed(lambda: sec_enc.encode(name, signals), times["encode_secured"])
        _timed(lambda: plain_dec.decode(plain), times["decode_plain"])
        _timed(lambda: sec_dec.decode(secured), times["decode_secured"])
        authentic = bytes(plain.data)
        pdu = _timed(lambda: tx.protect(name, authentic), times["sign"])
        _timed(lambda: rx.verify(name, pdu, True, len(pdu)), times["verify"])
    assert plain is not None and secured is not None
    n_plain, n_sec = len(plain.data), len(secured.data)
    return {
        "bytes": {"classic": n_plain, "secured": n_sec, "extra": n_sec - n_plain, "secured_is_fd": secured.is_fd},
        "encode_us": {"plain": _stats(times["encode_plain"]), "secured": _stats(times["encode_secured"])},
        "decode_us": {"plain": _stats(times["decode_plain"]), "secured": _stats(times["decode_secured"])},
        "sign_us": _stats(times["sign"]), "verify_us": _stats(times["verify"]),
        "rejections": {"plain": dict(plain_dec.rejections), "secured": dict(sec_dec.rejections)},
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20000, help="frames per message and variant")
    args = ap.parse_args(argv)
    if args.frames < 1:
        ap.error("--frames must be >= 1")
    keys = KeyRing.generate()
    profiles = secoc_profiles()
    messages = {name: bench_message(name, keys, args.frames) for name in sorted(profiles)}
    any_prof = next(iter(profiles.values()))
    doc = {
        "benchmark": "secoc", "frames_per_message": args.frames, "mac": MAC_ALGORITHM,
        "mac_bits": any_prof.mac_bits, "freshness_bits": any_prof.freshness_bits,
        "forgery_probability_per_attempt": 2.0 ** -any_prof.mac_bits,
        "cycle_time_s": dbc.cycle_time("ValveCommand"),
        "python": platform.python_version(), "machine": platform.machine(),
        "messages": messages,
    }
    print(json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
