"""Spreading independent runs over every device a user has, with JAX's own machinery.

The run axis (arms x seeds, flattened) is sharded over a 1-D ``jax.sharding.Mesh`` of all
devices -- local GPUs/TPUs, the CPU's forced host devices, or every process's devices after
``jax.distributed.initialize()`` -- with ``NamedSharding(mesh, P("runs"))``, and each
device runs the program for its own share with ``jax.shard_map`` (:func:`per_device`). Runs
never communicate: there are no collectives.

On a CPU host, XLA's batched dots of the small per-run matrices (64 x 64) spend more on
thread-pool hand-offs than on arithmetic, so single-threaded host devices are faster, and
several per core faster still: each device's share of the runs then keeps its working set
(weights, Adam moments, minibatch activations) closer to the core's L2 cache, while more
devices add per-op overhead. ``bench.md`` has the measured ratios against XLA's default at
150 runs on 2 cores: two, three and four per core are within noise of each other, three was
the fastest in one of two benchmarks.
:func:`configure_host_devices` sets that up and must run before JAX initialises its backends.
"""

from __future__ import annotations

import os

import numpy as np


HOST_DEVICES_PER_CORE = 3
"""The default number of XLA host devices per CPU core (measured, see the module docstring)."""


def default_host_devices(n_runs: int | None = None, cores: int | None = None) -> int:
    """:data:`HOST_DEVICES_PER_CORE` per core, or, for ``n_runs`` runs trained at once, the
    count up to that which trains them soonest without padding runs that cost time.

    Every device gets ``ceil(n_runs / d)`` runs (padding runs fill the rest), and ``d`` devices
    share the cores, so the wall time goes as ``ceil(n_runs / d) * max(d, cores)``. Among the
    counts with the least of that, the least padding, then the most devices (smaller shares
    were faster, ``bench.md``). 150 runs on 2 cores: 6 (25 each); 10 runs: 5; 1 run: 1, not 6
    devices of which 5 train copies. The count changes the numbers at most at float level
    (``tests/test_parallel.py``; bit for bit the same for the study on 4 and 6 devices and
    for the sensitivity sweep on 4 and 5).
    """
    cores = cores or os.cpu_count() or 1
    most = HOST_DEVICES_PER_CORE * cores
    if n_runs is None:
        return most

    def rank(d):
        per_device = -(-n_runs // d)
        return per_device * max(d, cores), per_device * d - n_runs, -d

    return min(range(1, most + 1), key=rank)


def configure_host_devices(n: int | None = None, single_threaded_eigen: bool = True) -> None:
    """Ask XLA for ``n`` CPU devices (default: :func:`default_host_devices`) unless the user set
    ``XLA_FLAGS`` device counts already. Call before the first JAX computation."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" in flags:
        return
    n = n or default_host_devices()
    extra = [f"--xla_force_host_platform_device_count={n}"]
    if single_threaded_eigen and "xla_cpu_multi_thread_eigen" not in flags:
        extra.append("--xla_cpu_multi_thread_eigen=false")
    os.environ["XLA_FLAGS"] = " ".join([flags, *extra]).strip()


def distributed_requested() -> bool:
    """Whether this process is one of several (``AERO_JAX_DISTRIBUTED=1``)."""
    return os.environ.get("AERO_JAX_DISTRIBUTED") == "1"


def maybe_initialize_distributed() -> None:
    """``jax.distributed.initialize()`` when launched as one of several processes.

    Triggered by ``AERO_JAX_DISTRIBUTED=1`` (or the coordinator variables that
    ``jax.distributed`` reads itself, e.g. on SLURM or Cloud TPU); a single process skips it.
    """
    import jax

    if distributed_requested():
        jax.distributed.initialize()


def run_mesh():
    """A 1-D mesh named ``runs`` over all (global) devices."""
    import jax
    from jax.sharding import Mesh

    return Mesh(np.asarray(jax.devices()), ("runs",))


def run_sharding(mesh):
    """Leading (run) axis split over the mesh."""
    from jax.sharding import NamedSharding, PartitionSpec as P

    return NamedSharding(mesh, P("runs"))


def replicated_sharding(mesh):
    from jax.sharding import NamedSharding, PartitionSpec as P

    return NamedSharding(mesh, P())


def per_device(fn, mesh, run_axis_args: tuple[bool, ...]):
    """``fn`` (already vmapped over runs) run by each device on its own shard of the runs.

    ``jax.shard_map`` over the ``runs`` axis: argument ``i`` is split along its leading axis
    where ``run_axis_args[i]``, replicated otherwise; every output is split. Runs never
    communicate, so this computes what XLA's SPMD partitioner makes of ``fn`` under plain
    ``jit`` shardings, but the per-device program is explicit: nothing is left for the
    partitioner to decide (as fast within noise, ``bench.md``'s lever table), and a custom
    call inside ``fn`` stays per device instead of having its operands gathered onto every
    device.
    """
    import jax
    from jax.sharding import PartitionSpec as P

    in_specs = tuple(P("runs") if split else P() for split in run_axis_args)
    # check_vma=False: the replicated iteration index enters the scan carries of per-device
    # state, which shard_map's varying-axis type check rejects; nothing is reduced over
    # devices, so there is nothing for it to protect.
    return jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=P("runs"), check_vma=False)


def padded_size(n_runs: int, mesh) -> int:
    """``n_runs`` rounded up to a multiple of the mesh size (padding runs are dropped later)."""
    d = mesh.devices.size
    return -(-n_runs // d) * d


def shard_runs(tree, mesh):
    """Place a pytree whose leaves all have the run axis first, split over the mesh.

    Works across processes: every process holds the same host copy (the inputs are
    deterministic functions of the sweep file) and contributes its addressable shards.
    """
    import jax

    sharding = run_sharding(mesh)

    def place(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

    return jax.tree.map(place, tree)


def replicate(tree, mesh):
    """Place a pytree fully replicated on every device of the mesh."""
    import jax

    sharding = replicated_sharding(mesh)
    return jax.tree.map(lambda x: jax.make_array_from_callback(
        np.shape(x), sharding, lambda idx: np.asarray(x)[idx]), tree)


def to_host(tree):
    """Gather a (possibly multi-process) sharded pytree to numpy on every process."""
    import jax

    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))
    return jax.tree.map(np.asarray, tree)


def is_main_process() -> bool:
    import jax

    return jax.process_index() == 0
