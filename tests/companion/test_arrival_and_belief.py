"""The swarm's arrival test and the belief state: what they declare, what they summarize."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest
from scipy.special import pdtr
from telemetryhelpers import FLYING

from companion.core.actions import DIRECTIONS, STAY
from companion.core.belief import BeliefSettings, poisson_below, tracked_belief
from companion.core.infotaxis import GuidedBelief, Infotaxis, InfotaxisSettings
from companion.core.likelihood_arrival import LikelihoodArrival
from companion.core.memory import N_BELIEF_FEATURES, N_SEARCH_FEATURES, SearchMemory
from companion.core.search_policies import SearchArena, SearchInputs, rule_noise_std
from companion.core.step import perception_config
from companion.offline.flight import Flight
from companion.onboard.agent import Agent, FlyOptions, LiveReadings
from companion.onboard.link import MavlinkLink
from missions import Mission, load_mission, mission_from_dict
from sim_vehicle import Swarm
from swarm_common.plume import arrival_concentration, make_plume


def quiet(name: str, **episode: object) -> Mission:
    """The bundled mission without sensor or wind-estimate noise and with a steady wind."""
    data = load_mission(name).model_dump(mode="json")
    data["sensors"].update(noise_variance=0.0, wind_noise_std=0.0)
    data["world"]["plume"].update(wind_direction_std_deg=0.0, gust_std=0.0)
    data["episode"].update(episode)
    return mission_from_dict(data, source="test")


def placed_flight(mission: Mission, offsets: list[list[float]], seed: int = 0) -> Flight:
    """An on-board-arrival flight with its UAVs at ``offsets`` (ENU, metres) from the source."""
    swarm = Swarm(mission, np.random.default_rng(seed), n_agents=len(offsets))
    flight = Flight(mission, swarm, arrival="onboard")
    flight.start()
    source = swarm.map.sources[0]
    swarm.reset(positions=source + np.array(offsets), map_state=swarm.map)
    flight.readings = swarm.readings()
    flight.declared[:] = False
    flight.memory = SearchMemory(len(offsets), flight.cfg.detection_level)
    if flight.belief is not None:
        flight.belief.reset(len(offsets))
    flight._declare()
    flight._state()
    return flight


def beside_the_source(mission: Mission) -> list[float]:
    """A crosswind offset from the source where the mean reading is below the arrival level
    but at least 0.9 of it: where a UAV held out of the firing ball by a holder hovers."""
    for north in np.arange(0.5, 3.0, 0.05):
        flight = placed_flight(mission, [[0.0, float(north), 0.0]])
        level = flight.readings.gas.mean() / flight.cfg.arrival_concentration
        if 0.9 <= level < 1.0:
            return [0.0, float(north), 0.0]
    raise AssertionError("no point between 0.9 and 1 of the arrival level crosswind")


@pytest.mark.parametrize("fraction", [0.0, 0.9])
def test_a_uav_beside_a_peers_arrival_declares_only_with_the_swarms_test(fraction: float) -> None:
    mission = quiet("wind_plume", peer_arrival_fraction=fraction)
    beside = beside_the_source(mission)
    # UAV 0 at the source, UAV 1 beside it below the level, UAV 2 far downwind in the plume.
    flight = placed_flight(mission, [[0.0, 0.0, 0.0], beside, [15.0, 0.0, 0.0]])
    assert flight.declared.tolist() == [True, False, False]

    flight.step(np.zeros(3, dtype=np.int64))  # everyone stays one step

    assert flight.declared.tolist() == [True, fraction > 0, False]
    if fraction:
        assert flight.declared_true[1]  # it is within th_succ of the source


def test_the_swarms_test_needs_a_peers_arrival_not_just_a_strong_reading() -> None:
    mission = quiet("wind_plume", peer_arrival_fraction=0.9)
    beside = beside_the_source(mission)
    flight = placed_flight(mission, [beside, [-30.0, 20.0, 0.0]])

    flight.step(np.zeros(2, dtype=np.int64))

    assert not flight.declared.any()


def test_the_belief_state_starts_uniform_and_closes_in_on_the_source_from_hits() -> None:
    mission = quiet("intermittent_plume")
    mission = mission.model_copy(
        update={"learning": mission.learning.model_copy(update={"state": "belief"})}
    )
    flight = placed_flight(mission, [[8.0, 0.0, 0.0], [-30.0, 30.0, 0.0]], seed=3)
    cfg = perception_config(mission, 1.0)
    assert cfg.state_size == cfg.n_sensors + 4 + 2 + N_SEARCH_FEATURES + N_BELIEF_FEATURES

    fresh = tracked_belief(mission, flight.cfg)
    fresh.reset(2)
    uniform = fresh.features(flight.readings.positions)
    assert uniform.shape == (2, N_BELIEF_FEATURES)
    np.testing.assert_allclose(uniform[:, 3], 1.0)  # entropy: nothing known
    assert np.all(np.abs(uniform) <= 1.0)

    source = flight.swarm.map.sources[0]
    near_prior = fresh.grid.mass_within(0, source, 10.0)
    for _ in range(30):  # UAV 0 hovers 8 m downwind of the leak, in its hits
        obs = flight.step(np.zeros(2, dtype=np.int64)).obs
    belief = flight.belief
    assert belief is not None
    near_after = belief.grid.mass_within(0, source, 10.0)
    assert near_prior < 0.05 and near_after > 0.5
    features = obs[:, -N_BELIEF_FEATURES:].astype(np.float64)
    assert features[0, 3] < 0.8  # UAV 0 has learned something
    # Its belief's mean lies upwind (west) of it, towards the leak.
    assert features[0, 0] < -0.05 and abs(features[0, 1]) < abs(features[0, 0])


def test_one_outcomes_likelihood_is_the_column_of_all_outcomes() -> None:
    for name in ("intermittent_plume", "wind_plume", "paper_gas_search"):
        mission = load_mission(name)
        swarm = Swarm(mission, np.random.default_rng(0))
        swarm.reset()
        cfg = perception_config(mission, swarm.map.arrival_concentration, swarm.map.detection_level)
        grid = tracked_belief(mission, cfg).grid
        plume = grid.plume.with_wind(np.array([2.0, 0.5]))
        offsets = np.random.default_rng(1).uniform(-30.0, 30.0, (400, 2))
        every = grid.likelihood(plume, offsets)
        np.testing.assert_allclose(every.sum(axis=1), 1.0)
        for outcome in range(every.shape[1]):
            one = grid.outcome_likelihood(plume, offsets, outcome)
            np.testing.assert_allclose(one, every[:, outcome], rtol=0, atol=1e-15)


def test_the_belief_skips_uavs_that_are_not_live() -> None:
    mission = with_state(quiet("intermittent_plume"), "belief")  # one belief per UAV
    cfg = perception_config(mission, 0.01, 1e-5)
    belief = tracked_belief(mission, cfg)
    belief.reset(2)
    gas = np.full((2, cfg.n_sensors), 0.5)  # many hits
    positions = np.array([[0.0, 0.0, 12.0], [np.nan, np.nan, np.nan]])
    belief.update(SearchInputs(gas, positions, np.zeros((2, 3)), 1.0, np.array([True, True])))
    before = belief.grid.probability.copy()
    belief.update(SearchInputs(gas, positions, np.zeros((2, 3)), 2.0, np.array([False, True])))

    np.testing.assert_array_equal(belief.grid.probability, before)  # 0 not live, 1 no fix
    assert np.allclose(before[1], before[1][0])  # still uniform


def with_state(mission: Mission, state: str, guided_belief: str = "own") -> Mission:
    update = {"state": state, "guided_belief": guided_belief}
    learning = mission.learning.model_copy(update=update)
    return mission.model_copy(update={"learning": learning})


@pytest.mark.parametrize("guided_belief", ["own", "shared"])
def test_the_guided_state_ends_with_the_move_infotaxis_makes_on_the_same_belief(
    guided_belief: str,
) -> None:
    """The guided state's last three values are the move that infotaxis (4 m cells,
    space-aware, its final approach; each UAV's own belief or the swarm's) makes from the
    UAVs' readings: an Infotaxis of those settings fed the same readings holds the same
    belief and makes the same moves."""
    mission = with_state(quiet("intermittent_plume"), "guided", guided_belief)
    flight = placed_flight(mission, [[8.0, 0.0, 0.0], [-25.0, 30.0, 0.0]], seed=3)
    cfg = flight.cfg
    assert cfg.state_size == cfg.n_sensors + 4 + 2 + N_SEARCH_FEATURES + N_BELIEF_FEATURES + 3
    arena = SearchArena.of(mission, cfg, rule_noise_std(cfg))
    settings = InfotaxisSettings(belief=BeliefSettings(cells=25))
    expert = Infotaxis(arena, mission, settings=settings, shared=guided_belief == "shared")
    expert.reset(2)
    belief = flight.belief
    assert belief is not None
    assert isinstance(belief, GuidedBelief)

    def expert_move() -> np.ndarray:
        r = flight.readings
        return expert.act(SearchInputs(r.gas, r.positions, r.wind, flight.time_s, flight.live))

    chosen = expert_move()  # the placed readings, which the flight's belief took in
    np.testing.assert_array_equal(belief.moves, chosen)
    moves = []
    for _ in range(40):
        # The UAVs fly infotaxis's moves, so its final approach and memory are exercised.
        obs = flight.step(chosen).obs
        chosen = expert_move()
        np.testing.assert_allclose(belief.grid.probability, expert.belief, rtol=1e-9)
        live = flight.live
        np.testing.assert_allclose(obs[live, -3:], DIRECTIONS[chosen[live]], atol=1e-6)
        moves.append(chosen.copy())
    assert len({int(m[0]) for m in moves}) > 2  # it moves, and not one way only
    assert belief.grid.probability.shape[0] == (1 if guided_belief == "shared" else 2)


def test_a_live_copy_of_the_shared_belief_hearing_its_peers_readings_is_the_swarms() -> None:
    """On board each companion keeps its copy of the swarm's belief: its own readings
    through ``update``, its peer's as they come over the swarm link through ``hear``. With
    the same wind estimate, that copy is the offline flight's one belief, and its
    infotaxis makes the same moves."""
    # The flight this test was written on: arrival also by concentration and the swarm's.
    tests = {"concentration_arrival": True, "peer_arrival_fraction": 0.9}
    mission = with_state(quiet("intermittent_plume", **tests), "guided", "shared")
    # UAV 1 starts in the plume, 8 m downwind; UAV 0 far off to the side.
    flight = placed_flight(mission, [[-20.0, 25.0, 0.0], [8.0, 0.0, 0.0]], seed=3)
    swarm_belief = flight.belief
    assert isinstance(swarm_belief, GuidedBelief) and swarm_belief.shared
    copy = tracked_belief(mission, flight.cfg)
    assert isinstance(copy, GuidedBelief)
    copy.reset(1)
    own = tracked_belief(with_state(mission, "guided", "own"), flight.cfg)
    with pytest.raises(ValueError, match="not shared"):
        own.hear(np.zeros((1, 3)), np.zeros(1))

    def take_in_as_uav_0() -> None:
        r = flight.readings
        if flight.live[1]:  # the peer's reading, as GAS_READ gives it: where, the mean
            copy.hear(r.positions[1:], r.gas[1:].mean(axis=1))
        one = SearchInputs(r.gas[:1], r.positions[:1], r.wind[:1], flight.time_s, flight.live[:1])
        copy.update(one)
        own.update(one)

    own.reset(1)
    take_in_as_uav_0()
    heard_hits = 0
    for _ in range(40):
        if not flight.live[0]:
            break
        np.testing.assert_allclose(copy.grid.probability, swarm_belief.grid.probability, rtol=1e-9)
        assert copy.moves[0] == swarm_belief.moves[0]
        np.testing.assert_allclose(
            copy.features(flight.readings.positions[:1]),
            swarm_belief.features(flight.readings.positions, flight.live)[:1],
            atol=1e-12,
        )
        heard_hits += int(flight.live[1] and copy.grid.outcome(flight.readings.gas[1:])[0] > 0)
        flight.step(swarm_belief.moves)
        take_in_as_uav_0()
    # A real stretch of flight, in which the peer's hits told UAV 0 what its own did not.
    assert flight.t >= 20 and heard_hits >= 3
    assert np.abs(copy.grid.probability - own.grid.probability).sum() > 0.5


def test_the_guided_move_is_zero_for_uavs_not_live() -> None:
    mission = with_state(quiet("intermittent_plume"), "guided")
    cfg = perception_config(mission, 0.01, 1e-5)
    belief = tracked_belief(mission, cfg)
    belief.reset(2)
    positions = np.array([[10.0, 0.0, 12.0], [-10.0, 0.0, 12.0]])
    gas = np.zeros((2, cfg.n_sensors))
    belief.update(SearchInputs(gas, positions, np.zeros((2, 3)), 0.0, np.array([True, False])))
    features = belief.features(positions, np.array([True, False]))
    assert features.shape == (2, N_BELIEF_FEATURES + 3)
    assert np.linalg.norm(features[0, -3:]) > 0.5  # a flat belief: head for the middle
    np.testing.assert_array_equal(features[1, -3:], 0.0)


def test_poisson_below_is_scipys_poisson_cdf() -> None:
    edges = np.array([1.0, 2.0, 4.0, 9.0, 17.0])
    means = np.concatenate([[0.0], np.geomspace(1e-9, 400.0, 300)])
    np.testing.assert_allclose(
        poisson_below(edges, means), pdtr(edges[None, :] - 1.0, means[:, None]), atol=1e-12
    )
    fractional = np.array([0.5, 2.5])  # not whole numbers: scipy's own
    np.testing.assert_allclose(
        poisson_below(fractional, means), pdtr(fractional[None, :] - 1.0, means[:, None])
    )


def test_infotaxis_move_values_on_a_sharp_belief_skip_only_cells_that_change_nothing(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """After hits the belief is sharp: most cells fall below PRUNE of the most probable one
    and the move values skip them, yet agree with the values over every cell to 1e-9."""
    from companion.core import belief as belief_module

    mission = quiet("intermittent_plume")
    flight = placed_flight(mission, [[6.0, 1.0, 0.0], [9.0, -2.0, 0.0]], seed=2)
    for _ in range(25):  # both hover downwind of the leak, in its hits
        flight.step(np.zeros(2, dtype=np.int64))
    guided = flight.belief
    assert isinstance(guided, GuidedBelief)
    grid = guided.grid
    probability = grid.probability[0]
    assert (probability <= belief_module.PRUNE * probability.max()).mean() > 0.5
    moves = np.flatnonzero(DIRECTIONS[:, 2] == 0.0)
    plume = grid.plume.with_wind(np.array([2.0, 0.3]))
    for here in ([-4.0, 3.0], [10.0, -8.0], [30.0, 30.0]):
        here_en = flight.swarm.map.sources[0][:2] + np.array(here)
        for criterion in ("space-aware", "entropy"):
            skipped = grid.move_values(0, plume, here_en, moves, criterion)
            monkeypatch.setattr(belief_module, "PRUNE", 0.0)
            every = grid.move_values(0, plume, here_en, moves, criterion)
            monkeypatch.undo()
            np.testing.assert_allclose(skipped, every, rtol=1e-9, atol=1e-12)


# -- the likelihood arrival test (episode.arrival_likelihood) ------------------------------


def along(
    path: np.ndarray, mission: Mission, seed: int = 0
) -> tuple[list[bool], int, list[np.ndarray]]:
    """Fly (steps, 3) offsets from the source through ``mission``'s likelihood test, the
    readings sampled from the real plume model: what fired, step by step, how many readings
    reached the test's gate (those it ran on), and its ``toward`` at every step."""
    source = np.array([0.0, 0.0, mission.world.sources[0].height])
    plume = make_plume(mission.world.plume, source[None, :], np.ones(1))
    offsets = perception_config(mission, 1.0).sensor_offsets
    level = arrival_concentration(plume, source, 0.9 * mission.episode.success_threshold)
    test = LikelihoodArrival(mission, level)
    test.reset(1)
    rng = np.random.default_rng(seed)
    wind = np.array([[*mission.world.plume.wind, 0.0]])
    fired, gated, toward = [], 0, []
    for t, offset in enumerate(path):
        here = source + offset
        gas = plume.sample(here + offsets, rng)[None, :]
        inputs = SearchInputs(gas, here[None, :], wind, float(t), np.ones(1, dtype=bool))
        fired.append(bool(test.update(inputs)[0]))
        gated += int(gas.mean() >= test.gate)
        toward.append(test.toward[0].copy())
    return fired, gated, toward


