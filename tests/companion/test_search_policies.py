"""The cast-and-surge and infotaxis baselines fly the real simulator: they find the source
from inside and outside the plume, infotaxis's belief closes in on the source, both keep
to the area, and ``companion evaluate --policy`` flies them."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pytest

from companion.cli import main
from companion.core.actions import DIRECTIONS, STAY, velocity_setpoints
from companion.core.infotaxis import Infotaxis
from companion.core.perception import onboard_arrived
from companion.core.search_policies import (
    SearchInputs,
    SearchPolicy,
    make_search_policy,
    noise_floor,
)
from companion.core.step import perception_config
from companion.offline.evaluate import evaluate, search_policy
from missions import Mission, load_mission
from sim_vehicle import Swarm

POLICIES = ("cast-surge", "infotaxis")


@dataclass
class Track:
    """One flight: positions (steps + 1, n, 3), detections (steps + 1, n), the source."""

    positions: np.ndarray
    detected: np.ndarray
    arrived_at: np.ndarray
    source: np.ndarray
    policy: SearchPolicy

    def distance(self) -> np.ndarray:
        """(n,) final 3D distance to the source."""
        return np.linalg.norm(self.positions[-1] - self.source, axis=1)


def fly(mission: Mission, name: str, offsets_en, seed: int = 0, **options) -> Track:
    """Fly UAVs placed at (east, north) offsets from the source, at its height above the
    ground, until the on-board arrival test stops each or the episode ends."""
    swarm = Swarm(mission, np.random.default_rng(seed), n_agents=len(offsets_en))
    source = swarm.map.sources[0]
    start_en = source[:2] + np.asarray(offsets_en, dtype=np.float64)
    ground = swarm.map.terrain.height(start_en)
    starts = np.column_stack([start_en, ground + mission.swarm.start_altitude])
    readings = swarm.reset(positions=starts)
    cfg = perception_config(mission, swarm.map.arrival_concentration, swarm.map.detection_level)
    policy = make_search_policy(name, mission, cfg, seed, noise_std=swarm.map.noise_std, **options)
    n = len(offsets_en)
    policy.reset(n)
    arrived_at = np.full(n, -1)
    positions, detected = [readings.positions], [readings.gas.mean(axis=1) >= cfg.detection_level]
    ep = mission.episode
    for step in range(ep.max_steps):
        arrived_at = np.where(
            (arrived_at < 0) & onboard_arrived(readings.gas, cfg), step, arrived_at
        )
        live = arrived_at < 0
        if not live.any():
            break
        obs = SearchInputs(
            readings.gas, readings.positions, readings.wind, step * ep.decision_period, live
        )
        actions = np.where(live, policy.act(obs), STAY)
        readings = swarm.step(velocity_setpoints(actions, ep.speed))
        positions.append(readings.positions)
        detected.append(readings.gas.mean(axis=1) >= cfg.detection_level)
    return Track(np.array(positions), np.array(detected), arrived_at, source, policy)


@pytest.fixture(scope="module")
def wind_plume() -> Mission:
    # No towers: these tests are about the search, not the obstacle rule.
    return load_mission("wind_plume", {"world.obstacles.count": 0})


@pytest.mark.parametrize("name", POLICIES)
def test_a_uav_downwind_in_the_plume_goes_upwind_and_reaches_the_source(wind_plume, name):
    track = fly(wind_plume, name, [(25.0, 0.0)])

    assert track.detected[0, 0]  # it starts in the plume
    east = track.positions[:, 0, 0] - track.source[0]
    if name == "cast-surge":  # it surges: upwind is west, the wind blows east
        assert east[10] < east[0] - 10.0
    assert track.arrived_at[0] >= 0
    assert track.distance()[0] <= wind_plume.episode.success_threshold


@pytest.mark.parametrize("name", POLICIES)
@pytest.mark.parametrize("start", [(-25.0, 12.0), (0.0, 30.0)], ids=["upwind", "crosswind"])
def test_a_uav_outside_the_plume_finds_it_and_the_source(wind_plume, name, start):
    track = fly(wind_plume, name, [start])

    first = int(np.argmax(track.detected[:, 0]))
    assert not track.detected[0, 0]  # it starts outside the plume
    assert track.detected[:, 0].any()
    assert 0 < first < track.arrived_at[0]
    assert track.distance()[0] <= wind_plume.episode.success_threshold


def test_infotaxis_belief_gathers_near_the_source_after_detections(wind_plume):
    track = fly(wind_plume, "infotaxis", [(30.0, 4.0)])
    prior = fly(wind_plume, "infotaxis", [(30.0, 4.0)])
    prior.policy.reset(1)
    assert isinstance(track.policy, Infotaxis) and isinstance(prior.policy, Infotaxis)

    before = prior.policy.mass_within(0, track.source, 10.0)
    after = track.policy.mass_within(0, track.source, 10.0)
    assert track.detected[:, 0].sum() >= 5
    assert before < 0.05  # a 10 m disc is 3 % of the 100 m box
    assert after > 0.5


def test_a_shared_belief_hears_every_uav(wind_plume):
    track = fly(wind_plume, "infotaxis", [(30.0, 4.0), (-25.0, 20.0)], shared=True)
    assert isinstance(track.policy, Infotaxis)

    assert track.policy.belief.shape[0] == 1
    assert track.policy.mass_within(1, track.source, 10.0) > 0.5
    assert np.all(track.distance() <= wind_plume.episode.success_threshold)


@pytest.mark.parametrize("name", POLICIES)
def test_uavs_keep_inside_the_area_less_the_geofence_margin(wind_plume, name):
    # Starts near three walls, one heading for the corner's two walls.
    track = fly(wind_plume, name, [(-27.0, 45.0), (64.0, -44.0), (-26.0, -45.0)])

    (e0, e1), (n0, n1) = wind_plume.area.bounds
    margin = wind_plume.safety.geofence_margin
    en = track.positions[..., :2]
    slack = 1.0  # one decision's braking at the mission's acceleration
    assert en[..., 0].min() >= e0 + margin - slack and en[..., 0].max() <= e1 - margin + slack
    assert en[..., 1].min() >= n0 + margin - slack and en[..., 1].max() <= n1 - margin + slack


@pytest.mark.parametrize("name", POLICIES)
def test_both_find_the_source_in_the_isotropic_field(name):
    mission = load_mission("paper_gas_search")

    result = evaluate(mission, search_policy(name), episodes=2, seed=3)

    assert result.summary["success_rate"] >= 5 / 6


def test_one_uav_decides_as_it_would_in_a_batch(wind_plume):
    swarm = Swarm(wind_plume, np.random.default_rng(1))
    readings = swarm.reset()
    cfg = perception_config(wind_plume, swarm.map.arrival_concentration, swarm.map.detection_level)
    batch = make_search_policy("cast-surge", wind_plume, cfg)
    batch.reset(3)
    alone = [make_search_policy("cast-surge", wind_plume, cfg) for _ in range(3)]
    for p in alone:
        p.reset(1)
    live = np.ones(3, dtype=bool)
    for step in range(20):
        obs = SearchInputs(readings.gas, readings.positions, readings.wind, float(step), live)
        together = batch.act(obs)
        apart = [
            p.act(
                SearchInputs(
                    readings.gas[i : i + 1],
                    readings.positions[i : i + 1],
                    readings.wind[i : i + 1],
                    float(step),
                    live[i : i + 1],
                )
            )[0]
            for i, p in enumerate(alone)
        ]
        assert together.tolist() == apart
        assert together.dtype == np.int64 and np.all((together >= 0) & (together < len(DIRECTIONS)))
        readings = swarm.step(velocity_setpoints(together, wind_plume.episode.speed))


def test_uavs_not_live_stay_and_unknown_wind_is_the_missions(wind_plume):
    swarm = Swarm(wind_plume, np.random.default_rng(2))
    readings = swarm.reset()
    cfg = perception_config(wind_plume, swarm.map.arrival_concentration, swarm.map.detection_level)
    for name in POLICIES:
        policy = make_search_policy(name, wind_plume, cfg)
        policy.reset(3)
        wind = readings.wind.copy()
        wind[1] = np.nan
        live = np.array([True, True, False])

        actions = policy.act(SearchInputs(readings.gas, readings.positions, wind, 0.0, live))

        assert actions[2] == STAY
        assert actions.shape == (3,)


def test_bad_inputs_and_names_are_refused(wind_plume):
    cfg = perception_config(wind_plume, 1.0, 0.1)
    with pytest.raises(ValueError, match="unknown name 'moth'"):
        make_search_policy("moth", wind_plume, cfg)
    with pytest.raises(ValueError, match=r"SearchInputs\.wind"):
        SearchInputs(np.zeros((2, 12)), np.zeros((2, 3)), np.zeros((1, 3)), 0.0, np.ones(2, bool))


@pytest.mark.parametrize("name", POLICIES)
def test_evaluate_flies_the_search_baselines_from_the_command_line(name, capsys):
    code = main(
        ["evaluate", "--mission", "wind_plume", "--policy", name, "--episodes", "1", "--json"]
    )

    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["policy"] == name
    assert summary["uavs"] == 3
    for key in ("success_rate", "collision_rate", "median_steps_to_source"):
        assert key in summary


@pytest.mark.parametrize(
    "name",
    ["cast-surge", pytest.param("infotaxis", marks=pytest.mark.slow)],  # 18 s
)
def test_without_sensor_noise_the_baselines_still_find_the_source(name):
    # At noise 0 every change of a reading was significant to cast-and-surge and
    # infotaxis's likelihood had no width: on the wind plume they found the source for 12%
    # and 67% of their UAVs (20 maps). Their noise is now floored (noise_floor).
    mission = load_mission("wind_plume", {"sensors.noise_variance": 0.0})
    summary = evaluate(mission, search_policy(name, 0), episodes=6, seed=0).summary
    assert summary["success_rate"] >= 0.8


def test_the_noise_floor_is_below_every_bundled_missions_noise():
    # So at the missions' noise (variance 0.1) the floor changes nothing.
    for name in ("wind_plume", "intermittent_plume", "paper_gas_search", "quick"):
        mission = load_mission(name)
        swarm = Swarm(mission, np.random.default_rng(0), n_agents=3)
        swarm.reset()
        m = swarm.map
        cfg = perception_config(mission, m.arrival_concentration, m.detection_level)
        assert m.noise_std > 1.5 * noise_floor(cfg), name
