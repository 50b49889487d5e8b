"""Bad inputs from a generator (issue 22, item 6): trees, TOML, CSV, CLI arguments, sizes and
encodings, at least 500 invocations, each with a clean outcome and never a traceback.

A clean outcome is one of: exit status 0 (the input was valid after all), exit status 2 with
the error as the last line of stderr (``prog: error: ...``; argparse's usage lines may come
before it), or, for a library entry point, a :class:`qempc.errors.QempcError` whose message is
one line naming the file. Every invocation is counted in :data:`OUTCOMES`; the last test checks
the count and that none was a traceback. The CLIs are called in-process (``main(argv)``);
:func:`test_real_processes_with_a_memory_limit` spawns a few real ones with an address-space
limit on ``/dev/zero`` inputs (0 out-of-memory).

Also here: the findings of issue 22 that are no generator's: ``--bus-log x.trc`` runs in
``qempc-runtime run`` and ``qempc-hil run``; a ``ValueError`` from ``bus.send`` is a counted send
error; duplicated, out-of-order and truncated cycle records in ``qempc-hil metrics``.
"""
from __future__ import annotations

import collections
import contextlib
import io
import json
import os
import random
import resource
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import can
import numpy as np
import pytest

import hil.cli
import runtime.cli
from hil.profiles import load_profile
from qempc.errors import QempcError
from qempc.logfiles import read_bus_log
from qempc.tomlconf import MAX_TEXT_BYTES
from runtime.config import (check_runtime_with_problem, load_problem_config, load_runtime_config)
from runtime.controllers import ExplicitController
from runtime.cyclelog import load_cycle_record
from runtime.loop import ControlLoop
from support import CLUTCH_TOML, ROOT, RUNTIME_TOML, ScriptedNode, TS, console_command, tiny_tree, virtual_bus

#: outcome counts per category: "clean" or "traceback" (a test fails on the first one anyway)
OUTCOMES: collections.Counter = collections.Counter()
ENCODINGS = ("utf-8", "utf-8-sig", "latin-1", "cp1252", "utf-16", "utf-16-le", "utf-16-be", "utf-32",
             "shift_jis", "koi8-r")
#: text with characters outside ASCII (a comment in German, Japanese, Russian)
NON_ASCII = "# Kupplungsdruck über P_0; 圧力; давление\n"


# --------------------------------------------------------------------------- the outcome checks
def _call_main(main, argv: list[str], capsys) -> tuple[int, str, str]:
    """``main(argv)`` in-process: (exit status, stdout, stderr); a traceback fails the test."""
    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:           # argparse: usage error
        code = exc.code if isinstance(exc.code, int) else 2
    except BaseException as exc:        # noqa: BLE001 - what a clean CLI never lets out
        OUTCOMES["traceback"] += 1
        raise AssertionError(f"{argv}: {type(exc).__name__} escaped main: {exc}") from exc
    out, err = capsys.readouterr()
    return code, out, err


def check_cli(main, prog: str, argv: list[str], capsys, category: str, ok=(0, 2)) -> tuple[int, str, str]:
    """A clean CLI outcome (module docstring); returns (status, stdout, stderr)."""
    code, out, err = _call_main(main, argv, capsys)
    assert "Traceback" not in err and "Traceback" not in out, f"{argv}: {err}"
    assert code in ok, f"{argv}: exit {code}: {err}"
    if code == 2:
        last = err.rstrip("\n").splitlines()[-1] if err.strip() else ""
        assert last.startswith(f"{prog}") and ": error: " in last, f"{argv}: {err!r}"
        if "usage:" not in err:         # not argparse's: the error is the one line on stderr
            assert len(err.strip().splitlines()) == 1 + err.count("WARNING"), f"{argv}: {err!r}"
    OUTCOMES[category] += 1
    return code, out, err


def check_call(fn, path: Path, category: str) -> object:
    """A library entry point on ``path``: its result, or a QempcError of one line naming the file."""
    try:
        result = fn(path)
    except QempcError as exc:
        msg = str(exc)
        assert "\n" not in msg and str(path) in msg, f"{path}: {msg!r}"
        OUTCOMES[category] += 1
        return exc
    except BaseException as exc:        # noqa: BLE001
        OUTCOMES["traceback"] += 1
        raise AssertionError(f"{path}: {type(exc).__name__}: {exc}") from exc
    OUTCOMES[category] += 1
    return result


def _encode(text: str, encoding: str) -> bytes:
    return text.encode(encoding, errors="replace")


