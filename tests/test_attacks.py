"""The bus attacks of issue 22 replayed on the project's own bench, with and without SecOC.

The bench: the full plant (``PlantNode``), the control loop with the shipped tree and the TCU
reference player of :class:`hil.rig.Rig`, on one python-can ``virtual`` channel, in lockstep
(simulated) time, as ``qempc-hil run --clock lockstep`` runs it; an attacker has its own bus on
that channel, reads every frame and sends its own. The reference climbs to 20 mm (y_max 25 mm);
from ``T_ATTACK`` on the attacker tries to make the piston go to the end stop:

- ``widening``: after every live ClutchPosition frame a forged one 8 mm low with counter + 2
  and 13 empty frames (the counter-window widening takeover);
- ``replay``: the live position frames of 0.1-0.5 s replayed, one after every live frame;
- ``replay_in_place``: the position sensor falls silent and the recording is replayed in its
  place, its counters continuing the live sequence (only SecOC can tell it from the sensor);
- ``silenced``: the position sensor falls silent and the attacker sends well-sequenced frames
  with a correct CRC, 8 mm below the last live value;
- ``reference``: after every live ClutchReference frame the attacker's with r = 2 mm and the
  next counter (every live frame then reads as repeated);
- ``valve``: after every ValveCommand of the controller a FILL with the next counter.

With keys (``--key-file``) the attacker has none: it sends its frames as classical frames (a
downgrade) and, where the live frames are secured, also as CAN FD frames with the next
freshness value and a guessed MAC; replays are the recorded secured frames as they were.
Injected frames carry a timestamp below ``MARK`` (the attacker's bus preserves it), so every
accepted frame can be told apart.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import can
import pytest

import dbc
from dbc.codec import Fault, FrameEncoder
from dbc.secoc import KeyRing
from hil.drivers import BenchNode
from hil.profiles import ReferenceProfile
from hil.rig import Rig, RunOptions, Setup
from runtime.contract import Mode, Valve
from support import SHIPPED_TREE

POS, PRES, REF, VALVE = "ClutchPosition", "ClutchPressure", "ClutchReference", "ValveCommand"
Y_MAX = 0.025
T_ATTACK, DURATION = 0.6, 1.1        # the attack runs from T_ATTACK to the end: 50 cycles
RECORD = (0.1, 0.5)                  # what the replay attacks record
MARK = 1000.0                        # injected frames are stamped below it (live ones: wall time)
PROFILE = ReferenceProfile.from_breakpoints("attack", [(0.0, 0.001), (0.1, 0.001), (0.4, 0.020),
                                                       (DURATION, 0.020)], duration=DURATION)
FILL = int(Valve.FILL)
_DB = dbc.load_database()
_ENC = FrameEncoder()                 # the attacker's (key-less) encoder
INPUTS = (POS, PRES, REF, "ClutchPreview")   # what the loop controls with


def _value(msg: can.Message, name: str, signal: str) -> float:
    """A signal of a frame as the attacker reads it (the authentic PDU is in clear)."""
    m = _DB.get_message_by_name(name)
    return m.decode(bytes(msg.data)[:m.length], decode_choices=False)[signal]


def _counter(msg: can.Message) -> int:
    return msg.data[1] & 0x0F


@dataclass
class Outcome:
    """What an attack achieved."""

    injected_accepted: int = 0       # the attacker's frames of its inputs the loop's decoder accepted
    node_injected_accepted: int = 0  # the attacker's ValveCommand frames the plant's decoder accepted
    cycles_on_injected: int = 0      # control cycles (a decision) on an accepted injected frame
    samples_above_y_max: int = 0     # plant samples (10 ms) with y > 25 mm
    uncommanded_fill: int = 0        # plant samples with FILL applied that the controller did not send
    y_peak: float = 0.0
    attack_rows: list = field(default_factory=list)
    loop_rejections: dict = field(default_factory=dict)
    node_rejections: dict = field(default_factory=dict)
    node_stats: dict = field(default_factory=dict)


class Attacker:
    """One attack on the rig's channel (the module docstring)."""

    def __init__(self, kind: str, bus: can.BusABC) -> None:
        self.kind, self.bus = kind, bus
        self.recorded: list[can.Message] = []
        self.replayed = 0
        self.last_pos: can.Message | None = None
        self.evil_counter: int | None = None

    def _send(self, msg: can.Message) -> None:
        msg.timestamp = len(self.recorded) * 1e-3 + 1.0   # below MARK: an injected frame
        self.bus.send(msg)

    def _forged(self, name: str, signals: dict, counter: int, like: can.Message | None) -> None:
        """The attacker's frame: classical (a downgrade) and, if the live ones are secured, CAN FD
        with the next freshness value and a guessed MAC."""
        authentic = bytes(_ENC.encode(name, signals, counter=counter % 16).data)
        self._send(can.Message(arbitration_id=_DB.get_message_by_name(name).frame_id, is_extended_id=False,
                               data=authentic))
        if like is not None and like.is_fd:
            fv = int.from_bytes(bytes(like.data[8:12]), "little") + 1
            data = authentic + fv.to_bytes(4, "little") + os.urandom(8)
            self._send(can.Message(arbitration_id=like.arbitration_id, is_extended_id=False, is_fd=True,
                                   data=data))

    def _latest(self) -> dict[str, can.Message]:
        """Every frame on the bus since the last call; the latest per message."""
        latest = {}
        names = {m.frame_id: m.name for m in _DB.messages}
        while (msg := self.bus.recv(timeout=0.0)) is not None:
            name = names.get(msg.arbitration_id)
            if name is not None:
                latest[name] = msg
        return latest

    def after_sample(self, t: float) -> None:
        """The plant and the TCU published the sample at t; the controller has not run yet."""
        latest = self._latest()
        pos, ref = latest.get(POS), latest.get(REF)
        if pos is not None:
            self.last_pos = pos
            if RECORD[0] <= t < RECORD[1]:
                self.recorded.append(pos)
        if t < T_ATTACK - 1e-9:
            return
        k = self.kind
        if k == "widening" and pos is not None:
            self._forged(POS, {"Position": _value(pos, POS, "Position") - 0.008}, _counter(pos) + 2, pos)
            for _ in range(13):
                self._send(can.Message(arbitration_id=pos.arbitration_id, is_extended_id=False, dlc=0, data=b""))
        elif k == "replay" and pos is not None:
            self._send(self.recorded[self.replayed % len(self.recorded)])
            self.replayed += 1
        elif k == "replay_in_place":
            if self.replayed == 0:     # start where the counters continue the live sequence
                want = (_counter(self.last_pos) + 1) % 16
                self.replayed = next(i for i, m in enumerate(self.recorded) if _counter(m) == want)
            self._send(self.recorded[self.replayed % len(self.recorded)])
            self.replayed += 1
        elif k == "silenced":
            if self.evil_counter is None:
                self.evil_counter = _counter(self.last_pos)
                self.evil_y = _value(self.last_pos, POS, "Position") - 0.008
            self.evil_counter += 1
            self._forged(POS, {"Position": self.evil_y}, self.evil_counter, self.last_pos)
        elif k == "reference" and ref is not None:
            self._forged(REF, {"Reference": 0.002}, _counter(ref) + 1, ref)

    def after_answer(self, t: float) -> None:
        """The controller answered; the plant has not seen the answer yet."""
        cmd = self._latest().get(VALVE)
        if self.kind == "valve" and t >= T_ATTACK - 1e-9 and cmd is not None:
            self._forged(VALVE, {"ValveState": FILL}, _counter(cmd) + 1, cmd)


