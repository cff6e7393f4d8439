"""The swarm: episodes, flight inside the limits, collisions, crashes and readings."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest

from missions import Mission, load_mission
from sim_vehicle import Swarm, Terrain, Towers


def mission(name: str = "paper_gas_search", **overrides: Any) -> Mission:
    return load_mission(name, overrides={k.replace("__", "."): v for k, v in overrides.items()})


def open_field(**overrides: Any) -> Mission:
    """Flat, tower-free, noise-free paper mission with the source at (0, 0), 12 m up."""
    base: dict[str, Any] = {
        "world__obstacles__count": 0,
        "world__terrain__n_hills": 0,
        "sensors__noise_variance": 0.0,
        "world__sources": [{"position": [0.0, 0.0], "height": 12.0}],
    }
    return mission(**(base | overrides))


def fly(swarm: Swarm, setpoints: np.ndarray, steps: int) -> None:
    for _ in range(steps):
        swarm.step(setpoints)


def test_reset_starts_at_rest_all_active_and_uncollided() -> None:
    swarm = Swarm(mission(), np.random.default_rng(0))

    r = swarm.reset()

    assert r.positions.shape == (3, 3) and r.gas.shape == (3, 12)
    np.testing.assert_array_equal(r.velocities, 0.0)
    assert r.active.all() and not r.collided.any()
    assert swarm.readings() is r


def test_n_agents_overrides_the_mission_swarm_size() -> None:
    swarm = Swarm(mission(), np.random.default_rng(0), n_agents=64)

    r = swarm.reset()

    assert r.positions.shape == (64, 3)


def test_a_new_map_every_map_change_period_resets() -> None:
    swarm = Swarm(mission(world__map_change_period=3), np.random.default_rng(1))
    maps = []

    for _ in range(7):
        swarm.reset()
        maps.append(swarm.map)

    changed = [i for i in range(1, 7) if maps[i] is not maps[i - 1]]
    assert changed == [3, 6]
    assert not np.allclose(maps[0].towers.centres, maps[3].towers.centres)


def test_same_seed_same_episode() -> None:
    setpoints = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.5], [-1.0, -1.0, 0.0]])
    runs = []
    for _ in range(2):
        swarm = Swarm(mission(), np.random.default_rng(42))
        swarm.reset()
        fly(swarm, setpoints, 5)
        runs.append(swarm.readings())

    np.testing.assert_array_equal(runs[0].positions, runs[1].positions)
    np.testing.assert_array_equal(runs[0].gas, runs[1].gas)


def test_noise_level_does_not_change_maps_or_starts() -> None:
    quiet = Swarm(mission(sensors__noise_variance=0.0), np.random.default_rng(3))
    noisy = Swarm(mission(sensors__noise_variance=0.5), np.random.default_rng(3))

    for _ in range(3):
        a, b = quiet.reset(), noisy.reset()
        quiet.step(np.ones((3, 3)))
        noisy.step(np.ones((3, 3)))

    np.testing.assert_array_equal(a.positions, b.positions)
    np.testing.assert_array_equal(quiet.map.towers.centres, noisy.map.towers.centres)
    assert not np.allclose(a.gas, b.gas)


def test_speed_and_acceleration_limits_hold_in_the_swarm() -> None:
    m = open_field(safety__max_speed=4.0, episode__speed=2.0)
    swarm = Swarm(m, np.random.default_rng(0))
    swarm.reset(positions=[[-20.0, 0.0, 20.0], [0.0, -20.0, 20.0], [20.0, 20.0, 20.0]])

    first = swarm.step(np.full((3, 3), 10.0))
    fly(swarm, np.full((3, 3), 10.0), 3)
    later = swarm.readings()

    # One 1 s decision period at 3 m/s² from rest.
    np.testing.assert_allclose(np.linalg.norm(first.velocities, axis=1), 3.0)
    assert np.linalg.norm(later.velocities, axis=1).max() == pytest.approx(4.0)


def test_walls_hold_and_zero_the_velocity_into_them() -> None:
    swarm = Swarm(open_field(), np.random.default_rng(0))
    swarm.reset(positions=[[40.0, 0.0, 20.0], [0.0, -40.0, 20.0], [-40.0, 40.0, 20.0]])

    fly(swarm, np.array([[5.0, 1.0, 0.0], [0.0, -5.0, 0.0], [-5.0, 5.0, 0.0]]), 6)
    r = swarm.readings()

    assert r.positions[0, 0] == 50.0 and r.positions[1, 1] == -50.0
    np.testing.assert_array_equal(r.positions[2, :2], [-50.0, 50.0])
    np.testing.assert_array_equal(r.velocities[:, :2], [[0.0, r.velocities[0, 1]], [0, 0], [0, 0]])
    assert r.velocities[0, 1] > 0 and r.positions[0, 1] > 0  # it slides along the wall


def test_altitude_band_over_hilly_terrain_holds() -> None:
    m = mission(world__obstacles__count=0, world__terrain__max_height=8.0)
    swarm = Swarm(m, np.random.default_rng(5))
    band = m.area.altitude
    for vertical in (5.0, -5.0):
        swarm.reset()
        setpoints = np.array([[2.0, 0.0, vertical], [0.0, 2.0, vertical], [-2.0, -2.0, vertical]])
        for _ in range(20):
            r = swarm.step(setpoints)
            above = r.positions[:, 2] - swarm.map.terrain.height(r.positions[:, :2])
            assert np.all(above >= band.min - 1e-9) and np.all(above <= band.max + 1e-9)
        assert np.allclose(above, band.max if vertical > 0 else band.min)


def test_head_on_uavs_collide_crash_and_stop() -> None:
    swarm = Swarm(open_field(), np.random.default_rng(0))
    swarm.reset(positions=[[-5.0, 10.0, 20.0], [5.0, 10.0, 20.0], [30.0, -30.0, 20.0]])
    towards = np.array([[2.0, 0.0, 0.0], [-2.0, 0.0, 0.0], [0.0, 0.0, 0.0]])

    history = []
    for _ in range(6):
        history.append(swarm.step(towards))
    crash = next(i for i, r in enumerate(history) if r.collided.any())
    at_crash, after = history[crash], history[-1]

    assert at_crash.collided.tolist() == [True, True, False]
    assert at_crash.active.tolist() == [False, False, True]
    gap = np.linalg.norm(at_crash.positions[0] - at_crash.positions[1])
    assert gap <= 2 * 0.5 and gap > 2 * 0.5 - 2 * 2.0 / 10  # caught within one sub-step
    assert at_crash.nearest_clearance[0] <= 0.5 and at_crash.nearest_is_uav[0]
    np.testing.assert_array_equal(after.positions[:2], at_crash.positions[:2])
    np.testing.assert_array_equal(after.gas[:2], at_crash.gas[:2])
    assert not after.active[:2].any()
    # Crashed UAVs are no obstacle: the third UAV sees nothing from the next step on.
    assert math.isinf(after.nearest_clearance[2])


def test_without_end_on_collision_uavs_collide_and_fly_on() -> None:
    swarm = Swarm(open_field(episode__end_on_collision=False), np.random.default_rng(0))
    swarm.reset(positions=[[-3.0, 10.0, 20.0], [3.0, 10.0, 20.0], [30.0, -30.0, 20.0]])
    towards = np.array([[2.0, 0.0, 0.0], [-2.0, 0.0, 0.0], [0.0, 0.0, 0.0]])

    collided = np.zeros(3, dtype=bool)
    for _ in range(5):
        r = swarm.step(towards)
        collided |= r.collided

    assert collided[:2].all() and r.active.all()
    assert r.positions[0, 0] > r.positions[1, 0]  # they flew through each other


def hand_made(swarm: Swarm, centres: list[list[float]], radius: float = 1.0) -> Any:
    """The swarm's map with flat ground and the given towers."""
    return dataclasses.replace(
        swarm.map, terrain=Terrain.flat(), towers=Towers(np.array(centres).reshape(-1, 2), radius)
    )


