"""Differential fuzzing of the C receiver (ecu/) against dbc.codec.FrameDecoder.

:func:`scenario` makes a seeded, reproducible stream of operations on a bus of the
contract: every message's live sender cycle by cycle (valid frames with random in-range
values), counter jumps, silent senders, repeated frames, bit flips in the CRC and the
payload, random payloads and raw values at the range boundaries with a valid CRC,
wrong DLC or length, error / remote / FD frames, extended and unknown ids, a second
sender interleaved with the live one, resets, ``check`` once per receive cycle (and
extra ones) and transmit-side ``protect`` requests. :func:`reference` runs it through
the Python codec, :func:`run_ctypes` / :func:`run_exe` through the C one, both into the
same fixed records (``ecu/qempc_harness.h``), compared byte for byte by :func:`compare`.

CLI (what ``make``-less reproduction needs)::

    python ecu/qempc_fuzz.py --frames 100000 --seed 1 [--sanitize] [--out build/ecu]
"""
from __future__ import annotations

import argparse
import ctypes
import os
import random
import struct
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
for p in (str(HERE), str(ROOT)):
    if p not in sys.path:
        sys.path.insert(0, p)

import can  # noqa: E402

import qempc_gen  # noqa: E402
from dbc import load_database  # noqa: E402
from dbc.codec import E2EStatus, FrameDecoder, FrameEncoder, FrameError, e2e_crc  # noqa: E402

OP_FRAME, OP_CHECK, OP_RESET, OP_PROTECT = 0, 1, 2, 3
F_EXT, F_REMOTE, F_ERROR, F_FD = 1, 2, 4, 8
IN_FMT = struct.Struct("<BBBBB3xI64s")
OUT_SIZE = 80
N_VALUES = 8
NO = 0xFF
#: dbc FrameError.reason -> qempc_rx_result_t
RESULTS = {"unknown_id": 1, "error_frame": 2, "remote_frame": 3, "can_fd_frame": 4,
           "bad_length": 5, "bad_crc": 6, "counter": 7, "wrong_sequence": 8, "sync": 9,
           "out_of_range": 10}
RESULT_NAMES = ["accepted"] + sorted(RESULTS, key=RESULTS.get)
STATUSES = list(E2EStatus)
OP_NAMES = ["frame", "check", "reset", "protect"]


@dataclass
class Op:
    kind: int
    message: int = NO                     # check / reset / protect
    frame: can.Message | None = None      # frame
    payload: bytes = b""                  # protect: the payload with counter and CRC zeroed
    expected: bytes = b""                 # protect: what the Python encoder sent

    def record(self) -> bytes:
        if self.kind == OP_FRAME:
            f = self.frame
            flags = ((F_EXT if f.is_extended_id else 0) | (F_REMOTE if f.is_remote_frame else 0)
                     | (F_ERROR if f.is_error_frame else 0) | (F_FD if f.is_fd else 0))
            data = bytes(f.data or b"")
            return IN_FMT.pack(OP_FRAME, flags, f.dlc & 0xFF, len(data), NO, f.arbitration_id, data)
        return IN_FMT.pack(self.kind, 0, 0, len(self.payload), self.message, 0, self.payload)


class _Contract:
    """What the generator needs of the DBC (independently of the C table)."""

    def __init__(self) -> None:
        self.db = load_database()
        self.messages = qempc_gen.core_messages(self.db)
        self.index = {m.frame_id: i for i, m in enumerate(self.messages)}
        self.values = [[s for s in m.signals if s.name not in ("Crc", "AliveCounter")]
                       for m in self.messages]

    @staticmethod
    def limits(sig) -> tuple[int, int]:
        lo, hi = ((-(1 << sig.length - 1), (1 << sig.length - 1) - 1) if sig.is_signed
                  else (0, (1 << sig.length) - 1))
        if sig.minimum is not None:
            lo = max(lo, round((sig.minimum - sig.offset) / sig.scale + 0.4999999))
        if sig.maximum is not None:
            hi = min(hi, round((sig.maximum - sig.offset) / sig.scale - 0.4999999))
        return lo, hi

    @staticmethod
    def bits(sig) -> tuple[int, int]:
        return ((-(1 << sig.length - 1), (1 << sig.length - 1) - 1) if sig.is_signed
                else (0, (1 << sig.length) - 1))


