"""``--layout``: the layout chosen by measurement (aero_jax.sweep.layout), its cache, and that a
layout's numbers are bit-identical on rerun and a resume keeps the recorded layout."""

import json
import os
import subprocess
import sys
from argparse import Namespace
from pathlib import Path

import numpy as np
import pytest

from aero_jax.sweep import layout
from aero_jax.sweep.layout import Layout


@pytest.mark.parametrize(
    "text, want",
    [
        ("fixed:6", Layout(6)),
        ("fixed:4,partitioner", Layout(4, "partitioner")),
        ("fixed:6,bf16", Layout(6, bf16=True)),
        (" fixed:3,bf16,partitioner ", Layout(3, "partitioner", True)),
    ],
)
def test_fixed_layouts_parse_and_print_back(text, want):
    got = layout.parse(text, cores=2).fixed
    assert got == want and layout.parse(got.spec(), cores=2).fixed == want


@pytest.mark.parametrize(
    "text", ["fixed:0", "fixed:17", "fixed:6,fast", "fixed:6,bf16,bf16", "fixed:", "auto:fp8", "fastest"]
)
def test_bad_layouts_are_refused_in_one_line(text):
    with pytest.raises(layout.LayoutError) as err:
        layout.parse(text, cores=2)
    msg = str(err.value)
    assert "\n" not in msg and f"--layout {text!r}" in msg and "auto, auto:bf16, default, fixed:" in msg
    assert "DEVICES 1-16" in msg


def test_modes():
    assert layout.parse("auto") == layout.Request("auto")
    assert layout.parse("auto:bf16") == layout.Request("auto", bf16=True)
    assert layout.parse("default").mode == "default"


def test_candidates_by_hand():
    # 150 runs on 2 cores: the default (3 per core) first, 1/2/4 per core, the partitioner at 2 per core
    assert [c.spec() for c in layout.candidates(150, cores=2)] == [
        "fixed:6",
        "fixed:2",
        "fixed:4",
        "fixed:8",
        "fixed:4,partitioner",
    ]
    assert layout.candidates(150, cores=2, bf16=True)[-1] == Layout(6, bf16=True)
    # 3 runs: no more devices than runs (the default rule gives 3 devices of 1 run)
    assert [c.spec() for c in layout.candidates(3, cores=2)] == ["fixed:3", "fixed:2"]


def test_only_a_study_large_enough_calibrates():
    assert layout.worth_calibrating(150, 489, 1, 5)  # the paper's study: 73,350 run-iterations
    assert not layout.worth_calibrating(30, 489, 1, 5)  # 3 arms x 10 seeds
    assert not layout.worth_calibrating(4, 3, 1, 2)  # the smoke sweep
    assert not layout.worth_calibrating(600, 110, 1, 5)  # many runs, too few iterations: 110 < 25 x 15


def test_native_bf16_reads_the_cpu_flags():
    assert layout.native_bf16("flags\t\t: fpu avx512f avx512_bf16 avx512vl\n")
    assert layout.native_bf16("flags : amx_bf16 amx_tile\n")
    assert not layout.native_bf16("flags : fpu avx512f avx512bw\n")


def _args(tmp_path, sweep, **kw):
    base = dict(
        sweep=str(sweep),
        layout="auto",
        resume=False,
        out=tmp_path / "out",
        max_parallel=None,
        arms=None,
        seeds=None,
        steps=None,
        set=[],
        plant=None,
        randomize_from=None,
        randomize_k=None,
    )
    return Namespace(**{**base, **kw})


