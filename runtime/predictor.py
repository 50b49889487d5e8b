"""Valve-delay compensation: the predictor registry and its use in "build the state".

A valve command sent now acts ``delay`` s later (the valves' switching delay,
``[plant] valve_delay``); until then the valves do what the command *in flight*
says (the last ``ValveCommand`` sent). The loop therefore predicts the state
``(y, v, p_A)`` over the delay with that command and gives the controller x~
at the predicted state (:attr:`runtime.controllers.Controller.predicts_delay`;
the record keeps the measured state, the prediction in its own columns).

The model is found by *name* in the entry-point group ``qempc.predictors``
(:data:`ENTRY_POINT_GROUP`; ``clutch`` is the clutch's 3rd-order design model,
registered by the package that owns it), or given as ``"module:Class"``; the
runtime names no other package. A predictor class provides (:class:`Predictor`):

- ``from_plant_table(plant) -> predictor`` (the ``[plant]`` table of the problem file; with
  ``[predictor] scheme`` / ``substeps`` / ``refine`` set, also those as keyword arguments);
- ``predict(y, v, p_a, u, duration) -> (y, v, p_a)``;
- ``valve_delay`` (s): the default prediction horizon.

It must do its compiling / allocating at construction (the loop calls
``predict`` once more there, as a warm-up), not in the first control cycle.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, Optional, Protocol, runtime_checkable

from .config import PredictorSettings, ProblemConfig
from .errors import RuntimeConfigError
from .registry import Registry

__all__ = ["ENTRY_POINT_GROUP", "REGISTRY", "Predictor", "PredictorClass", "DelayCompensation", "known_predictors",
           "predictor_class", "create_compensation"]

#: Entry-point group of the predictors that can be selected by name (``[predictor] name``).
ENTRY_POINT_GROUP = "qempc.predictors"

_FIX = ('; install the package that provides it (e.g. pip install -e . in the qempc source tree) or '
        'switch the compensation off with [predictor] name = "none"')


@runtime_checkable
class Predictor(Protocol):
    """What the loop needs of a predictor (see the module doc)."""

    valve_delay: float

    def predict(self, y: float, v: float, p_a: float, u: int, duration: float) -> tuple[float, float, float]:
        """``(y, v, p_A)`` after ``duration`` s with valve state ``u``."""


class PredictorClass(Protocol):
    """What the registry gives for a predictor name: a constructor from the ``[plant]`` table."""

    def from_plant_table(self, plant: Mapping[str, Any]) -> Predictor:
        """The predictor of a problem file's ``[plant]`` table."""


def _unknown(name: str, known: Mapping[str, str]) -> str:
    listed = ", ".join(known) or "(none registered: is the qempc package installed?)"
    return (f"[predictor] name: unknown predictor {name!r}; known: {listed}, or 'none', or "
            f"'module:Class'{_FIX if not known else ''}")


#: The predictors selectable by name (:mod:`runtime.registry`).
REGISTRY = Registry(ENTRY_POINT_GROUP, "[predictor]", RuntimeConfigError, _unknown, fix=_FIX)


def known_predictors() -> dict[str, str]:
    """Every selectable name -> ``"module:Class"`` (the entry points of :data:`ENTRY_POINT_GROUP`)."""
    return REGISTRY.known()


def _no_constructor(obj: Any) -> Optional[str]:
    return None if callable(getattr(obj, "from_plant_table", None)) else "has no from_plant_table(plant) constructor"


def predictor_class(name: str) -> PredictorClass:
    """The class of an entry-point name or ``"module:Class"``, imported now.

    :raises RuntimeConfigError: unknown name, import failure, or no ``from_plant_table``
    """
    return REGISTRY.load(name, _no_constructor)


class DelayCompensation:
    """A predictor bound to a delay: ``predict(y, v, p_a, u)`` over :attr:`delay` s.

    :param predictor: a :class:`Predictor`.
    :param delay: prediction horizon [s], 0 <= delay <= ``ts`` (None: the predictor's ``valve_delay``).
    :param ts: the sampling time; one command in flight covers at most one sample.
    :param name: for messages and :meth:`describe`.
    :param options: the ``[predictor]`` options the predictor was built with (``scheme`` etc.),
        for :meth:`describe`; empty for the defaults.
    :raises RuntimeConfigError: if ``predictor`` has no ``predict`` or the delay is not a finite
        number in [0, ``ts``].
    """

    __slots__ = ("predictor", "delay", "name", "options", "_predict")

    def __init__(self, predictor: Predictor, delay: Optional[float], ts: float, name: str = "predictor",
                 options: Optional[Mapping[str, Any]] = None) -> None:
        if not callable(getattr(predictor, "predict", None)):
            raise RuntimeConfigError(f"[predictor] {name!r}: {type(predictor).__name__} has no predict()")
        if delay is None:
            delay = getattr(predictor, "valve_delay", None)
            where = f"the valve_delay of predictor {name!r}"
        else:
            where = "[predictor] delay"
        if isinstance(delay, bool) or not isinstance(delay, (int, float)) or not math.isfinite(delay):
            raise RuntimeConfigError(f"{where}: expected a finite number of seconds, got {delay!r}")
        if not 0.0 <= delay <= ts:
            raise RuntimeConfigError(f"{where}: {delay!r} s must be in [0, Ts = {ts} s] (one command in flight)")
        self.predictor = predictor
        self.delay = float(delay)
        self.name = name
        self.options = dict(options or {})
        self._predict = predictor.predict

    def predict(self, y: float, v: float, p_a: float, u: int) -> tuple[float, float, float]:
        """The state :attr:`delay` s ahead with valve state ``u``."""
        return self._predict(y, v, p_a, u, self.delay)

    def warm_up(self, y: float, p_a: float, u: int) -> None:
        """One prediction (outside the loop), so the first control cycle compiles nothing."""
        self._predict(y, 0.0, p_a, u, self.delay)

    def describe(self) -> dict:
        """Name and delay, and the options (``scheme`` etc.) only when set (the default is unchanged)."""
        info: dict = {"predictor": self.name, "delay_s": self.delay}
        if self.options:
            info["options"] = dict(self.options)
        return info


def create_compensation(settings: PredictorSettings, problem: ProblemConfig) -> Optional[DelayCompensation]:
    """The configured delay compensation (None for ``name = "none"``).

    Loads the predictor class by name, builds it from ``problem.plant`` and
    checks the delay.

    :raises RuntimeConfigError: for an unknown or unloadable predictor, a ``[plant]`` it refuses
        or a bad delay, naming the fix.
    """
    if not settings.enabled:
        return None
    cls = predictor_class(settings.name)
    options = settings.options()  # scheme / substeps / refine: passed only when set
    try:
        predictor = cls.from_plant_table(problem.plant, **options)
    except RuntimeConfigError:
        raise
    except Exception as exc:  # the predictor's own validation error (e.g. a bad [plant] value)
        with_options = "".join(f", {k} = {v!r}" for k, v in options.items())
        raise RuntimeConfigError(f"[predictor] {settings.name!r}: cannot be built from [plant] of "
                                 f"{problem.source}{' with [predictor]' + with_options[1:] if options else ''}: "
                                 f"{exc}") from exc
    return DelayCompensation(predictor, settings.delay, problem.Ts, settings.name, options)
