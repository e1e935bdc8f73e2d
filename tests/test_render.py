"""What the figures say they show (#35 item 3), and the gymnasium adapter's drawing (item 6)."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture
def saved_figures(monkeypatch):
    """The figures a plotting function saves, kept open instead of written."""
    from aero_jax.sweep import report

    figs = []
    monkeypatch.setattr(report, "atomic_save_figure", lambda fig, path: figs.append(fig))
    return figs


@pytest.mark.parametrize("seeds, words", [(3, "over 3 seeds"), (1, "over 1 seed")])
def test_the_curves_say_they_are_in_training_evaluations_over_n_seeds(saved_figures, seeds, words):
    from aero_jax.sweep import report

    dev = np.random.default_rng(0).uniform(1, 10, (2, seeds, 4))
    report.plot_deviation_curves(np.arange(1, 5) * 2048, dev, ["baseline", "new_setting"], ["B", "N"], seeds, "x")
    titles = [ax.get_title() for ax in saved_figures[0].axes]
    assert len(titles) == 2 and all("in-training evaluations, mean ± std " + words in t for t in titles), titles
    assert all(not t.endswith("s") or words.endswith("s") for t in titles)


def test_peek_says_its_table_holds_in_training_evaluations():
    from aero_jax.analysis import peek

    dev = np.full((1, 2, 1), 3.0)
    text = peek.table_markdown(["a"], 2, np.array([2048]), dev, dev)
    assert "In-training evaluations" in text and "not the final policy" in text and "all its 2 seeds" in text


# ---- the gymnasium adapter's spec and rendering (#35 item 6) ----------------------------------


def test_spec_max_episode_steps_is_where_the_env_truncates():
    gymnasium = pytest.importorskip("gymnasium")
    import aero_jax.gym as aero_gym

    env = gymnasium.make(aero_gym.ENV_ID, preset="baseline", episode_steps=5)
    assert env.spec.max_episode_steps == 5 and env.unwrapped.spec.max_episode_steps == 5
    env.reset(seed=0)
    ends = [env.step(np.zeros(1, np.float32))[2:4] for _ in range(5)]
    assert ends == [(False, False)] * 4 + [(False, True)]  # TimeLimit's semantics: truncated, not terminated
    # gymnasium.make's own TimeLimit still applies when asked for, and the spec then says so.
    short = gymnasium.make(aero_gym.ENV_ID, preset="baseline", max_episode_steps=3)
    assert short.spec.max_episode_steps == 3
    short.reset(seed=0)
    assert [short.step(np.zeros(1, np.float32))[3] for _ in range(3)] == [False, False, True]
    # Recreated from its spec, the env truncates at the same step.
    again = gymnasium.make(env.spec)
    again.reset(seed=0)
    assert [again.step(np.zeros(1, np.float32))[3] for _ in range(5)][-1]


def _pixel(theta: float, distance: float, size: int = 320) -> tuple[int, int]:
    """(row, column) of the point ``distance`` px from the pivot at angle ``theta`` (counter-
    clockwise from the right, the image's rows growing downwards), worked out by hand from the
    drawing's layout (pivot at (0.5, 0.42) of the frame)."""
    return int(size * 0.42 - distance * np.sin(theta)), int(size / 2 + distance * np.cos(theta))


def test_the_frame_draws_the_beam_the_target_and_the_voltage():
    from aero_jax.gym import draw_frame

    img = draw_frame(theta=0.5, target=-0.3, voltage=12.0, max_voltage=24.0)
    assert img.shape == (320, 320, 3) and img.dtype == np.uint8
    dark = lambda p: tuple(img[p]) == (40, 40, 48)
    assert all(dark(_pixel(0.5, d)) for d in (30, 80, -80))  # the beam through the pivot at +0.5 rad
    assert not any(dark(_pixel(-0.5, d)) for d in (30, 80))  # not mirrored (the sign of the pitch)
    green = [tuple(img[_pixel(-0.3, d)]) == (0, 150, 60) for d in range(20, 120)]
    assert 0.3 < np.mean(green) < 0.7  # the target: a dashed line at -0.3 rad
    row = img[int(320 * 0.89)]
    red = np.flatnonzero((row == (215, 40, 40)).all(axis=1))
    # +12 V of 24: red from the middle to the right over half of the half-width 0.42 x 320.
    assert red.min() == pytest.approx(160, abs=2) and red.max() == pytest.approx(160 + 0.5 * 0.42 * 320, abs=2)
    row = draw_frame(0.0, 0.0, -24.0, 24.0)[int(320 * 0.89)]
    blue = np.flatnonzero((row == (40, 90, 215)).all(axis=1))
    assert blue.min() == pytest.approx(160 - 0.42 * 320, abs=2) and blue.max() == pytest.approx(160, abs=2)


def test_render_modes():
    gymnasium = pytest.importorskip("gymnasium")
    import aero_jax.gym as aero_gym

    env = gymnasium.make(aero_gym.ENV_ID, preset="baseline", render_mode="rgb_array")
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([-6.0], np.float32))
    frame = env.render()
    u = env.unwrapped
    want = aero_gym.draw_frame(
        float(u.state.plant.theta),
        float(u.state.target),
        info["voltage"],
        24.0,
        float(u.params.formulation.pitch_limit),
    )
    np.testing.assert_array_equal(frame, want)
    assert info["voltage"] == -6.0
    with pytest.raises(ValueError, match="valid choices: None, 'human', 'rgb_array'"):
        aero_gym.Aero2PitchEnv("baseline", render_mode="ansi")
    import matplotlib

    matplotlib.use("Agg")  # "human" draws into matplotlib's window; here a headless one
    human = gymnasium.make(aero_gym.ENV_ID, preset="baseline", render_mode="human")
    human.reset(seed=0)
    human.step(np.zeros(1, np.float32))
    assert human.render() is None
    human.close()


