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

(the workers need this package installed; tasks are module-level functions
receiving the raw config, so each worker builds and caches its own Problem).
The default pool uses the ``forkserver`` start method: a script that calls
:func:`build` needs the usual ``if __name__ == "__main__":`` guard.

Checkpoints (``checkpoint=...``, default ``OUT.ckpt.npz``) are written
atomically at wave boundaries, at most every ``checkpoint_interval`` seconds
(and when the build stops early); a plain ``.npz`` (no pickle) holding the
partition so far and the point cache. ``resume=True`` continues from it.
"""
from __future__ import annotations

import concurrent.futures as cf
import json
import logging
import math
import multiprocessing
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from runtime.errors import ArtifactError
from runtime.tree import (LEAF_ABOVE_TOLERANCE, LEAF_OK, TreeArtifact, atomic_savez, no_move_value,
                          problem_hash, read_npz, settings_hash)

from .algorithm import (BoxState, Leaf, Settings, at_tolerance_limit, candidate_sequences, common_optimum,
                        decide_points, decide_procedure2, decide_screened_out, tolerance)
from .errors import BuildError, ConfigError
from .points import grid_points, grid_to_physical, point_keys, GRID_FULL
from .problem import load_toml

log = logging.getLogger(__name__)

CHECKPOINT_KIND = "qempc-build-checkpoint"
CHECKPOINT_VERSION = 1

_OPEN, _INTERNAL, _LEAF = 0, 1, 2


# --------------------------------------------------------------------------- config
@dataclass(frozen=True)
class BuildConfig:
    """The four raw TOML tables a build depends on."""

    plant: dict
    problem: dict
    tolerance: dict
    builder: dict
    source: str = "<config>"

    @classmethod
    def from_mapping(cls, cfg: Mapping[str, Any], source: str = "<config>") -> "BuildConfig":
        for key in ("plant", "problem", "tolerance", "builder"):
            if key in cfg and not isinstance(cfg[key], Mapping):
                raise ConfigError(f"{source}: [{key}] must be a table")
        if "problem" not in cfg:
            raise ConfigError(f"{source}: missing table [problem]")
        return cls(plant=dict(cfg.get("plant", {})), problem=dict(cfg["problem"]),
                   tolerance=dict(cfg.get("tolerance", {})), builder=dict(cfg.get("builder", {})),
                   source=source)

    @classmethod
    def from_toml(cls, path: str | os.PathLike) -> "BuildConfig":
        return cls.from_mapping(load_toml(path), str(path))

    def replace(self, **tables: Mapping[str, Any]) -> "BuildConfig":
        """A copy with some tables replaced (e.g. a sub-box or a coarser tolerance)."""
        d = {"plant": self.plant, "problem": self.problem, "tolerance": self.tolerance,
             "builder": self.builder}
        d.update({k: dict(v) for k, v in tables.items()})
        return BuildConfig(source=self.source, **d)

    @property
    def problem_tables(self) -> dict:
        return {"plant": dict(self.plant), "problem": dict(self.problem)}

    @property
    def problem_hash(self) -> str:
        return problem_hash(self.plant, self.problem)

    @property
    def settings_hash(self) -> str:
        return settings_hash(self.tolerance, self.builder)

    def make_problem(self):
        from .problem import problem_from_config

        try:
            return problem_from_config(self.problem_tables)
        except ConfigError as exc:
            msg = str(exc)
            raise ConfigError(msg.replace("<config>", self.source)) from None

    def make_settings(self, n_dim: int) -> Settings:
        return Settings.from_tables(self.tolerance, self.builder, n_dim, self.source)


def load_build_config(path: str | os.PathLike) -> BuildConfig:
    """Read a TOML config with [plant], [problem], [tolerance] and [builder] tables."""
    return BuildConfig.from_toml(path)


# --------------------------------------------------------------------------- worker side
_WORKER_PROBLEMS: dict[str, Any] = {}


def _worker_problem(ref: tuple[str, dict]):
    key, tables = ref
    p = _WORKER_PROBLEMS.get(key)
    if p is None:
        from .problem import problem_from_config
        from .solver import warmup

        from .algorithm import _compiled_screen

        p = problem_from_config(tables)
        warmup()
        _compiled_screen()
        _WORKER_PROBLEMS[key] = p
    return p


def _init_worker(ref: tuple[str, dict]) -> None:  # ProcessPoolExecutor initializer
    _worker_problem(ref)


def solve_task(ref: tuple[str, dict], X: np.ndarray, warm: np.ndarray | None):
    """Worker: exact V*, U*, feasibility at the rows of X."""
    from .solver import solve_points

    s = solve_points(_worker_problem(ref), X, warm)
    return s.V, s.U, s.feasible, s.nodes


def box_task(ref: tuple[str, dict], items: list):
    """Worker: steps 6-7 work for a list of boxes whose points are all feasible.

    items: (X, V, U, warm, tol, splittable, want_candidates). The tolerance
    screen (:func:`~partition_tools.algorithm.screen_tolerance`) runs first:

    * splittable box, no sequence within ``tol``: Procedure 2 is skipped
      (``how = "screened_out"``), the box will be bisected;
    * otherwise Procedure 2 (exact, warm-started with the screen's sequence);
      at the size limit, if its K_0 misses ``tol`` while the screen's sequence
      meets it, the screen's sequence is used (``how = "screen"``);
    * at the size limit with no sequence within ``tol``: Procedure 2 with a gap
      limit of 0 returns the best candidate sequence feasible on V_0 (not
      necessarily the optimum of (13); ``how = "candidate"``), the leaf is
      above tolerance anyway.

    Returns per box (how, K, feasible, J, nodes, cand, cand_J, cand_F).
    """
    from .algorithm import screen_tolerance
    from .solver import evaluate_sequence, evaluate_sequences, procedure2

    p = _worker_problem(ref)
    out = []
    for X, V, U, warm, tol, splittable, want in items:
        found, Ks, nodes = screen_tolerance(p, X, V, tol, prefer=U[0])
        K = J = None
        feasible = None
        warms = [w for w in (Ks, warm) if w is not None]
        warms = np.array(warms, dtype=np.int8) if warms else None
        if found:
            info: dict = {}
            r = procedure2(p, X, V, U, warm=warms, info=info)
            nodes += int(info.get("nodes", 0))
            K, feasible, J, how = r.K, bool(r.feasible), r.J, "procedure2"
            if not splittable and not (feasible and float(np.max(J - V)) <= tol):
                Js, Fs = evaluate_sequence(p, Ks, X)
                if Fs.all() and float(np.max(Js - V)) <= tol:
                    K, feasible, J, how = Ks, True, Js, "screen"
        elif splittable:
            how = "screened_out"
        else:
            info = {}
            r = procedure2(p, X, V, U, warm=warms, gap_limit=0.0, info=info)
            nodes += int(info.get("nodes", 0))
            K, feasible, J = r.K, bool(r.feasible), r.J
            how = "candidate" if info.get("status") == "gap_limit" else "procedure2"
        cand = cand_J = cand_F = None
        if want and splittable and (how == "screened_out" or not feasible or float(np.max(J - V)) > tol):
            cand = candidate_sequences(U, np.ones(len(V), dtype=bool), p.levels.tolist(),
                                       [K if feasible else None])
            if cand.shape[0]:
                cand_J, cand_F = evaluate_sequences(p, cand, X)
        out.append((how, K, feasible, J, nodes, cand, cand_J, cand_F))
    return out


class InlineExecutor(cf.Executor):
    """Runs every task immediately in the calling process (``workers=1``)."""

    def submit(self, fn, /, *args, **kwargs):
        fut: cf.Future = cf.Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # noqa: BLE001 - handed to the caller through the future
            fut.set_exception(exc)
        return fut


# --------------------------------------------------------------------------- builder
class _Growing:
    """A growing 2-D/1-D numpy array (amortised append)."""

    def __init__(self, width: int | None, dtype, fill=0):
        self.width, self.dtype, self.fill = width, np.dtype(dtype), fill
        shape = (64,) if width is None else (64, width)
        self.a = np.full(shape, fill, dtype=self.dtype)
        self.n = 0

    def append(self, row) -> int:
        if self.n == self.a.shape[0]:
            shape = (2 * self.n,) + self.a.shape[1:]
            b = np.full(shape, self.fill, dtype=self.dtype)
            b[: self.n] = self.a
            self.a = b
        self.a[self.n] = row
        self.n += 1
        return self.n - 1

    def view(self) -> np.ndarray:
        return self.a[: self.n]

    def load(self, arr: np.ndarray) -> None:
        arr = np.asarray(arr, dtype=self.dtype)
        cap = max(64, 1 << int(math.ceil(math.log2(max(1, arr.shape[0])))))
        shape = (cap,) + self.a.shape[1:]
        self.a = np.full(shape, self.fill, dtype=self.dtype)
        self.a[: arr.shape[0]] = arr
        self.n = arr.shape[0]


class Builder:
    """Builds the partition of one :class:`BuildConfig` (see the module docstring).

    Parameters: ``executor`` (any ``concurrent.futures.Executor``; not shut
    down by the builder), ``workers`` (for the default executor; None = all
    cores, 1 = in-process), ``wave_size`` (boxes per wave), ``chunk_points``
    (points per solver task), ``checkpoint`` (path or None), ``checkpoint_interval``
    (seconds between checkpoints, 0 = every wave), ``progress`` (tqdm bar on stderr).
    """

    def __init__(self, config: BuildConfig, *, executor: cf.Executor | None = None,
                 workers: int | None = None, wave_size: int = 1024, chunk_points: int = 48,
                 checkpoint: str | os.PathLike | None = None, checkpoint_interval: float = 60.0,
                 progress: bool = True):
        self.config = config
        self.problem = config.make_problem()
        p = self.problem
        self.n = p.n_params
        self.N = p.horizon
        self.levels = [int(v) for v in p.levels.tolist()]
        self.no_move = no_move_value(self.levels)
        self.settings = config.make_settings(self.n)
        self.box_lo = np.asarray(p.box_lo, dtype=np.float64)
        self.box_hi = np.asarray(p.box_hi, dtype=np.float64)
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
        self.node_lo = _Growing(n, np.int64)
        self.node_hi = _Growing(n, np.int64)
        self.node_kind = _Growing(None, np.int8)
        self.node_depth = _Growing(None, np.int16)
        self.node_dim = _Growing(None, np.int8, -1)
        self.node_val = _Growing(None, np.int64)
        self.node_left = _Growing(None, np.int32, -1)
        self.node_right = _Growing(None, np.int32, -1)
        self.node_warm = _Growing(N, np.int8, self.no_move)
        self.leaf_status = _Growing(None, np.int8, -1)
        self.leaf_seq = _Growing(N, np.int8, self.no_move)
        self.leaf_eps = _Growing(None, np.float64, np.nan)
        self.leaf_tol = _Growing(None, np.float64, np.nan)
        self.cache_G = _Growing(n, np.int64)
        self.cache_V = _Growing(None, np.float64)
        self.cache_U = _Growing(N, np.int8)
        self.cache_F = _Growing(None, np.bool_, False)
        self.cache_index: dict[bytes, int] = {}
        self.open: list[int] = []
        self._inflight = 0
        self.waves = 0
        self.elapsed_before = 0.0
        self.stats = {"boxes_explored": 0, "points_solved": 0, "solver_nodes": 0,
                      "procedure2_shortcuts": 0, "procedure2_nodes": 0,
                      "time_points_s": 0.0, "time_procedure2_s": 0.0, "sessions": 0}
        root = self._new_node(np.zeros(n, np.int64), np.full(n, GRID_FULL, np.int64), 0,
                              np.full(N, self.no_move, np.int8))
        self.open.append(root)

    def _new_node(self, lo, hi, depth, warm) -> int:
        i = self.node_lo.append(lo)
        self.node_hi.append(hi)
        self.node_kind.append(_OPEN)
        self.node_depth.append(depth)
        self.node_dim.append(-1)
        self.node_val.append(0)
        self.node_left.append(-1)
        self.node_right.append(-1)
        self.node_warm.append(warm)
        self.leaf_status.append(-1)
        self.leaf_seq.append(np.full(self.N, self.no_move, np.int8))
        self.leaf_eps.append(np.nan)
        self.leaf_tol.append(np.nan)
        return i

    # ------------------------------------------------------------------ executor
    def _make_executor(self) -> tuple[cf.Executor, bool, int]:
        if self._executor is not None:
            return self._executor, False, max(1, self.workers or os.cpu_count() or 1)
        w = self.workers or os.cpu_count() or 1
        if w == 1:
            return InlineExecutor(), True, 1
        ctx = multiprocessing.get_context("forkserver")
        ex = cf.ProcessPoolExecutor(max_workers=w, mp_context=ctx, initializer=_init_worker,
                                    initargs=(self.ref,))
        return ex, True, w

    # ------------------------------------------------------------------ one wave
    def _wave(self, ex: cf.Executor, n_workers: int, bar) -> None:
        s = self.settings
        ids = self.open[: self.wave_size]
        del self.open[: len(ids)]
        self._inflight = len(ids)
        lo_all, hi_all = self.node_lo.view(), self.node_hi.view()
        boxes = []
        need: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
        for b in ids:
            G = grid_points(lo_all[b], hi_all[b], s.scales)
            keys = point_keys(G)
            for k, row in zip(keys, G):
                if k not in self.cache_index and k not in need:
                    need[k] = (row, self.node_warm.a[b])
            boxes.append((b, G, keys))
        # ---- exact solutions at the new points
        t0 = time.perf_counter()
        if need:
            keys_new = list(need)
            G_new = np.array([need[k][0] for k in keys_new], dtype=np.int64)
            W_new = np.array([need[k][1] for k in keys_new], dtype=np.int8)
            X_new = grid_to_physical(G_new, self.box_lo, self.box_hi)
            P = len(keys_new)
            chunk = max(1, min(self.chunk_points, math.ceil(P / (4 * n_workers))))
            futs = [ex.submit(solve_task, self.ref, X_new[i:i + chunk], W_new[i:i + chunk])
                    for i in range(0, P, chunk)]
            done_pts = 0
            results = []
            for f in futs:
                V, U, F, nodes = f.result()
                results.append((V, U, F))
                done_pts += len(V)
                self.stats["solver_nodes"] += int(np.sum(nodes))
                if bar is not None:
                    bar.set_postfix_str(self._postfix(f"points {done_pts}/{P}"), refresh=False)
            V = np.concatenate([r[0] for r in results])
            U = np.concatenate([r[1] for r in results])
            F = np.concatenate([r[2] for r in results])
            for j, k in enumerate(keys_new):
                idx = self.cache_G.append(G_new[j])
                self.cache_V.append(V[j])
                self.cache_U.append(U[j])
                self.cache_F.append(F[j])
                self.cache_index[k] = idx
            self.stats["points_solved"] += P
        self.stats["time_points_s"] += time.perf_counter() - t0
        # ---- steps 4-5 and the Procedure 2 work list
        t0 = time.perf_counter()
        cV, cU, cF = self.cache_V.view(), self.cache_U.view(), self.cache_F.view()
        states: list[tuple[int, BoxState, Any]] = []
        p2_items, p2_owner = [], []
        for b, G, keys in boxes:
            idx = np.fromiter((self.cache_index[k] for k in keys), dtype=np.int64, count=len(keys))
            st = BoxState(ilo=lo_all[b].copy(), ihi=hi_all[b].copy(), depth=int(self.node_depth.a[b]),
                          G=G, V=cV[idx].copy(), U=cU[idx].copy(), feasible=cF[idx].copy(),
                          no_move=self.no_move)
            dec = decide_points(st, s)
            if dec is None:
                K = common_optimum(st.U, st.feasible)
                if K is not None:  # exact solution of (13) without search (see algorithm)
                    st.K, st.p2_feasible, st.J = K, True, st.V.copy()
                    self.stats["procedure2_shortcuts"] += 1
                    dec = decide_procedure2(st, s)
                else:
                    warm = self.node_warm.a[b]
                    warm = warm if np.all(np.isin(warm, self.levels)) else None
                    p2_items.append((grid_to_physical(G, self.box_lo, self.box_hi), st.V, st.U, warm,
                                     tolerance(st.V, s), not at_tolerance_limit(st, s),
                                     s.split_rule != "longest"))
                    p2_owner.append(len(states))
            states.append((b, st, dec))
        if p2_items:
            nb = len(p2_items)
            chunk = max(1, min(4, math.ceil(nb / (4 * n_workers))))
            futs = [ex.submit(box_task, self.ref, p2_items[i:i + chunk]) for i in range(0, nb, chunk)]
            res = []
            for f in futs:
                res.extend(f.result())
                if bar is not None:
                    bar.set_postfix_str(self._postfix(f"procedure2 {len(res)}/{nb}"), refresh=False)
            for pos, (how, K, feas, J, nodes, cand, cJ, cFe) in zip(p2_owner, res):
                b, st, _ = states[pos]
                st.cand, st.cand_J, st.cand_F = cand, cJ, cFe
                self.stats["procedure2_nodes"] += nodes
                self.stats["boxes_" + how] = self.stats.get("boxes_" + how, 0) + 1
                if how == "screened_out":
                    states[pos] = (b, st, decide_screened_out(st, s))
                else:
                    st.K, st.p2_feasible, st.J = K, feas, J
                    states[pos] = (b, st, decide_procedure2(st, s))
        self.stats["time_procedure2_s"] += time.perf_counter() - t0
        # ---- apply the decisions in box-id order
        for b, st, dec in states:
            self._apply(b, st, dec)
        self.stats["boxes_explored"] += len(ids)
        self._inflight = 0
        self.waves += 1
        if bar is not None:
            bar.total = self.stats["boxes_explored"] + len(self.open)
            bar.update(len(ids))
            bar.set_postfix_str(self._postfix(), refresh=True)
        log.info("wave %d: %d boxes, %d open, %d leaves, %d points", self.waves, len(ids),
                 len(self.open), self._count_leaves()[0], self.cache_G.n)

    def _count_leaves(self) -> tuple[int, int, int]:
        st = self.leaf_status.view()
        kinds = self.node_kind.view()
        leaf = kinds == _LEAF
        feas = leaf & (st <= LEAF_ABOVE_TOLERANCE) & (st >= 0)
        return int(np.count_nonzero(leaf)), int(np.count_nonzero(feas)), int(np.count_nonzero(leaf & ~feas))

    def _postfix(self, extra: str = "") -> str:
        total, feas, infeas = self._count_leaves()
        txt = (f"open {len(self.open) + self._inflight} feasible {feas} infeasible {infeas} "
               f"points {self.cache_G.n}")
        return txt + (f" | {extra}" if extra else "")

    def _apply(self, b: int, st: BoxState, dec) -> None:
        if isinstance(dec, Leaf):
            self.node_kind.a[b] = _LEAF
            self.leaf_status.a[b] = dec.status
            self.leaf_seq.a[b] = dec.sequence
            self.leaf_eps.a[b] = dec.eps
            self.leaf_tol.a[b] = dec.tolerance
            return
        if st.p2_feasible and st.K is not None:
            warm = np.asarray(st.K, dtype=np.int8)
        elif st.feasible[0]:
            warm = np.asarray(st.U[0], dtype=np.int8)
        else:
            warm = self.node_warm.a[b].copy()
        queue = [(b, dec)]
        while queue:  # breadth first through the (multi-level) split
            nid, sn = queue.pop(0)
            lo, hi = self.node_lo.a[nid].copy(), self.node_hi.a[nid].copy()
            d, v = sn.dim, sn.value
            if not lo[d] < v < hi[d]:
                raise BuildError(f"internal error: split {d}@{v} outside box [{lo[d]}, {hi[d]}]")
            self.node_kind.a[nid] = _INTERNAL
            self.node_dim.a[nid] = d
            self.node_val.a[nid] = v
            depth = int(self.node_depth.a[nid]) + 1
            l_hi = hi.copy()
            l_hi[d] = v
            r_lo = lo.copy()
            r_lo[d] = v
            children = []
            for clo, chi, sub in ((lo, l_hi, sn.left), (r_lo, hi, sn.right)):
                cid = self._new_node(clo, chi, depth, warm)
                children.append(cid)
                if sub is None:
                    self.open.append(cid)
                else:
                    queue.append((cid, sub))
            self.node_left.a[nid], self.node_right.a[nid] = children

    # ------------------------------------------------------------------ checkpoints
    def _ckpt_header(self, elapsed: float) -> dict:
        return {"kind": CHECKPOINT_KIND, "version": CHECKPOINT_VERSION,
                "problem_hash": self.config.problem_hash, "settings_hash": self.config.settings_hash,
                "waves": self.waves, "elapsed_s": elapsed, "stats": self.stats,
                "open": len(self.open)}

    def save_checkpoint(self, path: str | os.PathLike, elapsed: float) -> None:
        hdr = json.dumps(self._ckpt_header(elapsed), sort_keys=True).encode()
        payload = {
            "header": np.frombuffer(hdr, dtype=np.uint8),
            "node_lo": self.node_lo.view(), "node_hi": self.node_hi.view(),
            "node_kind": self.node_kind.view(), "node_depth": self.node_depth.view(),
            "node_dim": self.node_dim.view(), "node_val": self.node_val.view(),
            "node_left": self.node_left.view(), "node_right": self.node_right.view(),
            "node_warm": self.node_warm.view(), "leaf_status": self.leaf_status.view(),
            "leaf_seq": self.leaf_seq.view(), "leaf_eps": self.leaf_eps.view(),
            "leaf_tol": self.leaf_tol.view(), "cache_G": self.cache_G.view(),
            "cache_V": self.cache_V.view(), "cache_U": self.cache_U.view(),
            "cache_F": self.cache_F.view(), "open": np.asarray(self.open, dtype=np.int64),
        }
        atomic_savez(Path(path), payload, compress=False)
        log.info("checkpoint %s: wave %d, %d nodes, %d points", path, self.waves, self.node_lo.n,
                 self.cache_G.n)

    def load_checkpoint(self, path: str | os.PathLike) -> None:
        try:
            data = read_npz(path, required=("header", "node_lo", "open", "cache_G"))
        except ArtifactError as exc:
            raise BuildError(f"cannot resume: {exc}") from None
        try:
            hdr = json.loads(data["header"].tobytes().decode())
        except (UnicodeDecodeError, json.JSONDecodeError):
            raise BuildError(f"cannot resume: {path}: checkpoint header is not JSON") from None
        if hdr.get("kind") != CHECKPOINT_KIND or hdr.get("version") != CHECKPOINT_VERSION:
            raise BuildError(f"cannot resume: {path} is not a version {CHECKPOINT_VERSION} build checkpoint")
        for key, mine in (("problem_hash", self.config.problem_hash),
                          ("settings_hash", self.config.settings_hash)):
            if hdr.get(key) != mine:
                raise BuildError(f"cannot resume: {path} was written for another {key.split('_')[0]} "
                                 f"({key} {str(hdr.get(key))[:12]}... != {mine[:12]}...); "
                                 "delete it or build without --resume")
        try:
            for name in ("node_lo", "node_hi", "node_kind", "node_depth", "node_dim", "node_val",
                         "node_left", "node_right", "node_warm", "leaf_status", "leaf_seq",
                         "leaf_eps", "leaf_tol", "cache_G", "cache_V", "cache_U", "cache_F"):
                getattr(self, name).load(data[name])
        except (KeyError, ValueError) as exc:
            raise BuildError(f"cannot resume: {path}: bad checkpoint arrays ({exc})") from None
        self.open = [int(v) for v in data["open"].tolist()]
        self.cache_index = {k: i for i, k in enumerate(point_keys(self.cache_G.view()))}
        self.waves = int(hdr["waves"])
        self.elapsed_before = float(hdr["elapsed_s"])
        self.stats.update(hdr["stats"])
        log.info("resumed from %s: wave %d, %d open boxes, %d points cached", path, self.waves,
                 len(self.open), self.cache_G.n)

    # ------------------------------------------------------------------ run
    def run(self, *, resume: bool = False, max_waves: int | None = None) -> TreeArtifact | None:
        """Build (or continue) the partition. Returns the tree, or None when stopped
        after ``max_waves`` waves of this session (a checkpoint is then written)."""
        if resume:
            if self.checkpoint is None:
                raise BuildError("resume needs a checkpoint path")
            if not self.checkpoint.exists():
                raise BuildError(f"cannot resume: no checkpoint {self.checkpoint}")
            self.load_checkpoint(self.checkpoint)
        self.stats["sessions"] = int(self.stats.get("sessions", 0)) + 1
        t_start = time.perf_counter()
        last_ckpt = t_start
        ex, owned, n_workers = self._make_executor()
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=self.stats["boxes_explored"] + len(self.open),
                       initial=self.stats["boxes_explored"], unit="box", desc="boxes explored",
                       dynamic_ncols=True, smoothing=0.1, mininterval=1.0)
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
                    raise BuildError(f"a worker process died ({exc}){where}") from None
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
        elapsed = self.elapsed_before + time.perf_counter() - t_start
        tree = self.to_tree(elapsed, n_workers)
        return tree

    # ------------------------------------------------------------------ result
    def to_tree(self, build_time_s: float, n_workers: int) -> TreeArtifact:
        """Assemble the finished partition as a :class:`TreeArtifact`."""
        if self.open:
            raise BuildError(f"{len(self.open)} boxes are still open")
        kind = self.node_kind.view()
        m = kind.shape[0]
        is_leaf = kind == _LEAF
        leaf_nodes = np.flatnonzero(is_leaf)
        leaf_index = np.full(m, -1, dtype=np.int64)
        leaf_index[leaf_nodes] = np.arange(leaf_nodes.size)
        dims = self.node_dim.view().astype(np.int64)
        split_dim = np.where(is_leaf, -1, dims)
        vals = np.zeros(m)
        internal = np.flatnonzero(~is_leaf)
        g = self.node_val.view()[internal]
        d = dims[internal]
        vals[internal] = grid_to_physical(g, self.box_lo[d], self.box_hi[d])
        left = np.where(is_leaf, leaf_index, self.node_left.view())
        right = np.where(is_leaf, -1, self.node_right.view())
        seq = self.leaf_seq.view()[leaf_nodes]
        status = self.leaf_status.view()[leaf_nodes]
        p = self.problem
        stats = dict(self.stats)
        stats.update(build_time_s=round(build_time_s, 3), waves=self.waves, workers=n_workers,
                     nodes=int(m), regions=int(leaf_nodes.size),
                     regions_ok=int(np.count_nonzero(status == LEAF_OK)),
                     problem_definition_hash=p.hash())
        return TreeArtifact.from_arrays(
            split_dim=split_dim, split_value=vals, left=left, right=right,
            box_lo=self.box_lo, box_hi=self.box_hi, leaf_u=seq[:, 0], leaf_sequence=seq,
            leaf_eps=self.leaf_eps.view()[leaf_nodes], leaf_tolerance=self.leaf_tol.view()[leaf_nodes],
            leaf_status=status, param_names=list(p.param_names), param_units=list(p.param_units),
            levels=self.levels, problem_hash=self.config.problem_hash,
            settings_hash=self.config.settings_hash, settings=self.settings.tables(),
            problem=self.config.problem_tables, stats=stats)


def default_checkpoint(out: str | os.PathLike) -> Path:
    """``OUT.ckpt.npz`` next to the output artifact."""
    out = Path(out)
    name = out.name[:-4] if out.name.endswith(".npz") else out.name
    return out.with_name(name + ".ckpt.npz")


def build(config: BuildConfig | Mapping[str, Any] | str | os.PathLike, *, out: str | os.PathLike | None = None,
          resume: bool = False, checkpoint: str | os.PathLike | None = None, **options) -> TreeArtifact:
    """Build the partition of a config (path, mapping or :class:`BuildConfig`).

    ``out``: write the artifact there (and checkpoints to ``OUT.ckpt.npz`` unless
    ``checkpoint`` is given; the checkpoint is removed after success).
    ``options``: see :class:`Builder` (executor, workers, wave_size, ...).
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