def test_a_uav_flown_into_a_tower_crashes() -> None:
    swarm = Swarm(open_field(), np.random.default_rng(0))
    tower_map = hand_made(swarm, [[20.0, 0.0]], radius=1.0)
    swarm.reset(
        positions=[[10.0, 0.0, 20.0], [0.0, 30.0, 20.0], [-30.0, 0.0, 20.0]], map_state=tower_map
    )

    for _ in range(10):
        r = swarm.step(np.array([[2.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]))
        if r.collided.any():
            break

    assert r.collided.tolist() == [True, False, False]
    assert not r.active[0]
    # Clearance <= 0.5 m means the centre is within 1.5 m of the tower's axis at x = 20.
    assert 18.5 <= r.positions[0, 0] < 18.5 + 2.0 / 10
    assert not r.nearest_is_uav[0] and r.nearest_clearance[0] <= 0.5


def test_nearest_object_on_a_hand_made_configuration() -> None:
    swarm = Swarm(open_field(), np.random.default_rng(0))
    world = hand_made(swarm, [[0.0, -2.5], [40.0, 40.0]], radius=1.0)

    r = swarm.reset(
        positions=[[0.0, 0.0, 10.0], [3.0, 4.0, 10.0], [3.0, 4.0, 22.0]], map_state=world
    )

    # UAV 0: the tower 2.5 m south (surface 1.5 m away) beats UAV 1, 5 m away.
    np.testing.assert_allclose(r.nearest_offset[0], [0.0, -1.5, 0.0])
    assert r.nearest_clearance[0] == pytest.approx(1.5) and not r.nearest_is_uav[0]
    # UAV 1: UAV 0 is 5 m away (4.5 m to its surface); UAV 2 is 12 m straight up.
    np.testing.assert_allclose(r.nearest_offset[1], [-3.0 * 0.9, -4.0 * 0.9, 0.0])
    assert r.nearest_clearance[1] == pytest.approx(4.5) and r.nearest_is_uav[1]
    # UAV 2, 12 m above UAV 1: towers are taller than any altitude, so the tower at
    # (0, -2.5), hypot(3, 6.5) - 1 m away horizontally, is nearer than UAV 1 (11.5 m).
    assert r.nearest_clearance[2] == pytest.approx(math.hypot(3.0, 6.5) - 1.0)
    tower_dir = np.array([-3.0, -6.5]) / math.hypot(3.0, 6.5)
    np.testing.assert_allclose(r.nearest_offset[2, :2], tower_dir * r.nearest_clearance[2])
    assert r.nearest_offset[2, 2] == 0.0


def test_a_lone_uav_without_towers_has_no_nearest_object() -> None:
    swarm = Swarm(open_field(), np.random.default_rng(0), n_agents=1)

    r = swarm.reset()

    assert math.isinf(r.nearest_clearance[0]) and not r.nearest_is_uav[0]
    np.testing.assert_array_equal(r.nearest_offset, 0.0)


def test_source_distance_is_the_true_distance_and_gas_the_true_field() -> None:
    swarm = Swarm(open_field(), np.random.default_rng(2))
    swarm.reset()

    r = swarm.step(np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 1.0], [-1.0, 0.0, -1.0]]))

    source = swarm.map.sources[0]
    np.testing.assert_allclose(r.source_offset, source - r.positions)
    np.testing.assert_allclose(r.source_distance, np.linalg.norm(source - r.positions, axis=1))
    truth = np.array([swarm.concentration(p + r.sensor_offsets) for p in r.positions])
    np.testing.assert_allclose(r.gas, truth)


