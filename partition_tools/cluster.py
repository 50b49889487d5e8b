"""Builds on a dask.distributed cluster (``qempc-partition build --scheduler``).

``"local"`` or ``"local:N"`` starts a :class:`dask.distributed.LocalCluster` of N
worker *processes* (one thread each; default: the number of cores) on this
machine; anything else is the address of a running scheduler
(``tcp://host:8786``), whose workers need this package installed (the same
version: the build ships only the problem's config tables to them). The builder
hands its tasks to ``client.get_executor()``; the tree does not depend on the
number of workers.
"""
from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator

from .errors import BuildError

log = logging.getLogger(__name__)


def _local_workers(spec: str) -> int:
    """N of ``"local:N"`` (the number of cores for ``"local"``)."""
    _, _, n = spec.partition(":")
    if not n:
        return os.cpu_count() or 1
    if not n.isdigit() or int(n) < 1:
        raise BuildError(f"--scheduler {spec!r}: expected local, local:N (N >= 1) or a scheduler address")
    return int(n)


@contextlib.contextmanager
def dask_executor(scheduler: str) -> Iterator[tuple[object, int]]:
    """(executor, number of workers) of the cluster named by ``scheduler``; closed on exit.

    :raises BuildError: without dask.distributed, for a malformed ``local:N``, or
        if the scheduler cannot be reached.
    """
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError as exc:
        raise BuildError("--scheduler needs dask.distributed: pip install 'qempc[tools]'") from exc
    with contextlib.ExitStack() as stack:
        if scheduler == "local" or scheduler.startswith("local:"):
            n = _local_workers(scheduler)
            cluster = stack.enter_context(LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                                       dashboard_address=None))
            client = stack.enter_context(Client(cluster))
        else:
            try:
                client = stack.enter_context(Client(scheduler, timeout=30))
            except (OSError, TimeoutError) as exc:
                raise BuildError(f"--scheduler {scheduler}: cannot connect ({exc})") from exc
        n = max(1, sum(w.get("nthreads", 1) for w in client.scheduler_info()["workers"].values()))
        log.info("dask cluster %s: %d worker threads", client.dashboard_link or scheduler, n)
        yield client.get_executor(), n
