"""ctypes binding of the C controller core (ecu/qempc_core.h, issue 23), for tests and the replay.

>>> core = QempcCore("build/ecu/libqempc_core.so")         # doctest: +SKIP
>>> core.receive(msg, now)                                   # doctest: +SKIP
>>> if core.due(now): frames = core.cycle(now, triggered)    # doctest: +SKIP

Build the library with ``python ecu/qempc_gen_core.py --out build/ecu ...``. Each
:class:`QempcCore` owns one ``qempc_core_t`` in a ctypes buffer.
"""
from __future__ import annotations

import ctypes as C
import math
from pathlib import Path
from typing import Optional

import can

__all__ = ["QempcCore", "Frame", "Record", "Counters", "FLAG_EXTENDED", "FLAG_REMOTE", "FLAG_ERROR", "FLAG_FD",
           "NONE", "TRIGGERED", "WATCHDOG"]

FLAG_EXTENDED, FLAG_REMOTE, FLAG_ERROR, FLAG_FD = 0x01, 0x02, 0x04, 0x08
NONE, TRIGGERED, WATCHDOG = 0, 1, 2
MAX_TX = 3


class Frame(C.Structure):
    """qempc_can_frame_t"""
    _fields_ = [("id", C.c_uint32), ("flags", C.c_uint8), ("dlc", C.c_uint8), ("len", C.c_uint8),
                ("reserved", C.c_uint8), ("data", C.c_uint8 * 64)]


class Record(C.Structure):
    """qempc_core_record_t"""
    _fields_ = [(n, C.c_double) for n in ("t", "now", "y", "e", "v", "p_a", "p_b", "r", "r_n", "y_pred", "e_pred",
                                          "v_pred", "p_a_pred")] + [
        ("xt", C.c_double * 5), ("compute", C.c_double), ("latency", C.c_double),
        ("leaf", C.c_int32), ("depth", C.c_int32), ("u", C.c_int32), ("lost", C.c_int32),
        ("faults", C.c_uint16), ("mode", C.c_uint8), ("triggered", C.c_uint8), ("clamped", C.c_uint8),
        ("feasible", C.c_uint8), ("miss", C.c_uint8), ("n_xt", C.c_uint8)]

    def as_dict(self) -> dict:
        out = {name: getattr(self, name) for name, _ in self._fields_ if name != "xt"}
        out["xt"] = [self.xt[i] for i in range(self.n_xt)]
        return out


class Counters(C.Structure):
    """qempc_core_counters_t"""
    _fields_ = [(n, C.c_uint32) for n in ("cycles", "triggered_cycles", "watchdog_cycles", "frames_received",
                                          "error_frames", "send_errors", "send_failures", "status_skipped",
                                          "controller_errors", "frames_sent")]


_P = C.c_void_p
_SIGS = {
    "qempc_core_size": (C.c_size_t, []),
    "qempc_core_init": (C.c_bool, [_P]),
    "qempc_core_set_deadline_check": (None, [_P, C.c_bool]),
    "qempc_core_set_log_fault": (None, [_P, C.c_bool]),
    "qempc_core_start": (None, [_P, C.c_double]),
    "qempc_core_receive": (C.c_bool, [_P, C.POINTER(Frame), C.c_double]),
    "qempc_core_due": (C.c_int, [_P, C.c_double]),
    "qempc_core_synced": (C.c_bool, [_P]),
    "qempc_core_cycle": (C.c_size_t, [_P, C.c_double, C.c_bool, C.c_double, C.POINTER(Frame), C.c_size_t]),
    "qempc_core_decide": (None, [_P, C.c_double, C.c_bool, C.POINTER(Frame)]),
    "qempc_core_actuate": (C.c_size_t, [_P, C.c_bool, C.c_uint32, C.c_double, C.c_double, C.POINTER(Frame),
                                        C.c_size_t]),
    "qempc_core_status_result": (None, [_P, C.c_size_t]),
    "qempc_core_deadline": (C.c_double, [_P]),
    "qempc_core_record": (C.POINTER(Record), [_P]),
    "qempc_core_counters": (C.POINTER(Counters), [_P]),
    "qempc_core_close": (C.c_size_t, [_P, C.POINTER(Frame), C.c_size_t]),
}

_LIBS: dict[str, C.CDLL] = {}


