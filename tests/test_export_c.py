"""partition_tools.export_c: the generated C lookup returns the same leaves as Python."""
from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pytest

from partition_tools.errors import ExportError
from partition_tools.export_c import export_c, generate_c

from runtime.tree import LEAF_BOUNDARY
from support import offset_map, preview_problem, random_tree, tiny_preview_tree

HARNESS = r"""
#include <stdio.h>
#include <stdlib.h>
#include "qempc_tree.h"

int main(void)
{
    double x[QEMPC_TREE_N_DIM];
    char buf[64];
    for (;;) {
        int k, clamped = -1;
        for (k = 0; k < QEMPC_TREE_N_DIM; ++k) {
            if (scanf("%63s", buf) != 1) return 0;
            x[k] = strtod(buf, NULL);   /* hex floats: bit exact */
        }
        {
            int32_t leaf = qempc_tree_lookup(x, &clamped);
            printf("%ld %d %d %d %d\n", (long)leaf, clamped, (int)qempc_tree_u(leaf), qempc_tree_feasible(leaf),
                   qempc_tree_boundary(leaf));
        }
    }
}
"""

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")


def _compile(tree, tmp_path, layout="standard", patch=None):
    h, c = export_c(tree, tmp_path / "gen", layout=layout)
    if patch is not None:
        c.write_text(patch(c.read_text()))
    (tmp_path / "main.c").write_text(HARNESS)
    exe = tmp_path / "lookup"
    subprocess.run(["gcc", "-std=c99", "-O2", "-Wall", "-Wextra", "-pedantic", "-Werror",
                    "-I", str(h.parent), str(c), str(tmp_path / "main.c"), "-o", str(exe)],
                   check=True, capture_output=True, text=True)
    return exe


def _run(exe, X):
    stdin = "\n".join(" ".join(float(v).hex() for v in row) for row in X) + "\n"
    out = subprocess.run([str(exe)], input=stdin, check=True, capture_output=True, text=True).stdout
    return np.array([[int(t) for t in line.split()] for line in out.splitlines()])


def _on_split_planes(tree, X):
    """Rows of X moved exactly onto split planes (in z) and one ulp to either side."""
    internal = np.flatnonzero(tree.split_dim >= 0)
    c = tree.coordinates
    for k, i in enumerate(internal[:200]):
        d = tree.split_dim[i]
        for j, v in enumerate((tree.split_value[i], np.nextafter(tree.split_value[i], np.inf),
                               np.nextafter(tree.split_value[i], -np.inf))):
            row = X[3 * k + j]
            if c is not None and d == c.axis:  # z_k = v: x_k = v + g(s), then nudged by ulps
                v = v + c.offset(c.argument(row))
                for _ in range(j):
                    v = np.nextafter(v, np.inf if j == 1 else -np.inf)
            row[d] = v
    return X


@pytest.mark.parametrize("layout", ["standard", "compact"])
@pytest.mark.parametrize("mapped", [False, True], ids=["x", "coordinates"])
def test_c_lookup_matches_python(tmp_path, mapped, layout):

    tree = random_tree(21, n_leaves=300, coordinates=offset_map(21) if mapped else None)
    exe = _compile(tree, tmp_path, layout)
    rng = np.random.default_rng(22)
    span = tree.box_hi - tree.box_lo
    X = tree.box_lo - 0.1 * span + rng.random((3000, 3)) * 1.2 * span  # some outside X
    X = _on_split_planes(tree, X)
    res = _run(exe, X)
    expect = np.array([tree.evaluate(x) for x in X], dtype=object)
    np.testing.assert_array_equal(res[:, 0], tree.evaluate_many(X))
    np.testing.assert_array_equal(res[:, 0], [e[0] for e in expect])
    np.testing.assert_array_equal(res[:, 1], [int(e[1]) for e in expect])
    np.testing.assert_array_equal(res[:, 2], tree.leaf_u[res[:, 0]])
    np.testing.assert_array_equal(res[:, 3], tree.leaf_feasible[res[:, 0]].astype(int))
    np.testing.assert_array_equal(res[:, 4], (tree.leaf_status[res[:, 0]] == LEAF_BOUNDARY).astype(int))
    assert res[:, 1].any() and not res[:, 1].all() and res[:, 4].any()


