"""Generate the C message table of the qempc contract from ``dbc/clutch.dbc``.

Writes, into one build directory (never committed):

* ``<db>.h`` / ``<db>.c``: ``cantools generate_c_source`` of the DBC (pack, unpack,
  scaling and range functions per signal), unchanged;
* ``qempc_contract.h`` / ``qempc_contract.c``: the table ``qempc_contract[]`` the
  hand-written receiver (``ecu/qempc_rx.c``) runs on: per message the frame id, length,
  Crc byte, AliveCounter position, ``E2EDataId``, ``E2EMaxDeltaCounter`` and an unpack
  function that calls only the cantools-generated ``*_unpack``, ``*_decode`` and
  ``*_is_in_range`` functions (plus the choice values outside the range, which
  ``dbc.codec`` also accepts).

Usage: ``python ecu/qempc_gen.py OUTDIR [--dbc PATH]``.
"""
from __future__ import annotations

import argparse
import math
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import cantools  # noqa: E402
from cantools.database.can import c_source  # noqa: E402
from cantools.database.can.c_source import camel_to_snake_case  # noqa: E402

CRC_SIGNAL = "Crc"
COUNTER_SIGNAL = "AliveCounter"
DEFAULT_MAX_DELTA_COUNTER = 2


def _attr(msg, name: str, default: int | None) -> int:
    attrs = msg.dbc.attributes if msg.dbc is not None else {}
    if name not in attrs:
        if default is None:
            raise ValueError(f"message {msg.name}: attribute {name} missing")
        return default
    return int(attrs[name].value)


def _raw_limits(sig) -> tuple[int, int]:
    """The raw range dbc.codec accepts (the same rule as its _layout)."""
    lo, hi = ((-(1 << sig.length - 1), (1 << sig.length - 1) - 1) if sig.is_signed
              else (0, (1 << sig.length) - 1))
    if sig.minimum is not None:
        lo = max(lo, math.ceil((sig.minimum - sig.offset) / sig.scale - 1e-6))
    if sig.maximum is not None:
        hi = min(hi, math.floor((sig.maximum - sig.offset) / sig.scale + 1e-6))
    return lo, hi


def _lit(value: int, signed: bool) -> str:
    return f"({value})" if signed else f"{value}u"


def value_signals(msg) -> list:
    """The signals qempc_signals_t.value[] holds, in DBC order (all but Crc, AliveCounter)."""
    return [s for s in msg.signals if s.name not in (CRC_SIGNAL, COUNTER_SIGNAL)]


def _unpack_function(db_name: str, msg) -> str:
    snake = camel_to_snake_case(msg.name)
    pre = f"{db_name}_{snake}"
    ctr = msg.get_signal_by_name(COUNTER_SIGNAL)
    lines = [f"static void unpack_{snake}(const uint8_t *data, qempc_signals_t *out)", "{",
             f"    struct {pre}_t msg;", "",
             f"    (void){pre}_init(&msg);",
             f"    (void){pre}_unpack(&msg, data, {msg.length}u);",
             f"    out->counter = (uint8_t)msg.{camel_to_snake_case(ctr.name)};",
             "    out->present = 0u;", "    out->in_range = 1u;"]
    for i, sig in enumerate(value_signals(msg)):
        if sig.is_float or sig.scale <= 0:
            raise NotImplementedError(f"{msg.name}.{sig.name}: float or non-positive factor")
        f = camel_to_snake_case(sig.name)
        lo, hi = _raw_limits(sig)
        extra = [int(v) for v in (sig.choices or {}) if not lo <= int(v) <= hi]
        ok = f"{pre}_{f}_is_in_range(msg.{f})" + "".join(
            f" || (msg.{f} == {_lit(v, sig.is_signed)})" for v in sorted(extra))
        body = [f"out->value[{i}] = {pre}_{f}_decode(msg.{f});",
                f"out->present |= (uint32_t)1u << {i}u;",
                f"if (!({ok})) {{", "    out->in_range = 0u;", "}"]
        if sig.multiplexer_ids:
            if len(sig.multiplexer_ids) > 8:
                raise NotImplementedError(f"{msg.name}.{sig.name}: too many multiplexer ids")
            mux = camel_to_snake_case(sig.multiplexer_signal)
            tests = [f"msg.{mux} == {v}u" for v in sig.multiplexer_ids]
            cond = tests[0] if len(tests) == 1 else " || ".join(f"({t})" for t in tests)
            lines.append(f"    if ({cond}) {{")
            lines += [f"        {b}" for b in body]
            lines.append("    }")
        else:
            lines += [f"    {b}" for b in body]
    lines.append("}")
    return "\n".join(lines)


def _check_message(msg) -> None:
    names = {s.name for s in msg.signals}
    if not {CRC_SIGNAL, COUNTER_SIGNAL} <= names:
        raise ValueError(f"{msg.name}: lacks Crc/AliveCounter")
    crc = msg.get_signal_by_name(CRC_SIGNAL)
    if crc.length != 8 or crc.byte_order != "little_endian" or crc.start % 8:
        raise NotImplementedError(f"{msg.name}.Crc must be a little-endian byte-aligned uint8")
    ctr = msg.get_signal_by_name(COUNTER_SIGNAL)
    if ctr.length != 4 or ctr.byte_order != "little_endian" or ctr.start % 8 > 4:
        raise NotImplementedError(f"{msg.name}.AliveCounter must be a little-endian uint4 in one byte")
    if msg.is_extended_frame or msg.is_fd or msg.length > 8:
        raise NotImplementedError(f"{msg.name}: only classical frames with standard ids")
    for mux in (s for s in msg.signals if s.is_multiplexer):
        pages = {i for s in msg.signals if s.multiplexer_signal == mux.name
                 for i in (s.multiplexer_ids or ())}
        if set(range(1 << mux.length)) - pages or mux.multiplexer_ids:
            raise NotImplementedError(f"{msg.name}.{mux.name}: every multiplexer value needs a page"
                                      f" (no nesting)")
    if len(value_signals(msg)) > 32:
        raise NotImplementedError(f"{msg.name}: more than 32 signals")


