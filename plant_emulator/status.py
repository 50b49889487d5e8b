"""A one-line status of a running plant node, for ``qempc-plant serve``.

:class:`StatusLine` is called once per simulated sample (a clock's
``on_sample``) and, at most every ``interval`` wall seconds, hands one line to
``write``::

    t=12.34 s  valve FILL  y=12.34 mm  p_A=4.56 bar | sent/s ClutchPosition 100, ... |
    received/s ValveCommand 100 | rejected bad_crc 3, repeated 1 | command timeouts 0

Frame rates are per wall second since the previous line; rejected frames and
command timeouts are the node's totals (``PlantNode.rejections``) by reason.
Before the first valid command the line says what the node waits for, on which bus.
"""
from __future__ import annotations

import collections
import time
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Optional

import dbc

if TYPE_CHECKING:
    from .node import PlantNode

__all__ = ["StatusLine", "APPLIED_VALVE_NAMES"]

#: The key of ``PlantNode.rejections`` counting command timeouts (not frames).
TIMEOUT = "timeout"
#: Applied valve value -> name (``PlantTruth.AppliedValve``: 0 CLOSED, 1 VENT, 2 HOLD, 3 FILL).
APPLIED_VALVE_NAMES = {v: k for k, v in dbc.choices("PlantTruth", "AppliedValve").items()}


def _rates(now: Mapping[str, int], before: Mapping[str, int], seconds: float) -> str:
    """``"A 100, B 50"``: the per-second increase of each counter (``"none"`` without any)."""
    parts = [f"{name} {(n - before.get(name, 0)) / seconds:.0f}" for name, n in sorted(now.items())]
    return ", ".join(parts) or "none"


class StatusLine:
    """Writes the node's status at most every ``interval`` wall seconds (see the module docstring).

    :param write: gets each line (the CLI prints it to stderr).
    :param interval: wall seconds between lines (default 1).
    :param clock: wall time source (tests inject one).
    """

    def __init__(self, write: Callable[[str], None], interval: float = 1.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.write = write
        self.interval = interval
        self.clock = clock
        self.node: Optional["PlantNode"] = None
        self.lines = 0
        self._last = 0.0
        self._sent: collections.Counter = collections.Counter()
        self._received: collections.Counter = collections.Counter()

    def attach(self, node: "PlantNode") -> None:
        """Report on ``node`` from now on."""
        self.node = node
        self._last = self.clock()
        self._sent = collections.Counter(node.stats.frames_sent)
        self._received = collections.Counter(node.stats.received)

    def __call__(self, t: float) -> None:
        """Per-sample hook: write a line if ``interval`` has passed since the last one."""
        now = self.clock()
        if self.node is None or now - self._last < self.interval:
            return
        self.write(self.line(now - self._last))
        self.lines += 1
        self._last = now
        self._sent = collections.Counter(self.node.stats.frames_sent)
        self._received = collections.Counter(self.node.stats.received)

    def line(self, seconds: float) -> str:
        """The status now, with frame rates over the last ``seconds`` wall seconds."""
        node = self.node
        assert node is not None, "attach() a node first"
        x, stats = node.x, node.stats
        head = (f"t={node.t:.2f} s  valve {APPLIED_VALVE_NAMES.get(node.applied_valve, node.applied_valve)}  "
                f"y={1e3 * x[0]:.2f} mm  p_A={1e-5 * x[2]:.2f} bar")
        if not stats.commands_valid:
            head += f"  (waiting for ValveCommand on {getattr(node.bus, 'channel_info', 'the bus')})"
        seconds = max(seconds, 1e-9)
        rejected = ", ".join(f"{k} {n}" for k, n in sorted(node.rejections.items())
                             if k != TIMEOUT) or "none"
        return (f"{head} | sent/s {_rates(stats.frames_sent, self._sent, seconds)} | "
                f"received/s {_rates(stats.received, self._received, seconds)} | "
                f"rejected {rejected} | command timeouts {node.rejections.get(TIMEOUT, 0)}")
