"""The ``aero-jax`` console script: every command is its module's main."""

from __future__ import annotations

import importlib
import math
import os
from pathlib import Path

import pytest

from aero_jax import cli


@pytest.mark.parametrize("name", sorted(cli.COMMANDS))
def test_every_command_has_a_main_that_answers_help(name, capsys):
    module = importlib.import_module(cli.COMMANDS[name][0])
    assert callable(module.main)
    with pytest.raises(SystemExit) as done:
        cli.main([name, "--help"])
    text = capsys.readouterr().out
    assert done.value.code == 0 and text.startswith(f"usage: aero-jax {name} ")
    # The help is the aero-jax command's, in plain text: no python -m names, no RST literals.
    assert "python -m aero_jax" not in text and "``" not in text


def test_an_error_names_the_aero_jax_command_and_the_parsers_are_restored(capsys):
    import argparse

    init = argparse.ArgumentParser.__init__
    with pytest.raises(SystemExit) as done:
        cli.main(["hardware", "eval"])
    err = capsys.readouterr().err
    assert done.value.code == 2 and "python -m" not in err
    assert "aero-jax hardware eval: " in err
    # Outside aero-jax (python -m), parsers keep the names they were built with.
    assert argparse.ArgumentParser.__init__ is init
    assert argparse.ArgumentParser(prog="python -m aero_jax.sweep").prog == "python -m aero_jax.sweep"


def test_plain_help():
    assert (
        cli.plain_help("``python -m aero_jax.sweep NAME``: a study", "aero-jax sweep") == "aero-jax sweep NAME: a study"
    )


def test_a_namespace_package_import_is_named(tmp_path):
    """Run from the clone's parent directory, ``import aero_jax`` finds the clone's root (a
    directory named aero_jax without __init__.py) as a namespace package before an installed
    package: the data lookup says so instead of "presets.toml: no such file"."""
    import subprocess
    import sys

    repo = Path(__file__).resolve().parent.parent
    (tmp_path / "aero_jax").symlink_to(repo)
    code = (
        "import importlib.util, sys, aero_jax\n"
        "assert getattr(aero_jax, '__file__', None) is None, aero_jax\n"  # the namespace package
        f"spec = importlib.util.spec_from_file_location('aero_jax.config', {str(repo / 'aero_jax/config.py')!r})\n"
        "config = importlib.util.module_from_spec(spec); sys.modules['aero_jax.config'] = config\n"
        "spec.loader.exec_module(config)\n"
        "try:\n    config.load_presets()\nexcept config.ConfigError as err:\n    print(err)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # the regular package must not be found first
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "namespace package from" in out.stdout and str(tmp_path / "aero_jax") in out.stdout
    assert "no such file" not in out.stdout


def test_usage_and_an_unknown_command(capsys):
    assert cli.main([]) == 0 and "sweep" in capsys.readouterr().out
    assert cli.main(["swep"]) == 2 and "valid commands" in capsys.readouterr().err


def test_the_script_is_declared():
    import tomllib
    from pathlib import Path

    meta = tomllib.loads((Path(__file__).resolve().parent.parent / "pyproject.toml").read_text())
    assert meta["project"]["scripts"]["aero-jax"] == "aero_jax.cli:main"


def test_counts_are_worded_in_the_number_they_ask_for(tmp_path, monkeypatch):
    from aero_jax.config import count
    from aero_jax.sweep import cli as sweep_cli

    assert (count(1, "seed"), count(2, "seed"), count(0, "arm")) == ("1 seed", "2 seeds", "0 arms")
    assert count(1, "process", "processes") == "1 process" and count(6144, "step") == "6,144 steps"
    (tmp_path / "one.toml").write_text(
        '[sweep]\nseeds = 1\ntotal_timesteps = 2048\neval_freq = 2048\n\n[arms.baseline]\npreset = "baseline"\n'
    )
    monkeypatch.setenv("AERO_JAX_SWEEPS", str(tmp_path))
    assert sweep_cli.list_sweeps().startswith("one: 1 arm x 1 seed x 2,048 steps")


def test_durations_are_hours_minutes_seconds():
    # The one duration format of every progress line (sweep, robustness map, device training).
    from aero_jax.config import hms

    assert hms(3725.4) == "1:02:05" and hms(59.6) == "0:01:00" and hms(0) == "0:00:00"
    assert hms(100 * 3600 + 1) == "100:00:01" and hms(math.inf) == "?" and hms(math.nan) == "?"
