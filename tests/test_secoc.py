"""Authenticated frames (issue 22, item 1): the contract, the codec with keys, the key file, the CLIs.

Without keys nothing changes (classical 8-byte frames, bit for bit); with keys every message
the DBC authenticates is a 20-byte CAN FD frame (authentic PDU, 32-bit freshness value,
64-bit HMAC-SHA256 MAC) that the receiver verifies before the E2E check.
"""
from __future__ import annotations

import hashlib
import hmac
import os
from pathlib import Path

import can
import pytest

import dbc
from dbc.codec import AUTH_REASONS, Fault, FrameDecoder, FrameEncoder, FrameError
from dbc.errors import AuthError, BadLength, BadMac, EncodeError, KeyFileError, NotSecured, StaleFreshness
from dbc.secoc import KEY_FILE_FORMAT, KeyRing, SecOCTransmitter, secoc_profiles
from hil.cli import main as hil_main
from plant_emulator.cli import main as plant_main
from plant_emulator.node import PlantNode
from plant_emulator.nodeconfig import NodeConfig
from runtime.cli import main as runtime_main
from runtime.config import RuntimeConfig
from runtime.loop import LoopCounters
from runtime.sender import Sender
from runtime.watchdog import REJECTION_FAULTS

SIGNALS = {
    "ValveCommand": {"ValveState": 3},
    "ClutchPosition": {"Position": 0.012},
    "ClutchPressure": {"PressureA": 350000.0, "PressureB": 101300.0},
    "ClutchReference": {"Reference": 0.015},
    "ClutchPreview": {"ReferenceAhead": 0.016, "PreviewHorizon": 0.1},
    "ControllerStatus": {"StatusPage": 0, "Mode": 1, "FaultBits": 0, "LeafIndex": 17},
    "ClutchTrajectory": {"TrajectoryStep": 0.01, **{f"Reference{k}": 0.010 + 0.0005 * k for k in range(1, 11)}},
}
SECURED = sorted(SIGNALS)


@pytest.fixture(scope="module")
def keys() -> KeyRing:
    return KeyRing.generate()


# ------------------------------------------------------------------ the contract
def test_the_dbc_authenticates_every_message_but_the_test_only_truth():
    profiles = secoc_profiles()
    assert sorted(profiles) == SECURED
    for name, p in profiles.items():
        # the trajectory preview is a 20-byte CAN FD PDU: 32 bytes secured
        pdu, secured = (20, 32) if name == "ClutchTrajectory" else (8, 20)
        assert (p.pdu_length, p.freshness_bits, p.mac_bits, p.secured_length) == (pdu, 32, 64, secured)
        assert p.data_id == dbc.data_id(p.name)
    assert dbc.secoc_lengths("PlantTruth") == (0, 0)


# ------------------------------------------------------------------ the codec
@pytest.mark.parametrize("name", SECURED)
def test_secured_frames_round_trip_and_carry_the_classical_frame(keys, name):
    plain, sec = FrameEncoder(), FrameEncoder(keys=keys)
    dec = FrameDecoder(keys=keys)
    for i in range(20):
        a, b = plain.encode(name, SIGNALS[name]), sec.encode(name, SIGNALS[name])
        n = secoc_profiles()[name].pdu_length                            # 8; 20 for the FD trajectory
        assert a.is_fd == (n > 8) and a.dlc == n and b.is_fd and b.dlc == n + 12 and len(b.data) == n + 12
        assert bytes(b.data[:n]) == bytes(a.data)                        # the authentic PDU
        assert int.from_bytes(bytes(b.data[n:n + 4]), "little") == i + 1  # freshness 1, 2, ...
        prof = secoc_profiles()[name]
        want = hmac.new(keys.key(name), prof.data_id.to_bytes(2, "little") + bytes(b.data[:n + 4]),
                        hashlib.sha256).digest()[:8]
        assert bytes(b.data[n + 4:]) == want                             # the documented MAC
        assert dec.decode(b).signals == FrameDecoder().decode(a).signals
    assert dec.rejections == {}