def hits_along(path: np.ndarray, seed: int = 0) -> tuple[list[bool], int]:
    """:func:`along` on the quiet intermittent mission: what fired, and how often gated."""
    fired, gated, _ = along(path, quiet("intermittent_plume"), seed)
    return fired, gated


def test_the_likelihood_test_declares_a_uav_that_circles_the_source_across_the_wind() -> None:
    """Two metres across the wind and one below the source, where one reading reaches the
    concentration test's level with probability 0.004, the hits a UAV counts circling
    there place the source beside it."""
    angles = np.linspace(0.0, 2 * np.pi, 30)
    path = np.column_stack([1.0 * np.cos(angles), 2.0 + 1.0 * np.sin(angles), -np.ones(30)])
    fired, _ = hits_along(path)

    assert any(fired)
    first = path[fired.index(True)]
    assert np.linalg.norm(first) <= 3.0


def test_the_likelihood_test_stays_quiet_in_the_plume_far_downwind() -> None:
    """Ten to fourteen metres downwind, inside the plume, where hits come often enough
    to run the test: the source is placed upwind, away from the UAV."""
    rng = np.random.default_rng(3)
    path = np.column_stack([rng.uniform(10.0, 14.0, 60), rng.uniform(-1.0, 1.0, 60), np.zeros(60)])
    fired, gated = hits_along(path, seed=4)

    assert not any(fired)
    assert gated >= 5  # it ran: the readings reached its gate that often


