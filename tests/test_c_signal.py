"""The C contract-table core (ecu/qempc_sig.c, issue 23) sends what the Python SignalLoop sends.

DC motor lockstep HIL runs of the Python runtime (``qempc-hil run --contract``, in process) are
replayed through the C core by ecu/qempc_sig_replay.py: the frames the controller received, at the
loop's times, cycle by cycle; every frame the C core sends (command and status) is compared byte
for byte with the controller's frames in the run's bus log, every cycle's record (u, mode, fault
bits, leaf, depth, x~, y, r, ...) bit for bit with cycles.csv, the counters, timeouts and
rejections with summary.json, and the shutdown frames with the Python codec's. Fast part: two
nominal seeds, a dropout and a CRC fault; the comparison sees a one-bit change; a hook source is
refused in one line. Slow part: the warning gates (both layouts) and the core's library calls,
every other fault kind, the recovery levels, the derivative source and the command line.
"""
from __future__ import annotations

import csv
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "ecu"))
import qempc_build  # noqa: E402
import qempc_gen_sig  # noqa: E402
import qempc_sig_replay  # noqa: E402

EX = ROOT / "examples" / "dc_motor"
CONTRACT = EX / "dc_motor.contract.toml"
CONFIG = EX / "dc_motor.toml"
TREE = EX / "dc_motor.npz"
PROFILE = "step:0=0.5,1=2.0,2.5=1.0,3.5=2.5"


def _build(out: Path, contract: Path = CONTRACT, layout: str = "standard",
           opt: str = "-O0") -> tuple[qempc_build.Sources, Path]:
    src = qempc_gen_sig.generate(out, contract, TREE, None, layout)
    return src, qempc_gen_sig.build(src, opt=opt)


def record_run(out: Path, faults=(), seeds=(0,), contract: Path = CONTRACT, profile: str = PROFILE,
               s0=(0.5, 0.0), duration: float = 1.5) -> Path:
    """A lockstep DC motor HIL run of the Python SignalLoop, in process; its directory."""
    from hil.cli import _fault
    from hil.contract_run import ContractRunOptions, run_contract_hil

    run_contract_hil(ContractRunOptions(contract=contract, config=CONFIG, tree=TREE, profile=profile,
                                        duration=duration, out_dir=out, clock="lockstep", seeds=tuple(seeds),
                                        noise={"theta": 0.002, "omega": 0.05}, s0=list(s0),
                                        faults=tuple(_fault(f) for f in faults), plot=False))
    return out


def _contract_variant(tmp: Path, name: str, omega: str) -> Path:
    """The DC motor's contract with another source for omega (the DBC by absolute path)."""
    text = CONTRACT.read_text()
    text = text.replace('dbc = "dc_motor.dbc"', f'dbc = "{(EX / "dc_motor.dbc").as_posix()}"')
    text = text.replace('omega = { signal = "MotorFeedback.Speed" }', f"omega = {omega}")
    path = tmp / f"{name}.contract.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def sig_lib(tmp_path_factory):
    """The signal core of the DC motor's contract and tree, built once (-O0: the fast part's budget)."""
    return _build(tmp_path_factory.mktemp("sig"))[1]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("runs")
    return {"nominal": record_run(base / "nominal", seeds=(0, 1)),
            "drop": record_run(base / "drop", ("drop:MotorFeedback:1.0:1.1",)),
            "crc": record_run(base / "crc", ("corrupt_crc:MotorFeedback:1.0:1.05",))}


def _check(res: dict, cycles: int = 151) -> None:
    assert res["differences"] == 0, res["first_differences"]
    assert res["cycles"] == res["cycles_recorded"] == cycles
    assert res["frames"] == res["frames_recorded"] == 2 * cycles     # command + status per cycle
    assert res["counters_compared"] == 23


@pytest.mark.parametrize("seed", [0, 1])
def test_replay_nominal(sig_lib, runs, seed):
    res = qempc_sig_replay.replay(runs["nominal"] / f"seed{seed}", sig_lib, CONTRACT, TREE)
    _check(res)
    assert res["modes"] == [0, 1] and res["watchdog_cycles"] == 0


def test_replay_dropout(sig_lib, runs):
    """0.1 s without MotorFeedback: watchdog cycles, MESSAGE_TIMEOUT, failsafe, settling, resume."""
    res = qempc_sig_replay.replay(runs["drop"] / "seed0", sig_lib, CONTRACT, TREE)
    _check(res)
    assert res["modes"] == [0, 1, 2] and res["watchdog_cycles"] >= 5 and res["failsafe_cycles"] >= 10
    assert int(res["fault_bits"], 16) & 0x0001


