"""The mains of the C controller core (issue 23): their builds, the bare-metal sizes and the
instructions per cycle under QEMU.

``python ecu/qempc_mains.py socketcan --out build/mains [--runtime-config FILE]``
    generates the core (``qempc_gen_core``) and builds ``qempc_socketcan`` (ecu/main_socketcan.c,
    gcc with the warning gate of :mod:`qempc_build`).
``python ecu/qempc_mains.py baremetal --out build/mains [--layout compact]``
    builds the example firmware image (ecu/main_baremetal.c with ``QEMPC_EXAMPLE_MAIN``,
    ecu/cortexm/startup.c, ecu/cortexm/qempc.ld) with arm-none-eabi-gcc for Cortex-M4F and M7
    (``-Os -ffp-contract=off -Werror`` and the gcc warnings), and prints flash (.text + .rodata,
    and with the .data initialisers), static RAM (.data + .bss) and the stack (``-fstack-usage``
    per function, ``-fcallgraph-info=su`` for the deepest call chain from ``main``) as JSON.
``python ecu/qempc_mains.py qemu --out build/mains [--scheme rk4|ros4 | --runtime-config FILE] [--cpu m7 m4]
[--profiles ...] [--faults SPEC ...] [--issue-runs]``
    records lockstep HIL runs (``python -m hil run --clock lockstep``) of the profiles (and of
    ``--fault-profile`` with each ``--faults`` plant fault; ``--issue-runs``: the runs of issue 23,
    :data:`ISSUE_PROFILES` and :data:`ISSUE_FAULTS`) with the runtime config (``--runtime-config``,
    e.g. configs/runtime-ecu.toml, or configs/runtime.toml with ``[predictor] scheme`` set); the
    core is generated from the same config. It turns each run's bus log and cycle record into
    replay events (the frames the loop received before each service call, at its time), builds the
    replay firmware (ecu/cortexm/qemu_replay.c around ``qempc_step``), runs it under
    ``qemu-system-arm -icount shift=7`` (mps2-an500: M7, mps2-an386: M4F) and on the host, checks
    the decisions (u, mode, fault bits, leaf) against the Python record, and prints instructions per
    cycle (worst, mean, per profile) as JSON.

Instructions = (SysTick ticks - base) / 3.2 at ``-icount shift=7`` (128 ns per instruction, SysTick
at the 25 MHz CPU clock), the conversion of ``qempc_gen_state.py --qemu`` (checked there and here on
a 500-instruction loop, ``cal500``).
"""
from __future__ import annotations

import argparse
import csv
import json
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import qempc_build  # noqa: E402

CORTEXM = HERE / "cortexm"
SOCKETCAN_MAIN = HERE / "main_socketcan.c"
BAREMETAL_MAIN = HERE / "main_baremetal.c"
STARTUP = CORTEXM / "startup.c"
LINKER = CORTEXM / "qempc.ld"
REPLAY_MAIN = CORTEXM / "qemu_replay.c"
CPUS = {"m4": qempc_build.M4F, "m7": qempc_build.M7}
QEMU_MACHINE = {"m4": "mps2-an386", "m7": "mps2-an500"}
GCC_GATE = qempc_build.GCC_WARN + qempc_build.FP
PROFILES = ("clutch-typical", "steps", "random:1")
#: the recorded runs of issue 23's budget: these profiles, and clutch-typical with each plant fault
ISSUE_PROFILES = ("clutch-typical", "steps", "random:1", "random:2", "random:3")
ISSUE_FAULTS = ("drop:ClutchPosition:1.0:1.2", "corrupt_crc:ClutchPressure:0.8:1.0",
                "repeat_counter:ClutchPosition:1.0:1.5", "wrong_length:ClutchPosition:2.0:2.1",
                "bias:ClutchPosition:Position:0.004:1.5:1.6", "drop:ClutchReference:1.0:1.3",
                "stuck:ClutchPosition:1.0:1.3", "delay:ClutchPressure:0.02:1.0:1.5")
FAULT_PROFILE = "clutch-typical"
#: the runtime config of the ECU (the cheap predictor, docs/runtime.md "The cheap predictor")
ECU_RUNTIME_CONFIG = ROOT / "configs" / "runtime-ecu.toml"
#: instructions per SysTick tick at -icount shift=7 (25 MHz SysTick, 128 ns per instruction)
TICKS_PER_INSTRUCTION = 3.2
#: the issue's limits
LIMITS = {"flash_m4_compact": 128 * 1024, "static_ram": 4096, "stack": 1024,
          "instructions_m7": 50_000, "instructions_m4": 160_000}