def test_the_likelihood_test_of_a_swarm_is_each_uavs_own() -> None:
    """Offline the flight runs one test for the swarm; a live companion runs its own for
    its UAV: on its own readings (``arrival_likelihood_readings: own``) the same readings
    give the same verdicts."""
    angles = np.linspace(0.0, 2 * np.pi, 25)
    near = np.column_stack([np.cos(angles), 2.0 + np.sin(angles), -np.ones(25)])
    far = near + np.array([12.0, 0.0, 0.0])
    mission = quiet("intermittent_plume", arrival_likelihood_readings="own")
    source = np.array([0.0, 0.0, mission.world.sources[0].height])
    plume = make_plume(mission.world.plume, source[None, :], np.ones(1))
    offsets = perception_config(mission, 1.0).sensor_offsets
    level = arrival_concentration(plume, source, 2.7)
    swarm_test, alone = (
        LikelihoodArrival(mission, level),
        [LikelihoodArrival(mission, level) for _ in range(2)],
    )
    swarm_test.reset(2)
    for own in alone:
        own.reset(1)
    rng = np.random.default_rng(5)
    wind = np.tile([*mission.world.plume.wind, 0.0], (2, 1))
    together, apart = [], []
    for t in range(25):
        here = source + np.stack([near[t], far[t]])
        gas = np.stack([plume.sample(h + offsets, rng) for h in here])
        together.append(
            swarm_test.update(SearchInputs(gas, here, wind, float(t), np.ones(2, bool)))
        )
        apart.append(
            [
                bool(
                    a.update(
                        SearchInputs(
                            gas[i : i + 1],
                            here[i : i + 1],
                            wind[i : i + 1],
                            float(t),
                            np.ones(1, bool),
                        )
                    )[0]
                )
                for i, a in enumerate(alone)
            ]
        )

    assert np.array_equal(np.array(together), np.array(apart))
    assert np.array(together)[:, 0].any()


