"""``python -m aero_jax.bench``: the report's arithmetic by hand, and one real worker of each kind
(the benchmark times the sweep's own chunk program, so a change of that program's signature
must fail here, not in the next benchmark run)."""

import json
import subprocess
import sys

import pytest

from aero_jax.config import ConfigError
from aero_jax.store import provenance
from aero_jax.tools import bench, bench_parts, bench_render


def row(runs, s_per_iteration, precision="f32", compile_s=10.0):
    return {
        "runs": runs,
        "precision": precision,
        "devices": 5,
        "device_kind": "cpu",
        "steps_per_s": runs * 2048 / s_per_iteration,
        "s_per_iteration": s_per_iteration,
        "compile_s": compile_s,
        "peak_rss_gib": 1.0,
    }


def test_projection_by_hand():
    rows = [row(50, 0.75), row(150, 2.4), row(50, 0.8, "bf16", 12.0)]
    p = bench_render.project_study(rows, "f32", 50)
    assert p["groups"] == 3 and p["projected_s"] == pytest.approx(10.0 + 3 * 489 * 0.75)
    assert bench_render.project_study(rows, "f32", 150)["projected_s"] == pytest.approx(10.0 + 489 * 2.4)
    assert bench_render.project_study(rows, "bf16", 50)["projected_s"] == pytest.approx(12.0 + 3 * 489 * 0.8)
    assert bench_render.project_study(rows, "bf16", 150) is None


def test_measured_study_reads_the_manifest(tmp_path):
    manifest = {
        "sweep": "ablations",
        "arms": {"a": {}, "b": {}},
        "seeds": 10,
        "wall_s": 600.0,
        "compile_and_first_chunk_s": 20.0,
        "chunk_wall_s": [20.0, 7.0, 8.0, 7.5, 9.0],
        "chunk_iterations": 10,
        "layout": {"runs_at_once": 20, "devices": 2},
        "overrides_for_every_arm": {"precision": "bf16"},
        "ppo": {"precision": "f32"},
        "iterations": 489,
    }
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    m = bench.measured_study(tmp_path)
    assert m["runs"] == 20 and m["precision"] == "bf16" and m["runs_at_once"] == 20
    assert m["median_s_per_iteration"] == pytest.approx(0.8)  # median of the five chunks / 10
    text = bench_render.write_report([row(20, 0.75, "bf16", 12.0)], {}, None, tmp_path / "b", studies=[m])
    assert "**10.0 min**, the median chunk 0.800 s per iteration" in text
    assert f"projects {(12 + 489 * 0.75) / 60:.1f} min (1 x 489 x 0.750 s" in text


@pytest.mark.parametrize(
    "content, needle", [(None, "cannot read"), ("{", "cannot read"), ('{"wall_s": 1}', "no chunk_wall_s")]
)
def test_measured_study_refuses_what_it_cannot_use(tmp_path, content, needle):
    if content is not None:
        (tmp_path / "manifest.json").write_text(content)
    with pytest.raises(ConfigError, match=needle) as err:
        bench.measured_study(tmp_path)
    assert "manifest.json" in str(err.value)


def test_report_puts_the_peers_side_by_side(tmp_path):
    rows = [row(1, 0.08), row(50, 0.75), row(150, 2.4), row(1, 0.09, "bf16"), row(50, 0.8, "bf16")]
    rejax = {
        1: {"runs": 1, "s_per_iteration": 0.2, "steps_per_s": 2048 / 0.2, "compile_s": 5.0},
        50: {"runs": 50, "s_per_iteration": 1.5, "steps_per_s": 50 * 2048 / 1.5, "compile_s": 5.0},
    }
    text = bench_render.write_report(rows, {}, 1000.0, tmp_path, rejax=rejax)
    assert "| 50 | 0.750 | 1.500 | **2.00x** |" in text  # rejax 1.5 s against 0.75 s
    assert "| 1 | 0.080 | 0.200 | **2.50x** | 26x |" in text  # 2048 / 0.08 / 1000 = 25.6
    assert "| 150 | 2.400 | - | - |" in text
    group = bench.parallel.default_runs_at_once(150)
    if group in (50, 150):  # the default grouping's projection is marked (150 at once on 2 cores)
        s_iter = {50: 0.75, 150: 2.4}[group]
        assert (
            f"| f32 | {group} x {150 // group} (the sweep's default here) | "
            f"**{(10 + 150 // group * 489 * s_iter) / 60:.1f}** |"
        ) in text
    saved = json.loads((tmp_path / "bench.json").read_text())
    assert saved["rejax"]["50"]["s_per_iteration"] == 1.5 and saved["sb3_steps_per_s"] == 1000.0
    assert (tmp_path / "scaling.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--runs", "0"], "positive"),
        (["--runs", "a"], "run count"),
        (["--precision", "fp8"], "f32, bf16"),
        (["--levers", "two_per_core,fastest"], "lever ids from xla_default"),
    ],
)
def test_bad_lists_are_refused(argv, needle, capsys):
    with pytest.raises(SystemExit) as code:
        bench.main(argv)
    assert code.value.code == 2 and needle in capsys.readouterr().err


