"""Helpers shared by the runtime tests (a tiny hand-made tree, paths), plus their own checks.

The tiny tree is a relay-like partition of the clutch box X (axis-aligned
splits only): FILL when e > 0.3 mm (HOLD once v > 0.05 m/s), VENT when
e < -0.3 mm (HOLD once v < -0.03 m/s), HOLD in between, and an *infeasible*
leaf for r > 23.5 mm. It carries the problem hash of ``configs/clutch.toml``
so the runtime accepts it; it is good enough to close the loop on the plant
emulator (coarse tracking) for the watchdog and fault tests, which must not
depend on the shipped tree.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from runtime.config import load_problem_config
from runtime.contract import Valve
from runtime.tree import LEAF_INFEASIBLE, LEAF_OK, TreeArtifact

ROOT = Path(__file__).resolve().parents[1]
CLUTCH_TOML = ROOT / "configs" / "clutch.toml"
RUNTIME_TOML = ROOT / "configs" / "runtime.toml"
SHIPPED_TREE = ROOT / "trees" / "clutch.npz"
VENT, HOLD, FILL = int(Valve.VENT), int(Valve.HOLD), int(Valve.FILL)


def tiny_tree(problem_hash: str | None = None, config: Path = CLUTCH_TOML, horizon: int | None = None,
              box=None) -> TreeArtifact:
    """The tiny tree described in the module docstring (``problem_hash`` overrides the real one)."""
    prob = load_problem_config(config)
    n_h = int(prob.problem.get("horizon", 10)) if horizon is None else horizon
    # (kind, payload): ("split", dim, value, left, right) or ("leaf", u, status)
    spec = ("split", 3, 0.0235,
            ("split", 0, -3e-4,
             ("split", 1, -0.03, ("leaf", HOLD, LEAF_OK), ("leaf", VENT, LEAF_OK)),
             ("split", 0, 3e-4,
              ("leaf", HOLD, LEAF_OK),
              ("split", 1, 0.05, ("leaf", FILL, LEAF_OK), ("leaf", HOLD, LEAF_OK)))),
            ("leaf", 0, LEAF_INFEASIBLE))
    split_dim, split_value, left, right = [], [], [], []
    leaves: list[tuple[int, int]] = []

    def emit(node) -> int:
        i = len(split_dim)
        split_dim.append(-1)
        split_value.append(0.0)
        left.append(-1)
        right.append(-1)
        if node[0] == "leaf":
            left[i] = len(leaves)
            leaves.append((node[1], node[2]))
            return i
        _, dim, value, lo, hi = node
        split_dim[i] = dim
        split_value[i] = value
        left[i] = emit(lo)
        right[i] = emit(hi)
        return i

    emit(spec)
    u = np.array([lf[0] for lf in leaves])
    status = np.array([lf[1] for lf in leaves])
    seq = np.repeat(u[:, None], n_h, axis=1)
    lo, hi = (prob.box_lo, prob.box_hi) if box is None else box
    return TreeArtifact.from_arrays(
        split_dim=split_dim, split_value=split_value, left=left, right=right,
        box_lo=lo, box_hi=hi, leaf_u=u, leaf_sequence=seq,
        leaf_eps=np.zeros(len(leaves)), leaf_tolerance=np.full(len(leaves), 1e-3), leaf_status=status,
        param_names=["e", "v", "p_A", "r"], param_units=["m", "m/s", "Pa", "m"],
        levels=list(prob.levels), problem_hash=problem_hash or prob.problem_hash(),
        settings_hash="0" * 64, settings={}, problem={"plant": prob.plant, "problem": prob.problem},
        stats={"note": "tiny hand-made test tree"})


def write_tiny_tree(path: Path, **kwargs) -> Path:
    tiny_tree(**kwargs).save(path)
    return path


def test_tiny_tree_is_a_valid_artifact(tmp_path):
    path = write_tiny_tree(tmp_path / "tiny.npz")
    tree = TreeArtifact.load(path)
    assert tree.n_leaves == 6
    # FILL for a large positive error at rest, VENT for a large negative one, HOLD near zero
    assert tree.leaf_u[tree.evaluate([0.004, 0.0, 3e5, 0.01])[0]] == FILL
    assert tree.leaf_u[tree.evaluate([-0.004, 0.0, 3e5, 0.01])[0]] == VENT
    assert tree.leaf_u[tree.evaluate([0.0, 0.0, 3e5, 0.01])[0]] == HOLD
    assert not tree.leaf_feasible[tree.evaluate([0.0, 0.0, 3e5, 0.024])[0]]
