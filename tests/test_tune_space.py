"""A search space over the formulation and the plant (issue 33, item 1): Table 1's knobs and the
plant's constants beside PPO's fields, checked as ``make_params`` checks them, and every trial
of a batch still one arm of one program."""

from __future__ import annotations

import math
import os

import pytest

optuna = pytest.importorskip("optuna")

from test_tune import tiny_text, write  # noqa: E402

from aero_jax.config import ConfigError  # noqa: E402
from aero_jax.sweep import spec as sweep_spec  # noqa: E402
from aero_jax.tune import cli, search  # noqa: E402
from aero_jax.tune import spec as tune_spec  # noqa: E402


@pytest.fixture
def keep_xla_flags(monkeypatch):
    """cli.main sets XLA's host device count in os.environ: restored after the test."""
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))


ENV_SPACE = """
[space.learning_rate]
low = 1e-4
high = 3e-3
log = true

[space.action_penalty]
low = 0.0
high = 0.5

[space.normalize_observation]
choices = [true, false]

[space.target_range_deg]
low = 10.0
high = 40.0

[space.episode_steps]
low = 200
high = 2000

[space.thrust_scale]
low = 0.8
high = 1.2
"""


def test_formulation_and_plant_fields_train_as_arms_of_one_program(tmp_path):
    spec = tune_spec.load(
        str(
            write(
                tmp_path,
                tiny_text(search="trials_per_batch = 4\ntrials = 4\noverrides = { dead_zone = 0.5 }", space=ENV_SPACE),
            )
        )
    )
    assert [p.name for p in spec.env_params_space] == [
        "action_penalty",
        "normalize_observation",
        "target_range_deg",
        "episode_steps",
        "thrust_scale",
    ]
    dists = spec.distributions()
    assert isinstance(dists["episode_steps"], optuna.distributions.IntDistribution)  # an int field: an int range
    assert dists["normalize_observation"].choices == (True, False)
    spec.check_formulation()
    store = optuna.storages.RDBStorage(f"sqlite:///{tmp_path / 'db'}.db")
    optuna.create_study(storage=store, study_name=search.STUDY_NAME, direction="minimize")
    record = search.ask_batch(spec, search.load_study(tmp_path, search.sampler_for(spec, 0), store), 0)
    assert len(record["programs"]) == 1  # every trial of the batch in one program
    bdir = tmp_path / "batch_000"
    search.write_batch(spec, bdir, record)
    # The file written is the sweep trained (built from the object, not parsed back): the same.
    from_file = sweep_spec.build(str(bdir / record["programs"][0]["sweep"]))
    resolved = search.program_sweep(spec, record, record["programs"][0], bdir).resolve()
    assert from_file.hash_parts == resolved.hash_parts
    for e, arm, env, config in zip(record["trials"], resolved.arms, resolved.arm_env_params, resolved.arm_configs):
        p, f = e["params"], env.formulation
        assert arm.name == e["arm"] and arm.overrides["dead_zone"] == 0.5  # the search's own override kept
        assert float(f.action_penalty) == pytest.approx(p["action_penalty"])
        assert bool(f.normalize_observation) == p["normalize_observation"]
        assert float(f.target_range) == pytest.approx(math.radians(p["target_range_deg"]), rel=1e-6)
        assert int(f.episode_steps) == p["episode_steps"] and isinstance(p["episode_steps"], int)
        assert float(env.plant.thrust_scale) == pytest.approx(p["thrust_scale"])
        assert config.learning_rate == pytest.approx(p["learning_rate"])
        assert set(arm.ppo) == {"learning_rate"}  # PPO's traced fields as the arm's ppo, the rest overrides


BAD = {
    "below the field's range": (
        "[space.action_penalty]\nlow = -1.0\nhigh = 0.5\n",
        "[space.action_penalty] low: action_penalty = -1.0 is outside its valid range [0, inf)",
    ),
    "an angle beyond its range": ("[space.target_range_deg]\nlow = 10.0\nhigh = 95.0\n", "target_range = 1.658"),
    "a bool as a range": ("[space.normalize_action]\nlow = 0\nhigh = 1\n", "give choices = [true, false]"),
    "a bool choice that is not one": ("[space.random_targets]\nchoices = [true, 2]\n", "must be true or false"),
    "an int field with a fraction": ("[space.penalty_window]\nlow = 2\nhigh = 12.5\n", "must be an integer in [1, 32]"),
    "an int beyond its range": (
        "[space.penalty_window]\nlow = 2\nhigh = 40\n",
        "penalty_window = 40 is outside its valid range [1, 32]",
    ),
    "the profile": ("[space.profile]\nchoices = [0.0]\n", "profile is not searchable (the evaluation profile"),
    "a static plant field": ("[space.substeps]\nchoices = [5, 10]\n", "substeps is not searchable (static"),
    "one field twice": (
        "[space.end_stop]\nlow = 0.5\nhigh = 1.0\n[space.end_stop_deg]\nlow = 30.0\nhigh = 60.0\n",
        "end_stop is searched twice",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_formulation_range_is_one_line_naming_the_file_and_field(tmp_path, case):
    space, expected = BAD[case]
    path = write(tmp_path, tiny_text(space=space))
    with pytest.raises(ConfigError) as err:
        tune_spec.load(str(path))
    message = str(err.value)
    assert "\n" not in message and str(path) in message and expected in message, message


def test_a_searched_field_the_overrides_or_plant_file_also_set_is_refused(tmp_path):
    space = "[space.dead_zone]\nlow = 0.0\nhigh = 2.0\n"
    with pytest.raises(ConfigError, match=r"\[space.dead_zone\] is searched and \[search\] overrides sets dead_zone"):
        tune_spec.load(str(write(tmp_path, tiny_text(search="overrides = { dead_zone = 1.0 }", space=space))))
    (tmp_path / "plant.toml").write_text("[plant]\ndead_zone = 0.5\n")
    with pytest.raises(ConfigError, match="the plant file plant.toml sets dead_zone"):
        tune_spec.load(str(write(tmp_path, tiny_text(search='plant = "plant.toml"', space=space))))


def test_a_corner_of_the_space_outside_the_travel_is_refused_before_compile(tmp_path, capsys, keep_xla_flags):
    # The end stop searched down to 20 deg while the New setting's targets reach 40 deg: the
    # corner is refused by make_params' own consistency check, one line, nothing written.
    out = tmp_path / "out"
    path = write(tmp_path, tiny_text(space="[space.end_stop_deg]\nlow = 20.0\nhigh = 60.0\n"))
    assert cli.main([str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "end_stop_deg = 20.0" in err and "beyond the pitch travel" in err, err
    assert not out.exists()
