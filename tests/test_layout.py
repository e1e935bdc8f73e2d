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
    "sweep": {"config", "stats", "store", "task", "learner"},
    "analysis": {"config", "stats", "store", "task", "learner", "sweep"},  # the readers of a finished study
    # tools may import everything (the study, the adapters, the device side's eval): nothing imports them.
    "tools": {
        "config",
        "stats",
        "store",
        "task",
        "learner",
        "sweep",
        "analysis",
        "hardware",
        "identify",
        "export",
        "tune",
        "gym",
        "gymnax",
        "tools",
    },  # the adapters: SB3 and rejax runs
    "hardware": {"config", "store", "task", "learner"},
    "identify": {"config", "store", "task", "learner", "hardware"},
    "export": {"config", "store", "task", "learner"},  # a sweep's policies to ONNX, C, npz
    "tune": {"config", "stats", "store", "task", "learner", "sweep"},  # the hyperparameter search over sweeps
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


# The top-level modules and their floors: config and the public env at the bottom, the adapters
# on the task only.
MODULE_ALLOWED = {
    "config": set(),
    "stats": set(),  # intervals and tests over seeds: numpy and scipy only
    "env": {"task"},
    "gym": {"config", "task"},
    "gymnax": {"config", "task"},
}


@pytest.mark.parametrize("module", sorted(MODULE_ALLOWED))
def test_each_top_level_module_keeps_its_floor(module):
    extra = _imports(PACKAGE / f"{module}.py") - MODULE_ALLOWED[module]
    assert not extra, f"{module}.py imports {sorted(extra)}"


def _module_graph() -> dict[str, set[str]]:
    """``{module: modules of aero_jax it imports}`` over the package's source, imports inside
    functions included (dotted names, ``aero_jax.`` dropped; a package is its ``__init__``)."""
    names = {}
    for path in PACKAGE.rglob("*.py"):
        rel = path.relative_to(PACKAGE).with_suffix("")
        parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
        names[path] = ".".join(parts)
    known = set(names.values())
    graph = {}
    for path, name in names.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        out = set()
        for node in ast.walk(ast.parse(path.read_text())):
            targets = []
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".") if package else []
                    base = base[: len(base) - node.level + 1]
                    mod = ".".join(base + ([node.module] if node.module else []))
                elif node.module and node.module.split(".")[0] == "aero_jax":
                    mod = node.module.partition(".")[2]
                else:
                    continue
                # ``from P import m`` of a module m needs P.m (P's __init__ runs first anyway,
                # as for any import below P); ``from P import name`` needs P itself.
                subs = [f"{mod}.{a.name}" if mod else a.name for a in node.names]
                targets = subs if all(t in known for t in subs) else subs + [mod]
            elif isinstance(node, ast.Import):
                targets = [a.name.partition(".")[2] for a in node.names if a.name.split(".")[0] == "aero_jax"]
            for t in targets:
                if t in known and t != name:
                    out.add(t)
        graph[name] = out
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every strongly connected component of more than one module (Tarjan)."""
    index, low, stack, on, found, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_no_import_circles_between_modules():
    # Imports inside functions count: a circle hidden in a function is still a circle.
    # A package's __init__ naming its own modules is not an edge back (packages here import
    # nothing in their __init__ but the public re-exports, which sit below them).
    assert _cycles(_module_graph()) == []


def test_the_circle_check_finds_a_circle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_the_sweep_does_not_import_tools():
    assert not any("tools" in _imports(p) for p in (PACKAGE / "sweep").rglob("*.py"))


def test_the_device_side_imports_nothing_of_the_study():
    for layer in ("hardware", "identify"):
        assert not any("sweep" in _imports(p) for p in (PACKAGE / layer).rglob("*.py")), layer


def test_every_subpackage_has_a_layer():
    subpackages = {p.parent.name for p in PACKAGE.glob("*/__init__.py")}
    assert subpackages == set(ALLOWED), subpackages ^ set(ALLOWED)


def test_importing_the_environment_loads_neither_orbax_nor_matplotlib():
    code = (
        "import sys; from aero_jax import env; env.make_params('baseline'); "
        "heavy = sorted(m for m in sys.modules if m.split('.')[0] in ('orbax', 'matplotlib', 'gymnasium')); "
        "print(','.join(heavy))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == ""


def test_packaged_data_is_what_the_top_level_holds():
    # The symlinks in aero_jax/_data point at the sources of truth, configs/ and sweeps/.
    from aero_jax import config

    top = PACKAGE.parent
    for kind in ("configs", "sweeps"):
        shipped = {
            p.name: p.read_bytes()
            for p in (config.config_dir() if kind == "configs" else config.sweep_dir()).iterdir()
            if p.name.endswith(".toml")
        }
        source = {p.name: p.read_bytes() for p in (top / kind).glob("*.toml")}
        assert shipped == source and shipped


MOVED = ("agreement", "compare", "paper", "peek", "rerender", "upgrade", "robustness_map", "robustness_render")


@pytest.mark.parametrize("name", MOVED)
def test_the_readers_old_paths_still_import(name):
    # One release of shims: aero_jax.sweep.NAME is aero_jax.analysis.NAME, with a warning.
    import importlib

    new = importlib.import_module(f"aero_jax.analysis.{name}")
    sys.modules.pop(f"aero_jax.sweep.{name}", None)
    with pytest.warns(DeprecationWarning, match=f"aero_jax.analysis.{name}"):
        old = importlib.import_module(f"aero_jax.sweep.{name}")
    assert old is new


def test_python_m_on_an_old_path_runs_the_new_command():
    runs = [
        subprocess.run(
            [sys.executable, "-m", f"aero_jax.{pkg}.paper", "--help"], capture_output=True, text=True, timeout=120
        )
        for pkg in ("sweep", "analysis")
    ]
    assert [r.returncode for r in runs] == [0, 0] and runs[0].stdout == runs[1].stdout
    assert "LABEL=TABLE.csv" in runs[1].stdout
