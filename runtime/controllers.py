"""Controllers: the abstract base, the explicit (tree) controller and the registry.

Like python-can's ``BusABC`` and its interface registry: :class:`Controller`
is the abstract base; implementations are found by *name* through the
entry-point group ``qempc.controllers`` (:data:`ENTRY_POINT_GROUP`; each
installed package registers its own controllers there, the runtime names no
other package) and imported only when selected (:func:`controller_class`).
A configuration may also give ``"package.module:Class"`` directly, and
:func:`register_controller` adds a name at run time (:data:`REGISTRY`, a
:class:`runtime.registry.Registry`). An entry point whose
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
and, for controllers whose class says :attr:`Controller.requires_tree`, the
verified tree artifact);
:func:`create_controller` does the whole chain with clear errors.
"""
from __future__ import annotations

import abc
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Optional

from .artifact import load_tree
from .config import ControllerSettings, ProblemConfig
from .errors import ControllerError
from .hashing import problem_hash
from .registry import Registry
from .signing import TrustedKeys
from .tree import LEAF_BOUNDARY, TreeArtifact

__all__ = ["Decision", "Controller", "ExplicitController", "ControllerContext", "ENTRY_POINT_GROUP", "REGISTRY",
           "register_controller", "known_controllers", "controller_class", "create_controller", "load_constant_tree",
           "NO_LEAF"]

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

    problem: Optional[ProblemConfig] = None
    options: dict[str, Any] = field(default_factory=dict)
    tree: Optional[TreeArtifact] = None
    tree_path: Optional[str] = None
    #: the keys a tree named in the options must be signed by (None: no signature required)
    trusted: Optional[TrustedKeys] = None


class Controller(abc.ABC):
    """Abstract base of every controller (explicit tree, relay, online exact/MINLP)."""

    #: registry name
    name: str = "controller"
    #: whether the controller needs a tree artifact: :func:`create_controller` refuses to build it
    #: without one, and the test bench gives it the tree of a comparison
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
        """Build from a context; the default passes the options as keyword arguments.

        :raises ControllerError: if the class does not take the options.
        """
        try:
            return cls(**context.options)
        except TypeError as exc:
            raise ControllerError(f"controller {cls.name!r}: bad options {sorted(context.options)}: {exc}") from exc

    def describe(self) -> dict:
        """A small JSON-able description (logged at start)."""
        return {"controller": self.name}


class _Leaves:
    """The leaf records of one tree as Python lists: a decision is a descent plus list reads."""

    def __init__(self, tree: TreeArtifact, offset: int = 0) -> None:
        self.u = [int(v) for v in tree.leaf_sequence[:, 0].tolist()]
        self.feasible = [bool(v) for v in tree.leaf_feasible.tolist()]
        self.boundary = [bool(v) for v in (tree.leaf_status == LEAF_BOUNDARY).tolist()]
        depth = getattr(tree, "leaf_depth", None)
        self.depth = [int(v) for v in depth.tolist()] if depth is not None else [int(tree.depth)] * len(self.u)
        self.offset = offset
        self.evaluate = tree.evaluate

    def decide(self, xt: Sequence[float]) -> Decision:
        leaf, clamped = self.evaluate(xt)
        return Decision(self.u[leaf], leaf + self.offset, self.depth[leaf], clamped, self.feasible[leaf],
                        self.boundary[leaf])


