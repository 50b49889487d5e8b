"""ctypes binding of the C contract-table core (ecu/qempc_sig.h, issue 23), for tests and the replay.

>>> core = SigCore("build/ecu-sig/libqempc_sig.so")            # doctest: +SKIP
>>> core.receive(msg, now)                                      # doctest: +SKIP
>>> if core.due(now): frames = core.cycle(now, triggered)       # doctest: +SKIP

Build the library with ``python ecu/qempc_gen_sig.py --out DIR ...``; the binding reads the sizes
of the records (x~ entries, received messages) from ``qempc_sig_params.h`` in the library's directory.
"""
from __future__ import annotations

import ctypes as C
import math
import re
from pathlib import Path
from typing import Optional

import can

import qempc_core_py
from qempc_core_py import NONE, TRIGGERED, WATCHDOG, Frame, to_frame, to_message  # the schedule's due codes

__all__ = ["SigCore", "NONE", "TRIGGERED", "WATCHDOG", "COUNTER_NAMES", "params_of"]

MAX_TX = 2
#: qempc_sig_counters_t, in order (then timeouts[N_RX])
COUNTER_NAMES = ("cycles", "triggered_cycles", "watchdog_cycles", "deadline_misses", "failsafe_cycles",
                 "frames_received", "error_frames", "send_errors", "send_retries", "send_failures", "status_skipped",
                 "superseded_trigger_frames", "lost_trigger_frames", "controller_errors", "sequence_failsafe_cycles",
                 "implausible_cycles", "out_of_domain_cycles", "recovery_cycles", "recovery_vent_cycles",
                 "recovery_fill_cycles", "recovery_no_fill_cycles")


def params_of(build_dir: str | Path) -> dict[str, int]:
    """The integer ``QEMPC_SIG_*`` constants of a build directory's ``qempc_sig_params.h``."""
    text = (Path(build_dir) / "qempc_sig_params.h").read_text()
    return {m.group(1): int(m.group(2)) for m in re.finditer(r"#define QEMPC_SIG_(\w+) \(?(-?\d+)u?\)?", text)}


def _record_type(n_params: int) -> type:
    class Record(C.Structure):
        """qempc_sig_record_t"""
        _fields_ = [("t", C.c_double), ("now", C.c_double), ("y", C.c_double), ("r", C.c_double),
                    ("xt", C.c_double * n_params), ("latency", C.c_double),
                    ("leaf", C.c_int32), ("depth", C.c_int32), ("u", C.c_int32), ("lost", C.c_int32),
                    ("faults", C.c_uint16), ("mode", C.c_uint8), ("triggered", C.c_uint8), ("clamped", C.c_uint8),
                    ("feasible", C.c_uint8), ("miss", C.c_uint8), ("has_state", C.c_uint8)]
    return Record


def _counters_type(n_rx: int) -> type:
    class Counters(C.Structure):
        """qempc_sig_counters_t"""
        _fields_ = [(n, C.c_uint32) for n in COUNTER_NAMES] + [("timeouts", C.c_uint32 * n_rx)]
    return Counters


_P = C.c_void_p
_SIGS = {
    "qempc_sig_size": (C.c_size_t, []),
    "qempc_sig_init": (None, [_P]),
    "qempc_sig_set_deadline_check": (None, [_P, C.c_bool]),
    "qempc_sig_set_log_fault": (None, [_P, C.c_bool]),
    "qempc_sig_start": (None, [_P, C.c_double]),
    "qempc_sig_receive": (C.c_bool, [_P, C.POINTER(Frame), C.c_double]),
    "qempc_sig_due": (C.c_int, [_P, C.c_double]),
    "qempc_sig_synced": (C.c_bool, [_P]),
    "qempc_sig_cycle": (C.c_size_t, [_P, C.c_double, C.c_bool, C.POINTER(Frame), C.c_size_t]),
    "qempc_sig_decide": (None, [_P, C.c_double, C.c_bool, C.POINTER(Frame)]),
    "qempc_sig_actuate": (C.c_size_t, [_P, C.c_bool, C.c_uint32, C.c_double, C.POINTER(Frame), C.c_size_t]),
    "qempc_sig_status_result": (None, [_P, C.c_bool]),
    "qempc_sig_deadline": (C.c_double, [_P]),
    "qempc_sig_record": (_P, [_P]),
    "qempc_sig_counters": (_P, [_P]),
    "qempc_sig_rejections": (C.POINTER(C.c_uint32), [_P]),
    "qempc_sig_close": (C.c_size_t, [_P, C.POINTER(Frame), C.c_size_t]),
}

