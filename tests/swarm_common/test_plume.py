"""Plume models: shape of the fields, the shared interface, the arrival level."""

from __future__ import annotations

import math

import numpy as np
import pytest

from missions.schema import Plume as PlumeConfig
from swarm_common.plume import GaussianPlume, IsotropicPlume, arrival_concentration, make_plume

SOURCE = np.array([[5.0, -3.0, 12.0]])


def gaussian(wind: tuple[float, float] = (2.0, 0.0), strength: float = 1.0) -> GaussianPlume:
    return GaussianPlume(
        SOURCE,
        np.array([strength]),
        wind=np.array(wind),
        sigma_growth=np.array([0.25, 0.15]),
        sigma_initial=2.0,
        upwind_decay=4.0,
    )


def test_isotropic_is_largest_at_the_source_and_falls_with_distance() -> None:
    plume = IsotropicPlume(SOURCE, np.array([2.0]), length_scale=15.0)
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(20, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    distances = np.linspace(0.0, 60.0, 31)

    values = np.array([plume.concentration(SOURCE + d * directions) for d in distances])

    assert plume.concentration(SOURCE)[0] == pytest.approx(2.0)
    assert np.all(np.diff(values, axis=0) < 0)
    np.testing.assert_allclose(values[:, 0], 2.0 * np.exp(-distances / 15.0))


def test_isotropic_sums_over_sources() -> None:
    sources = np.array([[0.0, 0.0, 10.0], [20.0, 5.0, 15.0], [-10.0, 30.0, 8.0]])
    strengths = np.array([1.0, 0.5, 2.0])
    points = np.random.default_rng(1).uniform(-40, 40, size=(50, 3))

    together = IsotropicPlume(sources, strengths, 10.0).concentration(points)
    apart = sum(
        IsotropicPlume(sources[j : j + 1], strengths[j : j + 1], 10.0).concentration(points)
        for j in range(3)
    )

    np.testing.assert_allclose(together, apart)


@pytest.mark.parametrize("wind", [(2.0, 0.0), (-1.0, 1.5), (0.0, -3.0)])
def test_gaussian_is_larger_downwind_than_upwind(wind: tuple[float, float]) -> None:
    plume = gaussian(wind)
    downwind = np.append(np.array(wind) / np.hypot(*wind), 0.0)
    distances = np.array([1.0, 2.0, 5.0, 15.0, 40.0])

    down = plume.concentration(SOURCE + distances[:, None] * downwind)
    up = plume.concentration(SOURCE - distances[:, None] * downwind)

    assert np.all(down > up)
    assert np.all(np.diff(down / up) > 0)  # the gap widens with distance
    assert down[-2] > 5 * up[-2]


def test_gaussian_is_continuous_at_the_source_cross_section() -> None:
    plume = gaussian((1.0, 1.0))
    along = np.array([1.0, 1.0, 0.0]) / math.sqrt(2)
    across = np.array([-1.0, 1.0, 0.0]) / math.sqrt(2)
    eps = 1e-7

    for y, dz in [(0.0, 0.0), (1.5, 0.0), (0.0, -2.0), (3.0, 1.0)]:
        at = SOURCE[0] + y * across + np.array([0.0, 0.0, dz])
        before, after = plume.concentration(np.array([at - eps * along, at + eps * along]))
        assert before == pytest.approx(after, rel=1e-5)


def test_gaussian_value_at_the_source_and_upwind_gradient() -> None:
    plume = gaussian((2.0, 0.0), strength=3.0)
    upwind = SOURCE + np.array([[-x, 0.0, 0.0] for x in (20.0, 10.0, 5.0, 1.0, 0.0)])

    values = plume.concentration(upwind)

    assert values[-1] == pytest.approx(3.0 / (2 * math.pi * 2.0 * 2.0**2))
    assert np.all(np.diff(values) > 0)  # upwind, moving toward the source means more gas
    assert values[1] == pytest.approx(values[-1] * math.exp(-10.0 / 4.0))


def test_gaussian_spreads_downwind() -> None:
    plume = gaussian((2.0, 0.0))
    near = SOURCE[0] + np.array([5.0, 0.0, 0.0])
    far = SOURCE[0] + np.array([30.0, 0.0, 0.0])
    side = np.array([0.0, 4.0, 0.0])

    c_near, c_near_side, c_far, c_far_side = plume.concentration(
        np.array([near, near + side, far, far + side])
    )

    assert c_far_side / c_far > c_near_side / c_near  # wider plume further away


def test_zero_wind_is_rejected_with_a_pointer_to_the_isotropic_model() -> None:
    with pytest.raises(ValueError, match="isotropic"):
        gaussian((0.0, 0.0))
    with pytest.raises(ValueError, match="zero speed"):
        # model_construct: the schema refuses this too, the plume must not rely on it.
        still = PlumeConfig.model_construct(model="gaussian", wind=(0.0, 0.0))
        make_plume(still, SOURCE, np.array([1.0]))


def test_make_plume_builds_the_named_model() -> None:
    iso = make_plume(PlumeConfig(model="isotropic", length_scale=7.0), SOURCE, np.array([1.0]))
    gauss = make_plume(PlumeConfig(model="gaussian", wind=(0.0, 2.0)), SOURCE, np.array([1.0]))

    assert isinstance(iso, IsotropicPlume) and iso.length_scale == 7.0
    assert isinstance(gauss, GaussianPlume)
    np.testing.assert_allclose(gauss.downwind, [0.0, 1.0])


@pytest.mark.parametrize("bad", [np.zeros(3), np.zeros((4, 2)), np.zeros((2, 3, 1))])
def test_concentration_checks_the_points_shape(bad: np.ndarray) -> None:
    for plume in (IsotropicPlume(SOURCE, np.array([1.0]), 10.0), gaussian()):
        with pytest.raises(ValueError, match=r"\(m, 3\)"):
            plume.concentration(bad)


def test_plume_rejects_mismatched_strengths() -> None:
    with pytest.raises(ValueError, match="strengths"):
        IsotropicPlume(SOURCE, np.array([1.0, 2.0]), 10.0)


def test_arrival_concentration_is_the_highest_level_at_the_radius() -> None:
    iso = IsotropicPlume(SOURCE, np.array([1.0]), length_scale=15.0)
    plume = gaussian((2.0, 0.0))
    directions = np.random.default_rng(2).normal(size=(4000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)

    level = arrival_concentration(plume, SOURCE[0], 2.4)

    assert arrival_concentration(iso, SOURCE[0], 2.4) == pytest.approx(math.exp(-2.4 / 15.0))
    on_sphere = plume.concentration(SOURCE[0] + 2.4 * directions)
    assert on_sphere.max() <= level * 1.02  # nothing on the sphere reaches above it
    assert np.median(on_sphere) < 0.9 * level  # well above the typical value there
    # Far downwind the plume stays below the level, so it never declares arrival there.
    downwind = SOURCE[0] + np.array([[x, 0.0, 0.0] for x in (5.0, 10.0, 20.0, 40.0)])
    assert (plume.concentration(downwind) < level).all()
    assert level < plume.concentration(SOURCE)[0]
