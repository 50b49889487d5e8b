"""Export a :class:`~runtime.tree.TreeArtifact` as C99 source for an ECU (``qempc-partition export-c``).

Writes ``<prefix>.h`` and ``<prefix>.c``: flat ``const`` arrays (ROM) and a
lookup function doing exactly the operations of :meth:`TreeArtifact.evaluate`
(clamp into X; for a tree with ``coordinates``, z_k = x_k - g(w . x) with the
formula of :mod:`runtime.coordinates`; then ``z[d] <= split_value`` goes left) in
IEEE double, so it returns the same leaf as Python for every point. Split values,
the box and the curve g are written as C99 hexadecimal floating constants (bit
exact); compile without floating-point contraction (ISO C mode, or
``-ffp-contract=off``), as fused multiply-adds round differently. Needs no libc
beyond ``<stdint.h>``; no dynamic memory, no recursion; the descent is bounded by the
tree's depth and checks every index it follows, so a corrupted table (flash bit flip) gives
``-2``, never a loop or a read outside the arrays.

Two layouts (``layout``), the same lookup result:

``standard``
    the artifact's arrays as they are: per node the split dimension (int8), the split value
    (double), both children; per leaf its first move, status, whole sequence K_0 and eps_0.
``compact``
    for flash-limited ECUs: the distinct split values of each axis in one table
    (``thr_value``/``thr_axis``), per node one code (the index into that table, or
    ``LEAF_CODE``) and one jump (the right child of an internal node, the leaf index of a
    leaf); nodes renumbered in pre-order so that the left child is the next node. Per leaf
    only what the controller needs online: first move and status (no K_0, no eps_0). The
    thresholds are the same doubles, so the leaf is exactly the same.

The generated code builds without a warning with ``-Werror`` on gcc (``-Wall -Wextra
-Wpedantic -Wconversion``), clang (``-Weverything``) and arm-none-eabi-gcc for Cortex-M4F
and M7, and cppcheck's MISRA C:2012 addon reports two rules only, both deviations of a
library component: 2.5 (the header's macros of sizes, hashes and status codes are for the
application, not used by the lookup itself) and 8.7 (the API functions have external
linkage by design). ``tests/test_export_c.py`` checks all of it where the tools are
installed (``scripts/install-c-toolchain.sh``, run by CI).
"""
from __future__ import annotations

import os
import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TypeVar

import numpy as np

from runtime.tree import TreeArtifact

from .errors import ExportError

_IDENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _int_type(max_abs: int, signed: bool) -> str:
    if signed:
        for bits in (8, 16, 32):
            if max_abs < 2 ** (bits - 1):
                return f"int{bits}_t"
    else:
        for bits in (8, 16, 32):
            if max_abs < 2 ** bits:
                return f"uint{bits}_t"
    raise ExportError(f"value {max_abs} too large for a 32-bit C integer")


_T = TypeVar("_T")


def _rows(values: Sequence[_T], per_line: int, fmt: Callable[[_T], str]) -> str:
    items = [fmt(v) for v in values]
    lines = [", ".join(items[i:i + per_line]) for i in range(0, len(items), per_line)]
    return ",\n    ".join(lines) if lines else "0"


#: C type of leaf indices (the lookup's return value)
_LEAF_INDEX_T = "int32_t"


#: the layouts of :func:`generate_c` (module docstring)
LAYOUTS = ("standard", "compact")


def generate_c(tree: TreeArtifact, prefix: str = "qempc_tree", layout: str = "standard") -> tuple[str, str]:
    """(header text, source text) of the tree as C99 in ``layout`` (:data:`LAYOUTS`).

    :raises ExportError: if ``prefix`` is not a C identifier, the layout is unknown or an
        index does not fit a 32-bit C integer.
    """
    if not _IDENT.match(prefix):
        raise ExportError(f"prefix {prefix!r} is not a C identifier")
    if layout not in LAYOUTS:
        raise ExportError(f"layout {layout!r} is not one of {', '.join(LAYOUTS)}")
    if layout == "compact":
        tables = _Compact.of(tree)
        return (_header(tree, prefix, tables.declarations(prefix), layout),
                _source(tree, prefix, tables.definitions(prefix), tables.descent(prefix)))
    # internal nodes use their children, leaf nodes their leaf index in `left`
    ct = _int_type(int(max(tree.left.max(), tree.right.max(), tree.n_nodes)), signed=True)
    return (_header(tree, prefix, _standard_declarations(tree, prefix, ct), layout),
            _source(tree, prefix, _standard_definitions(tree, prefix, ct), _standard_descent(prefix)))


