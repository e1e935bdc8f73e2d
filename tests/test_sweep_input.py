"""What the resolved sweep refuses or records before anything compiles: empty arm names, and the
settings outside the sweep file that change the numbers (preset contents, JAX's PRNG, x64, XLA
flags), which the configuration hash must cover so that a resume under other ones is refused."""

from __future__ import annotations

import json

import pytest

from aero_jax.config import ConfigError
from aero_jax.sweep import cli
from aero_jax.sweep import spec as sweep_spec


@pytest.mark.parametrize("arms", ["", ",", "a,", " "])
def test_empty_arm_names_are_refused(arms, tmp_path, sweep_toml, capsys):
    path = sweep_toml.write(tmp_path)
    assert cli.main([str(path), "--arms", arms, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "--arms" in err and "valid arms" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_an_arm_named_empty_is_refused(tmp_path, sweep_toml):
    path = sweep_toml.write(tmp_path, arms='\n[arms.""]\npreset = "baseline"\n')
    with pytest.raises(ConfigError, match="must not be empty"):
        sweep_spec.load(str(path))


def test_an_arm_whose_name_has_commas_can_be_selected(tmp_path, sweep_toml):
    path = sweep_toml.write(tmp_path, arms='\n[arms."a|x,y"]\npreset = "baseline"\n[arms.b]\npreset = "baseline"\n')
    assert sweep_spec.load(str(path)).select(arms="a|x,y".split(",")).arm_names == ["a|x,y"]
    assert sweep_spec.load(str(path)).select(arms=["b"]).arm_names == ["b"]


def test_the_hash_covers_the_presets_contents_not_only_their_names(tmp_path, sweep_toml, monkeypatch):
    from aero_jax import config
    from aero_jax.task import env as env_lib

    path = sweep_toml.write(tmp_path, arms="penalty")
    before = sweep_spec.build(str(path))
    presets = {k: dict(v) for k, v in config.load_presets().items()}
    presets["new_setting+action_penalty"]["action_penalty"] = 0.5
    monkeypatch.setattr(env_lib, "load_presets", lambda: presets)  # as AERO_JAX_CONFIGS or an edited file would
    after = sweep_spec.build(str(path))
    assert before.config_hash() != after.config_hash()
    assert (
        before.hash_parts["env"]["new_setting+action_penalty"]["action_penalty"]
        != after.hash_parts["env"]["new_setting+action_penalty"]["action_penalty"]
    )
    # #37 item 10: the refusal names the field (it was one 2.4 kB line of both environments).
    from aero_jax.sweep import runner

    text = runner._describe_difference(json.loads(json.dumps(before.hash_parts)), after.hash_parts)
    old_value = before.hash_parts["env"]["new_setting+action_penalty"]["action_penalty"]
    assert text == f"env.new_setting+action_penalty.action_penalty: {old_value!r} -> '0.5'", text


@pytest.mark.parametrize("setting, value", [("jax_threefry_partitionable", False), ("jax_default_prng_impl", "rbg")])
def test_the_hash_covers_jax_prng_settings(setting, value, tmp_path, sweep_toml):
    import jax

    path = sweep_toml.write(tmp_path)
    before = sweep_spec.build(str(path)).config_hash()
    old = getattr(jax.config, setting)
    jax.config.update(setting, value)
    try:
        assert sweep_spec.build(str(path)).config_hash() != before
    finally:
        jax.config.update(setting, old)


def test_the_hash_covers_xla_flags_but_not_the_device_count(tmp_path, sweep_toml, monkeypatch):
    path = sweep_toml.write(tmp_path)
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=4")
    before = sweep_spec.build(str(path)).config_hash()  # the layout records the device count
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=4 --xla_cpu_max_isa=SSE4_2")
    assert sweep_spec.build(str(path)).config_hash() != before


# ---- an output directory: what --force deletes, what --resume on a finished one does ----------


def _copy(run, tmp_path):
    import shutil

    out = tmp_path / "out"
    shutil.copytree(run.out, out)
    return out


def test_force_never_deletes_what_a_sweep_did_not_write(tmp_path, sweep_toml, capsys):
    out = tmp_path / "mine"
    (out / "sub").mkdir(parents=True)
    (out / "thesis.tex").write_text("years of work")
    path = sweep_toml.write(tmp_path)
    for flags in ([], ["--force"], ["--resume"]):
        assert cli.main([str(path), "--out", str(out), *flags]) == 2
        err = capsys.readouterr().err
        assert "did not write" in err and "thesis.tex" in err and "sub/" in err
    assert (out / "thesis.tex").read_text() == "years of work" and (out / "sub").is_dir()


@pytest.mark.parametrize(
    "planted",
    [
        "checkpoint/model.pt",
        "tb/events.out",
        "live/notes.md",
        "tb/a/seed_0/notes.md",
        "policies/extra.bin",
        "robustness_map/sub/x.png",
    ],
)
def test_force_never_deletes_a_file_below_the_top_level_that_a_sweep_did_not_write(
    tmp_path, sweep_toml, capsys, planted
):
    """#37 item 5: ``u2/{checkpoint,tb,live}`` holding a user's files was "an interrupted sweep" and
    ``--force`` deleted them; each file is now checked against the writers' names and manifests."""
    out = tmp_path / "u2"
    (out / planted).parent.mkdir(parents=True)
    (out / planted).write_text("mine")
    if planted.startswith("policies/"):
        (out / "policies" / "checksums.json").write_text('{"format": "aero_jax-checksums-1", "files": {}}')
    path = sweep_toml.write(tmp_path)
    for flags in (["--force"], ["--resume"], []):
        assert cli.main([str(path), "--out", str(out), *flags]) == 2
        err = capsys.readouterr().err
        assert "did not write" in err and planted in err and len(err.strip().splitlines()) == 1
    assert (out / planted).read_text() == "mine"


def test_a_finished_study_with_its_readers_outputs_is_all_a_sweeps(tmp_path, tiny_sweep_run, capsys):
    """#37 item 9: the study's own robustness_map/ and live/ did make ``--resume`` refuse it."""
    from aero_jax.sweep import out_dir

    out = _copy(tiny_sweep_run, tmp_path)
    assert out_dir.foreign(out) == []
    for name in ("robustness_map/manifest.json", "robustness_map/baseline+norm.png", "live/table.md"):
        (out / name).parent.mkdir(exist_ok=True)
        (out / name).write_text("{}")
    (out / "map_damping").mkdir()  # a map given another --out inside the study
    (out / "map_damping" / "manifest.json").write_text('{"command": "python -m aero_jax.analysis.robustness_map x"}')
    (out / "map_damping" / "a.png").write_text("")
    assert out_dir.foreign(out) == []
    assert cli.main([str(tiny_sweep_run.toml), "--out", str(out), "--resume"]) == 0
    assert "complete already" in capsys.readouterr().err
    step = next((out / "checkpoint").glob("step_*"))
    (step / "notes.md").write_text("not orbax's")  # a file its checksum manifest does not list
    assert out_dir.foreign(out) == [f"checkpoint/{step.name}/notes.md"]


def test_a_dangling_symlink_out_is_one_line(tmp_path, sweep_toml, capsys):
    (tmp_path / "link").symlink_to(tmp_path / "gone")
    assert cli.main([str(sweep_toml.write(tmp_path)), "--out", str(tmp_path / "link")]) == 2
    err = capsys.readouterr().err
    assert "symbolic link" in err and "does not exist" in err and len(err.strip().splitlines()) == 1


def test_resume_on_a_finished_output_of_other_settings_is_refused(tmp_path, tiny_sweep_run, capsys):
    out = _copy(tiny_sweep_run, tmp_path)
    toml = str(tiny_sweep_run.toml)
    assert cli.main([toml, "--out", str(out), "--resume"]) == 0  # the same settings: complete
    assert "complete already" in capsys.readouterr().err
    for flags in (["--steps", "16384"], ["--set", "learning_rate=1e-3"], ["--seeds", "3", "--set", "dead_zone=1.0"]):
        assert cli.main([toml, "--out", str(out), "--resume", *flags]) == 2
        err = capsys.readouterr().err
        assert "other settings" in err and len(err.strip().splitlines()) == 1
    assert cli.main(["smoke", "--out", str(out), "--resume"]) == 2  # another sweep's output


def test_resume_on_a_finished_output_rewrites_what_is_missing_from_its_final_checkpoint(tmp_path, tiny_sweep_run):
    import shutil

    import numpy as np

    out = _copy(tiny_sweep_run, tmp_path)
    (out / "metrics.npz").unlink()
    (out / "table.csv").unlink()
    shutil.rmtree(out / "policies")
    assert cli.main([str(tiny_sweep_run.toml), "--out", str(out), "--resume"]) == 0
    a, b = np.load(tiny_sweep_run.out / "metrics.npz"), np.load(out / "metrics.npz")
    assert all(np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f") for k in a.files)
    assert (out / "table.csv").read_bytes() == tiny_sweep_run.tables["table.csv"] and (out / "policies").is_dir()
    shutil.rmtree(out / "checkpoint")
    (out / "table.md").unlink()
    assert cli.main([str(tiny_sweep_run.toml), "--out", str(out), "--resume"]) == 2  # nothing to rewrite it from


# ---- settings the study cannot run under, and checkpoints a resume must not lose --------------


def _run_cli(args, env=None, cwd=None):
    import os
    import subprocess
    import sys

    e = {**os.environ, **(env or {})}
    return subprocess.run(
        [sys.executable, "-m", "aero_jax.sweep", *args], capture_output=True, text=True, env=e, cwd=cwd, timeout=300
    )


@pytest.mark.parametrize(
    "env, needle", [({"JAX_ENABLE_X64": "1"}, "JAX_ENABLE_X64"), ({"JAX_PLATFORMS": "cuda"}, "JAX_PLATFORMS")]
)
def test_jax_settings_the_study_cannot_run_under_are_one_line(tmp_path, sweep_toml, env, needle):
    out = _run_cli([str(sweep_toml.write(tmp_path)), "--out", str(tmp_path / "out")], env)
    assert out.returncode == 2, out.stderr[-2000:]
    lines = [ln for ln in out.stderr.strip().splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in out.stderr
    assert not (tmp_path / "out").exists()


def test_host_devices_beyond_the_machine_or_beside_xla_flags_are_refused(tmp_path, sweep_toml, capsys, monkeypatch):
    path = str(sweep_toml.write(tmp_path))
    monkeypatch.setenv("XLA_FLAGS", "")  # an earlier in-process run of the CLI set the device count there
    assert cli.main([path, "--host-devices", "1000", "--out", str(tmp_path / "o")]) == 2
    assert "at most" in capsys.readouterr().err
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    assert cli.main([path, "--host-devices", "2", "--out", str(tmp_path / "o")]) == 2
    assert "give one" in capsys.readouterr().err and not (tmp_path / "o").exists()


def test_fallback_needs_resume(capsys):
    assert cli.main(["smoke", "--fallback"]) == 2 and "--resume" in capsys.readouterr().err


def test_a_deleted_pointer_beside_committed_steps_is_refused_and_fallback_resumes(tmp_path):
    import numpy as np

    from aero_jax.store.checkpointer import Checkpointer, CheckpointError

    ck = Checkpointer(tmp_path / "ck")
    for k in (1, 2):
        ck.save(k, {"w": np.full(3, k, np.float32)}, {"chunk": k})
    (tmp_path / "ck" / "latest.json").unlink()
    with pytest.raises(CheckpointError, match="--fallback"):
        ck.latest()  # it was None: the run started again from nothing and pruned both steps
    assert ck.latest(fallback=True)["chunk"] == 2
    with pytest.warns(UserWarning):
        tree, meta = ck.restore({"w": np.zeros(3, np.float32)}, fallback=True)
    assert float(tree["w"][0]) == 2 and meta["chunk"] == 2


def test_an_unwritable_out_says_nothing_was_checkpointed(tmp_path, sweep_toml, capsys):
    import os

    if os.geteuid() == 0:
        parent = tmp_path / "ro"
        parent.mkdir()
        out = parent / "file_not_dir" / "out"
        (parent / "file_not_dir").write_text("x")  # root writes anywhere; a file in the path fails for anyone
    else:
        out = tmp_path / "ro" / "out"
        (tmp_path / "ro").mkdir(mode=0o500)
    code = cli.main([str(sweep_toml.write(tmp_path)), "--out", str(out)])
    err = capsys.readouterr().err
    assert code in (1, 2) and "intact" not in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("layout", ["default", "auto"])
def test_a_budget_beyond_the_machines_memory_is_refused_before_anything_is_allocated(
    tmp_path, sweep_toml, capsys, layout
):
    path = sweep_toml.write(tmp_path, total_timesteps=10**15)
    assert cli.main([str(path), "--out", str(tmp_path / "out"), "--layout", layout]) == 2
    err = capsys.readouterr().err
    assert "GiB" in err and "this machine has" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_a_full_disk_during_orbax_save_is_one_line_and_the_resume_finishes(tmp_path, sweep_toml, capsys, monkeypatch):
    from aero_jax.store import checkpointer

    real = checkpointer.orbax_checkpointer

    class FullDisk:
        def save(self, *args, **kwargs):
            raise ValueError("RESOURCE_EXHAUSTED: Error writing local file: No space left on device [OS error: 28]")

        def wait_until_finished(self):
            pass

    path, out = sweep_toml.write(tmp_path), tmp_path / "out"
    monkeypatch.setattr(checkpointer, "orbax_checkpointer", FullDisk)
    assert cli.main([str(path), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("error")]
    assert len(lines) == 1 and "disk is full" in lines[0] and "Traceback" not in err
    assert "nothing was checkpointed" in lines[0]
    monkeypatch.setattr(checkpointer, "orbax_checkpointer", real)
    assert cli.main([str(path), "--out", str(out), "--resume"]) == 0


def test_ctrl_c_during_an_orbax_save_is_one_line_and_closes_orbax(tmp_path, sweep_toml, capsys, monkeypatch):
    from aero_jax.store import checkpointer

    closed = []

    class Interrupted:
        def save(self, *args, **kwargs):
            raise KeyboardInterrupt

        def wait_until_finished(self):
            pass

        def close(self):
            closed.append(True)
            raise RuntimeError("orbax's threads complain on the way out")

    monkeypatch.setattr(checkpointer, "orbax_checkpointer", Interrupted)
    assert cli.main([str(sweep_toml.write(tmp_path)), "--out", str(tmp_path / "out")]) == 130
    err = capsys.readouterr().err
    assert closed == [True] and "Traceback" not in err and "threads complain" not in err
    assert [ln for ln in err.strip().splitlines() if "interrupted" in ln]


def test_an_eval_freq_error_names_the_sweep_table(tmp_path, sweep_toml):
    path = sweep_toml.write(tmp_path, eval_freq=100)
    with pytest.raises(ConfigError, match=r"\[sweep\]") as err:
        sweep_spec.build(str(path))
    assert "eval_freq" in str(err.value)


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["smoke", "--seeds", "x"], "argument --seeds: invalid int value: 'x'"),
        (["smoke", "--nope"], "unrecognized arguments: --nope"),
    ],
)
def test_argparse_errors_are_one_line(argv, needle, capsys):
    """#37 item 10: the whole usage block was printed before the error."""
    with pytest.raises(SystemExit) as stop:
        cli.main(argv)
    err = capsys.readouterr().err
    assert stop.value.code == 2 and needle in err and len(err.strip().splitlines()) == 1, err


def test_an_out_that_cannot_be_created_is_input(tmp_path, sweep_toml, capsys):
    """Probe of #37: ``--out /proc/x`` was exit 1, "nothing was checkpointed"; it is bad input."""
    (tmp_path / "file").write_text("")
    for out in ("/proc/x", str(tmp_path / "file" / "sub")):
        assert cli.main([str(sweep_toml.write(tmp_path)), "--out", out]) == 2
        err = capsys.readouterr().err
        assert f"--out {out}: cannot create it" in err and len(err.strip().splitlines()) == 1, err


# --------------------------------------------------------------------------------------
# The one sweep-file writer: build(to_toml(s)) == s
# --------------------------------------------------------------------------------------


def _same_sweep(a, b) -> bool:
    """Two resolved sweeps are the same sweep: every declared field but where it was read from,
    and the same hash parts (every value that decides the numbers)."""
    keep = (
        "arms",
        "seeds",
        "total_timesteps",
        "eval_freq",
        "chunk_iterations",
        "seed_offset",
        "description",
        "reference_rows",
    )
    return (
        all(getattr(a.spec, k) == getattr(b.spec, k) for k in keep)
        and a.hash_parts == b.hash_parts
        and a.config == b.config
        and a.arm_configs == b.arm_configs
    )


@pytest.mark.parametrize("name", sweep_spec.available_sweeps())
def test_to_toml_round_trips_every_packaged_sweep(name, tmp_path):
    s = sweep_spec.build(name)
    path = tmp_path / f"{name}.toml"
    path.write_text(s.to_toml(f"{name}, written again\nby to_toml"))
    again = sweep_spec.build(str(path))
    assert _same_sweep(again, s)
    assert path.read_text().startswith(f"# {name}, written again\n# by to_toml\n")


def test_to_toml_round_trips_overrides_arm_settings_odd_names_and_rows(tmp_path, sweep_toml):
    # --set (environment and PPO), odd arm names, a per-arm PPO value, a reference row with a
    # non-ASCII source and a float that repr must keep exactly: all written, all read back.
    path = sweep_toml.write(
        tmp_path,
        arms='\n[arms."a b\\"c"]\npreset = "baseline"\nppo = { learning_rate = 1.2345678901234567e-4 }\n'
        '[arms."x.y"]\npreset = "new_setting"\nreference = "a b\\"c"\nlabel = "X · Y"\n'
        "overrides = { end_stop_deg = 50.0, dead_zone = 0.1 }\n"
        '\n[[reference_rows]]\narm = "LQI"\ndeviation_mean = 2.42\nsource = "ü"\n',
    )
    s = sweep_spec.build(str(path), sets=["dead_zone=0.3", "gamma=0.98", "hidden=[8, 8]"])
    out = tmp_path / "again.toml"
    out.write_text(s.to_toml())
    again = sweep_spec.build(str(out))
    assert _same_sweep(again, s) and again.arm_names == ['a b"c', "x.y"]
    assert again.config.gamma == pytest.approx(0.98) and again.config.hidden == (8, 8)
    assert again.arm_configs[0].learning_rate == s.arm_configs[0].learning_rate


def test_the_one_toml_value_writer_reads_back_what_it_wrote():
    # The writer of sweep files, search files and plant files: numpy scalars (np.float64 is a
    # float whose repr is not TOML), nan and inf, nested inline tables, quoted keys, escapes.
    import math
    import tomllib

    import numpy as np

    from aero_jax.config import toml_value

    values = [
        np.float64(0.5),
        np.float32(0.1),
        np.int64(-3),
        np.bool_(True),
        np.array([1.5, 2.0]),
        math.inf,
        -math.inf,
        1e-300,
        'a "b" \\ \n ü',
        [1, [2.5, "x"]],
        {"a b": {"c": np.float64(1e-7)}, "d": []},
        (1, 2),
    ]
    for v in values:
        text = toml_value(v)
        back = tomllib.loads(f"v = {text}")["v"]
        expected = v.tolist() if isinstance(v, np.ndarray) else list(v) if isinstance(v, tuple) else v
        if isinstance(v, dict):
            expected = {"a b": {"c": 1e-7}, "d": []}
        assert back == expected and type(back) is not np.float64, (v, text)
    assert math.isnan(tomllib.loads(f"v = {toml_value(np.float64('nan'))}")["v"])