def test_replay_corrupt_crc(sig_lib, runs):
    """Inverted Crc bytes: rejections (CRC_ERROR), the timeout they lead to, failsafe."""
    res = qempc_sig_replay.replay(runs["crc"] / "seed0", sig_lib, CONTRACT, TREE)
    _check(res)
    assert res["modes"] == [0, 1, 2] and int(res["fault_bits"], 16) & 0x0008
    assert res["frames_received"] == 302


def test_the_comparison_sees_a_change(sig_lib, runs, tmp_path):
    """One bit of one recorded x~ value, one recorded status byte: each is a difference."""
    run = tmp_path / "run"
    shutil.copytree(runs["nominal"] / "seed0", run)
    rows = list(csv.reader(open(run / "cycles.csv", newline="")))
    col = rows[0].index("x_omega")
    old = float(rows[1 + 40][col])
    rows[1 + 40][col] = repr(old * (1 + 2 ** -52))
    assert float(rows[1 + 40][col]) != old
    with open(run / "cycles.csv", "w", newline="") as f:
        csv.writer(f).writerows(rows)
    res = qempc_sig_replay.replay(run, sig_lib, CONTRACT, TREE)
    assert res["differences"] == 1 and res["first_differences"][0][:3] == ["cycle", 40, "x_omega"]
    # another seed's frames against this seed's record: the decisions and frames differ
    res = qempc_sig_replay.replay(runs["nominal"] / "seed1", sig_lib, CONTRACT, TREE)
    assert res["differences"] == 0
    other = tmp_path / "other"
    shutil.copytree(runs["nominal"] / "seed1", other)
    shutil.copy(runs["nominal"] / "seed0" / "cycles.csv", other / "cycles.csv")
    assert qempc_sig_replay.replay(other, sig_lib, CONTRACT, TREE)["differences"] > 0


def test_a_hook_source_is_refused_in_one_line(tmp_path):
    contract = _contract_variant(tmp_path, "hook", '{ hook = "mymod:speed", unit = "rad/s" }')
    with pytest.raises(qempc_gen_sig.Unsupported) as exc:
        qempc_gen_sig.generate(tmp_path / "out", contract, TREE)
    text = str(exc.value)
    assert "\n" not in text and "[parameters] omega: hook 'mymod:speed'" in text and "C core cannot run" in text