def test_auto_calibrates_once_and_then_reads_the_cache(tmp_path, monkeypatch, sweep_toml):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    sweep = sweep_toml.write(tmp_path, seeds=75, total_timesteps=489 * 2048)  # 150 runs x 489 iterations
    calls = []

    def fake_calibrate(options, layouts, runs_at_once, n_groups, n_steps, rounds=3, log=None, n_iterations=None):
        calls.append((tuple(lay.spec() for lay in layouts), runs_at_once, n_steps, n_iterations))
        return {
            "layout": "fixed:4,partitioner",
            "timings": {"fixed:4,partitioner": [1.0, 1.1, 0.9]},
            "wall_s": 60.0,
            "when": "today",
        }

    monkeypatch.setattr(layout, "calibrate", fake_calibrate)
    args = _args(tmp_path, sweep)
    lay, why = layout.choose(args, 150)
    assert lay == Layout(4, "partitioner") and "calibrated now" in why
    assert calls[0][1:] == (150, 2048, 489) and len(calls) == 1
    entry = json.loads((tmp_path / "cache" / "aero_jax" / "layouts.json").read_text())
    (only,) = entry.values()
    assert only["layout"] == "fixed:4,partitioner" and only["key"]["runs"] == 150
    lay2, why2 = layout.choose(args, 150)
    assert lay2 == lay and "calibrated on today" in why2 and len(calls) == 1  # the cache answered
    # another program (a --set that changes it) or another run count calibrates again
    layout.choose(_args(tmp_path, sweep, set=["batch_size=128"]), 150)
    layout.choose(_args(tmp_path, sweep, seeds=80), 160)
    assert len(calls) == 3
    # pinned, default and a small study never measure
    assert layout.choose(_args(tmp_path, sweep, layout="fixed:2"), 150)[0] == Layout(2)
    assert layout.choose(_args(tmp_path, sweep, layout="default"), 150)[0] == Layout(
        6 if os.cpu_count() == 2 else layout.default_layout(150).devices
    )
    small = sweep_toml.write(tmp_path, name="small.toml")
    lay3, why3 = layout.choose(_args(tmp_path, small), 4)
    assert "too small" in why3 and lay3 == layout.default_layout(4) and len(calls) == 3


def test_a_damaged_cache_is_only_a_miss(tmp_path):
    path = tmp_path / "layouts.json"
    path.write_text("{not json")
    key = {"cpu": "x", "runs": 1}
    assert layout.cached(key, path) is None
    layout.store(key, {"layout": "fixed:2"}, path)
    assert layout.cached(key, path)["layout"] == "fixed:2"
    data = json.loads(path.read_text())
    next(iter(data.values()))["layout"] = "fixed:banana"
    path.write_text(json.dumps(data))
    assert layout.cached(key, path) is None  # an entry that does not parse is not used


def test_bad_layout_option_exits_2_before_anything_is_written(tmp_path, sweep_toml):
    sweep = sweep_toml.write(tmp_path)
    out = tmp_path / "out"
    done = subprocess.run(
        [sys.executable, "-m", "aero_jax.sweep", str(sweep), "--out", str(out), "--layout", "fast"],
        capture_output=True,
        text=True,
        env={k: v for k, v in os.environ.items() if k != "XLA_FLAGS"},
    )
    assert done.returncode == 2 and "--layout: valid: auto" in done.stderr and not out.exists()


# ---- two layouts of a tiny sweep, each twice, and a resume -------------------------------------


def _train(tmp_path: Path, name: str, *extra: str, stop: int | None = None) -> dict:
    """The launch (:func:`conftest.run_side_by_side`'s) of the sweep ``t.toml`` into ``name``."""
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "AERO_JAX_STOP_AFTER_CHUNKS")}
    if stop:
        env["AERO_JAX_STOP_AFTER_CHUNKS"] = str(stop)
    cmd = [sys.executable, "-m", "aero_jax.sweep", str(tmp_path / "t.toml"), "--out", str(tmp_path / name), *extra]
    return {"args": cmd, "env": env}


