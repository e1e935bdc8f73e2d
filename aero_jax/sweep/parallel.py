"""Spreading independent runs over every device a user has, with JAX's own machinery.

The run axis (arms x seeds, flattened) is sharded over a 1-D ``jax.sharding.Mesh`` of all
devices -- local GPUs/TPUs, the CPU's forced host devices, or every process's devices after
``jax.distributed.initialize()`` -- with ``NamedSharding(mesh, P("runs"))``, and each
device runs the program for its own share with ``jax.shard_map`` (:func:`per_device`). Runs
never communicate: there are no collectives in the training program.

Several processes (hosts): :func:`distributed_setup` decides from the command line
(``--coordinator``, ``--num-processes``, ``--process-id``), a detected SLURM ``srun`` or Open MPI
``mpirun`` launch, or ``AERO_JAX_DISTRIBUTED``, and :func:`maybe_initialize_distributed` starts
``jax.distributed`` (gloo between CPU processes). Between chunks :func:`to_host` all-gathers
only what is spread over processes; :func:`barrier` and :func:`gather_codes` keep the
processes' host code in step.

On a CPU host, several single-threaded host devices per core train the runs faster than XLA's
one multi-threaded device (the measurements: ``results/reference/bench/README.md``,
"Measurements behind the defaults"); :func:`configure_host_devices` sets that up and must run
before JAX initialises its backends.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

HOST_DEVICES_PER_CORE = 3
"""The default number of XLA host devices per CPU core: the fastest count measured
(``results/reference/bench/README.md``)."""


def default_host_devices(n_runs: int | None = None, cores: int | None = None) -> int:
    """:data:`HOST_DEVICES_PER_CORE` per core, or, for ``n_runs`` runs trained at once, the
    count up to that which trains them soonest without padding runs that cost time.

    Every device gets ``ceil(n_runs / d)`` runs (padding runs fill the rest), and ``d`` devices
    share the cores, so the wall time goes as ``ceil(n_runs / d) * max(d, cores)``. Among the
    counts with the least of that, the least padding, then the most devices (smaller shares
    were faster). 150 runs on 2 cores: 6 (25 each); 10 runs: 5; 1 run: 1, not 6 devices of
    which 5 train copies. The count changes the numbers at most at float level
    (``tests/test_parallel.py``; the measurements: ``results/reference/bench/README.md``).
    """
    cores = cores or os.cpu_count() or 1
    most = HOST_DEVICES_PER_CORE * cores
    if n_runs is None:
        return most

    def rank(d):
        per_device = -(-n_runs // d)
        return per_device * max(d, cores), per_device * d - n_runs, -d

    return min(range(1, most + 1), key=rank)


RUNS_PER_HOST_DEVICE = 25
"""On a CPU host, the most runs one host device trains at once by default: the largest share
measured to cost no more per run than smaller ones (``results/reference/bench/README.md``)."""


RUN_BYTES = 3 * 2**20
"""Memory one run adds to a training process at SB3's shapes (``n_steps`` 2,048) [bytes]: the
benchmark's peak resident memory grows by 2.0 MiB per run from 1 to 600 runs at once
(``results/reference/bench_scale/README.md``), planned with half as much again. Scaled by
``n_steps``."""
BASE_BYTES = 2**30
"""A training process before its runs (0.84-0.87 GiB measured), rounded up [bytes]."""
MEMORY_SHARE = 0.5
"""The share of the machine's memory (an accelerator's, on one) a sweep plans its runs into."""


def run_bytes(n_steps: int) -> int:
    """:data:`RUN_BYTES` for rollouts of ``n_steps`` steps (the rollout buffers scale with it)."""
    return int(RUN_BYTES * max(n_steps / 2048, 1 / 16))


def memory_runs_cap(memory_bytes: int | None, per_run: int, devices: int = 1, accelerator: bool = False) -> int | None:
    """How many runs fit at once in ``memory_bytes`` (a host's physical memory, or one
    accelerator's, of which there are ``devices``), or None when the size is unknown:
    ``(MEMORY_SHARE memory - BASE_BYTES) / per_run`` on a host, ``MEMORY_SHARE memory /
    per_run`` per accelerator. A fixed property of the machine (not its free memory), so a
    resume plans the same groups."""
    if not memory_bytes:
        return None
    if accelerator:
        return max(1, int(MEMORY_SHARE * memory_bytes // per_run)) * devices
    return max(1, int((MEMORY_SHARE * memory_bytes - BASE_BYTES) // per_run))


def machine_memory_bytes(accelerator: bool = False) -> int | None:
    """Physical memory of this host, or (``accelerator``) of its first device
    (``memory_stats()["bytes_limit"]``); None where the platform does not say."""
    if accelerator:
        import jax

        try:
            return int((jax.local_devices()[0].memory_stats() or {}).get("bytes_limit", 0)) or None
        except Exception:  # noqa: BLE001 - a backend without memory_stats
            return None
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def default_runs_at_once(
    n_runs: int, cores: int | None = None, processes: int = 1, accelerator: bool = False, memory_cap: int | None = None
) -> int:
    """How many of ``n_runs`` runs a sweep trains at once when ``--max-parallel`` is not given.

    On accelerators, all of them (one program, the largest batch). On CPU hosts at most
    :data:`RUNS_PER_HOST_DEVICE` per host device (:data:`HOST_DEVICES_PER_CORE` per core, on
    every process). Either way at most ``memory_cap`` (:func:`memory_runs_cap`), and in as few
    equal groups as that allows: the study's 150 runs on 2 cores train at once (6 devices of
    25), 300 as 2 groups of 150. A rule of the machine's shape, not a timing, so that a rerun
    groups (and sums) the same way: the grouping changes the numbers at float level
    (``results/reference/bench/README.md``).
    """
    if accelerator:
        cap = n_runs
    else:
        cores = cores or os.cpu_count() or 1
        cap = RUNS_PER_HOST_DEVICE * HOST_DEVICES_PER_CORE * cores * processes
    if memory_cap is not None:
        cap = max(1, min(cap, memory_cap))
    groups = -(-n_runs // cap)
    return -(-n_runs // groups)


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


DISTRIBUTED_ENV = "AERO_JAX_DISTRIBUTED"
"""``1``: ask ``jax.distributed`` to detect the cluster (or read ``JAX_COORDINATOR_ADDRESS``)
even where :func:`detected_cluster` sees none; ``0``: never start several processes."""


class DistributedError(ValueError):
    """Bad or inconsistent multi-process settings, or ``jax.distributed`` failed to start; one line."""


@dataclass(frozen=True)
class DistributedSetup:
    """How this process joins a run of several: the arguments of ``jax.distributed.initialize``.

    ``None`` fields are left to JAX's own cluster detection (SLURM, Open MPI, ...). ``how``
    says in words where the settings came from (for messages).
    """

    coordinator: str | None
    num_processes: int | None
    process_id: int | None
    how: str

    def initialize_kwargs(self) -> dict:
        kwargs = {
            "coordinator_address": self.coordinator,
            "num_processes": self.num_processes,
            "process_id": self.process_id,
        }
        return {k: v for k, v in kwargs.items() if v is not None}


def detected_cluster(env=None) -> tuple[str, int] | None:
    """``(name, processes)`` of a multi-process launch JAX's cluster detection will recognise, or None.

    The variables are the ones ``jax._src.clusters`` reads: SLURM's ``srun`` step (``SLURM_JOB_ID``,
    ``SLURM_STEP_NODELIST``, ``SLURM_NTASKS``, ``SLURM_PROCID``, ``SLURM_LOCALID``; an ``sbatch``
    script outside ``srun`` has no ``SLURM_STEP_NODELIST``) and Open MPI's ``mpirun``
    (``OMPI_MCA_orte_hnp_uri``, ``OMPI_COMM_WORLD_SIZE``). A launch of one process is not
    reported: a single process needs no coordinator.
    """
    env = os.environ if env is None else env
    slurm = ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_NTASKS", "SLURM_PROCID", "SLURM_LOCALID")
    candidates = []
    if all(k in env for k in slurm):
        candidates.append(("SLURM", env["SLURM_NTASKS"]))
    if "OMPI_MCA_orte_hnp_uri" in env and "OMPI_COMM_WORLD_SIZE" in env:
        candidates.append(("Open MPI", env["OMPI_COMM_WORLD_SIZE"]))
    for name, count in candidates:
        try:
            n = int(count)
        except ValueError:
            raise DistributedError(f"{name} launch: the process count {count!r} is not an integer") from None
        if n > 1:
            return name, n
    return None


def _check_coordinator(text: str) -> str:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise DistributedError(
            f"--coordinator {text!r}: give HOST:PORT (e.g. 10.0.0.1:1234), the address "
            f"of process 0 and a free port from 1 to 65535"
        )
    return text


def distributed_setup(
    coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None, env=None
) -> DistributedSetup | None:
    """How to start ``jax.distributed`` for this process, or None for a single process.

    In order: the flags ``--coordinator HOST:PORT --num-processes N --process-id I`` (all three,
    or, on a detected cluster, any of them to override what JAX detects);
    ``AERO_JAX_DISTRIBUTED=0`` (a single process whatever the environment); a detected SLURM or
    Open MPI launch of several processes; ``AERO_JAX_DISTRIBUTED=1`` (JAX's detection, or
    ``JAX_COORDINATOR_ADDRESS`` with ``--num-processes``/``--process-id``). Raises
    :class:`DistributedError` (one line) for settings that cannot work.
    """
    env = os.environ if env is None else env
    flag = env.get(DISTRIBUTED_ENV, "")
    if flag not in ("", "0", "1"):
        raise DistributedError(
            f"{DISTRIBUTED_ENV}={flag!r}: use 1 to run as one of several processes, 0 to run alone, or leave it unset"
        )
    if coordinator is not None:
        _check_coordinator(coordinator)
    if num_processes is not None and num_processes < 1:
        raise DistributedError(f"--num-processes {num_processes}: must be >= 1")
    if process_id is not None and process_id < 0:
        raise DistributedError(f"--process-id {process_id}: must be >= 0")
    if num_processes is not None and process_id is not None and process_id >= num_processes:
        raise DistributedError(
            f"--process-id {process_id}: out of range for --num-processes {num_processes} "
            f"(ids are 0 to {num_processes - 1})"
        )
    flags = {"--coordinator": coordinator, "--num-processes": num_processes, "--process-id": process_id}
    given = [k for k, v in flags.items() if v is not None]
    if flag == "0":
        if given:
            raise DistributedError(
                f"{DISTRIBUTED_ENV}=0 asks for a single process, but {', '.join(given)} "
                f"asks for several: drop one or the other"
            )
        return None
    if len(given) == 3:
        if num_processes == 1:
            return None  # one process of one: nothing to coordinate
        return DistributedSetup(coordinator, num_processes, process_id, "the command line")
    cluster = detected_cluster(env)
    missing = [k for k, v in flags.items() if v is None]
    if cluster is not None:
        return DistributedSetup(
            coordinator, num_processes, process_id, f"a {cluster[0]} launch of {cluster[1]} processes"
        )
    if flag == "1":
        if env.get("JAX_COORDINATOR_ADDRESS") and num_processes is not None and process_id is not None:
            return DistributedSetup(None, num_processes, process_id, "JAX_COORDINATOR_ADDRESS")
        return DistributedSetup(
            coordinator, num_processes, process_id, f"{DISTRIBUTED_ENV}=1 (JAX's cluster detection)"
        )
    if given:
        raise DistributedError(
            f"{', '.join(given)} without {', '.join(missing)}: outside SLURM or Open MPI, "
            f"give all of --coordinator HOST:PORT --num-processes N --process-id I"
        )
    return None


def expected_process_count(setup: DistributedSetup | None, env=None) -> int:
    """The number of processes ``setup`` will start (1 without it), where known before JAX starts."""
    if setup is None:
        return 1
    if setup.num_processes is not None:
        return setup.num_processes
    cluster = detected_cluster(env)
    return cluster[1] if cluster else 1


HEARTBEAT_TIMEOUT_S = 100
"""JAX's default: a process silent this long [s] counts as dead, and JAX then terminates the others."""


