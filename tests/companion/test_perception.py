"""Algorithms 1 and 2 and the on-board arrival test on hand-made cases."""

import numpy as np
import pytest

from companion.core.actions import DIRECTIONS, N_ACTIONS, STAY, best_direction, velocity_setpoints
from companion.core.perception import (
    PerceptionConfig,
    build_state,
    gas_state,
    object_state,
    onboard_arrived,
    reward,
    sensed_gradient,
)
from missions.schema import Sensors
from swarm_common.sensors import sensor_offsets

OFFSETS = sensor_offsets(Sensors())  # edges12, the default: 12 sensors + 4 = 16 values


class R:
    """Hand-made raw readings."""

    def __init__(self, gas, clearance, offset):
        self.gas = np.asarray(gas, float)
        self.nearest_clearance = np.asarray(clearance, float)
        self.nearest_offset = np.asarray(offset, float)


def linear_gas(direction, base=1.0, slope=0.1, offsets=OFFSETS):
    return base + slope * offsets @ np.asarray(direction, float)


def test_actions_are_stay_and_26_unit_directions():
    assert N_ACTIONS == 27 and not DIRECTIONS[STAY].any()
    np.testing.assert_allclose(np.linalg.norm(DIRECTIONS[1:], axis=1), 1.0)
    assert len({tuple(np.round(d, 6)) for d in DIRECTIONS}) == 27
    sp = velocity_setpoints(np.array([STAY, 1]), 2.0)
    assert np.linalg.norm(sp[1]) == pytest.approx(2.0) and not sp[0].any()
    with pytest.raises(ValueError):
        velocity_setpoints(np.array([27]), 1.0)


def test_gas_state_is_algorithm_1_lines_2_to_13():
    s = gas_state(np.array([[1.0, 2.0, 3.0, 6.0]]))
    # mean 3: deviations -2, -1, 0, 3; max |dev| 3
    np.testing.assert_allclose(s, [[-2 / 3, -1 / 3, 0.0, 1.0]])
    assert not gas_state(np.array([[5.0, 5.0, 5.0]])).any()  # no direction sensed


def test_object_state_flags_collision_and_gives_unit_vector():
    s = object_state(np.array([0.3, 4.0]), np.array([[0, 2.0, 0], [3.0, 0, 4.0]]), 0.5)
    np.testing.assert_allclose(s, [[-1, 0, 1, 0], [1, 0.6, 0, 0.8]])


def test_paper_state_has_16_values_extended_18():
    cfg = PerceptionConfig(sensor_offsets=OFFSETS)
    r = R([linear_gas([1, 0, 0])], [5.0], [[1.0, 0, 0]])
    assert cfg.state_size == 16 and build_state(r, cfg).shape == (1, 16)
    ext = PerceptionConfig(sensor_offsets=OFFSETS, state="extended", ranging_range=10.0)
    s = build_state(r, ext)
    assert s.shape == (1, 18) and s.dtype == np.float32
    assert s[0, 16] == pytest.approx(0.5)  # proximity: clearance 5 of range 10
    far = build_state(R([linear_gas([1, 0, 0])], [np.inf], [[0, 0, 0]]), ext)
    assert far[0, 16] == 0.0


@pytest.mark.parametrize("layout", ["edges12", "faces6", "corners8"])
def test_sensed_gradient_recovers_direction_for_any_layout(layout):
    offsets = sensor_offsets(Sensors(layout=layout))
    cfg = PerceptionConfig(sensor_offsets=offsets)
    d = np.array([0.3, -0.5, 0.2])
    g = sensed_gradient(linear_gas(d, offsets=offsets)[None], cfg)
    np.testing.assert_allclose(g[0], d / np.linalg.norm(d), atol=1e-9)


def test_reward_is_inner_product_with_clip_and_special_cases():
    cfg = PerceptionConfig(sensor_offsets=OFFSETS, reward_clip=0.1)
    gas = np.repeat(linear_gas([1, 0, 0])[None], 5, axis=0)  # gradient points east
    east = best_direction(np.array([[1.0, 0, 0]]))[0]
    west = best_direction(np.array([[-1.0, 0, 0]]))[0]
    north = best_direction(np.array([[0, 1.0, 0]]))[0]
    actions = np.array([east, west, north, STAY, STAY])
    arrived = np.array([False, False, False, False, True])
    r = reward(actions, gas, np.zeros(5, bool), arrived, cfg)
    np.testing.assert_allclose(r, [1.0, -1.0, 0.1, -0.1, 1.0])  # north: 0 pushed to +clip
    collided = reward(actions, gas, np.ones(5, bool), arrived, cfg)
    np.testing.assert_allclose(collided, -2.0)


def test_onboard_arrival_test_uses_mean_reading():
    cfg = PerceptionConfig(sensor_offsets=OFFSETS, arrival_concentration=0.8)
    gas = np.vstack([np.full(12, 0.85), np.full(12, 0.5)])
    np.testing.assert_array_equal(onboard_arrived(gas, cfg), [True, False])


def test_degenerate_sensor_layout_is_rejected():
    with pytest.raises(ValueError, match="3 dimensions"):
        PerceptionConfig(sensor_offsets=np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0]]))