def test_pooled_the_swarms_test_is_a_live_test_that_hears_its_peers_readings() -> None:
    """``arrival_likelihood_readings: swarm``: the offline test weighs both UAVs' readings
    for each; a live companion's test, hearing its peer's readings (as GAS_READ brings
    them, mean levels) before its own, weighs the same and gives the same verdicts. The
    peer's readings matter: the UAV's own alone give other masses."""
    angles = np.linspace(0.0, 2 * np.pi, 25)
    near = np.column_stack([np.cos(angles), 2.0 + np.sin(angles), -np.ones(25)])
    mission = quiet("intermittent_plume", arrival_likelihood_readings="swarm")
    own_mission = quiet("intermittent_plume", arrival_likelihood_readings="own")
    source = np.array([0.0, 0.0, mission.world.sources[0].height])
    plume = make_plume(mission.world.plume, source[None, :], np.ones(1))
    offsets = perception_config(mission, 1.0).sensor_offsets
    level = arrival_concentration(plume, source, 2.7)
    swarm_test, own_test = LikelihoodArrival(mission, level), LikelihoodArrival(own_mission, level)
    live = [LikelihoodArrival(mission, level) for _ in range(2)]
    swarm_test.reset(2)
    own_test.reset(2)
    for test in live:
        test.reset(1)
    rng = np.random.default_rng(5)
    wind = np.tile([*mission.world.plume.wind, 0.0], (2, 1))
    together, apart, pooled, alone = [], [], [], []
    for t in range(25):
        # UAV 1 circles on the other side of the source, 4 m across the wind from UAV 0.
        here = source + np.stack([near[t], near[t] * [1.0, -1.0, 1.0]])
        gas = np.stack([plume.sample(h + offsets, rng) for h in here])
        inputs = SearchInputs(gas, here, wind, float(t), np.ones(2, bool))
        together.append(swarm_test.update(inputs).tolist())
        own_test.update(inputs)
        verdicts = []
        for i, test in enumerate(live):
            peer = 1 - i
            test.hear(7 + peer, here[peer], float(gas[peer].mean()), gas.shape[1])
            one = SearchInputs(
                gas[i : i + 1], here[i : i + 1], wind[i : i + 1], float(t), np.ones(1, bool)
            )
            verdicts.append(bool(test.update(one)[0]))
        apart.append(verdicts)
        pooled.append(swarm_test.mass_near(0, here[0], wind[0, :2], gas.shape[1]))
        alone.append(own_test.mass_near(0, here[0], wind[0, :2], gas.shape[1]))
        np.testing.assert_allclose(
            live[0].mass_near(0, here[0], wind[0, :2], gas.shape[1]), pooled[-1], atol=1e-9
        )

    assert together == apart
    assert np.array(together).any()
    assert np.max(np.abs(np.array(pooled) - np.array(alone))) > 0.05


