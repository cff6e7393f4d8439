"""MAVLink's NED frames and the world's ENU frame: vectors from one to the other.

MAVLink speaks NED (LOCAL_POSITION_NED, SET_POSITION_TARGET_LOCAL_NED, relative to the
vehicle's home, which is its EKF origin); the world is ENU around the mission's geodetic
origin.
"""

from __future__ import annotations

import numpy as np

from swarm_common.arrays import FloatArray

__all__ = ["enu_to_ned", "ned_to_enu"]


def ned_to_enu(vec_ned: FloatArray) -> FloatArray:
    """(3,) north-east-down to east-north-up."""
    return np.array([vec_ned[1], vec_ned[0], -vec_ned[2]], dtype=np.float64)


def enu_to_ned(vec_enu: FloatArray) -> tuple[float, float, float]:
    """(3,) east-north-up to north-east-down, as plain floats for a message."""
    return float(vec_enu[1]), float(vec_enu[0]), float(-vec_enu[2])
