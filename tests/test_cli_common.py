"""What every CLI shares (:mod:`qempc.cli`): ``--debug`` shows an error's full traceback,
without it one line and the same exit status; the help formatter says each default once
(the doctests of the CLI-side modules run in tests/test_doctests.py)."""
from __future__ import annotations

import argparse
import importlib
import re
import signal

import pytest

import qempc.cli
from qempc.cli import EXIT_FAILURE, EXIT_USAGE, HelpFormatter, UsageError, run_command, run_stoppable

CLIS = ("runtime.cli", "hil.cli", "partition_tools.cli", "plant_emulator.cli")


def _fail_with_cause(args: argparse.Namespace) -> int:
    try:
        open("/nonexistent/qempc/file.toml")
    except OSError as exc:
        raise UsageError("cannot read the settings") from exc
    return 0


def _fail_from_none(args: argparse.Namespace) -> int:
    try:
        {}["missing-key"]
    except KeyError:
        raise UsageError("no such key") from None
    return 0


# ------------------------------------------------------------------------ --debug
def test_without_debug_an_error_is_one_line_and_its_status(capsys):
    code = run_command("demo", _fail_with_cause, argparse.Namespace(debug=False))
    err = capsys.readouterr().err
    assert code == EXIT_USAGE and err == "demo: error: cannot read the settings\n"


def test_debug_prints_the_traceback_with_its_cause_then_the_same_line(capsys):
    code = run_command("demo", _fail_with_cause, argparse.Namespace(debug=True))
    err = capsys.readouterr().err
    assert code == EXIT_USAGE
    assert err.startswith("Traceback (most recent call last):") and "FileNotFoundError" in err
    assert "The above exception was the direct cause" in err and "_fail_with_cause" in err
    assert err.splitlines()[-1] == "demo: error: cannot read the settings"


def test_debug_shows_the_context_a_from_none_hid(capsys):
    code = run_command("demo", _fail_from_none, argparse.Namespace(debug=True))
    err = capsys.readouterr().err
    assert code == EXIT_USAGE and "KeyError: 'missing-key'" in err
    assert err.splitlines()[-1] == "demo: error: no such key"


def test_debug_keeps_the_status_of_an_os_error(capsys):
    def fail(args):
        raise PermissionError(13, "Permission denied", "/root/x")

    for debug in (False, True):
        code = run_command("demo", fail, argparse.Namespace(debug=debug))
        err = capsys.readouterr().err
        assert code == EXIT_FAILURE and err.endswith("demo: error: PermissionError: [Errno 13] Permission "
                                                     "denied: '/root/x'\n")
        assert ("Traceback" in err) is debug


@pytest.mark.parametrize("module, argv", [
    ("runtime.cli", ["check", "--config", "/nonexistent/clutch.toml"]),
    ("hil.cli", ["metrics", "/nonexistent/run", "--config", "/nonexistent/clutch.toml"]),
    ("partition_tools.cli", ["inspect", "/nonexistent/tree.npz"]),
    ("plant_emulator.cli", ["run", "--out", "OUT", "--config", "/nonexistent/clutch.toml"]),
])
def test_every_cli_takes_debug(capsys, tmp_path, module, argv):
    argv = [str(tmp_path / "out") if a == "OUT" else a for a in argv]
    main = importlib.import_module(module).main
    code = main(argv)
    err = capsys.readouterr().err
    assert code == EXIT_USAGE and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    line = err.strip()
    debug_argv = ["--debug", *argv] if module == "partition_tools.cli" else [*argv, "--debug"]
    assert main(debug_argv) == EXIT_USAGE
    err = capsys.readouterr().err
    assert "Traceback (most recent call last):" in err and err.strip().splitlines()[-1] == line


# ------------------------------------------------------------------------ help formatter
def _parsers(parser: argparse.ArgumentParser, name: str = ""):
    yield name or parser.prog, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub, p in action.choices.items():
                yield from _parsers(p, f"{parser.prog} {sub}")


def _all_parsers():
    for module in CLIS:
        yield from _parsers(importlib.import_module(module).build_parser())


@pytest.fixture
def wide(monkeypatch):
    monkeypatch.setenv("COLUMNS", "1000")   # one line per option: defaults are not wrapped apart


def test_no_option_says_its_default_twice_or_says_none(wide):
    for name, parser in _all_parsers():
        text = parser.format_help()
        for line in text.splitlines():
            assert line.count("(default") <= 1, f"{name}: {line}"
        assert not re.search(r"\(default: (None|False|True|\[\]|)\)", text), name


def test_a_default_appears_once_from_the_formatter():
    from partition_tools.cli import build_parser

    parsers = dict(_parsers(build_parser()))
    text = " ".join(parsers["qempc-partition validate"].format_help().split())
    assert text.count("(default: 10000)") == 1 and "number of random points (default: 10000)" in text
    assert "--json print JSON instead of text\n" not in text and "(default: False)" not in text


def test_the_runtime_and_bench_clis_use_the_one_formatter():
    for name, parser in _all_parsers():
        if name.startswith(("qempc-runtime", "qempc-hil", "qempc-partition")):
            assert parser.formatter_class is HelpFormatter, name


def test_the_formatter_keeps_line_breaks_and_wraps_long_lines():
    parser = argparse.ArgumentParser(prog="demo", formatter_class=lambda prog: HelpFormatter(prog, width=40),
                                     epilog="examples:\n  demo --a 1\n" + "word " * 20)
    epilog = parser.format_help().split("\n\n")[-1].splitlines()
    assert epilog[:2] == ["examples:", "  demo --a 1"] and len(epilog) > 3
    assert max(len(line) for line in epilog) <= 40


# ------------------------------------------------------------------------ stop signals
def test_run_stoppable_stops_on_the_first_signal_and_never_raises_on_the_second(capfd):
    before = signal.getsignal(signal.SIGINT)
    stopped = []

    def command(args):
        assert signal.getsignal(signal.SIGINT) == args.stop.handle
        args.stop.bind(lambda: stopped.append(True))
        args.stop.handle(signal.SIGINT)
        args.stop.handle(signal.SIGTERM)
        args.stop.handle(signal.SIGINT)
        return 0

    assert run_stoppable("demo", command, argparse.Namespace(), console=False, stopping="stopping the demo") == 0
    assert stopped == [True]
    assert capfd.readouterr().err.splitlines() == ["demo: SIGINT: stopping the demo",
                                                   "demo: SIGTERM again: already stopping"]
    assert signal.getsignal(signal.SIGINT) is before


# ------------------------------------------------------------------------ one list of names
def test_the_bench_takes_its_fault_kinds_from_the_plant(capsys):
    from hil.cli import _fault
    from plant_emulator.faults import FAULT_KINDS

    for kind in FAULT_KINDS:
        spec = {"bias": f"{kind}:ClutchPosition:S:0.1:1:2",
                "delay": f"{kind}:ClutchPosition:0.02:1:2"}.get(kind, f"{kind}:ClutchPosition:1:2")
        assert _fault(spec)["kind"] == kind
    with pytest.raises(argparse.ArgumentTypeError, match="unknown kind 'melt'.*drop, corrupt_crc"):
        _fault("melt:ClutchPosition")


def test_the_runtime_names_the_registered_controllers(wide):
    from runtime.cli import build_parser
    from runtime.controllers import known_controllers

    run = dict(_parsers(build_parser()))["qempc-runtime run"]
    assert f"({', '.join(known_controllers())}:" in run.format_help()


def test_qempc_cli_exports_the_formatter():
    assert qempc.cli.HelpFormatter is HelpFormatter
