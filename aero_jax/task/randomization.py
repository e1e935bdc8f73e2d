"""Domain randomisation: each episode's plant drawn from declared ranges.

An environment may carry :class:`PlantRanges`: for some fields of
:class:`~aero_jax.task.plant.Aero2Params` (``thrust_scale``, ``dead_zone``, ``Dp``, ``Dm``,
...) a uniform or log-uniform range. At every reset :func:`draw` maps the episode's uniforms to
a plant, a pure function of arrays, so it runs inside the compiled training program and
``vmap``s over runs like every other knob. The ranges are data: an arm without ranges carries
:meth:`PlantRanges.none` when it shares a program with arms that have them, and its draw is its
nominal plant exactly (a ``where`` on ``on``).

Declared in a sweep arm (``[arms.NAME.randomize]``) or given to ``env.make_params(randomize=)``
as ``{field: {low, high, log = false, factor = false}}``: ``factor = true`` reads ``low`` and
``high`` as multiples of the arm's nominal value; ``log = true`` draws log-uniformly. Both ends
are checked against the field's declared valid range before anything compiles.
:func:`ranges_from_identification` builds such a table from an identification's uncertainty
(``python -m aero_jax.identify``: value +- k standard deviations).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from aero_jax.config import ConfigError, check_keys, check_value, is_number, read_toml
from aero_jax.task.plant import Aero2Params

RANDOMIZABLE = tuple(
    f.name for f in dataclasses.fields(Aero2Params) if f.metadata.get("pytree_node", True) and f.name != "dt"
)
"""Plant fields a range may be declared for: every traced constant but the sample time ``dt``
(the controller's, not the unit's). ``substeps`` is static (it sets the loop length)."""
N_RANDOM = len(RANDOMIZABLE)
"""Uniforms per reset that a randomised environment draws (one per randomisable field)."""
_RANGE_KEYS = {"low": object, "high": object, "log": object, "factor": object}  # types checked below


@struct.dataclass
class PlantRanges:
    """Per-field ranges over :data:`RANDOMIZABLE`, each array ``[N_RANDOM]`` (leading batch axes
    under ``vmap``). ``low`` and ``high`` are absolute, in the field's own unit."""

    on: jax.Array
    """Whether the field is drawn [bool]; else it keeps the nominal value."""
    low: jax.Array
    """Lower end [field unit], float32."""
    high: jax.Array
    """Upper end [field unit], float32 (``low == high`` where ``on`` is False)."""
    log: jax.Array
    """Log-uniform between ``low`` and ``high`` (both > 0) rather than uniform [bool]."""

    @classmethod
    def none(cls) -> "PlantRanges":
        """No field drawn: an arm without ranges in a program with randomised arms."""
        zeros = np.zeros((N_RANDOM,), np.float32)
        off = np.zeros((N_RANDOM,), bool)
        return cls(on=jnp.asarray(off), low=jnp.asarray(zeros), high=jnp.asarray(zeros), log=jnp.asarray(off))

    def table(self) -> dict:
        """The drawn fields as ``{field: {low, high, log}}`` (host floats), for records."""
        on, low, high, log = (np.asarray(x) for x in (self.on, self.low, self.high, self.log))
        return {
            name: {"low": float(low[i]), "high": float(high[i]), "log": bool(log[i])}
            for i, name in enumerate(RANDOMIZABLE)
            if on[i]
        }


def draw(ranges: PlantRanges, nominal: Aero2Params, u: jax.Array) -> Aero2Params:
    """The plant of one episode: ``nominal`` with each drawn field replaced by its value at the
    uniforms ``u [N_RANDOM]`` in [0, 1) (uniform: ``low + u (high - low)``; log-uniform:
    ``low (high / low)^u``). Fields that are not drawn keep their nominal value bit for bit."""
    lin = ranges.low + u * (ranges.high - ranges.low)
    # The log branch is computed for every field (a where, not a branch): guard its logs.
    lo = jnp.log(jnp.where(ranges.log, ranges.low, 1.0))
    hi = jnp.log(jnp.where(ranges.log, ranges.high, 1.0))
    value = jnp.where(ranges.log, jnp.exp(lo + u * (hi - lo)), lin)
    drawn: dict[str, Any] = {
        name: jnp.where(ranges.on[i], value[i], jnp.asarray(getattr(nominal, name), jnp.float32))
        for i, name in enumerate(RANDOMIZABLE)
    }
    return dataclasses.replace(nominal, **drawn)


