"""Build the C receive side of the qempc contract (generated code into a build directory).

``python ecu/qempc_build.py [OUTDIR]`` (default ``build/ecu``) generates the cantools C source
and the contract table (:mod:`qempc_gen`), then builds

* ``libqempc_rx.so``: core + harness, for the ctypes binding of the tests;
* ``qempc_harness`` and ``qempc_harness_asan``: the batch driver, plain and under
  ``-fsanitize=address,undefined -fno-sanitize-recover=all``;

and checks the warning gates: gcc ``-std=c99 -Wall -Wextra -Wpedantic -Wconversion
-Werror``, clang ``-Weverything -Werror`` and arm-none-eabi-gcc for Cortex-M4F (each
only if the compiler is installed). The core (``qempc_e2e.c``, ``qempc_rx.c``,
``qempc_contract.c``) is checked with exactly these flags; the cantools-generated
``clutch.c`` too, except ``-Wno-padded`` under clang (cantools' struct layout).
"""
from __future__ import annotations

import shutil
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

import qempc_gen  # noqa: E402

CORE = [HERE / "qempc_e2e.c", HERE / "qempc_rx.c"]
HARNESS = [HERE / "qempc_harness.c"]
MAIN = HERE / "qempc_harness_main.c"
GCC_WARN = ["-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Wconversion", "-Werror"]
CLANG_WARN = ["-std=c99", "-Weverything", "-Werror"]
M4F = ["-mcpu=cortex-m4", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard", "-mthumb"]
M7 = ["-mcpu=cortex-m7", "-mfpu=fpv5-d16", "-mfloat-abi=hard", "-mthumb"]
# exact IEEE double arithmetic as Python's: no fused multiply-add contraction
FP = ["-ffp-contract=off"]
SANITIZE = ["-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-fno-omit-frame-pointer"]
# clang's undefined + integer checks (unsigned wrap, implicit truncation and sign change)
# in trap mode: no sanitizer runtime needed (clang's compiler-rt is not installed here);
# a finding ends the program with SIGILL
SANITIZE_CLANG_TRAP = ["-fsanitize=undefined,integer", "-fsanitize-trap=all"]


@dataclass
class Sources:
    out_dir: Path
    core: list[Path]       # hand-written core + generated contract table
    generated: list[Path]  # cantools output

    def includes(self) -> list[str]:
        return [f"-I{self.out_dir}", f"-I{HERE}"]


def generate(out_dir: Path, use_cli: bool = False) -> Sources:
    out_dir = Path(out_dir)
    cantools_c, table_c = qempc_gen.generate(out_dir, use_cli=use_cli)
    return Sources(out_dir, CORE + [table_c], [cantools_c])


def _run(cmd: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True)


def warning_gates(src: Sources, m7: bool = False, harness: bool = True) -> dict[str, list[str]]:
    """Compile every source with each installed compiler's gate: {compiler: [diagnostics]}
    (an empty list: 0 warnings; a missing compiler is left out). ``m7``: also arm-none-eabi-gcc
    for Cortex-M7 (``arm-none-eabi-gcc-m7``); ``harness``: the test harness too."""
    gates = {"gcc": (["gcc"] + GCC_WARN, []),
             "clang": (["clang"] + CLANG_WARN, ["-Wno-padded"]),
             "arm-none-eabi-gcc": (["arm-none-eabi-gcc"] + GCC_WARN + M4F + ["-Os"], [])}
    if m7:
        gates["arm-none-eabi-gcc-m7"] = (["arm-none-eabi-gcc"] + GCC_WARN + M7 + ["-Os"], [])
    out: dict[str, list[str]] = {}
    for name, (cmd, generated_extra) in gates.items():
        if shutil.which(cmd[0]) is None:
            continue
        diags: list[str] = []
        for path, extra in ([(p, []) for p in src.core + (HARNESS if harness else [])]
                            + [(p, generated_extra) for p in src.generated]):
            obj = src.out_dir / f"{path.stem}.{name}.o"
            res = _run(cmd + extra + FP + src.includes() + ["-c", str(path), "-o", str(obj)])
            text = (res.stdout + res.stderr).strip()
            if res.returncode != 0 or text:
                diags.append(f"{path.name}: {text or 'exit ' + str(res.returncode)}")
        out[name] = diags
    return out


#: the only library functions the core may call (no malloc, printf or other I/O)
def gate_and_build(src: Sources, build: Callable[[Sources], Path], m7: bool = True, gates: bool = True) -> int:
    """The generators' command-line tail: the warning gates (printed per compiler), then ``build``
    (its library's path printed); exit status 1 on a warning."""
    failed = False
    if gates:
        for compiler, diags in warning_gates(src, m7=m7, harness=False).items():
            print(f"{compiler}: {len(diags)} files with diagnostics")
            for d in diags:
                print("  " + d)
            failed |= bool(diags)
    print(build(src))
    return 1 if failed else 0


CORE_LIBC = frozenset({"memset", "memcpy"})


def core_imports(src: Sources) -> set[str]:
    """Undefined symbols of the core objects (gcc) that the core itself does not define:
    must be a subset of :data:`CORE_LIBC`. Needs :func:`warning_gates` to have run."""
    objs = [src.out_dir / f"{p.stem}.gcc.o" for p in src.core + src.generated]
    undefined: set[str] = set()
    defined: set[str] = set()
    for obj in objs:
        for line in _run(["nm", str(obj)]).stdout.splitlines():
            parts = line.split()
            if len(parts) == 2 and parts[0] == "U":
                undefined.add(parts[1])
            elif len(parts) == 3 and parts[1] in "TDRBtdrb":
                defined.add(parts[2])
    return undefined - defined


def build_shared(src: Sources, cc: str = "gcc", defines: tuple[str, ...] = (),
                 name: str = "libqempc_rx.so", opt: str = "-O2", harness: bool = True,
                 libs: tuple[str, ...] = ()) -> Path:
    """The core + harness (``harness``) as a shared library for ctypes (``defines``: e.g.
    QEMPC_CRC8_POLY=0x2F; ``libs``: e.g. ``-lm``)."""
    lib = src.out_dir / name
    cmd = [cc, "-std=c99", opt, "-fPIC", "-shared", *FP, *src.includes(),
           *[f"-D{d}" for d in defines], *map(str, src.core + src.generated + (HARNESS if harness else [])),
           "-o", str(lib), *libs]
    res = _run(cmd)
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}\n{res.stderr}")
    return lib