def test_peers_readings_are_refused_by_a_test_of_the_uavs_own() -> None:
    mission = quiet("intermittent_plume", arrival_likelihood_readings="own")
    test = LikelihoodArrival(mission, 1.0)
    with pytest.raises(ValueError, match="arrival_likelihood_readings"):
        test.hear(2, np.zeros(3), 1.0, 12)


@pytest.mark.parametrize("by_concentration", [True, False])
def test_a_reading_at_the_arrival_level_declares_only_with_the_concentration_test(
    by_concentration: bool,
) -> None:
    """At the source the mean reading is above the arrival level: the concentration test
    declares at once, offline and live; turned off, neither does on that reading (the
    likelihood test, with one reading, is not yet sure)."""
    mission = quiet("wind_plume", concentration_arrival=by_concentration, peer_arrival_fraction=0.9)
    flight = placed_flight(mission, [[0.0, 0.0, 0.0]])
    assert flight.readings.gas.mean() >= flight.cfg.arrival_concentration
    assert flight.declared.tolist() == [by_concentration]
    link = MavlinkLink("udpin:127.0.0.1:0", mission)  # a real link, never connected
    try:
        agent = Agent(link, mission, FlyOptions(decision_period_s=1.0))
        gas = flight.readings.gas
        here = flight.readings.positions[0]
        tel = replace(FLYING, pos_enu=here, gas=gas[0], wind=None)
        _, arrived = agent.observe(LiveReadings(gas, np.zeros((1, 3)), np.full(1, 20.0)), tel)
    finally:
        link.close()
    assert arrived is by_concentration