def _is_error(result: object) -> bool:
    return isinstance(result, QempcError)


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """One short test-bench run (0.3 s, shipped tree) with its bus log in TRC, the format
    issue 22 found raising TypeError."""
    out = tmp_path_factory.mktemp("hil") / "run"
    code = hil.cli.main(["run", "--out", str(out), "--duration", "0.3", "--no-plot", "--bus-log", "bus.trc"])
    assert code == 0
    return out


@pytest.fixture
def devices(tmp_path) -> dict[str, Path]:
    """Files of every size and kind: /dev/zero (with a .csv / .toml name), a sparse file over the
    limit, an empty file, a directory, a missing file."""
    out = {}
    for suffix in (".toml", ".csv"):
        link = tmp_path / f"zero{suffix}"
        link.symlink_to("/dev/zero")
        out[f"zero{suffix}"] = link
        big = tmp_path / f"big{suffix}"
        with open(big, "wb") as fh:
            fh.truncate(MAX_TEXT_BYTES + 1)
        out[f"big{suffix}"] = big
        empty = tmp_path / f"empty{suffix}"
        empty.write_bytes(b"")
        out[f"empty{suffix}"] = empty
        d = tmp_path / f"dir{suffix}"
        d.mkdir()
        out[f"dir{suffix}"] = d
        out[f"missing{suffix}"] = tmp_path / f"missing{suffix}"
    out["/dev/zero"] = Path("/dev/zero")
    return out


# --------------------------------------------------------------------------- sizes and kinds
def test_every_config_and_profile_path_refuses_devices_huge_empty_and_missing_files(devices, run_dir, tmp_path,
                                                                                    capsys):
    chan = f"bad-{uuid.uuid4().hex}"
    n = 0
    for name, path in devices.items():
        if not name.endswith(".csv"):
            for argv in (["check", "--config", path],
                         ["run", "-i", "virtual", "-c", chan, "--max-cycles", "1", "-q", "--runtime-config", path],
                         ["run", "-i", "virtual", "-c", chan, "--max-cycles", "1", "-q", "--config", path]):
                code, _, err = check_cli(runtime.cli.main, "qempc-runtime", argv, capsys, "sizes")
                # an empty runtime file is the defaults (every key is optional)
                assert (code == 0 and name == "empty.toml" and "--runtime-config" in argv) or \
                    (code == 2 and str(path) in err), (argv, err)
                n += 1
            hil_runs = [["metrics", run_dir, "--config", path]]
            if not name.startswith("empty"):    # an empty plant or runtime file would run the bench
                hil_runs += [["run", "--out", tmp_path / "o", "--plant-config", path, "--no-plot"],
                             ["run", "--out", tmp_path / "o", "--runtime-config", path, "--no-plot"]]
            for argv in hil_runs:
                code, _, err = check_cli(hil.cli.main, "qempc-hil", argv, capsys, "sizes")
                assert code == 2 and str(path) in err
                n += 1
        if name.endswith((".csv", ".toml")):
            for argv in (["play", "--profile", path, "-i", "virtual", "-c", chan, "-q", "--duration", "0.01"],
                         ["run", "--out", tmp_path / "o", "--profile", path, "--no-plot"]):
                code, _, err = check_cli(hil.cli.main, "qempc-hil", argv, capsys, "sizes")
                assert code == 2 and str(path) in err
                n += 1
    # the truth recording and the cycle record of metrics
    for name in ("zero.csv", "big.csv", "empty.csv", "dir.csv"):
        code, _, err = check_cli(hil.cli.main, "qempc-hil", ["metrics", run_dir, "--truth", devices[name]],
                                 capsys, "sizes", ok=(1, 2))
        n += 1
        rd = tmp_path / f"rd-{name}"
        shutil.copytree(run_dir, rd)
        (rd / "cycles.csv").unlink()
        os.symlink(devices[name], rd / "cycles.csv") if name != "dir.csv" else (rd / "cycles.csv").mkdir()
        code, _, err = check_cli(hil.cli.main, "qempc-hil", ["metrics", rd], capsys, "sizes")
        assert code == 2, err
        n += 1
    assert n >= 60