def _worker(*args):
    done = subprocess.run([sys.executable, "-m", "aero_jax.bench", *args], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_the_worker_times_the_sweeps_program():
    r = _worker("--worker", "2", "--precision", "bf16")
    assert r["runs"] == 2 and r["precision"] == "bf16" and r["devices"] == 2
    # 2 runs x 5 iterations x 2,048 steps in the timed chunk
    assert r["steps_per_s"] == pytest.approx(2 * 5 * 2048 / (5 * r["s_per_iteration"]))
    assert 0 < r["s_per_iteration"] < 60 and r["compile_s"] >= 0


@pytest.mark.slow
def test_the_rejax_worker_trains_five_iterations():
    pytest.importorskip("rejax")
    r = _worker("--rejax-worker", "2")
    assert r["runs"] == 2 and 0 < r["s_per_iteration"] < 60


def test_dot_floor_by_hand():
    # 150 runs x 489 iterations x 320 minibatches x 6 dots x 2 * 64^3 flop = 7.39e13 flop
    flop = 150 * 489 * 320 * 6 * 2 * 64**3
    assert flop == pytest.approx(7.385e13, rel=1e-3)
    assert bench_parts.dot_floor_minutes(50.0, 2) == pytest.approx(flop / 100e9 / 60)


def test_report_numbers(tmp_path):
    rows = [
        {
            "runs": 1,
            "devices": 4,
            "device_kind": "cpu",
            "steps_per_s": 20_000.0,
            "s_per_iteration": 0.1,
            "compile_s": 9.0,
            "peak_rss_gib": 0.8,
        },
        {
            "runs": 150,
            "devices": 4,
            "steps_per_s": 120_000.0,
            "s_per_iteration": 2.0,
            "compile_s": 12.0,
            "peak_rss_gib": 1.1,
        },
    ]
    levers = {"a": {"s_per_iteration": 4.0}, "b": {"s_per_iteration": 2.0}}
    parts = {
        "f32": {"runs": 150, "rollout_s": 0.25, "update_s": 1.70, "evaluation_s_per_iteration": 0.05},
        "bf16": {"runs": 150, "rollout_s": 0.25, "update_s": 1.20, "evaluation_s_per_iteration": 0.05},
    }
    kernels = {
        "runs": 75,
        "permutation_jax_ms": 35.0,
        "permutation_aero_jax_ms": 7.0,
        "hidden_layer_grad_autodiff_us": 1200.0,
        "hidden_layer_grad_custom_vjp_us": 1000.0,
        "hidden_layer_grad_bf16_us": 800.0,
        "gflops forward x W": 50.0,
        "gflops weight gradient x^T g": 40.0,
        "gflops forward x W, bf16 operands": 90.0,
    }
    text = bench_render.write_report(rows, levers, 600.0, tmp_path, parts, kernels)
    assert "XLA devices: cpu." in text
    assert "| f32 | 150 x 1" in text  # (12 + 489 * 2) / 60:
    assert "| **16.5** | 12 s compile + 1 x 489 x 2.000 s |" in text
    assert "| 150 | f32 | 4 | 120,000 | 2.000 | 12.0 | 1.10 |" in text
    assert "6.0x the aggregate throughput" in text  # 120k / 20k
    assert "| 150 | 2.000 | - | - | 200x |" in text  # 120k env-steps/s against SB3's 600
    assert "| b | 2.000 | 2.00x |" in text
    assert "| update (10 epochs x 32 minibatches) | 1.700 | 1.200 | 85% | 80% |" in text  # 1.7 / 2.0, 1.2 / 1.5
    assert "| 35.0 ms | 7.0 ms | 5.0x |" in text and "| 1200 us | 1000 us | 1.20x |" in text
    assert "| 1000 us | 800 us | 1.25x |" in text
    assert "stacked" not in text  # the rejected lever is gone from the package and the report
    # the floor uses the best f32 rate (50), not the bf16 one
    assert f"**{bench_parts.dot_floor_minutes(50.0, bench.CORES):.1f} min**" in text
    saved = json.loads((tmp_path / "bench.json").read_text())
    assert saved["kernels"] == kernels and (tmp_path / "scaling.png").stat().st_size > 0


def test_kernel_times_tiny():
    k = bench_parts.kernel_times(n_runs=2)
    assert k["runs"] == 2
    assert all(v > 0 for v in k.values())
    assert not any("actor_critic" in name for name in k)
    assert {
        "gflops forward x W",
        "gflops input gradient g W^T",
        "gflops weight gradient x^T g",
        "gflops forward x W, bf16 operands",
        "hidden_layer_grad_bf16_us",
    } <= set(k)


def test_grouping_table_by_hand(tmp_path):
    grouping = {150: [2.4, 2.6, 2.5], 50: [2.0, 2.2, 2.1], 25: [2.5, 2.5, 2.5]}
    text = bench_render.write_report([row(150, 2.5)], {}, None, tmp_path, grouping=grouping)
    assert "3 interleaved rounds" in text
    assert "| 2.000, 2.200, 2.100 | 2.100 | 1.19x |" in text  # median 2.1 against 2.5
    assert "| 2.400, 2.600, 2.500 | 2.500 | 1.00x |" in text


def test_main_runs_every_section_with_fake_workers(tmp_path, monkeypatch, capsys):
    calls = []

    def fake_worker(
        n_runs,
        devices,
        single_threaded_eigen,
        xla_flags="",
        kind="--worker",
        per_device=True,
        minibatch_unroll=None,
        precision="f32",
    ):
        calls.append((kind, n_runs, precision))
        if kind == "--parts-worker":
            return {
                "runs": n_runs,
                "precision": precision,
                "rollout_s": 0.2,
                "update_s": 1.8,
                "evaluation_s_per_iteration": 0.01,
            }
        if kind == "--kernels-worker":
            return {
                "runs": n_runs,
                "permutation_jax_ms": 30.0,
                "permutation_aero_jax_ms": 6.0,
                "hidden_layer_grad_autodiff_us": 600.0,
                "hidden_layer_grad_custom_vjp_us": 400.0,
                "hidden_layer_grad_bf16_us": 350.0,
                "gflops forward x W": 55.0,
            }
        return row(n_runs, 0.015 * n_runs * (1.1 if precision == "bf16" else 1.0), precision)

    def fake_rounds(jobs, rounds, log=None):
        out = {}
        for job in jobs:
            calls.append(("rounds", job.name))
            if job.value == "steps_per_s":  # the peers: 1,000 env-steps/s per process
                first = {"library": job.name, "steps_per_s": 1000.0 * job.copies, "n_steps": 2048}
                out[job.name] = {"first": [first], "rounds": [1000.0 * job.copies] * rounds, "batch": 0}
                continue
            n = int(job.args[1])
            prec = "bf16" if "bf16" in job.args else "f32"
            s = 0.03 * n if job.name.startswith("rejax") else 0.015 * n * (1.1 if prec == "bf16" else 1.0)
            out[job.name] = {"first": [row(n, s, prec)], "rounds": [s, s * 1.1, s * 0.9][:rounds], "batch": 0}
        return out

    monkeypatch.setattr(bench, "run_worker", fake_worker)
    monkeypatch.setattr(bench, "run_rounds", fake_rounds)
    monkeypatch.setattr(bench, "_installed", lambda module: True)
    out = tmp_path / "bench"
    assert (
        bench.main(
            [
                "--runs",
                "1,50,150",
                "--precision",
                "f32,bf16",
                "--vs-rejax",
                "--vs-sb3",
                "--vs-sbx",
                "--levers",
                "--grouping",
                "1",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    text = (out / "bench.md").read_text()
    for needle in [
        "| 150 | bf16 |",
        "aero_jax / rejax",
        "| 150 | 2.250 [2.025, 2.475] | 4.500 [4.050, 4.950] | **2.00x** [2.00, 2.00] |",
        "Grouping the study's 150 runs",
        "bf16 hidden-layer matmuls",
        "| f32 share | bf16 share |",
        "| 400 us | 350 us | 1.14x |",
        "3 interleaved rounds",
        "Load (1 / 5 / 15-minute load averages",
        "| SBX (JAX) | 2 | 2,000 [2,000, 2,000] |",
        "The layout chosen by measurement",
    ]:
        assert needle in text, needle
    # 150 x 489 x 2,048 steps at 1,000 env-steps/s: 41.7 h with one process, 20.9 h with two
    assert "| SBX (JAX) | 1 | 1,000 [1,000, 1,000] | 41.7 [41.7, 41.7] |" in text
    assert "| SBX (JAX) | 2 | 2,000 [2,000, 2,000] | 20.9 [20.9, 20.9] |" in text
    # the bf16 lever row is the bf16 scaling row at 150 runs, not a second measurement
    assert calls.count(("rounds", "aero_jax 150 bf16")) == 1 and ("rounds", "lever three_per_core_bf16") not in calls
    assert {("--parts-worker", 150, "f32"), ("--parts-worker", 150, "bf16")} <= set(calls)
    saved = json.loads((out / "bench.json").read_text())
    assert saved["rows"][0]["rounds"] == [0.015, 0.015 * 1.1, 0.015 * 0.9] and saved["load"]["before"]["loadavg"]
    # the rounds, the peers and the load come back from bench.json alike
    assert bench.main(["--rerender", str(out / "bench.json"), "--out", str(tmp_path / "again")]) == 0
    assert (tmp_path / "again" / "bench.md").read_text() == text


def test_median_interval_by_hand():
    from aero_jax.tools import bench_stats

    # 3 rounds: the median of 3 draws is the least value with probability 7/27 > 2.5 %: the range
    assert bench_stats.median_interval([2.0, 1.0, 3.0]) == (2.0, 1.0, 3.0)
    assert bench_stats.median_interval([5.0]) == (5.0, 5.0, 5.0)
    # 9 rounds of 1..9: P(bootstrap median <= 2) = P(at least 5 of 9 draws in {1, 2}) = 0.0424 > 2.5 %,
    # P(<= 1) = P(at least 5 of 9 draws are 1) = 0.0013: the 2.5 % quantile is 2, the 97.5 % one 8 (symmetric)
    med, lo, hi = bench_stats.median_interval(range(1, 10))
    assert (med, lo, hi) == (5.0, 2.0, 8.0)


def test_median_interval_is_the_projects_bootstrap():
    """One bootstrap in the project (aero_jax.stats.bootstrap_ci, itself checked against scipy in
    test_stats): 8 rounds where the bench's earlier own one (4,000 resamples, its ends rounded to
    the resampled medians) gave [0.828, 1.0025] and bootstrap_ci's 10,000 give [0.828, 1.007]."""
    import numpy as np

    from aero_jax import stats
    from aero_jax.tools import bench_stats

    rounds = [0.782, 0.872, 0.986, 0.828, 0.981, 1.019, 1.007, 0.904]
    med, lo, hi = bench_stats.median_interval(rounds)
    assert med == float(np.median(rounds)) == (0.904 + 0.981) / 2
    assert (lo, hi) == stats.bootstrap_ci(rounds, np.median)
    assert (lo, hi) == pytest.approx((0.828, 1.007))


def test_paired_ratio_takes_each_rounds_pair():
    from aero_jax.tools import bench_stats

    # a drift that slows both rows alike in round 2 leaves the paired ratio exactly 2
    r = bench_stats.paired_ratio([2.0, 4.0, 2.2], [1.0, 2.0, 1.1])
    assert (r["median"], r["low"], r["high"]) == (2.0, 2.0, 2.0) and bench_stats.distinguishable(r)
    same = bench_stats.paired_ratio([1.0, 1.1, 0.95], [1.05, 1.0, 1.0])
    assert same["low"] < 1 < same["high"] and not bench_stats.distinguishable(same)
    text = bench_render._ratio_cell(same)
    assert text.endswith("(cannot be told apart)") and text.startswith("0.95x [0.95, 1.10]")  # 1/1.05, 1.1, 0.95


def test_lever_table_says_which_rows_cannot_be_told_apart(tmp_path):
    def measured(rounds):
        return {**row(150, sorted(rounds)[1]), "rounds": rounds, "interval": [min(rounds), max(rounds)]}

    levers = {
        "three_per_core": measured([3.0, 3.3, 2.9]),
        "two_per_core_partitioner": measured([2.1, 2.4, 2.0]),
        "four_per_core": measured([3.1, 3.2, 2.8]),
    }
    text = bench_render.write_report([row(150, 3.0)], levers, None, tmp_path)
    # 3.0 / 2.1, 3.3 / 2.4, 2.9 / 2.0: 1.43, 1.375, 1.45 -> median 1.43 [1.375, 1.45]
    assert "| 2.100 [2.000, 2.400] | 1.43x [1.38, 1.45] |" in text
    # 3.0 / 3.1, 3.3 / 3.2, 2.9 / 2.8: 0.97, 1.03, 1.04
    assert "| 3.100 [2.800, 3.200] | 1.03x [0.97, 1.04] (cannot be told apart) |" in text
    assert "Least median of the f32 layouts here: **two host devices per core, single-threaded Eigen, XLA's" in text
    assert "The default (three per core, per-device) takes 1.43x [1.38, 1.45] its time: more than 5 % slower." in text
    assert "It beat the default in every round: `--layout auto`" in text


def test_memory_batches_keep_the_order_and_the_budget():
    jobs = [bench.Job(str(i), (), m) for i, m in enumerate([3, 3, 5, 1, 6, 2])]
    assert [[j.name for j in b] for b in bench.memory_batches(jobs, 6)] == [["0", "1"], ["2", "3"], ["4"], ["5"]]
    assert [[j.name for j in b] for b in bench.memory_batches(jobs, None)] == [[j.name for j in jobs]]
    two = [bench.Job("x2", (), 4, copies=2), bench.Job("y", (), 1)]
    assert [[j.name for j in b] for b in bench.memory_batches(two, 8)] == [["x2"], ["y"]]


def test_a_served_worker_times_a_chunk_per_round():
    job = bench.Job("tiny", ("--worker", "1", "--devices", "1"), 2**30)
    out = bench.run_rounds([job], 2, log=lambda m: None)["tiny"]
    assert out["first"][0]["runs"] == 1 and len(out["rounds"]) == 2 and all(0 < v < 60 for v in out["rounds"])


def test_rerender_writes_the_same_report_from_bench_json(tmp_path, monkeypatch, capsys):
    rows = [row(1, 0.08), row(150, 2.4), row(150, 2.6, "bf16")]
    levers = {name: {"s_per_iteration": 1.0 + i} for i, name in enumerate(bench.LEVERS)}  # not alphabetical
    grouping = {150: [2.4], 50: [2.2], 25: [2.5]}
    first = bench_render.write_report(rows, levers, 800.0, tmp_path / "a", grouping=grouping, command=["--levers"])
    assert bench.main(["--rerender", str(tmp_path / "a" / "bench.json"), "--out", str(tmp_path / "b")]) == 0
    assert (tmp_path / "b" / "bench.md").read_text() == first  # order of levers and groupings kept
    # bench.json keys the levers by their descriptions (every saved bench.json does); the code by ids
    saved = json.loads((tmp_path / "a" / "bench.json").read_text())
    assert list(saved["levers"]) == [lever.description for lever in bench.LEVERS.values()]
    assert all(key.isidentifier() for key in bench.LEVERS)
    assert "| 1 device, single-threaded Eigen | 2.000 | 0.50x |" in first
    monkeypatch.setattr(provenance, "machine", lambda: "another machine")
    assert bench.main(["--rerender", str(tmp_path / "a" / "bench.json"), "--out", str(tmp_path / "c")]) == 2
    assert "measured on" in capsys.readouterr().err and not (tmp_path / "c").exists()


def test_memory_per_run_is_the_least_squares_line_of_the_f32_rows():
    rows = [dict(runs=n, precision="f32", peak_rss_gib=0.75 + n * 0.003) for n in (1, 150, 600)]
    rows.append(dict(runs=300, precision="bf16", peak_rss_gib=99.0))  # another series: left out
    base, per_run = bench_render.memory_per_run(rows)
    assert base == pytest.approx(0.75) and per_run == pytest.approx(0.003)
    assert bench_render.memory_per_run(rows[:1]) is None


def test_plan_jobs_puts_each_run_count_beside_rejax_and_reuses_the_default_lever(monkeypatch):
    monkeypatch.setattr(bench, "_installed", lambda module: True)
    args = bench.parse_args(
        [
            "--runs",
            "10,150",
            "--vs-rejax",
            "--vs-sbx",
            "--iterations",
            "2",
            "--levers",
            "three_per_core,two_per_core_partitioner",
        ]
    )
    jobs, levers = bench.plan_jobs(args)
    reused = bench.parallel.default_host_devices(150) == 3 * bench.CORES  # the default is the three-per-core lever
    assert [j.name for j in jobs] == (
        ["aero_jax 10 f32", "rejax 10", "aero_jax 150 f32", "rejax 150"]
        + ([] if reused else ["lever three_per_core"])
        + ["lever two_per_core_partitioner", "sbx", "sbx x2"]
    )
    if reused:
        assert levers["three_per_core"] == "aero_jax 150 f32"
    part = next(j for j in jobs if j.name == "lever two_per_core_partitioner")
    assert "--partitioner" in part.args and part.args[part.args.index("--iterations") + 1] == "2"
    assert next(j for j in jobs if j.name == "sbx x2").copies == 2
