"""The package's layers: each imports only what sits below it, and the environment loads no
heavy tool (checked on the source, and in a fresh interpreter)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "aero_jax"

# Layer -> the aero_jax subpackages it may import (besides itself). Lower layers first.
# The I/O floor (store) imports nothing of aero_jax; the study (sweep) and the device side
# (hardware, identify) stand side by side above the learner, neither importing the other's layer.
ALLOWED = {
    "store": set(),
    "task": {"config", "store"},
    "learner": {"config", "store", "task"},
    "sweep": {"config", "store", "task", "learner"},
    "tools": {"config", "store", "task", "learner", "sweep", "gym", "gymnax", "tools"},  # the adapters: SB3 and rejax runs
    "hardware": {"config", "store", "task", "learner"},
    "identify": {"config", "store", "task", "learner", "hardware"},
    "export": {"config", "store", "task", "learner"},  # a sweep's policies to ONNX, C, npz
    "tune": {"config", "store", "task", "learner", "sweep"},  # the hyperparameter search over sweeps
}


def _imports(path: Path) -> set[str]:
    """The aero_jax subpackages/modules a file imports (first component after ``aero_jax.``)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "aero_jax":
            parts = node.module.split(".")
            if len(parts) > 1:
                found.add(parts[1])
            else:
                found.update(a.name for a in node.names)
        elif isinstance(node, ast.Import):
            for a in node.names:
                parts = a.name.split(".")
                if parts[0] == "aero_jax" and len(parts) > 1:
                    found.add(parts[1])
    return found


@pytest.mark.parametrize("layer", sorted(ALLOWED))
def test_each_layer_imports_only_what_sits_below_it(layer):
    bad = {}
    for path in sorted((PACKAGE / layer).rglob("*.py")):
        extra = _imports(path) - ALLOWED[layer] - {layer}
        if extra:
            bad[str(path.relative_to(PACKAGE))] = sorted(extra)
    assert not bad, f"imports from layers above: {bad}"


def test_the_sweep_does_not_import_tools():
    assert not any("tools" in _imports(p) for p in (PACKAGE / "sweep").rglob("*.py"))


def test_the_device_side_imports_nothing_of_the_study():
    for layer in ("hardware", "identify"):
        assert not any("sweep" in _imports(p) for p in (PACKAGE / layer).rglob("*.py")), layer


def test_every_subpackage_has_a_layer():
    subpackages = {p.parent.name for p in PACKAGE.glob("*/__init__.py")}
    assert subpackages == set(ALLOWED), subpackages ^ set(ALLOWED)


def test_importing_the_environment_loads_neither_orbax_nor_matplotlib():
    code = ("import sys; from aero_jax import env; env.make_params('baseline'); "
            "heavy = sorted(m for m in sys.modules if m.split('.')[0] in ('orbax', 'matplotlib', 'gymnasium')); "
            "print(','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == ""


def test_packaged_data_is_what_the_top_level_holds():
    # The symlinks in aero_jax/_data point at the sources of truth, configs/ and sweeps/.
    from aero_jax import config

    top = PACKAGE.parent
    for kind in ("configs", "sweeps"):
        shipped = {p.name: p.read_bytes() for p in (config.config_dir() if kind == "configs" else config.sweep_dir()).iterdir()
                   if p.name.endswith(".toml")}
        source = {p.name: p.read_bytes() for p in (top / kind).glob("*.toml")}
        assert shipped == source and shipped