def generate(out: Path, tree: Path = ROOT / "trees" / "clutch.npz", config: Optional[Path] = None,
             runtime_config: Optional[Path] = None, layout: str = "compact") -> qempc_build.Sources:
    """Every generated source of the core into ``out`` (:func:`qempc_gen_core.generate`)."""
    import qempc_gen_core

    return qempc_gen_core.generate(Path(out), Path(tree), config, runtime_config, layout)


def _run(cmd: Sequence[str], **kw) -> subprocess.CompletedProcess:
    res = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, **kw)
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))}\n{res.stdout}\n{res.stderr}")
    return res


def core_sources(src: qempc_build.Sources) -> list[Path]:
    return list(src.core) + list(src.generated)


def build_socketcan(src: qempc_build.Sources, out: Optional[Path] = None, cc: str = "gcc",
                    opt: str = "-O2") -> Path:
    """``qempc_socketcan``: the core + ecu/main_socketcan.c (warning gate on the main)."""
    out = Path(out or src.out_dir)
    exe = out / "qempc_socketcan"
    _run([cc, *GCC_GATE, opt, *src.includes(), "-c", SOCKETCAN_MAIN, "-o", out / "main_socketcan.o"])
    _run([cc, "-std=c99", opt, *qempc_build.FP, *src.includes(), out / "main_socketcan.o",
          *core_sources(src), "-o", exe, "-lm"])
    return exe


def gate_mains(src: qempc_build.Sources, out: Path) -> dict[str, str]:
    """Compile the mains to objects with every installed compiler's gate ({gate: diagnostics})."""
    out = Path(out)
    gates = {"gcc": ["gcc", *GCC_GATE, "-O2"],
             "clang": ["clang", *qempc_build.CLANG_WARN, *qempc_build.FP, "-O2"]}
    for cpu, flags in CPUS.items():
        gates[f"arm-none-eabi-gcc-{cpu}"] = ["arm-none-eabi-gcc", *GCC_GATE, *flags, "-Os"]
    result = {}
    for name, cmd in gates.items():
        if shutil.which(cmd[0]) is None:
            continue
        mains = [BAREMETAL_MAIN, STARTUP, REPLAY_MAIN] if name.startswith("arm") else [SOCKETCAN_MAIN,
                                                                                      BAREMETAL_MAIN]
        diags = []
        for m in mains:
            res = subprocess.run([*cmd, "-DQEMPC_EXAMPLE_MAIN", *src.includes(), f"-I{CORTEXM}", "-c", str(m),
                                  "-o", str(out / f"{m.stem}.{name}.o")], capture_output=True, text=True)
            text = (res.stdout + res.stderr).strip()
            if res.returncode != 0 or text:
                diags.append(f"{m.name}: {text or 'exit ' + str(res.returncode)}")
        result[name] = "\n".join(diags)
    return result


# ------------------------------------------------------------------ bare metal: image, sizes, stack
@dataclass
class Image:
    elf: Path
    cpu: str
    sections: dict[str, int]
    stack: dict = field(default_factory=dict)

    @property
    def flash(self) -> int:
        """.text + .rodata (+ .ARM.exidx)."""
        s = self.sections
        return s.get(".text", 0) + s.get(".rodata", 0) + s.get(".ARM.exidx", 0)

    @property
    def flash_with_data(self) -> int:
        return self.flash + self.sections.get(".data", 0)

    @property
    def static_ram(self) -> int:
        return self.sections.get(".data", 0) + self.sections.get(".bss", 0)

    def summary(self) -> dict:
        return {"cpu": self.cpu, "elf": str(self.elf), "flash_text_rodata": self.flash,
                "flash_with_data_init": self.flash_with_data, "static_ram_data_bss": self.static_ram,
                "sections": self.sections, **self.stack}


def section_sizes(elf: Path) -> dict[str, int]:
    out = {}
    for line in _run(["arm-none-eabi-size", "-A", elf]).stdout.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[0].startswith(".") and parts[1].isdigit():
            out[parts[0]] = int(parts[1])
    return out


def _parse_ci(paths: Sequence[Path]) -> tuple[dict[str, int], dict[str, set[str]], dict[str, str]]:
    """Nodes (function -> own stack bytes) and edges of gcc's -fcallgraph-info=su files."""
    stack: dict[str, int] = {}
    edges: dict[str, set[str]] = {}
    qual: dict[str, str] = {}
    node_re = re.compile(r'node: \{ title: "([^"]+)" label: "([^"]*)"')
    edge_re = re.compile(r'edge: \{ sourcename: "([^"]+)" targetname: "([^"]+)"')
    for p in paths:
        for line in Path(p).read_text().splitlines():
            m = node_re.search(line)
            if m:
                title, label = m.groups()
                sm = re.search(r"\\n(\d+) bytes \((\w+)", label)
                if sm:
                    stack[title] = max(stack.get(title, 0), int(sm.group(1)))
                    qual[title] = sm.group(2)
                else:
                    stack.setdefault(title, 0)
                    qual.setdefault(title, "external")
                continue
            m = edge_re.search(line)
            if m:
                edges.setdefault(m.group(1), set()).add(m.group(2))
    return stack, edges, qual


