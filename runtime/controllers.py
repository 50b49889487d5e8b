"""Controllers: the abstract base, the explicit (tree) controller and a lazy registry.

Like python-can's ``BusABC`` / ``can.interfaces.BACKENDS``: :class:`Controller`
is the abstract base, implementations are found by *name* through
:data:`CONTROLLERS` (``name -> "module:Class"``), imported only when selected
(:func:`controller_class`), so optional controllers (``exact``/``minlp`` from
``partition_tools.online``) never load unless configured. A configuration may
also give ``"package.module:Class"`` directly.

A controller maps the extended state x~ = [e, v, p_A, r] (SI) to a
:class:`Decision`. It does not decide what to do off the nominal path: the
loop applies the configured action for out-of-domain states and infeasible
leaves (:mod:`runtime.state`).

Construction goes through :meth:`Controller.from_config` with a
:class:`ControllerContext` (problem config, options of ``[controller.<name>]``
and, for ``requires_tree`` controllers, the verified tree artifact);
:func:`create_controller` does the whole chain with clear errors.
"""
from __future__ import annotations

import abc
import importlib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Optional, Sequence

from .errors import ArtifactMismatch, ControllerError

__all__ = ["Decision", "Controller", "ExplicitController", "ControllerContext", "CONTROLLERS",
           "register_controller", "controller_class", "create_controller", "load_tree",
           "NO_LEAF"]

#: Leaf index reported when no leaf was evaluated (ControllerStatus.LeafIndex 0xFFFFFF).
NO_LEAF = -1


class Decision(NamedTuple):
    """The result of one :meth:`Controller.decide`.

    ``u``: valve state (1 VENT, 2 HOLD, 3 FILL; 0: no move available),
    ``leaf``: index of the region evaluated (-1: none), ``depth``: comparisons
    made, ``clamped``: x~ had to be clamped into the controller's box,
    ``feasible``: the move is certified feasible (tree leaf status).
    """

    u: int
    leaf: int
    depth: int
    clamped: bool
    feasible: bool


@dataclass
class ControllerContext:
    """What :meth:`Controller.from_config` gets: the problem config (``runtime.config.ProblemConfig``),
    the options table ``[controller.<name>]`` and the verified tree (None if not required/given)."""

    problem: Any = None
    options: dict = field(default_factory=dict)
    tree: Any = None
    tree_path: Optional[str] = None


class Controller(abc.ABC):
    """Abstract base of every controller (explicit tree, relay, online exact/MINLP)."""

    #: registry name
    name: str = "controller"
    #: whether :func:`create_controller` must load and verify a tree artifact
    requires_tree: bool = False

    @abc.abstractmethod
    def decide(self, xt: Sequence[float]) -> Decision:
        """The decision for x~ = [e, v, p_A, r] (a sequence of 4 floats, SI)."""

    def reset(self) -> None:  # noqa: B027 - optional hook
        """Forget internal state (called when control resumes after a failsafe period)."""

    @property
    def box(self) -> Optional[tuple[Sequence[float], Sequence[float]]]:
        """The domain (lo, hi) the controller is valid on; None: the problem's box X."""
        return None

    @classmethod
    def from_config(cls, context: ControllerContext) -> "Controller":
        """Build from a context; the default passes the options as keyword arguments."""
        try:
            return cls(**context.options)
        except TypeError as exc:
            raise ControllerError(f"controller {cls.name!r}: bad options {sorted(context.options)}: {exc}") from None

    def describe(self) -> dict:
        """A small JSON-able description (logged at start)."""
        return {"controller": self.name}


class ExplicitController(Controller):
    """The explicit approximate MPC: k-d tree lookup, u = first move of the leaf's sequence.

    ``tree`` is a :class:`runtime.tree.TreeArtifact` (verify it against the
    problem with :func:`load_tree` first). The leaf arrays are copied to
    Python lists so a decision is a tree descent plus three list reads.
    """

    name = "explicit"
    requires_tree = True

    def __init__(self, tree: Any) -> None:
        self.tree = tree
        seq = tree.leaf_sequence
        self._u = [int(v) for v in seq[:, 0].tolist()]
        self._feasible = [bool(v) for v in tree.leaf_feasible.tolist()]
        depth = getattr(tree, "leaf_depth", None)
        self._depth = ([int(v) for v in depth.tolist()] if depth is not None
                       else [int(tree.depth)] * len(self._u))
        self._box = (tuple(float(v) for v in tree.box_lo.tolist()),
                     tuple(float(v) for v in tree.box_hi.tolist()))
        self._evaluate = tree.evaluate

    @property
    def box(self):
        return self._box

    def decide(self, xt: Sequence[float]) -> Decision:
        leaf, clamped = self._evaluate(xt)
        return Decision(self._u[leaf], leaf, self._depth[leaf], clamped, self._feasible[leaf])

    @classmethod
    def from_config(cls, context: ControllerContext) -> "ExplicitController":
        if context.tree is None:
            raise ControllerError("controller 'explicit' needs a tree artifact (--tree)")
        if context.options:
            raise ControllerError(f"controller 'explicit' takes no options, got {sorted(context.options)}")
        return cls(context.tree)

    def describe(self) -> dict:
        t = self.tree
        return {"controller": self.name, "regions": int(t.n_leaves), "depth": int(t.depth),
                "problem_hash": t.problem_hash[:16]}