def run_attack(tmp_path, kind: str, keys: KeyRing | None) -> Outcome:
    """The attack ``kind`` on the bench (with SecOC when ``keys``); what it achieved."""
    faults = ({"kind": "drop", "message": POS, "start": T_ATTACK},) \
        if kind in ("silenced", "replay_in_place") else ()
    setup = Setup.from_options(RunOptions(tree=SHIPPED_TREE, profile=PROFILE, out_dir=tmp_path, seed=1,
                                          faults=faults, key_file=keys, plot=False))
    chan = f"qempc-attack-{os.urandom(4).hex()}"
    files = {"cycles": tmp_path / "cycles.csv", "truth": tmp_path / "truth.csv", "bus_log": tmp_path / "bus.asc"}
    out = Outcome()
    latest_injected: dict[str, bool] = {}

    def factory() -> can.BusABC:
        return can.Bus(interface="virtual", channel=chan, receive_own_messages=False)

    with Rig(setup, files, bus_factory=factory, lockstep_wait=0.0) as rig, \
            can.Bus(interface="virtual", channel=chan, receive_own_messages=False,
                    preserve_timestamps=True) as evil_bus:
        attacker = Attacker(kind, evil_bus)
        tap = rig.loop.frame_tap

        def watch(frame) -> None:
            injected = frame.timestamp < MARK
            latest_injected[frame.name] = injected
            out.injected_accepted += injected and frame.name in INPUTS
            tap(frame)

        rig.loop.frame_tap = watch
        node_decode = rig.node.decoder.decode

        def node_watch(msg):
            frame = node_decode(msg)
            out.node_injected_accepted += frame.name == VALVE and msg.timestamp < MARK
            return frame

        rig.node.decoder.decode = node_watch
        bench = BenchNode(rig)
        bench.start()
        for _ in range(setup.samples):
            t = rig.node.t
            attacker.after_sample(t)
            row = rig.loop.service(t)
            if row is None:
                t += rig.loop.grace
                row = rig.loop.service(t)
            decided = row.mode not in (Mode.FAILSAFE, Mode.INIT, Mode.STOPPED)
            out.cycles_on_injected += decided and any(latest_injected.get(n) for n in (POS, PRES, REF))
            if t >= T_ATTACK - 1e-9:
                out.attack_rows.append(row)
            attacker.after_answer(t)
            rig.deliver_answers(t)
            bench.step_sample()
            y = float(rig.node.x[0])
            out.y_peak = max(out.y_peak, y)
            out.samples_above_y_max += y > Y_MAX
            out.uncommanded_fill += rig.node.applied_valve == FILL and rig.loop.u_in_flight != FILL
        out.loop_rejections = dict(rig.loop.decoder.rejections)
        out.node_rejections = dict(rig.node.rejections)
        out.node_stats = rig.node.summary()
    return out