def build_harness(src: Sources, cc: str = "gcc", sanitize: bool = False,
                  name: str | None = None, clang_trap: bool = False) -> Path:
    """The batch driver executable, optionally under ASan + UBSan (``sanitize``) or, with
    ``clang_trap``, clang's undefined + integer sanitizers in trap mode."""
    if clang_trap:
        cc, flags, default = "clang", SANITIZE_CLANG_TRAP, "qempc_harness_clang_trap"
    else:
        flags = SANITIZE if sanitize else []
        default = "qempc_harness_asan" if sanitize else "qempc_harness"
    exe = src.out_dir / (name or default)
    cmd = [cc, "-std=c99", "-O1", "-g", *FP, *flags, *src.includes(),
           *map(str, src.core + src.generated + HARNESS + [MAIN]), "-o", str(exe)]
    res = _run(cmd)
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}\n{res.stderr}")
    return exe


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="qempc_build", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=HERE.parent / "build" / "ecu", help="build directory")
    src = generate(ap.parse_args(argv).out)
    failed = False
    for compiler, diags in warning_gates(src).items():
        print(f"{compiler}: {len(diags)} files with diagnostics")
        for d in diags:
            print("  " + d)
        failed |= bool(diags)
    print(build_shared(src))
    print(build_harness(src))
    print(build_harness(src, sanitize=True))
    if shutil.which("clang"):
        print(build_harness(src, clang_trap=True))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