#: name -> "module:Class"; imported lazily by :func:`controller_class`.
CONTROLLERS: dict[str, str] = {
    "explicit": "runtime.controllers:ExplicitController",
    "relay": "runtime.relay:RelayController",
    "exact": "partition_tools.online:ExactController",
    "minlp": "partition_tools.online:MinlpController",
}


def register_controller(name: str, target: str) -> None:
    """Add (or replace) a registry entry ``name -> "module:Class"``."""
    if ":" not in target:
        raise ControllerError(f"controller target {target!r} must be 'module:Class'")
    CONTROLLERS[name] = target


def controller_class(name: str) -> type[Controller]:
    """The class of a registry name or ``"module:Class"``, imported now (ControllerError if not)."""
    target = CONTROLLERS.get(name, name)
    if ":" not in target:
        raise ControllerError(f"unknown controller {name!r}; known: {', '.join(sorted(CONTROLLERS))} "
                              "(or give 'module:Class')")
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ControllerError(f"controller {name!r}: cannot import {module_name} ({exc})") from None
    try:
        cls = getattr(module, attr)
    except AttributeError:
        raise ControllerError(f"controller {name!r}: {module_name} has no {attr}") from None
    if not (isinstance(cls, type) and issubclass(cls, Controller)):
        raise ControllerError(f"controller {name!r}: {target} is not a runtime.controllers.Controller")
    return cls


# ---------------------------------------------------------------------------
# tree artifact verification
# ---------------------------------------------------------------------------
def _same(a: Any, b: Any) -> bool:
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b or a == b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return float(a) == float(b) or (math.isnan(float(a)) and math.isnan(float(b)))
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def _table_diff(built: Any, configured: dict, table: str, limit: int = 8) -> list[str]:
    """Human-readable differences of one table (tree header vs configuration)."""
    if not isinstance(built, dict):
        return []
    out = []
    for key in sorted(set(built) | set(configured)):
        if key not in configured:
            out.append(f"[{table}] {key}: tree has {built[key]!r}, the config has no such key")
        elif key not in built:
            out.append(f"[{table}] {key}: config has {configured[key]!r}, the tree has no such key")
        elif not _same(built[key], configured[key]):
            out.append(f"[{table}] {key}: tree {built[key]!r} != config {configured[key]!r}")
    if len(out) > limit:
        out = out[:limit] + [f"... and {len(out) - limit} more"]
    return out


def load_tree(path: str | Path, problem: Any):
    """Load a tree artifact and verify it belongs to ``problem`` (a ``ProblemConfig``).

    Checks (through ``TreeArtifact.load`` / ``check_matches``): schema,
    checksum, shapes; problem hash of the raw ``[plant]`` + ``[problem]``
    tables, box X, levels and horizon. A mismatch raises ``ArtifactMismatch``
    whose message says what differs (key by key when the tree header records
    its problem definition).
    """
    from .tree import TreeArtifact

    tree = TreeArtifact.load(path)
    expected = problem.problem_hash()
    horizon = problem.problem.get("horizon")
    try:
        tree.check_matches(problem_hash=expected, box=(problem.box_lo, problem.box_hi),
                           levels=problem.levels,
                           horizon=int(horizon) if isinstance(horizon, int) else None)
    except ArtifactMismatch as exc:
        details = []
        definition = tree.header.get("problem") or {}
        if isinstance(definition, dict):
            details += _table_diff(definition.get("plant"), problem.plant, "plant")
            details += _table_diff(definition.get("problem"), problem.problem, "problem")
        msg = f"{path}: tree does not match {problem.source}: {exc}"
        if details:
            msg += "; differences: " + "; ".join(details)
        raise ArtifactMismatch(msg) from None
    return tree


def create_controller(settings: Any, problem: Any, tree_path: str | Path | None = None) -> Controller:
    """Build the configured controller (``settings``: ``ControllerSettings``).

    Loads and verifies the tree when the controller requires one (or when a
    path is given, for controllers that can use it).
    """
    cls = controller_class(settings.name)
    tree = None
    if tree_path is not None:
        tree = load_tree(tree_path, problem)
    elif cls.requires_tree:
        raise ControllerError(f"controller {settings.name!r} needs a tree artifact (--tree)")
    options = dict(settings.options.get(settings.name, {})) if settings.options else {}
    ctx = ControllerContext(problem=problem, options=options, tree=tree,
                            tree_path=None if tree_path is None else str(tree_path))
    controller = cls.from_config(ctx)
    if not isinstance(controller, Controller):
        raise ControllerError(f"controller {settings.name!r}: from_config returned {type(controller).__name__}")
    return controller
