"""Tree lookup per state: Python (``TreeArtifact.evaluate``) and the C export side by side; prints JSON.

Any tree artifact (4-D or 5-D, with or without partition ``coordinates``), on two
state sets:

- ``uniform``: ``--states`` points drawn uniformly from the tree's box X (``--seed``);
- ``cycles`` (with ``--cycles``): the x~ the loop gave the controller in one or more
  HIL cycle records (``runtime.cyclelog.controller_state`` of ``cycles.csv``; rows
  with a non-finite entry skipped), in record order.

Per state set:

- ``python_us``: per state the median of ``--repeat`` calls of ``tree.evaluate(x)``
  with x a list of floats, as the runtime passes it (``time_calls`` of
  ``bench/run_all.py``: one ``perf_counter_ns`` pair per call, so the timer's own
  cost is included; ``python_timer_floor_us`` is a no-op function timed the same
  way); p50/p99/max/mean over the states;
- ``c``: the tree exported with ``partition_tools.export_c.export_c`` (what
  ``qempc-partition export-c TREE --out DIR --prefix qempc_tree`` runs), compiled with
  a small harness (``gcc -std=c99 -O2``); per state the C leaf and clamp flag,
  compared with Python's for every state (``leaf_mismatches``, ``clamped_mismatches``
  and the first few ``mismatch_examples``: reported, never dropped), and the time per
  lookup [ns]: the median over ``--c-repeat`` batches of ``--c-batch`` calls timed with
  ``clock_gettime(CLOCK_MONOTONIC)`` (results into a volatile sink);
- ``python_vs_c_p50``: Python p50 [ns] / C p50 [ns].

Both time the same x over and over: warm caches and a trained branch predictor, a
best case for either. Without gcc on PATH the ``c`` section says so and is skipped.

Usage::

    .venv/bin/python bench/tree_lookup.py --tree trees/clutch.npz [--states 2000] [--seed 0]
        [--cycles RUN/cycles.csv ...] [--repeat 21] [--c-repeat 21] [--c-batch 1000] [--c-dir DIR]

Timings depend on the machine and its load (``host.load_average_start/end``).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Optional

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from run_all import pct, ratio, time_calls  # noqa: E402

log = logging.getLogger("bench.tree_lookup")

PREFIX = "qempc_tree"
CFLAGS = ["-std=c99", "-O2", "-Wall", "-Wextra"]
#: how many mismatching states are listed in the JSON (all are counted)
MAX_EXAMPLES = 10

#: reads N states (doubles, N_DIM each) from argv[1]; writes per state (leaf, clamped, ns per lookup)
HARNESS = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "qempc_tree.h"

static volatile int32_t sink;

static int cmp_double(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

static double now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec * 1e9 + (double)ts.tv_nsec;
}

/* median over `repeat` batches of `batch` lookups of x [ns per lookup] */
static double time_state(const double *x, long repeat, long batch, double *buf)
{
    long r, b;
    int c;
    for (b = 0; b < batch; ++b) {
        sink = qempc_tree_lookup(x, &c);
    }
    for (r = 0; r < repeat; ++r) {
        double t0 = now_ns();
        for (b = 0; b < batch; ++b) {
            sink = qempc_tree_lookup(x, &c);
        }
        buf[r] = (now_ns() - t0) / (double)batch;
    }
    qsort(buf, (size_t)repeat, sizeof(double), cmp_double);
    return (repeat % 2) ? buf[repeat / 2] : 0.5 * (buf[repeat / 2 - 1] + buf[repeat / 2]);
}

int main(int argc, char **argv)
{
    long n, repeat, batch, i;
    double *x, *buf;
    FILE *in, *out;
    if (argc != 6) {
        fprintf(stderr, "usage: %s STATES.bin N REPEAT BATCH OUT.bin\n", argv[0]);
        return 2;
    }
    n = atol(argv[2]);
    repeat = atol(argv[3]);
    batch = atol(argv[4]);
    if (n < 1 || repeat < 1 || batch < 1) {
        fprintf(stderr, "N, REPEAT and BATCH must be >= 1\n");
        return 2;
    }
    x = malloc((size_t)n * QEMPC_TREE_N_DIM * sizeof(double));
    buf = malloc((size_t)repeat * sizeof(double));
    in = fopen(argv[1], "rb");
    if (!x || !buf || !in || fread(x, sizeof(double), (size_t)n * QEMPC_TREE_N_DIM, in)
            != (size_t)n * QEMPC_TREE_N_DIM) {
        fprintf(stderr, "cannot read %ld states of %d doubles from %s\n", n, QEMPC_TREE_N_DIM, argv[1]);
        return 1;
    }
    fclose(in);
    out = fopen(argv[5], "wb");
    if (!out) {
        fprintf(stderr, "cannot write %s\n", argv[5]);
        return 1;
    }
    for (i = 0; i < n; ++i) {
        const double *xi = x + i * QEMPC_TREE_N_DIM;
        int c = -1;
        double row[3];
        row[0] = (double)qempc_tree_lookup(xi, &c);
        row[1] = (double)c;
        row[2] = time_state(xi, repeat, batch, buf);
        fwrite(row, sizeof(double), 3, out);
    }
    fclose(out);
    free(x);
    free(buf);
    return 0;
}
"""


