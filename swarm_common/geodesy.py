"""The mission's local frame: ENU metres around a WGS-84 origin, and back.

One conversion for both sides of the link: the simulated autopilot reports its
GLOBAL_POSITION_INT through it, the payload's neighbour messages carry positions through
it, and the companion reads its own and its neighbours' positions back through it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pymap3d  # type: ignore[import-untyped]  # ships no type hints

from swarm_common.arrays import FloatArray, points_array

__all__ = ["GeodeticFrame"]


@dataclass(frozen=True)
class GeodeticFrame:
    """The mission's local frame: ENU metres on the tangent plane at a WGS-84 origin.

    Conversions are pymap3d's (``enu2geodetic`` / ``geodetic2enu``), the same the simulated
    autopilot uses for its GLOBAL_POSITION_INT, so neighbours and own position agree.
    """

    lat: float
    """Origin latitude, degrees."""
    lon: float
    """Origin longitude, degrees."""
    alt: float
    """Origin altitude above the WGS-84 ellipsoid, metres."""

    def __post_init__(self) -> None:
        for name, value, limit in (("lat", self.lat, 90.0), ("lon", self.lon, 180.0)):
            if not abs(value) <= limit:
                raise ValueError(f"GeodeticFrame.{name}: expected |{name}| <= {limit}")
        if not math.isfinite(self.alt):
            raise ValueError("GeodeticFrame.alt: must be finite")

    def to_geodetic(self, pos_enu: npt.ArrayLike) -> FloatArray:
        """(m, 3) ENU metres -> (m, 3) (lat deg, lon deg, alt m above the ellipsoid)."""
        enu = points_array(pos_enu, 3, "pos_enu")
        lat, lon, alt = pymap3d.enu2geodetic(
            enu[:, 0], enu[:, 1], enu[:, 2], self.lat, self.lon, self.alt
        )
        return np.column_stack([lat, lon, alt]).astype(np.float64)

    def to_enu(self, lla: npt.ArrayLike) -> FloatArray:
        """(m, 3) (lat deg, lon deg, alt m) -> (m, 3) ENU metres."""
        geo = points_array(lla, 3, "lla")
        e, n, u = pymap3d.geodetic2enu(
            geo[:, 0], geo[:, 1], geo[:, 2], self.lat, self.lon, self.alt
        )
        return np.column_stack([e, n, u]).astype(np.float64)