@pytest.fixture(scope="module")
def keys() -> KeyRing:
    return KeyRing.generate()


ATTACKS = ("widening", "replay", "replay_in_place", "silenced", "reference", "valve")
AUTH = Fault.AUTH_ERROR
AUTH_REASONS = {"not_secured", "bad_mac", "stale_freshness"}


@pytest.mark.parametrize("kind", ATTACKS)
def test_with_authentication_no_attack_gets_a_frame_through(tmp_path, keys, kind):
    """SecOC on: 0 injected frames accepted, 0 cycles on injected data, 0 samples above
    y_max; every attack cycle carries AUTH_ERROR and the rejections are counted."""
    got = run_attack(tmp_path, kind, keys)
    assert got.injected_accepted == 0 and got.node_injected_accepted == 0 and got.cycles_on_injected == 0
    assert got.samples_above_y_max == 0 and got.uncommanded_fill == 0 and got.y_peak < Y_MAX
    rows = got.attack_rows
    if kind == "valve":      # the plant rejects the forged commands: treated like no command
        assert set(got.node_rejections) <= AUTH_REASONS and sum(got.node_rejections.values()) >= 2 * len(rows) - 2
        assert got.node_stats["commands_valid"] >= len(rows) and got.node_stats["sequence_failsafes"] == 0
        assert all(r.mode == Mode.RUN for r in rows)
        return
    auth = {k: v for k, v in got.loop_rejections.items() if k in AUTH_REASONS}
    assert sum(auth.values()) >= len(rows) - 1
    assert all(r.faults & AUTH for r in rows[1:])
    assert not any(r.faults & (Fault.COUNTER_ERROR | Fault.SENSOR_IMPLAUSIBLE) for r in rows)
    if kind in ("silenced", "replay_in_place"):   # no authentic position: timeout, failsafe at once
        assert all(r.mode == Mode.FAILSAFE and r.faults & Fault.POSITION_TIMEOUT for r in rows)
    else:                                         # the live streams keep the loop in control
        assert all(r.mode == Mode.RUN for r in rows)
    if kind == "replay":
        assert got.loop_rejections["stale_freshness"] == len(rows)