def deepest_chain(stack: dict[str, int], edges: dict[str, set[str]], root: str) -> tuple[int, list[str]]:
    """The call chain from ``root`` with the most stack (sum of the frames); raises on recursion."""
    memo: dict[str, tuple[int, list[str]]] = {}
    active: set[str] = set()

    def visit(f: str) -> tuple[int, list[str]]:
        if f in memo:
            return memo[f]
        if f in active:
            raise ValueError(f"recursion through {f}")
        active.add(f)
        best: tuple[int, list[str]] = (0, [])
        for g in sorted(edges.get(f, ())):
            d = visit(g)
            if d[0] > best[0]:
                best = d
        active.discard(f)
        memo[f] = (stack.get(f, 0) + best[0], [f] + best[1])
        return memo[f]

    return visit(root)


def _short(name: str) -> str:
    return name.rsplit(":", 1)[-1]


def build_image(src: qempc_build.Sources, cpu: str, out: Path, main: Path = BAREMETAL_MAIN,
                extra_sources: Sequence[Path] = (), defines: Sequence[str] = ("QEMPC_EXAMPLE_MAIN",),
                opt: str = "-Os", name: Optional[str] = None, analyse_stack: bool = True,
                include: Sequence[Path] = ()) -> Image:
    """Compile every source (-Werror, gcc warnings) for ``cpu`` with -fstack-usage and
    -fcallgraph-info=su into ``out/<cpu>/``, link with ecu/cortexm/qempc.ld; sizes and stack."""
    objdir = Path(out) / f"obj_{name or cpu}"
    objdir.mkdir(parents=True, exist_ok=True)
    flags = [*GCC_GATE, *CPUS[cpu], opt, "-ffunction-sections", "-fdata-sections", *src.includes(),
             f"-I{CORTEXM}", *[f"-I{d}" for d in include], *[f"-D{d}" for d in defines]]
    objs = []
    sources = [main, STARTUP, *extra_sources, *core_sources(src)]
    for s in sources:
        obj = objdir / (Path(s).stem + ".o")
        extra = ["-fstack-usage", "-fcallgraph-info=su"] if analyse_stack else []
        _run(["arm-none-eabi-gcc", *flags, *extra, "-c", s, "-o", obj], cwd=objdir)
        objs.append(obj)
    elf = Path(out) / f"{name or 'qempc_' + cpu}.elf"
    _run(["arm-none-eabi-gcc", *CPUS[cpu], "-nostartfiles", "-T", LINKER, "--specs=nano.specs", "--specs=nosys.specs", *objs, "-lm",
          "-Wl,--gc-sections", f"-Wl,-Map={elf.with_suffix('.map')}", "-o", elf])
    img = Image(elf, cpu, section_sizes(elf))
    if analyse_stack:
        img.stack = stack_report(objdir, elf)
    return img


def _linked_functions(elf: Path) -> set[str]:
    names = set()
    for line in _run(["arm-none-eabi-nm", elf]).stdout.splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[1] in "Tt":
            names.add(parts[2])
    return names


def stack_report(objdir: Path, elf: Path) -> dict:
    """The largest frame (-fstack-usage), the deepest chain from main and from qempc_step
    (-fcallgraph-info=su), and the linked functions without stack information (libm / libgcc:
    their frames are not in the sum; :func:`library_frames` lists them from the disassembly)."""
    stack, edges, qual = _parse_ci(sorted(objdir.glob("*.ci")))
    linked = _linked_functions(elf)
    lib, lib_calls = library_frames(elf)
    # functions without .ci information (libm, libgcc's soft double on the M4F) get the frame
    # measured from their prologue (push / sub sp / vpush) and their calls from the disassembly
    for f in list(stack):
        if qual.get(f) == "external" and _short(f) in lib:
            stack[f] = lib[_short(f)]
            todo = [_short(f)]
            seen = set()
            while todo:
                g = todo.pop()
                if g in seen:
                    continue
                seen.add(g)
                for h in lib_calls.get(g, ()):
                    if h not in stack or qual.get(h) == "external":
                        stack[h] = lib.get(h, 0)
                        qual.setdefault(h, "external")
                        edges.setdefault(g, set()).add(h)
                        todo.append(h)
    roots = {}
    for root in ("main", "qempc_step"):
        if root in stack:
            total, chain = deepest_chain(stack, edges, root)
            roots[root] = {"bytes": total, "chain": [f"{_short(f)} ({stack.get(f, 0)})" for f in chain]}
    own = {_short(f): b for f, b in stack.items() if qual.get(f) != "external" and _short(f) in linked}
    top = sorted(own.items(), key=lambda kv: -kv[1])[:5]
    dynamic = [_short(f) for f, q in qual.items() if q == "dynamic" and _short(f) in linked]
    return {"stack_deepest_bytes": roots.get("main", {}).get("bytes"), "stack_chains": roots,
            "stack_largest_frames": dict(top), "stack_dynamic_frames": dynamic}


