"""Controllers: the abstract base, the explicit (tree) controller and the registry.

Like python-can's ``BusABC`` and its interface registry: :class:`Controller`
is the abstract base; implementations are found by *name* through the
entry-point group ``qempc.controllers`` (:data:`ENTRY_POINT_GROUP`; each
installed package registers its own controllers there, the runtime names no
other package) and imported only when selected (:func:`controller_class`).
A configuration may also give ``"package.module:Class"`` directly, and
:func:`register_controller` adds a name at run time. An entry point whose
optional dependency is missing raises a :class:`ControllerError` naming the
extra to install (e.g. ``pip install 'qempc[tools]'``).

A controller maps the extended state x~ = [e, v, p_A, r] (SI) to a
:class:`Decision`. It does not decide what to do off the nominal path: the
loop applies the configured action for out-of-domain states and infeasible
leaves (:mod:`runtime.state`). Only a controller with a :attr:`Controller.domain`
can be out of domain: the explicit controller (its tree's box X). The online
controllers (``exact``, ``minlp``) and the relay have none, so the loop never
overrides their move for the state's sake. :attr:`Controller.predicts_delay`
says whether the loop gives the controller the state predicted over the valve
delay (``[predictor]``; every controller but the relay).

Construction goes through :meth:`Controller.from_config` with a
:class:`ControllerContext` (problem config, options of ``[controller.<name>]``
and, for ``requires_tree`` controllers, the verified tree artifact);
:func:`create_controller` does the whole chain with clear errors.
"""
from __future__ import annotations

import abc
import importlib
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any, NamedTuple, Optional, Sequence

from qempc.cli import extra_providing

from .artifact import load_tree
from .errors import ControllerError
from .tree import LEAF_BOUNDARY

__all__ = ["Decision", "Controller", "ExplicitController", "ControllerContext", "ENTRY_POINT_GROUP",
           "register_controller", "known_controllers", "controller_class", "create_controller",
           "load_tree", "NO_LEAF", "import_target"]

#: Entry-point group of the controllers that can be selected by name.
ENTRY_POINT_GROUP = "qempc.controllers"

#: Leaf index reported when no leaf was evaluated (ControllerStatus.LeafIndex 0xFFFFFF).
NO_LEAF = -1