def test_key_files_of_every_kind_and_encoding_are_refused_in_one_line(devices, tmp_path, capsys):
    """SecOC key files (``qempc-runtime run --key-file``) and tree-signing keys (``check
    --trusted-key``, ``qempc-partition sign --key``): devices, huge, empty, directories, missing,
    every encoding and random bytes, all mode 0600: exit status 2, one line naming the file."""
    import partition_tools.cli

    rng = random.Random(5)
    files = dict(devices)
    for enc in ENCODINGS:
        for kind, text in (("secoc", 'format = "qempc-secoc-keys/1"\n[keys]\nValveCommand = "00"\n'),
                           ("ed25519", "ed25519-public-key " + "ab" * 32 + "\n")):
            f = tmp_path / f"{kind}-{enc}.key"
            f.write_bytes(_encode(NON_ASCII + text, enc))
            files[f.name] = f
    for i in range(6):
        f = tmp_path / f"random-{i}.key"
        f.write_bytes(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))))
        files[f.name] = f
    for f in files.values():
        if f.is_file() and not f.is_symlink():
            os.chmod(f, 0o600)
    chan = f"keys-{uuid.uuid4().hex}"
    tree = tmp_path / "tiny.npz"
    tiny_tree().save(tree)
    n = 0
    for name, path in files.items():
        cases = [(runtime.cli.main, "qempc-runtime",
                  ["run", "--tree", tree, "-i", "virtual", "-c", chan, "--max-cycles", "1", "-q", "--key-file", path]),
                 (runtime.cli.main, "qempc-runtime", ["check", "--tree", tree, "--trusted-key", path]),
                 (partition_tools.cli.main, "qempc-partition",
                  ["sign", tree, "--key", path, "--out", tmp_path / "signed.npz"])]
        for main, prog, argv in cases:
            code, _, err = check_cli(main, prog, argv, capsys, "keys")
            # a UTF-8 public key file is a valid key (its first line a comment): then the unsigned tree
            assert code == 2 and (str(path) in err or "the tree is not signed" in err), (argv, err)
            n += 1
    assert n >= 90


# --------------------------------------------------------------------------- encodings
def test_toml_configs_and_profiles_in_every_encoding(tmp_path, capsys):
    """UTF-8 (with or without BOM) reads; every other encoding is one line naming the file."""
    runtime_text = NON_ASCII + RUNTIME_TOML.read_text(encoding="utf-8")
    problem_text = NON_ASCII + CLUTCH_TOML.read_text(encoding="utf-8")
    csv_text = "t,r,kind\n" + NON_ASCII + "0.0,0.001,\n0.5,0.020,step\n1.0,0.012,\n"
    toml_profile = NON_ASCII + 'name = "enc"\npoints = [[0.0, 0.001], [0.5, 0.02, "step"]]\n'
    for enc in ENCODINGS:
        utf8 = enc in ("utf-8", "utf-8-sig")
        for kind, text, fn in (("runtime", runtime_text, load_runtime_config),
                               ("problem", problem_text, load_problem_config),
                               ("profile.csv", csv_text, load_profile),
                               ("profile.toml", toml_profile, load_profile)):
            suffix = ".csv" if kind.endswith("csv") else ".toml"
            path = tmp_path / f"{kind.replace('.', '-')}-{enc}{suffix}"
            path.write_bytes(_encode(text, enc))
            result = check_call(fn, path, "encodings")
            assert _is_error(result) != utf8, (enc, kind, result)
            if not utf8:
                assert "not UTF-8" in str(result)
                if enc.startswith("utf-16"):
                    assert "UTF-16" in str(result)
    # the CLIs that read them: one line, exit 2 (the UnicodeDecodeError in run and play)
    chan = f"enc-{uuid.uuid4().hex}"
    for enc in ("latin-1", "utf-16", "utf-16-le", "cp1252", "utf-32"):
        path = tmp_path / f"profile-csv-{enc}.csv"
        for argv in (["play", "--profile", path, "-i", "virtual", "-c", chan, "-q", "--duration", "0.01"],
                     ["run", "--out", tmp_path / "o", "--profile", path, "--no-plot"]):
            code, _, err = check_cli(hil.cli.main, "qempc-hil", argv, capsys, "encodings")
            assert code == 2 and f"{path}: not UTF-8 text" in err
        path = tmp_path / f"runtime-{enc}.toml"
        code, _, err = check_cli(runtime.cli.main, "qempc-runtime",
                                 ["run", "-i", "virtual", "-c", chan, "-q", "--runtime-config", path],
                                 capsys, "encodings")
        assert code == 2 and f"{path}: not UTF-8 text" in err


