"""Contract tables (``dbc.contract``, issue 21 item 5): a CAN contract as configuration.

The two shipped tables load with what their files say (the clutch's ``dbc/clutch.contract.toml``
and the DC motor's ``examples/dc_motor/dc_motor.contract.toml``) and serve their problems; every
bad contract input is one :class:`~dbc.errors.ContractTableError` of one line that names the
file, the table and key, and says what is wrong. Each bad input is a copy of the DC motor's
contract table and DBC in ``tmp_path`` changed in one way.
"""
from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import pytest

from dbc.contract import (CLUTCH_CONTRACT, MODES, SOURCES, Command, Contract, Parameter, Plausible, Received,
                          SignalRef, StatusMessage, load_contract)
from dbc.errors import ContractTableError, DbcError
from qempc.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
MOTOR_DIR = ROOT / "examples" / "dc_motor"
MOTOR_CONTRACT = MOTOR_DIR / "dc_motor.contract.toml"
MOTOR_DBC = MOTOR_DIR / "dc_motor.dbc"
MOTOR_TREE = MOTOR_DIR / "dc_motor.npz"

#: the DC motor problem (examples/dc_motor/dc_motor.py: NAME, PARAM_NAMES, PARAM_UNITS, levels)
MOTOR = dict(name="dc_motor", param_names=("e", "omega", "r"), param_units=("rad", "rad/s", "rad"),
             levels=(-1, 0, 1))
#: its plant model's states (dc_motor.STATE_NAMES; the emulated plant adds the current i)
MOTOR_STATES = ("theta", "omega")
#: the clutch problem: x~ = [e, v, p_A, r] (m, m/s, Pa, m), valve levels 1 VENT, 2 HOLD, 3 FILL
CLUTCH = dict(name="clutch", param_names=("e", "v", "p_A", "r"), param_units=("m", "m/s", "Pa", "m"),
              levels=(1, 2, 3))
#: the clutch's full model state x = [y, v, p_A, p_B, z]
CLUTCH_STATES = ("y", "v", "p_A", "p_B", "z")


def check_motor(contract: Contract, **changes) -> None:
    """``check_problem`` with the DC motor problem, some of its fields changed."""
    problem = {**MOTOR, **changes}
    contract.check_problem(problem["name"], problem["param_names"], problem["param_units"], problem["levels"])


# -- the shipped contracts -----------------------------------------------------------------

def test_dc_motor_contract_is_what_its_files_say() -> None:
    c = load_contract(MOTOR_CONTRACT)
    assert c.path == MOTOR_CONTRACT and c.problem == "dc_motor" and c.trigger == "MotorFeedback"
    assert c.db.get_message_by_name("MotorFeedback").frame_id == 0x210
    # [receive]: timeouts from the table, cycle times from the DBC's GenMsgCycleTime (10 ms)
    assert c.receive == {
        "MotorFeedback": Received("MotorFeedback", 0x210, 0.01, 0, True),
        "MotorReference": Received("MotorReference", 0x220, 0.01, 5, False)}
    angle = SignalRef("MotorFeedback", "Angle", "rad")
    speed = SignalRef("MotorFeedback", "Speed", "rad/s")
    reference = SignalRef("MotorReference", "Reference", "rad")
    assert c.reference == reference and c.output == angle
    # x~ = [e, omega, r] in the problem's order, each with its source and unit
    assert c.parameters == (
        Parameter("e", "error", "rad", angle),
        Parameter("omega", "signal", "rad/s", speed),
        Parameter("r", "reference", "rad", reference))
    assert c.parameter_names == ("e", "omega", "r")
    # level -> raw value of the DBC's VAL_ 512 Drive (0 REVERSE, 1 BRAKE, 2 FORWARD); failsafe BRAKE
    assert c.command == Command("MotorCommand", "Drive", 0x200, {-1: 0, 0: 1, 1: 2}, failsafe=0)
    assert c.status == StatusMessage(
        "MotorStatus", "Mode", "FaultBits", "LeafIndex",
        modes={"INIT": 0, "RUN": 1, "FAILSAFE": 2, "OUT_OF_DOMAIN": 3, "INFEASIBLE": 4, "STOPPED": 5},
        fault_bits={"MESSAGE_TIMEOUT": 0, "CRC_ERROR": 3, "COUNTER_ERROR": 4, "OUT_OF_DOMAIN": 5,
                    "SEND_ERROR": 6, "INFEASIBLE_LEAF": 7, "DEADLINE_MISS": 8, "SENSOR_IMPLAUSIBLE": 10,
                    "CONSTRAINT_RECOVERY": 11, "LOG_WRITE_ERROR": 12, "AUTH_ERROR": 14,
                    "REFERENCE_IMPLAUSIBLE": 15},
        no_leaf=16777215)
    assert set(c.status.modes) == set(MODES)
    assert c.plausibility == {angle: Plausible(-0.2, 3.2), speed: Plausible(-12.0, 12.0), reference: Plausible(0.0, 3.0)}
    assert c.recovery == {"above_y_max": -1, "below_y_min": 1}
    assert c.plant == {angle: "theta", speed: "omega"}
    # the drive sends the feedback, the host the reference: only MotorFeedback is the plant's
    assert c.sensor_messages == ("MotorFeedback",)
    check_motor(c)
    c.check_plant(MOTOR_STATES)
    c.check_plant(("theta", "omega", "i"))     # the emulated plant's state [theta, omega, i]