def _comment(text: str) -> str:
    """``text`` safe inside a C ``/* */`` comment (a ``*/`` in a name would end it)."""
    return text.replace("*/", "* /")


def _preview_note(tree: TreeArtifact) -> str:
    """The header line that says what the last entry of x is for a tree with reference preview."""
    table = tree.header.get("problem", {}).get("problem", {})
    mode = table.get("preview", "none")
    if mode == "none":
        return ""
    n, ts = table.get("horizon"), table.get("Ts")
    samples = table.get("preview_samples", n)
    return _comment(f"\n * reference preview {mode!r}: x[{tree.n_dim - 1}] = {tree.param_names[-1]} = r_N - r with "
                    f"r_N = r(t + L Ts), L = {samples} samples of Ts = {ts} s (0 when no preview is "
                    f"usable); the _HORIZON macro is the stored sequence length N = {n}, not L.")


def _header(tree: TreeArtifact, prefix: str, declarations: str, layout: str) -> str:
    """``<prefix>.h``: sizes, hashes, the array declarations and the lookup's prototype."""
    P = prefix.upper()
    m, L, n, N = tree.n_nodes, tree.n_leaves, tree.n_dim, tree.horizon
    lt = _LEAF_INDEX_T
    names = _comment(", ".join(f"{k}={nm} [{u}]"
                               for k, (nm, u) in enumerate(zip(tree.param_names, tree.param_units))))
    c = tree.coordinates
    coords = "" if c is None else _comment(
        f"\n * splits in z = x with z[{c.axis}] = {c.name} [{c.unit}] = {c.description} "
        f"({c.values.size} knots; compile without FP contraction).")
    return f"""/* Generated by partition_tools.export_c from a qempc tree artifact. Do not edit.
 * problem hash  {tree.problem_hash}
 * settings hash {tree.settings_hash}
 * artifact sha256 {tree.checksum}
 * {L} regions, {m} nodes, worst case {tree.depth} comparisons; {layout} layout.
 * x: {names}{coords}{_preview_note(tree)}
 */
#ifndef {P}_H
#define {P}_H

#include <stdint.h>

#define {P}_N_DIM {n}
#define {P}_N_NODES {m}
#define {P}_N_LEAVES {L}
#define {P}_HORIZON {N}
#define {P}_DEPTH {tree.depth}
#define {P}_PROBLEM_HASH "{tree.problem_hash}"
/* Value of leaf_u / leaf_sequence meaning "no move available" (never a level). */
#define {P}_NO_MOVE ((int8_t)({tree.no_move}))

/* Leaf status codes (leaf_status) */
#define {P}_LEAF_OK 0u
#define {P}_LEAF_ABOVE_TOLERANCE 1u
#define {P}_LEAF_INFEASIBLE 2u
#define {P}_LEAF_NO_COMMON 3u
#define {P}_LEAF_BOUNDARY 4u

extern const double {prefix}_box_lo[{P}_N_DIM];
extern const double {prefix}_box_hi[{P}_N_DIM];
extern const int8_t {prefix}_leaf_u[{P}_N_LEAVES];
extern const uint8_t {prefix}_leaf_status[{P}_N_LEAVES];
{declarations}
/* Leaf index of x (length {P}_N_DIM). x is clamped into the box X first;
 * *clamped (if not NULL) is set to 1 when that changed x, else 0.
 * Returns -1 if a coordinate is NaN, -2 if the tables are corrupt (a descent longer than
 * {P}_DEPTH comparisons or an index out of range). At most {P}_DEPTH comparisons. */
{lt} {prefix}_lookup(const double x[{P}_N_DIM], int *clamped);

/* First move u of the leaf ({P}_NO_MOVE for a bad index or no move available). */
int8_t {prefix}_u(int32_t leaf);

/* 1 if the leaf offers a feasible move (status OK, ABOVE_TOLERANCE or BOUNDARY: K_0 feasible at
   the points of its point set where the problem is feasible). */
int {prefix}_feasible(int32_t leaf);

/* 1 if the leaf is a boundary leaf: its move is checked only where the problem is feasible, so
   outside the output constraints treat it like an infeasible leaf (the runtime's recovery). */
int {prefix}_boundary(int32_t leaf);

#endif /* {P}_H */
"""


