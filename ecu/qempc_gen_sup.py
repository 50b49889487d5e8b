"""Generate ``qempc_sup_params.h/.c`` (the constants of ``ecu/qempc_sup.c``) from the configs, and build.

Every constant is taken from the objects the Python runtime builds from the same files
(``runtime.config``, ``runtime.watchdog.MessageWatchdog``, ``runtime.state.PreviewInput``,
``runtime.plausibility.PlausibilityCheck``, ``runtime.reference``, ``runtime.state.Actions``),
the DBC (``dbc.codec.Fault``, ``runtime.contract.Mode`` / ``Valve``, cycle times) and the
rejection results of ``ecu/qempc_rx.h`` (mapped through ``runtime.watchdog.REJECTION_FAULTS``),
so no number is copied by hand. Doubles are written as C99 hexadecimal literals (exact).

    .venv/bin/python ecu/qempc_gen_sup.py --out build/ecu \\
        [--runtime-config configs/runtime.toml] [--problem configs/clutch.toml] [--name qempc_sup_params] \\
        [--also NAME=RUNTIME_TOML,PROBLEM_TOML ...] [--build]

``--also`` adds further parameter sets (one ``const`` struct each) to the same files.
``--build`` also compiles a shared library (``libqempc_sup.so``, for the ctypes tests).
"""
from __future__ import annotations

import argparse
import re
import subprocess
import sys
from pathlib import Path
from typing import Any, Sequence

ECU = Path(__file__).resolve().parent
ROOT = ECU.parent
if str(ROOT) not in sys.path:   # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