def test_the_likelihood_test_is_refused_for_a_plume_without_hits() -> None:
    with pytest.raises(ValueError, match=r"episode\.arrival_likelihood"):
        load_mission("wind_plume", {"episode.arrival_likelihood": 0.9})


def live_and_offline(
    mission: Mission,
    level: float,
    path: np.ndarray,
    seed: int,
    read: Callable[[Agent, LikelihoodArrival, bool, bool], tuple[object, bool]],
) -> tuple[list[object], Agent]:
    """Feed the live agent (``Agent.observe``, its ``LiveSearch``) and an offline
    ``LikelihoodArrival`` the same readings along (steps, 3) offsets from the source, the
    plume model's own samples; ``read(agent, offline, arrived, fired)`` after each reading
    gives a value and whether to stop there."""
    source = np.array([0.0, 0.0, mission.world.sources[0].height])
    plume = make_plume(mission.world.plume, source[None, :], np.ones(1))
    offsets = perception_config(mission, 1.0).sensor_offsets
    rng = np.random.default_rng(seed)
    wind = np.array([*mission.world.plume.wind, 0.0])
    offline = LikelihoodArrival(mission, level)
    offline.reset(1)
    link = MavlinkLink("udpin:127.0.0.1:0", mission)  # a real link, never connected
    try:
        agent = Agent(link, mission, FlyOptions(decision_period_s=1.0))
        assert agent.search is not None
        agent.search.reset()
        values = []
        for t, offset in enumerate(path):
            here = source + offset
            gas = plume.sample(here + offsets, rng)
            tel = replace(FLYING, pos_enu=here, gas=gas, wind=wind, wind_wall=time.monotonic())
            live = LiveReadings(gas[None, :], np.zeros((1, 3)), np.full(1, 20.0))
            _, arrived = agent.observe(live, tel, float(t))
            inputs = SearchInputs(
                gas[None, :], here[None, :], wind[None, :], float(t), np.ones(1, bool)
            )
            fired = bool(offline.update(inputs)[0])
            value, stop = read(agent, offline, arrived, fired)
            values.append(value)
            if stop:
                break
    finally:
        link.close()
    return values, agent