@pytest.mark.parametrize("layout", ["standard", "compact"])
def test_c_lookup_of_the_shipped_tree_matches_python(tmp_path, layout):
    """trees/clutch.npz (20 levels, boundary leaves) exported, compiled and looked up in C:
    the same leaf, clamped flag, first move and feasible flag as the Python runtime, at random
    points and exactly on (and one ulp beside) the first 200 splits."""
    from pathlib import Path

    from runtime.tree import TreeArtifact

    tree = TreeArtifact.load(Path(__file__).resolve().parents[1] / "trees" / "clutch.npz")
    assert np.any(tree.leaf_status == LEAF_BOUNDARY)
    exe = _compile(tree, tmp_path, layout)
    rng = np.random.default_rng(25)
    span = tree.box_hi - tree.box_lo
    X = _on_split_planes(tree, tree.box_lo - 0.05 * span + rng.random((4000, 4)) * 1.1 * span)
    res = _run(exe, X)
    leaves = tree.evaluate_many(X)
    np.testing.assert_array_equal(res[:, 0], leaves)
    np.testing.assert_array_equal(res[:, 1], [int(tree.evaluate(x)[1]) for x in X])
    np.testing.assert_array_equal(res[:, 2], tree.leaf_u[leaves])
    np.testing.assert_array_equal(res[:, 3], tree.leaf_feasible[leaves].astype(int))
    np.testing.assert_array_equal(res[:, 4], (tree.leaf_status[leaves] == LEAF_BOUNDARY).astype(int))
    assert res[:, 3].any() and not res[:, 3].all() and res[:, 4].any()


def test_the_compact_layout_is_a_fraction_of_the_flash(tmp_path):
    """The shipped tree: the compact object file is under a quarter of the standard one."""
    from runtime.tree import TreeArtifact
    from support import SHIPPED_TREE

    tree = TreeArtifact.load(SHIPPED_TREE)
    sizes = {}
    for layout in ("standard", "compact"):
        _, c = export_c(tree, tmp_path / layout, layout=layout)
        obj = tmp_path / f"{layout}.o"
        subprocess.run(["gcc", "-std=c99", "-O2", "-c", str(c), "-o", str(obj)], check=True)
        out = subprocess.run(["size", str(obj)], check=True, capture_output=True, text=True).stdout
        sizes[layout] = int(out.splitlines()[1].split()[0])
    assert sizes["compact"] < 0.25 * sizes["standard"] and sizes["compact"] < 128 * 1024


@pytest.mark.parametrize("layout, table", [("standard", "right"), ("compact", "jump")])
def test_a_corrupt_table_gives_minus_two_not_a_loop(tmp_path, layout, table):
    """The root's right child patched to the root itself (a flash bit flip): the descent
    returns -2 (no move, not feasible) for every point that goes right at the root and the
    right leaf elsewhere; it never loops or reads outside the arrays."""
    import re

    tree = random_tree(24, n_leaves=80)

    def corrupt(src: str) -> str:
        return re.sub(rf"(_{table}\[QEMPC_TREE_N_NODES\] = {{\n    )\d+", r"\g<1>0", src, count=1)

    exe = _compile(tree, tmp_path, layout, patch=corrupt)
    X = tree.box_lo + np.random.default_rng(1).random((400, 3)) * (tree.box_hi - tree.box_lo)
    res = subprocess.run([str(exe)], input="\n".join(" ".join(float(v).hex() for v in r) for r in X) + "\n",
                         capture_output=True, text=True, timeout=30, check=True).stdout
    res = np.array([[int(t) for t in line.split()] for line in res.splitlines()])
    right = X[:, tree.split_dim[0]] > tree.split_value[0]
    assert right.any() and (~right).any()
    assert np.all(res[right, 0] == -2) and np.all(res[right, 2] == tree.no_move) and np.all(res[right, 3] == 0)
    np.testing.assert_array_equal(res[~right, 0], tree.evaluate_many(X[~right]))


def test_c_lookup_nan_returns_minus_one(tmp_path):
    tree = random_tree(23)
    exe = _compile(tree, tmp_path)
    res = _run(exe, [[float("nan"), 0.0, 15.0]])
    assert res[0, 0] == -1 and res[0, 2] == tree.no_move and res[0, 3] == 0 and res[0, 4] == 0