class Decision(NamedTuple):
    """The result of one :meth:`Controller.decide`.

    ``u``: valve state (1 VENT, 2 HOLD, 3 FILL; 0: no move available),
    ``leaf``: index of the region evaluated (-1: none), ``depth``: comparisons
    made, ``clamped``: x~ had to be clamped into the controller's box,
    ``feasible``: the move is certified feasible (tree leaf status),
    ``boundary``: a boundary leaf (K_0 checked only at the points of the leaf where
    the problem is feasible): outside [y_min, y_max] the loop's constraint recovery
    treats the decision as it treats an infeasible one.
    """

    u: int
    leaf: int
    depth: int
    clamped: bool
    feasible: bool
    boundary: bool = False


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
    #: whether the loop gives :meth:`decide` the state predicted over the valve delay with the
    #: command in flight (``[predictor]``) instead of the measured one. True for the model-based
    #: controllers (explicit, exact, minlp: their design model has no valve delay); a controller
    #: with its own lead compensation (the relay) sets False.
    predicts_delay: bool = True

    @abc.abstractmethod
    def decide(self, xt: Sequence[float]) -> Decision:
        """The decision for x~ = [e, v, p_A, r] (a sequence of 4 floats, SI)."""

    def reset(self) -> None:  # noqa: B027 - optional hook
        """Forget internal state (called when control resumes after a failsafe period)."""

    @property
    def domain(self) -> Optional[tuple[Sequence[float], Sequence[float]]]:
        """The box (lo, hi) of x~ the controller is valid on, or None (default): valid everywhere.

        None for every controller that solves online or needs no box (exact,
        minlp, relay): the loop never applies the out-of-domain action to it. A
        controller with a domain must itself clamp a state outside it (and say
        so in :attr:`Decision.clamped`); the loop applies ``[controller]
        out_of_domain`` beyond ``domain_margin``.
        """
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
        self._boundary = [bool(v) for v in (tree.leaf_status == LEAF_BOUNDARY).tolist()]
        depth = getattr(tree, "leaf_depth", None)
        self._depth = ([int(v) for v in depth.tolist()] if depth is not None
                       else [int(tree.depth)] * len(self._u))
        self._box = (tuple(float(v) for v in tree.box_lo.tolist()),
                     tuple(float(v) for v in tree.box_hi.tolist()))
        self._evaluate = tree.evaluate

    @property
    def domain(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """The tree's box X (the tree clamps a state outside it)."""
        return self._box

    def decide(self, xt: Sequence[float]) -> Decision:
        """Tree lookup: the first move of the leaf's sequence."""
        leaf, clamped = self._evaluate(xt)
        return Decision(self._u[leaf], leaf, self._depth[leaf], clamped, self._feasible[leaf],
                        self._boundary[leaf])

    @classmethod
    def from_config(cls, context: ControllerContext) -> "ExplicitController":
        """The controller of the verified tree (no options)."""
        if context.tree is None:
            raise ControllerError("controller 'explicit' needs a tree artifact (--tree)")
        if context.options:
            raise ControllerError(f"controller 'explicit' takes no options, got {sorted(context.options)}")
        return cls(context.tree)

    def describe(self) -> dict:
        """Regions, depth and problem hash of the tree."""
        t = self.tree
        return {"controller": self.name, "regions": int(t.n_leaves), "depth": int(t.depth),
                "problem_hash": t.problem_hash[:16]}


#: Names added with :func:`register_controller` (``name -> "module:Class"``).
_REGISTERED: dict[str, str] = {}


def _entry_points() -> dict[str, metadata.EntryPoint]:
    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def register_controller(name: str, target: str) -> None:
    """Add (or replace) a name ``-> "module:Class"`` for this process (before the entry points)."""
    if ":" not in target:
        raise ControllerError(f"controller target {target!r} must be 'module:Class'")
    _REGISTERED[name] = target


def known_controllers() -> dict[str, str]:
    """Every selectable name -> ``"module:Class"`` (entry points, then registered names)."""
    out = {name: ep.value for name, ep in _entry_points().items()}
    out.update(_REGISTERED)
    return dict(sorted(out.items()))


def import_target(name: str, target: str, dist: Optional[metadata.Distribution] = None, *,
                  kind: str = "controller", error: type[Exception] = ControllerError,
                  fix: str = "") -> Any:
    """The object ``"module:attr"`` of a registry entry ``name``, imported now.

    An ``ImportError`` becomes ``error``: naming the extra to install when the
    missing module is an optional dependency of ``dist``, else the module that
    cannot be imported and ``fix`` (what to do about it).
    """
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        extra = extra_providing(dist, getattr(exc, "name", None) or "")
        if extra is not None:
            raise error(f"{kind} {name!r} needs the optional package {exc.name!r}, "
                        f"which is not installed: pip install '{extra}'") from None
        raise error(f"{kind} {name!r}: cannot import {module_name} ({exc}){fix}") from None
    try:
        return getattr(module, attr)
    except AttributeError:
        raise error(f"{kind} {name!r}: {module_name} has no {attr}{fix}") from None


def controller_class(name: str) -> type[Controller]:
    """The class of a registered name or ``"module:Class"``, imported now (ControllerError if not)."""
    entry = None if name in _REGISTERED else _entry_points().get(name)
    target = entry.value if entry is not None else _REGISTERED.get(name, name)
    if ":" not in target:
        raise ControllerError(f"unknown controller {name!r}; known: {', '.join(known_controllers())} "
                              "(or give 'module:Class')")
    cls = import_target(name, target, entry.dist if entry is not None else None)
    if not (isinstance(cls, type) and issubclass(cls, Controller)):
        raise ControllerError(f"controller {name!r}: {target} is not a runtime.controllers.Controller")
    return cls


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
