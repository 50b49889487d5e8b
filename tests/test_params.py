"""ClutchParams: defaults of shared/clutch-parameters.md, TOML loading, validation."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from plant_emulator import params as P
from plant_emulator.params import PARAMETER_STATUS, ClutchParams, ParameterError

from support import CLUTCH_TOML, ROOT

#: The table of shared/clutch-parameters.md, transcribed (SI): field -> (value, status).
TABLE: dict[str, tuple[float, str]] = {
    "M": (10.0, "sourced"),
    "A_A": (0.0123, "sourced"),
    "A_B": (0.0115, "sourced"),
    "P_0": (1.013e5, "sourced"),
    "P_S": (9.5e5, "sourced"),
    "T_0": (298.0, "sourced"),
    "R": (287.0, "sourced"),
    "V_A0": (1.48e-4, "sourced"),
    "K_l": (4000.0, "sourced"),
    "L_l": (500.0, "sourced"),
    "M_l": (20000.0, "sourced"),
    "D_v": (2000.0, "sourced"),
    "rho_0": (1.185, "sourced (ISO 6358)"),
    "C_v_in": (1.107e-8, "derived"),
    "C_v_out": (1.107e-8, "derived"),
    "B_v_in": (0.5, "estimate"),
    "B_v_out": (0.5, "estimate"),
    "V_B0": (4.0e-4, "estimate"),
    "C_r": (5e-8, "estimate"),
    "B_r": (0.5, "estimate"),
    "F_C": (200.0, "estimate"),
    "K_z": (2e6, "estimate"),
    "D_zdot": (300.0, "estimate"),
    "sigma_full": (1e-3, "estimate"),
    "sigma_mpc": (5e-3, "estimate"),
    "y_stop_min": (0.0, "estimate"),
    "y_stop_max": (0.030, "estimate"),
    "valve_delay": (0.005, "estimate"),
}


def test_defaults_equal_the_parameter_table() -> None:
    p = ClutchParams()
    for name, (value, status) in TABLE.items():
        assert getattr(p, name) == value, name
        assert PARAMETER_STATUS[name] == status, name
    # the only field outside the table: the laminar band of psi ("above about 0.995")
    assert set(p.as_dict()) - set(TABLE) == {"r_laminar"}
    assert p.r_laminar == 0.995
    assert PARAMETER_STATUS["r_laminar"].startswith("estimate")


def test_derived_values() -> None:
    p = ClutchParams()
    assert p.A_0 == pytest.approx(-8.0e-4, rel=1e-12)
    # C_v derived from the orifice: choked mass flow rho_0 C_v P_S = 0.01246 kg/s at P_S
    assert p.rho_0 * p.C_v_in * p.P_S == pytest.approx(0.01246, abs=5e-6)
    assert p.w_span == pytest.approx(2 * p.rho_0 * p.C_v_in * p.P_S, rel=1e-12)
    # V_B0 exceeds A_B x stroke (3.45e-4 m^3)
    assert p.V_B0 > p.A_B * (p.y_stop_max - p.y_stop_min)


def test_as_array_follows_the_index_constants() -> None:
    p = ClutchParams()
    a = p.as_array()
    assert a.dtype == np.float64 and a.shape == (P.N_PARAMS,)
    for index, name in [(P.I_M, "M"), (P.I_AA, "A_A"), (P.I_AB, "A_B"), (P.I_P0, "P_0"),
                        (P.I_PS, "P_S"), (P.I_VB0, "V_B0"), (P.I_FC, "F_C"), (P.I_KZ, "K_z"),
                        (P.I_SIGF, "sigma_full"), (P.I_SIGM, "sigma_mpc"), (P.I_YMIN, "y_stop_min"),
                        (P.I_YMAX, "y_stop_max"), (P.I_VDELAY, "valve_delay"), (P.I_RLAM, "r_laminar")]:
        assert a[index] == getattr(p, name), name
    assert list(p.as_dict().values()) == a.tolist()


def test_from_toml_equals_defaults() -> None:
    assert ClutchParams.from_toml(CLUTCH_TOML) == ClutchParams()
    assert ClutchParams.from_toml(str(CLUTCH_TOML)).as_array().tolist() == ClutchParams().as_array().tolist()


def test_from_toml_partial_and_missing_table(tmp_path: Path) -> None:
    f = tmp_path / "p.toml"
    f.write_text("[plant]\nF_C = 150\n[problem]\nR = 0.1\n")
    p = ClutchParams.from_toml(f)
    assert p.F_C == 150.0 and isinstance(p.F_C, float)
    assert p.R == 287.0  # [problem] R (a weight) does not leak into the gas constant
    f.write_text("[problem]\nTs = 0.01\n")
    assert ClutchParams.from_toml(f) == ClutchParams()


@pytest.mark.parametrize("changes, field", [
    ({"A_A": -0.0123}, "A_A"),
    ({"A_B": 0.0}, "A_B"),
    ({"P_S": 1.013e5}, "P_S"),
    ({"P_S": 0.9e5}, "P_S"),
    ({"V_B0": 3.0e-4}, "V_B0"),
    ({"M": "10"}, "M"),
    ({"K_z": True}, "K_z"),
    ({"F_C": math.nan}, "F_C"),
    ({"B_v_in": 1.0}, "B_v_in"),
    ({"D_v": -1.0}, "D_v"),
    ({"y_stop_max": -0.01}, "y_stop_max"),
    ({"r_laminar": 0.4}, "r_laminar"),
])
def test_invalid_values_raise_naming_the_field(changes: dict, field: str) -> None:
    with pytest.raises(ParameterError, match=field):
        ClutchParams(**changes)
    with pytest.raises(ParameterError, match=field):
        ClutchParams().replace(**changes)


def test_unknown_key_raises_naming_it() -> None:
    with pytest.raises(ParameterError, match="F_c"):
        ClutchParams.from_mapping({"F_c": 200.0})


@pytest.mark.parametrize("body, field", [
    ("[plant]\nA_B = -0.0115\n", "A_B"),
    ("[plant]\nP_S = 100000.0\n", "P_S"),
    ("[plant]\nstroke = 0.03\n", "stroke"),
    ("[plant]\nM = \"heavy\"\n", "M"),
    ("[plant]\nV_B0 = 1e-4\n", "V_B0"),
    ("[plant]\nM = 0\n", "M"),
    ("[plant]\nT_0 = -1.0\n", "T_0"),
])
def test_invalid_toml_values_name_file_and_field(tmp_path: Path, body: str, field: str) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(body)
    with pytest.raises(ParameterError, match=field) as info:
        ClutchParams.from_toml(f)
    assert "bad.toml" in str(info.value)


def test_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(ParameterError, match="not found"):
        ClutchParams.from_toml(tmp_path / "missing.toml")
    f = tmp_path / "broken.toml"
    f.write_text("[plant\nM = 1\n")
    with pytest.raises(ParameterError, match="broken.toml"):
        ClutchParams.from_toml(f)
    f.write_text("plant = 3\n")
    with pytest.raises(ParameterError, match=r"\[plant\]"):
        ClutchParams.from_toml(f)


def test_parameter_error_is_in_the_project_hierarchy() -> None:
    from qempc.errors import ConfigError, QempcError

    from plant_emulator import errors

    assert ParameterError is errors.ParameterError
    assert issubclass(ParameterError, errors.PlantEmulatorError)
    assert issubclass(ParameterError, ConfigError) and issubclass(ParameterError, ValueError)
    assert issubclass(errors.PlantEmulatorError, QempcError)


@pytest.mark.parametrize("name", P.POSITIVE)
def test_physical_quantities_must_be_positive(name: str) -> None:
    for value in (0.0, -1.0):
        with pytest.raises(ParameterError, match=rf"^{name}: must be > 0"):
            ClutchParams(**{name: value})


@pytest.mark.parametrize("name", P.NON_NEGATIVE)
def test_coefficients_must_not_be_negative(name: str) -> None:
    assert getattr(ClutchParams(**{name: 0.0}), name) == 0.0
    with pytest.raises(ParameterError, match=rf"^{name}: must be >= 0"):
        ClutchParams(**{name: -1e-3})


def test_zero_mass_in_toml_is_refused_naming_file_table_and_field(tmp_path: Path) -> None:
    f = tmp_path / "clutch.toml"
    f.write_text("[plant]\nM = 0\n")
    with pytest.raises(ParameterError, match=r"clutch.toml: \[plant\] M: must be > 0, got 0.0"):
        ClutchParams.from_toml(f)


def test_strict_from_toml_refuses_other_kinds_of_file(tmp_path: Path) -> None:
    assert ClutchParams.from_toml(CLUTCH_TOML, strict=True) == ClutchParams()
    for name in ("runtime.toml", "plant.toml"):
        with pytest.raises(ParameterError, match=rf"{name}: no \[plant\] table"):
            ClutchParams.from_toml(ROOT / "configs" / name, strict=True)
        assert ClutchParams.from_toml(ROOT / "configs" / name) == ClutchParams()   # lenient
    f = tmp_path / "p.toml"
    f.write_text("[plant]\nF_C = 150\n[extra]\nx = 1\n")
    with pytest.raises(ParameterError, match=r"p.toml: unknown table\(s\) extra"):
        ClutchParams.from_toml(f, strict=True)
    assert ClutchParams.from_toml(f).F_C == 150.0


def test_non_utf8_file_is_a_clean_error(tmp_path: Path) -> None:
    f = tmp_path / "latin1.toml"
    f.write_bytes("[plant]\n# Kolbenmasse in \u00b5g\nM = 10.0\n".encode("latin-1"))
    with pytest.raises(ParameterError, match="latin1.toml: not UTF-8"):
        ClutchParams.from_toml(f)