def resolve(table, nominal: Aero2Params, where: str) -> PlantRanges:
    """Check a ranges table (``{field: {low, high, log, factor}}``) against the fields' valid
    ranges and return the absolute :class:`PlantRanges`. Raises :class:`ConfigError` naming
    ``where``, the field and the valid choices."""
    if not isinstance(table, dict) or not table:
        raise ConfigError(
            f"{where}: must be a non-empty table {{FIELD = {{low, high}}}}; fields: {', '.join(RANDOMIZABLE)}"
        )
    on = np.zeros((N_RANDOM,), bool)
    low = np.zeros((N_RANDOM,), np.float32)
    high = np.zeros((N_RANDOM,), np.float32)
    log = np.zeros((N_RANDOM,), bool)
    for name, spec in table.items():
        w = f"{where}.{name}"
        if name not in RANDOMIZABLE:
            raise ConfigError(f"{where}: {name!r} cannot be randomised; valid fields: {', '.join(RANDOMIZABLE)}")
        if not isinstance(spec, dict):
            raise ConfigError(f"{w}: must be a table {{low = .., high = .. [, log = true] [, factor = true]}}")
        check_keys(w, spec, _RANGE_KEYS)
        for key in ("low", "high"):
            if key not in spec:
                raise ConfigError(f"{w}: missing key {key!r} (a range needs low and high)")
            if not is_number(spec[key]) or not math.isfinite(float(spec[key])):
                raise ConfigError(f"{w}.{key} = {spec[key]!r} must be a finite number")
        for key in ("log", "factor"):
            if not isinstance(spec.get(key, False), bool):
                raise ConfigError(f"{w}.{key} = {spec[key]!r} must be true or false")
        lo, hi = float(spec["low"]), float(spec["high"])
        if spec.get("factor", False):
            base = float(getattr(nominal, name))
            if base == 0.0:
                raise ConfigError(
                    f"{w}: factor = true scales the nominal {name} = 0 to 0; give low and "
                    f"high in the field's unit instead"
                )
            lo, hi = sorted((lo * base, hi * base))
        if lo > hi:
            raise ConfigError(f"{w}: low = {lo!r} is above high = {hi!r}")
        for key, value in (("low", lo), ("high", hi)):
            check_value(Aero2Params, name, value, f"{w}.{key}")
        if spec.get("log", False) and lo <= 0.0:
            raise ConfigError(f"{w}: a log-uniform range needs low > 0, got {lo!r}")
        i = RANDOMIZABLE.index(name)
        on[i], low[i], high[i], log[i] = True, lo, hi, bool(spec.get("log", False))
    return PlantRanges(on=jnp.asarray(on), low=jnp.asarray(low), high=jnp.asarray(high), log=jnp.asarray(log))


def ranges_from_identification(path, k, where: str = "--randomize-from") -> dict:
    """A ranges table from an identification's plant file: for every fitted field with a
    standard deviation (``[identification.std]``), ``[plant] value +- k std`` (absolute,
    uniform). ``k`` is declared by the caller (no default: it is the whole question). Ranges
    that leave a field's valid range are refused by :func:`resolve`, not clipped."""
    if not is_number(k) or not math.isfinite(float(k)) or float(k) <= 0.0:
        raise ConfigError(f"{where}: k = {k!r} must be a finite number > 0 (standard deviations)")
    if Path(path).is_dir():  # read_toml would call it "no such file"
        raise ConfigError(
            f"--randomize-from {path}: a directory; "
            f"give the identification's plant file (python -m aero_jax.identify writes "
            f"identified_plant.toml)"
        )
    raw = read_toml(Path(path))
    plant = raw.get("plant")
    std = raw.get("identification", {}).get("std") if isinstance(raw.get("identification"), dict) else None
    if not isinstance(plant, dict) or not isinstance(std, dict) or not std:
        raise ConfigError(
            f"{path}: needs a [plant] table and an [identification.std] table (the output of "
            f"python -m aero_jax.identify)"
        )
    table = {}
    for name, sd in std.items():
        if name not in plant:
            raise ConfigError(f"{path}: [identification.std] {name} has no value in [plant]")
        if not is_number(sd) or not math.isfinite(float(sd)) or float(sd) < 0.0:
            raise ConfigError(f"{path}: [identification.std] {name} = {sd!r} must be a finite number >= 0")
        if name not in RANDOMIZABLE:
            raise ConfigError(
                f"{path}: [identification.std] {name} cannot be randomised; valid fields: {', '.join(RANDOMIZABLE)}"
            )
        value = float(plant[name])
        table[name] = {"low": value - float(k) * float(sd), "high": value + float(k) * float(sd)}
        # A range off the field's valid range is this file's (and K's), not the sweep file's: named here.
        for end, v in (("low", table[name]["low"]), ("high", table[name]["high"])):
            check_value(
                Aero2Params,
                name,
                v,
                f"{path}: [plant] {name} = {value:g} "
                f"{'-' if end == 'low' else '+'} {float(k):g} x [identification.std] "
                f"{float(sd):g} (--randomize-k {float(k):g})",
            )
    return table
