"""Point-mass dynamics: acceleration and speed limits, integration, walls."""

from __future__ import annotations

import numpy as np
import pytest

from sim_vehicle.dynamics import PointMassState, clip_to_bounds, step


def at_rest(n: int) -> PointMassState:
    return PointMassState(np.zeros((n, 3)), np.zeros((n, 3)))


def test_velocity_change_is_limited_by_max_accel() -> None:
    setpoints = np.array([[10.0, 0.0, 0.0], [3.0, -4.0, 0.0], [0.1, 0.0, 0.0]])

    after = step(at_rest(3), setpoints, dt=0.1, max_accel=3.0, max_speed=50.0)

    speeds = np.linalg.norm(after.velocities, axis=1)
    np.testing.assert_allclose(speeds, [0.3, 0.3, 0.1])
    np.testing.assert_allclose(after.velocities[1], [0.18, -0.24, 0.0])  # along the setpoint


def test_speed_never_exceeds_max_speed() -> None:
    state = at_rest(2)
    setpoints = np.array([[100.0, 0.0, 0.0], [30.0, 30.0, 30.0]])
    top = 0.0

    for _ in range(200):
        state = step(state, setpoints, dt=0.1, max_accel=3.0, max_speed=5.0)
        top = max(top, float(np.linalg.norm(state.velocities, axis=1).max()))

    assert top == pytest.approx(5.0)


def test_a_constant_setpoint_is_reached_and_held() -> None:
    state = PointMassState(np.zeros((1, 3)), np.array([[0.0, -2.0, 0.0]]))
    setpoint = np.array([[2.0, 0.0, 1.0]])

    for _ in range(20):  # |Δv| = 3 m/s needs 1 s at 3 m/s²
        state = step(state, setpoint, dt=0.1, max_accel=3.0, max_speed=5.0)

    np.testing.assert_allclose(state.velocities, setpoint)


def test_positions_move_with_the_new_velocity() -> None:
    state = PointMassState(np.array([[1.0, 2.0, 3.0]]), np.array([[1.0, 0.0, 0.0]]))

    after = step(state, np.array([[1.0, 0.0, 0.0]]), dt=0.5, max_accel=3.0, max_speed=5.0)

    np.testing.assert_allclose(after.positions, [[1.5, 2.0, 3.0]])


def test_step_checks_the_setpoint_shape() -> None:
    with pytest.raises(ValueError, match="vel_setpoints"):
        step(at_rest(2), np.zeros((3, 3)), dt=0.1, max_accel=3.0, max_speed=5.0)


def test_walls_clip_positions_and_zero_only_the_velocity_into_them() -> None:
    state = PointMassState(
        np.array([[11.0, 0.0, 5.0], [0.0, -12.0, 5.0], [11.0, 0.0, 5.0], [0.0, 0.0, 5.0]]),
        np.array([[2.0, 1.0, 0.5], [1.0, -3.0, 0.0], [-1.0, 0.0, 0.0], [4.0, 4.0, 4.0]]),
    )

    clipped = clip_to_bounds(state, [-10.0, -10.0, 0.0], [10.0, 10.0, 20.0])

    np.testing.assert_allclose(clipped.positions[:, :2], [[10, 0], [0, -10], [10, 0], [0, 0]])
    np.testing.assert_allclose(
        clipped.velocities,
        [[0.0, 1.0, 0.5], [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [4.0, 4.0, 4.0]],
    )


def test_bounds_may_differ_per_agent() -> None:
    state = PointMassState(np.array([[0.0, 0.0, 3.0], [0.0, 0.0, 3.0]]), np.full((2, 3), -1.0))
    lower = np.array([[-5.0, -5.0, 4.0], [-5.0, -5.0, 1.0]])
    upper = np.array([[5.0, 5.0, 30.0], [5.0, 5.0, 30.0]])

    clipped = clip_to_bounds(state, lower, upper)

    np.testing.assert_allclose(clipped.positions[:, 2], [4.0, 3.0])
    np.testing.assert_allclose(clipped.velocities[:, 2], [0.0, -1.0])
