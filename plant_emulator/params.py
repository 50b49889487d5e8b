"""The clutch actuator parameter set (one source for every model in the project).

Defaults are those of ``shared/clutch-parameters.md``; :data:`PARAMETER_STATUS`
marks each as sourced, derived or estimate. All values are SI. Every way of
building a :class:`ClutchParams` (constructor, mapping, TOML) is validated by
``__post_init__``: finite numbers, physical ranges (:data:`POSITIVE`,
:data:`NON_NEGATIVE`, :data:`RATIOS`) and the geometry of the chambers.
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, fields
from typing import Mapping

import numpy as np

from qempc.tomlconf import Table

from ._toml import dataclass_from_table, is_finite_number, read_table
from .errors import ParameterError

__all__ = ["ClutchParams", "ParameterError", "PARAMETER_STATUS", "N_PARAMS", "CLUTCH_FILE_TABLES"]

#: Fields that must be > 0: masses, areas, pressures, temperature, gas constant,
#: volumes, density, conductances, friction force, stiffness and smoothing widths.
POSITIVE = ("M", "A_A", "A_B", "P_0", "P_S", "T_0", "R", "V_A0", "V_B0", "rho_0",
            "C_v_in", "C_v_out", "C_r", "F_C", "K_z", "sigma_full", "sigma_mpc")
#: Fields that must be >= 0: load coefficients, damping and the valve delay.
NON_NEGATIVE = ("K_l", "L_l", "M_l", "D_v", "D_zdot", "valve_delay")
#: Critical pressure ratios, in (0, 1).
RATIOS = ("B_v_in", "B_v_out", "B_r")
#: Top-level tables of a clutch config file (``configs/clutch.toml``): ``[plant]`` is
#: read here, the others belong to the offline problem definition.
CLUTCH_FILE_TABLES = ("plant", "problem", "tolerance", "builder")


@dataclass(frozen=True)
class ClutchParams:
    """Physical parameters of the electropneumatic clutch actuator (SI units).

    Validated on construction (finite numbers, physical ranges, chamber geometry).

    :raises ParameterError: naming the field that is not a finite number, out
        of its range or inconsistent with the geometry.

    >>> prm = ClutchParams().as_array()  # what the physics functions take
    >>> prm.shape == (N_PARAMS,), prm.dtype
    (True, dtype('float64'))
    >>> ClutchParams().replace(M=12.0).M
    12.0
    >>> ClutchParams(M=-1.0)
    Traceback (most recent call last):
    ...
    plant_emulator.errors.ParameterError: M: must be > 0, got -1.0
    """

    M: float = 10.0  #: piston + rod mass [kg]
    A_A: float = 0.0123  #: chamber A area [m^2]
    A_B: float = 0.0115  #: chamber B area [m^2]
    P_0: float = 1.013e5  #: ambient pressure [Pa]
    P_S: float = 9.5e5  #: supply pressure, absolute [Pa]
    T_0: float = 298.0  #: air temperature [K]
    R: float = 287.0  #: gas constant of air [J/(kg K)]
    V_A0: float = 1.48e-4  #: dead volume of chamber A [m^3]
    V_B0: float = 4.0e-4  #: dead volume of chamber B [m^3]
    K_l: float = 4000.0  #: clutch load amplitude [N]
    L_l: float = 500.0  #: clutch load exponential rate [1/m]
    M_l: float = 20000.0  #: clutch load linear slope [N/m]
    D_v: float = 2000.0  #: viscous friction [N s/m]
    rho_0: float = 1.185  #: ISO 6358 reference density [kg/m^3]
    C_v_in: float = 1.107e-8  #: supply valve sonic conductance [m^3/(s Pa)]
    C_v_out: float = 1.107e-8  #: exhaust valve sonic conductance [m^3/(s Pa)]
    B_v_in: float = 0.5  #: supply valve critical pressure ratio [-]
    B_v_out: float = 0.5  #: exhaust valve critical pressure ratio [-]
    C_r: float = 5e-8  #: chamber B vent sonic conductance [m^3/(s Pa)]
    B_r: float = 0.5  #: chamber B vent critical pressure ratio [-]
    F_C: float = 200.0  #: Coulomb friction [N]
    K_z: float = 2e6  #: LuGre asperity stiffness [N/m]
    D_zdot: float = 300.0  #: LuGre micro-damping [N s/m]
    sigma_full: float = 1e-3  #: |v| smoothing in the full model [m/s]
    sigma_mpc: float = 5e-3  #: friction smoothing in the 3rd-order model [m/s]
    y_stop_min: float = 0.0  #: lower mechanical end stop [m]
    y_stop_max: float = 0.030  #: upper mechanical end stop [m]
    valve_delay: float = 0.005  #: valve switching delay [s]
    r_laminar: float = 0.995  #: pressure ratio above which psi is linear (laminar band) [-]

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not is_finite_number(value):
                raise ParameterError(f"{f.name}: must be a finite number, got {value!r}")
            object.__setattr__(self, f.name, float(value))
        self._check_ranges()
        self._check_geometry()

    def _check_ranges(self) -> None:
        """Each field in its physical range (:data:`POSITIVE`, :data:`NON_NEGATIVE`, :data:`RATIOS`)."""
        for name in POSITIVE:
            if getattr(self, name) <= 0.0:
                raise ParameterError(f"{name}: must be > 0, got {getattr(self, name)!r}")
        for name in NON_NEGATIVE:
            if getattr(self, name) < 0.0:
                raise ParameterError(f"{name}: must be >= 0, got {getattr(self, name)!r}")
        for name in RATIOS:
            if not 0.0 < getattr(self, name) < 1.0:
                raise ParameterError(f"{name}: critical pressure ratio must be in (0, 1), got {getattr(self, name)!r}")
        if not max(self.B_v_in, self.B_v_out, self.B_r) < self.r_laminar < 1.0:
            raise ParameterError(f"r_laminar: must lie between the critical ratios and 1, got {self.r_laminar!r}")

    def _check_geometry(self) -> None:
        """Supply above ambient, end stops ordered, both chamber volumes positive over the stroke."""
        if self.P_S <= self.P_0:
            raise ParameterError(f"P_S: supply pressure {self.P_S} Pa must exceed ambient P_0 = {self.P_0} Pa")
        if self.y_stop_max <= self.y_stop_min:
            raise ParameterError("y_stop_max: upper end stop must lie above y_stop_min")
        if self.V_B0 - self.A_B * self.y_stop_max <= 0.0:
            raise ParameterError(f"V_B0: dead volume of chamber B ({self.V_B0} m^3) must exceed "
                                 f"A_B x y_stop_max = {self.A_B * self.y_stop_max} m^3")
        if self.V_A0 + self.A_A * min(self.y_stop_min, -0.005) <= 0.0:
            raise ParameterError("V_A0: chamber A volume becomes non-positive inside the model range")

    @property
    def A_0(self) -> float:
        """Piston area difference A_B - A_A [m^2] (derived)."""
        return self.A_B - self.A_A

    @property
    def w_span(self) -> float:
        """Flow normalisation of cost (28): w_max - w_min = 2 rho_0 C_v P_S [kg/s]."""
        return self.rho_0 * (self.C_v_in + self.C_v_out) * self.P_S

    def as_array(self) -> np.ndarray:
        """Parameters packed for the compiled physics, shape (N_PARAMS,), order of the fields."""
        return np.array([getattr(self, f.name) for f in fields(self)], dtype=np.float64)

    def as_dict(self) -> dict[str, float]:
        """The fields as a plain dict (field order), e.g. for the artifact's problem hash."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def replace(self, **changes: float) -> "ClutchParams":
        """A copy with some fields changed (validated again).

        :raises ParameterError: if a changed value is invalid.
        :raises TypeError: for a name that is not a field.
        """
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_mapping(cls, values: Mapping[str, float]) -> "ClutchParams":
        """Build from a mapping of field names (missing: defaults).

        :raises ParameterError: for an unknown name or an invalid value.
        """
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ParameterError(f"unknown clutch parameter(s): {', '.join(unknown)}")
        return cls(**dict(values))

    @classmethod
    def from_table(cls, table: Table) -> "ClutchParams":
        """From a :class:`qempc.tomlconf.Table` (missing keys: defaults).

        :raises ConfigError: (the table's error class) for an unknown key or an
            invalid value, naming file, table and key.
        """
        return dataclass_from_table(cls, table)

    @classmethod
    def from_toml(cls, path: str | os.PathLike, table: str = "plant", *,
                  strict: bool = False) -> "ClutchParams":
        """Load the ``[plant]`` table of a TOML file (missing keys: defaults).

        ``strict=False``: a missing table reads as the defaults. ``strict=True``
        (what ``qempc-plant --config`` uses): the file must hold ``[plant]`` and no
        table outside :data:`CLUTCH_FILE_TABLES`.

        :raises ParameterError: if the file is missing or not valid TOML, for
            an unknown key or an invalid value, and (``strict=True``) for a
            missing ``[plant]`` or an unexpected table; messages name the file,
            the table and the field.
        """
        allowed = CLUTCH_FILE_TABLES if strict else None
        return cls.from_table(read_table(path, table, "clutch parameter", ParameterError,
                                         allowed=allowed))