def _raw_signals(c: _Contract, i: int, rng: random.Random, mode: str) -> dict[str, int]:
    """Raw values of one frame of message i: 'valid' in range, 'edge' one at a boundary."""
    msg = c.messages[i]
    page = None
    out: dict[str, int] = {}
    sigs = c.values[i]
    for sig in sigs:
        if sig.is_multiplexer:
            page = rng.randrange(1 << sig.length)
            out[sig.name] = page
    for sig in sigs:
        if sig.is_multiplexer:
            continue
        if sig.multiplexer_ids and page not in sig.multiplexer_ids:
            continue
        if sig.choices and rng.random() < 0.7:
            out[sig.name] = int(rng.choice(list(sig.choices)))
        else:
            lo, hi = c.limits(sig)
            out[sig.name] = rng.randint(lo, hi)
    if mode == "edge":
        sig = rng.choice([s for s in sigs if s.name in out and not s.is_multiplexer])
        lo, hi = c.limits(sig)
        blo, bhi = c.bits(sig)
        out[sig.name] = min(max(rng.choice((lo - 1, lo, lo + 1, hi - 1, hi, hi + 1, blo, bhi)),
                                blo), bhi)
    _ = msg
    return out


def _payload(c: _Contract, i: int, raw: dict[str, int], counter: int) -> bytearray:
    msg = c.messages[i]
    data = bytearray(msg.encode({**raw, "Crc": 0, "AliveCounter": counter}, scaling=False,
                                strict=False))
    data[0] = e2e_crc(msg.name, data, c.db)
    return data


def _frame(fid: int, data: bytes | bytearray, *, dlc: int | None = None, ext: bool = False,
           remote: bool = False, error: bool = False, fd: bool = False) -> can.Message:
    return can.Message(arbitration_id=fid, data=bytes(data), dlc=len(data) if dlc is None else dlc,
                       is_extended_id=ext, is_remote_frame=remote, is_error_frame=error, is_fd=fd,
                       check=False)


