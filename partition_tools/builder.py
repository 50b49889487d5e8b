"""The partition builder: Algorithm 1 over many boxes, in parallel, checkpointed.

Work is done in *waves*: the open boxes with the lowest ids (at most
``wave_size``) are taken together; the main process computes their point sets
V_0, looks every point up in its V* cache (keyed by the bytes of the point's
grid coordinates, so a vertex shared by neighbouring boxes is solved once),
sends the new points in chunks to the executor, then sends the boxes whose
points are all feasible to Procedure 2, and finally takes the decisions of
:mod:`partition_tools.algorithm` in box-id order, numbering new nodes as it
goes. Nothing a worker returns depends on which worker ran it or on the
chunking (the exact solvers are deterministic, warm starts only change their
speed), so the tree is bit-identical for any number of workers, any
``wave_size`` and after ``--resume``.

Executors: anything with the ``concurrent.futures.Executor`` interface.
Default: a ``ProcessPoolExecutor`` with ``workers`` processes (all cores);
``workers=1``: in-process. For a cluster pass a dask.distributed executor::

    from dask.distributed import Client
    client = Client("tcp://scheduler:8786")
    tree = build(config, executor=client.get_executor())

(the workers need this package installed; the tasks of
:mod:`partition_tools.workers` receive the raw config, so each worker builds
and caches its own Problem). The default pool uses the ``forkserver`` start
method: a script that calls :func:`build` needs the usual
``if __name__ == "__main__":`` guard.

The other pieces: :mod:`partition_tools.build_config` (the config),
:mod:`partition_tools.build_state` (nodes and point cache),
:mod:`partition_tools.checkpoint` (``checkpoint=...``, default ``OUT.ckpt.npz``,
written atomically at wave boundaries, at most every ``checkpoint_interval``
seconds and when the build stops early; ``resume=True`` continues from it).
"""
from __future__ import annotations

import concurrent.futures as cf
import logging
import math
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from runtime.tree import LEAF_OK, TreeArtifact, no_move_value

from .algorithm import (BOUNDARY, BoxState, Decision, Leaf, at_tolerance_limit, common_optimum,
                        decide_boundary, decide_points, decide_procedure2, decide_screened_out, tolerance)
from .build_config import BuildConfig
from .build_state import LEAF as _LEAF
from .build_state import Nodes, PointCache
from .checkpoint import default_checkpoint, read_checkpoint, write_checkpoint
from .errors import BuildError, PartitionConfigError
from .points import GRID_FULL, grid_points, point_keys
from .refit import refit_focus_leaves
from .space import PartitionSpace
from .workers import BoxItem, box_task, make_executor, solve_task

if TYPE_CHECKING:
    from tqdm import tqdm

log = logging.getLogger(__name__)

__all__ = ["Builder", "build", "default_checkpoint", "BuildConfig"]


class _Box(NamedTuple):
    """An open box of the current wave: node id, grid points of V_0 and their cache keys."""

    node: int
    G: np.ndarray
    keys: list[bytes]


class _Decided(NamedTuple):
    """A box of the wave with its state and decision (None: waiting for Procedure 2)."""

    node: int
    state: BoxState
    decision: Decision | None