class ExplicitController(Controller):
    """The explicit approximate MPC: k-d tree lookup, u = first move of the leaf's sequence.

    ``tree`` is a :class:`runtime.tree.TreeArtifact` (verify it against the
    problem with :func:`load_tree` first).

    With reference preview (x~ = [e, v, p_A, r, dr]) a second tree may be given,
    ``constant_tree`` (option ``[controller.explicit] constant_tree = PATH``): the tree of the
    same problem without preview. Where dr = 0 (no change of the reference within the preview
    horizon, or no usable preview: the fallback) the two problems are the same, and the
    4-D tree resolves that slice with all its levels, where the 5-D tree spends some of them
    on dr. Its leaves are reported after the preview tree's (``leaf + regions``).
    """

    name = "explicit"
    requires_tree = True

    def __init__(self, tree: TreeArtifact, constant_tree: Optional[TreeArtifact] = None) -> None:
        self.tree = tree
        self.constant_tree = constant_tree
        self._box = (tuple(float(v) for v in tree.box_lo.tolist()),
                     tuple(float(v) for v in tree.box_hi.tolist()))
        leaves = _Leaves(tree)
        self._decide: Callable[[Sequence[float]], Decision] = leaves.decide
        if constant_tree is not None:
            flat = _Leaves(constant_tree, offset=tree.n_leaves)
            n = constant_tree.n_dim

            def on_slice(xt: Sequence[float]) -> Decision:
                return flat.decide(xt[:n]) if xt[n] == 0.0 else leaves.decide(xt)

            self._decide = on_slice

    @property
    def domain(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """The tree's box X (the tree clamps a state outside it)."""
        return self._box

    def decide(self, xt: Sequence[float]) -> Decision:
        """Tree lookup: the first move of the leaf's sequence (at dr = 0 the constant tree's)."""
        return self._decide(xt)

    @classmethod
    def from_config(cls, context: ControllerContext) -> "ExplicitController":
        """The controller of the verified tree; option ``constant_tree`` (a preview problem only).

        :raises ControllerError: without a tree, or for an unknown option.
        :raises ArtifactError: a ``constant_tree`` that cannot be read, is not signed by a trusted
            key (with trusted keys) or is not the tree of the problem without preview.
        """
        if context.tree is None:
            raise ControllerError("controller 'explicit' needs a tree artifact (--tree)")
        options = dict(context.options)
        path = options.pop("constant_tree", None)
        if options:
            raise ControllerError(f"controller 'explicit' takes only the option constant_tree, got {sorted(options)}")
        if path is None:
            return cls(context.tree)
        if not isinstance(path, str) or not path:
            raise ControllerError("[controller.explicit] constant_tree: expected the path of a tree artifact")
        return cls(context.tree, load_constant_tree(path, context.tree, context.problem, context.trusted))

    def describe(self) -> dict:
        """Regions, depth and problem hash of the tree (and of the constant-reference tree)."""
        t = self.tree
        out = {"controller": self.name, "regions": int(t.n_leaves), "depth": int(t.depth),
               "problem_hash": t.problem_hash[:16]}
        if self.constant_tree is not None:
            c = self.constant_tree
            out["constant_tree"] = {"regions": int(c.n_leaves), "depth": int(c.depth),
                                    "problem_hash": c.problem_hash[:16]}
        return out


#: the [problem] keys of a preview problem that its constant-reference problem does not have
_PREVIEW_KEYS = ("preview", "preview_samples")


def load_constant_tree(path: str | Path, tree: TreeArtifact, problem: Optional[ProblemConfig],
                       trusted: Optional[TrustedKeys] = None) -> TreeArtifact:
    """The tree of ``problem`` without its preview, checked against the preview ``tree``: the
    problem hash of the same ``[plant]`` and ``[problem]`` tables without ``preview``,
    ``preview_samples`` and the box's last (dr) entry; the same box on the other axes.

    :raises ControllerError: if ``problem`` has no preview.
    :raises ArtifactError: as :meth:`TreeArtifact.load`, or for a tree of another problem.
    """
    if problem is None or not problem.has_preview:
        raise ControllerError("[controller.explicit] constant_tree: only for a problem with reference preview "
                              "(x~ = [e, v, p_A, r, dr])")
    flat = TreeArtifact.load(path, trusted)
    table = {k: v for k, v in problem.problem.items() if k not in _PREVIEW_KEYS}
    for key in ("box_lo", "box_hi"):
        table[key] = list(table[key])[:-1]
    expected = problem_hash(problem.plant, table)
    n = tree.n_dim - 1
    flat.check_matches(problem_hash=expected, box=(tree.box_lo[:n], tree.box_hi[:n]), levels=tree.levels,
                       horizon=tree.horizon)
    return flat


def _unknown(name: str, known: Mapping[str, str]) -> str:
    return f"unknown controller {name!r}; known: {', '.join(known)} (or give 'module:Class')"


#: The controllers selectable by name (:mod:`runtime.registry`).
REGISTRY = Registry(ENTRY_POINT_GROUP, "controller", ControllerError, _unknown)


def register_controller(name: str, target: str) -> None:
    """Add (or replace) a name ``-> "module:Class"`` for this process (before the entry points).

    :raises ControllerError: ``target`` is not ``"module:Class"``
    """
    REGISTRY.register(name, target)


def known_controllers() -> dict[str, str]:
    """Every selectable name -> ``"module:Class"`` (entry points, then registered names)."""
    return REGISTRY.known()


def _not_a_controller(obj: Any) -> Optional[str]:
    ok = isinstance(obj, type) and issubclass(obj, Controller)
    return None if ok else "is not a runtime.controllers.Controller"


def controller_class(name: str) -> type[Controller]:
    """The class of a registered name or ``"module:Class"``, imported now.

    :raises ControllerError: unknown name, import failure, or not a :class:`Controller`
    """
    return REGISTRY.load(name, _not_a_controller)


def create_controller(settings: ControllerSettings, problem: ProblemConfig,
                      tree_path: str | Path | None = None, trusted: TrustedKeys | None = None) -> Controller:
    """Build the configured controller.

    Loads and verifies the tree when the controller requires one (or when a
    path is given, for controllers that can use it); with ``trusted`` keys only a tree
    signed by one of them.

    :raises ControllerError: unknown name, no tree for a controller that needs one, bad options
    :raises ArtifactError: the tree cannot be read, does not belong to ``problem`` or (with
        ``trusted``) is not signed by a trusted key (:class:`~runtime.errors.SignatureError`)
    """
    cls = controller_class(settings.name)
    tree = None
    if tree_path is not None:
        tree = load_tree(tree_path, problem, trusted)
    elif cls.requires_tree:
        raise ControllerError(f"controller {settings.name!r} needs a tree artifact (--tree)")
    options = dict(settings.options.get(settings.name, {})) if settings.options else {}
    ctx = ControllerContext(problem=problem, options=options, tree=tree,
                            tree_path=None if tree_path is None else str(tree_path), trusted=trusted)
    controller = cls.from_config(ctx)
    if not isinstance(controller, Controller):
        raise ControllerError(f"controller {settings.name!r}: from_config returned {type(controller).__name__}")
    return controller
