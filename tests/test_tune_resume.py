"""What the tuner's resume refuses (issue 37, items 2, 4, 8, 10): other presets or numerics than
the search began under, a study that disagrees with its batch directories, a budget the machine
cannot hold, and the messages of a directory that cannot be written. Each case is built by hand
(the asks and tells without training), so a test takes seconds; on the old code each of them
went on (exit 0, or a training run) or left files behind."""

from __future__ import annotations

import os
import shutil

import pytest

optuna = pytest.importorskip("optuna")

from test_tune import tiny_text, write  # noqa: E402

from aero_jax.tune import cli, search  # noqa: E402
from aero_jax.tune import spec as tune_spec  # noqa: E402


@pytest.fixture
def keep_xla_flags(monkeypatch):
    """cli.main sets XLA's host device count in os.environ: restored after the test."""
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))


def _search_by_hand(tmp_path, batches: int = 2):
    """A search directory whose ``batches`` batches were asked and told by hand (no training)."""
    path = write(tmp_path, tiny_text())
    spec = tune_spec.load(str(path))
    out = tmp_path / "out"
    out.mkdir()
    s = search._Search(spec, out, None, print)
    cli._configure_devices(spec, None)  # XLA_FLAGS as the command line sets them (the fingerprint has them)
    search.prepare_out(s, resume=False, fingerprint=spec.fingerprint())
    for b in range(batches):
        study = s.study(b)
        record = search.ask_batch(spec, study, b)
        search.write_batch(spec, search.batch_dir(out, b), record)
        for i, e in enumerate(record["trials"]):
            study.tell(e["number"], float(10 * b + i))
    return path, spec, out


def test_a_resume_under_other_presets_is_refused_naming_the_field(tmp_path, monkeypatch, capsys, keep_xla_flags):
    from aero_jax import config
    from aero_jax.task import env as env_lib

    path, spec, out = _search_by_hand(tmp_path, batches=1)
    db = (out / search.DB_FILE).read_bytes()
    presets = {k: dict(v) for k, v in config.load_presets().items()}
    presets["new_setting+action_penalty"]["action_penalty"] = 0.5  # as AERO_JAX_CONFIGS pointing elsewhere would
    monkeypatch.setattr(env_lib, "load_presets", lambda: presets)
    assert cli.main([str(path), "--out", str(out), "--resume"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "other presets or numerics" in err and "action_penalty" in err, err
    assert len(err) < 600, err  # the field that changed, not both environments
    assert (out / search.DB_FILE).read_bytes() == db and not (out / "batch_001").exists()


def test_a_resume_under_another_prng_is_refused(tmp_path, capsys, keep_xla_flags):
    import jax

    path, spec, out = _search_by_hand(tmp_path, batches=1)
    old = jax.config.jax_default_prng_impl
    jax.config.update("jax_default_prng_impl", "rbg")  # as JAX_DEFAULT_PRNG_IMPL=rbg would
    try:
        assert cli.main([str(path), "--out", str(out), "--resume"]) == 2
    finally:
        jax.config.update("jax_default_prng_impl", old)
    err = capsys.readouterr().err
    assert "numerics.jax_default_prng_impl" in err and "rbg" in err, err


def test_a_deleted_batch_directory_is_refused_not_told_twice(tmp_path, capsys, keep_xla_flags):
    path, spec, out = _search_by_hand(tmp_path, batches=2)
    shutil.rmtree(out / "batch_001")
    db = (out / search.DB_FILE).read_bytes()
    assert cli.main([str(path), "--out", str(out), "--resume"]) == 2
    err = capsys.readouterr().err.strip()
    assert "trial(s) 2, 3 that no batch directory records (batch_001 deleted?)" in err and "disagree" in err, err
    assert (out / search.DB_FILE).read_bytes() == db and not (out / "batch_001").exists()


def test_an_interrupted_ask_is_still_resumed(tmp_path, keep_xla_flags):
    # Trials asked for the next batch but never recorded (a kill between the asks and
    # trials.json) are not a disagreement: they are told failed and the batch asked again.
    path, spec, out = _search_by_hand(tmp_path, batches=1)
    s = search._Search(spec, out, None, print)
    study = s.study(1)
    study.ask().set_user_attr("batch", 1)
    assert search.prepare_out(s, resume=True, fingerprint=spec.fingerprint()) == "resume"
    b, record, lock = search.claim(s)
    lock.release()
    assert b == 1 and [e["number"] for e in record["trials"]] == [3, 4]
    assert [t.state.name for t in s.study().get_trials()][:3] == ["COMPLETE", "COMPLETE", "FAIL"]


def test_a_budget_the_machine_cannot_hold_is_refused_before_anything_is_written(tmp_path, capsys, keep_xla_flags):
    out = tmp_path / "out"
    path = write(tmp_path, tiny_text(search="total_timesteps = 1000000000000000"))
    assert cli.main([str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "total_timesteps 1,000,000,000,000,000" in err and "GiB" in err, err
    assert not out.exists()
    # A search whose optuna.db was deleted: refused, and no new empty optuna.db left behind.
    (tmp_path / "b").mkdir()
    path, spec, out = _search_by_hand(tmp_path / "b", batches=1)
    (out / search.DB_FILE).unlink()
    for spec_path in (write(tmp_path, tiny_text(search="total_timesteps = 1000000000000000"), "big.toml"), path):
        assert cli.main([str(spec_path), "--out", str(out), "--resume"]) == 2
        assert not (out / search.DB_FILE).exists()
    assert "optuna.db is missing" in capsys.readouterr().err


def test_an_unwritable_out_does_not_promise_a_resume(tmp_path, capsys, keep_xla_flags):
    path = write(tmp_path, tiny_text())
    assert cli.main([str(path), "--out", "/proc/x"]) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "/proc/x" in err and "nothing was checkpointed" in err and "--resume" not in err, err