SOURCES = ("qempc_sup.c",)
#: the flags of every build (the same IEEE operations as Python: no FMA contraction)
BASE = ["-std=c99", "-ffp-contract=off"]
GCC_WARN = ["-Wall", "-Wextra", "-Wpedantic", "-Wconversion", "-Werror"]
CLANG_WARN = ["-Weverything", "-Werror"]
M4F = ["-mcpu=cortex-m4", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard", "-mthumb"]
M7 = ["-mcpu=cortex-m7", "-mfpu=fpv5-d16", "-mfloat-abi=hard", "-mthumb"]

__all__ = ["ParamSet", "param_set", "generate", "build_shared", "warning_gates", "rx_reasons", "main"]


def _c(x: float) -> str:
    """An exact C99 literal of a double."""
    x = float(x)
    if x != x or x in (float("inf"), float("-inf")):
        raise ValueError(f"constant {x!r} is not finite")
    return f"{x.hex()} /* {x!r} */"


def rx_reasons(header: Path = ECU / "qempc_rx.h") -> list[str]:
    """The rejection reason of each ``qempc_rx_result_t`` value (index order; ``accepted`` for 0)."""
    text = header.read_text()
    found = {}
    for name, value, comment in re.findall(r"QEMPC_RX_(\w+)\s*=\s*(\d+),?\s*(?:/\*\s*(\w+))?", text):
        found[int(value)] = comment or name.lower()
    n = int(re.search(r"#define QEMPC_RX_N_RESULTS (\d+)u", text).group(1))
    if sorted(found) != list(range(n)):
        raise ValueError(f"{header}: qempc_rx_result_t values {sorted(found)} are not 0..{n - 1}")
    return [found[i] for i in range(n)]


class ParamSet(dict):
    """The field values of one ``qempc_sup_params_t`` (name -> value or list), with ``name``."""

    name: str = "qempc_sup_params"


def param_set(runtime: Any = None, problem: Any = None, name: str = "qempc_sup_params") -> ParamSet:
    """The constants of a runtime config and a problem config (objects or paths; None: the defaults)."""
    import dbc
    from runtime.config import ProblemConfig, RuntimeConfig, load_problem_config, load_runtime_config
    from runtime.contract import POSITION, PRESSURE, PREVIEW, PREVIEW_MESSAGES, REFERENCE
    from runtime.plausibility import PlausibilityCheck
    from runtime.reference import ReferenceSupervisor, cap_range
    from runtime.state import Actions, PreviewInput
    from runtime.watchdog import REJECTION_FAULTS, TIMEOUT_FAULTS, MessageWatchdog

    cfg = runtime if isinstance(runtime, RuntimeConfig) else load_runtime_config(runtime)
    prob = problem if isinstance(problem, ProblemConfig) else load_problem_config(problem)
    timeouts = cfg.watchdog.timeouts
    supervised = (POSITION, PRESSURE, REFERENCE)
    wd = MessageWatchdog({k: n for k, n in timeouts.items() if k not in PREVIEW_MESSAGES}, cfg.loop.trigger_grace)
    if tuple(wd.limits) != supervised:
        raise ValueError(f"[watchdog] supervises {tuple(wd.limits)}, the C port {supervised}")
    pv = PreviewInput(prob.preview_horizon, timeouts.get(PREVIEW, 1), cfg.loop.trigger_grace)
    pl = PlausibilityCheck(cfg.plausibility, prob, cfg.estimator.model == "pressure")
    rs = ReferenceSupervisor(cfg.reference, prob, None)
    cap_lo, cap_hi = cap_range(cfg.reference, prob, None)
    a = Actions.from_config(cfg)
    s = cfg.plausibility
    out = ParamSet(
        ts=float(prob.Ts),
        wd_limit=[wd.limits[m] for m in supervised],
        preview_limit=pv.limit, preview_horizon=pv.horizon, preview_tolerance=pv.tolerance,
        preview_r_lo=pv.r_lo, preview_r_hi=pv.r_hi,
        pl_y_lo=pl.y_range[0], pl_y_hi=pl.y_range[1],
        pl_stuck_lo=pl.stops[0] + pl.stop_band, pl_stuck_hi=pl.stops[1] - pl.stop_band,
        pl_p_lo=pl.p_range[0], pl_p_hi=pl.p_range[1], pl_v_max=pl.v_max, pl_mass=pl.mass,
        pl_model_allowance=s.model_allowance, pl_model_threshold=s.model_threshold,
        pl_model_p_allowance=s.model_pressure_allowance, pl_model_p_threshold=s.model_pressure_threshold,
        pl_model_latch=s.model_latch,
        ref_lo=rs.plausible[0], ref_hi=rs.plausible[1], ref_max_rate=cfg.reference.max_rate,
        ref_min_step_interval=cfg.reference.min_step_interval, cap_lo=cap_lo, cap_hi=cap_hi,
        e_sat=float(prob.e_sat), domain_margin=float(cfg.controller.domain_margin),
        y_min=float(prob.y_min), y_max=float(prob.y_max), recovery_margin=float(cfg.recovery.margin),
        reaction_deadline=float(cfg.loop.reaction_deadline),
        pl_stuck_cycles=int(pl.stuck_cycles), resume_cycles=int(cfg.failsafe.resume_cycles),
        max_skip_cycles=int(cfg.send.max_skip_cycles),
        timeout_bit=[TIMEOUT_FAULTS[m] for m in supervised],
        reject_bit=[REJECTION_FAULTS.get(r, 0) for r in rx_reasons()],
        failsafe_valve=a.failsafe, hold=a.hold, no_move=a.no_move, ood_action=a.out_of_domain,
        infeasible_action=a.infeasible, rec_above=a.above_y_max, rec_below=a.below_y_min,
        rec_instead_of_below=a.hold,
        has_preview=int(prob.has_preview), pl_enabled=int(pl.enabled), pl_model_check=int(pl.model_check),
        pl_model_pressure=int(bool(s.model_pressure)), ref_enabled=int(bool(cfg.reference.enabled)),
        ref_cap=int(rs.cap is not None), recovery_enabled=int(bool(cfg.recovery.enabled)),
        coast_allowed=int(timeouts.get(POSITION, 0) > 0), status_enabled=int(bool(cfg.loop.status)),
    )
    out.name = name
    _ = dbc   # the DBC is read through runtime.contract / dbc.codec
    return out


#: the struct's fields in declaration order (qempc_sup.h) and their C kind
_FIELDS = [(n, "d") for n in (
    "ts", "wd_limit", "preview_limit", "preview_horizon", "preview_tolerance", "preview_r_lo", "preview_r_hi",
    "pl_y_lo", "pl_y_hi", "pl_stuck_lo", "pl_stuck_hi", "pl_p_lo", "pl_p_hi", "pl_v_max", "pl_mass",
    "pl_model_allowance", "pl_model_threshold", "pl_model_p_allowance", "pl_model_p_threshold", "pl_model_latch",
    "ref_lo", "ref_hi", "ref_max_rate", "ref_min_step_interval", "cap_lo", "cap_hi", "e_sat", "domain_margin",
    "y_min", "y_max", "recovery_margin", "reaction_deadline")] + [(n, "u") for n in (
    "pl_stuck_cycles", "resume_cycles", "max_skip_cycles", "timeout_bit", "reject_bit")] + [(n, "i") for n in (
    "failsafe_valve", "hold", "no_move", "ood_action", "infeasible_action", "rec_above", "rec_below",
    "rec_instead_of_below")] + [(n, "u") for n in (
    "has_preview", "pl_enabled", "pl_model_check", "pl_model_pressure", "ref_enabled", "ref_cap",
    "recovery_enabled", "coast_allowed", "status_enabled")]


def _value(v: Any, kind: str) -> str:
    if isinstance(v, list):
        return "{" + ", ".join(_value(x, kind) for x in v) + "}"
    if kind == "d":
        return _c(v)
    if kind == "u":
        return f"{int(v)}u"
    return f"({int(v)})"


def _header(sets: Sequence[ParamSet]) -> str:
    from dbc.codec import Fault
    from runtime.contract import NO_LEAF_RAW, Mode, Valve
    from runtime.state import ACTION_CLAMP, ACTION_LEAF

    lines = ["/* Generated by ecu/qempc_gen_sup.py from the DBC and the configs: do not edit. */",
             "#ifndef QEMPC_SUP_PARAMS_H", "#define QEMPC_SUP_PARAMS_H", "",
             "/* dbc.codec.Fault (ControllerStatus.FaultBits) */"]
    lines += [f"#define QEMPC_FAULT_{f.name} 0x{int(f):04X}u" for f in Fault]
    lines += ["", "/* runtime.contract.Mode (ControllerStatus.Mode) */"]
    lines += [f"#define QEMPC_MODE_{m.name} {int(m)}u" for m in Mode]
    lines += ["", "/* runtime.contract.Valve (ValveCommand.ValveState) */"]
    lines += [f"#define QEMPC_VALVE_{v.name} {int(v)}u" for v in Valve]
    lines += ["", "/* runtime.state actions besides a valve */",
              f"#define QEMPC_ACTION_LEAF ({ACTION_LEAF})", f"#define QEMPC_ACTION_CLAMP ({ACTION_CLAMP})",
              f"#define QEMPC_NO_LEAF_RAW {NO_LEAF_RAW}u",
              f"/* results of qempc_rx_result_t (ecu/qempc_rx.h): {', '.join(rx_reasons())} */",
              f"#define QEMPC_SUP_N_RX_RESULTS {len(rx_reasons())}u", "",
              "typedef struct qempc_sup_params qempc_sup_params_t;", ""]
    lines += [f"extern const struct qempc_sup_params {s.name};" for s in sets]
    lines += ["", "#endif /* QEMPC_SUP_PARAMS_H */", ""]
    return "\n".join(lines)


def _source(sets: Sequence[ParamSet], origins: Sequence[str]) -> str:
    lines = ["/* Generated by ecu/qempc_gen_sup.py from the DBC and the configs: do not edit. */",
             '#include "qempc_sup.h"', ""]
    for s, origin in zip(sets, origins):
        lines += [f"/* {origin} */", f"const struct qempc_sup_params {s.name} = {{"]
        lines += [f"    .{n} = {_value(s[n], kind)}," for n, kind in _FIELDS]
        lines += ["    .reserved = {0u, 0u, 0u, 0u, 0u, 0u, 0u}", "};", ""]
    return "\n".join(lines)


def generate(out_dir: Path, sets: Sequence[ParamSet], origins: Sequence[str] | None = None) -> list[Path]:
    """Write ``qempc_sup_params.h/.c`` of the parameter sets into ``out_dir``; returns the paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    missing = {n for n, _ in _FIELDS} ^ set(sets[0])
    if missing:
        raise ValueError(f"fields not matched between generator and struct: {sorted(missing)}")
    origins = list(origins) if origins is not None else [s.name for s in sets]
    h, c = out_dir / "qempc_sup_params.h", out_dir / "qempc_sup_params.c"
    h.write_text(_header(sets))
    c.write_text(_source(sets, origins))
    return [h, c]


def _sources(gen_dir: Path) -> list[str]:
    return [str(ECU / s) for s in SOURCES] + [str(Path(gen_dir) / "qempc_sup_params.c")]


def build_shared(gen_dir: Path, out: Path | None = None, cc: str = "gcc") -> Path:
    """Compile the core and the generated parameters into a shared library (for ctypes)."""
    gen_dir = Path(gen_dir)
    out = Path(out) if out is not None else gen_dir / "libqempc_sup.so"
    cmd = [cc, *BASE, *GCC_WARN, "-O2", "-fPIC", "-shared", f"-I{ECU}", f"-I{gen_dir}", *_sources(gen_dir),
           "-o", str(out), "-lm"]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return out


def warning_gates(gen_dir: Path) -> dict[str, str]:
    """Compile (``-c``) with every warning gate; ``{gate: compiler output}`` (raises on a warning)."""
    gen_dir = Path(gen_dir)
    gates = {"gcc": ["gcc", *BASE, *GCC_WARN, "-O2"],
             "clang": ["clang", *BASE, *CLANG_WARN, "-O2"],
             "arm-m4f": ["arm-none-eabi-gcc", *BASE, *GCC_WARN, *M4F, "-Os"],
             "arm-m7": ["arm-none-eabi-gcc", *BASE, *GCC_WARN, *M7, "-Os"]}
    results = {}
    for gate, cmd in gates.items():
        for src in _sources(gen_dir):
            obj = gen_dir / f"{Path(src).stem}.{gate}.o"
            r = subprocess.run([*cmd, f"-I{ECU}", f"-I{gen_dir}", "-c", src, "-o", str(obj)],
                               capture_output=True, text=True)
            if r.returncode != 0 or r.stderr.strip():
                raise RuntimeError(f"{gate} {src}:\n{r.stderr}")
            results[f"{gate}:{Path(src).name}"] = r.stderr
    return results


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="qempc_gen_sup", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "build" / "ecu", help="output directory")
    ap.add_argument("--runtime-config", default=str(ROOT / "configs" / "runtime.toml"))
    ap.add_argument("--problem", default=str(ROOT / "configs" / "clutch.toml"))
    ap.add_argument("--name", default="qempc_sup_params", help="C name of the parameter set")
    ap.add_argument("--also", action="append", default=[], metavar="NAME=RUNTIME,PROBLEM",
                    help="a further parameter set")
    ap.add_argument("--build", action="store_true", help="also build libqempc_sup.so and run the warning gates")
    args = ap.parse_args(argv)
    sets = [param_set(args.runtime_config, args.problem, args.name)]
    origins = [f"{args.runtime_config}, {args.problem}"]
    for spec in args.also:
        name, _, files = spec.partition("=")
        rt, _, pb = files.partition(",")
        sets.append(param_set(rt, pb, name))
        origins.append(f"{rt}, {pb}")
    for path in generate(args.out, sets, origins):
        print(path)
    if args.build:
        print(build_shared(args.out))
        warning_gates(args.out)
        print("warning gates: gcc, clang, arm-m4f, arm-m7: 0 warnings")
    return 0


if __name__ == "__main__":
    sys.exit(main())
