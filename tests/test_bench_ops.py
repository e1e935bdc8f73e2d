"""The update's op profile (``bench_parts.update_op_profile``): kinds, flops and the report."""

from aero_jax.learner import ppo
from aero_jax.tools import bench_parts, bench_render

HLO = """
HloModule jit_update
%fused_computation.5 (param_0: f32[2,64,64]) -> f32[2,64,64] {
  ROOT %dot_general.56 = f32[2,64,64]{2,1,0} dot(%param_0.2, %param_1.2), lhs_batch_dims={0}
}
ENTRY %main {
  %ynn_fusion.5 = f32[2,64,64]{2,1,0} fusion(%a, %b), kind=kCustom, calls=%fused_computation.5
  %add_tanh_fusion.3 = f32[2,64,64]{2,1,0} fusion(%ynn_fusion.5, %c), kind=kLoop, calls=%f.121
  %dot.26 = f32[2,64,1]{2,1,0} dot(%add_tanh_fusion.3, %d), lhs_batch_dims={0}
  %multiply_add_fusion.42 = f32[2,64,64]{2,1,0} fusion(%e), kind=kLoop, calls=%f.97
  %sort.14 = (f32[2048]{0}, s32[2048]{0}) sort(%k, %i), dimensions={0}, is_stable=true
  %while.313 = (s32[], f32[2,64]{1,0}) while(%tuple), condition=%cond, body=%body
  ROOT %transpose_copy_fusion = f32[2,64,64]{2,1,0} fusion(%g), kind=kLoop, calls=%f.3
}
"""


def test_hlo_opcodes_reads_names_and_opcodes():
    ops = bench_parts.hlo_opcodes(HLO)
    assert ops["ynn_fusion.5"] == "fusion" and ops["dot.26"] == "dot" and ops["dot_general.56"] == "dot"
    assert ops["sort.14"] == "sort" and ops["while.313"] == "while"
    assert ops["transpose_copy_fusion"] == "fusion"


def test_profile_by_kind_sums_by_kind_and_leaves_out_loops_and_runtime_spans():
    ops = bench_parts.hlo_opcodes(HLO)
    events = [
        ("ynn_fusion.5", 3_000_000),
        ("dot.26", 1_000_000),
        ("ynn_fusion.5", 2_000_000),
        ("add_tanh_fusion.3", 500_000),
        ("multiply_add_fusion.42", 250_000),
        ("sort.14", 125_000),
        ("transpose_copy_fusion", 100_000),
        ("while.313", 99_000_000),  # holds its body's ops: not counted again
        ("ThunkExecutor::Execute", 50_000_000),  # the runtime's span, not an op
    ]
    ms = bench_parts.profile_by_kind(events, ops)
    assert list(ms) == list(bench_parts.OP_KINDS)
    assert ms["matmuls"] == 6.0
    assert ms["tanh (and the ops fused with it)"] == 0.5
    assert ms["other elementwise (Adam, loss, clipping)"] == 0.25
    assert ms["sorts (the epoch permutation)"] == 0.125
    assert ms["transposes and copies"] == 0.1
    assert ms["minibatch gathers and slices"] == 0.0 and ms["reductions"] == 0.0


def test_update_matmul_flop_by_hand():
    # per network and sample: forward 3*64 + 64*64 + 64*1 multiply-adds, the same for the weight
    # gradients, and the input gradients of the second and third layer 64*64 + 64*1
    macs = 2 * (3 * 64 + 64 * 64 + 64) + (64 * 64 + 64)
    assert bench_parts.update_matmul_flop() == 2 * 2 * 64 * macs == 3_293_184
    assert bench_parts.update_matmul_flop(obs_dim=4, hidden=(8,), batch=2) == 2 * 2 * 2 * (2 * (32 + 8) + 8)


def test_the_report_gives_shares_and_the_matmul_rate():
    ms = dict.fromkeys(bench_parts.OP_KINDS, 0.0)
    ms.update({"matmuls": 600.0, "other elementwise (Adam, loss, clipping)": 200.0, "transposes and copies": 200.0})
    ops = {"runs": 25, "wall_ms": 1100.0, "ms": ms, "matmul_gflops": 27.4}
    text = "\n".join(bench_render._update_op_lines(ops, 58.3))
    assert "## Where the update's time goes (25 runs" in text
    assert "| matmuls | 600.0 | 60% |" in text and "| transposes and copies | 200.0 | 20% |" in text
    assert "| 100.0 | - |" in text  # 1,100 ms wall - 1,000 ms in ops
    assert "**27.4 GFLOPS**" in text and "against 58.3" in text
    assert bench_render._update_op_lines(None, 58.3) == []


def test_update_op_profile_tiny():
    config = ppo.PPOConfig.from_defaults(n_steps=128, batch_size=32, n_epochs=2)
    r = bench_parts.update_op_profile(1, config)
    assert r["runs"] == 1 and set(r["ms"]) == set(bench_parts.OP_KINDS)
    assert r["ms"]["matmuls"] > 0 and r["ms"]["sorts (the epoch permutation)"] > 0
    assert r["ms"]["tanh (and the ops fused with it)"] > 0
    assert 0 < sum(r["ms"].values()) < 4 * r["wall_ms"]  # at most a few threads ran ops at once
    assert r["matmul_gflops"] > 0
