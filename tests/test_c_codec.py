"""The C99 receive side of the CAN contract (ecu/) decides as dbc.codec does, frame for frame.

The C receiver (``ecu/qempc_e2e.c``: CRC-8 SAE J1850 and the E2E profile 1 state
machine; ``ecu/qempc_rx.c``: frame checks, with the signals unpacked and scaled by the
code ``cantools generate_c_source`` generates at build time, into the test's tmp dir)
and the Python :class:`dbc.codec.FrameDecoder` run the same seeded operation streams
(``ecu/qempc_fuzz.py``: valid sequences, counter jumps, silent senders, repeats, CRC and
payload bit flips, random payloads with a valid CRC, range boundaries, wrong DLC and
length, error / remote / FD / extended frames, unknown ids, interleaved second senders,
resets, ``check`` per receive cycle and in between, transmit-side counter + CRC fill).
Per operation both write an 80-byte record: result (accept or rejection reason, or the
check's status), message, the receiver's status, counter, lost, allowed delta,
sync_remaining and last counter, and the decoded physical values as IEEE doubles:
the records must be equal byte for byte (values bit-exact, no tolerance).

Default suite: a short run through ctypes (gcc, no sanitizers) and self-checks that a
wrong CRC polynomial and a wrong sync_frames are caught. ``-m slow``: 10^5+ frames
under ASan + UBSan, the warning gates (gcc, clang, arm-none-eabi-gcc) and the cantools
command's output. Skipped where gcc is missing.
"""
from __future__ import annotations

import ctypes
import random
import shutil
import sys
from pathlib import Path

import pytest

ECU = Path(__file__).resolve().parent.parent / "ecu"
if str(ECU) not in sys.path:
    sys.path.insert(0, str(ECU))

import qempc_build  # noqa: E402
import qempc_fuzz  # noqa: E402
import qempc_gen  # noqa: E402

from dbc import load_database  # noqa: E402
from dbc.codec import crc8_j1850, e2e_crc  # noqa: E402

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is not installed")

SHORT_FRAMES = 3000   # per configuration of qempc_fuzz.CONFIGS (3): ~9000 frames
SLOW_FRAMES = 34_000  # per configuration: > 10^5 frames in all


@pytest.fixture(scope="module")
def sources(tmp_path_factory: pytest.TempPathFactory) -> qempc_build.Sources:
    return qempc_build.generate(tmp_path_factory.mktemp("ecu"))


@pytest.fixture(scope="module")
def lib(sources: qempc_build.Sources) -> Path:
    return qempc_build.build_shared(sources, opt="-O0")


def _run(lib: Path, seed: int, frames: int, sync: int, stale: int | None,
         python_sync: int | None = None):
    ops = qempc_fuzz.scenario(seed, frames)
    expected, py_counters = qempc_fuzz.reference(ops, sync if python_sync is None else python_sync,
                                                 stale)
    got, c_counters = qempc_fuzz.run_ctypes(lib, ops, sync, stale)
    diffs, notes = qempc_fuzz.compare(ops, expected, got)
    return ops, expected, diffs, notes, py_counters, c_counters


def test_crc_matches_the_codec(lib: Path) -> None:
    c = ctypes.CDLL(str(lib))
    c.qempc_crc8_j1850.restype = ctypes.c_uint8
    c.qempc_crc8_j1850.argtypes = [ctypes.c_char_p, ctypes.c_size_t]
    c.qempc_e2e_crc.restype = ctypes.c_uint8
    c.qempc_e2e_crc.argtypes = [ctypes.c_char_p, ctypes.c_size_t, ctypes.c_size_t, ctypes.c_uint16]
    assert c.qempc_crc8_j1850(b"123456789", 9) == 0x4B == crc8_j1850(b"123456789")
    rng = random.Random(5)
    db = load_database()
    for _ in range(300):
        msg = rng.choice(db.messages)
        data = rng.randbytes(8)
        assert c.qempc_e2e_crc(data, 8, 0, qempc_gen._attr(msg, "E2EDataId", None)) == \
            e2e_crc(msg.name, data, db)


@pytest.mark.parametrize("offset,sync,stale", qempc_fuzz.CONFIGS)
def test_short_fuzz_equals_python(lib: Path, offset: int, sync: int, stale: int | None) -> None:
    ops, expected, diffs, notes, py_counters, c_counters = _run(lib, 100 + offset, SHORT_FRAMES,
                                                                 sync, stale)
    assert diffs == 0, "\n".join(notes)
    assert c_counters == py_counters
    mix = qempc_fuzz.mix(ops, expected)
    wanted = {"frame:" + r for r in qempc_fuzz.RESULT_NAMES} | {"check", "protect"}
    if sync == 0:
        wanted.discard("frame:sync")   # no resynchronisation frames to reject
    assert wanted <= mix.keys(), f"the stream misses {sorted(wanted - mix.keys())}: {mix}"
    # the window grows with cycles without data: some frame accepted with more than 1 lost
    lost = [expected[k * 80 + 4] for k, op in enumerate(ops)
            if op.kind == qempc_fuzz.OP_FRAME and expected[k * 80] == 0]
    assert max(lost) >= 2


def test_a_wrong_crc_polynomial_is_caught(sources: qempc_build.Sources) -> None:
    wrong = qempc_build.build_shared(sources, defines=("QEMPC_CRC8_POLY=0x2Fu",),
                                     name="libqempc_rx_poly2f.so", opt="-O0")
    ops, expected, diffs, notes, _, _ = _run(wrong, 7, 300, 2, None)
    assert diffs > 100, "a CRC-8 with polynomial 0x2F went unnoticed"


