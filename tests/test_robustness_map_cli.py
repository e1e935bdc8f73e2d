"""``python -m aero_jax.analysis.robustness_map``: what it refuses before it compiles (#37 items 3,
7, 10), its progress line (item 12), its rerun (refused without --force) and its figures and
tables (#35 item 4), on saved policies (nothing is trained here)."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from aero_jax.analysis import robustness_map, robustness_render
from aero_jax.learner import networks
from aero_jax.learner.policy_files import save_policies

ARMS = ("baseline", "new_setting")
SEEDS = 2
HIDDEN = (8, 8)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    runs = [jax.tree.map(np.asarray, networks.init_policy(jax.random.key(k), HIDDEN)) for k in range(len(ARMS) * SEEDS)]
    params = jax.tree.map(lambda *x: np.stack(x).reshape((len(ARMS), SEEDS) + x[0].shape), *runs)
    save_policies(out, params, list(ARMS), {a: {"preset": a, "overrides": {}} for a in ARMS}, SEEDS, HIDDEN)
    (out / "manifest.json").write_text("{}")
    return out


def _run(study, *args):
    return robustness_map.main([str(study), "--random-profiles", "1", *args])


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--grid", "dead_zone*=0:2:3"], "nominal dead_zone is 0, so every multiple"),  # item 3
        (["--grid", "Dp=0:1:2", "--grid", "Dp=0:2:2"], "the same field twice"),
        (["--grid", "Dp=0:1:2", "--grid", "Dm=0:1:2", "--grid", "Jp=0.01:0.02:2"], "one or two axes, got 3"),
        (["--arms", "nope"], "unknown arm(s) nope"),
        (["--arms", "baseline,baseline"], "names an arm more than once"),  # probe: two rows of one arm, exit 0
        (["--grid", "dead_zone=0:30:2"], "dead_zone = 30.0 is outside its valid range"),
        (["--out", "/proc/x"], "--out /proc/x: cannot write there"),
    ],
)
def test_refused_in_one_line_before_it_compiles(study, tmp_path, capsys, args, needle):
    """The map once printed "compiling ..." first, and wrote a table of three identical plants
    for a factor axis on a zero nominal (exit 0); ``--out /proc/x`` was a traceback after the
    whole evaluation."""
    args = args if "--out" in args else [*args, "--out", str(tmp_path / "m")]
    assert _run(study, *args) == 2
    err = capsys.readouterr().err
    assert needle in err and "compiling" not in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "m").exists()


def test_an_out_that_is_a_file_or_a_dangling_link_or_the_study_is_refused(study, tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    (tmp_path / "link").symlink_to(tmp_path / "gone")
    for out, needle in (
        (tmp_path / "file", "not a directory"),
        (tmp_path / "link", "does not exist"),
        (study, "files a robustness map does not write"),
    ):
        assert _run(study, "--out", str(out)) == 2
        err = capsys.readouterr().err
        assert needle in err and "compiling" not in err and len(err.strip().splitlines()) == 1, err
    assert json.loads((study / "manifest.json").read_text()) == {}


@pytest.mark.parametrize("fake", [True, pytest.param(False, marks=pytest.mark.slow)])
def test_a_rerun_needs_force_and_progress_slices_give_the_numbers_of_one_program(
    study, tmp_path, capsys, monkeypatch, fake
):
    """Item 12: a large grid prints a progress line with an ETA per slice; slicing the plants
    changes no number (each plant's evaluation is the same program). #35 item 4: a rerun into a
    map's directory is refused without --force; --force leaves none of the old map's files."""
    out, grid = tmp_path / "m", ["--grid", "thrust_scale=0.8:1.2:5", "--arms", "baseline"]
    if fake:  # each plant's numbers its own coordinate: the slices' order and padding show

        def make_map_fn(axes, n_profiles):
            def fn(env_params, params, points):
                x = np.broadcast_to(np.nan_to_num(np.asarray(points)[:, :1, None], nan=-1.0), (len(points), 1, SEEDS))
                return x, 2 * x, x > 1.0, np.repeat(x[..., None], n_profiles, axis=-1)

            return fn

        monkeypatch.setattr(robustness_map, "make_map_fn", make_map_fn)
    assert _run(study, *grid, "--out", str(out)) == 0
    assert "ETA" not in capsys.readouterr().err  # 6 points: one slice
    with np.load(out / "robustness_map.npz") as z:
        one = {k: z[k] for k in z.files}
    table = (out / "table.md").read_text()
    assert "final policies of n = 2 seeds per arm" in table and "| baseline | 2 |" in table
    assert (out / "table.csv").read_text().splitlines()[0].startswith("arm,seeds (n),")
    assert _run(study, *grid, "--out", str(out)) == 2
    assert "holds a robustness map already; --force" in capsys.readouterr().err
    assert (out / "table.md").read_text() == table
    (out / "old_arm.png").write_text("a figure of the map before")
    monkeypatch.setattr(robustness_map, "PROGRESS_PLANTS", 2)
    monkeypatch.setattr(robustness_map, "PROGRESS_STEPS", 3)
    assert _run(study, *grid, "--out", str(out), "--force") == 0
    lines = [ln for ln in capsys.readouterr().err.splitlines() if "ETA" in ln]
    want = [f"[robustness_map] plants {k}/6 ({100 * k // 6}%)" for k in (2, 4, 6)]
    assert [ln.split(" |")[0] for ln in lines] == want
    assert "ETA 0:" in lines[-1]
    with np.load(out / "robustness_map.npz") as z:
        for key in one:
            np.testing.assert_array_equal(one[key], z[key], err_msg=key)
        if fake:
            np.testing.assert_allclose(z["deviation"][0, 0], np.linspace(0.8, 1.2, 5), rtol=1e-6)
            assert z["nominal_deviation"].tolist() == [[-1.0, -1.0]]
    assert sorted(p.name for p in out.iterdir()) == [
        "baseline.png",
        "manifest.json",
        "map.png",
        "robustness_map.npz",
        "table.csv",
        "table.md",
    ]


def _figure(result, monkeypatch):
    from aero_jax.store import files

    seen = {}
    monkeypatch.setattr(files, "atomic_save_figure", lambda fig, path: seen.setdefault("fig", fig))
    robustness_render.plot_map(result, "unused.png")
    return seen["fig"]


def _result(axes):
    from aero_jax.analysis.robustness_grid import MapResult

    shape = tuple(len(a.values) for a in axes)
    dev = np.full((2, 3, *shape), 9.0)  # every seed above 4 deg: the fraction is 0 everywhere
    return MapResult(
        arms=["a+b", "c"],
        seeds=3,
        axes=axes,
        deviation=dev,
        voltage=dev,
        crashed=dev > 0,
        random_deviation=dev,
        nominal_deviation=np.ones((2, 3)),
        nominal_voltage=np.ones((2, 3)),
        nominal_random_deviation=np.ones((2, 3)),
        ranges={},
        nominal_point=np.asarray([[0.0] * len(axes)] * 2),
        wall_s=1.0,
    )


def test_the_figures_name_their_rows_units_and_only_the_marks_they_have(monkeypatch):
    """#35 item 4: the 1-D map promised a "+" mark, training ranges and a 4 deg contour; no arm
    names on map.png's rows, dead_zone without (V), a log axis with ticks like 4x10^0, the
    fraction axis from -0.04 to 0.04, 2-D axes out to -0.5 V."""
    from aero_jax.analysis.robustness_grid import Axis

    fig = _figure(_result([Axis("dead_zone", np.linspace(0.0, 2.0, 3), False)]), monkeypatch)
    title = fig._suptitle.get_text()
    assert "contour" not in title and "+" not in title and "training" not in title and "red line: nominal" in title
    axes = fig.axes
    assert axes[0].get_xlabel() == "dead_zone (V)" and axes[0].get_xlim() == (0.0, 2.0)
    assert axes[0].get_yscale() == "linear" and axes[0].get_ylim()[0] == 0.0
    assert axes[2].get_ylim() == (-0.05, 1.05)
    assert "median over n = 3 seeds' final policies" in axes[0].get_title()
    names = [t.get_text() for ax in axes for t in ax.texts]
    assert names == ["a+b", "c"]
    fig2 = _figure(
        _result(
            [Axis("thrust_scale", np.linspace(0.6, 1.4, 3), False), Axis("dead_zone", np.linspace(0.0, 2.0, 3), False)]
        ),
        monkeypatch,
    )
    heat = [ax for ax in fig2.axes if ax.get_xlabel()]
    assert heat[0].get_xlim() == (0.0, 2.0) and heat[0].get_ylim() == pytest.approx((0.6, 1.4))
    assert heat[0].get_ylabel() == "thrust_scale (-)" and "contour" not in fig2._suptitle.get_text()


def test_the_table_escapes_a_bar_in_an_arm_name():
    from aero_jax.analysis.robustness_grid import Axis

    result = _result([Axis("dead_zone", np.linspace(0.0, 2.0, 3), False)])
    result.arms = ["a|b", "c"]
    rows = [ln for ln in robustness_render.table_markdown(result).splitlines() if ln.startswith("| a\\|")]
    assert rows[0].startswith("| a\\|b | 3 |") and rows[0].replace("\\|", "").count("|") == 11