def load_library(path: str | Path, signatures: Optional[dict] = None) -> C.CDLL:
    """A core's shared library (loaded once per path), with its functions' signatures set
    (``{name: (restype, argtypes)}``, default: this core's)."""
    key = str(Path(path).resolve())
    lib = _LIBS.get(key)
    if lib is None:
        lib = C.CDLL(key)
        for name, (res, args) in (signatures if signatures is not None else _SIGS).items():
            f = getattr(lib, name)
            f.restype, f.argtypes = res, args
        _LIBS[key] = lib
    return lib


def to_frame(msg: can.Message) -> Frame:
    """A python-can message as the core's frame."""
    f = Frame()
    f.id = int(msg.arbitration_id)
    f.flags = ((FLAG_EXTENDED if msg.is_extended_id else 0) | (FLAG_REMOTE if msg.is_remote_frame else 0)
               | (FLAG_ERROR if msg.is_error_frame else 0) | (FLAG_FD if msg.is_fd else 0))
    data = bytes(msg.data or b"")[:64]
    f.dlc = min(int(msg.dlc), 255)
    f.len = len(data)
    for i, b in enumerate(data):
        f.data[i] = b
    return f


def to_message(f: Frame, timestamp: float = 0.0) -> can.Message:
    """The core's frame as a python-can message."""
    return can.Message(timestamp=timestamp, arbitration_id=int(f.id), is_extended_id=bool(f.flags & FLAG_EXTENDED),
                       dlc=int(f.dlc), data=bytes(f.data[:f.len]), is_fd=bool(f.flags & FLAG_FD), check=False)


class QempcCore:
    """One C controller core (``qempc_core_t``).

    :param library: path of ``libqempc_core.so`` (:mod:`qempc_gen_core`).
    :param deadline_check: count late reaction latencies as deadline misses (the lockstep HIL: False).
    """

    def __init__(self, library: str | Path, deadline_check: bool = True) -> None:
        self.lib = lib = load_library(library)
        self._buf = C.create_string_buffer(lib.qempc_core_size())
        self.ok = bool(lib.qempc_core_init(self._buf))
        lib.qempc_core_set_deadline_check(self._buf, bool(deadline_check))
        self._tx = (Frame * MAX_TX)()

    def start(self, now: float) -> None:
        self.lib.qempc_core_start(self._buf, now)

    def receive(self, msg: can.Message, now: float) -> bool:
        """One received frame at loop time ``now``; True if it is a new valid trigger frame."""
        return bool(self.lib.qempc_core_receive(self._buf, C.byref(to_frame(msg)), now))

    def due(self, now: float) -> int:
        """NONE, TRIGGERED or WATCHDOG (TriggeredLoop.service's decision; starts the core)."""
        return int(self.lib.qempc_core_due(self._buf, now))

    def _out(self, n: int, now: float) -> list[can.Message]:
        return [to_message(self._tx[i], now) for i in range(n)]

    def cycle(self, now: float, triggered: bool, compute: float = 0.0) -> list[can.Message]:
        """One cycle; the frames to send (ValveCommand, then both ControllerStatus pages)."""
        n = self.lib.qempc_core_cycle(self._buf, now, bool(triggered), float(compute), self._tx, MAX_TX)
        return self._out(n, now)

    def service(self, now: float, compute: float = 0.0) -> Optional[list[can.Message]]:
        """TriggeredLoop.service after the frames were received: the cycle's frames, or None."""
        due = self.due(now)
        if due == NONE:
            return None
        return self.cycle(now, due == TRIGGERED, compute)

    def deadline(self) -> float:
        return float(self.lib.qempc_core_deadline(self._buf))

    def record(self) -> Record:
        """The last cycle's record (a copy)."""
        r = self.lib.qempc_core_record(self._buf).contents
        out = Record()
        C.pointer(out)[0] = r
        return out

    def counters(self) -> dict:
        """The loop's counters (qempc_core_counters_t)."""
        c = self.lib.qempc_core_counters(self._buf).contents
        return {name: int(getattr(c, name)) for name, _ in Counters._fields_}

    def set_log_fault(self, on: bool) -> None:
        self.lib.qempc_core_set_log_fault(self._buf, bool(on))

    def close(self) -> list[can.Message]:
        """The failsafe ValveCommand and the final STOPPED status (empty the second time)."""
        n = self.lib.qempc_core_close(self._buf, self._tx, MAX_TX)
        return self._out(n, math.nan)