def test_clutch_contract_is_what_its_files_say() -> None:
    c = load_contract(CLUTCH_CONTRACT)
    assert c.problem == "clutch" and c.trigger == "ClutchPosition"
    assert c.db.get_message_by_name("ValveCommand").frame_id == 0x100
    assert {n: (r.cycle_time, r.timeout, r.trigger) for n, r in c.receive.items()} == {
        "ClutchPosition": (0.01, 0, True), "ClutchPressure": (0.01, 1, False),
        "ClutchReference": (0.01, 2, False), "ClutchPreview": (0.01, 1, False)}
    position = SignalRef("ClutchPosition", "Position", "m")
    pressure_a = SignalRef("ClutchPressure", "PressureA", "Pa")
    assert c.parameters == (
        Parameter("e", "error", "m", position),
        Parameter("v", "hook", "m/s", hook="runtime.estimator:VelocityEstimator"),
        Parameter("p_A", "signal", "Pa", pressure_a),
        Parameter("r", "reference", "m", SignalRef("ClutchReference", "Reference", "m")))
    # 1 VENT, 2 HOLD, 3 FILL: the level is the raw value; failsafe HOLD
    assert c.command == Command("ValveCommand", "ValveState", 0x100, {1: 1, 2: 2, 3: 3}, failsafe=2)
    assert c.status is not None and c.status.message == "ControllerStatus"
    assert c.status.modes == {"INIT": 0, "RUN": 1, "FAILSAFE": 2, "OUT_OF_DOMAIN": 3, "INFEASIBLE": 4,
                              "STOPPED": 5}
    # the 16 fault bits of the FaultBits comment (dbc.codec.Fault reads the same list)
    assert len(c.status.fault_bits) == 16
    assert (c.status.fault_bits["POSITION_TIMEOUT"], c.status.fault_bits["ESTIMATOR_RESET"],
            c.status.fault_bits["PREVIEW_FALLBACK"], c.status.fault_bits["REFERENCE_IMPLAUSIBLE"]) == (0, 9, 13, 15)
    assert c.status.no_leaf == 16777215
    assert c.plausibility == {}
    assert c.recovery == {"above_y_max": 1, "below_y_min": 3}     # VENT above, FILL below
    assert c.plant == {position: "y", pressure_a: "p_A", SignalRef("ClutchPressure", "PressureB", "Pa"): "p_B"}
    # the TCU sends the reference and its preview; the plant the position and the pressures
    assert c.sensor_messages == ("ClutchPosition", "ClutchPressure")
    c.check_problem(**CLUTCH)
    c.check_plant(CLUTCH_STATES)


def test_fault_bits_agree_with_the_codec() -> None:
    from dbc.codec import Fault
    status = load_contract(CLUTCH_CONTRACT).status
    assert status is not None
    assert status.fault_bits == {f.name: f.value.bit_length() - 1 for f in Fault}