def test_the_live_agent_declares_by_the_likelihood_test_where_the_offline_one_does() -> None:
    """The live agent and the offline test, fed the same readings along the same circle
    beside the source: the same verdict at the same reading, told as
    ``arrived_by: likelihood``."""
    level_mission = quiet("intermittent_plume")
    source = np.array([0.0, 0.0, level_mission.world.sources[0].height])
    plume = make_plume(level_mission.world.plume, source[None, :], np.ones(1))
    level = arrival_concentration(plume, source, 2.7)
    mission = quiet("intermittent_plume", arrival_concentration=level)
    angles = np.linspace(0.0, 2 * np.pi, 30)
    path = np.column_stack([np.cos(angles), 2.0 + np.sin(angles), -np.ones(30)])
    verdicts, agent = live_and_offline(
        mission, level, path, 2, lambda agent, offline, arrived, fired: ((arrived, fired), arrived)
    )

    assert verdicts[-1] == (True, True)
    assert all(a == b for a, b in verdicts)
    assert agent.arrived_by == "likelihood"


def test_the_likelihood_tests_mass_is_the_posterior_under_the_plumes_own_mean() -> None:
    """The test's posterior over its local grid, worked out again candidate by candidate
    with the plume model itself (a unit source at each candidate, the UAV's wind): the
    rate of hits per reading is the model's mean times sensors, hits per unit and second."""
    mission = quiet("intermittent_plume", arrival_likelihood_readings="own")
    test = LikelihoodArrival(mission, 1.0)
    test.reset(1)
    rng = np.random.default_rng(7)
    here, wind, sensors = np.array([1.5, -0.5, 0.5]), np.array([1.7, 0.6]), 4
    plume_cfg = mission.world.plume
    per_hit = plume_cfg.hit_rate * plume_cfg.sample_time_s
    # Readings around the UAV, their hits drawn from a source 2 m from it.
    taken = here + rng.uniform([-3.0, -4.0, -2.0], [8.0, 4.0, 2.0], (30, 3))
    source = here + np.array([-1.0, 1.7, 0.0])
    truth = make_plume(plume_cfg, source[None, :], np.ones(1)).with_wind(wind)
    hits = rng.poisson(truth.concentration(taken) * per_hit * sensors).astype(np.float64)
    test._positions[0], test._hits[0] = taken, hits
    log_like = np.empty(test.grid.shape[0])
    for c, offset in enumerate(test.grid):
        plume = make_plume(plume_cfg, (here + offset)[None, :], np.ones(1)).with_wind(wind)
        rate = np.maximum(plume.concentration(taken) * per_hit * sensors, 1e-12)
        log_like[c] = (hits * np.log(rate) - rate).sum()
    posterior = np.exp(log_like - log_like.max())
    posterior /= posterior.sum()
    expected = posterior[test.near].sum()

    assert 0.01 < expected < 0.99  # a mass that tells the grid's cells apart
    np.testing.assert_allclose(test.mass_near(0, here, wind, sensors), expected, rtol=1e-9)