# --------------------------------------------------------------------------- CSV profiles
def _mutate_csv(rng: random.Random, base: str) -> bytes:
    """One generated CSV profile: a random mutation of a valid one."""
    kind = rng.randrange(14)
    lines = base.splitlines()
    if kind == 0:                                   # random bytes
        return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 400)))
    if kind == 1:                                   # a NUL in a line
        i = rng.randrange(len(base))
        return (base[:i] + "\0" + base[i:]).encode()
    if kind == 2:                                   # a field longer than the csv module's limit
        return (lines[0] + "\n0.0," + "1" * 200_000 + ",\n").encode()
    if kind == 3:                                   # non-numbers
        return (lines[0] + "\n" + rng.choice(["nan", "inf", "-inf", "1e999", "x", "", "0x10", "1_0"]) +
                "," + rng.choice(["nan", "0.001", "1e-400", "-0.5", "9" * 5000]) + ",\n").encode()
    if kind == 4:                                   # times going back or negative
        return (lines[0] + "\n1.0,0.001,\n0.5,0.002,\n-1,0.003,\n").encode()
    if kind == 5:                                   # a reference outside the frame's range (mm for m)
        return (lines[0] + "\n0.0,1.0,\n1.0,20.0,\n").encode()
    if kind == 6:                                   # a bad step marker
        return (lines[0] + "\n0.0,0.001,\n1.0,0.002," + rng.choice(["jump", "2", "?", "stepp"]) + "\n").encode()
    if kind == 7:                                   # header only / comments only / empty
        return rng.choice([lines[0] + "\n", "# nothing\n# here\n", "", "\n\n\n"]).encode()
    if kind == 8:                                   # no t/r header
        return ("a,b,c\n" + "\n".join(lines[1:]) + "\n").encode()
    if kind == 9:                                   # bytes flipped
        data = bytearray(base.encode())
        for _ in range(rng.randrange(1, 6)):
            data[rng.randrange(len(data))] = rng.randrange(256)
        return bytes(data)
    if kind == 10:                                  # a cut at a random byte
        data = base.encode()
        return data[:rng.randrange(len(data))]
    if kind == 11:                                  # CR / CRLF line ends, a lone CR
        return base.replace("\n", rng.choice(["\r\n", "\r"])).encode()
    if kind == 12:                                  # another encoding
        return _encode(NON_ASCII + base, rng.choice(ENCODINGS[2:]))
    many = "\n".join(f"{k * 0.001},{0.001 + 1e-6 * k}," for k in range(rng.randrange(1, 20000)))
    return (lines[0] + "\n" + many + "\n").encode()  # many rows (a valid profile)


def test_generated_csv_and_toml_profiles(tmp_path):
    rng = random.Random(22)
    base = "t,r,kind\n0.0,0.001,\n0.3,0.001,\n0.5,0.020,\n1.0,0.012,step\n"
    valid = 0
    for i in range(160):
        path = tmp_path / f"gen{i}.csv"
        path.write_bytes(_mutate_csv(rng, base))
        result = check_call(load_profile, path, "csv")
        valid += not _is_error(result)
    toml_values = ['"x"', "true", "nan", "inf", "-1.0", "1e400", "[]", "[[0.0]]", "[[0.0, 0.001, 3]]",
                   "[[1.0, 0.001], [0.5, 0.002]]", "{a = 1}", "9" * 5000, '"""', "[[0.0, 0.001]"]
    for i, v in enumerate(toml_values):
        for key in ("points", "duration", "name"):
            path = tmp_path / f"gen{i}-{key}.toml"
            body = {"points": "[[0.0, 0.001], [1.0, 0.002]]", "duration": "2.0", "name": '"g"'}
            body[key] = v
            path.write_text("".join(f"{k} = {b}\n" for k, b in body.items()), encoding="utf-8")
            check_call(load_profile, path, "toml")
    assert 0 < valid < 160          # the generator makes valid profiles too, and mostly bad ones


# --------------------------------------------------------------------------- TOML configs
def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float) and v != v:
        return "nan"
    if isinstance(v, float) and v in (float("inf"), -float("inf")):
        return "inf" if v > 0 else "-inf"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    return repr(v)


#: the keys of each runtime table, with a value that is valid (mutations replace it)
RUNTIME_KEYS = {
    "controller": ["name", "out_of_domain", "infeasible", "domain_margin"],
    "predictor": ["name", "delay"],
    "failsafe": ["valve", "resume_cycles"],
    "recovery": ["enabled", "margin"],
    "plausibility": ["enabled", "stroke_margin", "max_velocity", "p_min", "p_margin", "stuck_cycles", "stop_band"],
    "loop": ["trigger", "trigger_grace", "sync_wait", "reaction_deadline", "status"],
    "watchdog": ["ClutchPosition", "ClutchPressure", "ClutchReference"],
    "estimator": ["model", "position_noise", "disturbance_noise", "friction_smoothing"],
    "send": ["retries", "backoff", "timeout", "max_skip_cycles"],
    "rt": ["enabled", "priority", "cpus", "mlockall", "gc"],
    "log": ["max_bytes", "backups", "flush_every"],
}
BAD_VALUES = ["x", True, [1, 2], {"a": 1}, -1, 0, 1e300, float("nan"), float("inf"), 10 ** 30]