def _standard_declarations(tree: TreeArtifact, prefix: str, ct: str) -> str:
    P = prefix.upper()
    return f"""extern const int8_t {prefix}_split_dim[{P}_N_NODES];
extern const double {prefix}_split_value[{P}_N_NODES];
extern const {ct} {prefix}_left[{P}_N_NODES];
extern const {ct} {prefix}_right[{P}_N_NODES];
extern const int8_t {prefix}_leaf_sequence[{P}_N_LEAVES][{P}_HORIZON];
extern const float {prefix}_leaf_eps[{P}_N_LEAVES];
"""


def _standard_definitions(tree: TreeArtifact, prefix: str, ct: str) -> str:
    """The node arrays as stored and the whole leaf records (sequence, eps)."""
    P = prefix.upper()
    hx = float.hex
    internal = tree.split_dim >= 0
    dims = tree.split_dim.astype(np.int64)
    vals = np.where(internal, tree.split_value, 0.0)
    seq = tree.leaf_sequence.astype(np.int64)
    eps = np.where(np.isfinite(tree.leaf_eps), tree.leaf_eps, -1.0).astype(np.float32)
    return f"""const int8_t {prefix}_split_dim[{P}_N_NODES] = {{
    {_rows(dims.tolist(), 24, str)}
}};
const double {prefix}_split_value[{P}_N_NODES] = {{
    {_rows(vals.tolist(), 4, hx)}
}};
const {ct} {prefix}_left[{P}_N_NODES] = {{
    {_rows(tree.left.tolist(), 12, str)}
}};
const {ct} {prefix}_right[{P}_N_NODES] = {{
    {_rows(tree.right.tolist(), 12, str)}
}};
const int8_t {prefix}_leaf_sequence[{P}_N_LEAVES][{P}_HORIZON] = {{
    {_rows(["{" + ", ".join(str(v) for v in row) + "}" for row in seq.tolist()], 4, str)}
}};
const float {prefix}_leaf_eps[{P}_N_LEAVES] = {{
    {_rows(eps.tolist(), 6, lambda v: float.hex(float(v)) + "f")}
}};
"""


def _standard_descent(prefix: str) -> str:
    """Descent over the stored arrays: children come after their parent, at most DEPTH levels."""
    P = prefix.upper()
    return f"""static {_LEAF_INDEX_T} {prefix}_descend(const double xc[{P}_N_DIM])
{{
    int32_t i = 0;
    {_LEAF_INDEX_T} result = -2;
    int32_t step = 0;
    int done = 0;
    while ((done == 0) && (step <= {P}_DEPTH)) {{
        const int32_t d = (int32_t){prefix}_split_dim[i];
        if (d < 0) {{
            const int32_t leaf = (int32_t){prefix}_left[i];
            if ((leaf >= 0) && (leaf < {P}_N_LEAVES)) {{
                result = leaf;
            }}
            done = 1;
        }} else if (d >= {P}_N_DIM) {{
            done = 1;
        }} else {{
            const int32_t next = (xc[d] <= {prefix}_split_value[i]) ? (int32_t){prefix}_left[i]
                                                                    : (int32_t){prefix}_right[i];
            if ((next <= i) || (next >= {P}_N_NODES)) {{
                done = 1;
            }} else {{
                i = next;
            }}
        }}
        ++step;
    }}
    return result;
}}
"""


