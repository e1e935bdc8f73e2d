"""Where an iteration's time goes, and the code-level levers, measured side by side.

Run by ``python -m aero_jax.bench --levers`` in fresh worker processes (so that XLA's device
flags are the study's); each function returns plain floats for ``bench.json``.

* :func:`component_times`: one PPO iteration split into the 2,048-step rollout, the update
  (10 epochs x 32 minibatches) and the evaluation (800 steps, every 4.9 iterations), each
  jitted on its own over the sharded runs.
* :func:`kernel_times`: on one single-threaded device with the per-device share of the
  study's runs (150 / devices): the epoch permutation by ``jax.random.permutation``
  against :func:`aero_jax.learner.permutation.permutation`, the hidden layer's forward and weight
  gradient by autodiff against :func:`aero_jax.learner.networks.dense` (and its bf16 twin
  :func:`~aero_jax.learner.networks.dense_bf16`), and the batched 64 x 64 x 64 dots of the
  update in their three layouts, in f32 and with bf16 operands, from which :func:`dot_floor_minutes` gives the
  study's wall time for those dots alone.
* :func:`update_op_profile`: on that device, XLA's profiler's time of every op of one update,
  summed by kind (:func:`op_kind`): which per-op cost a faster update would have to cut.
"""

from __future__ import annotations

import time

FLOP_64 = 2 * 64**3
"""Flops of one 64 x 64 x 64 matmul."""
BIG_DOTS_PER_MINIBATCH = 6
"""Per run and minibatch: forward, input gradient and weight gradient of the 64 x 64 layer of
the actor and of the critic."""


def _best(f, *args, reps: int = 5) -> float:
    """Best wall time [s] of ``f(*args)`` over ``reps`` calls after one warm-up call."""
    import jax

    jax.block_until_ready(f(*args))
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def component_times(n_runs: int, precision: str = "f32") -> dict:
    """Seconds per iteration of rollout, update and evaluation for ``n_runs`` sharded runs at
    the matmul ``precision`` (``PPOConfig.precision``; call after
    :func:`aero_jax.sweep.parallel.configure_host_devices`)."""
    import jax
    import numpy as np

    from aero_jax.learner import ppo
    from aero_jax.sweep import parallel
    from aero_jax.task import env

    config = ppo.PPOConfig.from_defaults(precision=precision)
    mesh = parallel.run_mesh()
    n = parallel.padded_size(n_runs, mesh)
    rs = parallel.run_sharding(mesh)
    params = parallel.shard_runs(
        env.stack([env.make_params(["baseline", "new_setting"][i % 2]) for i in range(n)]), mesh
    )
    keys = parallel.shard_runs(np.stack([np.asarray(jax.random.PRNGKey(i)) for i in range(n)]), mesh)
    st = jax.jit(jax.vmap(ppo.init_train_state, in_axes=(None, 0, 0)), out_shardings=rs)(config, params, keys)
    roll = jax.jit(jax.vmap(lambda p, e, s, o, k: ppo.collect_rollout(config, p, e, s, o, k)), out_shardings=rs)
    upd = jax.jit(jax.vmap(lambda p, o, r, lv, k: ppo.ppo_update(config, p, o, r, lv, k)), out_shardings=rs)
    ev = jax.jit(jax.vmap(ppo.evaluate_policy), out_shardings=rs)
    rollout, _, _, last_value = roll(st.params, params, st.env_state, st.obs, st.key)
    iterations_per_eval = config.eval_freq / config.n_steps
    return {
        "runs": n_runs,
        "precision": precision,
        "rollout_s": _best(roll, st.params, params, st.env_state, st.obs, st.key, reps=3),
        "update_s": _best(upd, st.params, st.opt_state, rollout, last_value, st.key, reps=3),
        "evaluation_s_per_iteration": _best(ev, st.params, params, reps=3) / iterations_per_eval,
    }