def maybe_initialize_distributed(
    setup: DistributedSetup | None = None, timeout_s: int = 300, heartbeat_timeout_s: int = HEARTBEAT_TIMEOUT_S
) -> None:
    """``jax.distributed.initialize`` as ``setup`` says (default: :func:`distributed_setup` of the
    environment); nothing for a single process. Call before the first JAX computation.

    Failures become one-line :class:`DistributedError` (no coordinator found, a process that
    did not join within ``timeout_s`` seconds, ...). On the CPU the processes' devices talk over
    gloo (``jax_cpu_collectives_implementation``, JAX's default).

    How a dead process is noticed: a device collective (gloo) fails as soon as its peer's
    sockets close, but orbax's checkpoint barriers go through JAX's coordination service, which
    only learns of a death when ``heartbeat_timeout_s`` passes without a heartbeat; JAX then
    terminates every other process itself (a fatal log, SIGABRT). Shorter detects a death
    during a save sooner; too short declares a busy host dead.
    """
    import jax

    if setup is None:
        setup = distributed_setup()
    if setup is None:
        return
    try:
        jax.distributed.initialize(
            **setup.initialize_kwargs(), initialization_timeout=timeout_s, heartbeat_timeout_seconds=heartbeat_timeout_s
        )
    except (ValueError, TypeError, RuntimeError) as err:  # XlaRuntimeError is a RuntimeError
        cause = (str(err).strip().splitlines() or [type(err).__name__])[0][:300].rstrip(".")
        hint = ""
        if "coordinator_address" in cause or "must be defined" in cause:
            hint = (
                "; no SLURM or Open MPI launch was detected: give --coordinator HOST:PORT "
                "--num-processes N --process-id I (or JAX_COORDINATOR_ADDRESS)"
            )
        raise DistributedError(f"jax.distributed.initialize (settings from {setup.how}) failed: {cause}{hint}") from err