def parse_args(argv: Optional[list[str]] = None) -> argparse.Namespace:
    from qempc.cli import HelpFormatter, int_at_least

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=HelpFormatter)
    ap.add_argument("--tree", type=Path, required=True, help="tree artifact (.npz)")
    ap.add_argument("--states", type=int_at_least(0), default=2000, help="states drawn uniformly from X (0: none)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the uniform states")
    ap.add_argument("--cycles", type=Path, nargs="+", default=[], metavar="CSV",
                    help="HIL cycle records (cycles.csv): time the controller states they hold too")
    ap.add_argument("--repeat", type=int_at_least(1), default=21, help="Python calls per state (median)")
    ap.add_argument("--c-repeat", type=int_at_least(1), default=21, help="C batches per state (median)")
    ap.add_argument("--c-batch", type=int_at_least(1), default=1000, help="C calls per batch")
    ap.add_argument("--c-dir", type=Path, default=None,
                    help="keep the exported C, the harness and its files here (not given: a temporary "
                         "directory, removed at the end)")
    return ap.parse_args(argv)


def host_info() -> dict[str, Any]:
    return {"python": platform.python_version(), "platform": platform.platform(),
            "machine": platform.machine(), "cpus": os.cpu_count(), "load_average_start": list(os.getloadavg())}


def tree_info(tree, path: Path) -> dict[str, Any]:
    c = tree.coordinates
    problem = (tree.header.get("problem") or {}).get("problem") or {}
    return {"path": str(path), "n_leaves": int(tree.n_leaves), "n_nodes": int(tree.n_nodes),
            "depth": int(tree.depth), "n_params": int(tree.n_dim), "param_names": list(tree.param_names),
            "param_units": list(tree.param_units), "horizon": int(tree.horizon),
            "coordinates": None if c is None else repr(c),
            "preview": {k: problem.get(k) for k in ("preview", "preview_samples")}}


def uniform_states(tree, n: int, seed: int) -> np.ndarray:
    """n states drawn uniformly from the tree's box X."""
    lo, hi = np.asarray(tree.box_lo, float), np.asarray(tree.box_hi, float)
    return lo + (hi - lo) * np.random.default_rng(seed).random((n, lo.size))