class _Compact:
    """The compact layout of a tree (module docstring): thresholds, codes, jumps in pre-order."""

    def __init__(self, thr_value: np.ndarray, thr_axis: np.ndarray, code: np.ndarray, jump: np.ndarray,
                 code_t: str, jump_t: str) -> None:
        self.thr_value, self.thr_axis, self.code, self.jump = thr_value, thr_axis, code, jump
        self.code_t, self.jump_t = code_t, jump_t

    @classmethod
    def of(cls, tree: TreeArtifact) -> "_Compact":
        """Renumber the nodes in pre-order (left child next) and index the split values per axis."""
        order: list[int] = []
        stack = [0]
        while stack:
            i = stack.pop()
            order.append(i)
            if tree.split_dim[i] >= 0:
                stack.extend((int(tree.right[i]), int(tree.left[i])))
        new = np.empty(tree.n_nodes, dtype=np.int64)
        new[np.array(order)] = np.arange(len(order))
        per_axis = [np.unique(tree.split_value[tree.split_dim == k]) for k in range(tree.n_dim)]
        start = np.concatenate([[0], np.cumsum([a.size for a in per_axis])])
        leaf_code = int(start[-1])
        code = np.empty(tree.n_nodes, dtype=np.int64)
        jump = np.empty(tree.n_nodes, dtype=np.int64)
        for old in order:
            d = int(tree.split_dim[old])
            if d < 0:
                code[new[old]], jump[new[old]] = leaf_code, int(tree.left[old])
            else:
                code[new[old]] = start[d] + int(np.searchsorted(per_axis[d], tree.split_value[old]))
                jump[new[old]] = new[int(tree.right[old])]
        thr_value = np.concatenate(per_axis) if leaf_code else np.zeros(1)
        thr_axis = np.repeat(np.arange(tree.n_dim), [a.size for a in per_axis]) if leaf_code else np.zeros(1, int)
        return cls(thr_value, thr_axis, code, jump, _int_type(leaf_code, signed=False),
                   _int_type(int(max(jump.max(), tree.n_nodes)), signed=False))

    def declarations(self, prefix: str) -> str:
        P = prefix.upper()
        return f"""#define {P}_N_THRESHOLDS {max(self.thr_value.size, 1)}
/* code of a leaf node; an internal node's code indexes thr_value / thr_axis */
#define {P}_LEAF_CODE {int(self.code.max()) if self.code.size else 0}u
extern const double {prefix}_thr_value[{P}_N_THRESHOLDS];
extern const uint8_t {prefix}_thr_axis[{P}_N_THRESHOLDS];
extern const {self.code_t} {prefix}_code[{P}_N_NODES];
extern const {self.jump_t} {prefix}_jump[{P}_N_NODES];
"""

    def definitions(self, prefix: str) -> str:
        P = prefix.upper()
        return f"""const double {prefix}_thr_value[{P}_N_THRESHOLDS] = {{
    {_rows(self.thr_value.tolist(), 4, float.hex)}
}};
const uint8_t {prefix}_thr_axis[{P}_N_THRESHOLDS] = {{
    {_rows(self.thr_axis.tolist(), 24, str)}
}};
const {self.code_t} {prefix}_code[{P}_N_NODES] = {{
    {_rows(self.code.tolist(), 16, str)}
}};
const {self.jump_t} {prefix}_jump[{P}_N_NODES] = {{
    {_rows(self.jump.tolist(), 12, str)}
}};
"""

    @staticmethod
    def descent(prefix: str) -> str:
        """Descent in pre-order: left is the next node, right the jump; at most DEPTH levels."""
        P = prefix.upper()
        return f"""static {_LEAF_INDEX_T} {prefix}_descend(const double xc[{P}_N_DIM])
{{
    uint32_t i = 0u;
    {_LEAF_INDEX_T} result = -2;
    int32_t step = 0;
    int done = 0;
    while ((done == 0) && (step <= {P}_DEPTH)) {{
        const uint32_t code = (uint32_t){prefix}_code[i];
        if (code == {P}_LEAF_CODE) {{
            const uint32_t leaf = (uint32_t){prefix}_jump[i];
            if (leaf < (uint32_t){P}_N_LEAVES) {{
                result = ({_LEAF_INDEX_T})leaf;
            }}
            done = 1;
        }} else if ((code >= (uint32_t){P}_N_THRESHOLDS) || ({prefix}_thr_axis[code] >= (uint8_t){P}_N_DIM)) {{
            done = 1;
        }} else {{
            uint32_t next = (uint32_t){prefix}_jump[i];
            if (xc[{prefix}_thr_axis[code]] <= {prefix}_thr_value[code]) {{
                next = i + 1u;
            }}
            if ((next <= i) || (next >= (uint32_t){P}_N_NODES)) {{
                done = 1;
            }} else {{
                i = next;
            }}
        }}
        ++step;
    }}
    return result;
}}
"""