#: Index of every field in :meth:`ClutchParams.as_array` (compile-time constants for numba).
_NAMES = [f.name for f in fields(ClutchParams)]
N_PARAMS = len(_NAMES)
(I_M, I_AA, I_AB, I_P0, I_PS, I_T0, I_R, I_VA0, I_VB0, I_KL, I_LL, I_ML, I_DV, I_RHO0,
 I_CVIN, I_CVOUT, I_BVIN, I_BVOUT, I_CR, I_BR, I_FC, I_KZ, I_DZ, I_SIGF, I_SIGM,
 I_YMIN, I_YMAX, I_VDELAY, I_RLAM) = range(N_PARAMS)

#: Provenance of each default (shared/clutch-parameters.md).
PARAMETER_STATUS: dict[str, str] = {
    "M": "sourced", "A_A": "sourced", "A_B": "sourced", "P_0": "sourced", "P_S": "sourced",
    "T_0": "sourced", "R": "sourced", "V_A0": "sourced", "V_B0": "estimate", "K_l": "sourced",
    "L_l": "sourced", "M_l": "sourced", "D_v": "sourced", "rho_0": "sourced (ISO 6358)",
    "C_v_in": "derived", "C_v_out": "derived", "B_v_in": "estimate", "B_v_out": "estimate",
    "C_r": "estimate", "B_r": "estimate", "F_C": "estimate", "K_z": "estimate",
    "D_zdot": "estimate", "sigma_full": "estimate", "sigma_mpc": "estimate",
    "y_stop_min": "estimate", "y_stop_max": "estimate", "valve_delay": "estimate",
    "r_laminar": "estimate (numerical)",
}
assert set(PARAMETER_STATUS) == set(_NAMES)
assert set(POSITIVE + NON_NEGATIVE + RATIOS) <= set(_NAMES)