def test_a_run_recorded_with_keys_is_refused_in_one_line(sig_lib, tmp_path, capsys):
    """The C core has no SecOC: a run whose bus log holds the secured CAN FD frames is not replayed
    (exit 2, one line), rather than reported as thousands of differences."""
    from dbc.contract import load_contract
    from dbc.secoc import KeyRing
    from hil.contract_run import ContractRunOptions, run_contract_hil

    keys = KeyRing.generate(load_contract(CONTRACT).db)
    run_contract_hil(ContractRunOptions(contract=CONTRACT, config=CONFIG, tree=TREE, profile=PROFILE, duration=0.2,
                                        out_dir=tmp_path, clock="lockstep", s0=[0.5, 0.0], plot=False, key_file=keys))
    assert qempc_sig_replay.main([str(tmp_path / "seed0"), "--lib", str(sig_lib)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "SecOC key file" in err and "the C core has no SecOC" in err


# ------------------------------------------------------------------------------------ slow
FAULT_RUNS = {
    "repeat": ("repeat_counter:MotorFeedback:1.0:1.05",),
    "length": ("wrong_length:MotorFeedback:1.0:1.03",),
    "bias": ("bias:MotorFeedback:Angle:4.0:1.0:1.1",),        # out of the DBC range: rejected
    "bias-implausible": ("bias:MotorFeedback:Speed:20.0:1.0:1.1",),  # in the DBC range, not [plausibility]
    "stuck": ("stuck:MotorFeedback:1.0:1.1",),
    "delay": ("delay:MotorFeedback:0.02:1.0:1.2",),
    "several": ("drop:MotorFeedback:0.5:0.52", "corrupt_crc:MotorFeedback:0.8:0.82",
                "repeat_counter:MotorFeedback:1.2:1.25"),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(FAULT_RUNS))
def test_replay_faults(sig_lib, tmp_path, name):
    run = record_run(tmp_path / name, FAULT_RUNS[name])
    _check(qempc_sig_replay.replay(run / "seed0", sig_lib, CONTRACT, TREE))


@pytest.mark.slow
def test_replay_recovery(sig_lib, tmp_path):
    """Starting above y_max at full speed: the [recovery] level above_y_max (CONSTRAINT_RECOVERY)."""
    run = record_run(tmp_path / "rec", profile="step:0=2.8", s0=(2.95, 10.0))
    res = qempc_sig_replay.replay(run / "seed0", sig_lib, CONTRACT, TREE)
    _check(res)
    assert int(res["fault_bits"], 16) & 0x0800


@pytest.mark.slow
def test_replay_derivative_source(tmp_path):
    """omega from the filtered derivative of the angle (DerivativeFilter), with a dropout that resets it."""
    contract = _contract_variant(tmp_path, "deriv",
                                 '{ derivative = "MotorFeedback.Angle", noise = 0.002, acceleration = 10.0 }')
    _, lib = _build(tmp_path / "lib", contract)
    run = record_run(tmp_path / "run", ("drop:MotorFeedback:1.0:1.05", "corrupt_crc:MotorFeedback:0.6:0.62"),
                     contract=contract)
    res = qempc_sig_replay.replay(run / "seed0", lib, contract, TREE)
    _check(res)
    rows = list(csv.DictReader(open(run / "seed0" / "cycles.csv", newline="")))
    omega = [float(r["x_omega"]) for r in rows]
    assert sum(v != v for v in omega) >= 3 and sum(abs(v) > 0.5 for v in omega if v == v) >= 10


def _checked_contract(tmp: Path) -> Path:
    """The DC motor's contract whose angle may change by at most 0.15 rad per cycle and whose speed
    may not repeat one value in 4 frames in a row ([plausibility] max_step, frozen)."""
    text = CONTRACT.read_text().replace('dbc = "dc_motor.dbc"', f'dbc = "{(EX / "dc_motor.dbc").as_posix()}"')
    for old, new in (('"MotorFeedback.Angle" = [-0.2, 3.2]', '"MotorFeedback.Angle" = { range = [-0.2, 3.2], max_step = 0.15 }'),
                     ('"MotorFeedback.Speed" = [-12.0, 12.0]', '"MotorFeedback.Speed" = { range = [-12.0, 12.0], frozen = 4 }')):
        assert old in text
        text = text.replace(old, new)
    path = tmp / "checked.contract.toml"
    path.write_text(text)
    return path


def test_replay_step_and_frozen_checks(tmp_path):
    """[plausibility] max_step and frozen in C as in Python: nominal, an angle that jumps by 0.5 rad
    (bias, in range: the step check) and a frozen feedback (stuck: the speed's frozen check); both
    faults fail safe with SENSOR_IMPLAUSIBLE in Python and the C core sends the same."""
    contract = _checked_contract(tmp_path)
    _, lib = _build(tmp_path / "lib", contract)
    for name, faults in (("nominal", ()), ("jump", ("bias:MotorFeedback:Angle:0.5:1.0:1.1",)),
                         ("stuck", ("stuck:MotorFeedback:1.0:1.1",))):
        run = record_run(tmp_path / name, faults, contract=contract)
        res = qempc_sig_replay.replay(run / "seed0", lib, contract, TREE)
        _check(res)
        implausible = int(json.loads((run / "seed0" / "summary.json").read_text())["loop"]["counters"]
                          ["implausible_cycles"])
        assert (implausible == 0) if name == "nominal" else (implausible >= 5 and int(res["fault_bits"], 16) & 0x0400)


@pytest.mark.slow
def test_replay_compact_layout_and_cli(tmp_path):
    run = record_run(tmp_path / "run", ("drop:MotorFeedback:1.0:1.1",), seeds=(3,))
    _, lib = _build(tmp_path / "lib", layout="compact")
    _check(qempc_sig_replay.replay(run / "seed3", lib, CONTRACT, TREE))
    cmd = [sys.executable, str(ROOT / "ecu" / "qempc_sig_replay.py"), str(run / "seed3"), "--lib", str(lib)]
    assert subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT).returncode == 0
    text = (run / "seed3" / "cycles.csv").read_text().splitlines()
    head = text[0].split(",")
    row = text[20].split(",")
    row[head.index("u")] = "1" if row[head.index("u")] != "1" else "-1"
    text[20] = ",".join(row)
    (run / "seed3" / "cycles.csv").write_text("\n".join(text) + "\n")
    assert subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT).returncode == 1


@pytest.mark.slow
@pytest.mark.parametrize("layout", ["standard", "compact"])
def test_warning_gates(tmp_path, layout):
    """0 warnings with -Werror: gcc, clang -Weverything, arm-none-eabi-gcc M4F and M7, on the core and
    everything it is built from (generated code included); the core calls memset only."""
    if not all(shutil.which(cc) for cc in ("gcc", "clang", "arm-none-eabi-gcc")):
        pytest.skip("a compiler of the gates is missing")
    src = qempc_gen_sig.generate(tmp_path, CONTRACT, TREE, None, layout)
    gates = qempc_build.warning_gates(src, m7=True, harness=False)
    assert set(gates) == {"gcc", "clang", "arm-none-eabi-gcc", "arm-none-eabi-gcc-m7"}
    assert all(diags == [] for diags in gates.values()), gates
    assert qempc_build.core_imports(src) <= {"memset", "memcpy"}
    text = (ROOT / "ecu" / "qempc_sig.c").read_text() + (ROOT / "ecu" / "qempc_sig.h").read_text()
    assert not re.search(r"\b(malloc|calloc|realloc|free|printf|fprintf|puts)\s*\(", text)
    includes = set(re.findall(r'#include [<"]([^>"]+)[>"]', text))
    assert includes == {"qempc_sig.h", "qempc_rx.h", "qempc_schedule.h", "qempc_sig_params.h", "qempc_contract.h",
                        "qempc_tree.h",
                        "stdbool.h", "stddef.h", "stdint.h", "math.h", "string.h"}