def test_without_keys_the_frames_are_the_classical_ones_and_fd_is_refused():
    enc, ref = FrameEncoder(), FrameEncoder()
    for _ in range(40):
        msg = enc.encode("ClutchPressure", SIGNALS["ClutchPressure"])
        assert bytes(msg.data) == bytes(ref.encode_pdu("ClutchPressure", SIGNALS["ClutchPressure"]))
        assert (msg.is_fd, msg.dlc) == (False, 8)
    secured = FrameEncoder(keys=KeyRing.generate()).encode("ClutchPosition", SIGNALS["ClutchPosition"])
    dec = FrameDecoder()
    with pytest.raises(FrameError) as err:
        dec.decode(secured)
    assert err.value.reason == "can_fd_frame" and REJECTION_FAULTS["can_fd_frame"] == int(Fault.CRC_ERROR)


def test_every_rejection_of_the_authenticator_is_auth_error_and_never_touches_the_e2e_state(keys):
    assert {r: REJECTION_FAULTS[r] for r in AUTH_REASONS} == dict.fromkeys(AUTH_REASONS, int(Fault.AUTH_ERROR))
    enc, dec = FrameEncoder(keys=keys), FrameDecoder(keys=keys)
    name = "ClutchPosition"
    first = enc.encode(name, SIGNALS[name])
    dec.decode(first)
    rx = dec.receiver(name)
    state = (rx.last_counter, rx.status, rx.allowed_delta, dict(rx.outcomes))
    good = enc.encode(name, SIGNALS[name])
    bad = []
    for bit in range(8 * 20):                     # every single-bit change of the secured PDU
        data = bytearray(good.data)
        data[bit // 8] ^= 1 << bit % 8
        bad.append((can.Message(arbitration_id=good.arbitration_id, is_extended_id=False, is_fd=True, data=data),
                    BadMac))
    bad.append((can.Message(arbitration_id=good.arbitration_id, is_extended_id=False,   # a downgrade
                            data=bytes(good.data[:8])), NotSecured))
    bad.append((first, StaleFreshness))            # a replay
    bad.append((can.Message(arbitration_id=good.arbitration_id, is_extended_id=False, is_fd=True,
                            data=bytes(good.data) + bytes(4)), BadLength))
    other = FrameEncoder(keys=KeyRing.generate())   # another session's keys
    other.secoc.freshness[name] = 100
    bad.append((other.encode(name, SIGNALS[name]), BadMac))
    for msg, error in bad:
        with pytest.raises(error):
            dec.decode(msg)
        assert (rx.last_counter, rx.status, rx.allowed_delta, dict(rx.outcomes)) == state
    assert dec.rejections == {"bad_mac": 161, "not_secured": 1, "stale_freshness": 1, "bad_length": 1}
    assert dec.decode(good).counter == 1            # the authentic frame still passes, in sequence
    with pytest.raises(StaleFreshness):
        dec.decode(good)


def test_the_freshness_counter_refuses_to_wrap(keys):
    tx = SecOCTransmitter(keys)
    tx.freshness["ValveCommand"] = 2 ** 32 - 2
    tx.protect("ValveCommand", bytes(8))
    with pytest.raises(EncodeError, match="exhausted"):
        tx.protect("ValveCommand", bytes(8))


def test_the_sender_signs_its_pre_encoded_valve_frames_and_is_unchanged_without_keys(keys):
    class Bus:
        def __init__(self):
            self.sent = []

        def send(self, msg, timeout=None):
            self.sent.append(msg)

    settings = RuntimeConfig().send
    plain_bus, sec_bus = Bus(), Bus()
    Sender(plain_bus, FrameEncoder(), settings, LoopCounters(), 2).send_command(3)
    sender = Sender(sec_bus, FrameEncoder(keys=keys), settings, LoopCounters(), 2)
    for u in (3, 2, 1) * 7:
        sender.send_command(u)
    ref = FrameEncoder().encode("ValveCommand", {"ValveState": 3})
    assert bytes(plain_bus.sent[0].data) == bytes(ref.data) and not plain_bus.sent[0].is_fd
    dec = FrameDecoder(keys=keys)
    assert [dec.decode(m).signals["ValveState"] for m in sec_bus.sent] == [3, 2, 1] * 7
    assert all(m.is_fd and len(m.data) == 20 for m in sec_bus.sent)


def test_the_plant_node_signs_its_sensors_and_takes_only_authentic_commands(keys, channel):
    with can.Bus(interface="virtual", channel=channel) as plant_bus, \
            can.Bus(interface="virtual", channel=channel) as ctrl_bus:
        node = PlantNode(plant_bus, None, NodeConfig(), keys=keys)
        ctrl_enc, ctrl_dec = FrameEncoder(keys=keys), FrameDecoder(keys=keys)
        node.start()
        got = {ctrl_dec.decode(m).name for m in iter(lambda: ctrl_bus.recv(0.0), None)}
        assert got == {"ClutchPosition", "ClutchPressure", "PlantTruth"}
        forged = FrameEncoder().encode("ValveCommand", {"ValveState": 3})          # no keys
        mac_guess = bytearray(ctrl_enc.encode("ValveCommand", {"ValveState": 3}).data)
        mac_guess[-1] ^= 0x01
        for msg in (forged, can.Message(arbitration_id=0x100, is_extended_id=False, is_fd=True, data=mac_guess)):
            assert node.handle_message(msg) is None
        assert node.commanded_valve == 0 and node.rejections == {"not_secured": 1, "bad_mac": 1}
        assert node.handle_message(ctrl_enc.encode("ValveCommand", {"ValveState": 3})) is not None
        assert node.commanded_valve == 3 and node.stats.commands_valid == 1


# ------------------------------------------------------------------ the key file
def test_a_generated_key_file_reads_back_mode_0600_and_never_shows_its_keys(tmp_path, keys):
    path = keys.write(tmp_path / "k.toml")
    assert os.stat(path).st_mode & 0o777 == 0o600
    back = KeyRing.from_file(path)
    assert all(back.key(n) == keys.key(n) for n in SECURED) and back.names == tuple(SECURED)
    assert keys.key("ValveCommand").hex() not in repr(back)
    with pytest.raises(KeyFileError, match="exists"):
        keys.write(path)
    keys.write(path, force=True)


def _key_file(tmp_path: Path, body: str, mode: int = 0o600) -> Path:
    path = tmp_path / "keys.toml"
    path.write_text(body)
    path.chmod(mode)
    return path


class Raw(str):
    """A TOML value written as is (not quoted)."""


def _keys_body(**override) -> str:
    """A key file: a random 128-bit key per authenticated message, ``override`` replacing some
    (None: left out; :class:`Raw`: written unquoted)."""
    table: dict = {n: os.urandom(16).hex() for n in SECURED}
    table.update(override)
    lines = [f'format = "{KEY_FILE_FORMAT}"', "[keys]"]
    lines += [f"{k} = {v}" if isinstance(v, Raw) else f'{k} = "{v}"' for k, v in table.items() if v is not None]
    return "\n".join(lines) + "\n"


BAD_KEY_FILES = {
    "short key": (lambda p: _key_file(p, _keys_body(ValveCommand="00" * 15)), "120 bit, must be 128..512"),
    "not hex": (lambda p: _key_file(p, _keys_body(ValveCommand="zz" * 16)), "not a hex string"),
    "not a string": (lambda p: _key_file(p, _keys_body(ValveCommand=Raw("[1, 2]"))), "must be a hex string"),
    "unknown message": (lambda p: _key_file(p, _keys_body(Clutch="ab" * 16)), "unknown message(s) Clutch"),
    "missing message": (lambda p: _key_file(p, _keys_body(ClutchPressure=None)), "no key for ClutchPressure"),
    "unauthenticated": (lambda p: _key_file(p, _keys_body(PlantTruth="ab" * 16)), "PlantTruth not authenticated"),
    "shared key": (lambda p: _key_file(p, _keys_body(ValveCommand="ab" * 16, ClutchPosition="ab" * 16)),
                   "share a key"),
    "world readable": (lambda p: _key_file(p, _keys_body(), 0o644), "chmod 600"),
    "format": (lambda p: _key_file(p, _keys_body().replace(KEY_FILE_FORMAT, "v0")), "format must be"),
    "no table": (lambda p: _key_file(p, f'format = "{KEY_FILE_FORMAT}"\n'), "no [keys] table"),
    "extra key": (lambda p: _key_file(p, "note = 1\n" + _keys_body()), "unknown key(s) note"),
    "not toml": (lambda p: _key_file(p, "[keys\n"), "invalid TOML"),
    "latin-1": (lambda p: _key_file(p, "# Schl\xfcssel\n"), None),
    "missing": (lambda p: p / "none.toml", "key file not found"),
    "directory": (lambda p: p, "key path is a directory"),
    "device": (lambda p: Path("/dev/zero"), "not a regular file"),
    "too large": (lambda p: _key_file(p, "#" * (64 * 1024 + 1)), "larger than 65536 bytes"),
    "in the checkout": (lambda p: Path(dbc.__file__).resolve().parents[1] / "configs" / "keys.toml",
                        "inside the project's checkout"),
}


@pytest.mark.parametrize("case", sorted(BAD_KEY_FILES))
def test_a_bad_key_file_is_one_clean_line(tmp_path, case):
    make, text = BAD_KEY_FILES[case]
    path = make(tmp_path)
    if case == "latin-1":
        path.write_bytes("# Schl\xfcssel\n".encode("latin-1"))
        text = "not UTF-8"
    with pytest.raises(KeyFileError) as err:
        KeyRing.from_file(path)
    msg = str(err.value)
    assert text in msg and "\n" not in msg and msg.startswith(str(path))


# ------------------------------------------------------------------ the CLIs
def test_keygen_writes_a_key_file_every_cli_takes_and_bad_ones_exit_2(tmp_path, capsys):
    out = tmp_path / "session.toml"
    assert runtime_main(["keygen", "--out", str(out)]) == 0
    assert KeyRing.from_file(out).names == tuple(SECURED)
    assert runtime_main(["keygen", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "exists" in err
    bad = _key_file(tmp_path, _keys_body(ValveCommand="00" * 8))
    for main, argv in ((runtime_main, ["run", "-i", "virtual", "-c", "x", "--duration", "0.1", "--key-file", str(bad)]),
                       (plant_main, ["run", "--out", str(tmp_path / "p"), "--key-file", str(bad)]),
                       (hil_main, ["run", "--out", str(tmp_path / "h"), "--key-file", str(bad)]),
                       (hil_main, ["play", "-i", "virtual", "-c", "x", "--key-file", str(bad)])):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and "64 bit, must be 128..512" in err and "Traceback" not in err


def test_keygen_for_your_own_contract_and_the_bench_on_it(tmp_path, capsys):
    """``keygen --contract``: keys for the contract DBC's authenticated messages; ``qempc-hil run
    --contract --key-file`` runs on them; the clutch's key file is refused for it in one line."""
    from support import DC_CONTRACT, DC_TOML, DC_TREE

    motor = tmp_path / "motor.toml"
    assert runtime_main(["keygen", "--contract", str(DC_CONTRACT), "--out", str(motor)]) == 0
    assert '"messages": ["MotorCommand", "MotorFeedback", "MotorReference", "MotorStatus"]' in capsys.readouterr().out
    clutch = KeyRing.generate().write(tmp_path / "clutch.toml")
    bench = ["run", "--contract", str(DC_CONTRACT), "--config", str(DC_TOML), "--tree", str(DC_TREE),
             "--profile", "step:0=0.5,0.2=1.0", "--duration", "0.3", "--s0", "theta=0.5,omega=0", "--no-plot"]
    assert hil_main([*bench, "--out", str(tmp_path / "bad"), "--key-file", str(clutch)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "unknown message(s)" in err and "MotorFeedback" in err
    assert hil_main([*bench, "--out", str(tmp_path / "ok"), "--key-file", str(motor)]) == 0
    frames = list(can.LogReader(str(tmp_path / "ok" / "seed0" / "bus.blf")))
    assert len(frames) == 4 * 31 and all(m.is_fd and len(m.data) in (16, 20) for m in frames)


def test_the_plant_cli_runs_authenticated(tmp_path, capsys):
    key_file = KeyRing.generate().write(tmp_path / "k.toml")
    assert plant_main(["run", "--out", str(tmp_path / "p"), "--duration", "0.2", "--no-plot",
                       "--key-file", str(key_file)]) == 0
    import json
    summary = json.loads((tmp_path / "p" / "summary.json").read_text())
    assert summary["node"]["rejections"] == {} and summary["node"]["commands_valid"] == 20
    frames = list(can.LogReader(str(tmp_path / "p" / "bus.blf")))
    assert {(m.arbitration_id, m.is_fd, len(m.data)) for m in frames} == \
        {(0x100, True, 20), (0x110, True, 20), (0x111, True, 20), (0x700, False, 8)}


def test_a_bus_log_format_that_drops_fd_frames_is_refused_with_keys(tmp_path, capsys):
    key_file = KeyRing.generate().write(tmp_path / "k.toml")
    for main, argv in ((runtime_main, ["run", "-i", "virtual", "-c", "x", "--duration", "0.1",
                                       "--bus-log", str(tmp_path / "b.trc")]),
                       (plant_main, ["run", "--out", str(tmp_path / "p"), "--bus-log", "bus.trc"]),
                       (hil_main, ["run", "--out", str(tmp_path / "h"), "--bus-log", "bus.trc"])):
        assert main([*argv, "--key-file", str(key_file)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and "cannot log the CAN FD frames" in err


def test_an_authenticated_bench_run_is_the_same_closed_loop_as_a_key_less_one(tmp_path):
    """qempc-hil run with and without a key file: every value of cycles.csv equal but the
    timing columns, truth.csv identical, 0 rejections, secured FD frames on the bus."""
    import csv

    from hil.run import RunOptions, run_hil
    from support import SHIPPED_TREE

    key_file = KeyRing.generate().write(tmp_path / "k.toml")
    results = {}
    for name, keys in (("plain", None), ("auth", key_file)):
        res = run_hil(RunOptions(tree=SHIPPED_TREE, profile="clutch-typical", duration=0.6, out_dir=tmp_path / name,
                                 plot=False, bus_log="bus.asc", key_file=keys))
        assert res.summary["loop"]["rejections"] == {} and res.summary["node"]["rejections"] == {}
        results[name] = list(csv.DictReader(open(tmp_path / name / "cycles.csv")))
    timing = {"wall", "compute_us", "latency_ms", "period_ms"}
    plain, auth = results["plain"], results["auth"]
    assert len(plain) == len(auth) == 61
    assert [{k: v for k, v in r.items() if k not in timing} for r in plain] == \
        [{k: v for k, v in r.items() if k not in timing} for r in auth]
    assert (tmp_path / "plain" / "truth.csv").read_bytes() == (tmp_path / "auth" / "truth.csv").read_bytes()
    fd = {m.arbitration_id for m in can.LogReader(str(tmp_path / "auth" / "bus.asc")) if m.is_fd and len(m.data) == 20}
    assert fd == {0x100, 0x110, 0x111, 0x120, 0x121, 0x300}


@pytest.mark.slow
def test_an_authenticated_comparison_costs_what_the_key_less_one_does(tmp_path):
    """qempc-hil compare --key-file (run_compare key_file): the same closed-loop costs, seed by
    seed, as without keys (explicit and relay, 2 seeds, 0.6 s of clutch-typical)."""
    from hil.compare import run_compare

    key_file = KeyRing.generate().write(tmp_path / "k.toml")
    costs = {}
    for name, keys in (("plain", None), ("auth", key_file)):
        comp = run_compare("clutch-typical", ("explicit", "relay"), out_dir=tmp_path / name, duration=0.6,
                           noise_seeds=2, gap=False, plot=False, key_file=keys)
        costs[name] = {c: [s["closed_loop_cost"] for s in comp[c]["per_seed"]] for c in ("explicit", "relay")}
    assert costs["plain"] == costs["auth"] and all(len(v) == 2 for v in costs["auth"].values())
