"""Generate and build the C contract-table core (ecu/qempc_sig.c) of a SignalLoop problem (issue 23).

``python ecu/qempc_gen_sig.py --out build/ecu-sig --contract examples/dc_motor/dc_motor.contract.toml
--tree examples/dc_motor/dc_motor.npz [--runtime-config TOML] [--layout compact]`` writes into one
build directory:

* the contract's DBC (:func:`qempc_gen.generate`: cantools' C source, the message table);
* the tree lookup (``partition_tools.export_c``, prefix ``qempc_tree``, bounded by the tree's depth);
* ``qempc_sig_params.h/.c``: what :class:`runtime.signal_loop.SignalLoop` builds from the contract
  table, the runtime config and the tree's header: the received messages (timeout limits, fault
  bits, trigger, sync), the x~ sources (signal, error, reference, derivative with the filter's gains),
  the plausibility ranges, the command levels and failsafe level, the recovery levels, the decision
  actions, the status mapping (Mode raw values, fault bit map, no-leaf value), the rejection fault
  bits, the leaves' depths and the pack functions of the command and status messages (cantools'
  ``*_pack``);

then checks the warning gates of :mod:`qempc_build` and builds ``libqempc_sig.so`` (ctypes:
:mod:`qempc_sig_py`). What the C core cannot do is refused in one line (:class:`Unsupported`): a
``hook`` source, a multiplexed received, command or status message, a scaled command or status
signal, a command or status message with other signals than the contract's. SecOC (the loop's
``keys``, given at run time) is not ported: the core is the key-less path.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Optional, Sequence

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
for _p in (HERE, ROOT):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

import qempc_build  # noqa: E402
import qempc_gen  # noqa: E402
import qempc_gen_sup  # noqa: E402

CORE_SOURCES = [HERE / "qempc_schedule.c", HERE / "qempc_sig.c"]
GENERATED_STRICT = ["qempc_contract.c", "qempc_tree.c", "qempc_sig_params.c"]
TREE_PREFIX = "qempc_tree"
LIB_NAME = "libqempc_sig.so"
#: parameter sources as the C core numbers them
SOURCE_CODES = {"signal": 0, "error": 1, "reference": 2, "derivative": 3}


class Unsupported(ValueError):
    """A contract, config or tree the C core cannot run (one line)."""


def _hex(x: float) -> str:
    x = float(x)
    if x != x or x in (float("inf"), -float("inf")):
        raise Unsupported(f"non-finite constant {x!r}")
    return f"({x.hex()})"


def db_name_of(dbc_path: Path) -> str:
    """The cantools database name of a DBC: its file stem as a C identifier."""
    name = "".join(ch if ch.isalnum() else "_" for ch in Path(dbc_path).stem) or "db"
    return name if not name[0].isdigit() else f"db_{name}"


def dbc_path_of(contract: Any) -> Path:
    from qempc.tomlconf import read_toml
    from dbc.errors import ContractTableError

    raw = read_toml(Path(contract.path), "contract table", ContractTableError)
    return Path(contract.path).parent / raw["contract"]["dbc"]


def load_setup(contract_path: Path, tree_path: Path, runtime_config: Optional[Path]) -> dict[str, Any]:
    """Contract, tree, problem facts and runtime config as SignalLoop gets them (checked)."""
    from dbc.contract import load_contract
    from runtime.config import load_runtime_config
    from runtime.signal_loop import problem_facts
    from runtime.tree import TreeArtifact

    contract = load_contract(contract_path)
    tree = TreeArtifact.load(tree_path)
    facts = problem_facts(tree)
    contract.check_problem(facts.name, facts.param_names, facts.param_units, facts.levels)
    cfg = load_runtime_config(runtime_config)
    return {"contract": contract, "tree": tree, "facts": facts, "runtime": cfg}


def _check_contract(contract: Any) -> None:
    for p in contract.parameters:
        if p.source not in SOURCE_CODES:
            raise Unsupported(f"{contract.path}: [parameters] {p.name}: hook {p.hook!r} is Python code, which the "
                              f"C core cannot run; give it a signal, error, reference or derivative source")
    db = contract.db
    for name in contract.receive:
        if any(s.is_multiplexer for s in db.get_message_by_name(name).signals):
            raise Unsupported(f"{contract.path}: [receive.{name}]: a multiplexed received message is not "
                              f"supported by the C signal core")
    cmd = db.get_message_by_name(contract.command.message)
    others = [s.name for s in qempc_gen.value_signals(cmd) if s.name != contract.command.signal]
    if others or any(s.is_multiplexer for s in cmd.signals):
        raise Unsupported(f"{contract.path}: [command]: {cmd.name} has other signals ({', '.join(others)}) "
                          f"than {contract.command.signal}: not supported by the C signal core")
    sig = cmd.get_signal_by_name(contract.command.signal)
    if sig.scale != 1 or sig.offset != 0 or sig.is_float:
        raise Unsupported(f"{contract.path}: [command] signal {sig.name} is scaled: not supported")
    st = contract.status
    if st is not None:
        msg = db.get_message_by_name(st.message)
        want = {st.mode} | {n for n in (st.faults, st.leaf) if n is not None}
        names = {s.name for s in qempc_gen.value_signals(msg)}
        if names != want or any(s.is_multiplexer for s in msg.signals):
            raise Unsupported(f"{contract.path}: [status]: {msg.name} has signals {sorted(names - want)} "
                              f"besides Mode, fault bits and leaf (or pages): not supported by the C signal core")
        for n in want:
            s = msg.get_signal_by_name(n)
            if s.scale != 1 or s.offset != 0 or s.is_float:
                raise Unsupported(f"{contract.path}: [status] signal {n} is scaled: not supported")


def _pack_functions(contract: Any, db_name: str) -> list[str]:
    from cantools.database.can.c_source import camel_to_snake_case as snake

    db = contract.db
    cmd = db.get_message_by_name(contract.command.message)
    pre = f"{db_name}_{snake(cmd.name)}"
    out = ["void qempc_sig_pack_command(uint8_t *data, uint32_t raw)", "{",
           f"    struct {pre}_t m;", f"    (void){pre}_init(&m);",
           f"    m.{snake(contract.command.signal)} = ({_ctype(cmd.get_signal_by_name(contract.command.signal))})raw;",
           f"    (void){pre}_pack(data, &m, {cmd.length}u);", "}", ""]
    st = contract.status
    out += ["void qempc_sig_pack_status(uint8_t *data, uint32_t mode, uint32_t faults, uint32_t leaf)", "{"]
    if st is None:
        out += ["    (void)data;", "    (void)mode;", "    (void)faults;", "    (void)leaf;", "}", ""]
        return out
    msg = db.get_message_by_name(st.message)
    pre = f"{db_name}_{snake(msg.name)}"
    out += [f"    struct {pre}_t m;", f"    (void){pre}_init(&m);",
            f"    m.{snake(st.mode)} = ({_ctype(msg.get_signal_by_name(st.mode))})mode;"]
    out.append(f"    m.{snake(st.faults)} = ({_ctype(msg.get_signal_by_name(st.faults))})faults;"
               if st.faults is not None else "    (void)faults;")
    out.append(f"    m.{snake(st.leaf)} = ({_ctype(msg.get_signal_by_name(st.leaf))})leaf;"
               if st.leaf is not None else "    (void)leaf;")
    out += [f"    (void){pre}_pack(data, &m, {msg.length}u);", "}", ""]
    return out


def _ctype(sig: Any) -> str:
    for bits in (8, 16, 32, 64):
        if sig.length <= bits:
            return f"{'int' if sig.is_signed else 'uint'}{bits}_t"
    raise Unsupported(f"signal {sig.name}: longer than 64 bits")


def _reserved(n_msg: int, n_rx: int, n_checks_alloc: int) -> int:
    """Bytes that fill qempc_sig_t's tail to its 8-byte alignment (the members after the doubles,
    in qempc_sig.h's order: counters, decoder, watches, the checks' words, sender and pipeline
    words, flags)."""
    e2e_rx = 8 * 4 + 12
    tail = ((21 + n_rx) * 4 + n_msg * (e2e_rx + 4) + 11 * 4 + 4 + 11 * 4 + n_rx * 4 + 4 * 4 + 4 * 4 + 4 * 2
            + n_msg + 3 * n_rx + 13 + 4 * (n_rx + 3 * n_checks_alloc + 1))
    r = (8 - tail % 8) % 8
    return r if r else 8


def sig_params(setup: dict[str, Any], db_name: str) -> tuple[str, str]:
    """``qempc_sig_params.h`` and ``.c`` (see the module docstring)."""
    from dbc.codec import Fault
    from runtime.contract import Mode
    from runtime.derivative import gains
    from runtime.signal_loop import _ALIASES
    from runtime.state import ACTION_CLAMP
    from runtime.watchdog import REJECTION_FAULTS

    c, tree, facts, cfg = setup["contract"], setup["tree"], setup["facts"], setup["runtime"]
    _check_contract(c)
    db = c.db
    msgs = [m.name for m in db.messages]
    rx_names = list(c.receive)
    sensors = set(c.sensor_messages)

    def where(ref: Any) -> tuple[int, int]:
        names = [s.name for s in qempc_gen.value_signals(db.get_message_by_name(ref.message))]
        return rx_names.index(ref.message), names.index(ref.signal)

    grace = cfg.loop.trigger_grace
    ts = float(facts.ts)
    rx_rows = []
    for n in rx_names:
        r = c.receive[n]
        limit = (int(r.timeout) + float(grace)) * r.cycle_time + 1e-9        # MessageWatchdog
        bit = int(Fault.POSITION_TIMEOUT) if n in sensors else int(Fault.REFERENCE_TIMEOUT)
        sync = int(n in sensors and n != c.trigger)
        rx_rows.append(f"    {{{_hex(limit)}, {bit}u, {msgs.index(n)}u, {sync}u, {int(n == c.trigger)}u, "
                       f"{{0u, 0u, 0u}}}}, /* {n}: timeout {r.timeout}, cycle {r.cycle_time!r} s */")
    par_rows = []
    n_filters = 0
    for p in c.parameters:
        alpha = beta = 0.0
        filt = 0xFF
        if p.source == "derivative":
            alpha, beta = gains(ts, p.noise, p.acceleration)
            filt = n_filters
            n_filters += 1
        rx_i, sig_i = where(p.signal) if p.signal is not None and p.source != "reference" else (0, 0)
        par_rows.append(f"    {{{_hex(alpha)}, {_hex(beta)}, {SOURCE_CODES[p.source]}u, {rx_i}u, {sig_i}u, "
                        f"{filt}u, {{0u, 0u, 0u, 0u}}}}, /* {p.name}: {p.source} {p.signal or ''} */")
    checks = []
    for ref, p in c.plausibility.items():
        bit = int(Fault.REFERENCE_IMPLAUSIBLE) if ref == c.reference else int(Fault.SENSOR_IMPLAUSIBLE)
        rx_i, sig_i = where(ref)
        step = _hex(p.max_step) if p.max_step is not None else "(-1.0)"
        checks.append(f"    {{{_hex(p.lo)}, {_hex(p.hi)}, {step}, {p.frozen or 0}u, {bit}u, {rx_i}u, {sig_i}u}}, "
                      f"/* {ref} */")
    levels = [f"    {{{int(u)}, {int(raw)}u}}," for u, raw in c.command.levels.items()]
    st = c.status
    status_on = st is not None and bool(cfg.loop.status)
    modes = [int(st.modes[m.name]) for m in Mode] if st is not None else [0] * len(Mode)
    bit_map = []
    if st is not None:
        for f in Fault:
            name = f.name if f.name in st.fault_bits else _ALIASES.get(f.name)
            if name in st.fault_bits:
                bit_map.append(f"    {{{int(f)}u, {1 << st.fault_bits[name]}u}}, /* {f.name} -> {name} */")
    rec = c.recovery
    failsafe = int(c.command.failsafe)
    ref_rx, ref_sig = where(c.reference)
    out_rx, out_sig = where(c.output)
    depth = getattr(tree, "leaf_depth", None)
    depths = [int(v) for v in depth.tolist()] if depth is not None else [int(tree.depth)] * int(tree.n_leaves)
    if max(depths) > 255:
        raise Unsupported("leaf depth above 255")
    reasons = qempc_gen_sup.rx_reasons()
    reject = [int(REJECTION_FAULTS.get(r, 0)) for r in reasons]
    status_msg = msgs.index(st.message) if st is not None else 0xFF

    def n1(n: int) -> int:   # C99 has no zero-length arrays
        return max(1, n)

    from dbc.secoc import secoc_profiles

    secured = sorted(secoc_profiles(db))
    h = [f"/* Generated by ecu/qempc_gen_sig.py from {Path(c.path).name}: do not edit. */",
         *([f"/* Key-less: the C core has no SecOC; {', '.join(secured)} go out and are read as classical frames"
            " (the Python runtime without --key-file). */"] if secured else []),
         "#ifndef QEMPC_SIG_PARAMS_H", "#define QEMPC_SIG_PARAMS_H", "", "#include <stdint.h>", "",
         f'#define QEMPC_SIG_PROBLEM "{facts.name}"',
         f"#define QEMPC_SIG_TS {_hex(ts)} /* Ts = {ts!r} s */",
         f"#define QEMPC_SIG_GRACE {_hex(cfg.loop.trigger_grace * ts)} /* [loop] trigger_grace x Ts */",
         f"#define QEMPC_SIG_SYNC_WAIT {_hex(cfg.loop.sync_wait)} /* [loop] sync_wait [s] (for a main) */",
         f"#define QEMPC_SIG_REACTION_DEADLINE {_hex(cfg.loop.reaction_deadline)}",
         f"#define QEMPC_SIG_SEND_RETRIES {int(cfg.send.retries)}u",
         f"#define QEMPC_SIG_MAX_SKIP_CYCLES {int(cfg.send.max_skip_cycles)}u",
         f"#define QEMPC_SIG_RESUME_CYCLES {int(cfg.failsafe.resume_cycles)}u",
         f"#define QEMPC_SIG_RECOVERY_ENABLED {1 if cfg.recovery.enabled else 0}",
         f"#define QEMPC_SIG_RECOVERY_MARGIN {_hex(cfg.recovery.margin)}",
         f"#define QEMPC_SIG_Y_MIN {_hex(facts.y_min)}", f"#define QEMPC_SIG_Y_MAX {_hex(facts.y_max)}",
         f"#define QEMPC_SIG_FAILSAFE ({failsafe}) /* [command] failsafe level */",
         f"#define QEMPC_SIG_HOLD ({failsafe}) /* the level instead of the no-move marker */",
         f"#define QEMPC_SIG_NO_MOVE ({int(facts.no_move)})",
         f"#define QEMPC_SIG_OOD_ACTION ({int(ACTION_CLAMP)}) /* ACTION_CLAMP */",
         f"#define QEMPC_SIG_INFEASIBLE ({failsafe})",
         f"#define QEMPC_SIG_REC_ABOVE ({int(rec.get('above_y_max', failsafe))})",
         f"#define QEMPC_SIG_REC_BELOW ({int(rec.get('below_y_min', failsafe))})",
         f"#define QEMPC_SIG_SYNC_FRAMES 2u /* FrameDecoder's sync_frames */",
         f"#define QEMPC_SIG_N_RX {len(rx_names)}u", f"#define QEMPC_SIG_N_PARAMS {len(c.parameters)}u",
         f"#define QEMPC_SIG_N_FILTERS {n_filters}u", f"#define QEMPC_SIG_N_FILTERS_ALLOC {n1(n_filters)}u",
         f"#define QEMPC_SIG_N_CHECKS {len(checks)}u", f"#define QEMPC_SIG_N_CHECKS_ALLOC {n1(len(checks))}u",
         f"#define QEMPC_SIG_N_LEVELS {len(levels)}u",
         f"#define QEMPC_SIG_N_STATUS_BITS {len(bit_map)}u",
         f"#define QEMPC_SIG_N_STATUS_BITS_ALLOC {n1(len(bit_map))}u",
         f"#define QEMPC_SIG_TRIGGER_RX {rx_names.index(c.trigger)}u",
         f"#define QEMPC_SIG_REF_RX {ref_rx}u", f"#define QEMPC_SIG_REF_SIG {ref_sig}u",
         f"#define QEMPC_SIG_OUT_RX {out_rx}u", f"#define QEMPC_SIG_OUT_SIG {out_sig}u",
         f"#define QEMPC_SIG_MSG_COMMAND {msgs.index(c.command.message)}u /* {c.command.message} */",
         f"#define QEMPC_SIG_MSG_STATUS {status_msg}u /* {st.message if st else 'none'} */",
         f"#define QEMPC_SIG_STATUS_ENABLED {1 if status_on else 0}",
         f"#define QEMPC_SIG_NO_LEAF {int(st.no_leaf) if st is not None and st.leaf else 0}u",
         f"#define QEMPC_SIG_HAS_FAULTS {1 if st is not None and st.faults else 0}",
         f"#define QEMPC_SIG_N_LEAVES {int(tree.n_leaves)}u",
         f'#define QEMPC_SIG_TREE_HASH "{tree.problem_hash}"',
         f"#define QEMPC_SIG_RESERVED {_reserved(len(msgs), len(rx_names), n1(len(checks)))}u /* qempc_sig_t's tail */",
         ""]
    h += ["/* The tables (qempc_sig_rx, qempc_sig_param, ...) are declared in qempc_sig.h. */",
          "/* Mode raw value per runtime mode (INIT .. STOPPED) */",
          f"extern const uint32_t qempc_sig_mode_raw[{len(Mode)}u];",
          "/* fault bits per qempc_rx_result_t (runtime.watchdog.REJECTION_FAULTS) */",
          f"extern const uint16_t qempc_sig_reject_bit[{len(reasons)}u];",
          "extern const uint8_t qempc_sig_leaf_depth[QEMPC_SIG_N_LEAVES];",
          "/* cantools' pack of the command (raw level value) and status (raw Mode, fault bits, leaf) */",
          "void qempc_sig_pack_command(uint8_t *data, uint32_t raw);",
          "void qempc_sig_pack_status(uint8_t *data, uint32_t mode, uint32_t faults, uint32_t leaf);",
          "", "#endif", ""]
    dummy_check = "    {0.0, 0.0, -1.0, 0u, 0u, 0u, 0u}, /* none (C99 has no empty array) */"
    dummy_bit = "    {0u, 0u}, /* none */"
    arr = depths
    rows = [", ".join(f"{v}u" for v in arr[i:i + 24]) for i in range(0, len(arr), 24)]
    src = [f"/* Generated by ecu/qempc_gen_sig.py from {Path(c.path).name}: do not edit. */",
           '#include "qempc_sig.h"', "",
           "/* cantools lays its message structs out with implicit padding (clang -Wpadded). */",
           "#if defined(__clang__)", "#pragma clang diagnostic push", '#pragma clang diagnostic ignored "-Wpadded"',
           "#endif", f'#include "{db_name}.h"', "#if defined(__clang__)", "#pragma clang diagnostic pop", "#endif", "",
           "const struct qempc_sig_rx_desc qempc_sig_rx[QEMPC_SIG_N_RX] = {", *rx_rows, "};", "",
           "const struct qempc_sig_param_desc qempc_sig_param[QEMPC_SIG_N_PARAMS] = {", *par_rows, "};", "",
           "const struct qempc_sig_check qempc_sig_checks[QEMPC_SIG_N_CHECKS_ALLOC] = {", *(checks or [dummy_check]),
           "};", "",
           "const struct qempc_sig_level qempc_sig_levels[QEMPC_SIG_N_LEVELS] = {", *levels, "};", "",
           "const struct qempc_sig_bit qempc_sig_status_bits[QEMPC_SIG_N_STATUS_BITS_ALLOC] = {",
           *(bit_map or [dummy_bit]), "};", "",
           f"const uint32_t qempc_sig_mode_raw[{len(Mode)}u] = {{{', '.join(f'{m}u' for m in modes)}}};", "",
           f"const uint16_t qempc_sig_reject_bit[{len(reasons)}u] = {{{', '.join(f'{b}u' for b in reject)}}};", "",
           "const uint8_t qempc_sig_leaf_depth[QEMPC_SIG_N_LEAVES] = {", ",\n".join("    " + r for r in rows), "};", "",
           *_pack_functions(c, db_name)]
    return "\n".join(h), "\n".join(src)


def generate(out: Path, contract: Path, tree: Path, runtime_config: Optional[Path] = None,
             layout: str = "standard") -> qempc_build.Sources:
    """Every generated file of the signal core into ``out``; the sources for :mod:`qempc_build`."""
    from partition_tools.export_c import generate_c

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    setup = load_setup(Path(contract), Path(tree), runtime_config)
    c = setup["contract"]
    _check_contract(c)
    db_name = db_name_of(dbc_path_of(c))
    cantools_c, _table_c = qempc_gen.generate(out, dbc_path_of(c), db_name)
    h, src = generate_c(setup["tree"], TREE_PREFIX, layout)
    (out / f"{TREE_PREFIX}.h").write_text(h)
    (out / f"{TREE_PREFIX}.c").write_text(src)
    ph, pc = sig_params(setup, db_name)
    (out / "qempc_sig_params.h").write_text(ph)
    (out / "qempc_sig_params.c").write_text(pc)
    core = list(qempc_build.CORE) + CORE_SOURCES + [out / n for n in GENERATED_STRICT]
    return qempc_build.Sources(out, core, [cantools_c])


def build(src: qempc_build.Sources, cc: str = "gcc", opt: str = "-O2") -> Path:
    """``libqempc_sig.so`` (for ctypes)."""
    return qempc_build.build_shared(src, cc=cc, name=LIB_NAME, opt=opt, harness=False, libs=("-lm",))


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="qempc_gen_sig", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "build" / "ecu-sig", help="build directory")
    ap.add_argument("--contract", type=Path, default=ROOT / "examples" / "dc_motor" / "dc_motor.contract.toml")
    ap.add_argument("--tree", type=Path, default=ROOT / "examples" / "dc_motor" / "dc_motor.npz")
    ap.add_argument("--runtime-config", type=Path, default=None, help="runtime file (default: the defaults)")
    ap.add_argument("--layout", choices=("standard", "compact"), default="standard")
    ap.add_argument("--no-m7", dest="m7", action="store_false")
    ap.add_argument("--no-gates", action="store_true")
    args = ap.parse_args(argv)
    try:
        src = generate(args.out, args.contract, args.tree, args.runtime_config, args.layout)
    except Unsupported as exc:
        print(f"qempc_gen_sig: {exc}", file=sys.stderr)
        return 2
    return qempc_build.gate_and_build(src, build, m7=args.m7, gates=not args.no_gates)


if __name__ == "__main__":
    sys.exit(main())