def scenario(seed: int, n_frames: int) -> list[Op]:
    """A reproducible mix of at least ``n_frames`` frames plus check / reset / protect ops."""
    rng = random.Random(seed)
    c = _Contract()
    n = len(c.messages)
    live = [rng.randrange(16) for _ in range(n)]
    last: list[bytearray | None] = [None] * n
    silent = [0] * n
    second: list[list[int] | None] = [None] * n      # [counter, cycles left]
    tx = FrameEncoder(c.db)
    ops: list[Op] = []
    frames = 0
    known = set(c.index)
    while frames < n_frames:
        cycle: list[Op] = []
        for i, msg in enumerate(c.messages):
            if silent[i]:
                silent[i] -= 1
                continue
            if rng.random() < 0.03:
                silent[i] = rng.randint(1, 16)
                continue
            u = rng.random()
            if u < 0.05:                                   # frames lost: counter jump
                live[i] = (live[i] + rng.choice((1, 1, 1, 2, 2, 3, rng.randint(1, 15)))) % 16
            elif u < 0.06:                                 # the sender restarts anywhere
                live[i] = rng.randrange(16)
            mode = "edge" if rng.random() < 0.06 else "valid"
            data = _payload(c, i, _raw_signals(c, i, rng, mode), live[i])
            live[i] = (live[i] + 1) % 16
            u = rng.random()
            fid = msg.frame_id
            if u < 0.06 and last[i] is not None:           # a repeated frame
                frame = _frame(fid, last[i])
            elif u < 0.11:                                 # bit flip in the CRC byte
                data[0] ^= 1 << rng.randrange(8)
                frame = _frame(fid, data)
            elif u < 0.17:                                 # 1..3 bit flips in the payload
                for _ in range(rng.randint(1, 3)):
                    data[rng.randrange(1, len(data))] ^= 1 << rng.randrange(8)
                frame = _frame(fid, data)
            elif u < 0.21:                                 # random payload, valid CRC
                data = bytearray(rng.randbytes(len(data)))
                data[0] = e2e_crc(msg.name, data, c.db)
                frame = _frame(fid, data)
            elif u < 0.245:                                # wrong DLC and/or length
                k = rng.randrange(3)
                body = bytes(data) if k == 0 else bytes(data[:rng.randrange(8)]) if k == 1 \
                    else bytes(data) + rng.randbytes(rng.randint(1, 4))
                dlc = rng.randrange(16) if k == 0 else len(body) if rng.random() < 0.5 else 8
                if dlc == 8 and len(body) == 8:
                    dlc = 7
                frame = _frame(fid, body, dlc=dlc)
            elif u < 0.26:                                 # error / remote / FD / extended
                kind = rng.randrange(4)
                frame = _frame(fid, data, error=kind == 0, remote=kind == 1, fd=kind == 2,
                               ext=kind == 3)
            else:
                frame = _frame(fid, data)
            last[i] = bytearray(frame.data) if len(frame.data) == 8 else last[i]
            cycle.append(Op(OP_FRAME, frame=frame))
            if second[i] is None and rng.random() < 0.003:  # a second sender joins
                second[i] = [(live[i] + rng.randint(1, 15)) % 16, rng.randint(3, 30)]
            if second[i] is not None:
                ctr, left = second[i]
                cycle.append(Op(OP_FRAME, frame=_frame(fid, _payload(
                    c, i, _raw_signals(c, i, rng, "valid"), ctr))))
                second[i] = [(ctr + rng.choice((1, 1, 1, 2))) % 16, left - 1] if left > 1 else None
            if rng.random() < 0.05:                        # transmit side
                raw = _raw_signals(c, i, rng, "valid")
                signals = {k: v * s.scale + s.offset if not s.choices else v
                           for k, v in raw.items() for s in [msg.get_signal_by_name(k)]}
                try:
                    sent = tx.encode_pdu(msg.name, signals)
                except Exception:                          # a physical value off by rounding
                    sent = None
                if sent is not None:
                    zeroed = bytearray(sent)         # what cantools' pack leaves to qempc_protect
                    crc, ctr = msg.get_signal_by_name("Crc"), msg.get_signal_by_name("AliveCounter")
                    zeroed[crc.start // 8] = 0
                    zeroed[ctr.start // 8] &= ~(0x0F << ctr.start % 8) & 0xFF
                    cycle.append(Op(OP_PROTECT, message=i, payload=bytes(zeroed),
                                    expected=bytes(sent)))
        if rng.random() < 0.08:                            # other nodes' frames
            fid = rng.randrange(0x800) if rng.random() < 0.9 else rng.randrange(1 << 29)
            if fid not in known:
                cycle.append(Op(OP_FRAME, frame=_frame(fid, rng.randbytes(8))))
            else:
                cycle.append(Op(OP_FRAME, frame=_frame(rng.randrange(1 << 29), rng.randbytes(8),
                                                       ext=True)))
        if rng.random() < 0.2:
            rng.shuffle(cycle)
        for op in cycle:
            ops.append(op)
            if op.kind == OP_FRAME:
                frames += 1
            if rng.random() < 0.02:                        # a check between two frames
                ops.append(Op(OP_CHECK, message=rng.randrange(n)))
        for i in range(n):                                 # the receive cycle
            if rng.random() < 0.95:
                ops.append(Op(OP_CHECK, message=i))
        if rng.random() < 0.003:
            ops.append(Op(OP_RESET, message=NO if rng.random() < 0.3 else rng.randrange(n)))
    return ops


def _state(dec: FrameDecoder, c: _Contract, i: int, rec: bytearray) -> None:
    rec[1] = i
    if i == NO:
        return
    rx = dec.receiver(c.messages[i].name)
    rec[2] = STATUSES.index(rx.status)
    rec[4] = rx.lost
    rec[5] = rx.allowed_delta
    rec[6] = rx.sync_remaining
    rec[7] = NO if rx.last_counter is None else rx.last_counter


def reference(ops: list[Op], sync_frames: int = 2,
              max_no_new_or_repeated: int | None = None) -> tuple[bytes, list[int]]:
    """The Python codec's records for ``ops`` and its counters (as qempc_harness_counters)."""
    c = _Contract()
    dec = FrameDecoder(c.db, sync_frames=sync_frames, max_no_new_or_repeated=max_no_new_or_repeated)
    out = bytearray()
    for op in ops:
        rec = bytearray(OUT_SIZE)
        rec[3] = NO
        i = NO
        if op.kind == OP_FRAME:
            f = op.frame
            if not (f.is_error_frame or f.is_remote_frame or f.is_fd or f.is_extended_id):
                i = c.index.get(f.arbitration_id, NO)
            try:
                got = dec.decode(f)
            except FrameError as exc:
                rec[0] = RESULTS[exc.reason]
            else:
                rec[3] = got.counter
                names = [s.name for s in c.values[i]]
                present = 0
                for name, value in got.signals.items():
                    k = names.index(name)
                    present |= 1 << k
                    rec[16 + 8 * k:24 + 8 * k] = struct.pack("<d", float(value))
                rec[8:12] = struct.pack("<I", present)
        elif op.kind == OP_CHECK:
            i = op.message
            rec[0] = STATUSES.index(dec.check(c.messages[i].name))
        elif op.kind == OP_RESET:
            i = op.message
            dec.reset(None if i == NO else c.messages[i].name)
        else:
            i = op.message
            rec[0] = op.expected[1] & 0x0F
            rec[16:16 + len(op.expected)] = op.expected
        _state(dec, c, i, rec)
        out += rec
    counters = [dec.accepted] + [0] * (1 + len(RESULTS))   # rejections[0] (accepted) unused in C
    for reason, count in dec.rejections.items():
        counters[1 + RESULTS[reason]] += count
    counters += [dec.lost[m.name] for m in c.messages]
    for m in c.messages:
        outcomes = dec.receiver(m.name).outcomes
        counters += [outcomes[s] for s in STATUSES]
    return bytes(out), counters


def _no_new(max_no_new_or_repeated: int | None) -> int:
    return NO if max_no_new_or_repeated is None else max_no_new_or_repeated


def run_ctypes(lib_path: Path, ops: list[Op], sync_frames: int = 2,
               max_no_new_or_repeated: int | None = None) -> tuple[bytes, list[int]]:
    """The C receiver's records (shared library from ecu/qempc_build.py) and its counters."""
    lib = ctypes.CDLL(str(lib_path))
    lib.qempc_harness_size.restype = ctypes.c_size_t
    lib.qempc_harness_run.restype = ctypes.c_size_t
    lib.qempc_harness_run.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_size_t, ctypes.c_void_p]
    lib.qempc_harness_init.argtypes = [ctypes.c_void_p, ctypes.c_uint8, ctypes.c_uint8]
    lib.qempc_harness_counters.restype = ctypes.c_size_t
    lib.qempc_harness_counters.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
    state = ctypes.create_string_buffer(lib.qempc_harness_size())
    lib.qempc_harness_init(state, sync_frames, _no_new(max_no_new_or_repeated))
    records = b"".join(op.record() for op in ops)
    out = ctypes.create_string_buffer(len(ops) * OUT_SIZE)
    lib.qempc_harness_run(state, records, len(ops), out)
    counters = (ctypes.c_uint32 * 4096)()
    k = lib.qempc_harness_counters(state, counters)
    return out.raw, list(counters[:k])


def run_exe(exe: Path, ops: list[Op], sync_frames: int = 2,
            max_no_new_or_repeated: int | None = None) -> tuple[bytes, str]:
    """The C receiver's records from the harness executable (e.g. under sanitizers) and
    its stderr; raises if it fails (a sanitizer report aborts it)."""
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "in.bin", Path(tmp) / "out.bin"
        src.write_bytes(b"".join(op.record() for op in ops))
        env = {**os.environ, "ASAN_OPTIONS": "detect_leaks=1:abort_on_error=0:halt_on_error=1",
               "UBSAN_OPTIONS": "print_stacktrace=1:halt_on_error=1"}
        res = subprocess.run([str(exe), str(src), str(dst), str(sync_frames),
                              str(_no_new(max_no_new_or_repeated))],
                             capture_output=True, text=True, env=env)
        if res.returncode != 0:
            raise RuntimeError(f"{exe.name} exited {res.returncode}:\n{res.stderr[-4000:]}")
        return dst.read_bytes(), res.stderr


def _describe(ops: list[Op], k: int, rec: bytes) -> str:
    op = ops[k]
    what = OP_NAMES[op.kind]
    if op.kind == OP_FRAME:
        f = op.frame
        what += (f" id=0x{f.arbitration_id:X} dlc={f.dlc} data={bytes(f.data).hex()} "
                 f"ext={f.is_extended_id} rtr={f.is_remote_frame} err={f.is_error_frame} fd={f.is_fd}")
    else:
        what += f" message={op.message}"
    res = RESULT_NAMES[rec[0]] if op.kind == OP_FRAME and rec[0] < len(RESULT_NAMES) else \
        STATUSES[rec[0]].name if op.kind == OP_CHECK and rec[0] < len(STATUSES) else str(rec[0])
    values = struct.unpack("<8d", rec[16:80])
    return (f"#{k} {what}: result={res} msg={rec[1]} status={rec[2]} counter={rec[3]} lost={rec[4]} "
            f"allowed={rec[5]} sync={rec[6]} last={rec[7]} present={rec[8:12].hex()} values={values}")


def compare(ops: list[Op], expected: bytes, got: bytes, limit: int = 5) -> tuple[int, list[str]]:
    """(number of differing records, descriptions of the first ``limit``)."""
    if len(expected) != len(got):
        return len(ops), [f"record stream lengths differ: {len(expected)} != {len(got)}"]
    diffs, notes = 0, []
    for k in range(len(ops)):
        a, b = expected[k * OUT_SIZE:(k + 1) * OUT_SIZE], got[k * OUT_SIZE:(k + 1) * OUT_SIZE]
        if a != b:
            diffs += 1
            if len(notes) < limit:
                notes.append(f"python: {_describe(ops, k, a)}\n     C: {_describe(ops, k, b)}")
    return diffs, notes


def mix(ops: list[Op], expected: bytes) -> dict[str, int]:
    """How many ops of each kind and frames of each Python outcome the stream holds."""
    counts: dict[str, int] = {}
    for k, op in enumerate(ops):
        key = OP_NAMES[op.kind]
        if op.kind == OP_FRAME:
            key = "frame:" + RESULT_NAMES[expected[k * OUT_SIZE]]
        counts[key] = counts.get(key, 0) + 1
    return dict(sorted(counts.items()))


#: (seed offset, sync_frames, max_no_new_or_repeated) of a fuzz campaign: the default
#: receiver and two other configurations of profile 1's parameters
CONFIGS = ((0, 2, None), (1, 1, 0), (2, 0, 3))


def main(argv: list[str] | None = None) -> int:
    import qempc_build as ecu_build
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100_000, help="frames in total")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--sanitize", action="store_true", help="the ASan+UBSan harness executable")
    parser.add_argument("--clang-trap", action="store_true",
                        help="clang's undefined+integer sanitizers in trap mode instead")
    parser.add_argument("--out", type=Path, default=ROOT / "build" / "ecu")
    args = parser.parse_args(argv)
    src = ecu_build.generate(args.out)
    runner = ecu_build.build_harness(src, sanitize=args.sanitize, clang_trap=args.clang_trap)
    total_frames = total_diffs = 0
    for offset, sync, stale in CONFIGS:
        ops = scenario(args.seed * 1000 + offset, args.frames // len(CONFIGS))
        expected, _ = reference(ops, sync, stale)
        got, stderr = run_exe(runner, ops, sync, stale)
        diffs, notes = compare(ops, expected, got)
        frames = sum(op.kind == OP_FRAME for op in ops)
        total_frames += frames
        total_diffs += diffs
        print(f"seed {args.seed * 1000 + offset} sync_frames={sync} max_no_new_or_repeated={stale}: "
              f"{len(ops)} ops, {frames} frames, {diffs} differences, sanitizer output "
              f"{len(stderr.strip())} chars")
        print("  " + ", ".join(f"{k} {v}" for k, v in mix(ops, expected).items()))
        for note in notes:
            print("  " + note)
    print(f"total: {total_frames} frames, {total_diffs} differences")
    return 1 if total_diffs else 0


if __name__ == "__main__":
    sys.exit(main())