def test_a_wrong_sync_frames_is_caught(lib: Path) -> None:
    _, _, diffs, _, py_counters, c_counters = _run(lib, 8, 600, 1, None, python_sync=2)
    assert diffs > 0 and c_counters != py_counters


@pytest.mark.slow
def test_warning_gates(sources: qempc_build.Sources) -> None:
    gates = qempc_build.warning_gates(sources)
    assert "gcc" in gates
    assert gates == {name: [] for name in gates}, gates
    if shutil.which("nm"):
        assert qempc_build.core_imports(sources) <= qempc_build.CORE_LIBC   # no malloc, no printf


@pytest.mark.slow
def test_cantools_command_output_is_what_is_built(tmp_path: Path, sources: qempc_build.Sources) -> None:
    cli = qempc_build.generate(tmp_path, use_cli=True)

    def body(path: Path) -> list[str]:
        return [line for line in path.read_text().splitlines() if "generated by cantools" not in line]

    for name in ("clutch.c", "clutch.h", "qempc_contract.c", "qempc_contract.h"):
        assert body(cli.out_dir / name) == body(sources.out_dir / name)


@pytest.mark.slow
def test_fuzz_under_sanitizers(sources: qempc_build.Sources) -> None:
    """>= 10^5 frames through gcc's ASan + UBSan build (a report aborts it: non-zero exit) and,
    where clang is installed, clang's undefined + integer sanitizers in trap mode."""
    exes = [qempc_build.build_harness(sources, sanitize=True)]
    binary = exes[0].read_bytes()
    assert b"__asan_init" in binary and b"__ubsan_handle" in binary
    if shutil.which("clang"):
        exes.append(qempc_build.build_harness(sources, clang_trap=True))
    frames = 0
    for offset, sync, stale in qempc_fuzz.CONFIGS:
        ops = qempc_fuzz.scenario(2000 + offset, SLOW_FRAMES)
        expected, _ = qempc_fuzz.reference(ops, sync, stale)
        for exe in exes:
            got, stderr = qempc_fuzz.run_exe(exe, ops, sync, stale)
            assert "runtime error" not in stderr and "Sanitizer" not in stderr, stderr
            diffs, notes = qempc_fuzz.compare(ops, expected, got)
            assert diffs == 0, f"{exe.name}:\n" + "\n".join(notes)
        frames += sum(op.kind == qempc_fuzz.OP_FRAME for op in ops)
    assert frames >= 100_000


#: (file, original text, mutated text): small slips of a port, each must be caught by the
#: short fuzz (applied to copies in the test's tmp dir, never committed)
MUTANTS = {
    "the window never grows": ("qempc_e2e.c", "            rx->missed++;", "            rx->missed += 0u;"),
    "a corrupted frame counts as new data": (
        "qempc_e2e.c", "    rx->fresh = 1u;\n    return set_status(rx, QEMPC_E2E_WRONG_CRC);",
        "    rx->fresh = 1u;\n    rx->advanced = 1u;\n    return set_status(rx, QEMPC_E2E_WRONG_CRC);"),
    "window off by one": ("qempc_e2e.c", "(delta <= qempc_e2e_allowed_delta(rx))",
                          "(delta < qempc_e2e_allowed_delta(rx))"),
    "REPEATED is not stale": (
        "qempc_e2e.c",
        "if ((status == QEMPC_E2E_REPEATED) || (status == QEMPC_E2E_NO_NEW_DATA))",
        "if (status == QEMPC_E2E_NO_NEW_DATA)"),
    "ranges before the counter": (
        "qempc_rx.c", "    msg->unpack(frame->data, &out->signals);\n",
        "    msg->unpack(frame->data, &out->signals);\n"
        "    if (out->signals.in_range == 0u) { return QEMPC_RX_OUT_OF_RANGE; }\n"),
    "length check on the DLC only": (
        "qempc_rx.c", "if ((frame->dlc != msg->length) || (frame->len != msg->length))",
        "if (frame->dlc != msg->length)"),
    "data id high byte first": (
        "qempc_e2e.c",
        "    crc = crc8_update(crc, (uint8_t)(data_id & 0xFFu));\n"
        "    crc = crc8_update(crc, (uint8_t)(data_id >> 8u));",
        "    crc = crc8_update(crc, (uint8_t)(data_id >> 8u));\n"
        "    crc = crc8_update(crc, (uint8_t)(data_id & 0xFFu));"),
}


@pytest.mark.slow
@pytest.mark.parametrize("mutant", sorted(MUTANTS))
def test_mutants_are_caught(tmp_path: Path, sources: qempc_build.Sources, mutant: str) -> None:
    filename, original, mutated = MUTANTS[mutant]
    core = []
    for path in sources.core:
        text = path.read_text()
        if path.name == filename:
            assert original in text, f"{mutant}: the original text is no longer in {filename}"
            text = text.replace(original, mutated)
            copy = tmp_path / path.name
            copy.write_text(text)
            path = copy
        core.append(path)
    lib = qempc_build.build_shared(qempc_build.Sources(sources.out_dir, core, sources.generated),
                                   name=f"libqempc_rx_mutant_{sorted(MUTANTS).index(mutant)}.so",
                                   opt="-O0")
    diffs = sum(_run(lib, 100 + offset, SHORT_FRAMES, sync, stale)[2]
                for offset, sync, stale in qempc_fuzz.CONFIGS)
    assert diffs > 0, f"mutant {mutant!r} went unnoticed"