def test_a_cycle_time_in_the_table_serves_a_message_the_dbc_gives_none(tmp_path: Path) -> None:
    path = variant(tmp_path, dbc=[('BA_ "GenMsgCycleTime" BO_ 544 10;\n', "")],
                   toml=[("[receive.MotorReference]\n", "[receive.MotorReference]\ncycle_time = 0.05\n")])
    assert load_contract(path).receive["MotorReference"].cycle_time == 0.05
    # and one equal to the DBC's is accepted
    path = variant(tmp_path / "same", toml=[("[receive.MotorReference]\n",
                                             "[receive.MotorReference]\ncycle_time = 0.01\n")])
    assert load_contract(path).receive["MotorReference"].cycle_time == 0.01


def test_choices_are_names_or_raw_values(tmp_path: Path) -> None:
    """Levels may name the DBC's choices (any case) or give the raw value."""
    path = variant(tmp_path, toml=[('levels = { "-1" = "REVERSE", "0" = "BRAKE", "1" = "FORWARD" }',
                                    'levels = { "-1" = 0, "0" = "brake", "1" = 2 }'),
                                   ('failsafe = "BRAKE"', "failsafe = 1")])
    command = load_contract(path).command
    assert command.levels == {-1: 0, 0: 1, 1: 2} and command.failsafe == 0


def test_sources_and_modes() -> None:
    assert SOURCES == ("signal", "error", "derivative", "reference", "hook")
    assert MODES == ("INIT", "RUN", "FAILSAFE", "OUT_OF_DOMAIN", "INFEASIBLE", "STOPPED")
    assert issubclass(ContractTableError, DbcError) and issubclass(ContractTableError, ConfigError)


# -- bad contract inputs -------------------------------------------------------------------

Edit = tuple[str, str]


