"""The benchmark's constants: the study's shape, the XLA CPU levers it compares and the
groupings, shared by the measurement (:mod:`.bench`) and its report (:mod:`.bench_render`)."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

CHUNK = 5
STUDY_RUNS, STUDY_ITERATIONS = 150, 489
PRECISIONS = ("f32", "bf16")
OUT = Path("results") / "bench"  # under the current directory, like the sweep's outputs

CORES = os.cpu_count() or 1


@dataclasses.dataclass(frozen=True)
class Lever:
    """One XLA CPU setting of the 150-run program (:data:`LEVERS`)."""

    description: str
    """What the report's row says (and ``bench.json`` keys the measurement by)."""
    devices: int
    single_threaded_eigen: bool = True
    per_device: bool = True
    """One program per device (the sweep's), not XLA's partitioner splitting one program."""
    minibatch_unroll: int | None = None
    precision: str | None = None
    """None: the study's f32, so the scaling series' 150-run row can stand in for it."""
    xla_flags: str = ""


LEVERS = {
    "xla_default": Lever("1 device, multi-threaded Eigen (XLA's default)", 1, single_threaded_eigen=False),
    "one_device": Lever("1 device, single-threaded Eigen", 1),
    "device_per_core": Lever("one host device per core, single-threaded Eigen", CORES),
    "two_per_core_partitioner": Lever(
        "two host devices per core, single-threaded Eigen, XLA's partitioner splits the program",
        2 * CORES,
        per_device=False,
    ),
    "two_per_core": Lever("two host devices per core, single-threaded Eigen, per-device program", 2 * CORES),
    "three_per_core": Lever(
        "three host devices per core, single-threaded Eigen, per-device program (aero_jax's default for 150 at once)",
        3 * CORES,
    ),
    "four_per_core": Lever("four host devices per core, single-threaded Eigen, per-device program", 4 * CORES),
    "three_per_core_unroll2": Lever(
        "three host devices per core, the minibatch loop unrolled x2 (`PPOConfig.minibatch_unroll`)",
        3 * CORES,
        minibatch_unroll=2,
    ),
    "three_per_core_bf16": Lever(
        "three host devices per core, bf16 hidden-layer matmuls (`PPOConfig.precision`)", 3 * CORES, precision="bf16"
    ),
    "device_per_core_no_ynnpack": Lever(
        "one host device per core, YNNPACK off (Eigen dots)", CORES, xla_flags="--xla_cpu_experimental_ynn_fusion_type="
    ),
}
"""XLA CPU settings compared at 150 runs, by a short id (the report's order)."""

GROUPINGS = (150, 75, 50, 30, 25)
"""Runs at once compared for the study's 150 runs by ``--grouping`` (each divides 150)."""

LAYOUT_LEVERS = (
    "device_per_core",
    "two_per_core_partitioner",
    "two_per_core",
    "three_per_core",
    "four_per_core",
    "three_per_core_bf16",
)
"""The lever rows that are layouts ``--layout auto`` chooses among (:mod:`aero_jax.sweep.layout`)."""