def library_frames(elf: Path) -> tuple[dict[str, int], dict[str, set[str]]]:
    """Frame bytes of the linked functions from their first instructions (push {..}: 4 per
    register, vpush {..}: 8 per d register, sub sp, #n) and their calls (bl / b.w to a symbol)."""
    out: dict[str, int] = {}
    calls: dict[str, set[str]] = {}
    text = _run(["arm-none-eabi-objdump", "-d", "--no-show-raw-insn", elf]).stdout
    cur, n_insn = None, 0
    for line in text.splitlines():
        m = re.match(r"^[0-9a-f]+ <([^>]+)>:", line)
        if m:
            cur, n_insn = m.group(1), 0
            out[cur] = 0
            continue
        if cur is None:
            continue
        call = re.search(r"\t(?:bl|b\.w|blx)\s+[0-9a-f]+ <([^>+]+)>", line)
        if call and call.group(1) != cur:
            calls.setdefault(cur, set()).add(call.group(1))
        if n_insn >= 8:
            continue
        parts = line.split("\t")
        if len(parts) < 2:
            continue
        n_insn += 1
        op = parts[1].strip() if len(parts) > 1 else ""
        args = parts[2] if len(parts) > 2 else ""
        if op.startswith("push") or op.startswith("stmdb"):
            regs = re.search(r"\{([^}]*)\}", args)
            if regs:
                out[cur] += 4 * _count_regs(regs.group(1))
        elif op.startswith("vpush"):
            regs = re.search(r"\{([^}]*)\}", args)
            if regs:
                out[cur] += 8 * _count_regs(regs.group(1))
        elif op.startswith("sub") and args.startswith("sp, sp, #") or op.startswith("sub") and args.startswith("sp, #"):
            num = re.search(r"#(\d+)", args)
            if num:
                out[cur] += int(num.group(1))
    return out, calls


def _count_regs(spec: str) -> int:
    n = 0
    for part in spec.split(","):
        part = part.strip()
        m = re.match(r"([a-z]+)(\d+)-[a-z]+(\d+)", part)
        n += (int(m.group(3)) - int(m.group(2)) + 1) if m else (1 if part else 0)
    return n


def baremetal(out: Path, layout: str = "compact", runtime_config: Optional[Path] = None,
              cpus: Sequence[str] = ("m4", "m7")) -> dict:
    """Both images' figures (and the limits)."""
    src = generate(Path(out) / f"gen_{layout}", runtime_config=runtime_config, layout=layout)
    report = {"layout": layout, "limits": LIMITS, "images": {}}
    for cpu in cpus:
        report["images"][cpu] = build_image(src, cpu, Path(out)).summary()
    return report


# ------------------------------------------------------------------ QEMU: replay of recorded lockstep runs
def record_run(profile: str, out: Path, runtime_config: Optional[Path] = None,
               tree: Path = ROOT / "trees" / "clutch.npz", extra: Sequence[str] = (),
               faults: Sequence[str] = ()) -> Path:
    """A lockstep HIL run of ``profile`` (with the plant ``faults``) into ``out`` (cycles.csv, bus.blf)."""
    cmd = [sys.executable, "-m", "hil", "run", "--tree", tree, "--profile", profile, "--clock", "lockstep",
           "--out", out, "--no-plot", *extra]
    for f in faults:
        cmd += ["--fault", f]
    if runtime_config is not None:
        cmd += ["--runtime-config", runtime_config]
    _run(cmd, cwd=ROOT)
    return Path(out)


@dataclass(frozen=True)
class RunSpec:
    """One recorded run: a profile and the plant faults injected into it."""
    profile: str
    faults: tuple[str, ...] = ()

    @property
    def name(self) -> str:
        return "+".join((self.profile, *self.faults))

    @property
    def dirname(self) -> str:
        return re.sub(r"[^A-Za-z0-9_.+-]", "_", self.name)