def test_generated_runtime_configs_are_refused_in_one_line_or_valid(tmp_path, problem):
    refused = 0
    n = 0
    for table, keys in RUNTIME_KEYS.items():
        for key in keys:
            for j, value in enumerate(BAD_VALUES):
                path = tmp_path / f"{table}-{key}-{j}.toml"
                path.write_text(f"[{table}]\n{key} = {_toml_value(value)}\n", encoding="utf-8")
                result = check_call(load_runtime_config, path, "runtime-toml")
                if not _is_error(result):
                    result = check_call(lambda p, r=result: check_runtime_with_problem(r, problem), path,
                                        "runtime-toml")
                refused += result is not None
                n += 1
    assert n == sum(map(len, RUNTIME_KEYS.values())) * len(BAD_VALUES) == 410
    assert refused > 0.8 * n


def test_range_pairs_and_ts_are_checked_for_order(tmp_path, problem, capsys):
    """The issue's cases: p_min above the pressure maximum (the loop HOLDs 400 of 400 cycles),
    Ts = 1.0 (the failsafe 1.49 s late), and the other pairs."""
    cases = {"[plausibility]\np_min = 1.2e6\n": "p_min",           # above P_S + p_margin = 1.0e6 Pa
             "[plausibility]\np_min = 2.0e6\n": "p_min",           # above what a frame carries
             "[plausibility]\np_min = 1.5e5\n": "P_0",             # a vented chamber implausible
             "[loop]\nsync_wait = 0.004\nreaction_deadline = 0.002\n": "sync_wait"}
    chan = f"pairs-{uuid.uuid4().hex}"
    for i, (text, key) in enumerate(cases.items()):
        path = tmp_path / f"pair{i}.toml"
        path.write_text(text, encoding="utf-8")
        code, _, err = check_cli(runtime.cli.main, "qempc-runtime",
                                 ["run", "-i", "virtual", "-c", chan, "--max-cycles", "1", "-q",
                                  "--runtime-config", path], capsys, "pairs")
        assert code == 2 and key in err and str(path) in err
    # disabled plausibility: p_min is not used, so not checked against the plant
    path = tmp_path / "off.toml"
    path.write_text("[plausibility]\nenabled = false\np_min = 1.2e6\n", encoding="utf-8")
    check_runtime_with_problem(load_runtime_config(path), problem)
    text = CLUTCH_TOML.read_text(encoding="utf-8")
    assert "\nTs = 0.01 " in text
    for ts in ("1.0", "0.02", "0.005", "0.0100001"):
        path = tmp_path / f"ts-{ts}.toml"
        path.write_text(text.replace("\nTs = 0.01 ", f"\nTs = {ts} "), encoding="utf-8")
        code, _, err = check_cli(runtime.cli.main, "qempc-runtime", ["check", "--config", path], capsys, "pairs")
        assert code == 2 and "[problem] Ts: must be the cycle time of the sensor messages" in err
        assert "ClutchPosition every 0.01 s" in err
    path = tmp_path / "ts-ok.toml"
    path.write_text(text.replace("\nTs = 0.01 ", "\nTs = 0.010000000001 "), encoding="utf-8")
    assert load_problem_config(path).Ts == pytest.approx(0.01)


def test_generated_problem_configs(tmp_path):
    """Each [problem] and [plant] key of the shipped file replaced by a bad value, one per file."""
    import tomllib

    data = tomllib.loads(CLUTCH_TOML.read_text(encoding="utf-8"))
    keys = [("problem", k) for k in data["problem"]] + [("plant", k) for k in list(data["plant"])[:12]]
    rng = random.Random(6)
    n = 0
    for table, key in keys:
        for value in rng.sample(BAD_VALUES, 3):
            doc = {t: dict(v) for t, v in data.items()}
            doc[table][key] = value
            path = tmp_path / f"{table}-{key}-{n}.toml"
            path.write_text("".join(f"[{t}]\n" + "".join(f"{k} = {_toml_value(x)}\n" for k, x in tab.items())
                                    for t, tab in doc.items()), encoding="utf-8")
            check_call(load_problem_config, path, "problem-toml")
            n += 1
    assert n >= 60


