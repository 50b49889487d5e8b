"""The clutch problem's model and cost on another numeric backend (CasADi symbols, floats).

The online MINLP (:mod:`partition_tools.minlp_controller`) needs the model
(25)-(27) and the cost (28) as CasADi expressions. They are not written a
second time: :class:`SymbolicClutch` evaluates the *same Python source* as the
exact problem -- the functions of :mod:`plant_emulator.physics` and the cost
kernels of :mod:`partition_tools.problems.clutch` (``kernel.py_func``, the
function numba compiled) -- re-bound (:func:`rebind`) to a namespace in which
``math`` is the backend's :class:`Ops`. Python arithmetic then builds the
expression graph, as it builds a float for the compiled solver.

Two functions of the physics branch on a *state* with a Python ``if``, which a
symbol cannot pass: the ISO 6358 flow function ``psi`` and the flow direction
of ``orifice_flow``. Only these are stated again, branch-free with
``if_else`` (:func:`psi`, :func:`orifice_flow`; their float instance equals
the physics bit for bit, see ``tests/test_online.py``). The input of the
symbolic model is :class:`Valves`, the supply and exhaust valve openings
(binaries of the MINLP): the valve flow is ``fill * w_v(p_A, FILL) + vent *
w_v(p_A, VENT)`` (exact for binary values, HOLD = both 0).

The numba sample ``simplified_step`` refines sub-steps whose velocity crosses
the friction band (an event-dependent branch); :meth:`SymbolicClutch.sample`
uses plain classical RK4 with ``substeps`` sub-steps, so the MINLP's model
differs slightly from the exact one near velocity reversals.
"""
from __future__ import annotations

import math
import types
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

from plant_emulator import physics
from plant_emulator.params import I_RHO0, I_RLAM, ClutchParams
from plant_emulator.physics import FILL, VENT

from .problem import Problem

__all__ = ["Ops", "FLOAT_OPS", "casadi_ops", "Valves", "psi", "orifice_flow", "rebind", "rk4_step",
           "SymbolicClutch"]


@dataclass(frozen=True)
class Ops:
    """The elementary operations the formulas need, for one numeric backend.

    It stands in for the ``math`` module of the re-bound functions
    (``math.sqrt``, ``math.exp``) and gives the branch-free flow functions
    ``fmin``, ``fmax`` and ``if_else(cond, a, b)``.
    """

    sqrt: Callable
    exp: Callable
    fmin: Callable
    fmax: Callable
    if_else: Callable


FLOAT_OPS = Ops(sqrt=math.sqrt, exp=math.exp, fmin=min, fmax=max, if_else=lambda c, a, b: a if c else b)


def casadi_ops() -> Ops:
    """The CasADi instance of :class:`Ops` (imports casadi)."""
    import casadi as ca

    return Ops(sqrt=ca.sqrt, exp=ca.exp, fmin=ca.fmin, fmax=ca.fmax, if_else=ca.if_else)


class Valves(NamedTuple):
    """The input of the symbolic model: supply (FILL) and exhaust (VENT) valve open, 0 or 1."""

    fill: Any
    vent: Any


# ---------------------------------------------------------------------------
# the two branch-free restatements (physics.psi and physics.orifice_flow)
# ---------------------------------------------------------------------------
def psi(r, b: float, r_lam: float, ops: Ops):
    """ISO 6358 flow function with the laminar band (as ``physics.psi``), branch-free.

    The arguments of sqrt are clamped to the branch's own range so that the
    unselected branches of a symbolic ``if_else`` stay finite (and so do their
    derivatives); in the selected branch the clamps are inactive.
    """
    q_lam = (r_lam - b) / (1.0 - b)
    laminar = math.sqrt(1.0 - q_lam * q_lam) * (1.0 - r) / (1.0 - r_lam)
    q = (ops.fmin(ops.fmax(r, b), r_lam) - b) / (1.0 - b)
    sonic_sub = ops.sqrt(1.0 - q * q)
    return ops.if_else(r <= b, 1.0, ops.if_else(r >= 1.0, 0.0, ops.if_else(r > r_lam, laminar, sonic_sub)))


def orifice_flow(p_src, p_ch, c: float, b: float, prm: Sequence[float], ops: Ops):
    """Mass flow [kg/s] into a chamber at p_ch from a port at p_src (as ``physics.orifice_flow``)."""
    inflow = prm[I_RHO0] * c * psi(p_ch / p_src, b, prm[I_RLAM], ops) * p_src
    outflow = -prm[I_RHO0] * c * psi(p_src / p_ch, b, prm[I_RLAM], ops) * p_ch
    return ops.if_else(p_src >= p_ch, inflow, outflow)


# ---------------------------------------------------------------------------
# re-binding Python source to another backend
# ---------------------------------------------------------------------------
def rebind(fn: Callable, namespace: dict) -> types.FunctionType:
    """The plain Python function behind ``fn`` (a numba dispatcher's ``py_func``) with
    ``namespace`` as its globals: its global names (``math``, the functions it calls)
    are looked up there."""
    py = getattr(fn, "py_func", fn)
    return types.FunctionType(py.__code__, namespace, py.__name__, py.__defaults__, py.__closure__)


