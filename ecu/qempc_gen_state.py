"""Generate the constants of the C state estimation (``qempc_est.c``, ``qempc_pred.c``), issue 23.

``python ecu/qempc_gen_state.py [OUTDIR] [--problem clutch.toml] [--runtime runtime.toml] [--variants]
[--qemu CYCLES_CSV... --cpu m7|m4]``
(default OUTDIR ``build/ecu``) writes ``qempc_state_params.h`` (the struct type
``qempc_state_params_t``, the indices of the packed ``prm`` vector) and ``qempc_state_params.c``
(``const qempc_state_params_t qempc_state_params``: the configured estimator and predictor).
With ``--variants`` also ``qempc_state_params_pressure`` and ``qempc_state_params_kinematic``
(the same configs with ``[estimator] model`` overridden), for the tests.

Every constant is taken from the Python objects the runtime builds from the same configs
(``runtime.estimator.VelocityEstimator``: its discretised matrices, computed once by expm /
Van Loan; ``runtime.predictor.create_compensation``: the ``ClutchPredictor``'s ``prm``,
sub-step counts and delay), so the C never computes a matrix exponential and its constants
are the Python's bit for bit: each double is written as a C99 hexadecimal literal.

:func:`build_shared` compiles the C (plus the generated file) into a shared library for
ctypes (the tests), :data:`GCC_WARN` etc. are the warning gates.
"""
from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys
from pathlib import Path
from typing import Optional, Sequence

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