# --------------------------------------------------------------------------- trees
def test_generated_trees_are_refused_in_one_line(tmp_path, tiny, capsys):
    rng = random.Random(5)
    data = tiny.read_bytes()
    n = 0
    blobs = [b"", b"PK\x03\x04", b"not a tree\n", bytes(rng.randrange(256) for _ in range(2000))]
    blobs += [data[:rng.randrange(1, len(data))] for _ in range(14)]       # truncated at random
    for _ in range(14):                                                    # bytes flipped
        b = bytearray(data)
        for _ in range(rng.randrange(1, 8)):
            b[rng.randrange(len(b))] = rng.randrange(256)
        blobs.append(bytes(b))
    for i, blob in enumerate(blobs):
        path = tmp_path / f"tree{i}.npz"
        path.write_bytes(blob)
        code, _, err = check_cli(runtime.cli.main, "qempc-runtime", ["check", "--tree", path], capsys, "trees")
        n += 1
        if i < 18:
            assert code == 2 and str(path) in err
    for path in (Path("/dev/zero"), tmp_path, tmp_path / "missing.npz"):
        code, _, err = check_cli(runtime.cli.main, "qempc-runtime", ["check", "--tree", path], capsys, "trees")
        assert code == 2
        n += 1
    assert n == 35


# --------------------------------------------------------------------------- CLI arguments
def test_generated_command_lines(tmp_path, run_dir, capsys):
    chan = f"argv-{uuid.uuid4().hex}"
    numbers = ["nan", "inf", "-inf", "-1", "0", "1e999", "abc", "", "0x10", "1" * 5000]
    n = 0
    for v in numbers:
        for argv in (["run", "-i", "virtual", "-c", chan, "-q", "--duration", v],
                     ["run", "-i", "virtual", "-c", chan, "-q", "--max-cycles", v]):
            code, _, _ = check_cli(runtime.cli.main, "qempc-runtime", argv, capsys, "argv")
            assert code == 2
            n += 1
        for argv in (["run", "--out", tmp_path / "o", "--duration", v, "--bus-log", "bus.gz"],   # never runs
                     ["run", "--out", tmp_path / "o", "--seed", v, "--bus-log", "bus.gz"],
                     ["play", "-i", "virtual", "-c", chan, "--duration", v]):
            code, _, _ = check_cli(hil.cli.main, "qempc-hil", argv, capsys, "argv")
            assert code == 2
            n += 1
    # bus-log names: formats not offered, a directory part, the same file as another log
    for name in ("bus.gz", "bus.db", "bus.mf4", "bus.txt", "bus", "sub/bus.blf", "cycles.csv", "truth.csv",
                 "cycles.2.csv", "truth.1.csv", "bus.blf.gz", "../bus.log"):
        code, _, err = check_cli(hil.cli.main, "qempc-hil", ["run", "--out", tmp_path / "o", "--bus-log", name,
                                                             "--no-plot"], capsys, "argv")
        assert code == 2 and ("--bus-log" in err or "bus log" in err), err
        n += 1
    same = tmp_path / "same.csv"
    for cyc, bus in ((same, same), (same, tmp_path / "." / "same.csv"), (tmp_path / "c.csv", tmp_path / "c.1.csv")):
        code, _, err = check_cli(runtime.cli.main, "qempc-runtime",
                                 ["run", "-i", "virtual", "-c", chan, "-q", "--max-cycles", "1", "--cycle-log", cyc,
                                  "--bus-log", bus], capsys, "argv")
        assert code == 2 and "give each log its own path" in err
        assert not (tmp_path / "c.csv").exists()          # refused before any log was opened
        n += 1
    rng = random.Random(7)
    for _ in range(30):                                    # fault specs
        spec = ":".join(rng.choice(["drop", "stuck", "bias", "ClutchPosition", "x", "1.0", "-1", "nan", ""])
                        for _ in range(rng.randrange(1, 7)))
        code, _, _ = check_cli(hil.cli.main, "qempc-hil", ["run", "--out", tmp_path / "o", "--duration", "0.01",
                                                           "--fault", spec, "--bus-log", "bus.gz"],
                               capsys, "argv")
        assert code == 2
        n += 1
    assert n == 95


