"""The ``aero-jax`` console script: every command is its module's main."""

from __future__ import annotations

import importlib

import pytest

from aero_jax import cli


@pytest.mark.parametrize("name", sorted(cli.COMMANDS))
def test_every_command_has_a_main_that_answers_help(name, capsys):
    module = importlib.import_module(cli.COMMANDS[name][0])
    assert callable(module.main)
    with pytest.raises(SystemExit) as done:
        cli.main([name, "--help"])
    assert done.value.code == 0 and "usage" in capsys.readouterr().out.lower()


def test_usage_and_an_unknown_command(capsys):
    assert cli.main([]) == 0 and "sweep" in capsys.readouterr().out
    assert cli.main(["swep"]) == 2 and "valid commands" in capsys.readouterr().err


def test_the_script_is_declared():
    import tomllib
    from pathlib import Path

    meta = tomllib.loads((Path(__file__).resolve().parent.parent / "pyproject.toml").read_text())
    assert meta["project"]["scripts"]["aero-jax"] == "aero_jax.cli:main"