def cantools_c_source(db, db_name: str) -> tuple[str, str]:
    """(header, source) exactly as ``cantools generate_c_source`` writes them with its default
    options: the function the command calls, in this process (no second interpreter start)."""
    header, source, _, _ = c_source.generate(db, db_name, f"{db_name}.h", f"{db_name}.c",
                                             f"{db_name}_fuzzer.c", True, False, False, None, False)
    return header, source


def generate(out_dir: Path, dbc_path: Path | None = None, db_name: str = "clutch",
             use_cli: bool = False) -> list[Path]:
    """Generate the cantools C source (in process, or by running the ``cantools
    generate_c_source`` command with ``use_cli``) and the contract table; returns the .c files."""
    if dbc_path is None:
        import dbc
        dbc_path = Path(dbc.DBC_PATH)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    db = cantools.database.load_file(str(dbc_path), strict=True)
    if use_cli:
        subprocess.run([sys.executable, "-m", "cantools", "generate_c_source", str(dbc_path),
                        "--database-name", db_name, "-o", str(out_dir)],
                       check=True, capture_output=True, text=True)
    else:
        header, source = cantools_c_source(db, db_name)
        (out_dir / f"{db_name}.h").write_text(header)
        (out_dir / f"{db_name}.c").write_text(source)
    msgs = core_messages(db)
    for msg in msgs:
        _check_message(msg)
    max_signals = max(len(value_signals(m)) for m in msgs)
    h = ["/* Generated by ecu/qempc_gen.py from " + Path(dbc_path).name + ": do not edit. */",
         "#ifndef QEMPC_CONTRACT_H", "#define QEMPC_CONTRACT_H", "",
         f"#define QEMPC_N_MESSAGES {len(msgs)}u", f"#define QEMPC_MAX_SIGNALS {max_signals}u", ""]
    for i, msg in enumerate(msgs):
        h.append(f"#define QEMPC_MSG_{camel_to_snake_case(msg.name).upper()} {i}u")
    h += ["", "#endif", ""]
    c = ["/* Generated by ecu/qempc_gen.py from " + Path(dbc_path).name + ": do not edit. */",
         '#include "qempc_rx.h"', "",
         "/* cantools lays its message structs out with implicit padding (clang -Wpadded). */",
         "#if defined(__clang__)", "#pragma clang diagnostic push",
         '#pragma clang diagnostic ignored "-Wpadded"', "#endif",
         f'#include "{db_name}.h"', "#if defined(__clang__)", "#pragma clang diagnostic pop",
         "#endif", ""]
    for msg in msgs:
        snake = camel_to_snake_case(msg.name)
        sigs = value_signals(msg)
        names = ", ".join(f'"{s.name}"' for s in sigs)
        # the explicit size: cppcheck's MISRA 9.2 check reads a one-string list without it as a braced char array
        c += [f"static const char *const names_{snake}[{len(sigs)}u] = {{{names}}};", "",
              _unpack_function(db_name, msg), ""]
    c.append("const qempc_msg_desc_t qempc_contract[QEMPC_N_MESSAGES] = {")
    for msg in msgs:
        snake = camel_to_snake_case(msg.name)
        crc = msg.get_signal_by_name(CRC_SIGNAL)
        ctr = msg.get_signal_by_name(COUNTER_SIGNAL)
        data_id = _attr(msg, "E2EDataId", None)
        delta = _attr(msg, "E2EMaxDeltaCounter", DEFAULT_MAX_DELTA_COUNTER)
        if not 0 <= data_id <= 0xFFFF or not 1 <= delta <= 15:
            raise ValueError(f"{msg.name}: E2EDataId or E2EMaxDeltaCounter out of range")
        c.append(f'    {{"{msg.name}", names_{snake}, unpack_{snake}, 0x{msg.frame_id:03X}u, '
                 f"{data_id}u, {msg.length}u, {crc.start // 8}u, {ctr.start // 8}u, "
                 f"{ctr.start % 8}u, {delta}u, {len(value_signals(msg))}u, {{0u, 0u, 0u, 0u}}}},")
    c += ["};", ""]
    (out_dir / "qempc_contract.h").write_text("\n".join(h))
    (out_dir / "qempc_contract.c").write_text("\n".join(c))
    return [out_dir / f"{db_name}.c", out_dir / "qempc_contract.c"]


def core_messages(db: cantools.database.Database) -> list:
    """The messages of the C core's contract table: the classical ones, in DBC order. A CAN FD
    message (``ClutchTrajectory``: the trajectory preview, which the C core does not run) is not
    in it; its frames count as unknown ids."""
    return [m for m in db.messages if not m.is_fd]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("--dbc", type=Path, default=None)
    parser.add_argument("--cli", action="store_true", help="run the cantools command instead")
    args = parser.parse_args(argv)
    for path in generate(args.out_dir, args.dbc, use_cli=args.cli):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