def load_library(path: str | Path) -> C.CDLL:
    """The signal core's shared library (loaded once per path), with its signatures set."""
    return qempc_core_py.load_library(path, _SIGS)


class SigCore:
    """One C contract-table core (``qempc_sig_t``).

    :param library: ``libqempc_sig.so`` (:mod:`qempc_gen_sig`), its ``qempc_sig_params.h`` beside it.
    :param deadline_check: count late reaction latencies as deadline misses (the lockstep HIL: False).
    """

    def __init__(self, library: str | Path, deadline_check: bool = True) -> None:
        self.lib = lib = load_library(library)
        self.params = params_of(Path(library).parent)
        self.n_params, self.n_rx = self.params["N_PARAMS"], self.params["N_RX"]
        self._Record = _record_type(self.n_params)
        self._Counters = _counters_type(self.n_rx)
        self._buf = C.create_string_buffer(lib.qempc_sig_size())
        lib.qempc_sig_init(self._buf)
        lib.qempc_sig_set_deadline_check(self._buf, bool(deadline_check))
        self._tx = (Frame * MAX_TX)()

    def receive(self, msg: can.Message, now: float) -> bool:
        return bool(self.lib.qempc_sig_receive(self._buf, C.byref(to_frame(msg)), now))

    def due(self, now: float) -> int:
        return int(self.lib.qempc_sig_due(self._buf, now))

    def synced(self) -> bool:
        return bool(self.lib.qempc_sig_synced(self._buf))

    def _out(self, n: int, now: float) -> list[can.Message]:
        return [to_message(self._tx[i], now) for i in range(n)]

    def cycle(self, now: float, triggered: bool) -> list[can.Message]:
        """One cycle; the frames to send (the command, then the status)."""
        return self._out(self.lib.qempc_sig_cycle(self._buf, now, bool(triggered), self._tx, MAX_TX), now)

    def decide(self, now: float, triggered: bool) -> can.Message:
        self.lib.qempc_sig_decide(self._buf, now, bool(triggered), self._tx)
        return self._out(1, now)[0]

    def actuate(self, sent: bool, send_errors: int = 0, latency: float = math.nan) -> list[can.Message]:
        n = self.lib.qempc_sig_actuate(self._buf, bool(sent), int(send_errors), float(latency),
                                       C.cast(C.addressof(self._tx[1]), C.POINTER(Frame)), 1)
        return [to_message(self._tx[1 + i]) for i in range(n)]

    def status_result(self, sent: bool) -> None:
        self.lib.qempc_sig_status_result(self._buf, bool(sent))

    def service(self, now: float) -> Optional[list[can.Message]]:
        due = self.due(now)
        return None if due == NONE else self.cycle(now, due == TRIGGERED)

    def deadline(self) -> float:
        return float(self.lib.qempc_sig_deadline(self._buf))

    def record(self):
        """The last cycle's record (a copy)."""
        out = self._Record()
        C.memmove(C.addressof(out), self.lib.qempc_sig_record(self._buf), C.sizeof(out))
        return out

    def counters(self) -> dict:
        c = self._Counters()
        C.memmove(C.addressof(c), self.lib.qempc_sig_counters(self._buf), C.sizeof(c))
        out = {n: int(getattr(c, n)) for n in COUNTER_NAMES}
        out["timeouts"] = [int(c.timeouts[i]) for i in range(self.n_rx)]
        return out

    def rejections(self, n: int) -> list[int]:
        p = self.lib.qempc_sig_rejections(self._buf)
        return [int(p[i]) for i in range(n)]

    def set_log_fault(self, on: bool) -> None:
        self.lib.qempc_sig_set_log_fault(self._buf, bool(on))

    def close(self) -> list[can.Message]:
        return self._out(self.lib.qempc_sig_close(self._buf, self._tx, MAX_TX), math.nan)