SOURCES = [HERE / "qempc_est.c", HERE / "qempc_pred.c"]
HEADERS = [HERE / "qempc_est.h", HERE / "qempc_pred.h"]
FP = ["-ffp-contract=off"]
GCC_WARN = ["-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Wconversion", "-Werror"]
CLANG_WARN = ["-std=c99", "-Weverything", "-Werror"]
M4F = ["-mcpu=cortex-m4", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard", "-mthumb"]
M7 = ["-mcpu=cortex-m7", "-mfpu=fpv5-d16", "-mfloat-abi=hard", "-mthumb"]

#: The scalar fields of ``qempc_state_params_t`` in order (C type, name, comment).
_FIELDS = [
    ("double", "ts", "[problem] Ts [s]"),
    ("double", "f01", "transition phi[0][1]"), ("double", "f02", "phi[0][2]"),
    ("double", "f11", "phi[1][1]"), ("double", "f12", "phi[1][2]"),
    ("double", "g00", "input effect g0[0]"), ("double", "g01", "g0[1]"),
    ("double", "g10", "input-increment effect g1[0]"), ("double", "g11", "g1[1]"),
    ("double", "q00", "process noise qd (6 unique entries)"), ("double", "q01", ""), ("double", "q02", ""),
    ("double", "q11", ""), ("double", "q12", ""), ("double", "q22", ""),
    ("double", "m", "[plant] M"), ("double", "inv_m", "1 / M"), ("double", "aa", "[plant] A_A"),
    ("double", "ab", "[plant] A_B"), ("double", "p0", "[plant] P_0"), ("double", "kl", "[plant] K_l"),
    ("double", "ll", "[plant] L_l"), ("double", "ml", "[plant] M_l"), ("double", "fc", "[plant] F_C"),
    ("double", "vs", "[estimator] friction_smoothing"),
    ("double", "y_lo", "[plant] y_stop_min"), ("double", "y_hi", "[plant] y_stop_max"),
    ("double", "stop_tol", "3 position_noise"), ("double", "r", "position_noise ** 2"),
    ("double", "reset_innovation", "max(200 position_noise, 2e-3)"),
    ("double", "p11_init", "initial_velocity_std ** 2"), ("double", "p22_init", "initial_disturbance_std ** 2"),
    ("double", "pred_delay", "prediction horizon [s] (DelayCompensation.delay)"),
    ("double[]", "prm", "ClutchParams.as_array() ([plant] of the problem file)"),
    ("int", "est_pressure", "1: [estimator] model = pressure, 0: kinematic"),
    ("int", "pred_scheme", "configured scheme: 0 rk4, 1 ros4"),
    ("int", "pred_rk4_substeps", "rk4 sub-steps over pred_delay"),
    ("int", "pred_rk4_refine", "rk4 sub-steps of a sub-step crossing the friction band (FRICTION_REFINE)"),
    ("int", "pred_ros4_substeps", "ros4 steps over pred_delay"),
    ("int", "pred_ros4_refine", "ros4 refinement of the step crossing the friction band"),
    ("int", "valve_vent", "DBC ValveState VENT"), ("int", "valve_fill", "FILL (any other value: both valves closed)"),
]


def _hex(x: float) -> str:
    """A C99 hexadecimal literal of a double (exact)."""
    x = float(x)
    if x != x or x in (float("inf"), -float("inf")):
        raise ValueError(f"non-finite constant {x!r}")
    return x.hex()


def state_values(problem_path: Optional[Path] = None, runtime_path: Optional[Path] = None,
                 model: Optional[str] = None) -> dict:
    """The constants, from the Python objects the runtime builds (``model`` overrides ``[estimator] model``)."""
    from plant_emulator import params as cp
    from plant_emulator.physics import FILL, FRICTION_REFINE, VENT
    from runtime.config import load_problem_config, load_runtime_config
    from runtime.estimator import VelocityEstimator
    from runtime.predictor import create_compensation

    problem = load_problem_config(problem_path)
    cfg = load_runtime_config(runtime_path if runtime_path is not None else ROOT / "configs" / "runtime.toml")
    est_settings = cfg.estimator if model is None else dataclasses.replace(cfg.estimator, model=model)
    est = VelocityEstimator(est_settings, problem)
    s = est_settings
    out: dict = {
        "est_pressure": 1 if est._pressure else 0, "ts": est.ts,
        "f01": est._f01, "f02": est._f02, "f11": est._f11, "f12": est._f12,
        "g00": est._g00, "g01": est._g01, "g10": est._g10, "g11": est._g11,
        "m": est._m, "inv_m": est._inv_m, "aa": est._aa, "ab": est._ab, "p0": est._p0, "kl": est._kl,
        "ll": est._ll, "ml": est._ml, "fc": est._fc, "vs": est._vs, "y_lo": est._y_lo, "y_hi": est._y_hi,
        "stop_tol": est._stop_tol, "r": est._r, "reset_innovation": est.reset_innovation,
        "p11_init": s.initial_velocity_std ** 2, "p22_init": s.initial_disturbance_std ** 2,
        "valve_vent": VENT, "valve_fill": FILL,
    }
    for name, q in zip(("q00", "q01", "q02", "q11", "q12", "q22"), est._q6):
        out[name] = q
    # the predictor: as create_compensation builds it, once per scheme (same substeps / delay)
    preds = {}
    for scheme in ("rk4", "ros4"):
        refine = cfg.predictor.refine if scheme == "ros4" else None
        ps = dataclasses.replace(cfg.predictor, name="clutch", scheme=scheme, refine=refine)
        comp = create_compensation(ps, problem)
        preds[scheme] = comp
    rk4, ros4 = preds["rk4"], preds["ros4"]
    if rk4.delay != ros4.delay:
        raise ValueError("delay differs between the schemes")
    out["pred_delay"] = rk4.delay
    out["pred_scheme"] = 1 if (cfg.predictor.scheme or "rk4") == "ros4" else 0
    out["pred_rk4_substeps"] = rk4.predictor.substeps(rk4.delay)
    out["pred_ros4_substeps"] = ros4.predictor.substeps(ros4.delay)
    out["pred_ros4_refine"] = ros4.predictor.refine
    out["pred_rk4_refine"] = FRICTION_REFINE
    prm = rk4.predictor._prm
    if list(prm) != list(ros4.predictor._prm):
        raise ValueError("prm differs between the schemes")
    out["prm"] = [float(x) for x in prm]
    out["prm_names"] = [f.name for f in dataclasses.fields(cp.ClutchParams)]
    out["indices"] = {k: getattr(cp, k) for k in dir(cp) if k.startswith("I_") and isinstance(getattr(cp, k), int)}
    return out


def _struct_init(name: str, v: dict, source: str) -> str:
    lines = [f"/* {source} */", f"const qempc_state_params_t {name} = {{"]
    for ctype, field, _ in _FIELDS:
        val = v[field]
        if ctype == "double[]":
            lines.append(f"    .{field} = {{")
            for nm, x in zip(v["prm_names"], val):
                lines.append(f"        {_hex(x)}, /* {nm} = {x!r} */")
            lines.append("    },")
            continue
        lit = str(int(val)) if ctype == "int" else _hex(val)
        lines.append(f"    .{field} = {lit}, /* {val!r} */")
    lines.append("};")
    return "\n".join(lines)


def generate(outdir: Path, problem_path: Optional[Path] = None, runtime_path: Optional[Path] = None,
             variants: bool = False) -> list[Path]:
    """Write ``qempc_state_params.h/.c`` into ``outdir``; returns their paths."""
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    base = state_values(problem_path, runtime_path)
    symbols = [("qempc_state_params", base)]
    if variants:
        symbols += [(f"qempc_state_params_{m}", state_values(problem_path, runtime_path, m))
                    for m in ("pressure", "kinematic")]
    n = len(base["prm"])
    h = ["/* Generated by ecu/qempc_gen_state.py: do not edit. The constants of the C state estimation. */",
         "#ifndef QEMPC_STATE_PARAMS_H", "#define QEMPC_STATE_PARAMS_H", "",
         f"#define QEMPC_N_PRM {n}", "/* indices into prm (plant_emulator.params, ClutchParams.as_array()) */"]
    for k, i in sorted(base["indices"].items(), key=lambda kv: kv[1]):
        h.append(f"#define QEMPC_{k} {i}")
    h += ["", "/** The estimator's discretised filter and the predictor's design-model constants. */",
          "typedef struct {"]
    for ctype, field, comment in _FIELDS:
        decl = f"double {field}[QEMPC_N_PRM]" if ctype == "double[]" else f"{ctype} {field}"
        h.append(f"    {decl};" + (f" /* {comment} */" if comment else ""))
    h += ["} qempc_state_params_t;", ""]
    for sym, _ in symbols:
        h.append(f"extern const qempc_state_params_t {sym};")
    h += ["", "#endif", ""]
    src = f"problem {problem_path or 'configs/clutch.toml'}, runtime {runtime_path or 'configs/runtime.toml'}"
    c = ["/* Generated by ecu/qempc_gen_state.py: do not edit. */", '#include "qempc_state_params.h"', ""]
    for sym, vals in symbols:
        c += [_struct_init(sym, vals, src + ("" if sym == "qempc_state_params" else f", model {sym.rsplit('_', 1)[1]}")),
              ""]
    hp, cp_ = outdir / "qempc_state_params.h", outdir / "qempc_state_params.c"
    hp.write_text("\n".join(h))
    cp_.write_text("\n".join(c))
    return [hp, cp_]


def build_shared(outdir: Path, cc: str = "gcc", opt: str = "-O2", extra: Sequence[str] = ()) -> Path:
    """Generate (with the variants) and compile ``libqempc_state.so`` in ``outdir`` (gcc, warning gate on)."""
    outdir = Path(outdir)
    gen = generate(outdir, variants=True)
    lib = outdir / "libqempc_state.so"
    cmd = [cc, *GCC_WARN, *FP, opt, "-fPIC", "-shared", f"-I{HERE}", f"-I{outdir}",
           *map(str, SOURCES), str(gen[1]), "-o", str(lib), "-lm", *extra]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return lib


def compile_gate(outdir: Path, cc: str, flags: Sequence[str]) -> subprocess.CompletedProcess:
    """Compile the sources and the generated file to objects with ``flags`` (the warning gates)."""
    outdir = Path(outdir)
    gen = generate(outdir, variants=True)
    results = None
    for src in [*SOURCES, gen[1]]:
        results = subprocess.run([cc, *flags, *FP, "-O2", f"-I{HERE}", f"-I{outdir}", "-c", str(src),
                                  "-o", str(outdir / (src.stem + "." + cc.replace("/", "_") + ".o"))],
                                 capture_output=True, text=True)
        if results.returncode != 0:
            return results
    return results


# ------------------------------------------------------------------ QEMU instruction counts (issue 23, item 5)
#: A bare-metal main for QEMU's mps2-an500 (M7) / mps2-an386 (M4F): replays recorded cycles through the
#: estimator and both predictors and prints per cycle the SysTick ticks of each call and the results'
#: bits (semihosting). Under ``-icount shift=7`` one instruction is 128 ns of virtual time and SysTick
#: runs at the 25 MHz CPU clock: instructions = (ticks - base) / 3.2 (``cal500`` checks a 500-instruction loop).
QEMU_MAIN = '/* Bare-metal measurement main for QEMU mps2 (semihosting output, SysTick under -icount). */\n#include <stdint.h>\n#include "qempc_est.h"\n#include "qempc_pred.h"\n#include "cycles_data.h"\n\nextern uint32_t __bss_start, __bss_end, __stack_top;\nint main(void);\nvoid reset_handler(void);\nvoid default_handler(void);\nvoid default_handler(void) { for (;;) { } }\n__attribute__((section(".vectors"), used)) static void (*const vectors[16])(void) = {\n    (void (*)(void))(&__stack_top), reset_handler, default_handler, default_handler, default_handler,\n    default_handler, default_handler, 0, 0, 0, 0, default_handler, default_handler, 0, default_handler, default_handler};\n\nstatic int semi(int op, const void *arg)\n{\n    register int r0 __asm__("r0") = op;\n    register const void *r1 __asm__("r1") = arg;\n    __asm__ volatile("bkpt 0xAB" : "+r"(r0) : "r"(r1) : "memory");\n    return r0;\n}\nstatic char buf[256];\nstatic unsigned pos;\nstatic void flush(void) { buf[pos] = 0; semi(0x04, buf); pos = 0; }\nstatic void putc_(char c) { buf[pos++] = c; if (pos >= sizeof buf - 1) flush(); }\nstatic void puts_(const char *s) { while (*s) putc_(*s++); }\nstatic void putu(uint32_t u) { char t[12]; int n = 0; do { t[n++] = (char)(\'0\' + u % 10u); u /= 10u; } while (u); while (n) putc_(t[--n]); }\nstatic void puthex(double d) { union { double d; uint64_t u; } x; int i; x.d = d; for (i = 60; i >= 0; i -= 4) putc_("0123456789abcdef"[(x.u >> i) & 0xFu]); }\n\n#define SYST_CSR (*(volatile uint32_t *)0xE000E010u)\n#define SYST_RVR (*(volatile uint32_t *)0xE000E014u)\n#define SYST_CVR (*(volatile uint32_t *)0xE000E018u)\n#define CPACR (*(volatile uint32_t *)0xE000ED88u)\n\nvoid reset_handler(void)\n{\n    uint32_t *p;\n    CPACR |= 0xFu << 20;\n    __asm__ volatile("dsb\\n isb");\n    for (p = &__bss_start; p < &__bss_end; p++) *p = 0u;\n    (void)main();\n    { static const uint32_t args[2] = {0x20026u, 0u}; semi(0x18, args); }\n    for (;;) { }\n}\n\nstatic qempc_est_t est;\nstatic qempc_pred_t rk, ro;\n\nint main(void)\n{\n    uint32_t i, t0, t1, base;\n    qempc_pstate_t a, b;\n    SYST_RVR = 0xFFFFFFu; SYST_CVR = 0u; SYST_CSR = 5u;\n    t0 = SYST_CVR; t1 = SYST_CVR; base = (t0 - t1) & 0xFFFFFFu;\n    puts_("base "); putu(base); putc_(\'\\n\');\n    /* calibration: a loop of 1000 x (subs + bne) + setup */\n    t0 = SYST_CVR;\n    __asm__ volatile("movs r2, #250\\n 1: subs r2, r2, #1\\n bne 1b" ::: "r2", "cc");\n    t1 = SYST_CVR;\n    puts_("cal500 "); putu((t0 - t1) & 0xFFFFFFu); putc_(\'\\n\');\n    qempc_est_init(&est, &qempc_state_params);\n    (void)qempc_pred_init(&rk, &qempc_state_params, QEMPC_PRED_RK4);\n    (void)qempc_pred_init(&ro, &qempc_state_params, QEMPC_PRED_ROS4);\n    for (i = 0; i < QEMPC_N_CYCLES; i++) {\n        const qempc_cycle_t *c = &qempc_cycles[i];\n        uint32_t te, tr, to;\n        double v;\n        if (c->reset) { qempc_est_init(&est, &qempc_state_params); }\n        if (!c->triggered) { qempc_est_invalidate(&est); continue; }\n        t0 = SYST_CVR;\n        v = qempc_est_update(&est, c->y, c->p_a, c->p_b, c->steps);\n        t1 = SYST_CVR; te = (t0 - t1) & 0xFFFFFFu;\n        t0 = SYST_CVR;\n        qempc_pred_predict(&rk, c->y, v, c->p_a, c->u, &a);\n        t1 = SYST_CVR; tr = (t0 - t1) & 0xFFFFFFu;\n        t0 = SYST_CVR;\n        qempc_pred_predict(&ro, c->y, v, c->p_a, c->u, &b);\n        t1 = SYST_CVR; to = (t0 - t1) & 0xFFFFFFu;\n        putu(i); putc_(\' \'); putu(te); putc_(\' \'); putu(tr); putc_(\' \'); putu(to); putc_(\' \');\n        puthex(v); putc_(\' \'); puthex(a.y); putc_(\' \'); puthex(a.v); putc_(\' \'); puthex(a.p_a); putc_(\' \');\n        puthex(b.y); putc_(\' \'); puthex(b.v); putc_(\' \'); puthex(b.p_a); putc_(\'\\n\');\n    }\n    puts_("end\\n");\n    flush();\n    return 0;\n}\n'

QEMU_LD = 'MEMORY { RAM (rwx) : ORIGIN = 0x00000000, LENGTH = 4M  RAM2 (rwx) : ORIGIN = 0x20000000, LENGTH = 4M }\nENTRY(reset_handler)\nSECTIONS {\n  .text : { KEEP(*(.vectors)) *(.text*) *(.rodata*) . = ALIGN(8); } > RAM\n  .ARM.exidx : { *(.ARM.exidx*) } > RAM\n  .data : { *(.data*) . = ALIGN(8); } > RAM\n  .bss (NOLOAD) : { __bss_start = .; *(.bss*) *(COMMON) . = ALIGN(8); __bss_end = .; } > RAM\n  end = .; _end = .;\n  __stack_top = ORIGIN(RAM2) + LENGTH(RAM2);\n}\n'


def qemu_harness(outdir: Path, cycles_csvs: Sequence[Path], cpu: str = "m7") -> Path:
    """Write and link the QEMU firmware ``fw_<cpu>.elf`` replaying the given ``cycles.csv`` files.

    Run: ``qemu-system-arm -M mps2-an500 (m7) | mps2-an386 (m4) -nographic -icount shift=7
    -semihosting-config enable=on,target=native -kernel fw_<cpu>.elf``.
    """
    import csv
    import math

    outdir = Path(outdir)
    gen = generate(outdir, variants=False)
    lines = ['#include "cycles_data.h"', "const qempc_cycle_t qempc_cycles[] = {"]
    n = 0
    for path in cycles_csvs:
        u, first = 1, True
        for r in csv.DictReader(Path(path).open()):
            y = float(r["y"])
            trig = r["trigger"] == "1" and not math.isnan(y)
            vals = [y, float(r["p_A"]), float(r["p_B"])] if trig else [0.0, 0.0, 0.0]
            lines.append("{%s, %s, %s, %d, %d, %d, %d}," % (*[x.hex() for x in vals], 1 + int(r["lost"]), u,
                                                         int(trig), int(first)))
            u, first, n = int(r["u"]), False, n + 1
    lines.append("};")
    (outdir / "cycles_data.c").write_text("\n".join(lines) + "\n")
    (outdir / "cycles_data.h").write_text(
        "#include <stdint.h>\ntypedef struct { double y, p_a, p_b; int steps, u, triggered, reset; } qempc_cycle_t;\n"
        f"#define QEMPC_N_CYCLES {n}u\nextern const qempc_cycle_t qempc_cycles[];\n")
    (outdir / "main.c").write_text(QEMU_MAIN)
    (outdir / "link.ld").write_text(QEMU_LD)
    elf = outdir / f"fw_{cpu}.elf"
    subprocess.run(["arm-none-eabi-gcc", "-std=c99", "-O2", *FP, *(M7 if cpu == "m7" else M4F), f"-I{HERE}",
                    f"-I{outdir}", "-ffunction-sections", "-fdata-sections", "-nostartfiles", "-T",
                    str(outdir / "link.ld"), "--specs=nosys.specs", str(outdir / "main.c"), str(outdir / "cycles_data.c"),
                    *map(str, SOURCES), str(gen[1]), "-lm", "-Wl,--gc-sections", "-o", str(elf)], check=True)
    return elf


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("outdir", nargs="?", default=str(ROOT / "build" / "ecu"))
    ap.add_argument("--problem", default=None, help="problem file (default configs/clutch.toml)")
    ap.add_argument("--runtime", default=None, help="runtime file (default configs/runtime.toml)")
    ap.add_argument("--variants", action="store_true", help="also the pressure and kinematic variants")
    ap.add_argument("--qemu", nargs="+", metavar="CYCLES_CSV", help="also link the QEMU firmware replaying these")
    ap.add_argument("--cpu", choices=("m7", "m4"), default="m7", help="the QEMU firmware's core")
    args = ap.parse_args(argv)
    if args.qemu:
        print(qemu_harness(Path(args.outdir), [Path(p) for p in args.qemu], args.cpu))
        return 0
    for p in generate(Path(args.outdir), args.problem and Path(args.problem), args.runtime and Path(args.runtime),
                      args.variants):
        print(p)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
