"""Gas sensors: layouts on the body, true readings, noise level and reproducibility."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from missions.schema import Sensors
from swarm_common.plume import GaussianPlume, IsotropicPlume
from swarm_common.sensors import GasSensors, body_spread, noise_std, sensor_offsets

SOURCE = np.array([0.0, 0.0, 10.0])


def isotropic(strength: float = 1.0) -> IsotropicPlume:
    return IsotropicPlume(SOURCE[None, :], np.array([strength]), length_scale=15.0)


def test_edges12_is_the_twelve_cube_edge_directions_at_body_radius() -> None:
    offsets = sensor_offsets(Sensors(layout="edges12", body_radius=0.7))

    expected = {
        d
        for d in itertools.product((-1, 0, 1), repeat=3)
        if sum(abs(c) for c in d) == 2  # exactly one zero component
    }
    assert offsets.shape == (12, 3)
    np.testing.assert_allclose(np.linalg.norm(offsets, axis=1), 0.7)
    got = {tuple(int(c) for c in np.rint(row / 0.7 * np.sqrt(2))) for row in offsets}
    assert got == expected


@pytest.mark.parametrize(("layout", "count"), [("faces6", 6), ("corners8", 8)])
def test_other_layouts_are_unit_directions_at_body_radius(layout: str, count: int) -> None:
    offsets = sensor_offsets(Sensors(layout=layout, body_radius=0.5))  # type: ignore[arg-type]

    assert offsets.shape == (count, 3)
    np.testing.assert_allclose(np.linalg.norm(offsets, axis=1), 0.5)
    np.testing.assert_allclose(offsets.sum(axis=0), 0.0, atol=1e-12)  # symmetric body
    assert len({tuple(np.round(r, 9)) for r in offsets}) == count


def test_custom_layout_is_taken_as_given() -> None:
    given = ((0.1, 0.0, 0.0), (0.0, 0.2, 0.0), (0.0, 0.0, 0.3), (-0.4, -0.4, 0.0))

    offsets = sensor_offsets(Sensors(layout="custom", offsets=given))

    np.testing.assert_array_equal(offsets, np.array(given))


def test_without_noise_readings_equal_the_true_concentration() -> None:
    offsets = sensor_offsets(Sensors())
    sensors = GasSensors(offsets, noise_std=0.0)
    positions = np.array([[10.0, 0.0, 12.0], [-5.0, 20.0, 8.0]])
    plume = isotropic()

    gas = sensors.read(plume, positions, np.random.default_rng(0))

    truth = np.array([plume.concentration(p + offsets) for p in positions])
    assert gas.shape == (2, 12)
    np.testing.assert_array_equal(gas, truth)


def test_noise_has_the_requested_std_and_zero_mean() -> None:
    offsets = sensor_offsets(Sensors())
    sensors = GasSensors(offsets, noise_std=0.05)
    positions = np.tile([[10.0, 0.0, 12.0]], (2000, 1))
    plume = isotropic()

    residual = sensors.read(plume, positions, np.random.default_rng(1)) - plume.concentration(
        positions[:1] + offsets
    )

    assert residual.std() == pytest.approx(0.05, rel=0.03)
    assert abs(residual.mean()) < 0.05 * 4 / np.sqrt(residual.size)


def test_same_seed_same_readings() -> None:
    sensors = GasSensors(sensor_offsets(Sensors()), noise_std=0.1)
    positions = np.array([[10.0, 0.0, 12.0], [0.0, 5.0, 9.0]])

    a = sensors.read(isotropic(), positions, np.random.default_rng(5))
    b = sensors.read(isotropic(), positions, np.random.default_rng(5))
    c = sensors.read(isotropic(), positions, np.random.default_rng(6))

    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_read_checks_the_positions_shape() -> None:
    sensors = GasSensors(sensor_offsets(Sensors()), noise_std=0.0)

    with pytest.raises(ValueError, match="positions"):
        sensors.read(isotropic(), np.zeros((2, 2)), np.random.default_rng(0))


def test_body_spread_is_the_range_of_true_readings_at_the_distance() -> None:
    offsets = sensor_offsets(Sensors(body_radius=0.5))
    plume = isotropic()

    spread = body_spread(plume, SOURCE, offsets, 30.0)

    # The body sits 30 m from the source, horizontally; the field is exp(-d / 15).
    d = np.linalg.norm(np.array([30.0, 0.0, 0.0]) + offsets, axis=1)
    assert spread == pytest.approx(np.exp(-d.min() / 15) - np.exp(-d.max() / 15))
    assert d.min() == pytest.approx(30 - 0.5 / np.sqrt(2), abs=0.01)


def test_body_spread_of_a_gaussian_plume_is_measured_downwind() -> None:
    offsets = sensor_offsets(Sensors())
    plume = GaussianPlume(
        SOURCE[None, :],
        np.array([1.0]),
        wind=np.array([0.0, 3.0]),
        sigma_growth=np.array([0.25, 0.15]),
        sigma_initial=2.0,
        upwind_decay=4.0,
    )

    spread = body_spread(plume, SOURCE, offsets, 20.0)

    readings = plume.concentration(SOURCE + np.array([0.0, 20.0, 0.0]) + offsets)
    assert spread == pytest.approx(readings.max() - readings.min())
    assert spread > 0


def test_body_spread_noise_scales_with_the_plume_and_absolute_does_not() -> None:
    offsets = sensor_offsets(Sensors())
    relative = Sensors(noise_variance=0.25, noise_units="body_spread")
    absolute = Sensors(noise_variance=0.25, noise_units="absolute")

    weak = noise_std(relative, isotropic(1.0), SOURCE, offsets)
    strong = noise_std(relative, isotropic(4.0), SOURCE, offsets)

    assert weak == pytest.approx(0.5 * body_spread(isotropic(1.0), SOURCE, offsets, 30.0))
    assert strong == pytest.approx(4.0 * weak)
    assert noise_std(absolute, isotropic(1.0), SOURCE, offsets) == pytest.approx(0.5)
    assert noise_std(absolute, isotropic(4.0), SOURCE, offsets) == pytest.approx(0.5)
    assert noise_std(Sensors(noise_variance=0.0), isotropic(), SOURCE, offsets) == 0.0
