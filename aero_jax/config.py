"""The configuration layer: the packaged TOML data, the one error type, declared value ranges.

* The presets (``configs/presets.toml``) and the sweeps (``sweeps/*.toml``) live at the top of
  the repository and ship inside the package (``aero_jax/_data/``, symlinks in the checkout,
  copies in a wheel); they are read with :mod:`importlib.resources`, so an installed wheel
  works from any directory. ``AERO_JAX_CONFIGS`` / ``AERO_JAX_SWEEPS`` point elsewhere.
* :class:`ConfigError`: every bad input is reported with one message format: where (file or
  argument), key, value, and the valid range or choices.
* :func:`knob`: a dataclass field with its valid :class:`Range` declared beside it; the
  validation of every plant, formulation and PPO field reads it from there.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import os
import sys
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """A configuration value is wrong: the message names where, the key and the valid choices."""


# --------------------------------------------------------------------------------------
# Packaged data
# --------------------------------------------------------------------------------------


def _data_dir(kind: str, env_var: str):
    override = os.environ.get(env_var)
    if override:
        return Path(override)
    _refuse_namespace_package()
    return resources.files("aero_jax") / "_data" / kind


def _refuse_namespace_package(package=None) -> None:
    """Raise a ``ConfigError`` that says what happened when ``aero_jax`` was imported as a
    namespace package: a directory named ``aero_jax`` without ``__init__.py`` earlier on
    ``sys.path`` (the clone's root, when a command runs from the clone's parent directory) shadows
    the installed package, and its ``_data/`` does not exist (the package's data would be reported
    as "no such file")."""
    package = sys.modules.get("aero_jax") if package is None else package
    if package is None or getattr(package, "__file__", None) is not None:
        return
    where = ", ".join(str(p) for p in getattr(package, "__path__", [])) or "?"
    raise ConfigError(
        f"aero_jax was imported as a namespace package from {where} (a directory named aero_jax "
        f"without __init__.py, found before the installed package; usually the clone's root, when "
        f"a command runs from the directory above the clone); run it from inside the clone or "
        f"from any other directory"
    )


def config_dir():
    """The presets' directory (a :class:`~importlib.resources.abc.Traversable`)."""
    return _data_dir("configs", "AERO_JAX_CONFIGS")


def sweep_dir():
    """The sweeps' directory (a :class:`~importlib.resources.abc.Traversable`)."""
    return _data_dir("sweeps", "AERO_JAX_SWEEPS")


def read_toml(path) -> dict:
    """Parse a TOML file (a path or a packaged resource); errors become a ``ConfigError``
    naming the file."""
    if not path.is_file():
        raise ConfigError(f"{path}: no such file")
    try:
        return tomllib.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: not UTF-8 text ({err.reason} at byte {err.start})") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: invalid TOML: {err}") from None
    except OSError as err:
        raise ConfigError(f"{path}: cannot read: {err.strerror or err}") from None


@functools.cache
def load_presets() -> dict[str, dict]:
    """``{preset name: {field: value}}`` from ``configs/presets.toml``."""
    return read_toml(config_dir() / "presets.toml")


def resolve_named_toml(name_or_path: str, directory, kind: str) -> Path:
    """A path to a ``.toml`` file, or the name of one in ``directory`` (``ablations``); a
    :class:`ConfigError` naming the valid names otherwise. ``kind``: "sweep", "search", ..."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise ConfigError(f"{p}: no such {kind} file")
        return p
    candidate = Path(str(directory)) / f"{name_or_path}.toml"
    if not candidate.is_file():
        names = sorted(q.name[:-5] for q in Path(str(directory)).iterdir() if q.name.endswith(".toml"))
        raise ConfigError(
            f"unknown {kind} {name_or_path!r}; valid {kind}s: {', '.join(names)} (or a path to a .toml file)"
        )
    return candidate


def read_plant_file(path) -> dict:
    """The ``[plant]`` table of a plant-override file (``--plant FILE.toml``; what
    ``python -m aero_jax.identify`` writes): ``{Aero2Params field: value}``. Other tables
    (``[identification]``, notes) are metadata and ignored here; the fields are validated
    where they are applied."""
    path = Path(path)
    raw = read_toml(path)
    table = raw.get("plant")
    if not isinstance(table, dict) or not table:
        raise ConfigError(f"{path}: a plant file needs a non-empty [plant] table of Aero2Params fields")
    return dict(table)


# --------------------------------------------------------------------------------------
# Declared ranges
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Range:
    """The valid values of a numeric field: ``lo``/``hi`` with open or closed ends."""

    lo: float = -math.inf
    hi: float = math.inf
    lo_closed: bool = True
    hi_closed: bool = True
    integer: bool = False

    def __str__(self) -> str:
        fmt = (lambda v: f"{v:d}" if math.isfinite(v) else f"{v:g}") if self.integer else (lambda v: f"{v:g}")
        lo, hi = (int(v) if self.integer and math.isfinite(v) else v for v in (self.lo, self.hi))
        return f"{'[' if self.lo_closed else '('}{fmt(lo)}, {fmt(hi)}{']' if self.hi_closed else ')'}"

    def contains(self, v: float) -> bool:
        above = v >= self.lo if self.lo_closed else v > self.lo
        below = v <= self.hi if self.hi_closed else v < self.hi
        return above and below


def knob(default, lo=-math.inf, hi=math.inf, *, lo_closed=True, hi_closed=True, integer=False, static=False, **kwargs):
    """A dataclass field (flax ``struct`` compatible) whose valid range is declared with it.

    ``static=True`` makes it a pytree aux field (a shape or loop length: changing it recompiles).
    """
    metadata = {"range": Range(lo, hi, lo_closed, hi_closed, integer), "pytree_node": not static}
    return dataclasses.field(default=default, metadata=metadata, **kwargs)


def is_number(value: Any) -> bool:
    """A real number (Python or numpy scalar), not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, __import__("numpy").bool_))