def run_specs(profiles: Sequence[str] = PROFILES, faults: Sequence[str] = (),
              fault_profile: str = FAULT_PROFILE) -> list[RunSpec]:
    """The profiles without faults, then ``fault_profile`` once with each fault."""
    return [RunSpec(p) for p in profiles] + [RunSpec(fault_profile, (f,)) for f in faults]


def _recorded_with(run_dir: Path, config_text: str, spec: RunSpec, tree: Path) -> bool:
    """Whether ``run_dir`` holds a run of ``spec`` recorded with this runtime config text and tree."""
    import hashlib

    stamp = {"runtime_config_sha256": hashlib.sha256(config_text.encode()).hexdigest(),
             "tree_sha256": hashlib.sha256(Path(tree).read_bytes()).hexdigest(),
             "profile": spec.profile, "faults": list(spec.faults)}
    path = Path(run_dir) / "recorded_with.json"
    if (Path(run_dir) / "cycles.csv").exists() and path.exists():
        try:
            if json.loads(path.read_text()) == stamp:
                return True
        except ValueError:
            pass
    return False


def _stamp_run(run_dir: Path, config_text: str, spec: RunSpec, tree: Path) -> None:
    import hashlib

    stamp = {"runtime_config_sha256": hashlib.sha256(config_text.encode()).hexdigest(),
             "tree_sha256": hashlib.sha256(Path(tree).read_bytes()).hexdigest(),
             "profile": spec.profile, "faults": list(spec.faults)}
    (Path(run_dir) / "recorded_with.json").write_text(json.dumps(stamp, indent=1) + "\n")


@dataclass
class ReplayRun:
    name: str
    events: list  # (now, [(id, data)], compute, cycle index or -1)
    cycles: dict  # column -> list (the Python record)
    sent: list    # per cycle: the frames the Python controller sent, [(id, data)] (ValveCommand first)


def frames_checksum(frames: Sequence[tuple[int, bytes]]) -> int:
    """The replay firmware's checksum of a cycle's sent frames (``cortexm/qemu_replay.c``: per frame
    crc = crc * 31 ^ byte over the data, then crc * 31 ^ id; 32-bit)."""
    crc = 0
    for fid, data in frames:
        for b in data:
            crc = ((crc * 31) & 0xFFFFFFFF) ^ b
        crc = ((crc * 31) & 0xFFFFFFFF) ^ fid
    return crc


def replay_events(run_dir: Path, name: str = "") -> ReplayRun:
    """The service calls of the Python loop in a lockstep run: for every cycle of cycles.csv, the
    frames (not the controller's own) logged since the previous ValveCommand; frames logged at an
    earlier sample than the cycle (a service call without a cycle) get their own call at that time."""
    import can

    import dbc

    db = dbc.load_database()
    own = {m.frame_id for m in db.messages if "CTRL" in m.senders}
    command_id = db.get_message_by_name("ValveCommand").frame_id
    rows = list(csv.DictReader(Path(run_dir, "cycles.csv").open()))
    cyc = {k: [r[k] for r in rows] for k in rows[0]}
    ts = 0.01
    msgs = list(can.LogReader(str(Path(run_dir) / "bus.blf")))
    groups: list[tuple[float, list]] = []   # (stamp of the ValveCommand, [(stamp, id, data)])
    sent: list[list] = []                   # per ValveCommand: it and the controller's frames after it
    pending: list = []
    for m in msgs:
        if m.arbitration_id == command_id:
            groups.append((m.timestamp, pending))
            sent.append([(m.arbitration_id, bytes(m.data))])
            pending = []
        elif m.arbitration_id in own and sent and not m.is_error_frame:
            sent[-1].append((m.arbitration_id, bytes(m.data)))
        elif m.arbitration_id not in own and not m.is_error_frame:
            pending.append((m.timestamp, m.arbitration_id, bytes(m.data)))
    events = []
    for k, row in enumerate(rows):
        if k >= len(groups):
            break
        stamp, frames = groups[k]
        now = float(row["t"])
        compute = float(row["compute_us"]) * 1e-6 if row["compute_us"] not in ("", "nan") else 0.0
        early: dict[float, list] = {}
        late = []
        for s, fid, data in frames:
            lag = round((stamp - s) / ts) * ts
            if lag > ts / 2:
                early.setdefault(lag, []).append((fid, data))
            else:
                late.append((fid, data))
        for lag in sorted(early, reverse=True):
            events.append((now - lag, early[lag], 0.0, -1))
        events.append((now, late, compute, k))
    return ReplayRun(name or Path(run_dir).name, events, cyc, sent[:len(rows)])