@pytest.mark.slow
def test_each_layout_is_deterministic_and_a_resume_keeps_the_recorded_one(tmp_path, sweep_toml, side_by_side):
    # Five launches, independent ones side by side (each mostly single-threaded: imports, tracing,
    # XLA's compile), each layout's first alone of its program so that the persistent compilation
    # cache serves the later ones: fixed:2 twice; fixed:4,partitioner once straight through and
    # once stopped after one chunk and resumed in a third process (its rerun).
    sweep_toml.write(tmp_path, name="t.toml")  # 2 arms x 2 seeds x 2 iterations, 1 per chunk
    layouts = {"fixed:2": "2 x cpu", "fixed:4,partitioner": "4 x cpu"}
    metrics = {}

    def check(done, spec, name):
        assert done.returncode == 0, done.stderr[-3000:]
        assert layouts[spec] in done.stderr and f"layout {spec}: --layout {spec}" in done.stderr
        metrics[name] = dict(np.load(tmp_path / name / "metrics.npz"))
        manifest = json.loads((tmp_path / name / "manifest.json").read_text())
        assert manifest["layout"]["devices"] == int(layouts[spec][0])
        assert manifest["layout"].get("program", "per-device") == layout.parse(spec).fixed.program

    first = side_by_side(*(_train(tmp_path, f"{spec}-a", "--layout", spec) for spec in layouts))
    for done, spec in zip(first, layouts):
        check(done, spec, f"{spec}-a")
    # the rerun of fixed:2 beside the 4-device partitioner run stopped after one chunk
    again, stopped = side_by_side(
        _train(tmp_path, "fixed:2-b", "--layout", "fixed:2"),
        _train(tmp_path, "resumed", "--layout", "fixed:4,partitioner", stop=1),
    )
    check(again, "fixed:2", "fixed:2-b")
    for key, value in metrics["fixed:2-a"].items():
        np.testing.assert_array_equal(value, metrics["fixed:2-b"][key], err_msg=f"fixed:2: {key}")
    assert stopped.returncode == 3, stopped.stderr[-3000:]
    assert layout.recorded_layout(tmp_path / "resumed") == (Layout(4, "partitioner"), 4)
    # resumed asking for another layout: it trains on the recorded one and ends bit-identical to
    # the uninterrupted run (so fixed:4,partitioner too gave the same bits in other processes)
    (done,) = side_by_side(_train(tmp_path, "resumed", "--resume", "--layout", "fixed:2"))
    assert done.returncode == 0, done.stderr[-3000:]
    assert "layout fixed:4,partitioner: the layout its checkpoint records" in done.stderr and "4 x cpu" in done.stderr
    resumed = dict(np.load(tmp_path / "resumed" / "metrics.npz"))
    for key, value in metrics["fixed:4,partitioner-a"].items():
        np.testing.assert_array_equal(value, resumed[key], err_msg=f"fixed:4,partitioner, stopped and resumed: {key}")


@pytest.mark.slow
def test_the_calibration_times_each_candidate_on_the_sweeps_own_program(tmp_path, sweep_toml):
    import statistics

    options = layout.build_options(_args(tmp_path, sweep_toml.write(tmp_path)))  # 2 arms x 2 seeds
    got = layout.calibrate(options, [Layout(2), Layout(4, "partitioner")], 4, 1, 2048, rounds=2)
    assert set(got["timings"]) == {"fixed:2", "fixed:4,partitioner"} == set(got["compile_s"])
    assert all(len(v) == 2 and all(0 < x < 120 for x in v) for v in got["timings"].values())
    fastest = min(got["timings"], key=lambda k: statistics.median(got["timings"][k]))
    beat_every_round = all(d > f for d, f in zip(got["timings"]["fixed:2"], got["timings"][fastest]))
    assert got["layout"] == (fastest if beat_every_round else "fixed:2")  # the default stays unless beaten


@pytest.mark.parametrize(
    "other, chosen",
    [
        ([2.0, 2.9, 3.1], "fixed:6"),  # a lower median (2.9 < 3.0), but it lost round 3: the default stays
        ([2.0, 2.9, 2.95], "fixed:4,partitioner"),
    ],
)  # faster in every round: chosen
def test_the_default_stays_unless_beaten_in_every_round(monkeypatch, other, chosen):
    times = {"fixed:6": [3.0, 3.0, 3.0], "fixed:4,partitioner": list(other)}

    class FakeWorker:
        def __init__(self, options, lay, runs_at_once):
            self.layout = lay

        def read(self):
            return {"compile_s": 1.0}

        def time_one(self):
            return times[self.layout.spec()].pop(0)

        def close(self):
            pass

    monkeypatch.setattr(layout, "_Worker", FakeWorker)
    got = layout.calibrate({}, [Layout(6), Layout(4, "partitioner")], 150, 1, 2048)
    assert got["timings"]["fixed:4,partitioner"] == other and got["layout"] == chosen