def kernel_times(n_runs: int = 38) -> dict:
    """Microbenchmarks of the update's kernels on one device (see the module docstring)."""
    import jax
    import jax.numpy as jnp

    from aero_jax.learner import networks, permutation

    key = jax.random.PRNGKey(0)
    keys = jax.random.split(key, n_runs)
    out = {"runs": n_runs}
    out["permutation_jax_ms"] = 1e3 * _best(jax.jit(jax.vmap(lambda k: jax.random.permutation(k, 2048))), keys)
    out["permutation_aero_jax_ms"] = 1e3 * _best(jax.jit(jax.vmap(lambda k: permutation.permutation(k, 2048))), keys)

    x = jax.random.normal(key, (n_runs, 64, 64))
    w = jax.random.normal(jax.random.fold_in(key, 1), (n_runs, 64, 64))
    b = jnp.zeros((n_runs, 64))
    reps = 100  # in a scan, so that dispatch does not count

    def scanned(step):
        def run(x, w, b):
            body = lambda c, _: (c + 1e-6 * step(x, w + c, b), None)  # noqa: E731
            return jax.lax.scan(body, jnp.zeros_like(w), None, length=reps)[0]

        return jax.jit(run)

    def weight_grad(layer):
        loss = lambda x, w, b: jnp.sum(jnp.tanh(layer(x, w, b)) ** 2)  # noqa: E731
        return jax.vmap(jax.grad(loss, argnums=1))

    plain = lambda x, w, b: x @ w + b  # noqa: E731
    out["hidden_layer_grad_autodiff_us"] = 1e6 * _best(scanned(weight_grad(plain)), x, w, b) / reps
    out["hidden_layer_grad_custom_vjp_us"] = 1e6 * _best(scanned(weight_grad(networks.dense)), x, w, b) / reps
    out["hidden_layer_grad_bf16_us"] = 1e6 * _best(scanned(weight_grad(networks.dense_bf16)), x, w, b) / reps
    layouts = {
        "forward x W": "rbi,rij->rbj",
        "input gradient g W^T": "rbj,rij->rbi",
        "weight gradient x^T g": "rbi,rbj->rij",
    }
    bf16 = lambda a: a.astype(jnp.bfloat16)  # noqa: E731  (cast inside the loop, as in the program)
    for name, spec in layouts.items():
        f = scanned(lambda x, w, b, spec=spec: jnp.einsum(spec, x, w))
        out[f"gflops {name}"] = n_runs * FLOP_64 / (_best(f, x, w, b) / reps) / 1e9
    for name, spec in layouts.items():
        f = scanned(lambda x, w, b, spec=spec: jnp.einsum(spec, bf16(x), bf16(w), preferred_element_type=jnp.float32))
        out[f"gflops {name}, bf16 operands"] = n_runs * FLOP_64 / (_best(f, x, w, b) / reps) / 1e9
    return out


def dot_floor_minutes(
    gflops_per_core: float, cores: int, runs: int = 150, iterations: int = 489, minibatches: int = 320
) -> float:
    """Wall time [min] of the study's 64 x 64 dots alone at ``gflops_per_core`` on every core."""
    flop = runs * iterations * minibatches * BIG_DOTS_PER_MINIBATCH * FLOP_64
    return flop / (gflops_per_core * 1e9 * cores) / 60.0


OP_KINDS = (
    "matmuls",
    "tanh (and the ops fused with it)",
    "other elementwise (Adam, loss, clipping)",
    "transposes and copies",
    "minibatch gathers and slices",
    "reductions",
    "sorts (the epoch permutation)",
)
"""The kinds :func:`op_kind` sorts an update's ops into, in the report's order."""

_CONTROL_OPCODES = frozenset({"while", "conditional", "call", "tuple", "get-tuple-element", "parameter", "constant"})
"""Opcodes whose profiled time holds other ops' (a loop's body) or is no work: not counted."""


def op_kind(name: str, opcode: str) -> str | None:
    """The :data:`OP_KINDS` entry of an XLA CPU op, from its HLO name and opcode (a fusion is
    named after the ops it fuses: ``add_tanh_fusion``; YNNPACK's dot fusions ``ynn_fusion``),
    or ``None`` for control flow, whose time is its body's."""
    if opcode in _CONTROL_OPCODES:
        return None
    n = name.lower()
    if opcode in ("dot", "convolution") or n.startswith("ynn_fusion") or n.startswith("dot"):
        return OP_KINDS[0]
    for needle, kind in (
        ("tanh", OP_KINDS[1]),
        ("sort", OP_KINDS[6]),
        ("gather", OP_KINDS[4]),
        ("slice", OP_KINDS[4]),
        ("transpose", OP_KINDS[3]),
        ("copy", OP_KINDS[3]),
        ("reduce", OP_KINDS[5]),
    ):
        if needle in n or needle in opcode:
            return kind
    return OP_KINDS[2]


