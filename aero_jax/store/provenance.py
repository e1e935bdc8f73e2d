"""What a result records about where it was made: package versions, the machine, peak memory."""

from __future__ import annotations

import os
import platform
from importlib import metadata
from pathlib import Path

PACKAGES = ["jax", "jaxlib", "flax", "optax", "chex", "distrax", "numpy", "orbax-checkpoint", "matplotlib"]
"""The packages whose versions every result records (another XLA compiles another program)."""


def package_versions(extra: tuple[str, ...] = ()) -> dict:
    """``{"python": ..., package: version or None}`` for :data:`PACKAGES` and ``extra``."""
    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in [*PACKAGES, *extra]:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def cpu_model() -> str:
    """The CPU's model name from ``/proc/cpuinfo`` (``"unknown CPU"`` elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown CPU"


def machine() -> str:
    """One line naming the machine: CPU model, core count, OS and architecture."""
    return f"{cpu_model()}, {os.cpu_count()} cores, {platform.system()} {platform.machine()}"


def peak_rss_gib() -> float:
    """This process's peak resident memory [GiB] so far (Linux reports ``ru_maxrss`` in KiB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def record(extra_packages: tuple[str, ...] = ()) -> dict:
    """The provenance block a result's manifest carries: ``packages``, ``platform``, ``machine``,
    ``peak_rss_gib``."""
    return {
        "packages": package_versions(extra_packages),
        "platform": platform.platform(),
        "machine": machine(),
        "peak_rss_gib": round(peak_rss_gib(), 2),
    }