# ------------------------------------------------------------------------------------ failing sends
class _FlakyBus:
    """A bus for the Python loop: recv() returns the queued frames; send() fails at the attempts in
    ``fail`` (indices over all attempts) and logs every attempt (id, data, went out)."""

    def __init__(self, fail: set[int]) -> None:
        self.queue: list = []
        self.fail = fail
        self.attempts: list[tuple[int, bytes, bool]] = []

    def recv(self, timeout=None):
        return self.queue.pop(0) if self.queue else None

    def send(self, msg, timeout=None):
        import can

        ok = len(self.attempts) not in self.fail
        self.attempts.append((msg.arbitration_id, bytes(msg.data), ok))
        if not ok:
            raise can.CanError("injected send failure")


def test_failing_sends_equal_the_python_sender(sig_lib, runs):
    """The recorded frames of the dropout run into the Python SignalLoop over a bus whose sends fail
    (commands: retries, failures; status: skips and the doubling back-off, pending fault bits,
    SEND_ERROR), and into the C core driven through qempc_sig_decide / _actuate / _status_result with
    the same send outcomes: every attempted frame, every cycle's decision, the counters equal."""
    import random

    import qempc_sig_py
    from dbc.contract import load_contract
    from runtime.config import load_runtime_config
    from runtime.controllers import ExplicitController
    from runtime.signal_loop import SignalLoop, columns, problem_facts
    from runtime.tree import TreeArtifact

    tree = TreeArtifact.load(TREE)
    facts = problem_facts(tree)
    contract = load_contract(CONTRACT)
    cfg = load_runtime_config(None)
    rng = random.Random(23)
    fail = {i for i in range(60, 260) if rng.random() < 0.35} | set(range(120, 150))   # a burst: an outage
    bus = _FlakyBus(fail)
    loop = SignalLoop(bus, ExplicitController(tree), contract, facts, cfg, deadline_check=False)
    core = qempc_sig_py.SigCore(sig_lib, deadline_check=False)
    cols = columns(facts.param_names)
    own = {contract.db.get_message_by_name(n).frame_id: n for n in (contract.command.message, contract.status.message)}
    rx, _tx, last = qempc_sig_replay.read_bus(runs["drop"] / "seed0" / "bus.blf", facts.ts, tuple(own))
    grace = cfg.loop.trigger_grace * facts.ts
    cycles = skipped = failed_status = 0
    for k in range(last + 1):
        t = k * facts.ts
        bus.queue.extend(rx.get(k, ()))
        for m in rx.get(k, ()):
            core.receive(m, t)
        n0 = len(bus.attempts)
        row = loop.service(t)
        if row is None:
            t += grace
            row = loop.service(t)
        due = core.due(t)
        if row is None:
            assert due == qempc_sig_py.NONE
            continue
        cycles += 1
        assert due == (qempc_sig_py.TRIGGERED if row[cols.index("trigger")] else qempc_sig_py.WATCHDOG)
        attempts = bus.attempts[n0:]
        cmd = [a for a in attempts if own[a[0]] == contract.command.message]
        status = [a for a in attempts if own[a[0]] == contract.status.message]
        frame = core.decide(t, due == qempc_sig_py.TRIGGERED)
        assert cmd and all(bytes(frame.data) == a[1] for a in cmd), k
        went_out = any(a[2] for a in cmd)
        out = core.actuate(went_out, sum(not a[2] for a in cmd))
        assert [bytes(f.data) for f in out] == [a[1] for a in status], k
        if status and not status[0][2]:
            core.status_result(False)
            failed_status += 1
        skipped += not status
        rec = core.record()
        for name, attr in (("u", "u"), ("mode", "mode"), ("faults", "faults"), ("leaf", "leaf"), ("lost", "lost")):
            assert getattr(rec, attr) == row[cols.index(name)], (k, name)
    assert cycles == 151 and skipped >= 5 and failed_status >= 5
    py = loop.counters.as_dict()
    c = core.counters()
    for name in qempc_sig_replay.COUNTERS:
        assert c[name] == py[name], name
    assert py["send_failures"] > 0 and py["send_retries"] > 0 and py["status_skipped"] > 0
    n0 = len(bus.attempts)
    loop.close()
    assert [bytes(f.data) for f in core.close()] == [a[1] for a in bus.attempts[n0:]]
