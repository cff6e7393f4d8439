"""The PettingZoo and Gymnasium views: their libraries' own API checks, seeding, episode
ends, the arrival bonus, and that they fly exactly what Flight flies."""

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test

from companion.core.actions import N_ACTIONS, best_direction
from companion.core.perception import sensed_gradient
from companion.offline.envs import ENV_ID, GasSearchEnv, GasSearchParallelEnv
from companion.offline.flight import Flight
from missions import load_mission
from sim_vehicle import Swarm

QUICK = load_mission("quick")
EXTENDED = load_mission("quick", {"learning.state": "extended"})


def gradient_actions(env):
    """The move along each live UAV's sensed gas gradient (the evaluator's baseline)."""
    flight = env.flight
    moves = best_direction(sensed_gradient(flight.readings.gas, flight.cfg))
    return {a: int(moves[int(a.removeprefix("uav_"))]) for a in env.agents}


def random_actions(env, rng):
    return {a: int(rng.integers(N_ACTIONS)) for a in env.agents}


def run_episode(env, seed, choose):
    """Fly one episode; returns per-agent returns and the list of step results."""
    env.reset(seed=seed)
    returns = dict.fromkeys(env.possible_agents, 0.0)
    steps = []
    while env.agents:
        result = env.step(choose(env))
        for agent, r in result[1].items():
            returns[agent] += r
        steps.append(result)
    return returns, steps


@pytest.mark.filterwarnings("error")
@pytest.mark.parametrize(("mission", "n_agents"), [(QUICK, None), (EXTENDED, 1), (QUICK, 5)])
def test_pettingzoo_parallel_api_test_passes_without_warnings(mission, n_agents):
    env = GasSearchParallelEnv(mission, n_agents=n_agents)

    parallel_api_test(env, num_cycles=2 * QUICK.episode.max_steps)

    assert env.metadata["name"] == "gas_search_v0"


@pytest.mark.filterwarnings("error")
def test_gymnasium_check_env_passes_without_warnings():
    made = gymnasium.make(ENV_ID, mission=QUICK)

    check_env(made.unwrapped)  # made through the registry: a spec, so every check runs
    check_env(GasSearchEnv(EXTENDED), skip_render_check=True)

    assert isinstance(
        gymnasium.make("companion.offline.envs:" + ENV_ID, mission="quick").unwrapped, GasSearchEnv
    )


def test_spaces_are_the_papers_state_and_27_actions():
    paper = GasSearchParallelEnv(QUICK)
    extended = GasSearchParallelEnv(EXTENDED)

    box = paper.observation_space("uav_0")
    ext = extended.observation_space("uav_2")

    assert paper.possible_agents == ["uav_0", "uav_1", "uav_2"]
    assert box.shape == (16,) and box.dtype == np.float32
    assert np.all(box.low == -1.0) and np.all(box.high == 1.0)
    assert ext.shape == (18,)
    np.testing.assert_array_equal(ext.low, [-1.0] * 16 + [0.0, 0.0])
    assert paper.action_space("uav_1") == gymnasium.spaces.Discrete(N_ACTIONS)
    assert paper.action_space("uav_1") is paper.action_space("uav_1")
    assert paper.action_space("uav_0") is not paper.action_space("uav_1")
    assert GasSearchEnv(QUICK).observation_space.shape == (16,)
    assert GasSearchParallelEnv().max_num_agents == load_mission("paper_gas_search").swarm.n_uavs


def test_same_seed_flies_the_same_episode_and_another_seed_does_not():
    envs = [GasSearchParallelEnv(QUICK) for _ in range(3)]
    seeds = [11, 11, 12]
    first = [env.reset(seed=s)[0] for env, s in zip(envs, seeds, strict=True)]
    rng = np.random.default_rng(0)

    trace = [[], [], []]
    for _ in range(QUICK.episode.max_steps):
        actions = {a: int(rng.integers(N_ACTIONS)) for a in envs[0].possible_agents}
        for env, out in zip(envs, trace, strict=True):
            if env.agents:
                out.append(env.step({a: actions[a] for a in env.agents}))
    again = [env.reset()[0] for env in envs[:2]]  # unseeded: the next episode of each world

    for agent in envs[0].possible_agents:
        np.testing.assert_array_equal(first[0][agent], first[1][agent])
        np.testing.assert_array_equal(again[0][agent], again[1][agent])
    assert not np.array_equal(first[0]["uav_0"], first[2]["uav_0"])
    assert len(trace[0]) == len(trace[1])
    for (obs_a, rew_a, *_), (obs_b, rew_b, *_) in zip(trace[0], trace[1], strict=True):
        assert rew_a == rew_b
        for agent in obs_a:
            np.testing.assert_array_equal(obs_a[agent], obs_b[agent])


def test_steps_are_the_flights_with_the_absorbing_arrival_value():
    seed, mission = 5, QUICK
    env = GasSearchParallelEnv(mission)
    env.reset(seed=seed)
    flight = Flight(mission, Swarm(mission, np.random.default_rng(seed)), arrival="truth")
    flight.start()
    arrival_value = 0.99 / (1.0 - 0.99)

    while env.agents:
        actions = gradient_actions(env)
        obs, rewards, *_ = env.step(actions)
        out = flight.step(np.array([actions.get(a, 0) for a in env.possible_agents]))

        for agent in obs:
            i = env.possible_agents.index(agent)
            np.testing.assert_array_equal(obs[agent], out.obs[i])
            assert rewards[agent] == pytest.approx(out.rewards[i] + arrival_value * out.arrived[i])