def variant(tmp_path: Path, *, toml: list[Edit] = (), dbc: list[Edit] = ()) -> Path:
    """A copy of the DC motor's contract table and DBC in ``tmp_path``, each ``(old, new)`` replaced
    once (the old text must be there, so a change of the shipped files cannot void a case)."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    for src, edits in ((MOTOR_CONTRACT, toml), (MOTOR_DBC, dbc)):
        text = src.read_text()
        for old, new in edits:
            assert text.count(old) == 1, f"{src.name} holds {old!r} {text.count(old)} times"
            text = text.replace(old, new)
        (tmp_path / src.name).write_text(text)
    return tmp_path / MOTOR_CONTRACT.name


@dataclass(frozen=True)
class Bad:
    """A bad input: the edits, the check that finds it, where the message points and what it says."""

    id: str
    where: str                                      # after "<file>: ", e.g. "[parameters] omega"
    says: tuple[str, ...]                           # fragments of what is wrong
    toml: tuple[Edit, ...] = ()
    dbc: tuple[Edit, ...] = ()
    check: Optional[Callable[[Contract], None]] = None    # after loading (None: loading fails)
    names_dbc: bool = False                         # the message also names the DBC file


LEVELS = '"-1" = "REVERSE", "0" = "BRAKE", "1" = "FORWARD"'

BAD = [
    # the DBC
    Bad("dbc missing", "[contract] dbc", ("DBC file", "motor.dbc'", "not found"),
        toml=(('dbc = "dc_motor.dbc"', 'dbc = "motor.dbc"'),)),
    Bad("dbc does not parse", "[contract] dbc", ("does not parse", "Invalid syntax at line 18"),
        dbc=(("BO_ 512 MotorCommand: 4 CTRL", "BO_ 512 MotorCommand 4 CTRL"),), names_dbc=True),
    Bad("dbc overlapping signals", "[contract] dbc", ("does not parse", "Drive and AliveCounter are overlapping"),
        dbc=(("SG_ Drive : 12|2@1+", "SG_ Drive : 10|2@1+"),), names_dbc=True),
    Bad("dbc message lacks Crc", "[contract] dbc", ("message 'MotorCommand' lacks ['Crc']",),
        dbc=((' SG_ Crc : 0|8@1+ (1,0) [0|255] "" DRIVE\n', ""),), names_dbc=True),
    Bad("dbc message lacks AliveCounter", "[contract] dbc", ("message 'MotorStatus' lacks ['AliveCounter']",),
        dbc=((' SG_ AliveCounter : 8|4@1+ (1,0) [0|15] "" HOST\n', ""),), names_dbc=True),
    Bad("dbc message lacks E2EDataId", "[contract] dbc", ("'MotorFeedback' has no E2EDataId",),
        dbc=(('BA_ "E2EDataId" BO_ 528 4098;\n', ""),), names_dbc=True),
    Bad("dbc SecOC frame not a CAN FD length", "[contract] dbc", ("'MotorFeedback': secured PDU of 18 bytes", "not a CAN FD frame length"),
        dbc=(('BA_ "SecOCAuthInfoTxLength" BO_ 528 80;', 'BA_ "SecOCAuthInfoTxLength" BO_ 528 64;'),), names_dbc=True),
    Bad("contract table not TOML", "invalid TOML", ("line 17",),
        toml=(("omega = { signal", "omega = signal"),)),
    # [contract] and its tables
    Bad("unknown table", "unknown table [plausability]", ("tables: contract, receive",),
        toml=(("[plausibility]", "[plausability]"),)),
    Bad("unknown key (typo)", "[receive.MotorReference] unknown key(s): timout", (),
        toml=(("timeout = 5", "timout = 5"),)),
    Bad("unknown key in a parameter", "[parameters.omega] unknown key(s): nosie", (),
        toml=(('omega = { signal = "MotorFeedback.Speed" }', 'omega = { signal = "MotorFeedback.Speed", nosie = 0.002 }'),)),
    Bad("trigger missing", "[contract] trigger", ("missing required key",),
        toml=(('trigger = "MotorFeedback"', ""),)),
    Bad("trigger not received", "[contract] trigger", ("'MotorStatus' is not a received message",
                                                       "[receive] has MotorFeedback, MotorReference"),
        toml=(('trigger = "MotorFeedback"', 'trigger = "MotorStatus"'),)),
    # messages and signals
    Bad("unknown message in [receive]", "[receive] MotorFeedbak", ("unknown message 'MotorFeedbak'",
                                                                   "the DBC has: MotorCommand, MotorFeedback"),
        toml=(("[receive.MotorFeedback]", "[receive.MotorFeedbak]"),)),
    Bad("missing signal", "[parameters.e] error", ("message 'MotorFeedback' has no signal 'Angel'",
                                                   "signals: Angle"),
        toml=(('e = { error = "MotorFeedback.Angle" }', 'e = { error = "MotorFeedback.Angel" }'),)),
    Bad("an E2E signal is not a parameter", "[parameters.e] error", ("has no signal 'AliveCounter'",),
        toml=(('e = { error = "MotorFeedback.Angle" }', 'e = { error = "MotorFeedback.AliveCounter" }'),)),
    Bad("signal of a message not received", "[output] signal", ("'MotorStatus' is not received",
                                                               "add a [receive.MotorStatus] table"),
        toml=(('[output]\nsignal = "MotorFeedback.Angle"', '[output]\nsignal = "MotorStatus.LeafIndex"'),)),
    Bad("signal not Message.Signal", "[reference] signal", ('expected "Message.Signal"', "'Reference'"),
        toml=(('signal = "MotorReference.Reference"', 'signal = "Reference"'),)),
    Bad("receive without GenMsgCycleTime", "[receive.MotorReference] cycle_time",
        ("MotorReference has no GenMsgCycleTime in the DBC", "give cycle_time [s]"),
        dbc=(('BA_ "GenMsgCycleTime" BO_ 544 10;\n', ""),)),
    Bad("cycle_time contradicts the DBC", "[receive.MotorReference] cycle_time",
        ("0.02 s contradicts the DBC's GenMsgCycleTime of MotorReference (0.01 s)",),
        toml=(("timeout = 5", "timeout = 5\ncycle_time = 0.02"),)),
    # [parameters]
    Bad("parameter with two sources", "[parameters] omega", ("expected exactly one source",
                                                              "got signal, derivative"),
        toml=(('omega = { signal = "MotorFeedback.Speed" }', 'omega = { signal = "MotorFeedback.Speed", derivative = "MotorFeedback.Angle" }'),)),
    Bad("parameter with no source", "[parameters] omega", ("expected exactly one source", "got none"),
        toml=(('omega = { signal = "MotorFeedback.Speed" }', 'omega = { noise = 0.002 }'),)),
    Bad("parameter not a table", "[parameters] r", ("expected an inline table",),
        toml=(("r = { reference = true }", 'r = "MotorReference.Reference"'),)),
    Bad("derivative without acceleration", "[parameters.omega] acceleration", ("missing required key",),
        toml=(('omega = { signal = "MotorFeedback.Speed" }', 'omega = { derivative = "MotorFeedback.Angle", noise = 0.002 }'),)),
    Bad("bad hook string", "[parameters.omega] hook", ('expected "module:function"', "'dc_motor.velocity'"),
        toml=(('omega = { signal = "MotorFeedback.Speed" }',
               'omega = { hook = "dc_motor.velocity", unit = "rad/s" }'),)),
    Bad("hook without a unit", "[parameters.omega] unit", ("missing: give the unit of the hook's value",),
        toml=(('omega = { signal = "MotorFeedback.Speed" }',
               'omega = { hook = "dc_motor:velocity" }'),)),
    Bad("unit mismatch (error source)", "[parameters] e",
        ("unit mismatch", "MotorFeedback.Angle is in 'rad'", "the reference MotorReference.Reference in 'deg'"),
        dbc=((' SG_ Reference : 16|16@1+ (0.0001,-1) [-1|5] "rad" CTRL',
              ' SG_ Reference : 16|16@1+ (0.0001,-1) [-1|5] "deg" CTRL'),)),
    # [command]
    Bad("level not a choice", "[command] levels.1", ("'FORWRD' is not a choice of MotorCommand.Drive",
                                                     "REVERSE, BRAKE, FORWARD"),
        toml=((LEVELS, LEVELS.replace('"FORWARD"', '"FORWRD"')),)),
    Bad("level key not an integer", "[command] levels", ("key 'up' is not an integer level value",),
        toml=((LEVELS, LEVELS.replace('"1" =', '"up" =')),)),
    Bad("level raw value outside the DBC range", "[command] levels.1",
        ("raw value 3 is outside the DBC range of MotorCommand.Drive [0|2]",),
        toml=((LEVELS, LEVELS.replace('"FORWARD"', "3")),)),
    Bad("level raw value does not fit the signal", "[command] levels.1",
        ("raw value 4 does not fit MotorCommand.Drive (2 bits)",),
        toml=((LEVELS, LEVELS.replace('"FORWARD"', "4")),)),
    Bad("duplicate mapping: two levels one value", "[command] levels",
        ("levels 0 and 1 send the same value 1 (duplicate mapping)",),
        toml=((LEVELS, LEVELS.replace('"FORWARD"', '"BRAKE"')),)),
    Bad("duplicate mapping: command message also received", "[command] message",
        ("'MotorCommand' is also a received message (duplicate mapping)",),
        toml=(("[receive.MotorReference]", "[receive.MotorCommand]\n[receive.MotorReference]"),)),
    Bad("command signal missing", "[command] signal", ("message 'MotorCommand' has no signal 'Drv'",),
        toml=(('signal = "Drive"', 'signal = "Drv"'),)),
    Bad("failsafe not a level", "[command] failsafe", ("'FORWARD' (raw value 2) is not the value of a level", "levels [-1, 0] send [0, 1]"),
        toml=((LEVELS, '"-1" = "REVERSE", "0" = "BRAKE"'), ('failsafe = "BRAKE"', 'failsafe = "FORWARD"'))),
    # [status]
    Bad("duplicate mapping: status is the command message", "[status] message",
        ("'MotorCommand' is already the command message (duplicate mapping)",),
        toml=(('message = "MotorStatus"', 'message = "MotorCommand"'),)),
    Bad("duplicate mapping: status message also received", "[status] message",
        ("'MotorStatus' is also a received message (duplicate mapping)",),
        toml=(("[receive.MotorReference]", "[receive.MotorStatus]\n[receive.MotorReference]"),)),
    Bad("status Mode lacks a mode choice", "[status] mode",
        ("MotorStatus.Mode has no choice STOPPED", "INIT, RUN, FAILSAFE, OUT_OF_DOMAIN, INFEASIBLE, STOPPED"),
        dbc=((' 5 "STOPPED" ;', " ;"),)),
    Bad("status fault signal named but missing", "[status] faults",
        ("message 'MotorStatus' has no signal 'Faults'", "signals: Mode, FaultBits, LeafIndex"),
        toml=(('message = "MotorStatus"', 'message = "MotorStatus"\nfaults = "Faults"'),)),
    # [plausibility], [recovery], [plant]
    Bad("plausibility lo >= hi", '[plausibility] "MotorFeedback.Angle"',
        ("expected [lo, hi] with lo < hi, got [3.2, -0.2]",),
        toml=(('"MotorFeedback.Angle" = [-0.2, 3.2]', '"MotorFeedback.Angle" = [3.2, -0.2]'),)),
    Bad("plausibility not a pair", '[plausibility] "MotorFeedback.Angle"',
        ("expected [lo, hi] (two finite numbers in 'rad'), got [-0.2]",),
        toml=(('"MotorFeedback.Angle" = [-0.2, 3.2]', '"MotorFeedback.Angle" = [-0.2]'),)),
    Bad("plausibility table without a range", '[plausibility] "MotorFeedback.Angle"',
        ("a table needs range = [lo, hi]",),
        toml=(('"MotorFeedback.Angle" = [-0.2, 3.2]', '"MotorFeedback.Angle" = { max_step = 0.1 }'),)),
    Bad("plausibility table with an unknown key", '[plausibility] "MotorFeedback.Angle"',
        ("unknown key(s) max_rate (expected range, max_step, frozen)",),
        toml=(('"MotorFeedback.Angle" = [-0.2, 3.2]', '"MotorFeedback.Angle" = { range = [-0.2, 3.2], max_rate = 0.1 }'),)),
    Bad("plausibility max_step negative", '[plausibility] "MotorFeedback.Angle".max_step',
        ("expected a change per cycle >= 0 in 'rad', got -0.1",),
        toml=(('"MotorFeedback.Angle" = [-0.2, 3.2]', '"MotorFeedback.Angle" = { range = [-0.2, 3.2], max_step = -0.1 }'),)),
    Bad("plausibility frozen below 2", '[plausibility] "MotorFeedback.Angle".frozen',
        ("expected a number of frames >= 2, got 1",),
        toml=(('"MotorFeedback.Angle" = [-0.2, 3.2]', '"MotorFeedback.Angle" = { range = [-0.2, 3.2], frozen = 1 }'),)),
    Bad("plausibility of a signal not received", '[plausibility] "MotorCommand.Drive"',
        ("message 'MotorCommand' is not received",),
        toml=(('"MotorReference.Reference" = [0.0, 3.0]', '"MotorCommand.Drive" = [0, 2]'),)),
    Bad("recovery level without a command value", "[recovery] above_y_max",
        ("level 2 has no command value", "[command] levels: -1, 0, 1"),
        toml=(("above_y_max = -1", "above_y_max = 2"),)),
    Bad("plant source of the reference's node", '[plant] "MotorReference.Reference"',
        ("MotorReference is sent by the reference's node, not by the plant",),
        toml=(('"MotorFeedback.Angle" = "theta"', '"MotorFeedback.Angle" = "theta"\n'
                                                  '"MotorReference.Reference" = "theta"'),)),
    # a tree whose problem does not match the contract (check_problem), the plant (check_plant)
    Bad("tree's problem name mismatch", "[contract] problem",
        ("the contract is for problem 'dc_motor', the tree's problem is 'clutch'",),
        check=lambda c: check_motor(c, name="clutch")),
    Bad("parameter component with no source", "[parameters] dr",
        ("no source for the problem's parameter 'dr'", "x~ = [e, omega, r, dr]"),
        check=lambda c: check_motor(c, param_names=("e", "omega", "r", "dr"),
                                    param_units=("rad", "rad/s", "rad", "rad"))),
    Bad("parameter the problem lacks", "[parameters] omega",
        ("the problem has no parameter 'omega'", "x~ = [e, r]"),
        check=lambda c: check_motor(c, param_names=("e", "r"), param_units=("rad", "rad"))),
    Bad("parameter order wrong", "[parameters]",
        ("order [e, omega, r] is not the problem's [omega, e, r]",),
        check=lambda c: check_motor(c, param_names=("omega", "e", "r"))),
    Bad("unit mismatch with the problem", "[parameters] omega",
        ("unit mismatch: the problem's omega is in 'rad/min'", "signal MotorFeedback.Speed gives 'rad/s'"),
        check=lambda c: check_motor(c, param_units=("rad", "rad/min", "rad"))),
    Bad("unit mismatch with a hook", "[parameters] omega",
        ("unit mismatch: the problem's omega is in 'rad/s'", "hook 'dc_motor:velocity' gives no unit"),
        toml=(('omega = { signal = "MotorFeedback.Speed" }',
               'omega = { hook = "dc_motor:velocity", unit = "" }'),),
        check=check_motor),
    Bad("level without a command value", "[command] levels",
        ("level 2 of the problem (levels [-1, 0, 1, 2]) has no command value",),
        check=lambda c: check_motor(c, levels=(-1, 0, 1, 2))),
    Bad("command level the problem lacks", "[command] levels",
        ("level -1 is not a level of the problem (levels [0, 1])",),
        check=lambda c: check_motor(c, levels=(0, 1))),
    Bad("[plant] state the model lacks", '[plant] "MotorFeedback.Angle"',
        ("the plant measures no state 'theta'", "its states: angle, omega"),
        check=lambda c: c.check_plant(("angle", "omega"))),
    Bad("sensor signal without a [plant] source", '[plant] "MotorFeedback.Angle"',
        ("missing: the plant emulator has no source for this signal of a sensor message",),
        toml=(('"MotorFeedback.Angle" = "theta"', ""),),
        check=lambda c: c.check_plant(MOTOR_STATES)),
]


def test_enough_bad_inputs() -> None:
    """The issue asks for at least 12; every one has its own test id."""
    assert len(BAD) >= 16 and len({b.id for b in BAD}) == len(BAD)


@pytest.mark.parametrize("bad", BAD, ids=[b.id for b in BAD])
def test_bad_contract_input_is_one_line_naming_file_and_key(tmp_path: Path, bad: Bad, capsys) -> None:
    path = variant(tmp_path, toml=list(bad.toml), dbc=list(bad.dbc))
    if bad.check is None:   # a bad file: qempc-runtime check --contract says the same, exit status 2
        from runtime.cli import main

        assert main(["check", "--contract", str(path), "--tree", str(MOTOR_TREE)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"{path}: {bad.where}" in err, err
    with pytest.raises(ContractTableError) as info:
        contract = load_contract(path)
        assert bad.check is not None, f"{bad.id}: the contract loaded"
        bad.check(contract)
    text = str(info.value)
    assert "\n" not in text and text == text.strip(), text
    assert text.startswith(f"{path}: {bad.where}"), text
    for fragment in bad.says:
        assert fragment in text, f"{fragment!r} not in {text!r}"
    if bad.names_dbc:
        assert repr(str(path.with_name("dc_motor.dbc"))) in text, text


def test_the_unchanged_copy_loads(tmp_path: Path) -> None:
    """The cases above fail for their one change, not for the copy."""
    contract = load_contract(variant(tmp_path))
    check_motor(contract)
    contract.check_plant(MOTOR_STATES)


# -- the command line: qempc-runtime check --contract ----------------------------------------

CLI_CASES = [b for b in BAD if b.id in ("dbc does not parse", "missing signal", "duplicate mapping: two levels one value",
                                        "failsafe not a level")]


@pytest.mark.parametrize("bad", CLI_CASES, ids=[b.id for b in CLI_CASES])
def test_runtime_check_refuses_a_bad_contract(tmp_path: Path, bad: Bad) -> None:
    path = variant(tmp_path, toml=list(bad.toml), dbc=list(bad.dbc))
    r = subprocess.run([sys.executable, "-m", "runtime", "check", "--contract", str(path), "--tree", str(MOTOR_TREE)],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert str(path) in lines[0] and bad.where in lines[0], lines[0]
    assert all(fragment in lines[0] for fragment in bad.says), lines[0]


def test_runtime_check_refuses_a_tree_of_another_problem() -> None:
    """The clutch's contract and the DC motor's tree: check_problem through the command line."""
    r = subprocess.run([sys.executable, "-m", "runtime", "check", "--contract", str(CLUTCH_CONTRACT),
                        "--tree", str(MOTOR_TREE)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert f"{CLUTCH_CONTRACT}: [contract] problem: the contract is for problem 'clutch', " \
           f"the tree's problem is 'dc_motor'" in lines[0], lines[0]