def write_replay_data(runs: Sequence[ReplayRun], out: Path) -> tuple[Path, list[tuple[str, int]]]:
    """replay_data.h/.c: the frames and events of every run (a run starts with reset = 1)."""
    out = Path(out)
    frames, events, max_rx = [], [], 1
    for run in runs:
        for i, (now, fr, compute, _k) in enumerate(run.events):
            events.append((now, len(frames), len(fr), compute, 1 if i == 0 else 0))
            max_rx = max(max_rx, len(fr))
            for fid, data in fr:
                d = (bytes(data) + bytes(8))[:8]
                frames.append((fid, len(data), d))
    h = ["/* Generated by ecu/qempc_mains.py: recorded lockstep service calls. */",
         "#ifndef QEMPC_REPLAY_DATA_H", "#define QEMPC_REPLAY_DATA_H", "#include <stdint.h>",
         "typedef struct { uint16_t id; uint8_t len; uint8_t data[8]; } qempc_replay_frame_t;",
         "typedef struct { double now; double compute; uint32_t first_frame; uint16_t n_frames; uint8_t reset; "
         "uint8_t pad; } qempc_replay_event_t;",
         f"#define QEMPC_REPLAY_N_EVENTS {len(events)}u", f"#define QEMPC_REPLAY_MAX_RX {max_rx}u",
         "extern const qempc_replay_frame_t qempc_replay_frames[];",
         "extern const qempc_replay_event_t qempc_replay_events[];", "#endif", ""]
    c = ['#include "replay_data.h"', "const qempc_replay_frame_t qempc_replay_frames[] = {"]
    c += ["{0x%03X, %d, {%s}}," % (fid, n, ", ".join(str(b) for b in d)) for fid, n, d in frames] or ["{0, 0, {0}},"]
    c += ["};", "const qempc_replay_event_t qempc_replay_events[] = {"]
    c += ["{%s, %s, %du, %du, %du, 0}," % (float(now).hex(), float(comp).hex(), first, n, reset)
          for now, first, n, comp, reset in events]
    c += ["};", ""]
    (out / "replay_data.h").write_text("\n".join(h))
    (out / "replay_data.c").write_text("\n".join(c))
    return out / "replay_data.c", [(r.name, len(r.events)) for r in runs]


def parse_replay_output(text: str) -> dict:
    """{'base', 'cal500', 'size', 'cycles': [(event, ticks, u, mode, faults, leaf, n_tx, crc)]}."""
    out: dict = {"cycles": []}
    for line in text.splitlines():
        p = line.split()
        if not p:
            continue
        if p[0] in ("base", "cal500", "size") and len(p) == 2:
            out[p[0]] = int(p[1])
        elif p[0] == "c" and len(p) == 9:
            out["cycles"].append(tuple(int(x) for x in p[1:]))
    out["complete"] = "end" in text.split()
    return out


def build_replay_host(src: qempc_build.Sources, data_c: Path, out: Path) -> Path:
    exe = Path(out) / "qemu_replay_host"
    _run(["gcc", "-std=c99", "-O2", *qempc_build.FP, *src.includes(), f"-I{CORTEXM}", f"-I{data_c.parent}",
          REPLAY_MAIN, BAREMETAL_MAIN, data_c, *core_sources(src), "-o", exe, "-lm"])
    return exe