def _source(tree: TreeArtifact, prefix: str, definitions: str, descent: str) -> str:
    """``<prefix>.c``: the const arrays (split values bit exact) and the lookup functions."""
    P = prefix.upper()
    lt = _LEAF_INDEX_T
    hx = float.hex
    return f"""/* Generated by partition_tools.export_c. Do not edit. See {prefix}.h. */
#include <stddef.h>
#include "{prefix}.h"

const double {prefix}_box_lo[{P}_N_DIM] = {{
    {_rows(tree.box_lo.tolist(), 4, hx)}
}};
const double {prefix}_box_hi[{P}_N_DIM] = {{
    {_rows(tree.box_hi.tolist(), 4, hx)}
}};
const int8_t {prefix}_leaf_u[{P}_N_LEAVES] = {{
    {_rows(tree.leaf_u.tolist(), 24, str)}
}};
const uint8_t {prefix}_leaf_status[{P}_N_LEAVES] = {{
    {_rows(tree.leaf_status.tolist(), 24, str)}
}};
{definitions}
{descent}
{lt} {prefix}_lookup(const double x[{P}_N_DIM], int *clamped)
{{
    double xc[{P}_N_DIM];
    int c = 0;
    int nan = 0;
    {lt} result = -1;
    int k;
    for (k = 0; k < {P}_N_DIM; ++k) {{
        double v = x[k];
        if (!((v >= {prefix}_box_lo[k]) && (v <= {prefix}_box_hi[k]))) {{
            if (v < {prefix}_box_lo[k]) {{
                v = {prefix}_box_lo[k];
            }} else if (v > {prefix}_box_hi[k]) {{
                v = {prefix}_box_hi[k];
            }} else {{
                nan = 1;
            }}
            c = 1;
        }}
        xc[k] = v;
    }}
    if (clamped != NULL) {{
        *clamped = c;
    }}
    if (nan == 0) {{
{_coordinates_c(tree, prefix)}        result = {prefix}_descend(xc);
    }}
    return result;
}}

int8_t {prefix}_u(int32_t leaf)
{{
    int8_t u = {P}_NO_MOVE;
    if ((leaf >= 0) && (leaf < {P}_N_LEAVES)) {{
        u = {prefix}_leaf_u[leaf];
    }}
    return u;
}}

int {prefix}_feasible(int32_t leaf)
{{
    int ok = 0;
    if ((leaf >= 0) && (leaf < {P}_N_LEAVES)) {{
        const uint8_t status = {prefix}_leaf_status[leaf];
        if ((status <= {P}_LEAF_ABOVE_TOLERANCE) || (status == {P}_LEAF_BOUNDARY)) {{
            ok = 1;
        }}
    }}
    return ok;
}}

int {prefix}_boundary(int32_t leaf)
{{
    int yes = 0;
    if ((leaf >= 0) && (leaf < {P}_N_LEAVES)) {{
        if ({prefix}_leaf_status[leaf] == {P}_LEAF_BOUNDARY) {{
            yes = 1;
        }}
    }}
    return yes;
}}
"""


def _coordinates_c(tree: TreeArtifact, prefix: str) -> str:
    """Lookup statements mapping the clamped xc to z in place (runtime.coordinates' formula),
    with the knot values of g at block scope (empty for a tree without ``coordinates``)."""
    c = tree.coordinates
    if c is None:
        return ""
    hx = float.hex
    terms = "".join(f"            s = s + ({hx(float(c.weights[j]))} * xc[{j}]);\n"
                    for j in range(c.n_dim) if c.weights[j] != 0.0)
    last = c.values.size - 2
    return f"""        {{
            static const double curve[{c.values.size}] = {{
                {_rows(c.values.tolist(), 4, float.hex).replace(chr(10) + "    ", chr(10) + "                ")}
            }};
            double s = 0.0;
            double t;
            double f;
            int32_t j;
{terms}            t = (s - {hx(c.t0)}) / {hx(c.dt)};
            if (!(t > 0.0)) {{
                j = 0;
            }} else if (t >= {last}.0) {{
                j = {last};
            }} else {{
                j = (int32_t)t;
            }}
            f = t - (double)j;
            if (f < 0.0) {{
                f = 0.0;
            }} else if (f > 1.0) {{
                f = 1.0;
            }} else {{
                /* f in [0, 1] */
            }}
            xc[{c.axis}] = xc[{c.axis}] - (curve[j] + (f * (curve[j + 1] - curve[j])));
        }}
"""


def export_c(tree: TreeArtifact, out_dir: str | os.PathLike, prefix: str = "qempc_tree",
             layout: str = "standard") -> tuple[Path, Path]:
    """Write ``<out_dir>/<prefix>.h`` and ``.c`` in ``layout``; returns both paths.

    Each file is written to a temporary name and renamed, so a reader never sees half a file.

    :raises ExportError: as :func:`generate_c`.
    :raises OSError: if ``out_dir`` or the files cannot be written.
    """
    header, source = generate_c(tree, prefix, layout)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    h_path = out / f"{prefix}.h"
    c_path = out / f"{prefix}.c"
    for path, text in ((h_path, header), (c_path, source)):
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(text, encoding="ascii")
        os.replace(tmp, path)
    return h_path, c_path
