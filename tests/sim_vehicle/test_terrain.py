"""Terrain: Gaussian hills, scaled to the mission's max height, smooth, reproducible."""

from __future__ import annotations

import numpy as np
import pytest

from missions.schema import Terrain as TerrainConfig
from sim_vehicle import Terrain

BOUNDS = ((-50.0, 50.0), (-50.0, 50.0))


def grid(step: float) -> np.ndarray:
    east, north = np.meshgrid(np.arange(-50.0, 50.0 + 1e-9, step), np.arange(-50, 50.1, step))
    return np.column_stack([east.ravel(), north.ravel()])


@pytest.mark.parametrize("seed", range(5))
def test_random_terrain_peaks_at_max_height_and_never_below_ground(seed: int) -> None:
    cfg = TerrainConfig(n_hills=6, max_height=8.0, hill_sigma=(8.0, 20.0))
    terrain = Terrain.random(cfg, BOUNDS, np.random.default_rng(seed))

    heights = terrain.height(grid(0.5))

    assert heights.min() >= 0.0
    assert heights.max() == pytest.approx(8.0, rel=0.01)


def test_terrain_is_smooth() -> None:
    cfg = TerrainConfig(n_hills=10, max_height=8.0, hill_sigma=(8.0, 20.0))
    terrain = Terrain.random(cfg, BOUNDS, np.random.default_rng(3))
    points = grid(1.0)
    # A Gaussian hill's slope is at most height / (sigma sqrt(e)).
    max_slope = float(np.sum(terrain.heights / (terrain.sigmas * np.sqrt(np.e))))

    step = 0.1
    for shift in (np.array([step, 0.0]), np.array([0.0, step])):
        change = np.abs(terrain.height(points + shift) - terrain.height(points))
        assert change.max() <= max_slope * step * 1.001

    assert max_slope < 2.0  # the hills are gentle, not cliffs


def test_same_seed_same_terrain_and_hill_count() -> None:
    cfg = TerrainConfig(n_hills=4)

    a = Terrain.random(cfg, BOUNDS, np.random.default_rng(7))
    b = Terrain.random(cfg, BOUNDS, np.random.default_rng(7))
    c = Terrain.random(cfg, BOUNDS, np.random.default_rng(8))

    assert a.centres.shape == (4, 2)
    np.testing.assert_array_equal(a.height(grid(5.0)), b.height(grid(5.0)))
    assert not np.allclose(a.height(grid(5.0)), c.height(grid(5.0)))


def test_hill_height_is_the_sum_of_gaussians() -> None:
    terrain = Terrain(
        np.array([[0.0, 0.0], [10.0, 0.0]]), np.array([2.0, 4.0]), np.array([3.0, 1.0])
    )

    heights = terrain.height(np.array([[0.0, 0.0], [10.0, 0.0], [5.0, 0.0]]))

    expected_mid = 3.0 * np.exp(-25 / 8) + 1.0 * np.exp(-25 / 32)
    np.testing.assert_allclose(
        heights, [3.0 + np.exp(-100 / 32), 1.0 + 3.0 * np.exp(-100 / 8), expected_mid]
    )


@pytest.mark.parametrize("cfg", [TerrainConfig(n_hills=0), TerrainConfig(max_height=0.0)])
def test_no_hills_is_flat(cfg: TerrainConfig) -> None:
    terrain = Terrain.random(cfg, BOUNDS, np.random.default_rng(0))

    np.testing.assert_array_equal(terrain.height(grid(10.0)), 0.0)
    np.testing.assert_array_equal(Terrain.flat().height(grid(10.0)), 0.0)


def test_height_rejects_points_of_the_wrong_shape() -> None:
    with pytest.raises(ValueError, match=r"\(m, 2\)"):
        Terrain.flat().height(np.zeros((3, 3)))
