"""partition_tools' structure: one read of a config, one error tree, the builder's state tables."""
from __future__ import annotations

import copy

import numpy as np
import pytest

from qempc.errors import ConfigError as QempcConfigError
from qempc.errors import QempcError

from support import ROOT


def test_a_config_file_is_read_and_its_problem_table_parsed_once(monkeypatch):
    import partition_tools.problem as problem_module
    from partition_tools.problems import load_problem
    from qempc.tomlconf import Table

    reads, tables = [], []
    real_read, real_init = problem_module.read_toml, Table.__init__

    def counting_read(*args, **kwargs):
        reads.append(args[0])
        return real_read(*args, **kwargs)

    def counting_init(self, data, table, *args, **kwargs):
        tables.append(table)
        real_init(self, data, table, *args, **kwargs)

    monkeypatch.setattr(problem_module, "read_toml", counting_read)
    monkeypatch.setattr(Table, "__init__", counting_init)
    for name in ("clutch.toml", "double_integrator.toml"):
        reads.clear()
        tables.clear()
        load_problem(ROOT / "configs" / name)
        assert len(reads) == 1 and tables.count("problem") == 1, (name, reads, tables)


def test_errors_form_one_tree_rooted_in_qempc():
    from partition_tools.errors import (BuildError, PartitionConfigError, ExportError, PartitionToolsError,
                                        SolverError)
    from partition_tools.problems import DOUBLE_INTEGRATOR_CONFIG, problem_from_config

    assert issubclass(PartitionToolsError, QempcError)
    assert issubclass(PartitionConfigError, QempcConfigError) and issubclass(PartitionConfigError, ValueError)
    for cls in (BuildError, ExportError, SolverError):
        assert issubclass(cls, PartitionToolsError)
    cfg = copy.deepcopy(DOUBLE_INTEGRATOR_CONFIG)
    cfg["problem"]["horizon"] = 0
    with pytest.raises(QempcConfigError, match=r"\[problem\] horizon"):
        problem_from_config(cfg)


def test_export_c_raises_the_packages_error():
    from partition_tools.errors import ExportError
    from partition_tools.export_c import generate_c
    from support import random_tree

    with pytest.raises(ExportError, match="not a C identifier"):
        generate_c(random_tree(3), prefix="9lives")


def test_build_state_columns_grow_and_reload():
    from partition_tools.algorithm import Leaf
    from partition_tools.build_state import INTERNAL, LEAF, OPEN, Nodes, PointCache
    from partition_tools.points import GRID_FULL, point_keys

    nodes = Nodes(2, 3, 0)
    root = nodes.add(np.zeros(2, np.int64), np.full(2, GRID_FULL, np.int64), 0, np.zeros(3, np.int8))
    for _ in range(100):  # past the initial capacity
        nodes.add(np.zeros(2, np.int64), np.ones(2, np.int64), 5, np.ones(3, np.int8))
    left, right = nodes.split(root, 1, GRID_FULL // 2, np.full(3, 2, np.int8))
    assert (left, right) == (101, 102) and len(nodes) == 103
    assert nodes["node_kind"][root] == INTERNAL and nodes["node_kind"][left] == OPEN
    assert nodes["node_hi"][left].tolist() == [GRID_FULL, GRID_FULL // 2]
    assert nodes["node_lo"][right].tolist() == [0, GRID_FULL // 2]
    assert nodes["node_depth"][right] == 1 and nodes["node_warm"][right].tolist() == [2, 2, 2]
    nodes.make_leaf(left, Leaf(0, np.array([1, 2, 3], np.int8), 0.5, 1.0))
    assert nodes["node_kind"][left] == LEAF and nodes.leaf_counts() == (1, 1, 0)
    copy_ = Nodes(2, 3, 0)
    copy_.load(nodes.arrays())
    for name, arr in nodes.arrays().items():
        np.testing.assert_array_equal(copy_[name], arr, err_msg=name)
    with pytest.raises(KeyError):
        nodes.append(node_lo=np.zeros(2))

    cache = PointCache(2, 3)
    G = np.array([[0, 1], [2, 3]], dtype=np.int64)
    keys = point_keys(G)
    cache.add(keys, G, np.array([1.0, 2.0]), np.ones((2, 3), np.int8), np.array([True, False]))
    assert keys[1] in cache and cache.rows(keys[::-1]).tolist() == [1, 0]
    again = PointCache(2, 3)
    again.load(cache.arrays())
    assert again.rows(keys).tolist() == [0, 1] and again["cache_F"].tolist() == [True, False]


def test_worker_tasks_return_named_results():
    from partition_tools.build_config import BuildConfig
    from partition_tools.workers import BoxItem, BoxResult, box_task, solve_task

    cfg = BuildConfig.from_toml(ROOT / "configs" / "double_integrator.toml")
    ref = (cfg.problem_hash, cfg.problem_tables)
    X = np.array([[0.1, 0.0], [0.12, 0.01], [0.11, -0.01]])
    sol = solve_task(ref, X, None)
    assert sol.feasible.all() and sol.V.shape == (3,) and sol.U.shape == (3, 7)
    item = BoxItem(X, sol.V, sol.U, None, 10.0, False, False)
    (res,) = box_task(ref, [item])
    assert isinstance(res, BoxResult) and res.how in ("procedure2", "screen")
    assert res.feasible and np.all(res.J - sol.V <= 10.0) and res.cand is None
