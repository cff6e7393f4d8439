"""Terrain: a smooth height field made of 2D Gaussian hills.

The paper's Fig. 3 map follows PythonRobotics' Gaussian grid map; here each hill is a 2D
Gaussian bump and the ground height is their sum, in metres above the origin's altitude.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.spatial.distance import cdist

from missions import schema
from swarm_common.arrays import FloatArray, frozen_array, points_array

Bounds = tuple[tuple[float, float], tuple[float, float]]
"""((east_min, east_max), (north_min, north_max)), metres, as ``Area.bounds`` gives it."""

_SCALE_GRID = 65
"""Grid points per axis on which Terrain.random finds the highest point to scale to."""


@dataclass(frozen=True, eq=False)
class Terrain:
    """Ground height = sum of 2D Gaussian hills, metres above the origin's altitude."""

    centres: FloatArray
    """(h, 2) east, north of each hill's top, metres."""
    sigmas: FloatArray
    """(h,) standard deviation of each hill, metres."""
    heights: FloatArray
    """(h,) height of each hill's top on its own, metres."""

    def __post_init__(self) -> None:
        centres = frozen_array(self.centres, (None, 2), "Terrain.centres")
        n_hills = centres.shape[0]
        sigmas = frozen_array(self.sigmas, (n_hills,), "Terrain.sigmas")
        heights = frozen_array(self.heights, (n_hills,), "Terrain.heights")
        if np.any(sigmas <= 0):
            raise ValueError("Terrain.sigmas: every hill needs a positive sigma")
        object.__setattr__(self, "centres", centres)
        object.__setattr__(self, "sigmas", sigmas)
        object.__setattr__(self, "heights", heights)

    @classmethod
    def flat(cls) -> Terrain:
        """Ground at height 0 everywhere."""
        return cls(np.zeros((0, 2)), np.zeros(0), np.zeros(0))

    @classmethod
    def random(cls, cfg: schema.Terrain, bounds: Bounds, rng: np.random.Generator) -> Terrain:
        """Hills with centres uniform in ``bounds`` and sigmas uniform in ``cfg.hill_sigma``.

        The heights are scaled so that the highest point of the summed field over the area
        (found on a 65 x 65 grid) is ``cfg.max_height``: overlapping hills never make the
        ground taller than that.
        """
        (e0, e1), (n0, n1) = bounds
        n_hills = cfg.n_hills
        centres = np.column_stack(
            [rng.uniform(e0, e1, n_hills), rng.uniform(n0, n1, n_hills)]
        ).reshape(n_hills, 2)
        sigmas = rng.uniform(cfg.hill_sigma[0], cfg.hill_sigma[1], n_hills)
        raw = rng.uniform(0.3, 1.0, n_hills)
        unscaled = cls(centres, sigmas, raw)
        if n_hills == 0 or cfg.max_height == 0:
            return cls(centres, sigmas, np.zeros(n_hills))
        east, north = np.meshgrid(
            np.linspace(e0, e1, _SCALE_GRID), np.linspace(n0, n1, _SCALE_GRID)
        )
        peak = float(unscaled.height(np.column_stack([east.ravel(), north.ravel()])).max())
        return cls(centres, sigmas, raw * (cfg.max_height / peak))

    def height(self, en: npt.ArrayLike) -> FloatArray:
        """Ground height under (m, 2) east/north points, metres: (m,)."""
        pts = points_array(en, 2, "en")
        if self.heights.shape[0] == 0:
            return np.zeros(pts.shape[0])
        bumps = np.exp(cdist(pts, self.centres, "sqeuclidean") * (-0.5 / self.sigmas**2))
        result: FloatArray = bumps @ self.heights
        return result