class Builder:
    """Builds the partition of one :class:`BuildConfig` (see the module docstring).

    Parameters: ``executor`` (any ``concurrent.futures.Executor``; not shut
    down by the builder), ``workers`` (for the default executor; None = all
    cores, 1 = in-process), ``wave_size`` (boxes per wave), ``chunk_points``
    (points per solver task), ``checkpoint`` (path or None), ``checkpoint_interval``
    (seconds between checkpoints, 0 = every wave), ``progress`` (tqdm bar on stderr).

    :raises PartitionConfigError: if the config's problem or settings are invalid.
    :raises BuildError: for ``workers`` < 1, ``wave_size`` or ``chunk_points`` < 1.
    """

    def __init__(self, config: BuildConfig, *, executor: cf.Executor | None = None,
                 workers: int | None = None, wave_size: int = 1024, chunk_points: int = 48,
                 checkpoint: str | os.PathLike | None = None, checkpoint_interval: float = 60.0,
                 progress: bool = True) -> None:
        self.config = config
        self.problem = p = config.make_problem()
        self.n = p.n_params
        self.N = p.horizon
        self.levels = [int(v) for v in p.levels.tolist()]
        self.no_move = no_move_value(self.levels)
        self.settings = config.make_settings(self.n)
        self._focus = self._focus_test(p, self.settings)
        self.box_lo = np.asarray(p.box_lo, dtype=np.float64)
        self.box_hi = np.asarray(p.box_hi, dtype=np.float64)
        self.space = PartitionSpace.of_problem(p, self.settings)
        self.grid = self.space.grid
        self.ref = (config.problem_hash, config.problem_tables)
        if workers is not None and workers < 1:
            raise BuildError(f"workers must be >= 1, got {workers}")
        if wave_size < 1 or chunk_points < 1:
            raise BuildError("wave_size and chunk_points must be >= 1")
        self.workers = workers
        self._executor = executor
        self.wave_size = int(wave_size)
        self.chunk_points = int(chunk_points)
        self.checkpoint = Path(checkpoint) if checkpoint is not None else None
        self.checkpoint_interval = float(checkpoint_interval)
        self.progress = progress
        self._init_state()

    # ------------------------------------------------------------------ state
    def _init_state(self) -> None:
        n, N = self.n, self.N
        self.nodes = Nodes(n, N, self.no_move)
        self.cache = PointCache(n, N)
        self.open: list[int] = []
        self._inflight = 0
        self.waves = 0
        self.elapsed_before = 0.0
        self.stats: dict[str, Any] = {
            "boxes_explored": 0, "points_solved": 0, "solver_nodes": 0, "procedure2_shortcuts": 0,
            "procedure2_nodes": 0, "time_points_s": 0.0, "time_procedure2_s": 0.0, "sessions": 0}
        root = self.nodes.add(np.zeros(n, np.int64), np.full(n, GRID_FULL, np.int64), 0,
                              np.full(N, self.no_move, np.int8))
        self.open.append(root)

    # ------------------------------------------------------------------ one wave
    def _wave(self, ex: cf.Executor, n_workers: int, bar: Any) -> None:
        """Take the next open boxes, solve their new points, decide them, apply the decisions."""
        ids = self.open[: self.wave_size]
        del self.open[: len(ids)]
        self._inflight = len(ids)
        boxes = [self._box(b) for b in ids]
        t0 = time.perf_counter()
        self._solve_new_points(ex, n_workers, bar, boxes)
        self.stats["time_points_s"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        decided = self._decide(ex, n_workers, bar, boxes)
        self.stats["time_procedure2_s"] += time.perf_counter() - t0
        for d in decided:  # in box-id order
            self._apply(d.node, d.state, d.decision)
        self.stats["boxes_explored"] += len(ids)
        self._inflight = 0
        self.waves += 1
        if bar is not None:
            bar.total = self.stats["boxes_explored"] + len(self.open)
            bar.update(len(ids))
            bar.set_postfix_str(self._postfix(), refresh=True)
        log.info("wave %d: %d boxes, %d open, %d leaves, %d points", self.waves, len(ids),
                 len(self.open), self.nodes.leaf_counts()[0], len(self.cache))

    def _box(self, b: int) -> _Box:
        G = grid_points(self.nodes["node_lo"][b], self.nodes["node_hi"][b], self.settings.scales)
        return _Box(b, G, point_keys(G))

    def _solve_new_points(self, ex: cf.Executor, n_workers: int, bar: Any, boxes: list[_Box]) -> None:
        """Exact solutions at the points of the wave that are not cached yet (step 3)."""
        need: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
        warm_all = self.nodes["node_warm"]
        for box in boxes:
            for k, row in zip(box.keys, box.G):
                if k not in self.cache and k not in need:
                    need[k] = (row, warm_all[box.node])
        if not need:
            return
        keys = list(need)
        G = np.array([need[k][0] for k in keys], dtype=np.int64)
        W = np.array([need[k][1] for k in keys], dtype=np.int8)
        X = self.space.problem_points(self.grid.to_physical(G))
        P = len(keys)
        chunk = max(1, min(self.chunk_points, math.ceil(P / (4 * n_workers))))
        futs = [ex.submit(solve_task, self.ref, X[i:i + chunk], W[i:i + chunk]) for i in range(0, P, chunk)]
        results = []
        done = 0
        for f in futs:
            r = f.result()
            results.append(r)
            done += len(r.V)
            self.stats["solver_nodes"] += int(np.sum(r.nodes))
            if bar is not None:
                bar.set_postfix_str(self._postfix(f"points {done}/{P}"), refresh=False)
        self.cache.add(keys, G, np.concatenate([r.V for r in results]),
                       np.concatenate([r.U for r in results]), np.concatenate([r.feasible for r in results]))
        self.stats["points_solved"] += P

    def _decide(self, ex: cf.Executor, n_workers: int, bar: Any, boxes: list[_Box]) -> list[_Decided]:
        """Steps 4-7 for every box of the wave (Procedure 2 on the executor)."""
        s = self.settings
        cV, cU, cF = self.cache["cache_V"], self.cache["cache_U"], self.cache["cache_F"]
        decided: list[_Decided] = []
        items: list[BoxItem] = []
        owners: list[int] = []
        for box in boxes:
            idx = self.cache.rows(box.keys)
            st = BoxState(ilo=self.nodes["node_lo"][box.node].copy(), ihi=self.nodes["node_hi"][box.node].copy(),
                          depth=int(self.nodes["node_depth"][box.node]), G=box.G, V=cV[idx].copy(),
                          U=cU[idx].copy(), feasible=cF[idx].copy(), no_move=self.no_move,
                          focus=self._in_focus(box.node))
            dec = decide_points(st, s)
            if dec is None or dec == BOUNDARY:
                finish = decide_procedure2 if dec is None else decide_boundary
                f = st.feasible
                K = common_optimum(st.U[f], f[f])
                if K is not None:  # exact solution of (13) without search (see algorithm)
                    st.K, st.p2_feasible, st.J = K, True, st.V[f].copy()
                    self.stats["procedure2_shortcuts"] += 1
                    dec = finish(st, s)
                else:
                    items.append(self._box_item(box, st, boundary=dec == BOUNDARY))
                    owners.append(len(decided))
            decided.append(_Decided(box.node, st, dec))
        if items:
            self._procedure2(ex, n_workers, bar, items, owners, decided)
        return decided

    def _cached_solutions(self, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(V, U, feasible) at points of V_0 (partition coordinates, on the build's grid) from the
        point cache."""
        rows = self.cache.rows(point_keys(self.grid.to_grid(Z)))
        return self.cache["cache_V"][rows], self.cache["cache_U"][rows], self.cache["cache_F"][rows]

    @staticmethod
    def _focus_test(problem, settings):
        """The region test named by ``[builder] focus`` (None without a focus)."""
        if settings.focus is None:
            return None
        if settings.focus not in problem.regions:
            known = ", ".join(sorted(problem.regions)) or "none"
            raise PartitionConfigError(f"[builder] focus: problem {problem.name!r} has no region "
                              f"{settings.focus!r} (regions: {known})")
        return problem.regions[settings.focus]

    def _in_focus(self, node: int) -> bool:
        """Whether the box of ``node`` meets the focus region (``[builder] focus``)."""
        if self._focus is None:
            return False
        lo, hi = self.space.problem_box(self.grid.to_physical(self.nodes["node_lo"][node]),
                                        self.grid.to_physical(self.nodes["node_hi"][node]))
        return bool(self._focus(lo, hi, self.settings.focus_width))

    def _box_item(self, box: _Box, st: BoxState, boundary: bool = False) -> BoxItem:
        """The box's Procedure 2 work; a boundary box (a leaf either way) on its feasible points."""
        s = self.settings
        warm = self.nodes["node_warm"][box.node]
        warm = warm if np.all(np.isin(warm, self.levels)) else None
        f = st.feasible if boundary else slice(None)
        X = self.space.problem_points(self.grid.to_physical(box.G[f]))
        splittable = not boundary and not at_tolerance_limit(st, s)
        return BoxItem(X, st.V[f], st.U[f], warm, tolerance(st.V[f], s), splittable,
                       s.split_rule != "longest", boundary)

    def _procedure2(self, ex: cf.Executor, n_workers: int, bar: Any, items: list[BoxItem],
                    owners: list[int], decided: list[_Decided]) -> None:
        """Run :func:`box_task` on the items and complete the decisions of their boxes."""
        s = self.settings
        nb = len(items)
        chunk = max(1, min(4, math.ceil(nb / (4 * n_workers))))
        futs = [ex.submit(box_task, self.ref, items[i:i + chunk]) for i in range(0, nb, chunk)]
        res = []
        for f in futs:
            res.extend(f.result())
            if bar is not None:
                bar.set_postfix_str(self._postfix(f"procedure2 {len(res)}/{nb}"), refresh=False)
        for pos, item, r in zip(owners, items, res):
            b, st, _ = decided[pos]
            st.cand, st.cand_J, st.cand_F = r.cand, r.cand_J, r.cand_F
            self.stats["procedure2_nodes"] += r.nodes
            self.stats["boxes_" + r.how] = self.stats.get("boxes_" + r.how, 0) + 1
            if r.how == "screened_out":
                decided[pos] = _Decided(b, st, decide_screened_out(st, s))
            else:
                st.K, st.p2_feasible, st.J = r.K, r.feasible, r.J
                finish = decide_boundary if item.boundary else decide_procedure2
                decided[pos] = _Decided(b, st, finish(st, s))

    def _postfix(self, extra: str = "") -> str:
        _, feas, infeas = self.nodes.leaf_counts()
        txt = (f"open {len(self.open) + self._inflight} feasible {feas} infeasible {infeas} "
               f"points {len(self.cache)}")
        return txt + (f" | {extra}" if extra else "")

    def _apply(self, b: int, st: BoxState, dec: Decision) -> None:
        """Record a leaf, or split the box (possibly over several levels) and open the new boxes."""
        if isinstance(dec, Leaf):
            self.nodes.make_leaf(b, dec)
            return
        if st.p2_feasible and st.K is not None:
            warm = np.asarray(st.K, dtype=np.int8)
        elif st.feasible[0]:
            warm = np.asarray(st.U[0], dtype=np.int8)
        else:
            warm = self.nodes["node_warm"][b].copy()
        queue = [(b, dec)]
        while queue:  # breadth first through the (multi-level) split
            nid, sn = queue.pop(0)
            lo, hi = self.nodes["node_lo"][nid], self.nodes["node_hi"][nid]
            d, v = sn.dim, sn.value
            if not lo[d] < v < hi[d]:
                raise BuildError(f"internal error: split {d}@{v} outside box [{lo[d]}, {hi[d]}]")
            for cid, sub in zip(self.nodes.split(nid, d, v, warm), (sn.left, sn.right)):
                if sub is None:
                    self.open.append(cid)
                else:
                    queue.append((cid, sub))

    # ------------------------------------------------------------------ checkpoints
    def save_checkpoint(self, path: str | os.PathLike, elapsed: float) -> None:
        """Write the state of the build to ``path`` (see :mod:`partition_tools.checkpoint`)."""
        header = {"problem_hash": self.config.problem_hash, "settings_hash": self.config.settings_hash,
                  "waves": self.waves, "elapsed_s": elapsed, "stats": self.stats, "open": len(self.open)}
        write_checkpoint(path, header, {**self.nodes.arrays(), **self.cache.arrays(),
                                        "open": np.asarray(self.open, dtype=np.int64)})
        log.info("checkpoint %s: wave %d, %d nodes, %d points", path, self.waves, len(self.nodes),
                 len(self.cache))

    def load_checkpoint(self, path: str | os.PathLike) -> None:
        """Continue from the state in ``path``.

        :raises BuildError: (``cannot resume: ...``) if the checkpoint is missing,
            corrupt or belongs to another problem or settings.
        """
        hdr, data = read_checkpoint(path, self.config.problem_hash, self.config.settings_hash)
        try:
            self.nodes.load(data)
            self.cache.load(data)
        except (KeyError, ValueError) as exc:
            raise BuildError(f"cannot resume: {path}: bad checkpoint arrays ({exc})") from exc
        self.open = [int(v) for v in data["open"].tolist()]
        self.waves = int(hdr["waves"])
        self.elapsed_before = float(hdr["elapsed_s"])
        self.stats.update(hdr["stats"])
        log.info("resumed from %s: wave %d, %d open boxes, %d points cached", path, self.waves,
                 len(self.open), len(self.cache))

    # ------------------------------------------------------------------ run
    def _progress_bar(self) -> "tqdm | None":
        """A tqdm bar on stderr, or None without ``progress``."""
        if not self.progress:
            return None
        from tqdm import tqdm

        return tqdm(total=self.stats["boxes_explored"] + len(self.open), initial=self.stats["boxes_explored"],
                    unit="box", desc="boxes explored", dynamic_ncols=True, smoothing=0.1, mininterval=1.0)

    def run(self, *, resume: bool = False, max_waves: int | None = None) -> TreeArtifact | None:
        """Build (or continue) the partition. Returns the tree, or None when stopped
        after ``max_waves`` waves of this session (a checkpoint is then written).

        :raises BuildError: if ``resume`` has no (valid) checkpoint to continue
            from or a worker process died.
        """
        if resume:
            if self.checkpoint is None:
                raise BuildError("resume needs a checkpoint path")
            if not self.checkpoint.exists():
                raise BuildError(f"cannot resume: no checkpoint {self.checkpoint}")
            self.load_checkpoint(self.checkpoint)
        self.stats["sessions"] = int(self.stats.get("sessions", 0)) + 1
        t_start = last_ckpt = time.perf_counter()
        ex, owned, n_workers = make_executor(self.ref, self._executor, self.workers)
        bar = self._progress_bar()
        session_waves = 0
        try:
            while self.open:
                if max_waves is not None and session_waves >= max_waves:
                    if self.checkpoint is not None:
                        self.save_checkpoint(self.checkpoint, self.elapsed_before + time.perf_counter() - t_start)
                    return None
                try:
                    self._wave(ex, n_workers, bar)
                except cf.BrokenExecutor as exc:
                    where = f"; continue with resume from {self.checkpoint}" if self.checkpoint else ""
                    raise BuildError(f"a worker process died ({exc}){where}") from exc
                session_waves += 1
                now = time.perf_counter()
                if self.checkpoint is not None and self.open and now - last_ckpt >= self.checkpoint_interval:
                    self.save_checkpoint(self.checkpoint, self.elapsed_before + now - t_start)
                    last_ckpt = now
        finally:
            if bar is not None:
                bar.close()
            if owned:
                ex.shutdown(wait=True, cancel_futures=True)
        tree = self.to_tree(self.elapsed_before + time.perf_counter() - t_start, n_workers)
        if self.settings.leaf_fit == "focus":
            tree, _ = refit_focus_leaves(tree, self.config, self._focus, self.settings.focus_width,
                                         solved=self._cached_solutions)
        return tree

    # ------------------------------------------------------------------ result
    def to_tree(self, build_time_s: float, n_workers: int) -> TreeArtifact:
        """Assemble the finished partition as a :class:`TreeArtifact`.

        :raises BuildError: while boxes are still open.
        """
        if self.open:
            raise BuildError(f"{len(self.open)} boxes are still open")
        nodes = self.nodes
        kind = nodes["node_kind"]
        m = kind.shape[0]
        is_leaf = kind == _LEAF
        leaf_nodes = np.flatnonzero(is_leaf)
        leaf_index = np.full(m, -1, dtype=np.int64)
        leaf_index[leaf_nodes] = np.arange(leaf_nodes.size)
        dims = nodes["node_dim"].astype(np.int64)
        vals = np.zeros(m)
        internal = np.flatnonzero(~is_leaf)
        vals[internal] = self.grid.dims_to_physical(nodes["node_val"][internal], dims[internal])
        seq = nodes["leaf_seq"][leaf_nodes]
        status = nodes["leaf_status"][leaf_nodes]
        p = self.problem
        stats = dict(self.stats)
        stats.update(build_time_s=round(build_time_s, 3), waves=self.waves, workers=n_workers,
                     nodes=int(m), regions=int(leaf_nodes.size),
                     regions_ok=int(np.count_nonzero(status == LEAF_OK)),
                     problem_definition_hash=p.hash())
        return TreeArtifact.from_arrays(
            split_dim=np.where(is_leaf, -1, dims), split_value=vals,
            left=np.where(is_leaf, leaf_index, nodes["node_left"]),
            right=np.where(is_leaf, -1, nodes["node_right"]),
            box_lo=self.box_lo, box_hi=self.box_hi, leaf_u=seq[:, 0], leaf_sequence=seq,
            leaf_eps=nodes["leaf_eps"][leaf_nodes], leaf_tolerance=nodes["leaf_tol"][leaf_nodes],
            leaf_status=status, param_names=list(p.param_names), param_units=list(p.param_units),
            levels=self.levels, problem_hash=self.config.problem_hash,
            settings_hash=self.config.settings_hash, settings=self.settings.tables(),
            problem=self.config.problem_tables, stats=stats, coordinates=self.space.coordinates)


def build(config: BuildConfig | Mapping[str, Any] | str | os.PathLike, *, out: str | os.PathLike | None = None,
          resume: bool = False, checkpoint: str | os.PathLike | None = None, **options: Any) -> TreeArtifact:
    """Build the partition of a config (path, mapping or :class:`BuildConfig`).

    ``out``: write the artifact there (and checkpoints to ``OUT.ckpt.npz`` unless
    ``checkpoint`` is given; the checkpoint is removed after success).
    ``options``: see :class:`Builder` (executor, workers, wave_size, ...).

    :raises PartitionConfigError: if the config (file or mapping) is missing or invalid.
    :raises BuildError: for bad options, a checkpoint that cannot be resumed or a
        worker process that died.
    :raises OSError: if the artifact cannot be written to ``out``.
    """
    if isinstance(config, (str, os.PathLike)):
        config = BuildConfig.from_toml(config)
    elif not isinstance(config, BuildConfig):
        config = BuildConfig.from_mapping(config)
    if checkpoint is None and out is not None:
        checkpoint = default_checkpoint(out)
    builder = Builder(config, checkpoint=checkpoint, **options)
    tree = builder.run(resume=resume)
    assert tree is not None
    if out is not None:
        tree.save(out)
        if checkpoint is not None and Path(checkpoint).exists():
            Path(checkpoint).unlink()
    return tree
