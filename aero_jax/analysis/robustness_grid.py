"""The data of a robustness map: its grid axes and its result arrays, shared by the map
(:mod:`.robustness_map`, which computes them) and its views (:mod:`.robustness_render`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Axis:
    """One grid axis: ``values [N]`` of ``field``, absolute or (``factor``) times the nominal."""

    field: str
    values: np.ndarray
    factor: bool

    @property
    def label(self) -> str:
        return f"{self.field} (x nominal)" if self.factor else self.field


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