# --------------------------------------------------------------------------- records for metrics
def test_generated_cycle_records_in_metrics(run_dir, tmp_path, capsys):
    """Mutated copies of a real run's cycles.csv: every one is refused in one line, or its
    metrics say complete only when the record holds every cycle the run recorded."""
    rng = random.Random(11)
    text = (run_dir / "cycles.csv").read_text(encoding="utf-8")
    header, *rows = text.splitlines()
    ran = json.loads((run_dir / "summary.json").read_text())["logs"]["cycles"]["rows"]
    assert ran == len(rows) == 31
    n = 0
    for i in range(60):
        kind = i % 10
        if kind == 0:
            body = text.encode()[:rng.randrange(len(header) + 2, len(text))]     # cut at a byte
        elif kind == 1:
            body = (text + "\n".join(rows) + "\n").encode()                         # concatenated
        elif kind == 2:
            r = rows[:]
            rng.shuffle(r)
            body = ("\n".join([header] + r) + "\n").encode()                       # out of order
        elif kind == 3:
            k = rng.randrange(len(rows))
            body = ("\n".join([header] + rows[:k + 1] + rows[k:]) + "\n").encode()  # a row twice
        elif kind == 4:
            body = ("\n".join([header] + rows[:rng.randrange(1, len(rows))]) + "\n").encode()   # cut at a row
        elif kind == 5:
            body = _encode(text, rng.choice(ENCODINGS[4:]))
        elif kind == 6:
            b = bytearray(text.encode())
            for _ in range(rng.randrange(1, 5)):
                b[rng.randrange(len(b))] = rng.randrange(256)
            body = bytes(b)
        elif kind == 7:
            body = ("\n".join([header] + [rows[0].replace(rows[0].split(",")[0], "nan", 1)] + rows[1:]) + "\n").encode()
        elif kind == 8:
            body = (header + ",extra\n" + "\n".join(r + ",1" for r in rows) + "\n").encode()
        else:
            body = ("\n".join([header] + rows[::-1]) + "\n").encode()                  # reversed
        rd = tmp_path / f"rec{i}"
        rd.mkdir()
        shutil.copy(run_dir / "summary.json", rd / "summary.json")
        (rd / "cycles.csv").write_bytes(body)
        code, out, err = check_cli(hil.cli.main, "qempc-hil", ["metrics", rd], capsys, "records")
        n += 1
        if kind in (1, 2, 3, 9):
            assert code == 2 and "cycle numbers go back" in err, (kind, err)
        if code == 0:
            m = json.loads(out)
            held = load_cycle_record(rd / "cycles.csv")["cycle"]
            held = held[np.isfinite(held)]
            assert m["record_complete"] == (sorted(held.tolist()) == list(range(ran))), (kind, m)
            if kind == 4:
                assert not m["record_complete"] and m["cycles_missing"] == ran - m["cycles"]
    assert n == 60


def test_metrics_refuse_a_concatenated_record_and_flag_a_truncated_one(run_dir, tmp_path, capsys):
    """The issue's cases: a concatenated record counted every cycle twice (802 cycles, double the
    switches); one cut after its first cycle said 1 of 50 cycles, record_complete true."""
    text = (run_dir / "cycles.csv").read_text(encoding="utf-8")
    header, *rows = text.splitlines()
    cat = tmp_path / "cat"
    shutil.copytree(run_dir, cat)
    (cat / "cycles.csv").write_text(text + "\n".join(rows) + "\n", encoding="utf-8")
    code, _, err = check_cli(hil.cli.main, "qempc-hil", ["metrics", cat], capsys, "records")
    assert code == 2 and f"{len(rows)} rows repeat a cycle, 1 step back" in err
    cut = tmp_path / "cut"
    shutil.copytree(run_dir, cut)
    (cut / "cycles.csv").write_text(header + "\n" + rows[0] + "\n", encoding="utf-8")
    code, out, err = check_cli(hil.cli.main, "qempc-hil", ["metrics", cut, "--write"], capsys, "records")
    m = json.loads(out)
    assert code == 0 and m["cycles"] == 1 and m["record_complete"] is False and m["cycles_missing"] == 30
    assert json.loads((cut / "metrics.json").read_text())["record_complete"] is False
    whole = check_cli(hil.cli.main, "qempc-hil", ["metrics", run_dir], capsys, "records")
    assert json.loads(whole[1])["record_complete"] is True and json.loads(whole[1])["cycles"] == 31
    (cut / "metrics.json").write_bytes(b"\xff\xfe{")                  # a broken metrics.json: one line
    code, _, err = check_cli(hil.cli.main, "qempc-hil", ["metrics", cut, "--write"], capsys, "records")
    assert code == 2 and "metrics.json" in err


# --------------------------------------------------------------------------- TRC, send errors
def test_trc_bus_log_runs_in_runtime_and_hil(run_dir, tmp_path, capsys):
    frames = read_bus_log(run_dir / "bus.trc")
    ids = collections.Counter(m.arbitration_id for m in frames)
    assert ids[256] == 31 and ids[272] >= 30           # every ValveCommand of the 31 cycles, the positions
    chan = f"trc-{uuid.uuid4().hex}"
    log = tmp_path / "rt.trc"
    code, out, err = check_cli(runtime.cli.main, "qempc-runtime",
                               ["run", "-i", "virtual", "-c", chan, "-q", "--max-cycles", "3", "--bus-log", log],
                               capsys, "trc")
    # 3 watchdog cycles and the stop: a valve command and both status pages each
    assert code == 0 and "rt.trc (12 frames)" in err
    assert collections.Counter(m.arbitration_id for m in read_bus_log(log)) == {256: 4, 768: 8}


