"""The command line: version, help of every command, clear errors; the public kernel API."""

import subprocess
import sys

import pytest

import fastunc
from fastunc.cli import COMMANDS, build_parser, main


def test_version_and_help(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and fastunc.__version__ in capsys.readouterr().out
    assert main([]) == 0
    out = capsys.readouterr().out
    for cmd in ("fit", "eval", "demo-scene", "bench-kernels"):
        assert cmd in out


def _commands(parser) -> dict:
    return next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction").choices


def test_every_command_has_help():
    choices = _commands(build_parser())
    assert list(choices) == list(COMMANDS)  # every module registers exactly the commands listed for it, in order
    for name, p in choices.items():
        assert p.format_help().startswith("usage: fastunc " + name)


def test_a_command_builds_only_its_own_parser():
    for cmd, module in COMMANDS.items():
        assert set(_commands(build_parser(cmd))) == {c for c, m in COMMANDS.items() if m == module}
    # `fastunc view` starts without torch and Taichi (they are most of the other commands' import time)
    code = ("import sys; from fastunc.cli import build_parser; build_parser('view'); "
            "print(sorted(m for m in ('torch', 'taichi', 'matplotlib') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stderr


def test_errors_are_clear_and_exit_2(tmp_path, capsys):
    assert main(["eval", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert "fastunc: error:" in err and "nope" in err


def test_console_script_runs():
    r = subprocess.run([sys.executable, "-m", "fastunc.cli", "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.startswith("fastunc ")


def test_kernel_public_api():
    import fastunc.kernels as k

    for name in k.__all__:
        assert hasattr(k, name), name


def test_override_specs_parse_json_values_and_name_the_flag():
    from fastunc.bench import parse_overrides

    assert parse_overrides("L8F4:n_levels=8, n_features=4,table_half=true,bf16=off") == (
        "L8F4", {"n_levels": 8, "n_features": 4, "table_half": True, "bf16": "off"})
    for bad in ("noname", ":x=1", "a:x", "a:=3"):
        with pytest.raises(SystemExit, match="--field"):
            parse_overrides(bad, "--field")