def _rebound_physics(ops: Ops) -> dict:
    """The namespace of :mod:`plant_emulator.physics` with every function re-bound to ``ops``,
    the branch-free flow functions, and a valve flow that also takes :class:`Valves`."""
    ns = dict(vars(physics))
    ns["math"] = ops
    for name, obj in vars(physics).items():
        py = getattr(obj, "py_func", obj)
        if isinstance(py, types.FunctionType) and py.__module__ == physics.__name__:
            ns[name] = rebind(py, ns)
    ns["psi"] = lambda r, b, r_lam: psi(r, b, r_lam, ops)
    ns["orifice_flow"] = lambda p_src, p_ch, c, b, prm: orifice_flow(p_src, p_ch, c, b, prm, ops)
    one_valve = ns["valve_flow"]

    def valve_flow(p_a, u, prm):
        if isinstance(u, Valves):
            return u.fill * one_valve(p_a, FILL, prm) + u.vent * one_valve(p_a, VENT, prm)
        return one_valve(p_a, u, prm)

    ns["valve_flow"] = valve_flow
    return ns


def rk4_step(f: Callable, x: tuple, h: float) -> tuple:
    """One classical RK4 step of h for dx/dt = f(*x) (x a tuple)."""
    k1 = f(*x)
    k2 = f(*(xi + 0.5 * h * ki for xi, ki in zip(x, k1)))
    k3 = f(*(xi + 0.5 * h * ki for xi, ki in zip(x, k2)))
    k4 = f(*(xi + h * ki for xi, ki in zip(x, k3)))
    return tuple(xi + h / 6.0 * (a + 2.0 * b + 2.0 * c + d) for xi, a, b, c, d in zip(x, k1, k2, k3, k4))


# ---------------------------------------------------------------------------
# the clutch problem on a backend
# ---------------------------------------------------------------------------
class SymbolicClutch:
    """Model (25)-(27) and cost (28) of a clutch :class:`Problem` on the backend ``ops``.

    States are ``[y, v, p_A]`` (sequences of backend values), inputs an
    integer valve state or :class:`Valves`, ``xt`` the parameter vector x~.
    ``substeps``: RK4 sub-steps of :meth:`sample` (default: the problem's).
    ``params`` are the plant's :class:`ClutchParams`, ``prm`` packed as floats.
    """

    def __init__(self, problem: Problem, ops: Ops = FLOAT_OPS, substeps: int | None = None) -> None:
        self.ops = ops
        self.params = ClutchParams.from_mapping(problem.plant)
        self.prm = [float(v) for v in self.params.as_array()]
        self.theta = [float(v) for v in problem.theta]
        self.Ts = float(problem.Ts)
        self.substeps = int(problem.spec["substeps"] if substeps is None else substeps)
        ns = _rebound_physics(ops)
        self._rhs, self._valve_flow = ns["simplified_rhs"], ns["valve_flow"]
        kernels = problem.kernels

        def cost_kernel(k: Callable) -> Callable:
            py = k.py_func
            return rebind(py, {**py.__globals__, "math": ops, "valve_flow": self._valve_flow})

        self._init = cost_kernel(kernels.init)
        self._stage_state = cost_kernel(kernels.stage_state)
        self._stage_input = cost_kernel(kernels.stage_input)
        self._terminal = cost_kernel(kernels.terminal)

    def valve_flow(self, p_a, u):
        """w_v(p_A, u) of (22)-(24) [kg/s] (``physics.valve_flow``)."""
        return self._valve_flow(p_a, u, self.prm)

    def rhs(self, y, v, p_a, u) -> tuple:
        """(dy, dv, dp_A) of (25)-(27) (``physics.simplified_rhs``)."""
        return self._rhs(y, v, p_a, u, self.prm)

    def sample(self, y, v, p_a, u) -> tuple:
        """The state after one sample Ts: ``substeps`` classical RK4 steps."""
        x, h = (y, v, p_a), self.Ts / self.substeps
        for _ in range(self.substeps):
            x = rk4_step(lambda y_, v_, p_: self.rhs(y_, v_, p_, u), x, h)
        return x

    def initial_state(self, xt) -> list:
        """s_0(x~) = [r - e, v, p_A] (the problem's ``init`` kernel)."""
        s = [None, None, None]
        self._init(xt, self.theta, s)
        return s

    def stage_state(self, s, xt):
        """l_s(s): the tracking part of the stage cost (28)."""
        return self._stage_state(s, xt, self.theta)

    def stage_input(self, s, u, xt):
        """l_u(s, u): the valve-flow part of the stage cost (28)."""
        return self._stage_input(s, u, xt, self.theta)

    def terminal(self, s, xt):
        """l_N(s): the terminal cost of (28)."""
        return self._terminal(s, xt, self.theta)
