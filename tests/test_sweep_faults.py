"""The study command never reports a wrong result with exit code 0: bad values are refused where
they are declared, a resume with other settings is refused with the difference named, the
output directory is locked, and a failure after training is rewritten by --resume."""

from __future__ import annotations

import errno
import json

import numpy as np
import pytest

from aero_jax import env
from aero_jax.config import ConfigError
from aero_jax.learner.ppo import PPOConfig
from aero_jax.sweep import cli, report, runner
from aero_jax.sweep import spec as sweep_spec
from aero_jax.sweep.lock import OutputLock

# The sweep file of these tests is conftest's tiny sweep (sweep_toml: hidden [8, 8], arms a and b);
# its session run (tiny_sweep_run) is the clean run the slow test compares with.


@pytest.mark.parametrize(
    "field, value, needle",
    [
        ("learning_rate", -1e-3, "(0, inf)"),
        ("clip_range", -0.2, "(0, inf)"),
        ("adam_eps", -1e-5, "(0, inf)"),
        ("max_grad_norm", 0.0, "(0, inf)"),
        ("hidden", [], "non-empty list"),
        ("hidden", 64, "non-empty list"),
        ("hidden", ["a"], "non-empty list"),
        ("hidden", [0, 64], "non-empty list"),
        ("gamma", 1.5, "[0, 1]"),
    ],
)
def test_ppo_values_are_checked_against_their_declared_ranges(field, value, needle):
    with pytest.raises(ConfigError) as err:
        PPOConfig.from_defaults(where="s.toml: [ppo]", **{field: value})
    assert "s.toml: [ppo]" in str(err.value) and field in str(err.value) and needle in str(err.value)


def test_eval_freq_beyond_the_budget_is_refused():
    with pytest.raises(ConfigError, match="eval_freq"):
        PPOConfig.from_defaults(total_timesteps=4096, eval_freq=20000)


@pytest.mark.parametrize(
    "overrides, needle",
    [
        (dict(kt=-5.0), "kt = -5.0"),
        (dict(g=-9.81), "g = -9.81"),
        (dict(Mb=0.0), "Mb = 0.0"),
        (dict(profile=[10.0]), "beyond the pitch travel"),
        (dict(end_stop=1.0, end_stop_deg=60.0), "same field"),
        (dict(episode_steps=float("inf")), "episode_steps = inf"),
        (dict(episode_steps=float("nan")), "episode_steps"),
        (dict(profile="abc"), "profile"),
        (dict(dead_zone=30.0), "dead_zone"),
    ],
)
def test_plant_and_formulation_values_are_refused_with_the_field(overrides, needle):
    with pytest.raises(ConfigError) as err:
        env.make_params("baseline", where="arms.x.overrides", **overrides)
    assert "arms.x.overrides" in str(err.value) and needle in str(err.value)


def test_numpy_scalars_are_numbers():
    p = env.make_params("baseline", action_penalty=np.float32(0.25), episode_steps=np.int64(900))
    assert p.formulation.action_penalty == 0.25 and p.formulation.episode_steps == 900


@pytest.mark.parametrize(
    "edit, needle",
    [
        (lambda t: t.replace("chunk_iterations = 1", "chunk_iterations = 1\nseed_offset = 4294967296"), "seed_offset"),
        (lambda t: t.replace("chunk_iterations = 1", "chunk_iterations = 1\nseed_offset = -1"), "seed_offset"),
        (lambda t: t.replace("[ppo]", "[ppo]\ntotal_timesteps = 100"), "[sweep]"),
        (lambda t: t.replace("[ppo]", "[ppo]\neval_freq = 2048"), "[sweep]"),
        (lambda t: t.replace("hidden = [8, 8]", "hidden = 64"), "hidden"),
        (
            lambda t: t.replace('preset = "baseline"', 'preset = "baseline"\noverrides = { episode_steps = nan }'),
            "episode_steps",
        ),
    ],
)
def test_sweep_file_errors(tmp_path, sweep_toml, edit, needle):
    path = sweep_toml.write(tmp_path, edit(sweep_toml.text()))
    with pytest.raises(ConfigError) as err:
        sweep_spec.build(str(path))
    assert str(path) in str(err.value) and needle in str(err.value)


