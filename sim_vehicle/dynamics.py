"""Batched point-mass flight: a pure ``step`` plus the box that walls and altitude make.

Velocity setpoints are tracked with a bounded acceleration, as a multicopter's velocity
controller does; attitude and yaw are not modelled (body frame == ENU).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from swarm_common.arrays import FloatArray, points_array, row_norms


@dataclass(frozen=True, eq=False)
class PointMassState:
    """Positions and velocities of n point masses, ENU."""

    positions: FloatArray
    """(n, 3) metres."""
    velocities: FloatArray
    """(n, 3) m/s."""

    def __post_init__(self) -> None:
        if self.positions.ndim != 2 or self.positions.shape[1] != 3:
            raise ValueError(f"positions: expected shape (n, 3), got {self.positions.shape}")
        if self.velocities.shape != self.positions.shape:
            raise ValueError(
                f"velocities: expected shape {self.positions.shape}, got {self.velocities.shape}"
            )


def _limit_norm(vectors: FloatArray, limit: float) -> FloatArray:
    """Rows of (n, 3) ``vectors`` scaled down to at most ``limit`` in norm."""
    norms = row_norms(vectors)
    scale = np.minimum(1.0, limit / np.maximum(norms, 1e-12))
    limited: FloatArray = vectors * scale[:, None]
    return limited


def step(
    state: PointMassState,
    vel_setpoints: npt.ArrayLike,
    dt: float,
    max_accel: float,
    max_speed: float,
) -> PointMassState:
    """Advance ``dt`` seconds toward (n, 3) velocity setpoints.

    The velocity change is at most ``max_accel * dt`` in norm, the new speed at most
    ``max_speed``; positions then move with the new velocity (semi-implicit Euler).
    """
    setpoints = points_array(vel_setpoints, 3, "vel_setpoints")
    if setpoints.shape != state.velocities.shape:
        raise ValueError(
            f"vel_setpoints: expected shape {state.velocities.shape}, got {setpoints.shape}"
        )
    change = _limit_norm(setpoints - state.velocities, max_accel * dt)
    velocities = _limit_norm(state.velocities + change, max_speed)
    return PointMassState(state.positions + velocities * dt, velocities)


def clip_to_bounds(
    state: PointMassState, lower: npt.ArrayLike, upper: npt.ArrayLike
) -> PointMassState:
    """Positions clipped into [lower, upper] ((3,) or (n, 3)); velocity into a wall zeroed.

    The swarm uses it for the area walls (east/north) and the altitude band over the
    terrain (up).
    """
    low = np.asarray(lower, dtype=np.float64)
    high = np.asarray(upper, dtype=np.float64)
    pos, vel = state.positions, state.velocities
    below = pos < low
    above = pos > high
    if not (below.any() or above.any()):
        return state
    into_wall = (below & (vel < 0)) | (above & (vel > 0))
    return PointMassState(np.clip(pos, low, high), np.where(into_wall, 0.0, vel))