@pytest.mark.parametrize("policy", ["random", "gradient"])
def test_an_episode_ends_every_agent_exactly_once(policy):
    env = GasSearchParallelEnv(QUICK)
    rng = np.random.default_rng(1)
    choose = gradient_actions if policy == "gradient" else lambda e: random_actions(e, rng)

    _, steps = run_episode(env, seed=2, choose=choose)

    finished = []
    for t, (obs, rewards, terms, truncs, infos) in enumerate(steps, start=1):
        assert obs.keys() == rewards.keys() == terms.keys() == truncs.keys() == infos.keys()
        for agent in obs:
            assert env.observation_space(agent).contains(obs[agent])
            assert not (terms[agent] and truncs[agent])
            if terms[agent]:
                assert infos[agent]["arrived"] or infos[agent]["collided"]
            if truncs[agent]:
                assert t == QUICK.episode.max_steps
            if terms[agent] or truncs[agent]:
                finished.append(agent)
    assert sorted(finished) == env.possible_agents
    assert env.agents == [] and len(steps) <= QUICK.episode.max_steps
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


@pytest.mark.parametrize("arrival_bonus", ["absorbing", "paper"])
def test_following_the_sensed_gradient_earns_more_than_random(arrival_bonus):
    env = GasSearchParallelEnv(QUICK, arrival_bonus=arrival_bonus)
    rng = np.random.default_rng(3)
    seeds = range(4)

    gradient = [np.mean(list(run_episode(env, s, gradient_actions)[0].values())) for s in seeds]
    rand = [
        np.mean(list(run_episode(env, s, lambda e: random_actions(e, rng))[0].values()))
        for s in seeds
    ]

    assert np.mean(gradient) > np.mean(rand) + 5.0


@pytest.mark.parametrize("gamma", [None, 0.9])
def test_absorbing_bonus_pays_the_discounted_arrival_rewards_on_the_arrival_step(gamma):
    absorbing = GasSearchParallelEnv(QUICK, arrival_bonus="absorbing", gamma=gamma)
    paper = GasSearchParallelEnv(QUICK, arrival_bonus="paper")
    g = QUICK.learning.gamma if gamma is None else gamma

    _, steps_a = run_episode(absorbing, 0, gradient_actions)
    _, steps_p = run_episode(paper, 0, gradient_actions)

    arrivals = 0
    for (_, rew_a, terms, _, infos), (_, rew_p, *_) in zip(steps_a, steps_p, strict=True):
        for agent, info in infos.items():
            bonus = g * QUICK.learning.arrival_reward / (1.0 - g) if info["arrived"] else 0.0
            assert rew_a[agent] == pytest.approx(rew_p[agent] + bonus)
            arrivals += info["arrived"]
            assert terms[agent] or not info["arrived"]
    assert arrivals > 0


def test_single_agent_view_is_a_swarm_of_one():
    single = GasSearchEnv(QUICK)
    swarm = GasSearchParallelEnv(QUICK, n_agents=1)
    obs, info = single.reset(seed=4)
    swarm_obs, swarm_infos = swarm.reset(seed=4)
    np.testing.assert_array_equal(obs, swarm_obs["uav_0"])
    assert info == swarm_infos["uav_0"]

    ended = False
    for _ in range(QUICK.episode.max_steps):
        obs, reward, terminated, truncated, info = single.step(np.int64(13))
        swarm_out = swarm.step({"uav_0": 13})
        np.testing.assert_array_equal(obs, swarm_out[0]["uav_0"])
        assert (reward, terminated, truncated) == tuple(o["uav_0"] for o in swarm_out[1:4])
        assert isinstance(reward, float) and isinstance(terminated, bool)
        if terminated or truncated:
            ended = True
            break

    assert ended and single.flight.t <= QUICK.episode.max_steps


def test_uavs_that_start_arrived_are_not_agents():
    # A success threshold wider than the area: every UAV has arrived where it starts.
    mission = load_mission("quick", {"episode.success_threshold": 1000.0})
    swarm = GasSearchParallelEnv(mission)

    obs, infos = swarm.reset(seed=0)

    assert swarm.agents == [] and obs == {} and infos == {}
    with pytest.raises(RuntimeError, match="started arrived"):
        GasSearchEnv(mission).reset(seed=0)


def test_bad_arguments_and_actions_are_rejected_by_name():
    with pytest.raises(ValueError, match="arrival_bonus"):
        GasSearchParallelEnv(QUICK, arrival_bonus="sometimes")
    with pytest.raises(ValueError, match="arrival"):
        GasSearchParallelEnv(QUICK, arrival="guess")
    with pytest.raises(ValueError, match="gamma"):
        GasSearchParallelEnv(QUICK, gamma=1.0)
    with pytest.raises(ValueError, match="n_agents"):
        GasSearchParallelEnv(QUICK, n_agents=0)
    env = GasSearchParallelEnv(QUICK)
    with pytest.raises(RuntimeError, match="reset"):
        _ = env.flight
    env.reset(seed=0)
    with pytest.raises(ValueError, match="no action for live agents"):
        env.step({"uav_0": 1})
    with pytest.raises(ValueError, match="unknown agents"):
        env.step({a: 1 for a in [*env.agents, "uav_9"]})
    with pytest.raises(ValueError, match="actions"):
        env.step(dict.fromkeys(env.agents, N_ACTIONS))
