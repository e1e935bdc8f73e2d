"""The data of a robustness map: its grid axes and its result arrays, shared by the map
(:mod:`.robustness_map`, which computes them) and its views (:mod:`.robustness_render`)."""

from __future__ import annotations

import inspect
import re
from dataclasses import dataclass
from functools import cache

import numpy as np


@cache
def _field_units() -> dict[str, str]:
    """``{plant field: unit}`` read from :class:`~aero_jax.task.plant.Aero2Params`'s field
    docstrings (each states its unit in brackets: "Motor dead band [V]: ..."), so that
    the map's axes carry the plant's own units; ``-`` for a dimensionless field."""
    from aero_jax.task.plant import Aero2Params

    source = inspect.getsource(Aero2Params)
    return dict(re.findall(r'^    (\w+): [^\n]*\n    """[^\[\n]*\[([^\]]+)\]', source, re.M))


@dataclass(frozen=True)
class Axis:
    """One grid axis: ``values [N]`` of ``field``, absolute or (``factor``) times the nominal."""

    field: str
    values: np.ndarray
    factor: bool

    @property
    def label(self) -> str:
        """The axis title: ``dead_zone (V)``, ``thrust_scale (-)``, ``Dp (x nominal)``."""
        if self.factor:
            return f"{self.field} (x nominal)"
        unit = _field_units().get(self.field)
        return f"{self.field} ({unit})" if unit else self.field


@dataclass
class MapResult:
    """The map of one study; arrays ``[A, S, N_1(, N_2)]`` over the grid, ``nominal_*`` ``[A, S]``."""

    arms: list[str]
    seeds: int
    axes: list[Axis]
    deviation: np.ndarray
    voltage: np.ndarray
    crashed: np.ndarray
    random_deviation: np.ndarray
    """Mean over the random profiles [deg]."""
    nominal_deviation: np.ndarray
    nominal_voltage: np.ndarray
    nominal_random_deviation: np.ndarray
    ranges: dict
    """``{arm: {field: [low, high]}}`` of the arms trained on randomised plants, in the grid's
    coordinates (multiples of the nominal on a factor axis)."""
    nominal_point: np.ndarray
    """``[A, K]``: each arm's nominal plant in the grid's coordinates (1 on a factor axis)."""
    wall_s: float