class ValueErrorBus(can.BusABC):
    """Wraps a bus; ``send`` raises ValueError (as some interfaces do) while ``fail`` > 0."""

    def __init__(self, inner):
        self.inner = inner
        self.fail = 0
        super().__init__(channel="wrapped")

    def send(self, msg, timeout=None):
        if self.fail > 0:
            self.fail -= 1
            raise ValueError("bad state of the interface")
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout):
        return self.inner.recv(timeout), False

    def shutdown(self):
        super().shutdown()


def test_a_value_error_from_send_is_a_counted_send_error(channel, problem):
    from runtime.config import RuntimeConfig

    bus = ValueErrorBus(virtual_bus(channel))
    node = ScriptedNode(virtual_bus(channel))
    cfg = RuntimeConfig().replace(send__backoff=0.0, plausibility__stuck_cycles=5)
    loop = ControlLoop(bus, ExplicitController(tiny_tree()), problem, cfg)
    bus.fail = 100                                  # more than every retry of several cycles
    for k in range(10):
        node.sample(0.006 + (1e-6 if k % 2 else 0.0), 0.010)
        loop.service(k * TS)
        if k == 5:
            bus.fail = 0
    node.collect()
    c = loop.counters
    assert c.cycles == 10 and c.send_errors >= 12 and c.send_failures >= 4
    assert len(node.valves) >= 4                    # the loop went on and sent once the bus took frames
    loop.close()
    bus.shutdown()


# --------------------------------------------------------------------------- real processes
def _limit_memory() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (2 * 2 ** 30, 2 * 2 ** 30))


@pytest.mark.slow   # four CLI processes (4.5 s); the in-process generator covers the same inputs in make test
@pytest.mark.skipif(not Path("/dev/zero").exists(), reason="no /dev/zero")
def test_real_processes_with_a_memory_limit(tmp_path, run_dir):
    """/dev/zero as a config, a profile and a record of the real console scripts under a 2 GiB
    address-space limit: one line, exit 2, no MemoryError, no out-of-memory kill."""
    zero_csv = tmp_path / "zero.csv"
    zero_csv.symlink_to("/dev/zero")
    rd = tmp_path / "rd"
    shutil.copytree(run_dir, rd)
    (rd / "cycles.csv").unlink()
    (rd / "cycles.csv").symlink_to("/dev/zero")
    runs = [("qempc-runtime", "run", "-i", "virtual", "-c", "x", "--runtime-config", "/dev/zero"),
            ("qempc-hil", "play", "-i", "virtual", "-c", "x", "--profile", zero_csv),
            ("qempc-hil", "metrics", rd),
            ("qempc-plant", "run", "--out", tmp_path / "p", "--config", "/dev/zero")]
    for tool, *args in runs:
        p = subprocess.run(console_command(tool, *args), capture_output=True, text=True, timeout=120,
                           preexec_fn=_limit_memory, cwd=tmp_path)
        OUTCOMES["processes"] += 1
        assert "Traceback" not in p.stderr and "MemoryError" not in p.stderr, p.stderr
        assert p.returncode == 2, (args, p.returncode, p.stderr)
        assert len(p.stderr.strip().splitlines()) == 1 and p.stderr.startswith(f"{tool}: error: ")


def test_zz_the_generator_made_500_clean_invocations():
    """The count over this module (its tests run in order, on one worker: ``make test`` runs
    pytest-xdist with ``--dist loadfile``); checked when the generators ran (not under ``-k``)."""
    total = sum(v for k, v in OUTCOMES.items() if k != "traceback")
    assert OUTCOMES["traceback"] == 0
    if "records" in OUTCOMES and "runtime-toml" in OUTCOMES and "csv" in OUTCOMES:
        assert total >= 500, OUTCOMES
    print(json.dumps({"invocations": total, "tracebacks": OUTCOMES["traceback"], **OUTCOMES}))


def test_the_size_limit_is_not_allocated(tmp_path):
    """A limit far above the machine's memory (1 TiB) costs only the file's size: the reader
    takes chunks (the vcan VM, with little memory, failed on a 1 GiB limit read at once)."""
    from qempc.tomlconf import read_text

    path = tmp_path / "cycles.csv"
    path.write_text("cycle,t\n0,0.0\n" * 1000)
    assert read_text(path, "record", max_bytes=1 << 40, regular=True) == "cycle,t\n0,0.0\n" * 1000