def test_generated_header_states_sizes_and_hash():
    tree = random_tree(24, n_leaves=40)
    header, source = generate_c(tree, prefix="ecu_tree")
    assert f"#define ECU_TREE_N_LEAVES {tree.n_leaves}" in header
    assert f"#define ECU_TREE_DEPTH {tree.depth}" in header
    assert tree.problem_hash in header
    assert "ecu_tree_lookup" in source and "malloc" not in source
    with pytest.raises(ExportError, match="identifier"):
        generate_c(tree, prefix="bad-name")


def test_names_cannot_end_the_comment_of_the_generated_header():
    from runtime.coordinates import AxisOffset

    c = AxisOffset(axis=2, weights=[1.0, 0.5, 0.0], t0=0.0, dt=0.5, values=[11.0, 12.0, 13.0], name="dc",
                   unit="Pa", description="x */ int evil = 1; /*")
    header, source = generate_c(random_tree(23, coordinates=c))
    assert "int evil" not in header.split("*/", 1)[1]
    assert "x * / int evil" in header


def test_header_says_what_the_preview_entry_is(problem):
    """A tree with reference preview: the header says x[4] is dr = r_N - r and L, not only its name."""
    header, _ = generate_c(tiny_preview_tree(preview_problem(problem)))
    assert "x[4] = dr = r_N - r" in header and "L = 10 samples of Ts = 0.01 s" in header
    assert "reference preview" not in generate_c(random_tree(seed=1))[0]


#: cppcheck's MISRA C:2012 findings the generated lookup keeps, each a documented deviation
#: (partition_tools.export_c): 2.5 the header's API macros (sizes, hash, status codes) that the
#: application, not the lookup, uses; 8.7 the API functions with external linkage
MISRA_DEVIATIONS = {"misra-c2012-2.5", "misra-c2012-8.7"}
ARM = {"m4f": ["-mcpu=cortex-m4", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard"],
       "m7": ["-mcpu=cortex-m7", "-mfpu=fpv5-d16", "-mfloat-abi=hard"]}


@pytest.mark.slow  # four compilers and cppcheck per layout
@pytest.mark.parametrize("layout", ["standard", "compact"])
def test_the_export_builds_without_warnings_on_every_toolchain_and_keeps_only_misra_deviations(tmp_path, layout):
    """gcc and clang (-Weverything) on the host, arm-none-eabi-gcc for Cortex-M4F and M7, all
    with -Werror; cppcheck's MISRA addon finds nothing beyond the documented deviations. The
    tools come from scripts/install-c-toolchain.sh (CI runs it)."""
    import re

    tools = ("clang", "arm-none-eabi-gcc", "cppcheck")
    missing = [t for t in tools if shutil.which(t) is None]
    if missing:
        pytest.skip(f"needs {', '.join(missing)} (scripts/install-c-toolchain.sh)")
    tree = random_tree(31, n_leaves=120, coordinates=offset_map(31))
    _, c = export_c(tree, tmp_path / "gen", layout=layout)
    flags = ["-std=c99", "-O2", "-Werror", "-c", str(c), "-o", str(tmp_path / "t.o")]
    builds = [["gcc", "-Wall", "-Wextra", "-Wpedantic", "-Wconversion", *flags],
              ["clang", "-Weverything", *flags]]
    builds += [["arm-none-eabi-gcc", "-mthumb", *cpu, "-Wall", "-Wextra", "-Wpedantic", "-Wconversion", *flags]
               for cpu in ARM.values()]
    for cmd in builds:
        r = subprocess.run(cmd, capture_output=True, text=True)
        assert r.returncode == 0 and not r.stderr, (cmd[0], r.stderr)
    r = subprocess.run(["cppcheck", "--addon=misra", "--enable=style,warning,portability", "-q", "--std=c99",
                        str(c)], capture_output=True, text=True, timeout=120)
    found = set(re.findall(r"\[(misra-c2012-[0-9.]+)\]", r.stderr))
    other = [ln for ln in r.stderr.splitlines() if re.search(r": (error|warning|style|portability):", ln)
             and not re.search(r"misra-c2012-(2\.5|8\.7)\]", ln)]
    assert found <= MISRA_DEVIATIONS and not other, other