# -- the last metres by the likelihood test's posterior (episode.likelihood_approach) ------


def approach_along(path: np.ndarray, mission: Mission, seed: int = 0) -> list[np.ndarray]:
    """The likelihood test's ``toward`` at every step of :func:`along`."""
    return along(path, mission, seed)[2]


def test_the_approach_points_at_the_source_the_hits_place_and_only_after_a_hit() -> None:
    """A UAV circling 4-6 m downwind of the source, outside th_succ: where the posterior is
    sure, its mean lies toward the source, and the move steered to points there; far out
    of the plume (no hits) it never steers."""
    mission = quiet("intermittent_plume", likelihood_approach=True)
    angles = np.linspace(0.0, 4 * np.pi, 60)
    path = np.column_stack([5.0 + np.cos(angles), np.sin(angles), np.zeros(60)])
    toward = approach_along(path, mission)
    steered = [(p, t) for p, t in zip(path, toward, strict=True) if np.isfinite(t).all()]
    test = LikelihoodArrival(mission, 1.0)

    assert len(steered) >= 5
    for here, offset in steered:
        to_source = -here / np.linalg.norm(here)
        assert offset @ to_source / np.linalg.norm(offset) > 0.7
        test.reset(1)
        test.toward[0] = offset
        move = DIRECTIONS[test.steer(np.array([0]))[0]]
        assert move @ to_source > 0.5  # flies at the source, not the stay it was given
    far = np.column_stack([np.full(20, -30.0), np.linspace(-5, 5, 20), np.zeros(20)])
    assert not any(np.isfinite(t).all() for t in approach_along(far, mission))


def test_a_flight_steers_the_last_metres_and_does_not_learn_from_those_steps() -> None:
    """Offline: three UAVs 4-6 m downwind of the source whose policy stays there. With the
    approach on, the flight flies them in once the swarm's hits make the posterior sure,
    and those steps are not learnable; off, the policy's stay is flown every step."""
    offsets = [[4.0, -2.0, 0.0], [4.0, 2.0, 0.0], [6.0, 0.0, 0.0]]
    flown, distance = {}, {}
    for on in (False, True):
        mission = quiet("intermittent_plume", likelihood_approach=on)
        flight = placed_flight(mission, offsets, seed=1)
        start = flight.readings.source_distance.copy()
        outcomes = [flight.step(np.full(3, STAY)) for _ in range(20)]
        flown[on] = [(a, learn) for o in outcomes for a, learn, live in
                     zip(o.actions, o.learnable, o.live, strict=True) if live]  # fmt: skip
        distance[on] = (start, flight.readings.source_distance)

    assert flown[False] == [(STAY, True)] * 60
    steered = [learn for action, learn in flown[True] if action != STAY]
    assert len(steered) >= 3 and not any(steered)
    assert (distance[True][1] < distance[True][0] - 1.5).all()  # they came in
    np.testing.assert_allclose(distance[False][1], distance[False][0], atol=0.3)


def test_the_live_agent_steers_where_the_offline_flight_does() -> None:
    """The live agent's ``_steer`` (its ``LiveSearch``'s test) and the offline test, fed the
    same readings around the source: the same move at every reading."""
    level_mission = quiet("intermittent_plume")
    source = np.array([0.0, 0.0, level_mission.world.sources[0].height])
    plume = make_plume(level_mission.world.plume, source[None, :], np.ones(1))
    level = arrival_concentration(plume, source, 2.7)
    # Own readings, and a probability the test never reaches, so that it steers throughout.
    mission = quiet(
        "intermittent_plume",
        arrival_concentration=level,
        likelihood_approach=True,
        arrival_likelihood_readings="own",
        arrival_likelihood=0.999999,
    )
    angles = np.linspace(0.0, 4 * np.pi, 40)
    path = np.column_stack([4.0 + np.cos(angles), np.sin(angles), np.zeros(40)])
    moves, _ = live_and_offline(
        mission,
        level,
        path,
        5,
        lambda agent, offline, arrived, fired: (
            (agent._steer(0), int(offline.steer(np.array([0]))[0])),
            False,
        ),
    )

    assert all(a == b for a, b in moves)
    assert sum(a != 0 for a, _ in moves) >= 3  # it steered, not only stayed