def cycle_states(paths: list[Path], n_dim: int) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """The controller states of the records (rows with a non-finite entry skipped), and per file
    what was read.

    :raises ValueError: a record whose states do not have the tree's dimension.
    :raises runtime.errors.RecordError: a missing or malformed record.
    """
    from runtime.cyclelog import controller_state, load_cycle_record

    parts, files = [], []
    for p in paths:
        x = controller_state(load_cycle_record(p))
        if x.shape[1] != n_dim:
            raise ValueError(f"{p}: the record's controller states are {x.shape[1]}-D, the tree is {n_dim}-D")
        ok = np.all(np.isfinite(x), axis=1)
        parts.append(x[ok])
        files.append({"path": str(p), "rows": int(len(x)), "used": int(ok.sum()),
                      "skipped_non_finite": int((~ok).sum())})
    return (np.concatenate(parts) if parts else np.empty((0, n_dim))), files


def python_lookup(tree, X: np.ndarray, repeat: int) -> dict[str, Any]:
    """Leaves, clamp flags and the per-state time [us] of ``tree.evaluate`` at the rows of X."""
    res = [tree.evaluate([float(v) for v in x]) for x in X]
    us = time_calls(tree.evaluate, X, repeat) * 1e6
    return {"leaf": np.array([r[0] for r in res], dtype=np.int64),
            "clamped": np.array([bool(r[1]) for r in res]), "us": us}


def build_harness(tree, work: Path) -> tuple[Optional[Path], dict[str, Any]]:
    """Export the tree to ``work``, compile it with the harness; (executable or None, report)."""
    from partition_tools.export_c import export_c

    gcc = shutil.which("gcc")
    if gcc is None:
        return None, {"skipped": "gcc not found on PATH: no C lookup timing"}
    h, c = export_c(tree, work, prefix=PREFIX)
    (work / "harness.c").write_text(HARNESS, encoding="ascii")
    exe = work / "harness"
    cmd = [gcc, *CFLAGS, "-o", str(exe), str(work / "harness.c"), str(c)]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=work)
    rep: dict[str, Any] = {"compile": " ".join(cmd), "compiler": _gcc_version(gcc),
                           "header_bytes": h.stat().st_size, "source_bytes": c.stat().st_size,
                           "compiler_warnings": [ln for ln in proc.stderr.splitlines() if "warning" in ln]}
    if proc.returncode != 0:
        rep["error"] = f"gcc exit status {proc.returncode}"
        rep["stderr_tail"] = proc.stderr.strip().splitlines()[-10:]
        return None, rep
    return exe, rep


def _gcc_version(gcc: str) -> str:
    out = subprocess.run([gcc, "--version"], capture_output=True, text=True).stdout
    return out.splitlines()[0] if out else "?"


