"""Maps and start positions: clearances, spacing, reproducibility, clear failures."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from missions import Mission, load_mission
from sim_vehicle import Towers, generate_map, start_positions


def mission(name: str = "paper_gas_search", **overrides: Any) -> Mission:
    return load_mission(name, overrides={k.replace("__", "."): v for k, v in overrides.items()})


def horizontal(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) horizontal distances."""
    return np.linalg.norm(a[:, None, :2] - b[None, :, :2], axis=-1)


def test_tower_clearance_is_the_horizontal_distance_to_the_surface() -> None:
    towers = Towers(np.array([[0.0, 0.0], [10.0, 0.0]]), radius=1.5)

    clearance = towers.clearance(np.array([[3.0, 4.0, 100.0], [10.0, -2.0, 0.0]]))

    np.testing.assert_allclose(
        clearance, [[3.5, math.hypot(7, 4) - 1.5], [math.hypot(10, 2) - 1.5, 0.5]]
    )


@pytest.mark.parametrize("seed", range(4))
def test_map_respects_source_clearance_and_tower_spacing(seed: int) -> None:
    m = mission(world__obstacles__count=25)
    cfg = m.world.obstacles

    world = generate_map(m, np.random.default_rng(seed))

    centres = world.towers.centres
    assert centres.shape == (25, 2)
    assert np.all(np.abs(centres) <= 50.0)
    to_source = horizontal(centres, world.sources)
    assert to_source.min() - cfg.radius >= cfg.source_clearance
    gaps = horizontal(centres, centres) + np.diag(np.full(25, np.inf))
    assert gaps.min() >= 2 * cfg.radius + 2


@pytest.mark.parametrize("seed", range(4))
def test_drawn_source_is_inside_the_area_away_from_the_edge(seed: int) -> None:
    m = mission()

    world = generate_map(m, np.random.default_rng(seed))

    source = world.sources[0]
    assert np.all(np.abs(source[:2]) <= 50.0 - 15.0)  # max(5, 0.15 * 100 m)
    ground = world.terrain.height(source[None, :2])[0]
    assert source[2] == pytest.approx(ground + m.world.sources[0].height)


def test_fixed_source_position_is_kept() -> None:
    world = generate_map(load_mission("wind_plume"), np.random.default_rng(0))

    np.testing.assert_array_equal(world.sources[0, :2], [-20.0, 0.0])


def test_map_is_reproducible_from_a_seed() -> None:
    m = mission()

    a = generate_map(m, np.random.default_rng(11))
    b = generate_map(m, np.random.default_rng(11))
    c = generate_map(m, np.random.default_rng(12))

    np.testing.assert_array_equal(a.towers.centres, b.towers.centres)
    np.testing.assert_array_equal(a.sources, b.sources)
    np.testing.assert_array_equal(a.terrain.centres, b.terrain.centres)
    assert not np.allclose(a.towers.centres, c.towers.centres)


def test_too_many_towers_is_a_clear_error() -> None:
    m = mission("quick", world__obstacles__count=400)

    with pytest.raises(ValueError, match=r"world\.obstacles\.count"):
        generate_map(m, np.random.default_rng(0))


def test_noise_and_arrival_levels_follow_the_mission() -> None:
    auto = generate_map(mission(), np.random.default_rng(0))
    fixed = generate_map(mission(episode__arrival_concentration=0.5), np.random.default_rng(0))

    # Isotropic plume: the level 0.9 * 3 m from the source is exp(-2.7 / 15).
    assert auto.arrival_concentration == pytest.approx(math.exp(-2.7 / 15.0))
    assert fixed.arrival_concentration == 0.5
    assert auto.noise_std > 0
    assert (
        generate_map(mission(sensors__noise_variance=0.0), np.random.default_rng(0)).noise_std == 0
    )


def check_starts(m: Mission, seed: int, n: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    world = generate_map(m, rng)
    starts = start_positions(m, world, n, rng)
    swarm = m.swarm
    (e0, e1), (n0, n1) = m.area.bounds
    margin = m.safety.geofence_margin
    assert starts.shape == (n, 3)
    assert np.all((starts[:, 0] >= e0 + margin) & (starts[:, 0] <= e1 - margin))
    assert np.all((starts[:, 1] >= n0 + margin) & (starts[:, 1] <= n1 - margin))
    assert horizontal(starts, world.sources).min() >= swarm.min_source_distance - 1e-9
    if n > 1:
        gaps = horizontal(starts, starts) + np.diag(np.full(n, np.inf))
        assert gaps.min() >= swarm.spacing * (1 - 1e-6)
    if world.towers.count:
        assert world.towers.clearance(starts).min() >= m.world.obstacles.start_clearance
    ground = world.terrain.height(starts[:, :2])
    np.testing.assert_allclose(starts[:, 2], ground + swarm.start_altitude)
    return starts - np.append(world.sources[0, :2], 0.0)


@pytest.mark.parametrize(
    ("name", "n"),
    [
        ("paper_gas_search", 3),
        ("paper_gas_search", 64),
        ("quick", 20),
        ("quick", 64),
        ("wind_plume", 12),
    ],
)
def test_start_positions_respect_spacing_source_distance_area_and_towers(name: str, n: int) -> None:
    for seed in range(3):
        check_starts(load_mission(name), seed, n)


def test_few_uavs_start_evenly_on_one_circle_around_the_source() -> None:
    m = mission(
        world__obstacles__count=0, world__sources=[{"position": [0.0, 0.0], "height": 12.0}]
    )

    relative = check_starts(m, seed=4, n=3)

    radii = np.hypot(relative[:, 0], relative[:, 1])
    assert np.ptp(radii) < 1e-9
    assert 30.0 <= radii[0] <= 38.0
    angles = np.sort(np.arctan2(relative[:, 1], relative[:, 0]))
    np.testing.assert_allclose(np.diff(angles), 2 * math.pi / 3)


def test_start_positions_that_cannot_fit_are_a_clear_error() -> None:
    m = mission("quick")
    world = generate_map(m, np.random.default_rng(0))

    with pytest.raises(ValueError, match=r"swarm\.n_uavs: could place only"):
        start_positions(m, world, 120, np.random.default_rng(0))