def hlo_opcodes(hlo_text: str) -> dict[str, str]:
    """``{instruction name: opcode}`` of every instruction in a compiled module's text
    (``jax.jit(f).lower(...).compile().as_text()``)."""
    import re

    pattern = re.compile(r"^\s*(?:ROOT\s+)?%([\w.\-]+) = .*?\s([a-z][a-z0-9\-_]*)\(")
    return {m.group(1): m.group(2) for line in hlo_text.splitlines() if (m := pattern.match(line))}


def profile_by_kind(events, opcodes: dict[str, str]) -> dict[str, float]:
    """Milliseconds per :data:`OP_KINDS` entry of ``events`` (``(name, duration_ns)`` pairs);
    events that are not one of ``opcodes``' instructions (the runtime's own spans) or that
    :func:`op_kind` calls control flow are left out."""
    out = dict.fromkeys(OP_KINDS, 0.0)
    for name, duration_ns in events:
        if name in opcodes and (kind := op_kind(name, opcodes[name])) is not None:
            out[kind] += duration_ns / 1e6
    return out


def update_matmul_flop(obs_dim: int = 3, hidden=(64, 64), batch: int = 64) -> int:
    """Flops of one run's matmuls in one minibatch step: for the actor and the critic (each
    ``obs_dim -> hidden -> 1``), every layer's forward and weight gradient, and the input
    gradient of every layer but the first (the observations need none)."""
    widths = [obs_dim, *hidden, 1]
    layers = list(zip(widths[:-1], widths[1:]))
    macs = sum(2 * i * o for i, o in layers) + sum(i * o for i, o in layers[1:])
    return 2 * 2 * batch * macs  # two networks, two flops per multiply-add


def update_op_profile(n_runs: int, config=None) -> dict:
    """One PPO update (SB3's 10 epochs x 32 minibatches, or ``config``'s) of ``n_runs`` vmapped
    runs on this process's first device, traced by ``jax.profiler`` after a warm-up: milliseconds of op time per
    :data:`OP_KINDS` entry (``ms``; summed over the threads that ran ops, so the sum can exceed
    the wall time) and the traced call's wall time (``wall_ms``, with the profiler on)."""
    import tempfile
    from pathlib import Path

    import jax
    import jax.numpy as jnp

    from aero_jax.learner import ppo
    from aero_jax.task import env

    config = config or ppo.PPOConfig.from_defaults()
    params = env.stack([env.make_params(["baseline", "new_setting"][i % 2]) for i in range(n_runs)])
    keys = jnp.stack([jax.random.PRNGKey(i) for i in range(n_runs)])
    st = jax.jit(jax.vmap(ppo.init_train_state, in_axes=(None, 0, 0)))(config, params, keys)
    roll = jax.jit(jax.vmap(lambda p, e, s, o, k: ppo.collect_rollout(config, p, e, s, o, k)))
    rollout, _, _, last_value = roll(st.params, params, st.env_state, st.obs, st.key)
    args = (st.params, st.opt_state, rollout, last_value, st.key)
    upd = jax.jit(jax.vmap(lambda p, o, r, lv, k: ppo.ppo_update(config, p, o, r, lv, k)))
    compiled = upd.lower(*args).compile()
    opcodes = hlo_opcodes(compiled.as_text())
    jax.block_until_ready(compiled(*args))
    with tempfile.TemporaryDirectory() as trace_dir:
        jax.profiler.start_trace(trace_dir)
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        wall = time.perf_counter() - t0
        jax.profiler.stop_trace()
        (path,) = Path(trace_dir).rglob("*.xplane.pb")
        data = jax.profiler.ProfileData.from_file(str(path))
        events = [(e.name, e.duration_ns) for plane in data.planes for line in plane.lines for e in line.events]
    ms = profile_by_kind(events, opcodes)
    per_minibatch = update_matmul_flop(rollout.obs.shape[-1], config.hidden, config.batch_size)
    flop = n_runs * config.n_epochs * config.n_minibatches * per_minibatch
    matmul_s = ms[OP_KINDS[0]] / 1e3
    gflops = flop / matmul_s / 1e9 if matmul_s > 0 else float("nan")  # nan: no matmul was traced
    return {"runs": n_runs, "wall_ms": 1e3 * wall, "ms": ms, "matmul_gflops": gflops}
