"""One sweep's life in its output directory, shared by ``python -m aero_jax.sweep`` and the
search's batch programs (``python -m aero_jax.tune``): the leftovers of a killed write cleared,
the training (fresh, or continued from ``checkpoint/``), the outputs written, the finished
checkpoint pruned to its last step (kept, so that a lost output can be rewritten from it).

The state of a directory is read from the files the sweep itself writes: ``manifest.json``
(written last of the outputs: the sweep is finished) and ``checkpoint/latest.json`` (something
to continue from). With several processes every process calls :func:`train`; process 0 writes.
"""

from __future__ import annotations

from pathlib import Path

from aero_jax.learner import policy_files
from aero_jax.store import files
from aero_jax.store.checkpointer import Checkpointer
from aero_jax.sweep import outputs, parallel, runner


def is_finished(out: Path) -> bool:
    """Whether the sweep in ``out`` wrote its outputs (its manifest, the last of them)."""
    return (Path(out) / outputs.MANIFEST).is_file()


def has_checkpoint(out: Path) -> bool:
    """Whether ``out/checkpoint`` holds a step to continue from."""
    return (Path(out) / runner.CHECKPOINT_DIR / "latest.json").is_file()


def clear_stale(out: Path) -> list:
    """Remove the temporaries of a killed atomic write (files and the policies' staging
    directory) in ``out``; what was removed (for the caller to report)."""
    return files.remove_stale_temps(out, temp_dirs=(policy_files.STAGING_DIR,)) if Path(out).is_dir() else []


def checkpointed_chunks(out: Path) -> int:
    """The chunks the checkpoint in ``out`` records as trained (0 without one)."""
    meta = Checkpointer(Path(out) / runner.CHECKPOINT_DIR).latest() if has_checkpoint(out) else None
    return len(meta.get("chunk_wall_s", [])) if meta else 0


def train(
    sweep,
    out: Path,
    resume: bool,
    max_parallel: int | None = None,
    stop_after_chunks: int | None = None,
    fallback: bool = False,
    extra_rows: list | None = None,
    program: str = "per-device",
):
    """Train ``sweep`` into ``out`` (continuing from its checkpoint with ``resume``), write the
    outputs and prune the checkpoint to its final step; the :class:`runner.SweepResult`, or None
    when ``stop_after_chunks`` stopped it (the checkpoint intact). ``program``: the layout's
    (:func:`runner.plan`)."""
    result = runner.run_sweep(
        sweep,
        out,
        resume=resume,
        max_parallel=max_parallel,
        stop_after_chunks=stop_after_chunks,
        fallback=fallback,
        program=program,
    )
    if result is None:
        return None
    outputs.write_outputs(result, out, extra_rows or [])
    if parallel.is_main_process():  # the final checkpoint stays (one step): --resume rewrites a lost output
        Checkpointer(Path(out) / runner.CHECKPOINT_DIR).prune_to_latest()
    return result
