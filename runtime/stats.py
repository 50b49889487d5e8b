"""Running statistics of the control loop: percentiles of per-cycle quantities.

:class:`RunningStats` collects compute time, reaction latency and period
jitter during a run (bounded memory) and :func:`percentiles` summarises any
array as ``{p50, p99, max}`` (``None`` where there are no finite values).
"""
from __future__ import annotations

import math
import random
from array import array
from typing import TYPE_CHECKING, Optional

import numpy as np

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

__all__ = ["RunningStats", "percentiles"]


def percentiles(values: ArrayLike) -> dict[str, Optional[float]]:
    """``{p50, p99, max}`` of the finite values (None when there are none).

    >>> percentiles([float(v) for v in range(101)] + [float("nan")])
    {'p50': 50.0, 'p99': 99.0, 'max': 100.0}
    >>> percentiles([])
    {'p50': None, 'p99': None, 'max': None}
    """
    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"p50": None, "p99": None, "max": None}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}


class RunningStats:
    """Percentiles of a per-cycle quantity during a run (p50/p99/max).

    Keeps every value up to ``capacity`` (default about 2.8 h at 100 Hz), then
    a uniform reservoir sample of that size; ``max`` and ``count`` stay exact.

    >>> stats = RunningStats(capacity=10)
    >>> for v in range(101):
    ...     stats.add(float(v))
    >>> stats.add(float("nan"))  # ignored
    >>> stats.count, len(stats.values), stats.summary()["max"]
    (101, 10, 100.0)
    """

    __slots__ = ("capacity", "values", "count", "max", "_rng")

    def __init__(self, capacity: int = 1_000_000) -> None:
        self.capacity = int(capacity)
        self.values = array("d")
        self.count = 0
        self.max = -math.inf
        self._rng: Optional[random.Random] = None

    def add(self, value: float) -> None:
        """Add one value (NaN is ignored)."""
        if value != value:  # NaN
            return
        self.count += 1
        if value > self.max:
            self.max = value
        if len(self.values) < self.capacity:
            self.values.append(value)
            return
        if self._rng is None:
            self._rng = random.Random(0)
        j = self._rng.randrange(self.count)
        if j < self.capacity:
            self.values[j] = value

    def summary(self) -> dict[str, Optional[float]]:
        """``{p50, p99, max}`` of what was added (None before any value)."""
        if not self.count:
            return {"p50": None, "p99": None, "max": None}
        out = percentiles(np.frombuffer(self.values, dtype=float))
        out["max"] = float(self.max)
        return out
