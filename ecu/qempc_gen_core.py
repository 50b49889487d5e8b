"""Generate and build the single-entry C controller core (ecu/qempc_core.c, issue 23).

``python ecu/qempc_gen_core.py --out build/ecu --tree trees/clutch.npz --config configs/clutch.toml
--runtime-config configs/runtime.toml [--layout compact]`` runs every generator of the C port into
one build directory:

* the contract (:mod:`qempc_gen`: cantools' C source of the DBC, the message table),
* the estimator / predictor constants (:mod:`qempc_gen_state`),
* the supervision constants (:mod:`qempc_gen_sup`),
* the tree lookup (``partition_tools.export_c``, prefix ``qempc_tree``; the tree is verified
  against the problem as the runtime loads it), and, with ``[controller.explicit] constant_tree``,
  the constant-reference tree (prefix ``qempc_ctree``, verified as the runtime verifies it) that
  decides where dr = 0,
* ``qempc_core_params.h/.c``: the loop's constants (schedule, sender, delay compensation, the
  signal positions in the decoded frames, ComputeTime's scaling) and the leaves' depths,

then checks the warning gates of :mod:`qempc_build` (gcc, clang -Weverything, arm-none-eabi-gcc
M4F and M7) on every source and builds ``libqempc_core.so`` (for ctypes,
:mod:`qempc_core_py`). Prints the build directory's files and the gates' results; exit status 1 on
a warning.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Sequence

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import qempc_build  # noqa: E402
import qempc_gen  # noqa: E402
import qempc_gen_state  # noqa: E402
import qempc_gen_sup  # noqa: E402

#: the hand-written sources of the core (besides qempc_build.CORE: qempc_e2e.c, qempc_rx.c)
CORE_SOURCES = [HERE / "qempc_est.c", HERE / "qempc_pred.c", HERE / "qempc_sup.c", HERE / "qempc_schedule.c",
                HERE / "qempc_core.c"]
#: the generated sources (in the build directory) that the strict gates check
GENERATED_STRICT = ["qempc_contract.c", "qempc_state_params.c", "qempc_sup_params.c", "qempc_tree.c",
                    "qempc_core_params.c"]
TREE_PREFIX = "qempc_tree"
#: the constant-reference tree of a preview problem (``[controller.explicit] constant_tree``)
CONSTANT_TREE_PREFIX = "qempc_ctree"
LIB_NAME = "libqempc_core.so"


def _hex(x: float) -> str:
    x = float(x)
    if x != x or x in (float("inf"), -float("inf")):
        raise ValueError(f"non-finite constant {x!r}")
    return f"({x.hex()})"


@dataclass
class CoreSetup:
    """What the runtime builds from the configs and the tree, as the core needs it."""

    problem: Any
    runtime: Any
    controller: Any
    compensation: Any


def load_setup(tree: Path, config: Optional[Path], runtime_config: Optional[Path]) -> CoreSetup:
    """The problem, runtime config and explicit controller (the tree verified against the problem),
    and the delay compensation, as ``ControlLoop`` builds them."""
    from runtime.config import check_runtime_with_problem, load_problem_config, load_runtime_config
    from runtime.controllers import create_controller
    from runtime.predictor import create_compensation

    prob = load_problem_config(config)
    rcfg = load_runtime_config(runtime_config if runtime_config is not None else ROOT / "configs" / "runtime.toml")
    check_runtime_with_problem(rcfg, prob)
    if rcfg.controller.name != "explicit":
        raise ValueError(f"the C core runs the explicit controller, [controller] name = {rcfg.controller.name!r}")
    if prob.trajectory:
        raise ValueError("the C core has no trajectory preview ([problem] preview = \"trajectory\"): "
                         "use a linear or step preview")
    ctrl = create_controller(rcfg.controller, prob, tree)
    if rcfg.predictor.name not in ("clutch", "none"):
        raise ValueError(f"the C core has the clutch predictor only, [predictor] name = {rcfg.predictor.name!r}")
    comp = create_compensation(rcfg.predictor, prob) if ctrl.predicts_delay else None
    if rcfg.loop.trigger != "ClutchPosition":
        raise ValueError(f"the C core is triggered by ClutchPosition, [loop] trigger = {rcfg.loop.trigger!r}")
    if getattr(rcfg, "secoc", None):
        raise ValueError("SecOC is not ported to the C core")
    return CoreSetup(prob, rcfg, ctrl, comp)


def core_params(setup: CoreSetup) -> tuple[str, str]:
    """``qempc_core_params.h`` and ``.c``."""
    import dbc
    from runtime.contract import POSITION, PRESSURE, PREVIEW, REFERENCE, STATUS

    prob, cfg, ctrl, comp = setup.problem, setup.runtime, setup.controller, setup.compensation
    db = dbc.load_database()

    def sig_index(msg_name: str, sig: str) -> int:
        names = [s.name for s in qempc_gen.value_signals(db.get_message_by_name(msg_name))]
        return names.index(sig)

    ts = float(prob.Ts)
    grace = cfg.loop.trigger_grace * ts     # TriggeredLoop: self.grace = trigger_grace * ts
    p = cfg.plausibility
    model_pressure = (comp is not None and p.enabled and p.model_check and p.model_pressure
                      and cfg.estimator.model == "pressure")
    rest = ts - comp.delay if comp is not None else 0.0
    rest_sub = comp.predictor.substeps(rest) if (comp is not None and rest > 0.0) else 0
    compute = db.get_message_by_name(STATUS).get_signal_by_name("ComputeTime")
    tree = ctrl.tree
    constant = getattr(ctrl, "constant_tree", None)
    depths = _leaf_depths(tree)
    if len(tree.box_lo) != (5 if prob.has_preview else 4):
        raise ValueError("the tree's dimension does not match [problem] preview")
    lines = [
        "/* Generated by ecu/qempc_gen_core.py: do not edit. The control loop's constants of the C core. */",
        "#ifndef QEMPC_CORE_PARAMS_H", "#define QEMPC_CORE_PARAMS_H", "",
        "#include <stdint.h>", "",
        f"/* {prob.source}; runtime {cfg.source if hasattr(cfg, 'source') else ''} */",
        f"#define QEMPC_CORE_TS {_hex(ts)} /* [problem] Ts = {ts!r} s */",
        f"#define QEMPC_CORE_GRACE {_hex(grace)} /* [loop] trigger_grace x Ts = {grace!r} s */",
        f"#define QEMPC_CORE_SYNC_WAIT {_hex(cfg.loop.sync_wait)} /* [loop] sync_wait [s] (for a main) */",
        f"#define QEMPC_CORE_SEND_RETRIES {int(cfg.send.retries)}u /* [send] retries of a ValveCommand */",
        f"#define QEMPC_CORE_SEND_BACKOFF {_hex(cfg.send.backoff)} /* [send] backoff [s], doubled per retry */",
        f"#define QEMPC_CORE_HAS_PREVIEW {1 if prob.has_preview else 0}",
        f"#define QEMPC_CORE_COMPENSATE {0 if comp is None else 1} /* delay compensation ([predictor]) */",
        f"#define QEMPC_CORE_MODEL_PRESSURE {1 if model_pressure else 0} /* the model check's pressure residual */",
        f"#define QEMPC_CORE_MODEL_REST {_hex(rest)} /* Ts - valve delay [s] */",
        f"#define QEMPC_CORE_MODEL_REST_SUBSTEPS {int(rest_sub)}",
        f"#define QEMPC_CORE_MODEL_REST_POSITIVE {1 if rest > 0.0 else 0}",
        "#define QEMPC_CORE_SYNC_FRAMES 2u /* FrameDecoder's sync_frames */",
        "/* positions in qempc_signals_t.value of the signals the loop reads */",
        f"#define QEMPC_CORE_SIG_POSITION {sig_index(POSITION, 'Position')}u",
        f"#define QEMPC_CORE_SIG_PRESSURE_A {sig_index(PRESSURE, 'PressureA')}u",
        f"#define QEMPC_CORE_SIG_PRESSURE_B {sig_index(PRESSURE, 'PressureB')}u",
        f"#define QEMPC_CORE_SIG_REFERENCE {sig_index(REFERENCE, 'Reference')}u",
        f"#define QEMPC_CORE_SIG_REFERENCE_AHEAD {sig_index(PREVIEW, 'ReferenceAhead')}u",
        f"#define QEMPC_CORE_SIG_PREVIEW_HORIZON {sig_index(PREVIEW, 'PreviewHorizon')}u",
        f"#define QEMPC_CORE_COMPUTE_SCALE {_hex(compute.scale)} /* ComputeTime: raw = round((s - offset) / scale) */",
        f"#define QEMPC_CORE_COMPUTE_OFFSET {_hex(compute.offset)}",
        f'#define QEMPC_CORE_TREE_HASH "{tree.problem_hash}"',
        f"#define QEMPC_CORE_N_LEAVES {int(tree.n_leaves)}u",
        f"#define QEMPC_CORE_CONSTANT_TREE {0 if constant is None else 1} /* [controller.explicit] constant_tree */",
        "",
        "/* The depth of each leaf (Decision.depth: the tree's leaf_depth). */",
        "extern const uint8_t qempc_core_leaf_depth[QEMPC_CORE_N_LEAVES];"]
    src = ["/* Generated by ecu/qempc_gen_core.py: do not edit. */", '#include "qempc_core_params.h"', "",
           *_depth_table("qempc_core_leaf_depth", "QEMPC_CORE_N_LEAVES", depths)]
    if constant is not None:
        lines += [f"#define QEMPC_CORE_N_CONSTANT_LEAVES {int(constant.n_leaves)}u",
                  "/* ... and of each leaf of the constant-reference tree (reported after the tree's: leaf + N_LEAVES) */",
                  "extern const uint8_t qempc_core_constant_leaf_depth[QEMPC_CORE_N_CONSTANT_LEAVES];"]
        src += _depth_table("qempc_core_constant_leaf_depth", "QEMPC_CORE_N_CONSTANT_LEAVES", _leaf_depths(constant))
    lines += ["", "#endif", ""]
    return "\n".join(lines), "\n".join(src)


def _leaf_depths(tree: Any) -> list[int]:
    """Decision.depth of every leaf (the tree's leaf_depth, else its depth)."""
    depth = getattr(tree, "leaf_depth", None)
    depths = [int(v) for v in depth.tolist()] if depth is not None else [int(tree.depth)] * int(tree.n_leaves)
    if max(depths) > 255:
        raise ValueError("leaf depth above 255")
    return depths


def _depth_table(name: str, size: str, depths: Sequence[int]) -> list[str]:
    """The C definition of a leaf-depth table."""
    rows = ["    " + ", ".join(f"{int(v)}u" for v in depths[i:i + 24]) for i in range(0, len(depths), 24)]
    return [f"const uint8_t {name}[{size}] = {{", ",\n".join(rows), "};", ""]


def generate(out: Path, tree: Path, config: Optional[Path] = None, runtime_config: Optional[Path] = None,
             layout: str = "standard") -> qempc_build.Sources:
    """Every generated file of the core into ``out``; the sources for :mod:`qempc_build`."""
    from partition_tools.export_c import generate_c

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    setup = load_setup(Path(tree), config, runtime_config)
    cantools_c, _table_c = qempc_gen.generate(out)
    qempc_gen_state.generate(out, Path(config) if config else None, Path(runtime_config) if runtime_config else None)
    qempc_gen_sup.generate(out, [qempc_gen_sup.param_set(setup.runtime, setup.problem)],
                           [f"{runtime_config or 'configs/runtime.toml'}, {config or 'configs/clutch.toml'}"])
    trees = [(setup.controller.tree, TREE_PREFIX)]
    constant = getattr(setup.controller, "constant_tree", None)
    if constant is not None:
        trees.append((constant, CONSTANT_TREE_PREFIX))
    for tree_artifact, prefix in trees:
        h, c = generate_c(tree_artifact, prefix, layout)
        (out / f"{prefix}.h").write_text(h)
        (out / f"{prefix}.c").write_text(c)
    ph, pc = core_params(setup)
    (out / "qempc_core_params.h").write_text(ph)
    (out / "qempc_core_params.c").write_text(pc)
    core = (list(qempc_build.CORE) + CORE_SOURCES + [out / n for n in GENERATED_STRICT]
            + ([out / f"{CONSTANT_TREE_PREFIX}.c"] if constant is not None else []))
    return qempc_build.Sources(out, core, [cantools_c])


def build(src: qempc_build.Sources, cc: str = "gcc", opt: str = "-O2") -> Path:
    """``libqempc_core.so`` of the core (for ctypes)."""
    return qempc_build.build_shared(src, cc=cc, name=LIB_NAME, opt=opt, harness=False, libs=("-lm",))


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="qempc_gen_core", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "build" / "ecu", help="build directory")
    ap.add_argument("--tree", type=Path, default=ROOT / "trees" / "clutch.npz", help="tree artifact (.npz)")
    ap.add_argument("--config", type=Path, default=None, help="problem file (default configs/clutch.toml)")
    ap.add_argument("--runtime-config", type=Path, default=None, help="runtime file (default configs/runtime.toml)")
    ap.add_argument("--layout", choices=("standard", "compact"), default="standard", help="tree table layout")
    ap.add_argument("--no-m7", dest="m7", action="store_false", help="skip the arm-none-eabi-gcc Cortex-M7 gate")
    ap.add_argument("--no-gates", action="store_true", help="skip the warning gates")
    args = ap.parse_args(argv)
    src = generate(args.out, args.tree, args.config, args.runtime_config, args.layout)
    return qempc_build.gate_and_build(src, build, m7=args.m7, gates=not args.no_gates)


if __name__ == "__main__":
    sys.exit(main())