def test_a_non_utf8_sweep_file_is_named(tmp_path, capsys, sweep_toml):
    path = sweep_toml.write(tmp_path, b"[sweep]\nseeds = 2 # \xff\xfe\n")
    assert sweep_spec.planned_runs(str(path)) is None
    assert cli.main([str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "UTF-8" in err and not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--max-parallel", "-1"], "--max-parallel"),
        (["--max-parallel", "0"], "--max-parallel"),
        (["--host-devices", "0"], "--host-devices"),
        (["--host-devices", "-1"], "--host-devices"),
    ],
)
def test_nonsense_counts_are_refused(tmp_path, args, needle, capsys, sweep_toml):
    with pytest.raises(SystemExit) as ex:
        cli.main([str(sweep_toml.write(tmp_path)), "--out", str(tmp_path / "o"), *args])
    assert ex.value.code == 2 and needle in capsys.readouterr().err


def test_out_an_existing_file_and_resume_with_force(tmp_path, capsys, sweep_toml):
    f = tmp_path / "file"
    f.write_text("x")
    assert cli.main([str(sweep_toml.write(tmp_path)), "--out", str(f)]) == 2
    assert "not a directory" in capsys.readouterr().err and f.read_text() == "x"
    assert cli.main([str(sweep_toml.write(tmp_path)), "--out", str(tmp_path / "o"), "--resume", "--force"]) == 2
    assert "give one" in capsys.readouterr().err


def test_a_locked_output_directory_is_refused_naming_the_holder(tmp_path, capsys, sweep_toml):
    out = tmp_path / "o"
    out.mkdir()
    with OutputLock(out):
        assert cli.main([str(sweep_toml.write(tmp_path)), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "lock" in err.lower() and "pid" in err.lower()


def test_resume_with_other_chunking_or_layout_is_refused_naming_it(tmp_path, sweep_toml):
    spec = sweep_spec.build(str(sweep_toml.write(tmp_path)))
    other = sweep_spec.build(str(sweep_toml.write(tmp_path, name="t.toml", chunk_iterations=2)))
    layout = {"devices": 2, "runs_at_once": 4}
    assert spec.config_hash(layout) != other.config_hash(layout)
    assert spec.config_hash(layout) != spec.config_hash({"devices": 4, "runs_at_once": 4})
    text = runner._describe_difference(
        json.loads(json.dumps(spec.hash_parts_with(layout))), other.hash_parts_with(layout)
    )
    assert "chunk_iterations: 1 -> 2" in text
    text = runner._describe_difference(
        json.loads(json.dumps(spec.hash_parts_with(layout))), spec.hash_parts_with({"devices": 4, "runs_at_once": 4})
    )
    assert "devices: 2 -> 4" in text


def test_reference_rows_only_where_the_sweep_asks(tmp_path):
    assert sweep_spec.load("smoke").reference_rows == ()
    assert [r["arm"] for r in sweep_spec.load("ablations").reference_rows] == [
        "LQI (model-based)",
        "new_setting+action_penalty (hardware twin)",
    ]


def test_arms_subset_without_its_reference_reports_without_z(tmp_path):
    spec = sweep_spec.load("ablations").select(arms=["baseline", "new_setting+action_penalty"])
    arm = spec.arm("new_setting+action_penalty")
    assert arm.reference is None and "not in --arms" in arm.label
    assert spec.dropped_references == {"new_setting+action_penalty": "new_setting"}


@pytest.mark.slow
def test_a_failure_after_training_is_rewritten_by_resume(tmp_path, monkeypatch, capsys, tiny_sweep_run):
    """A full disk while writing the figures: exit 1 with one line, no manifest; --resume rewrites
    every output from the final checkpoint, without training, with the numbers of a clean run."""
    path, clean, out = tiny_sweep_run.toml, tiny_sweep_run.out, tmp_path / "o"  # clean: the session's run
    capsys.readouterr()

    def full_disk(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(out / ".curves.png"))

    monkeypatch.setattr(report, "plot_curves", full_disk)
    assert cli.main([str(path), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "disk is full" in err and "--resume" in err and "Traceback" not in err
    assert not (out / "manifest.json").exists() and (out / "checkpoint" / "latest.json").is_file()
    monkeypatch.undo()
    assert cli.main([str(path), "--out", str(out), "--resume"]) == 0
    err = capsys.readouterr().err
    assert "finished training" in err and "iteration" not in err  # no chunk trained again
    a, b = np.load(clean / "metrics.npz"), np.load(out / "metrics.npz")
    for k in a.files:
        assert np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f"), k
    assert (out / "manifest.json").is_file() and (out / "checkpoint" / "latest.json").is_file()  # the final state kept
    assert oct((out / "table.csv").stat().st_mode & 0o777) in ("0o644", "0o664", "0o640", "0o600")