def c_lookup(exe: Path, X: np.ndarray, repeat: int, batch: int, work: Path, name: str) -> dict[str, Any]:
    """Run the harness on the rows of X: C leaves, clamp flags and ns per lookup (or the error)."""
    src, dst = work / f"{name}-states.bin", work / f"{name}-out.bin"
    np.ascontiguousarray(X, dtype=np.float64).tofile(src)
    cmd = [str(exe), str(src), str(len(X)), str(repeat), str(batch), str(dst)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        return {"error": f"harness exit status {proc.returncode}", "stderr_tail": proc.stderr.strip().splitlines()[-5:]}
    out = np.fromfile(dst, dtype=np.float64).reshape(-1, 3)
    if len(out) != len(X):
        return {"error": f"harness wrote {len(out)} rows for {len(X)} states"}
    return {"leaf": out[:, 0].astype(np.int64), "clamped": out[:, 1] != 0, "ns": out[:, 2]}


def compare(py: dict[str, Any], c: dict[str, Any], X: np.ndarray) -> dict[str, Any]:
    """Leaf and clamp-flag mismatches of C against Python, with the first few states."""
    bad_leaf = py["leaf"] != c["leaf"]
    bad_clamp = py["clamped"] != c["clamped"]
    idx = np.flatnonzero(bad_leaf | bad_clamp)[:MAX_EXAMPLES]
    return {"leaf_mismatches": int(bad_leaf.sum()), "clamped_mismatches": int(bad_clamp.sum()),
            "mismatch_examples": [{"state": int(i), "x": [float(v) for v in X[i]],
                                   "python": [int(py["leaf"][i]), bool(py["clamped"][i])],
                                   "c": [int(c["leaf"][i]), bool(c["clamped"][i])]} for i in idx]}


def state_set(name: str, X: np.ndarray, tree, args: argparse.Namespace, exe: Optional[Path],
              c_note: dict[str, Any], work: Path) -> dict[str, Any]:
    """The report of one state set: Python times, C times and the leaf check, the ratio."""
    log.info("%s: %d states, Python (%d calls each)", name, len(X), args.repeat)
    py = python_lookup(tree, X, args.repeat)
    res: dict[str, Any] = {"states": int(len(X)), "clamped_states": int(py["clamped"].sum()),
                           "leaves_visited": int(np.unique(py["leaf"]).size), "python_us": pct(py["us"])}
    if exe is None:
        res["c"] = c_note
        return res
    log.info("%s: C (%d x %d calls each)", name, args.c_repeat, args.c_batch)
    c = c_lookup(exe, X, args.c_repeat, args.c_batch, work, name)
    if "error" in c:
        res["c"] = c
        return res
    res["c"] = {"ns": pct(c["ns"]), **compare(py, c, X)}
    py_ns, c_ns = res["python_us"]["p50"], res["c"]["ns"]["p50"]
    res["python_vs_c_p50"] = ratio(None if py_ns is None else py_ns * 1e3, c_ns)
    res["python_vs_c_mean"] = ratio(res["python_us"]["mean"] * 1e3, res["c"]["ns"]["mean"])
    return res


def state_sets(tree, args: argparse.Namespace) -> tuple[dict[str, np.ndarray], list[dict[str, Any]]]:
    """The named state sets to time, and the cycle records read."""
    sets: dict[str, np.ndarray] = {}
    if args.states > 0:
        sets["uniform"] = uniform_states(tree, args.states, args.seed)
    files: list[dict[str, Any]] = []
    if args.cycles:
        X, files = cycle_states(args.cycles, tree.n_dim)
        if len(X):
            sets["cycles"] = X
    return sets, files


def run(args: argparse.Namespace, work: Path) -> dict[str, Any]:
    from runtime.tree import TreeArtifact

    doc: dict[str, Any] = {"benchmark": "tree_lookup", "host": host_info(),
                           "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
    t0 = time.perf_counter()
    tree = TreeArtifact.load(args.tree)
    doc["tree"] = tree_info(tree, args.tree)
    sets, files = state_sets(tree, args)
    if args.cycles:
        doc["cycle_records"] = files
    doc["settings"] = {"states": args.states, "seed": args.seed, "repeat": args.repeat,
                       "c_repeat": args.c_repeat, "c_batch": args.c_batch}
    doc["python_timer_floor_us"] = pct(time_calls(lambda x: None, next(iter(sets.values()))[:200],
                                                  args.repeat) * 1e6) if sets else None
    exe, c_note = build_harness(tree, work)
    doc["c_build"] = c_note
    doc["state_sets"] = {name: state_set(name, X, tree, args, exe, c_note, work) for name, X in sets.items()}
    doc["host"]["load_average_end"] = list(os.getloadavg())
    doc["wall_s"] = time.perf_counter() - t0
    return doc


def main(argv: Optional[list[str]] = None) -> int:
    """Print the JSON document; 2 when the tree or a cycle record cannot be used."""
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s", stream=sys.stderr)
    args = parse_args(argv)
    from qempc.errors import QempcError

    with tempfile.TemporaryDirectory(prefix="qempc-bench-c-") as tmp:
        work = args.c_dir or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        try:
            doc = run(args, work)
        except (QempcError, ValueError, OSError) as exc:
            log.error("%s", exc)
            return 2
    print(json.dumps(doc, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