def run_mesh():
    """A 1-D mesh named ``runs`` over all (global) devices."""
    import jax
    from jax.sharding import Mesh

    return Mesh(np.asarray(jax.devices()), ("runs",))


def run_sharding(mesh):
    """Leading (run) axis split over the mesh."""
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P

    return NamedSharding(mesh, P("runs"))


def replicated_sharding(mesh):
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P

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


class PeerLost(RuntimeError):
    """A collective between processes failed: a peer died, stopped or lost its connection.

    jaxlib raises such a failure as ``JaxRuntimeError`` (a RuntimeError) or, from a gloo
    all-gather whose peer reset its socket, as ``ValueError: UNKNOWN: Gloo AllGather failed ...
    Connection reset by peer``; both become this one type, which the CLI reports in one line
    (the ValueError escaped it as a traceback and a SIGABRT, issue 27)."""


def _collective(what: str, fn, *args, **kwargs):
    """``fn(*args, **kwargs)``, a collective over processes; its failure is :class:`PeerLost`."""
    try:
        return fn(*args, **kwargs)
    except (RuntimeError, ValueError) as err:
        cause = (str(err).strip().splitlines() or [type(err).__name__])[0][:300]
        raise PeerLost(f"{what} between the processes failed ({type(err).__name__}: {cause})") from err