def check_value(cls, name: str, value: Any, where: str) -> Any:
    """Validate ``value`` for field ``name`` of the dataclass ``cls`` against its declared
    :class:`Range` (and type); return it as a Python ``int``/``float``/``bool``."""
    field = {f.name: f for f in dataclasses.fields(cls)}[name]
    rng = field.metadata.get("range")
    default = field.default
    if isinstance(default, bool):
        if not isinstance(value, (bool, __import__("numpy").bool_)):
            raise ConfigError(f"{where}: {name} = {value!r} must be true or false")
        return bool(value)
    if rng is None:
        return value
    if not is_number(value):
        kind = "an integer" if rng.integer else "a number"
        raise ConfigError(f"{where}: {name} = {value!r} must be {kind} in {rng}")
    if rng.integer:
        if not math.isfinite(float(value)) or float(value) != int(value):
            raise ConfigError(f"{where}: {name} = {value!r} must be an integer in {rng}")
        value = int(value)
    else:
        value = float(value)
        if math.isnan(value):
            raise ConfigError(f"{where}: {name} = nan is not a number; valid range {rng}")
    if not rng.contains(value):
        raise ConfigError(f"{where}: {name} = {value!r} is outside its valid range {rng}")
    return value


# --------------------------------------------------------------------------------------
# Wording (of the messages every layer prints)
# --------------------------------------------------------------------------------------


def count(n: int, noun: str, plural: str | None = None) -> str:
    """``n`` and ``noun`` in the number ``n`` asks for (``plural`` for irregular ones, default
    ``noun + "s"``), with thousands separators: ``count(1, "seed")`` is ``"1 seed"``,
    ``count(6144, "step")`` is ``"6,144 steps"``."""
    return f"{n:,} {noun if n == 1 else (plural or noun + 's')}"


def hms(seconds: float) -> str:
    """A duration as ``H:MM:SS`` (rounded to the second; ``"?"`` when not finite): the progress
    lines' elapsed time and ETA, of the sweep, the robustness map and the device's training."""
    if not math.isfinite(seconds):
        return "?"
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


# --------------------------------------------------------------------------------------
# Tables: the one key/type check, and the one TOML value writer
# --------------------------------------------------------------------------------------


def check_keys(where: str, table: dict, schema: dict) -> None:
    """Every key of ``table`` in ``schema`` (``{key: type or tuple of types}``; a bool is never
    an int) and of its type: the one check of a file's table (sweep, search, randomisation).
    :class:`ConfigError` naming ``where``, the key and the valid keys or the type."""
    for key, value in table.items():
        if key not in schema:
            raise ConfigError(f"{where}: unknown key {key!r}; valid keys: {', '.join(sorted(schema))}")
        want = schema[key]
        if want is object:
            continue
        wants = want if isinstance(want, tuple) else (want,)
        if not isinstance(value, wants) or (isinstance(value, bool) and bool not in wants):
            kinds = " or ".join(t.__name__ for t in wants)
            raise ConfigError(f"{where}: key {key!r} must be of type {kinds}, got {type(value).__name__} {value!r}")


def toml_key(key: str) -> str:
    """A TOML key: bare when it may be (``[A-Za-z0-9_-]+``), else a quoted string."""
    import json
    import re

    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key)


def toml_value(v) -> str:
    """A value as TOML text that ``tomllib`` reads back to the same value: bools, ints, floats
    (``repr``: exact; ``nan``, ``inf``, ``-inf`` as TOML spells them), strings, lists and
    tuples (arrays), dicts (inline tables), numpy scalars and arrays. The one writer of TOML
    values (sweep files, search files, plant files)."""
    import json

    if type(v).__module__ == "numpy" and hasattr(v, "tolist"):  # numpy scalars (np.float64 is a float) and arrays
        return toml_value(v.tolist())
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # JSON's escapes are TOML's basic-string escapes
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{toml_key(str(k))} = {toml_value(x)}" for k, x in v.items()) + " }" if v else "{}"
    raise TypeError(f"no TOML for {type(v).__name__} {v!r}")