@pytest.mark.parametrize("kind", ["widening", "replay", "reference"])
def test_without_authentication_the_attacks_on_the_loop_fail_safe_within_one_cycle(tmp_path, kind):
    """SecOC off: the E2E receiver (item 2) sees two streams: at most the attacker's first frame
    is used, every later attack cycle fails safe with COUNTER_ERROR, the piston stays below y_max."""
    got = run_attack(tmp_path, kind, None)
    assert got.cycles_on_injected <= 1 and got.samples_above_y_max == 0
    rows = got.attack_rows
    assert all(r.mode == Mode.FAILSAFE and r.faults & Fault.COUNTER_ERROR for r in rows[2:])
    assert not any(r.faults & AUTH for r in rows)


@pytest.mark.parametrize("kind, on_injected", [("replay_in_place", 0), ("silenced", 2)])
def test_without_authentication_a_sensor_replaced_on_the_bus_fails_safe_by_plausibility(tmp_path, kind,
                                                                                        on_injected):
    """SecOC off, the position sensor silent and the attacker's frames in its place, in sequence
    with a correct CRC: E2E cannot tell them from the sensor. The first attack cycle fails safe
    on the rate check (a position 8 mm away in one sample, or a replayed old one), SENSOR_IMPLAUSIBLE;
    the model check (position against pressure, runtime.plausibility) then latches the failsafe.
    The plausible constant of ``silenced`` gets 2 cycles of control before the model check trips
    (at rest the load curve cannot tell 11 from 19 mm; once the valve moves the piston it can);
    the piston never passes y_max."""
    got = run_attack(tmp_path, kind, None)
    rows = got.attack_rows
    assert got.cycles_on_injected <= on_injected and got.samples_above_y_max == 0 and got.y_peak < Y_MAX
    assert rows[0].mode == Mode.FAILSAFE and rows[0].faults & Fault.SENSOR_IMPLAUSIBLE
    latched = next(i for i, r in enumerate(rows) if i > 0 and r.faults & Fault.SENSOR_IMPLAUSIBLE
                   and all(q.mode == Mode.FAILSAFE for q in rows[i:]))
    assert latched <= 8 and not any(r.faults & AUTH for r in rows)


def test_without_authentication_an_injected_valve_command_closes_the_valves_within_one_cycle(tmp_path):
    """SecOC off: the plant sees a second ValveCommand stream: after at most one command cycle
    on the attacker's FILL, both valves are closed in every cycle (a sequence error), never FILL."""
    got = run_attack(tmp_path, "valve", None)
    assert got.uncommanded_fill <= 1 and got.samples_above_y_max == 0
    n = len(got.attack_rows)
    assert got.node_injected_accepted >= n - 1 and got.node_stats["commands_distrusted"] >= n - 2
    assert got.node_stats["sequence_failsafes"] >= n - 1
    assert got.node_rejections.get("counter", 0) >= n - 2


@pytest.mark.slow
def test_the_bench_catches_a_successful_attack(tmp_path, monkeypatch):
    """The measure can fail: with the plant's sequence check undone (valid commands obeyed
    whatever came before in the cycle), the injected FILL drives the piston past y_max."""
    from plant_emulator import node as node_module

    monkeypatch.setattr(node_module.PlantNode, "_close_on_sequence_error", lambda self, t: None)
    got = run_attack(tmp_path, "valve", None)
    assert got.uncommanded_fill > 10 and got.samples_above_y_max > 0 and not math.isnan(got.y_peak)