def to_host(tree):
    """A pytree of (possibly multi-process sharded) arrays as numpy, the same on every process.

    Only leaves that span several processes (not fully addressable: the run-sharded state and
    metrics) are all-gathered; arrays this process holds in full (numpy, or the output of a
    ``jit`` of host inputs, which every process computes for itself) are converted as they
    are. Gathering those too would stack every process's copy (4 runs would become 8 rows).
    """
    import jax

    leaves, treedef = jax.tree.flatten(tree)
    spread = [i for i, x in enumerate(leaves) if isinstance(x, jax.Array) and not x.is_fully_addressable]
    out = [np.asarray(x) if i not in spread else None for i, x in enumerate(leaves)]
    if spread:
        from jax.experimental import multihost_utils

        gathered = _collective(
            "gathering the runs' results", multihost_utils.process_allgather, [leaves[i] for i in spread], tiled=True
        )
        for i, x in zip(spread, gathered):
            out[i] = np.asarray(x)
    return jax.tree.unflatten(treedef, out)


def process_count() -> int:
    import jax

    return jax.process_count()


def process_index() -> int:
    import jax

    return jax.process_index()


def is_main_process() -> bool:
    """Process 0: the one that holds the output lock, commits checkpoints and writes the outputs."""
    import jax

    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Wait until every process reached the barrier ``name`` (a no-op for a single process).

    Each name must be used once per run, by every process, in the same order.
    """
    import jax

    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        _collective(f"the barrier {name!r}", multihost_utils.sync_global_devices, name)


def gather_codes(code: int) -> list[int]:
    """Every process's ``code`` (process 0 first): how processes agree to go on or stop together.

    A single process gets ``[code]`` without any communication.
    """
    import jax

    if jax.process_count() == 1:
        return [int(code)]
    from jax.experimental import multihost_utils

    codes = _collective("agreeing on how to go on", multihost_utils.process_allgather, np.int32(code))
    return [int(c) for c in np.asarray(codes).reshape(-1)]