def run_qemu(elf: Path, cpu: str, timeout: float = 1800) -> str:
    cmd = ["qemu-system-arm", "-M", QEMU_MACHINE[cpu], "-nographic", "-icount", "shift=7",
           "-semihosting-config", "enable=on,target=native", "-kernel", str(elf)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    text = res.stdout + res.stderr   # the semihosting console may go to either
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: exit {res.returncode}\n{text[-2000:]}")
    return text


def instructions(parsed: dict) -> list[float]:
    base = parsed.get("base", 0)
    return [(c[1] - base) / TICKS_PER_INSTRUCTION for c in parsed["cycles"]]


def compare_decisions(runs: Sequence[ReplayRun], parsed: dict) -> dict:
    """The replayed cycles' (u, mode, faults, leaf) against the Python record, and the frames each
    sent (their number and :func:`frames_checksum`) against those the Python controller sent, per run."""
    # map event index -> (run, cycle index)
    index = []
    for run in runs:
        for ev in run.events:
            index.append((run, ev[3]))
    out = {}
    for run in runs:
        out[run.name] = {"cycles": len(run.cycles["cycle"]), "replayed": 0, "frames": 0, "differences": 0,
                         "first": None}
    for ev, _ticks, u, mode, faults, leaf, n_tx, crc in parsed["cycles"]:
        run, k = index[ev]
        d = out[run.name]
        if k < 0:
            d["differences"] += 1
            d["first"] = d["first"] or f"event {ev}: a cycle where Python had none"
            continue
        d["replayed"] += 1
        py = (int(run.cycles["u"][k]), int(run.cycles["mode"][k]), int(run.cycles["faults"][k]),
              int(run.cycles["leaf"][k]))
        if py != (u, mode, faults, leaf):
            d["differences"] += 1
            if d["first"] is None:
                d["first"] = f"cycle {k}: C (u, mode, faults, leaf) {(u, mode, faults, leaf)}, Python {py}"
        sent = run.sent[k] if k < len(run.sent) else []
        d["frames"] = d.get("frames", 0) + n_tx
        if (n_tx, crc) != (len(sent), frames_checksum(sent)):
            d["differences"] += 1
            if d["first"] is None:
                d["first"] = (f"cycle {k}: C sent {n_tx} frames (checksum {crc:#010x}), Python "
                              f"{len(sent)} ({frames_checksum(sent):#010x})")
    for d in out.values():
        d["differences"] += d["cycles"] - d["replayed"] if d["replayed"] < d["cycles"] else 0
    return out


def qemu_measure(out: Path, scheme: str = "rk4", cpus: Sequence[str] = ("m7", "m4"),
                 profiles: Sequence[str] = PROFILES, runs_dir: Optional[Path] = None,
                 layout: str = "compact", host_check: bool = True, runtime_config: Optional[Path] = None,
                 faults: Sequence[str] = (), fault_profile: str = FAULT_PROFILE,
                 timeout: float = 1800) -> dict:
    """Record, replay, measure. The runtime config is ``runtime_config`` as it is (then ``scheme``
    is not used; its runs and work directory are named for the file's stem), else
    configs/runtime.toml with ``[predictor] scheme`` set; the runs are recorded with it and the
    core is generated from it. A run in ``<runs_dir>/<name>/<run>`` (default ``<out>/qemu_<name>/runs``)
    is used again only if it was recorded with the same config text and tree (``recorded_with.json``)."""
    from runtime.config import load_runtime_config

    out = Path(out)
    tree = ROOT / "trees" / "clutch.npz"
    if runtime_config is not None:
        name = Path(runtime_config).stem
        text = Path(runtime_config).read_text()
    else:
        name = scheme
        text = _with_scheme((ROOT / "configs" / "runtime.toml").read_text(), scheme)
    work = out / f"qemu_{name}"
    work.mkdir(parents=True, exist_ok=True)
    rc = work / "runtime.toml"
    rc.write_text(text)
    pred = load_runtime_config(rc).predictor
    runs, run_dirs = [], {}
    specs = run_specs(profiles, faults, fault_profile)
    for spec in specs:
        d = Path(runs_dir or work / "runs") / name / spec.dirname
        if not _recorded_with(d, text, spec, tree):
            if d.exists():
                shutil.rmtree(d)
            record_run(spec.profile, d, rc, tree, faults=spec.faults)
            _stamp_run(d, text, spec, tree)
        runs.append(replay_events(d, spec.name))
        run_dirs[spec.name] = str(d)
    src = generate(work / "gen", tree, runtime_config=rc, layout=layout)
    data_c, counts = write_replay_data(runs, work)
    report: dict = {"runtime_config": str(runtime_config) if runtime_config is not None else None,
                    "scheme": pred.scheme or "rk4", "substeps": pred.substeps, "refine": pred.refine,
                    "layout": layout, "runs": dict(counts), "run_dirs": run_dirs,
                    "recorded_cycles": sum(len(r.cycles["cycle"]) for r in runs), "cpus": {}}
    if host_check:
        host = parse_replay_output(_run([build_replay_host(src, data_c, work)]).stdout)
        report["host_decisions"] = compare_decisions(runs, host)
        report["host_differences"] = sum(d["differences"] for d in report["host_decisions"].values())
    for cpu in cpus:
        img = build_image(src, cpu, work, main=REPLAY_MAIN, extra_sources=[BAREMETAL_MAIN, data_c], defines=(),
                          opt="-O2", name=f"replay_{cpu}", analyse_stack=False, include=[work])
        parsed = parse_replay_output(run_qemu(img.elf, cpu, timeout))
        ins = instructions(parsed)
        per = {}
        index = [run.name for run in runs for _ in run.events]
        for (ev, *_rest), n in zip(parsed["cycles"], ins):
            per.setdefault(index[ev], []).append(n)
        decisions = compare_decisions(runs, parsed)
        report["cpus"][cpu] = {
            "machine": QEMU_MACHINE[cpu], "complete": parsed["complete"], "base_ticks": parsed.get("base"),
            "cal500_instructions": (parsed.get("cal500", 0) - parsed.get("base", 0)) / TICKS_PER_INSTRUCTION,
            "cycles": len(ins), "worst": max(ins) if ins else None, "mean": sum(ins) / len(ins) if ins else None,
            "per_profile": {k: {"cycles": len(v), "worst": max(v), "mean": sum(v) / len(v)} for k, v in per.items()},
            "decisions": decisions, "differences": sum(d["differences"] for d in decisions.values()),
            "limit": LIMITS["instructions_m7" if cpu == "m7" else "instructions_m4"]}
    return report


def _with_scheme(text: str, scheme: str) -> str:
    """The runtime config text with ``[predictor] scheme`` set."""
    lines = text.splitlines()
    out, in_pred, done = [], False, False
    for line in lines:
        stripped = line.strip()
        if stripped.startswith("["):
            if in_pred and not done:
                out.append(f'scheme = "{scheme}"')
                done = True
            in_pred = stripped.split("#")[0].strip() == "[predictor]"
        if in_pred and re.match(r"\s*#?\s*scheme\s*=", line):
            if not done:
                out.append(f'scheme = "{scheme}"')
                done = True
            continue
        out.append(line)
    if in_pred and not done:
        out.append(f'scheme = "{scheme}"')
        done = True
    if not done:
        out += ["", "[predictor]", f'scheme = "{scheme}"']
    return "\n".join(out) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="qempc_mains", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("socketcan", help="build qempc_socketcan")
    b = sub.add_parser("baremetal", help="the Cortex-M4F / M7 images: flash, RAM, stack (JSON)")
    q = sub.add_parser("qemu", help="instructions per cycle under QEMU over recorded lockstep runs (JSON)")
    for p in (s, b, q):
        p.add_argument("--out", type=Path, default=ROOT / "build" / "mains")
        p.add_argument("--layout", choices=("standard", "compact"), default="compact")
    for p in (s, b):
        p.add_argument("--runtime-config", type=Path, default=None)
    g = q.add_mutually_exclusive_group()
    g.add_argument("--scheme", choices=("rk4", "ros4"), default=None,
                   help="configs/runtime.toml with [predictor] scheme set (default: rk4)")
    g.add_argument("--runtime-config", type=Path, default=None,
                   help="the runtime config of the recorded runs and of the core, as it is "
                        "(e.g. configs/runtime-ecu.toml)")
    q.add_argument("--cpu", nargs="+", choices=("m7", "m4"), default=["m7", "m4"])
    q.add_argument("--profiles", nargs="+", default=None, help=f"default: {' '.join(PROFILES)}")
    q.add_argument("--faults", nargs="+", default=[], metavar="SPEC",
                   help="plant faults (as hil run --fault), each one run of --fault-profile")
    q.add_argument("--fault-profile", default=FAULT_PROFILE)
    q.add_argument("--issue-runs", action="store_true",
                   help=f"issue 23's runs: {' '.join(ISSUE_PROFILES)} and {FAULT_PROFILE} with each of "
                        f"{' '.join(ISSUE_FAULTS)} (adds to --profiles / --faults)")
    q.add_argument("--runs", type=Path, default=None, help="recorded runs (<runs>/<scheme or config stem>/<run>)")
    q.add_argument("--timeout", type=float, default=1800, help="seconds per QEMU run")
    args = ap.parse_args(argv)
    args.out = args.out.resolve()   # the compiler runs in the object directory
    args.out.mkdir(parents=True, exist_ok=True)
    if args.cmd == "socketcan":
        src = generate(args.out / "gen_socketcan", runtime_config=args.runtime_config, layout=args.layout)
        print(build_socketcan(src, args.out))
        return 0
    if args.cmd == "baremetal":
        print(json.dumps(baremetal(args.out, args.layout, args.runtime_config), indent=1))
        return 0
    profiles = list(args.profiles or ([] if args.issue_runs else PROFILES))
    faults = list(args.faults)
    if args.issue_runs:
        profiles += [p for p in ISSUE_PROFILES if p not in profiles]
        faults += [f for f in ISSUE_FAULTS if f not in faults]
    print(json.dumps(qemu_measure(args.out, args.scheme or "rk4", args.cpu, profiles, args.runs, args.layout,
                                  runtime_config=args.runtime_config, faults=faults,
                                  fault_profile=args.fault_profile, timeout=args.timeout), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