def test_readings_are_read_only() -> None:
    r = Swarm(open_field(), np.random.default_rng(0)).reset()

    with pytest.raises(ValueError, match="read-only"):
        r.positions[0, 0] = 1.0


def test_step_checks_its_input_and_needs_a_reset() -> None:
    swarm = Swarm(mission(), np.random.default_rng(0))

    with pytest.raises(RuntimeError, match="reset"):
        swarm.step(np.zeros((3, 3)))
    swarm.reset()
    with pytest.raises(ValueError, match="vel_setpoints"):
        swarm.step(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="vel_setpoints"):
        swarm.step(np.full((3, 3), np.nan))


@pytest.mark.parametrize("end_on_collision", [True, False])
def test_steps_out_of_reach_of_any_collision_skip_the_checks_and_fly_the_same(
    monkeypatch: pytest.MonkeyPatch, end_on_collision: bool
) -> None:
    """A decision step in which no UAV can reach a tower or another UAV skips the
    sub-steps' collision checks; on hilly ground among many towers, six UAVs flying random
    setpoints at changing speeds read exactly what they read with every check made."""
    from sim_vehicle import swarm as swarm_module

    crowded = mission(
        swarm__n_uavs=6,
        world__obstacles__count=12,
        episode__end_on_collision=end_on_collision,
    )
    speed = crowded.safety.max_speed
    skipped: list[bool] = []
    real = swarm_module.out_of_reach

    def counted(*args: Any) -> bool:
        skipped.append(real(*args))
        return skipped[-1]

    def flights(skip: bool) -> list[Any]:
        monkeypatch.setattr(swarm_module, "out_of_reach", counted if skip else lambda *a: False)
        swarm = Swarm(crowded, np.random.default_rng(4))
        rng = np.random.default_rng(5)
        out = []
        for episode in range(6):
            out.append(swarm.reset())
            for _ in range(40):
                heading = rng.normal(size=(6, 3)) * [1.0, 1.0, 0.3]
                if episode % 2:  # towards the swarm's centre: into each other
                    positions = out[-1].positions
                    heading += (positions.mean(axis=0) - positions) * [0.3, 0.3, 0.0]
                # At speeds that change from step to step, up to the top speed.
                heading *= rng.uniform(0.2, 1.0) * speed / np.linalg.norm(heading, axis=1)[:, None]
                out.append(swarm.step(heading))
        return out

    checked, fast = flights(skip=False), flights(skip=True)

    for every, some in zip(checked, fast, strict=True):
        for field in dataclasses.fields(every):
            np.testing.assert_array_equal(getattr(some, field.name), getattr(every, field.name))
    # The checks that ran caught UAVs hitting towers and each other.
    assert any((r.collided & ~r.nearest_is_uav).any() for r in checked)
    assert any((r.collided & r.nearest_is_uav).any() for r in checked)
    assert 0.1 < np.mean(skipped) < 0.95  # and the skip was taken, but not always


def test_a_uav_flown_straight_at_a_tower_is_caught_at_the_same_sub_step_with_the_skip(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Start points 5 cm apart along a straight line at a tower: whichever fraction of a
    decision step's reach the UAV is from contact when the step begins, the skip never
    hides the sub-step at which it touches."""
    from sim_vehicle import swarm as swarm_module

    real = swarm_module.out_of_reach

    def crash_positions(skip: bool) -> list[list[float]]:
        monkeypatch.setattr(swarm_module, "out_of_reach", real if skip else lambda *a: False)
        swarm = Swarm(open_field(), np.random.default_rng(0))
        tower_map = hand_made(swarm, [[20.0, 0.0]], radius=1.0)
        out = []
        for start in np.arange(0.0, 2.0, 0.05):
            swarm.reset(
                positions=[[start, 0.0, 20.0], [0.0, 30.0, 20.0], [-30.0, 0.0, 20.0]],
                map_state=tower_map,
            )
            for _ in range(15):
                r = swarm.step(np.array([[2.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]))
                if r.collided[0]:
                    break
            assert r.collided[0]
            out.append(r.positions[0].tolist())
        return out

    assert crash_positions(skip=True) == crash_positions(skip=False)
