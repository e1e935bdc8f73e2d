"""#37 item 6: an arm's name becomes a path by one injective rule (``store.file_names``), and the
names no file or table can carry are refused before anything compiles."""

from __future__ import annotations

import pytest

from aero_jax.store import file_names
from aero_jax.store.scalar_log import Row, ScalarLog
from aero_jax.sweep import cli


@pytest.mark.parametrize(
    "name, want",
    [
        ("baseline+norm|dead_zone=1V", "baseline+norm|dead_zone=1V"),  # the project's names: unchanged
        ("new_setting+action_penalty|no_stop,cap1", "new_setting+action_penalty|no_stop,cap1"),
        ("x/y", "x%2Fy"),
        ("x_y", "x_y"),
        ("a\\b", "a%5Cb"),
        ("50%", "50%25"),
        ("..", "%2E."),
        (".", "%2E"),
        (".hidden", "%2Ehidden"),
        ("a b", "a b"),
        ("tab\there", "tab%09here"),
    ],
)
def test_file_name_by_hand(name, want):
    assert file_names.file_name(name) == want


def test_distinct_names_give_distinct_file_names():
    names = ["x/y", "x_y", "x%2Fy", "..", "%2E.", ".", "a\nb", "a%0Ab", "a b", "a_b", "/", "_", "%"]
    got = [file_names.file_name(n) for n in names]
    assert len(set(got)) == len(names)
    assert all("/" not in g and g not in (".", "..") and not g.startswith(".") for g in got)


def test_the_scalar_log_keeps_two_arms_that_once_shared_a_directory(tmp_path, monkeypatch):
    """``x/y`` and ``x_y`` once both wrote ``tb/x_y/seed_0`` (half the series lost); ``..`` wrote
    ``seed_0/`` into the output root. (A stand-in SummaryWriter: only the directories matter.)"""
    import sys
    import types
    from pathlib import Path

    class Writer:
        def __init__(self, logdir, flush_secs):
            Path(logdir).mkdir(parents=True)

        add_scalar = flush = close = lambda self, *a: None

    monkeypatch.setitem(sys.modules, "tensorboardX", types.SimpleNamespace(SummaryWriter=Writer))
    log = ScalarLog(tmp_path, ["arm", "seed"], ["eval/x"])
    log.append([Row(keys=(a, 0), run=(a, "seed_0"), step=1, values={"eval/x": 1.0}) for a in ("x/y", "x_y", "..")])
    log.close()
    assert sorted(p.name for p in (tmp_path / "tb").iterdir()) == ["%2E.", "x%2Fy", "x_y"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["progress.csv", "tb"]


@pytest.mark.parametrize(
    "names, needle",
    [
        (["a\nb"], "control character"),
        (["x" * 300], "more than 200"),
        (["Arm", "arm"], "differ only in case"),
        ([""], "must not be empty"),
    ],
)
def test_check_names_refuses(names, needle):
    with pytest.raises(ValueError, match=needle):
        file_names.check_names(names)


@pytest.mark.parametrize("arm, needle", [('"a\\nb"', "control character"), ('"' + "x" * 300 + '"', "more than 200")])
def test_the_sweep_refuses_such_an_arm_before_it_compiles(arm, needle, tmp_path, sweep_toml, capsys, monkeypatch):
    from aero_jax.sweep import runner

    monkeypatch.setattr(runner, "run_sweep", lambda *a, **k: pytest.fail("compiled"))
    # Not cli._start: it sets XLA's host device count and starts JAX's backend, and this file runs
    # early in the session, which would then run every later test on that many devices.
    monkeypatch.setattr(cli, "_start", lambda args: setattr(args, "stop_after", None))
    path = sweep_toml.write(tmp_path, arms=f'\n[arms.{arm}]\npreset = "baseline"\n')
    assert cli.main([str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()