def test_record_video_records_an_episode(tmp_path):
    gymnasium = pytest.importorskip("gymnasium")
    pytest.importorskip("moviepy")
    from gymnasium.wrappers import RecordVideo

    import aero_jax.gym as aero_gym

    env = gymnasium.make(aero_gym.ENV_ID, preset="baseline", render_mode="rgb_array", episode_steps=12)
    env = RecordVideo(env, str(tmp_path), episode_trigger=lambda episode: True, disable_logger=True)
    env.reset(seed=0)
    done = False
    while not done:
        _, _, terminated, truncated, _ = env.step(np.array([8.0], np.float32))
        done = terminated or truncated
    env.close()
    videos = list(tmp_path.glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000


def test_the_gif_command_draws_a_policy_on_the_80_s_profile(random_policy_sweep, tmp_path, capsys):
    """The GIF's episode is the evaluation's: the same mean deviation and voltage as
    evaluation.evaluate of that policy (the JAX loop, not the gym adapter's)."""
    pytest.importorskip("gymnasium")
    from PIL import Image

    from aero_jax.learner import policy_files, ppo
    from aero_jax.task import evaluation
    from aero_jax.tools import video

    out = tmp_path / "p.gif"
    assert video.main([str(random_policy_sweep), "--seed", "1", "--out", str(out), "--stride", "40"]) == 0
    gif = Image.open(out)
    assert gif.n_frames == 1 + 800 // 40 and gif.size == (320, 320) and gif.info["duration"] == 4000
    policy = policy_files.load_policy(random_policy_sweep, "baseline", 1)
    m, _ = evaluation.evaluate(ppo.deterministic_policy(policy.params), policy.env_params)
    said = capsys.readouterr().err
    assert f"{float(m.deviation_deg):.2f}° mean deviation" in said and f"{float(m.voltage):.2f} V mean |V|" in said
    assert "over 800 steps" in said
    # Refusals: one line, exit 2, nothing written.
    assert video.main([str(random_policy_sweep), "--out", str(out)]) == 2
    assert "exists; pass --force" in capsys.readouterr().err
    assert video.main([str(random_policy_sweep), "--seed", "5", "--out", str(tmp_path / "q.gif")]) == 2
    assert "valid seeds: 0..1" in capsys.readouterr().err and not (tmp_path / "q.gif").exists()


def test_docs_gymnasium_first_example_runs_as_written():
    import re
    from pathlib import Path

    pytest.importorskip("gymnasium")
    doc = (Path(__file__).resolve().parent.parent / "docs" / "gymnasium.md").read_text()
    namespace = {}
    exec(re.findall(r"```python\n(.*?)```", doc, re.S)[0], namespace)
    assert namespace["frame"].shape == (320, 320, 3) and namespace["env"].spec.max_episode_steps == 1_000_000
