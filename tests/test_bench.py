"""The benchmark's report arithmetic (hand-worked numbers) and one tiny kernel measurement."""

import json

import pytest

from aero_jax.tools import bench, bench_parts


def test_dot_floor_by_hand():
    # 150 runs x 489 iterations x 320 minibatches x 6 dots x 2 * 64^3 flop = 7.39e13 flop
    flop = 150 * 489 * 320 * 6 * 2 * 64 ** 3
    assert flop == pytest.approx(7.385e13, rel=1e-3)
    assert bench_parts.dot_floor_minutes(50.0, 2) == pytest.approx(flop / 100e9 / 60)


def test_report_numbers(tmp_path):
    rows = [{"runs": 1, "devices": 4, "device_kind": "cpu", "steps_per_s": 20_000.0, "s_per_iteration": 0.1, "compile_s": 9.0, "peak_rss_gib": 0.8},
            {"runs": 150, "devices": 4, "steps_per_s": 120_000.0, "s_per_iteration": 2.0, "compile_s": 12.0, "peak_rss_gib": 1.1}]
    levers = {"a": {"s_per_iteration": 4.0}, "b": {"s_per_iteration": 2.0}}
    parts = {"runs": 150, "rollout_s": 0.25, "update_s": 1.70, "evaluation_s_per_iteration": 0.05}
    kernels = {"runs": 75, "permutation_jax_ms": 35.0, "permutation_aero_jax_ms": 7.0,
               "hidden_layer_grad_autodiff_us": 1200.0, "hidden_layer_grad_custom_vjp_us": 1000.0,
               "gflops forward x W": 50.0, "gflops weight gradient x^T g": 40.0}
    text = bench.write_report(rows, levers, 600.0, tmp_path, parts, kernels)
    assert "XLA devices: cpu." in text
    assert "**16.5 min** (compile + 489 x 2.00 s)" in text  # (12 + 489 * 2) / 60
    assert "| 150 | 4 | 120,000 | 2.000 | 12.0 | 1.10 |" in text
    assert "6.0x the aggregate throughput" in text  # 120k / 20k
    assert "Ratio, aero_jax at 150 runs (aggregate) to one SB3 process: 200x." in text
    assert "| b | 2.000 | 2.00x |" in text
    assert "| update (10 epochs x 32 minibatches) | 1.700 | 85% |" in text  # 1.7 / 2.0
    assert "| 35.0 ms | 7.0 ms | 5.0x |" in text and "| 1200 us | 1000 us | 1.20x |" in text
    assert "stacked" not in text  # the rejected lever is gone from the package and the report
    assert f"**{bench_parts.dot_floor_minutes(50.0, bench.CORES):.1f} min**" in text
    saved = json.loads((tmp_path / "bench.json").read_text())
    assert saved["kernels"] == kernels and (tmp_path / "scaling.png").stat().st_size > 0


def test_kernel_times_tiny():
    k = bench_parts.kernel_times(n_runs=2)
    assert k["runs"] == 2
    assert all(v > 0 for v in k.values())
    assert not any("actor_critic" in name for name in k)
    assert {"gflops forward x W", "gflops input gradient g W^T", "gflops weight gradient x^T g"} <= set(k)
